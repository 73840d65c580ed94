"""Invariants a stable run keeps (stability map): one function each, on plain numbers and arrays so
that each can be tested on a constructed bad state, plus :class:`Monitor`, which samples a running
:class:`~taichi_mps.simulation.Simulation` and keeps the worst figure of each.

| invariant | figure | limit |
| --- | --- | --- |
| ``finite`` | count of NaN/Inf in positions, velocities, pressure, body state | 0 |
| ``in_domain`` | particles/cylinders outside the tank (x in [0, W], y >= 0, y <= 3 x the top; fluid centres may sit l0/2 past a wall face) plus particles the neighbour grid lost | 0 |
| ``overlap`` | largest cylinder-cylinder or cylinder-wall overlap / D, over every DEM sub-step | 2 % |
| ``compression`` | abs(mean n*/n0 - 1) over the inner (non-surface) fluid particles | 3 % |
| ``energy`` | (E - E0 - W) / E0, E = kinetic + gravity + contact-spring energy of liquid and bodies | 1 % |

Energy: potential energy is m g y above the floor (y = 0), so E0 > 0 in every scene with weight; W is the
work done on the system by anything other than gravity (moving gates, inflow). The stability scenes have no
gate and no inflow, so W = 0 there (gravity work is in the potential energy). MPS and the spring-dashpot DEM
are dissipative, so E may only fall; 1 % of E0 leaves room for the start-up transient (the liquid leaves the
uncompressed lattice; its elastic energy is not counted) while any real energy injection (a blow-up, a
spring stepped too coarsely) exceeds it within a few steps. With a coupling model each liquid particle
counts with its liquid share (overlap models: 1 - phi, as in the momentum), so the body's volume is counted
once, as the body (counting it twice made a rising light disk look like an energy source: +8-10 % of E0).
"""
import math
from dataclasses import dataclass

import numpy as np

from ..geometry import FLUID

OVERLAP_LIMIT = 0.02        # of D
COMPRESSION_LIMIT = 0.03    # |mean n/n0 - 1|
ENERGY_TOLERANCE = 0.01     # of E0
TOP_FACTOR = 3.0            # particles may splash up to 3 x the tank height (the neighbour grid's top)


@dataclass
class Check:
    """One invariant's verdict: ``value`` is its figure (see the module table), ``limit`` the bound."""
    name: str
    ok: bool
    value: float
    limit: float
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.name}: {'ok' if self.ok else 'FAILED'} ({self.detail})"


def finite(arrays: dict) -> Check:
    """No NaN or Inf in any of ``arrays`` (name -> array)."""
    bad = {k: int(np.count_nonzero(~np.isfinite(np.asarray(v, float)))) for k, v in arrays.items()}
    n = sum(bad.values())
    where = ", ".join(f"{k}: {v}" for k, v in bad.items() if v)
    return Check("finite", n == 0, float(n), 0.0, f"{n} non-finite values" + (f" ({where})" if where else ""))


def bodies_outside(centres, width: float, top: float) -> np.ndarray:
    """Indices of the cylinder centres (rows [x, y, ...]) outside [0, W] x [0, top] (NaN counts as outside):
    through a side wall or the floor, or thrown above ``top``."""
    c = np.asarray(centres, float)
    inside = (c[:, 0] >= 0.0) & (c[:, 0] <= width) & (c[:, 1] >= 0.0) & (c[:, 1] <= top)
    return np.flatnonzero(~inside)


def in_domain(width: float, height: float, fluid_pos=None, l0: float = 0.0, lost: int = 0, disks=None) -> Check:
    """Fluid centres inside [-l0/2, W + l0/2] x [-l0/2, 3 H] (a centre may sit up to l0/2 past a wall face, as
    on the initial lattice) and no particle lost by the neighbour grid; cylinder centres (``disks`` rows
    [x, y, r]) inside [0, W] x [0, 3 H]. ``height`` H is the tank height."""
    top = TOP_FACTOR * height
    out_f = 0
    if fluid_pos is not None and len(fluid_pos):
        p = np.asarray(fluid_pos, float)
        h = 0.5 * l0
        out_f = int(np.count_nonzero(~((p[:, 0] >= -h) & (p[:, 0] <= width + h) & (p[:, 1] >= -h) & (p[:, 1] <= top))))
    out_c = 0
    if disks is not None and len(disks):
        out_c = len(bodies_outside(disks, width, top))
    n = out_f + out_c + int(lost)
    return Check("in_domain", n == 0, float(n), 0.0,
                 f"{out_f} fluid particles and {out_c} cylinders outside the tank, {int(lost)} particles lost")


