"""Solid-liquid interaction models (paper section 2-2), one module per model:

* ``two_fluid``      (1) two-fluid model with rigid connection: cylinders as solid particles;
* ``overlap_single`` (2) overlap model, single-phase tracking: liquid alone, forced by phi;
* ``overlap_mixed``  (3) overlap model, mixed-phase tracking: overlapped liquid becomes mixture;
* ``overlap``        what (2) and (3) share: the overlap fraction and the force integral over a disk.

Each model is one ``@ti.data_oriented`` class with the hooks that
:meth:`taichi_mps.simulation.Simulation.step` calls at fixed points of the step:

    1. fluid predict                      u* = u + dt (nu lap u + g), r* = r + dt u*      (eqs. 6, 11, 19)
    2. ``after_predict(dt)``              coupling at r*: phi, f_int / F_int, rho_bar     (eqs. 14-17, 22)
    3. pressure                           PPE (variable density for two_fluid, overlap_mixed)
    4. correction                         u = u* - (dt / rho_i) grad p, r = r* + dt (u - u*)
    5. ``body_forces(dt)``                hydrodynamic force and torque on each body      (eqs. 8-9, 12-13, 20-21)
    6. DEM sub-steps                      with that force and torque held constant, plus contacts
    7. ``after_dem(dt)``                  new body motion back to the liquid (two_fluid: rigid reset)

A scene compiles only the model it names; a scene without solids or without fluid compiles none.
"""
from __future__ import annotations

MODELS = ("two_fluid", "overlap_single", "overlap_mixed")
DEFAULT_MODEL = "overlap_mixed"
MIN_RESOLUTION = 4.0   # smallest D / l0 (cylinder diameter in particle spacings) any model accepts


def needs_variable_density(model: str) -> bool:
    """two_fluid and overlap_mixed carry rho_i per particle; overlap_single does not."""
    return model in ("two_fluid", "overlap_mixed")


def make_coupling(model: str, fluid, dem, config, solid_density: float, first_solid: int = 0, body_of=None):
    """The model object for ``coupling.model``; two_fluid's solid particles start at index ``first_solid``,
    body by body (``body_of``: the body of each)."""
    if model == "two_fluid":
        from .two_fluid import TwoFluid
        return TwoFluid(fluid, dem, solid_density, first_solid, body_of)
    if model == "overlap_single":
        from .overlap_single import OverlapSingle
        return OverlapSingle(fluid, dem, config, solid_density)
    if model == "overlap_mixed":
        from .overlap_mixed import OverlapMixed
        return OverlapMixed(fluid, dem, config, solid_density)
    raise ValueError(f"coupling.model: unknown model {model!r}")
