"""Arithmetic of the MIC(0)-PCG solves: f64 whatever the storage precision (issue 8).

With ``backend.precision: f32`` the solver's vectors and matrix stay f32 (half the bytes per sweep), but every row
sum, dot product and update is done in f64 and rounded once when stored. In f32 arithmetic the deflated iteration
(DEF1) lost its last digits in the forward sweep, where W E^-1 W^T t nearly cancels the other terms: its split
residual bottomed out just above a 1e-6 tolerance and then grew, and the dam break at 20k particles failed to
converge at step 81 and diverged. On the CPU an f64 multiply-add costs what an f32 one does; in f64 the casts are
no-ops and the bits are unchanged.
"""
import taichi as ti


@ti.func
def wide(v):
    """v in f64."""
    return ti.cast(v, ti.f64)


@ti.func
def zero():
    """0 in f64: the start of a sum."""
    return ti.cast(0.0, ti.f64)
