"""Gate kinematics, shared by the DEM (rigid-plate contact) and the fluid (gate wall particles).

A gate is a vertical plate whose -x face is at ``x``, ``thickness`` thick (x to x + thickness,
4 l0 by default: the wall + dummy particle layers of :func:`taichi_mps.geometry.gate_particles`),
spanning y in [y_bottom(t), y_bottom(t) + height]:

    y_bottom(t) = 0                    for t < start
                = speed (t - start)    for t >= start   (lifted at constant speed)

With ``speed = None`` the gate is removed at t = start: it is active for t < start only.
The same rule is written twice, once for Python (:class:`GateMotion`) and once for kernels
(:func:`gate_kinematics`, where speed <= 0 encodes "removed"); a test checks they agree.
"""
from __future__ import annotations

import taichi as ti

GATE_THICKNESS_L0 = 4.0  # plate thickness in units of l0


class GateMotion:
    """Kinematics of one gate from its :class:`taichi_mps.config.GateConfig` (SI units)."""

    def __init__(self, gate, l0: float, thickness: float | None = None):
        self.x = float(gate.x)
        self.height = float(gate.height)
        self.start = float(gate.open.start)
        self.speed = None if gate.open.speed is None else float(gate.open.speed)
        self.thickness = GATE_THICKNESS_L0 * l0 if thickness is None else float(thickness)

    def active(self, t: float) -> bool:
        """False once a removed gate (speed None) has gone, t >= start."""
        return self.speed is not None or t < self.start

    def bottom(self, t: float) -> float:
        """y of the gate's lower edge [m]."""
        if self.speed is None or t < self.start:
            return 0.0
        return self.speed * (t - self.start)

    def velocity(self, t: float) -> tuple[float, float]:
        """Plate velocity (u, v) at time t [m/s]."""
        if self.speed is None or t < self.start:
            return (0.0, 0.0)
        return (0.0, self.speed)

    def rect(self, t: float) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the plate at time t."""
        yb = self.bottom(t)
        return (self.x, self.x + self.thickness, yb, yb + self.height)

    def mean_velocity(self, t: float, dt: float) -> tuple[float, float]:
        """Velocity that moves the plate from its position at t exactly to its position at t + dt."""
        return (0.0, (self.bottom(t + dt) - self.bottom(t)) / dt)

    def fluid_state(self, t: float, dt: float):
        """What the fluid's gate particles do over the step [t, t + dt].

        Returns None when they stay at rest (before the start), ``((0, 0), 1)`` to remove them
        (removed gate, t >= start), else ``((u, v), 0)`` with the mean plate velocity of the step.
        """
        if self.speed is None:
            return ((0.0, 0.0), 1) if t >= self.start else None
        if t + dt <= self.start:
            return None
        return (self.mean_velocity(t, dt), 0)


@ti.func
def gate_kinematics(t, start, speed):
    """Kernel twin of :class:`GateMotion`: (active, y_bottom, v_y) at time t; speed <= 0: removed at start."""
    active = 1
    yb = 0.0
    vy = 0.0
    if t >= start:
        if speed > 0.0:
            yb = speed * (t - start)
            vy = speed
        else:
            active = 0
    return active, yb, vy
