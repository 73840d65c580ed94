"""Arithmetic of the MIC(0)-PCG solves on the CPU path: f64 whatever the storage precision.

With ``backend.precision: f32`` the matrix (its values and diagonal) and the MIC(0) factor's 1 / d stay f32, half
the bytes the sweeps read per entry, while the solver's vectors (x, b, r, z, p, t, Ap, the preconditioner
diagonal), every row sum, dot product and update, and the deflation's coarse quantities are f64. What all-f32 did:
the deflated iteration (DEF1) subtracts W E^-1 W^T t in its forward sweep, where it nearly cancels the other
terms. On the 20k-particle dam break (PPE to 1e-6) its split residual stopped falling after 24 iterations at step
81; the solve ran on to 2000 iterations with a growing residual (8.9e-3 at the end) and the run diverged. With f64
sums alone, step 224 bottomed out at 1.19e-6 and failed the same way; with f64 vectors too every solve converged.
Undeflated, f32 vectors held the solve near 1e-6 at best; now it converges to 1e-8 like f64. In f64 every cast here is a no-op and the bits are
unchanged. The parallel (GPU) PCG path keeps its vectors in the default precision.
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
