#!/usr/bin/env python3
"""Does the memory order of the liquid particles matter? ("reorder particles into cell order").

    python -m tools.bench_order                         # 20k and 80k, timing + locality (~10 min on 1 core)
    python -m tools.bench_order --sizes 20000 --rounds 2 --no-locality
    python -m tools.bench_order --locality-only --zhang-end 0.5
    python -m tools.bench_order --sizes 5000 --advance 0.5 --no-locality    # timed in a mixed state (at 20k,
                                                        # l0 = 1.6 mm, the dam break diverges at t ~ 0.05 s)

Timing (one process per size, ``backend.threads: 1``): the dam break of cases/dam_break.yaml at the spacing
giving ``--sizes`` particles runs ``--warmup`` steps; its state is saved, then for each order the same state
is loaded with the FLUID/GHOST slots permuted (walls and dummies keep their indices) and ``--steps`` steps
are timed with Simulation.timing (a ti.sync after each phase). Orders, interleaved in ``--rounds`` rounds
(minimum per phase reported):
  generation  the order the particles were made in (lattice rows: coherent at the start);
  shuffled    a random permutation of the fluid slots (the worst a long, mixing run can reach);
  cell        sorted by (search cell, index), what ParticleSystem.reorder_fluid produces;
  rows        sorted by the PCG's elimination order (l0 cells, rows bottom to top, x fastest), for comparison.
``reorder_ms`` is the cost of one ParticleSystem.reorder_fluid call (mean of 10) on the warmed-up state.
"non_solve" is every phase except ppe_solve. The serial MIC(0)-PCG gathers its rows in elimination order
(its own cell sort), so its cost should barely move; AMG's export is in particle order.

Locality: mean |i - j| over the neighbour pairs of the fluid particles (i fluid, j any neighbour), at
t = 0 and after the Zhang case (cases/dam_break_cylinders.yaml, overlap_mixed, l0 = 1.25 mm) has run to
``--zhang-end`` seconds in generation order, and with the cell order (or a shuffle) applied to that state;
that mixed state is then timed in each order (20 steps, 2 rounds, minimum; coupling and DEM in "non_solve").
Prints JSON (and writes ``--json``, default out/bench_order.json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

ORDERS = ("generation", "shuffled", "cell", "rows")


def fluid_permutation(ps, order: str, seed: int = 0):
    """(slots, source): the FLUID/GHOST slots and, for each, the index whose state moves into it."""
    import numpy as np
    from taichi_mps.geometry import FLUID, GHOST
    st = ps.state_numpy()
    slots = np.nonzero((st["type"] == FLUID) | (st["type"] == GHOST))[0]
    if order == "generation":
        return slots, slots
    if order == "shuffled":
        return slots, np.random.default_rng(seed).permutation(slots)
    if order == "rows":   # EliminationOrder.order_cell (taichi_mps/pressure/ordering.py)
        shape = np.ceil((np.asarray(ps.box_hi) - ps.box_lo) / ps.l0).astype(np.int64)   # its order_shape
        c = np.floor((st["pos"][slots] - ps.box_lo) / ps.l0).astype(np.int64)
        c = np.clip(c, 0, shape - 1)
        key = c[:, 1] * shape[0] + c[:, 0]
        key = np.where(st["type"][slots] == GHOST, int(np.prod(shape)), key)
        return slots, slots[np.lexsort((slots, key))]
    c = np.floor((st["pos"][slots] - ps.box_lo) / ps.search_radius).astype(np.int64)
    key = c[:, 1] * ps.grid_shape[0] + c[:, 0]   # ParticleSystem.flat: x fastest
    key = np.where((st["type"][slots] == GHOST) | np.any(c < 0, 1) | np.any(c >= ps.grid_shape, 1),
                   ps.num_cells, key)             # ghosts last
    return slots, slots[np.lexsort((slots, key))]


def permuted_state(sim, base: dict, slots, source) -> dict:
    s = {k: v.copy() for k, v in base.items()}
    for k in ("fluid/pos", "fluid/vel", "fluid/pressure", "fluid/type", "coupling/density"):
        if k in s:
            s[k][slots] = base[k][source]
    return s


def mean_index_distance(sim) -> float:
    import numpy as np
    from taichi_mps.geometry import FLUID
    ps = sim.ps
    ps.build_neighbour_list()
    nb, cnt = ps.neighbours.to_numpy(), ps.neighbour_count.to_numpy()
    fl = np.nonzero(ps.type.to_numpy() == FLUID)[0]
    k = np.arange(nb.shape[1])
    mask = k[None, :] < cnt[fl, None]
    d = np.abs(nb[fl] - fl[:, None])[mask]
    return float(d.mean())


def worker_timing(cfg: dict) -> dict:
    import numpy as np
    import taichi as ti
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation
    from tools.bench import spacing_for

    sp = spacing_for(cfg["size"])
    case = load_case(ROOT / "cases" / "dam_break.yaml", [f"domain.particle_spacing={sp}", "backend.threads=1",
                                                         f"mps.pressure_solver.method={cfg['solver']}"]
                     + (["mps.reorder_every=0"] if cfg.get("has_reorder") else []))
    sim = Simulation(case)
    t0 = time.perf_counter()
    sim.advance_to(cfg.get("advance", 0.0))   # a mixed state: the generation order has decayed
    advance_s = time.perf_counter() - t0
    for _ in range(cfg["warmup"]):
        sim.step()
    ti.sync()
    base = sim.state_numpy()
    perms = {o: fluid_permutation(sim.ps, o) for o in ORDERS}
    res = {o: [] for o in ORDERS}
    its = {o: [] for o in ORDERS}
    loc = {}
    for _ in range(cfg["rounds"]):
        for o in ORDERS:
            sim.load_state(permuted_state(sim, base, *perms[o]))
            if hasattr(sim.solver, "levels"):
                sim.solver.levels = None   # AMG: a hierarchy of another order would precondition badly
            loc[o] = mean_index_distance(sim)
            sim.timing = True
            for k in sim.phase_time:
                sim.phase_time[k] = 0.0
            t0 = time.perf_counter()
            for _ in range(cfg["steps"]):
                sim.step()
                its[o].append(sim.last_ppe[0])
            ti.sync()
            wall = time.perf_counter() - t0
            ph = {k: v / cfg["steps"] * 1e3 for k, v in sim.phase_time.items() if k not in ("dem", "coupling")}
            ph["non_solve"] = sum(v for k, v in ph.items() if k != "ppe_solve")
            ph["step"] = wall / cfg["steps"] * 1e3
            res[o].append(ph)
    best = {o: {k: min(r[k] for r in res[o]) for k in res[o][0]} for o in ORDERS}
    reorder_ms = None
    if hasattr(sim.ps, "enable_reorder"):
        sim.load_state(permuted_state(sim, base, *perms["shuffled"]))
        if not sim.ps.reorder_range:
            sim.ps.enable_reorder(sim.num_fluid)
        sim.ps.reorder_fluid()   # compile
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(10):
            sim.ps.reorder_fluid()
        ti.sync()
        reorder_ms = (time.perf_counter() - t0) / 10 * 1e3
    g = best["generation"]["non_solve"]
    return {**cfg, "spacing": sp, "t_start": float(base["t"]), "advance_s": advance_s, "particles": sim.ps.n, "fluid_particles": sim.num_fluid,
            "solver_method": sim.solver.method, "ms_min": best, "ms_rounds": res,
            "ppe_iterations": {o: float(np.mean(v)) for o, v in its.items()},
            "mean_index_distance": loc, "reorder_ms": reorder_ms,
            "non_solve_vs_generation": {o: best[o]["non_solve"] / g for o in ORDERS},
            "step_vs_cell": {o: best[o]["step"] / best["cell"]["step"] for o in ORDERS}}


def worker_locality(cfg: dict) -> dict:
    import yaml
    from taichi_mps.config import case_from_dict
    from taichi_mps.simulation import Simulation

    data = yaml.safe_load((ROOT / "cases" / "dam_break_cylinders.yaml").read_text())
    data["backend"]["threads"] = 1
    if cfg.get("has_reorder"):   # the run keeps its generation order: that decay is what is measured
        data["mps"] = {**data.get("mps", {}), "reorder_every": 0}
    sim = Simulation(case_from_dict(data))
    out = {"case": "cases/dam_break_cylinders.yaml", "particles": sim.ps.n, "fluid_particles": sim.num_fluid,
           "t0": mean_index_distance(sim)}
    marks = [float(t) for t in cfg["marks"]]
    t0 = time.perf_counter()
    for t in marks:
        sim.advance_to(t)
        out[f"t{t:g}"] = mean_index_distance(sim)
    out["run_s"] = time.perf_counter() - t0
    out["steps"] = sim.steps
    base = sim.state_numpy()
    end = f"t{marks[-1]:g}"
    perms = {o: fluid_permutation(sim.ps, o) for o in ("generation", "cell", "shuffled")}
    times = {o: [] for o in perms}
    for r in range(cfg.get("rounds", 2)):   # the mixed state timed in each order (step, coupling and DEM included)
        for o, perm in perms.items():
            sim.load_state(permuted_state(sim, base, *perm))
            if r == 0:
                out[f"{end}_{o}"] = mean_index_distance(sim)
            sim.timing = True
            for k in sim.phase_time:
                sim.phase_time[k] = 0.0
            w0 = time.perf_counter()
            for _ in range(cfg.get("steps", 20)):
                sim.step()
            n = cfg.get("steps", 20)
            ph = {k: v / n * 1e3 for k, v in sim.phase_time.items()}
            ph["non_solve"] = sum(v for k, v in ph.items() if k != "ppe_solve")
            ph["step"] = (time.perf_counter() - w0) / n * 1e3
            times[o].append(ph)
    out[f"{end}_ms_min"] = {o: {k: min(r[k] for r in v) for k in v[0]} for o, v in times.items()}
    return out


def run(kind: str, cfg: dict) -> dict:
    r = subprocess.run([sys.executable, "-m", "tools.bench_order", "--worker", kind, json.dumps(cfg)],
                       capture_output=True, text=True, cwd=ROOT)
    for line in r.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            return json.loads(line)
    return {**cfg, "error": (r.stderr or r.stdout).strip().splitlines()[-3:]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20000, 80000])
    ap.add_argument("--solver", default="auto", help="mps.pressure_solver.method (auto: pcg < 50k <= amg)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--advance", type=float, default=0.0, help="run the dam break to this time [s] first "
                    "(generation order, no reorder) so that the timed state is mixed")
    ap.add_argument("--zhang-end", type=float, default=0.5)
    ap.add_argument("--no-locality", action="store_true")
    ap.add_argument("--locality-only", action="store_true")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_order.json"))
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        kind, cfg = a.worker
        print(json.dumps((worker_timing if kind == "timing" else worker_locality)(json.loads(cfg))))
        return
    from taichi_mps.config import MPSConfig
    has_reorder = "reorder_every" in MPSConfig.__dataclass_fields__   # off in the runs: the orders are set here
    out = {"timing": [], "locality": None}
    if not a.locality_only:
        for n in a.sizes:
            r = run("timing", {"size": n, "solver": a.solver, "warmup": a.warmup, "steps": a.steps, "rounds": a.rounds,
                               "has_reorder": has_reorder, "advance": a.advance})
            out["timing"].append(r)
            print(json.dumps(r), flush=True)
    if not a.no_locality:
        marks = [t for t in (0.1, 0.3, 0.5, 1.0) if t < a.zhang_end] + [a.zhang_end]
        out["locality"] = run("locality", {"marks": marks, "has_reorder": has_reorder})
        print(json.dumps(out["locality"]), flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
