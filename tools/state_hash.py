#!/usr/bin/env python3
"""Bit-identity check for refactors: N steps (STEPS, default 30) per configuration, then sha256 (first 12 hex digits)
of the whole state (``Simulation.state_numpy``: full), of positions, velocities and pressures, and of the last
assembled PPE (asm: rows in the system, their diag, b and live coefficients, n*, is_surface).

    PYTHONPATH=/path/to/tree_a python tools/state_hash.py > a.txt     # the package comes from PYTHONPATH,
    PYTHONPATH=/path/to/tree_b python tools/state_hash.py > b.txt     # the cases from this checkout
    diff a.txt b.txt
    STEPS=300 PYTHONPATH=... python tools/state_hash.py default two_fluid   # named configurations only

One thread (backend.threads=1) so that every run is deterministic; THREADS=2 runs two (the two-domain configurations
then solve on two cores: the same bits as on one).
"""
import hashlib
import os
import sys
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
import numpy as np  # noqa: E402

from taichi_mps.config import load_case  # noqa: E402
from taichi_mps.simulation import Simulation  # noqa: E402

DB, CY = "cases/dam_break.yaml", "cases/dam_break_cylinders.yaml"
STD, EXTRAP = ["mps.scheme=standard"], ["mps.wall_pressure=extrapolate"]
F32 = ["backend.precision=f32"]
CONFIGS = {   # name: (case, overrides); the cmps-hs default resolves surface_detection to 'asymmetry'
    "default": (DB, []),
    "standard": (DB, STD),
    "density": (DB, ["mps.surface_detection=density"]),
    "count": (DB, ["mps.surface_detection=count"]),
    "asymmetry": (DB, ["mps.surface_detection=asymmetry"]),
    "extrapolate": (DB, EXTRAP),
    "ecs": (DB, ["mps.source_correction=ecs"]),
    "kappa": (DB, ["mps.hs_kappa=true"]),
    "kappa_wallsrc": (DB, ["mps.hs_kappa=true", "mps.wall_source=true"]),
    "std_count_extrap": (DB, STD + ["mps.surface_detection=count"] + EXTRAP),
    "std_asym_kappa": (DB, STD + ["mps.surface_detection=asymmetry", "mps.source=hs", "mps.hs_kappa=true"]),
    "ecs_extrap_asym": (DB, ["mps.source_correction=ecs", "mps.surface_detection=asymmetry"] + EXTRAP),
    "two_fluid": (CY, ["coupling.model=two_fluid"]),
    "overlap_mixed": (CY, ["coupling.model=overlap_mixed"]),
    "two_fluid_extrap": (CY, ["coupling.model=two_fluid", "mps.surface_detection=count"] + EXTRAP),
    "deflated": (DB, ["mps.pressure_solver.deflation_block=4"]),
    "two_domains": (DB, ["mps.pressure_solver.workers=2"]),
    "two_domains_deflated": (DB, ["mps.pressure_solver.workers=2", "mps.pressure_solver.deflation_block=4"]),
    "f32_default": (DB, F32),
    "f32_count_extrap": (DB, F32 + ["mps.surface_detection=count"] + EXTRAP),
    "f32_kappa": (DB, F32 + ["mps.hs_kappa=true"]),
    "f32_two_fluid": (CY, F32 + ["coupling.model=two_fluid"]),
}
ROOT = Path(__file__).resolve().parents[1]


def h(*arrays):
    m = hashlib.sha256()
    for a in arrays:
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()[:12]


def run(name, steps=int(os.environ.get("STEPS", 30))):
    path, over = CONFIGS[name]
    case = load_case(ROOT / path, over + ["backend.threads=" + os.environ.get("THREADS", "1")])
    sim = Simulation(case)
    for _ in range(steps):
        sim.step()
    s = sim.state_numpy()
    full = h(*[np.asarray(s[k]) for k in sorted(s)])
    ps, f = sim.ps, sim.fluid
    rows = f.in_system.to_numpy().astype(bool)
    cnt = ps.neighbour_count.to_numpy()
    live = rows[:, None] & (np.arange(ps.max_neighbours)[None, :] < cnt[:, None])   # the slots A reads
    coeff = np.where(live, f.coeff.to_numpy(), 0.0)
    asm = h(rows, f.diag.to_numpy()[rows], f.source.to_numpy()[rows], coeff,
            f.number_density.to_numpy(), f.is_surface.to_numpy())
    return (f"{name:18s} full={full} pos={h(ps.pos.to_numpy())} vel={h(ps.vel.to_numpy())} "
            f"p={h(ps.pressure.to_numpy())} asm={asm} t={sim.t:.6g}")


if __name__ == "__main__":
    for name in sys.argv[1:] or list(CONFIGS):
        print(run(name), flush=True)
