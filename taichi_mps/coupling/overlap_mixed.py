"""Overlap model with mixed-phase tracking (paper section 2-2 (3), eqs. 16-22).

As the single-phase model, but an overlapped liquid particle becomes a mixture particle:

* density rho_bar_i = rho_l (1 - sum phi) + rho_s sum phi (eq. 16), carried into the predictor, the PPE
  (variable-density form, ``fluid/mps.py``) and the projection, so the solid's inertia acts in the pressure
  field; its weight does not: the mixture's body force is the liquid's, rho_l g (gravity rho_l / rho_bar g per
  unit mass), because the DEM carries the disk's exact weight, and a disk resting on its contacts would
  otherwise be held up by the pressure as well (measured on the resting Zhang pile, quiet configuration
  ``mps.gradient_background: none``: vertical fluid force 1.565 x Archimedes with rho_bar g, 1.225 with rho_l g);
* viscosity: one dynamic viscosity mu_l for both phases (the paper gives no solid viscosity; eq. 16 with
  mu_s = mu_l), so the mixture's kinematic viscosity is mu_l / rho_bar;
* velocity blended with the solid's local velocity, u~ = phi (u_s + r x omega_s) + (1 - phi) u (eq. 17),
  applied to u^n; the interaction force of eq. 22 is the momentum this imposes,
  F_int = rho_bar (u~ - u^n) / dt (the mixture's momentum after minus before the blend).

The disk moves by eqs. 20-21 written as in ``overlap.py``: the pressure, viscous and collision force on the
overlapped mixture, with the disk's exact weight rho_s g pi R^2 in place of the integral of rho_bar g
(they differ in the partly covered cells, where rho_bar smears the weight over the cell, and above the
free surface, where no mixture particle carries it). The force sums rho_bar Du/Dt - rho_l g over the covered
cells, the same body force the mixture was given.
"""
from .overlap import OverlapCoupling


class OverlapMixed(OverlapCoupling):
    mixed = True
