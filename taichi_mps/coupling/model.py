"""The interface every coupling model implements, and what they all keep: the hydrodynamic load on each
body, the liquid momentum, and the default (empty) output and checkpoint state.

``after_predict(dt)``, ``body_forces(dt)`` and ``after_dem(dt)`` are the step hooks (order in
:mod:`taichi_mps.coupling`); a model defines them and, where the liquid overlaps the bodies,
``liquid_share(i)``.
"""
import numpy as np
import taichi as ti

from ..geometry import FLUID


@ti.data_oriented
class CouplingModel:
    def __init__(self, fluid, dem):
        self.fluid, self.dem, self.ps = fluid, dem, fluid.ps
        self.l0 = self.ps.l0
        self.cell_volume = self.l0 ** self.ps.dim
        self.hydro_force = ti.Vector.field(2, float, dem.n)   # F_b [N/m]
        self.hydro_torque = ti.field(float, dem.n)           # T_b [N m/m]
        # a field, not a kernel return type: a ti.types annotation is fixed when this module is imported,
        # which may be before ti.init chose f64 (measured: the sum came back in f32, 9e-9 relative)
        self.momentum_sum = ti.Vector.field(2, float, ())
        self.energy_sum = ti.Vector.field(2, float, ())     # liquid kinetic, potential [J/m]

    @ti.func
    def set_body_load(self, b, F, T):
        """The hydrodynamic force and torque on body b, held constant by the DEM over its sub-steps."""
        self.hydro_force[b] = F
        self.hydro_torque[b] = T
        self.dem.force_ext[b] = F
        self.dem.torque_ext[b] = T

    @ti.func
    def liquid_share(self, i):
        """Share of liquid particle i that is liquid and not body (overlap models: 1 - phi_i)."""
        return 1.0

    @ti.kernel
    def _liquid_momentum(self):
        """sum over liquid particles of rho_l V share_i u_i (serial: deterministic)."""
        out = ti.Vector.zero(float, 2)
        m = self.fluid.rho * self.cell_volume
        ti.loop_config(serialize=True)
        for i in range(self.ps.n):
            if self.ps.type[i] == FLUID:
                out += m * self.liquid_share(i) * self.ps.vel[i]
        self.momentum_sum[None] = out

    def liquid_momentum(self) -> np.ndarray:
        self._liquid_momentum()
        return self.momentum_sum.to_numpy().astype(float)

    @ti.kernel
    def _liquid_energy(self):
        """[sum rho_l V share_i |u_i|^2 / 2, sum rho_l V share_i |g| y_i] over liquid particles (serial)."""
        out = ti.Vector.zero(float, 2)
        m = self.fluid.rho * self.cell_volume
        g = self.fluid.gravity.norm()
        ti.loop_config(serialize=True)
        for i in range(self.ps.n):
            if self.ps.type[i] == FLUID:
                w = m * self.liquid_share(i)
                out += ti.Vector([0.5 * w * self.ps.vel[i].norm_sqr(), w * g * self.ps.pos[i][1]])
        self.energy_sum[None] = out

    def liquid_energy(self) -> tuple[float, float]:
        """Kinetic and gravity energy (above y = 0) [J/m] of the liquid outside the bodies: as liquid_momentum,
        each particle weighted by its liquid share (overlap models: 1 - phi), so the body's volume is not
        counted twice."""
        self._liquid_energy()
        k, p = self.energy_sum.to_numpy().astype(float)
        return float(k), float(p)

    def particle_fields(self) -> dict:
        return {}

    def body_fields(self) -> dict:
        f = self.hydro_force.to_numpy()
        return {"fx": f[:, 0], "fy": f[:, 1], "torque": self.hydro_torque.to_numpy()}

    def state_numpy(self) -> dict:
        return {}

    def load_state(self, s: dict):
        pass
