"""The per-step stop checks of the GPU code path in one small field (one host read per step).

On the CPU path the step reads each figure where it is made (the neighbour-overflow flag after each list
build, the largest fluid speed after the correction, the lost-particle count, the bodies' speeds and
centres), which costs nothing there: kernels run synchronously. On a GPU every such read waits for the
device to drain its queue. The GPU path instead lets the kernels write those figures where they are
made (the overflow flag is sticky over the step's two list builds) and gathers them with one kernel
into ``values``, read once at the end of the step (``Simulation._check_status``), which raises the same
errors with the same messages, in the same order, as the CPU path.
"""
import taichi as ti

OVERFLOW, FLUID_SPEED_SQ, LOST, BODY_SPEED_SQ, BODY_OUT = range(5)


@ti.data_oriented
class StepStatus:
    """``values``: [neighbour overflow (0/1), max |u|^2 of the liquid, particles lost, max |V|^2 of the
    bodies, first body whose centre is outside [0, W] x [0, top] (n when none)]; NaN speeds read inf."""

    def __init__(self, ps=None, fluid=None, dem=None, width: float = 0.0, body_top: float = 0.0):
        self.ps, self.fluid = ps, fluid
        self.dem = dem if dem is not None and dem.n else None
        self.width, self.body_top = float(width), float(body_top)
        self.has_fluid, self.has_bodies = ps is not None, self.dem is not None
        self.values = ti.field(float, 5)

    @ti.kernel
    def gather(self):
        if ti.static(self.has_fluid):
            self.values[OVERFLOW] = ti.cast(self.ps.overflow[None], float)
            self.values[FLUID_SPEED_SQ] = self.fluid.max_speed_sq[None]
            self.values[LOST] = ti.cast(self.ps.lost[None], float)
        if ti.static(self.has_bodies):
            self.values[BODY_SPEED_SQ] = 0.0
            self.values[BODY_OUT] = ti.cast(self.dem.n, float)
            for b in range(self.dem.n):
                v2 = self.dem.vel[b].norm_sqr()
                if ti.math.isnan(v2):   # atomic_max would skip a NaN
                    v2 = ti.math.inf
                ti.atomic_max(self.values[BODY_SPEED_SQ], v2)
                c = self.dem.pos[b]   # the rule of taichi_mps.run.invariants.bodies_outside (NaN: outside)
                if not (c[0] >= 0.0 and c[0] <= self.width and c[1] >= 0.0 and c[1] <= self.body_top):
                    ti.atomic_min(self.values[BODY_OUT], ti.cast(b, float))

    def read(self):
        """Gather and copy to the host: the step's one device sync."""
        self.gather()
        return self.values.to_numpy()