def overlap(max_fraction: float, limit: float = OVERLAP_LIMIT) -> Check:
    """Largest cylinder-cylinder or cylinder-wall overlap as a fraction of D at most ``limit``."""
    v = float(max_fraction)
    return Check("overlap", bool(v <= limit), v, limit, f"max overlap {100 * v:.3g} % of D (limit {100 * limit:g} %)")


def compression(n_ratio_inner, limit: float = COMPRESSION_LIMIT) -> Check:
    """|mean n/n0 - 1| of the inner (non-surface) fluid particles at most ``limit``; no inner particle: ok."""
    r = np.asarray(n_ratio_inner, float)
    if r.size == 0:
        return Check("compression", True, 0.0, limit, "no inner fluid particle")
    m = float(np.mean(r))
    v = abs(m - 1.0)
    return Check("compression", bool(v <= limit), v, limit,
                 f"mean n/n0 = {m:.4f} over {r.size} inner particles (limit 1 +- {limit:g})")


def energy(E: float, E0: float, work: float = 0.0, tolerance: float = ENERGY_TOLERANCE) -> Check:
    """E <= E0 + W + tolerance E0 (figure: (E - E0 - W) / E0)."""
    scale = abs(E0) if E0 != 0 else 1.0
    v = (E - E0 - work) / scale if math.isfinite(E) else math.inf
    return Check("energy", bool(v <= tolerance), float(v), tolerance,
                 f"E = {E:.4g} J/m against E0 + W = {E0 + work:.4g} J/m ({100 * v:+.3g} % of E0, limit +{100 * tolerance:g} %)")


# ---------------------------------------------------------------------------------------------------
def total_energy(sim) -> float:
    """Kinetic + gravity (above y = 0) + contact-spring energy of liquid and bodies [J/m] (liquid weighted by
    its share outside the bodies with a coupling model)."""
    E = 0.0
    if sim.coupling is not None:
        E += sum(sim.coupling.liquid_energy())
    elif sim.fluid is not None:
        d = sim.fluid_diagnostics()
        E += d["kinetic_energy"] + d["potential_energy"]
    if sim.dem is not None:
        E += sim.dem.mechanical_energy(sim.t)
    return float(E)


def check_state(sim, E0: float, work: float = 0.0) -> list[Check]:
    """The five invariants of the current state of ``sim``. The overlap is the peak over the DEM sub-steps
    since the last call (the peak is reset)."""
    case = sim.case
    W, H = case.domain.tank.width, case.domain.tank.height
    arrays, fluid_pos, lost, disks, n_inner = {}, None, 0, None, np.zeros(0)
    if sim.fluid is not None:
        st = sim.ps.state_numpy()
        fl = st["type"] == FLUID
        fluid_pos = st["pos"][fl]
        arrays.update({"fluid pos": fluid_pos, "fluid vel": st["vel"][fl], "pressure": st["pressure"][fl]})
        lost = int(sim.ps.lost[None])
        inner = fl & (sim.fluid.is_surface.to_numpy() == 0)
        n_inner = sim.fluid.number_density.to_numpy()[inner] / sim.fluid.n0
    checks = []
    peak = 0.0
    if sim.dem is not None:
        s = sim.dem.state_numpy(history=False)
        disks = np.stack([s["x"], s["y"], s["radius"]], 1)
        arrays.update({"cylinder pos": disks[:, :2], "cylinder vel": np.stack([s["u"], s["v"]], 1),
                       "cylinder omega": s["omega"]})
        peak = sim.dem.peak_overlap(reset=True)
    checks.append(finite(arrays))
    checks.append(in_domain(W, H, fluid_pos, sim.l0, lost, disks))
    if sim.dem is not None:
        checks.append(overlap(peak))
    if sim.fluid is not None:
        checks.append(compression(n_inner))
    checks.append(energy(total_energy(sim), E0, work))
    return checks


def _rank(v: float) -> float:
    return v if math.isfinite(v) else math.inf


class Monitor:
    """Samples the invariants of a Simulation (``sample()`` after steps) and keeps, per invariant, the worst
    figure and the first time it failed. ``E0`` is taken at construction."""

    def __init__(self, sim):
        self.sim = sim
        self.E0 = total_energy(sim)
        if sim.dem is not None:
            sim.dem.peak_overlap(reset=True)
        self.worst: dict[str, Check] = {}
        self.first_failure: dict[str, float] = {}

    def sample(self, work: float = 0.0) -> list[Check]:
        checks = check_state(self.sim, self.E0, work)
        for c in checks:
            w = self.worst.get(c.name)
            if w is None or _rank(c.value) > _rank(w.value):
                self.worst[c.name] = c
            if not c.ok and c.name not in self.first_failure:
                self.first_failure[c.name] = self.sim.t
        return checks

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.worst.values())

    def failures(self) -> list[Check]:
        return [c for c in self.worst.values() if not c.ok]
