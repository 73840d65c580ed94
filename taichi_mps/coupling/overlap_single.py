"""Overlap model with single-phase tracking (paper section 2-2 (2), eqs. 10-15).

The liquid is discretised alone; each cylinder is a DEM disk that owns no particle. A liquid particle i
overlaps disk b by the fraction phi_ib (:mod:`taichi_mps.coupling.overlap`). Per step:

1. after the fluid predictor, the interaction force of eq. 14 relaxes the overlapped liquid to the solid's
   local velocity u'_s = u_s + omega_s x r_ls (eq. 15):
       f_int,i = sum_b phi_ib rho_l (u'_s,b - u_i^n) / dt,   u*_i += dt f_int,i / rho_l
   Choice: eq. 14 as printed has rho_s u'_s - rho_l u_l; with rho_s != rho_l that keeps forcing a liquid
   that already moves with the solid (f_int = phi (rho_s - rho_l) u_s / dt at equal velocities), so we
   read it per unit liquid mass, rho_l (u'_s - u_l). The liquid velocity taken is u^n, the start of the
   step: in still water with a disk at rest f_int is then exactly 0 and the hydrostatic pressure is
   undisturbed (relaxing u* instead removes the gravity increment inside the disk and makes a pressure
   dipole around it);
2. the liquid is projected at uniform density rho_l (no variable-density PPE is compiled);
3. the disk gets F_b, T_b of eq. 12-13 (the pressure, viscous and collision force on the overlapped
   liquid, ``overlap.py``) and its own weight in the DEM, which adds contact forces over its sub-steps.
"""
from .overlap import OverlapCoupling


class OverlapSingle(OverlapCoupling):
    mixed = False
