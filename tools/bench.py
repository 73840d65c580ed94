#!/usr/bin/env python3
"""Benchmarks: fluid dam break (sizes x schemes x PPE solvers) and the DEM.

    python -m tools.bench                      # full table (several minutes on 2 cores)
    python -m tools.bench --quick              # ~5k and ~9k particles only
    python -m tools.bench --sizes 9000 --schemes cmps-hs --solvers pcg
    python -m tools.bench --dem                # DEM part (tools/bench_dem.py)
    python -m tools.bench --coupled            # Zhang dam break with cylinders: each coupling model and
                                               # the same water without cylinders, at l0 = 2.5 and 1.25 mm
    python -m tools.bench --sizes 9000 --schemes cmps-hs --solvers pcg --profile   # + tasks per step by kernel
    python -m tools.bench --sizes 9000 --schemes cmps-hs --solvers pcg --gpu-paths --profile   # the GPU code
                                               # paths on this arch (Simulation gpu_paths, TAICHI_MPS_GPU_PATHS=1)
    python -m tools.bench --sizes 80000 --solvers pcg amg --schemes cmps-hs        # AMG against MIC(0)-PCG
    python -m tools.bench --precisions f64 f32 --repeat 2                          # separate processes
    python -m tools.bench --precision-race --sizes 9000 --repeat 6                 # f64/f32 in one process
    python -m tools.bench --run-to 1.0 --sizes 9000 --set mps.gradient=standard   # a whole run, by
                                               # windows of simulated time, against the first steps' figure
    python -m tools.bench --late 0.3 --state-file out/late_9k.npz --sizes 9000 --repeat 3   # steps from one
                                               # saved late state (made once, then shared by every checkout)

Every row also gives kernel launches per step (by kernel in the JSON; Python field reads such as
``field[None]`` go through Taichi's accessors and are not counted there), host reads per step (``host_reads``:
``field[None]``, ``field[i]`` and ``to_numpy`` from Python, each a device sync on a GPU), ``init_s`` (building the Simulation) and
``first_step_s`` (the first step: compiling or loading every kernel) apart from the stepping, and ``2-core``: the
share of the timed steps' pressure solves that ran on two workers (``mps.pressure_solver.workers`` 2: the solver
moves a solve to one core when no core is free or one core measures faster; '-': a one-domain solve), with
``take_overs`` in the JSON: how many times in those solves one worker took over the other's shares (the
other had not started, or was descheduled).

Each configuration runs in its own process (clean peak memory, no JIT cache effects between runs):
the dam break of cases/dam_break.yaml with the particle spacing chosen for the requested total number
of particles (fluid + wall + dummy). ``--warmup`` steps compile and settle the warm start, then
``--steps`` steps are timed twice: once plain (throughput), once with a ti.sync() after each phase
(the split by phase). Prints a table and writes JSON (``--json``, default out/bench.json).
Timings on shared machines are noisy: compare ratios measured in the same run.

The table times the first steps, where the column still stands on a lattice. ``--run-to T`` runs the dam break
from the start to t = T s instead and reports each window of simulated time (``--windows``): steps, ms per step,
PPE iterations, dt, and the whole run's throughput against that of the table's steps timed in the same run
(the table's window: steps ``--warmup`` to ``--warmup + --steps``).

A change that moves the round-off sends a chaotic run into another realisation (at 9k particles, 117 l0 deep, one
such change took 4539 steps to t = 0.5 s against 3263: dt follows the fastest particle), so whole runs of two
versions do not compare step for step. ``--late T --state-file F`` times ``--steps`` steps from one saved state at
t = T s instead (``--repeat`` rounds, each from the state after 3 untimed steps): F is written by the first run
that does not find it, and every later run, of any checkout, starts from the same state.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def spacing_for(total: int) -> float:
    """Particle spacing of the dam break case giving about ``total`` particles (fluid + walls)."""
    from taichi_mps.config import load_case
    from taichi_mps.simulation import build_fluid_particles

    lo, hi = 0.0003, 0.02   # up to ~500k particles
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        case = load_case(ROOT / "cases" / "dam_break.yaml", [f"domain.particle_spacing={mid}"])
        n = len(build_fluid_particles(case)[0])
        if n > total:
            lo = mid
        else:
            hi = mid
    return round(math.sqrt(lo * hi), 6)


class LaunchCounter:
    """Counts Taichi kernel launches by kernel name (wraps ``Kernel.launch_kernel``; a dict increment per
    launch, ~0.1 us against the ~18 us a launch costs). Reading or writing a field element from Python
    (``field[None]``) is a launch too (Taichi's accessor kernels); those are counted as ``<field access>``."""

    def __init__(self):
        from taichi.lang import kernel_impl
        self.counts: dict[str, int] = {}
        self.active = False
        orig = kernel_impl.Kernel.launch_kernel
        counter = self

        def launch_kernel(kernel, *args, **kwargs):
            if counter.active:
                name = getattr(kernel.func, "__name__", "?")
                if name.startswith(("snode_", "ndarray_", "ext_arr", "fill_", "tensor_to_", "vector_to_",
                                    "matrix_to_", "ext_arr_to_", "clear_")):
                    name = "<field access> " + name
                counter.counts[name] = counter.counts.get(name, 0) + 1
            return orig(kernel, *args, **kwargs)
        kernel_impl.Kernel.launch_kernel = launch_kernel

    def per_step(self, steps: int) -> dict:
        return {k: v / steps for k, v in sorted(self.counts.items(), key=lambda kv: -kv[1])}


class HostReads:
    """Counts Python-side reads of Taichi fields (``field[None]``, ``field[i]``, ``to_numpy``) while ``active``:
    each one waits for the device on a GPU."""

    def __init__(self):
        from taichi.lang.field import ScalarField
        from taichi.lang.matrix import MatrixField
        self.n = 0
        self.active = False
        for cls in (ScalarField, MatrixField):
            for name in ("to_numpy", "__getitem__"):
                orig = getattr(cls, name)

                def wrapped(*a, _orig=orig, **k):
                    if self.active:
                        self.n += 1
                    return _orig(*a, **k)
                setattr(cls, name, wrapped)


def field_bytes(obj) -> int:
    """Bytes of the Taichi fields held as attributes of ``obj`` (and of its ``ti.data_oriented`` attributes one
    level down, each object counted once): the simulation's own state and scratch, without Taichi's runtime."""
    import numpy as np
    import taichi as ti
    from taichi.lang.field import ScalarField
    from taichi.lang.matrix import MatrixField
    size = {ti.f64: 8, ti.f32: 4, ti.i32: 4, ti.i64: 8, ti.u8: 1, ti.i8: 1, ti.u32: 4, ti.i16: 2, ti.u16: 2}
    seen, total = set(), 0

    def walk(o, depth):
        nonlocal total
        if id(o) in seen:
            return
        seen.add(id(o))
        for v in list(vars(o).values()) if hasattr(o, "__dict__") else []:
            if isinstance(v, MatrixField):
                if id(v) not in seen:
                    seen.add(id(v))
                    total += int(np.prod(v.shape)) * v.n * v.m * size[v.dtype]
            elif isinstance(v, ScalarField):
                if id(v) not in seen:
                    seen.add(id(v))
                    total += int(np.prod(v.shape)) * size[v.dtype]
            elif depth > 0 and hasattr(v, "__dict__") and type(v).__module__.startswith("taichi_mps"):
                walk(v, depth - 1)

    walk(obj, 2)
    return total


def case_overrides(cfg: dict) -> list:
    """The dam-break case overrides of a run configuration (``worker``, ``worker_run_to``, ``worker_late``)."""
    return [f"domain.particle_spacing={cfg['spacing']}", f"mps.scheme={cfg['scheme']}",
            f"mps.pressure_solver.method={cfg['solver']}", f"backend.threads={cfg['threads']}",
            f"mps.pressure_solver.tolerance={cfg['tolerance']}", f"backend.precision={cfg.get('precision', 'f64')}",
            f"mps.pressure_solver.preconditioner={cfg.get('preconditioner', 'mic')}"] + cfg.get("set", [])


def phases_per_step(sim, before: dict, steps: int) -> dict:
    """ms per step of each phase of ``sim.phase_time`` since the snapshot ``before`` (the DEM's apart)."""
    return {k: (v - before.get(k, 0.0)) / steps * 1e3 for k, v in sim.phase_time.items() if k != "dem"}


def worker(cfg: dict) -> dict:
    import numpy as np
    import taichi as ti

    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    launches = LaunchCounter()
    reads = HostReads()
    if cfg.get("gpu_paths"):
        os.environ["TAICHI_MPS_GPU_PATHS"] = "1"
    if cfg.get("profile"):   # per-task (parallel loop) counts and times from Taichi's kernel profiler
        _init = ti.init
        ti.init = lambda *a, **k: _init(*a, **{**k, "kernel_profiler": True})
    case = load_case(ROOT / "cases" / "dam_break.yaml", case_overrides(cfg))
    t0 = time.perf_counter()
    sim = Simulation(case)
    t_init = time.perf_counter() - t0
    t1 = time.perf_counter()
    sim.step()   # compiles (or loads from the offline cache) every kernel of the step
    ti.sync()
    t_first = time.perf_counter() - t1
    for _ in range(cfg["warmup"] - 1):
        sim.step()
    ti.sync()
    t_setup = time.perf_counter() - t0
    n = cfg["steps"]
    its = []
    launches.active = reads.active = True
    on = dict(getattr(sim.solver, "solves_on", {True: 0, False: 0}))
    take_overs = getattr(sim.solver, "take_overs", 0)
    t0 = time.perf_counter()
    for _ in range(n):
        sim.step()
        its.append(sim.last_ppe[0])
    ti.sync()
    wall = time.perf_counter() - t0
    on = {k: v - on[k] for k, v in getattr(sim.solver, "solves_on", {True: 0, False: 0}).items()}
    take_overs = getattr(sim.solver, "take_overs", 0) - take_overs
    launches.active = reads.active = False
    profile = None
    if cfg.get("profile"):
        ti.profiler.clear_kernel_profiler_info()
        for _ in range(n):
            sim.step()
        ti.sync()
        prof = ti.profiler.kernel_profiler._ti_kernel_profiler
        prof._update_records()
        prof._count_statistics()
        profile = {name: {"tasks_per_step": r.counter / n, "ms_per_step": r.total_time / n}
                   for name, r in sorted(prof._statistical_results.items(), key=lambda kv: -kv[1].total_time)}
    wall_sync, phases, _ = timed_steps(sim, 0, n)   # the same steps again with the phase split on
    phases.pop("dem", None)
    phases["other"] = wall_sync / n * 1e3 - sum(phases.values())
    # output cost: one VTU of all particles (written once per output time, not per step)
    from taichi_mps.io.output import write_vtu
    import tempfile
    st = sim.ps.state_numpy()
    with tempfile.TemporaryDirectory() as d:
        for k in range(2):   # the first call also imports meshio: time the second
            t2 = time.perf_counter()
            write_vtu(Path(d) / f"p{k}.vtu", st["pos"], {"velocity": st["vel"], "pressure": st["pressure"],
                                                       "type": st["type"]})
    phases["output_vtu_once"] = (time.perf_counter() - t2) * 1e3
    N = sim.ps.n
    per_step = launches.per_step(n)
    amg = {}
    if hasattr(sim.solver, "setup_time"):   # AMGSolver: hierarchy builds over all steps run
        amg = {"amg_builds": sim.solver.builds, "amg_setup_ms_per_build": sim.solver.setup_time / max(sim.solver.builds, 1) * 1e3}
    bytes_per_particle = field_bytes(sim) / N
    return {**cfg, "particles": N, "fluid_particles": sim.num_fluid, "ms_per_step": wall / n * 1e3,
            "field_bytes_per_particle": bytes_per_particle,
            "particle_steps_per_s": N * n / wall, "ppe_iterations": float(np.mean(its)),
            "ppe_residual": sim.last_ppe[1], "phases_ms": phases, "setup_s": t_setup,
            "init_s": t_init, "first_step_s": t_first, "launches_per_step": sum(per_step.values()),
            "host_reads_per_step": reads.n / n, "gpu_paths": sim.gpu_paths,
            "launches": per_step, "profile": profile, **amg,
            "ppe_workers": getattr(sim.solver, "workers", 1), "two_core_solves": on[True], "one_core_solves": on[False],
            "take_overs": take_overs,
            "sim_time_at_end": sim.t, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def worker_run_to(cfg: dict) -> dict:
    """The dam break from the start to t = cfg['run_to'] s: the table's window (``warmup`` steps, then ``steps``
    timed), then every step to the end, timed by windows of simulated time. A run that stops (diverges) reports
    how far it got."""
    import numpy as np
    import taichi as ti

    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    sim = Simulation(load_case(ROOT / "cases" / "dam_break.yaml", case_overrides(cfg)))
    t_end, edges = cfg["run_to"], np.linspace(0.0, cfg["run_to"], cfg["windows"] + 1)[1:]
    windows, table, error = [], None, None
    run_wall = run_steps = 0
    t0 = time.perf_counter()
    sim.step()   # compiles every kernel: not part of the run's figure
    ti.sync()
    first_step_s = time.perf_counter() - t0
    table_from, table_wall, table_its = cfg["warmup"] - 1, 0.0, []   # the table's window: after the first warmup
    k, w_steps, w_its, w_wall, w_t0 = 0, 0, [], 0.0, sim.t   # the first window from the first step's end

    solver = sim.solver
    sim.timing = True   # a ti.sync() after each phase, the table's steps included: the ratio compares like with like
    base = {}

    def window_start():
        base["phases"] = dict(sim.phase_time)
        base["on"] = dict(getattr(solver, "solves_on", {True: 0, False: 0}))

    def close_window():
        phases = phases_per_step(sim, base["phases"], w_steps)
        on = {k: v - base["on"][k] for k, v in getattr(solver, "solves_on", {True: 0, False: 0}).items()}
        windows.append({"t_from": w_t0, "t_to": sim.t, "steps": w_steps, "ms_per_step": w_wall / w_steps * 1e3,
                        "ppe_iterations": float(np.mean(w_its)), "ppe_iterations_max": int(max(w_its)),
                        "dt": (sim.t - w_t0) / w_steps, "phases_ms": phases,
                        "ppe_workers": getattr(solver, "workers", 1), "two_core_solves": on[True],
                        "one_core_solves": on[False]})

    window_start()

    try:
        while sim.t < t_end:
            if run_steps == table_from:
                table_phases = dict(sim.phase_time)
            s0 = time.perf_counter()
            sim.step()
            ti.sync()
            dt_wall = time.perf_counter() - s0
            run_wall += dt_wall
            run_steps += 1
            w_steps += 1
            w_wall += dt_wall
            w_its.append(sim.last_ppe[0])
            if table is None and run_steps > table_from:
                table_wall += dt_wall
                table_its.append(sim.last_ppe[0])
                if run_steps - table_from == cfg["steps"]:
                    table = {"steps": cfg["steps"], "ms_per_step": table_wall / cfg["steps"] * 1e3,
                             "ppe_iterations": float(np.mean(table_its)),
                             "phases_ms": phases_per_step(sim, table_phases, cfg["steps"])}
            if sim.t >= edges[min(k, len(edges) - 1)] - 1e-12:
                close_window()
                k, w_steps, w_its, w_wall, w_t0 = k + 1, 0, [], 0.0, sim.t
                window_start()
    except Exception as e:   # a diverged run: what it reached is the result
        error = f"{type(e).__name__}: {e}"
    if w_steps:
        close_window()
    N = sim.ps.n
    run = {"steps": run_steps, "wall_s": run_wall, "ms_per_step": run_wall / max(run_steps, 1) * 1e3,
           "particle_steps_per_s": N * run_steps / run_wall if run_wall else 0.0, "t_reached": sim.t}
    if table:
        table["particle_steps_per_s"] = N * 1e3 / table["ms_per_step"]
        run["throughput_vs_table"] = run["particle_steps_per_s"] / table["particle_steps_per_s"]
    return {**cfg, "particles": N, "fluid_particles": sim.num_fluid, "first_step_s": first_step_s,
            "table_window": table, "run": run, "windows": windows, "stopped": error}


def worker_late(cfg: dict) -> dict:
    """``steps`` steps from the saved state at t = cfg['late'] (made and saved first if the file is missing),
    ``rounds`` times, with the phase split."""
    import numpy as np
    import taichi as ti

    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    sim = Simulation(load_case(ROOT / "cases" / "dam_break.yaml", case_overrides(cfg)))
    path = Path(cfg["state_file"])
    made = not path.exists()
    if made:
        while sim.t < cfg["late"]:
            sim.step()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, **sim.state_numpy())
        tmp.replace(path)
    state = dict(np.load(path))
    if state["fluid/pos"].shape[0] != sim.ps.n:
        raise SystemExit(f"{path}: a state of {state['fluid/pos'].shape[0]} particles, this run has {sim.ps.n}")
    rounds = []
    for _ in range(cfg["rounds"]):
        sim.load_state(state)
        for _ in range(3):
            sim.step()
        ti.sync()
        sim.timing = True
        before = dict(sim.phase_time)
        its = []
        t0 = time.perf_counter()
        for _ in range(cfg["steps"]):
            sim.step()
            its.append(sim.last_ppe[0])
        ti.sync()
        wall = time.perf_counter() - t0
        sim.timing = False
        rounds.append({"ms_per_step": wall / cfg["steps"] * 1e3, "ppe_iterations": float(np.mean(its)),
                       "phases_ms": phases_per_step(sim, before, cfg["steps"])})
    return {**cfg, "particles": sim.ps.n, "fluid_particles": sim.num_fluid, "state_t": float(state["t"]),
            "state_made": made, "rounds_measured": rounds}


def worker_precision(cfg: dict) -> dict:
    """f64 against f32 in one process: rounds of (f64 block, f32 block), each block a fresh Simulation after
    ti.init with that precision, ``warmup`` steps, then ``steps`` timed steps. The per-round ratio and the
    minimum per precision are reported (the machine is shared; blocks alternate so both see the same load)."""
    import taichi as ti

    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    out = {p: [] for p in cfg["precisions"]}
    its = {p: [] for p in cfg["precisions"]}
    for _ in range(cfg["rounds"]):
        for prec in cfg["precisions"]:
            case = load_case(ROOT / "cases" / "dam_break.yaml", [
                f"domain.particle_spacing={cfg['spacing']}", f"backend.threads={cfg['threads']}",
                f"backend.precision={prec}", f"mps.pressure_solver.tolerance={cfg['tolerance_' + prec]}"])
            sim = Simulation(case)
            for _ in range(cfg["warmup"]):
                sim.step()
            ti.sync()
            t0 = time.perf_counter()
            for _ in range(cfg["steps"]):
                sim.step()
                its[prec].append(sim.last_ppe[0])
            ti.sync()
            out[prec].append((time.perf_counter() - t0) / cfg["steps"] * 1e3)
            del sim
    a, b = cfg["precisions"][:2]
    return {**cfg, "ms_per_step": out, "ms_per_step_min": {p: min(v) for p, v in out.items()},
            "ppe_iterations": {p: sum(v) / len(v) for p, v in its.items()},
            "ratio_per_round": [x / y for x, y in zip(out[a], out[b])]}


def timed_steps(sim, warmup: int, steps: int) -> tuple[float, dict, float]:
    """``warmup`` untimed steps, then ``steps`` timed ones with the phase split on: (wall time [s] of the timed
    steps, ms per step by phase, the liquid's ms per step: every phase but the coupling and the DEM)."""
    import taichi as ti

    for _ in range(warmup):
        sim.step()
    ti.sync()
    sim.timing = True
    for k in sim.phase_time:
        sim.phase_time[k] = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    ti.sync()
    wall = time.perf_counter() - t0
    ph = {k: v / steps * 1e3 for k, v in sim.phase_time.items()}
    return wall, ph, sum(v for k, v in ph.items() if k not in ("coupling", "dem"))


def worker_coupled(cfg: dict) -> dict:
    """cases/dam_break_cylinders.yaml at cfg['spacing'] with cfg['model'] ('none': the same water, no cylinders,
    no gate contact): ms per step split into fluid, coupling and DEM, and the coupling's share."""
    import yaml

    from taichi_mps.config import case_from_dict
    from taichi_mps.simulation import Simulation

    data = yaml.safe_load((ROOT / "cases" / "dam_break_cylinders.yaml").read_text())
    data["domain"]["particle_spacing"] = cfg["spacing"]
    data["backend"]["threads"] = cfg["threads"]
    if cfg["model"] == "none":
        data.pop("solids")
        data.pop("coupling")
    else:
        data["coupling"]["model"] = cfg["model"]
    sim = Simulation(case_from_dict(data))
    n = cfg["steps"]
    wall, ph, fluid = timed_steps(sim, cfg["warmup"], n)
    N = sim.ps.n
    return {**cfg, "particles": N, "fluid_particles": sim.num_fluid, "solid_particles": getattr(sim, "num_solid", 0),
            "ms_per_step": wall / n * 1e3, "particle_steps_per_s": N * n / wall, "fluid_ms": fluid,
            "coupling_ms": ph["coupling"], "dem_ms": ph["dem"],
            "coupling_share_of_fluid_step": ph["coupling"] / fluid if fluid else 0.0,
            "dem_substeps_per_step": (sim.dem.substeps_done / sim.steps) if sim.dem is not None else 0,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def fluid_config(size: int, *, scheme: str, solver: str, steps: int, warmup: int, threads: int, tolerance: float,
                 precision: str = "f64", repeat: int = 0, profile: bool = False, sets=(), gpu_paths: bool = False) -> dict:
    """The configuration of one dam-break run (``worker``) at about ``size`` particles."""
    return {"target": size, "spacing": spacing_for(size), "scheme": scheme, "solver": solver, "steps": steps,
            "warmup": warmup, "threads": threads, "tolerance": tolerance, "precision": precision, "repeat": repeat,
            "profile": profile, "set": list(sets), "gpu_paths": gpu_paths}


def precision_config(size: int, *, rounds: int, threads: int, steps: int, warmup: int, tolerance_f64: float,
                     tolerance_f32: float) -> dict:
    """The configuration of one f64-against-f32 race (``worker_precision``) at about ``size`` particles."""
    return {"spacing": spacing_for(size), "precisions": ["f64", "f32"], "rounds": rounds, "threads": threads,
            "steps": steps, "warmup": warmup, "tolerance_f64": tolerance_f64, "tolerance_f32": tolerance_f32}


def write_json(path, obj, announce: bool = True) -> None:
    """``obj`` as indented JSON at ``path`` (its folder made first)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))
    if announce:
        print(f"wrote {path}")


def run_config(cfg: dict) -> dict:
    out = subprocess.run([sys.executable, "-m", "tools.bench", "--worker", json.dumps(cfg)], capture_output=True,
                         text=True, cwd=ROOT)
    for line in out.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            return json.loads(line)
    return {**cfg, "error": (out.stderr or out.stdout).strip().splitlines()[-1:]}


HEADER = (f"{'N':>7} {'fluid':>6} {'scheme':>8} {'solver':>6} {'prec':>4} {'ms/step':>8} {'p-steps/s':>10} {'PPE it':>7} "
          f"{'nbr':>6} {'expl':>6} {'asm':>6} {'solve':>7} {'proj':>6} {'launch':>6} {'init s':>6} {'1st s':>6} {'MB':>6} "
          f"{'B/part':>6} {'2-core':>6}")


def phase_cells(p: dict) -> str:
    """The five phase columns (nbr, expl, asm, solve, proj) of a row, in ms per step."""
    return (f"{p['neighbours']:>6.2f} {p['explicit']:>6.2f} {p['ppe_assembly']:>6.2f} {p['ppe_solve']:>7.2f} "
            f"{p['projection']:>6.2f}")


def format_row(r) -> str:
    if "error" in r:
        return f"{r.get('target', '?'):>7} {'':>6} {r['scheme']:>8} {r['solver']:>6} ERROR {r['error']}"
    p = r["phases_ms"]
    return (f"{r['particles']:>7} {r['fluid_particles']:>6} {r['scheme']:>8} {r['solver']:>6} "
            f"{r.get('precision', 'f64'):>4} {r['ms_per_step']:>8.2f} "
            f"{r['particle_steps_per_s']:>10.0f} {r['ppe_iterations']:>7.0f} {phase_cells(p)} "
            f"{r['launches_per_step']:>6.1f} {r['init_s']:>6.2f} {r['first_step_s']:>6.2f} {r['peak_rss_mb']:>6.0f} "
            f"{r.get('field_bytes_per_particle', float('nan')):>6.0f} {two_core_share(r):>6}")


def two_core_share(r) -> str:
    """Share of the timed steps' pressure solves that ran on two workers ('-' for a one-domain solver)."""
    if r.get("ppe_workers", 1) != 2:
        return "-"
    total = r.get("two_core_solves", 0) + r.get("one_core_solves", 0)
    return f"{r.get('two_core_solves', 0) / total:.0%}" if total else "?"


def fit_exponent(points) -> float:
    """Least-squares slope k of log(ms/step) against log(N) over (N, ms/step) points: cost ~ N^k."""
    import numpy as np
    n, t = np.array(points, dtype=float).T
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


def scaling_exponent(rows):
    """fit_exponent per (scheme, solver, precision)."""
    out = {}
    def key(r):
        return r["scheme"], r["solver"], r.get("precision", "f64")
    keys = {key(r) for r in rows if "error" not in r}
    for k in sorted(keys):
        pts = [(r["particles"], r["ms_per_step"]) for r in rows if "error" not in r and key(r) == k]
        if len({p[0] for p in pts}) >= 2:
            out["/".join(k)] = fit_exponent(pts)
    return out


def single_run_config(args, size: int, **mode) -> dict:
    """The configuration of a ``--run-to`` / ``--late`` run at about ``size`` particles: the first scheme, solver
    and precision given, plus the mode's own keys."""
    return {"target": size, "spacing": spacing_for(size), "scheme": args.schemes[0], "solver": args.solvers[0],
            "precision": args.precisions[0], "threads": args.threads, "tolerance": args.tolerance,
            "steps": args.steps, "set": list(args.set), **mode}


def run_to(args) -> None:
    """``--run-to``: one whole run per size (the first scheme, solver and precision given), its windows printed."""
    if args.run_to <= 0.0 or args.windows < 1:
        sys.exit("bench.py: --run-to must be > 0 and --windows >= 1")
    rows = []
    for size in args.sizes:
        cfg = single_run_config(args, size, run_to=args.run_to, windows=args.windows, warmup=args.warmup)
        r = run_config(cfg)
        rows.append(r)
        if "error" in r:
            print(f"{size:>7} ERROR {r['error']}", flush=True)
            continue
        print(f"{r['particles']} particles ({r['fluid_particles']} fluid), {r['scheme']}, {r['solver']}, "
              f"{r['precision']}, {r['threads']} threads, to t = {args.run_to:g} s", flush=True)
        print(f"{'t from':>7} {'t to':>7} {'steps':>6} {'ms/step':>8} {'p-steps/s':>10} {'PPE it':>7} {'max':>4} "
              f"{'dt':>9} {'nbr':>6} {'expl':>6} {'asm':>6} {'solve':>7} {'proj':>6} {'2-core':>6}")
        for w in r["windows"]:
            p = w["phases_ms"]
            print(f"{w['t_from']:>7.3f} {w['t_to']:>7.3f} {w['steps']:>6} {w['ms_per_step']:>8.2f} "
                  f"{r['particles'] / w['ms_per_step'] * 1e3:>10.0f} {w['ppe_iterations']:>7.1f} "
                  f"{w['ppe_iterations_max']:>4} {w['dt']:>9.3g} {phase_cells(p)} {two_core_share(w):>6}")
        run, tab = r["run"], r["table_window"]
        line = (f"whole run: {run['steps']} steps to t = {run['t_reached']:.4g} s in {run['wall_s']:.1f} s, "
                f"{run['ms_per_step']:.2f} ms/step, {run['particle_steps_per_s']:.0f} particle-steps/s")
        if tab:
            p = tab["phases_ms"]
            line += (f"\nthe table's steps {args.warmup}-{args.warmup + tab['steps']} in this run: "
                     f"{tab['ms_per_step']:.2f} ms/step, {tab['ppe_iterations']:.1f} PPE it "
                     f"(nbr {p['neighbours']:.2f}, expl {p['explicit']:.2f}, "
                     f"asm {p['ppe_assembly']:.2f}, solve {p['ppe_solve']:.2f}, proj {p['projection']:.2f} ms); "
                     f"the whole run {run['throughput_vs_table']:.2f}x their throughput")
        print(line)
        if r["stopped"]:
            print(f"stopped: {r['stopped']}")
    write_json(Path(args.json).with_name("bench_run_to.json"), {"rows": rows})


def late(args) -> None:
    """``--late``: steps from one saved late state per size, ``--repeat`` rounds."""
    if args.late <= 0.0 or not args.state_file or len(args.sizes) != 1:
        sys.exit("bench.py: --late needs T > 0, --state-file and one size (--sizes N)")
    size = args.sizes[0]
    cfg = single_run_config(args, size, late=args.late, state_file=str(Path(args.state_file).resolve()),
                            rounds=args.repeat)
    r = run_config(cfg)
    if "error" in r:
        sys.exit(f"bench.py --late: {r['error']}")
    print(f"{r['particles']} particles, the state at t = {r['state_t']:.4g} s "
          f"({'made now' if r['state_made'] else 'loaded'}: {args.state_file}), {args.steps} steps per round")
    print(f"{'round':>5} {'ms/step':>8} {'PPE it':>7} {'nbr':>6} {'expl':>6} {'asm':>6} {'solve':>7} {'proj':>6}")
    for k, w in enumerate(r["rounds_measured"]):
        p = w["phases_ms"]
        print(f"{k:>5} {w['ms_per_step']:>8.2f} {w['ppe_iterations']:>7.1f} {phase_cells(p)}")
    write_json(Path(args.json).with_name("bench_late.json"), r)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 80000])
    ap.add_argument("--schemes", nargs="+", default=["cmps-hs", "standard"])
    ap.add_argument("--solvers", nargs="+", default=["pcg", "direct"])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tolerance", type=float, default=1e-8)
    ap.add_argument("--precisions", nargs="+", default=["f64"], help="f64 and/or f32 (each in its own process)")
    ap.add_argument("--repeat", type=int, default=1, help="run each configuration this many times, interleaved")
    ap.add_argument("--profile", action="store_true",
                    help="also run the steps under Taichi's kernel profiler: tasks (parallel loops) per step by kernel")
    ap.add_argument("--gpu-paths", action="store_true",
                    help="run the GPU code paths on this arch (parallel sorts, parallel PCG, one status read per step)")
    ap.add_argument("--set", action="append", default=[], help="extra case override KEY=VALUE (repeatable)")
    ap.add_argument("--precision-race", action="store_true",
                    help="f64 against f32 in one process, --repeat rounds of alternating blocks")
    ap.add_argument("--tolerance-f32", type=float, default=None,
                    help="PPE tolerance of the f32 blocks (default: --tolerance; f32 converges to 1e-8 too)")
    ap.add_argument("--quick", action="store_true", help="sizes 5000 and 9000, pcg only")
    ap.add_argument("--max-direct", type=int, default=20000, help="skip the direct solver above this size")
    ap.add_argument("--dem", action="store_true", help="run the DEM benchmark instead")
    ap.add_argument("--coupled", action="store_true", help="run the coupled benchmark (Zhang case) instead")
    ap.add_argument("--run-to", type=float, default=None, metavar="T",
                    help="run the dam break from the start to t = T s, timed by windows of simulated time")
    ap.add_argument("--windows", type=int, default=10, help="--run-to: windows of simulated time")
    ap.add_argument("--late", type=float, default=None, metavar="T",
                    help="time --steps steps from a saved state at t = T s (--state-file; made if missing)")
    ap.add_argument("--state-file", default=None, help="--late: the saved state (.npz)")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench.json"))
    args = ap.parse_args()
    if args.worker:
        cfg = json.loads(args.worker)
        if "late" in cfg:
            print(json.dumps(worker_late(cfg)))
        elif "run_to" in cfg:
            print(json.dumps(worker_run_to(cfg)))
        elif "rounds" in cfg:
            print(json.dumps(worker_precision(cfg)))
        else:
            print(json.dumps(worker_coupled(cfg) if "model" in cfg else worker(cfg)))
        return
    if args.precision_race:
        for size in args.sizes:
            r = run_config(precision_config(size, rounds=args.repeat, threads=args.threads, steps=args.steps,
                                            warmup=args.warmup, tolerance_f64=args.tolerance,
                                            tolerance_f32=args.tolerance_f32 or args.tolerance))
            print(json.dumps(r), flush=True)
            write_json(Path(args.json).with_name(f"bench_precision_{size}.json"), r, announce=False)
        return
    if args.run_to is not None:
        run_to(args)
        return
    if args.late is not None:
        late(args)
        return
    if args.coupled:
        rows = []
        print(f"{'l0 mm':>6} {'model':>15} {'N':>6} {'solid':>5} {'ms/step':>8} {'p-steps/s':>10} {'fluid ms':>8} "
              f"{'coupl ms':>8} {'DEM ms':>7} {'coupl/fluid':>11} {'DEM sub':>7}", flush=True)
        for spacing in (0.0025, 0.00125):
            for model in ("none", "two_fluid", "overlap_single", "overlap_mixed"):
                r = run_config({"spacing": spacing, "model": model, "threads": args.threads,
                                "steps": args.steps, "warmup": args.warmup})
                rows.append(r)
                if "error" in r:
                    print(f"{spacing * 1e3:>6.2f} {model:>15} ERROR {r['error']}", flush=True)
                    continue
                print(f"{spacing * 1e3:>6.2f} {model:>15} {r['particles']:>6} {r['solid_particles']:>5} "
                      f"{r['ms_per_step']:>8.2f} {r['particle_steps_per_s']:>10.0f} {r['fluid_ms']:>8.2f} "
                      f"{r['coupling_ms']:>8.2f} {r['dem_ms']:>7.2f} {100 * r['coupling_share_of_fluid_step']:>10.1f}% "
                      f"{r['dem_substeps_per_step']:>7.0f}", flush=True)
        write_json(Path(args.json).with_name("bench_coupled.json"), {"rows": rows})
        return
    if args.dem:
        from tools import bench_dem
        sys.argv = [sys.argv[0], "--json", str(Path(args.json).with_name("bench_dem.json"))]
        bench_dem.main()
        return
    if args.quick:
        args.sizes, args.solvers = [5000, 9000], ["pcg"]
    rows = []
    for size in args.sizes:
        for scheme in args.schemes:
            for solver in args.solvers:
                if solver == "direct" and size > args.max_direct:
                    continue
                for rep in range(args.repeat):
                    for precision in args.precisions:   # interleaved: f64, f32, f64, f32, ...
                        direct = solver == "direct"
                        cfg = fluid_config(size, scheme=scheme, solver=solver,
                                           steps=max(5, args.steps // 5) if direct else args.steps,
                                           warmup=5 if direct else args.warmup, threads=args.threads,
                                           tolerance=args.tolerance, precision=precision, repeat=rep,
                                           profile=args.profile, sets=args.set, gpu_paths=args.gpu_paths)
                        if not rows:
                            print(HEADER, flush=True)
                        r = run_config(cfg)
                        rows.append(r)
                        print(format_row(r), flush=True)
                        if args.profile and "error" not in r:
                            print("   launches per step:", {k: round(v, 2) for k, v in r["launches"].items()})
                            print(f"   host reads per step: {r['host_reads_per_step']:.2f}")
                            print("   tasks per step (profiler):",
                                  {k: (round(v["tasks_per_step"], 1), round(v["ms_per_step"], 3))
                                   for k, v in list(r["profile"].items())[:25]}, flush=True)
    exps = scaling_exponent(rows)
    print("cost per step ~ N^k:", {k: round(v, 2) for k, v in exps.items()})
    write_json(args.json, {"rows": rows, "scaling_exponent": exps})


if __name__ == "__main__":
    main()
