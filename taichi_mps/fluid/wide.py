"""Arithmetic of the MIC(0)-PCG solves on the CPU path: f64 whatever the storage precision (issue 8).

With ``backend.precision: f32`` the matrix (its values and diagonal) and the MIC(0) factor's 1 / d stay f32, half
the bytes the sweeps read per entry, while the solver's vectors (x, b, r, z, p, t, Ap, the preconditioner
diagonal), every row sum, dot product and update, and the deflation's coarse quantities are f64. What all-f32 did:
the deflated iteration (DEF1) subtracts W E^-1 W^T t in its forward sweep, where it nearly cancels the other
terms. On the 20k-particle dam break its split residual bottomed out at 1.2e-6, above a 1e-6 tolerance, at step
81; the solve then ran on to 2000 iterations with a growing residual and the run diverged. With f64 sums alone it
failed the same way at step 224, and with f64 vectors too every solve converged. Undeflated, f32 vectors held the
solve near 1e-6 at best; now it converges to 1e-8 like f64. In f64 every cast here is a no-op and the bits are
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
