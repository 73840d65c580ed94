#!/usr/bin/env python3
"""The two-domain pressure solve alone (taichi_mps/pressure/two_domain.py): one captured dam-break system, solved
again and again from a zero start on two workers and on one core, interleaved.

    python -m tools.bench_solve --sizes 9000 20000 40000 --repeat 30
    PYTHONPATH=/path/to/other/checkout python -m tools.bench_solve ...   # the same, another version of the solver
    python -m tools.bench_solve --sizes 9000 --passes         # + each pass of an iteration alone, ns per row

The dam break of cases/dam_break.yaml at the particle spacing for each total (as tools/bench.py) runs ``--warmup``
steps with ``mps.pressure_solver.workers: 2``; the system of the last step is then solved ``--repeat`` times by
each kernel (``TwoDomainSolve.run``, which leaves the pressure field alone, so every solve starts from the same
zero start and takes the same iterations). Prints ms per solve (minimum and median) per kernel and writes JSON
(``--json``). Each size runs in its own process. Timings on shared machines are noisy: compare versions in
interleaved runs.

``--passes`` also times each pass of a CG iteration alone, on one core, over all the ordered rows of that system
(the kernel's own functions on its own CSR, undeflated): the backward sweep with the direction update
(``backward_direction``), the forward sweep with its product (``forward_product``) and the update (``update``), in
ns per row, best of 3 timings of ``--pass-reps`` passes. The sweeps' time is what the elimination order changes.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def worker(cfg: dict) -> dict:
    import taichi_mps
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation
    from tools.bench import spacing_for

    overrides = [f"domain.particle_spacing={spacing_for(cfg['size'])}", f"backend.threads={cfg['threads']}",
                 "mps.pressure_solver.workers=2"] + cfg["set"]
    sim = Simulation(load_case(ROOT / "cases" / "dam_break.yaml", overrides))
    for _ in range(cfg["warmup"]):
        sim.step()
    solver = sim.solver
    td = solver.two_domain
    times = {"two_workers": [], "one_core": []}
    iterations = None
    for _ in range(cfg["repeat"]):
        for name, two in (("two_workers", 1), ("one_core", 0)):
            t0 = time.perf_counter()
            out = td.run(solver.tolerance, solver.max_iterations, 0, two)
            times[name].append(1e3 * (time.perf_counter() - t0))
            iterations = int(out[0])
    if cfg.get("passes"):
        passes = time_passes(td, solver.ordering.num_ordered[None], cfg["pass_reps"])
    row = {"size": cfg["size"], "particles": sim.fluid.ps.n, "iterations": iterations,
           "deflated": bool(getattr(solver, "deflate", False)), "package": str(Path(taichi_mps.__file__).parent)}
    for name, v in times.items():
        v = sorted(v)
        row[f"{name}_min_ms"] = v[0]
        row[f"{name}_median_ms"] = v[len(v) // 2]
    if cfg.get("passes"):
        row["ns_per_row"] = passes
    return row


def time_passes(td, m: int, reps: int) -> dict:
    """ns per row of each pass of an undeflated iteration on rows [0, m), one core (best of 3 timings of ``reps``)."""
    import taichi as ti

    @ti.kernel
    def backward(reps: ti.i32):
        ti.loop_config(serialize=True)
        for _ in range(reps):
            td.backward_direction(0, 0, m, 0.5, 0)

    @ti.kernel
    def forward(reps: ti.i32) -> ti.f64:
        acc = ti.cast(0.0, ti.f64)
        ti.loop_config(serialize=True)
        for _ in range(reps):
            acc += td.forward_product(0, m, 0)
        return acc

    @ti.kernel
    def update(reps: ti.i32) -> ti.f64:
        acc = ti.cast(0.0, ti.f64)
        ti.loop_config(serialize=True)
        for _ in range(reps):
            acc += td.update(0, m, 1e-12)[0]
        return acc

    out = {}
    for name, kernel in (("backward", backward), ("forward", forward), ("update", update)):
        kernel(1)                                   # compile
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            kernel(reps)
            best = min(best, time.perf_counter() - t0)
        out[name] = 1e9 * best / (reps * m)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--sizes", type=int, nargs="+", default=[9000, 20000, 40000])
    ap.add_argument("--repeat", type=int, default=30, help="solves per kernel")
    ap.add_argument("--warmup", type=int, default=20, help="dam-break steps before the system is captured")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="extra case override KEY=VALUE (repeatable)")
    ap.add_argument("--passes", action="store_true", help="also time each pass of an iteration alone (ns per row)")
    ap.add_argument("--pass-reps", type=int, default=50, help="passes per timing with --passes")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_solve.json"))
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    rows = []
    print(f"{'N':>8} {'it':>4} {'defl':>5} {'2 workers min/med ms':>22} {'1 core min/med ms':>19}")
    for size in args.sizes:
        cfg = {"size": size, "repeat": args.repeat, "warmup": args.warmup, "threads": args.threads, "set": args.set,
               "passes": args.passes, "pass_reps": args.pass_reps}
        env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT))}
        p = subprocess.run([sys.executable, "-m", "tools.bench_solve", "--worker", json.dumps(cfg)],
                           capture_output=True, text=True, cwd=ROOT, env=env)
        if p.returncode != 0:
            sys.exit(f"size {size} failed:\n{p.stderr[-2000:]}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"{r['particles']:>8} {r['iterations']:>4} {str(r['deflated']):>5} "
              f"{r['two_workers_min_ms']:>10.2f} / {r['two_workers_median_ms']:<9.2f} "
              f"{r['one_core_min_ms']:>8.2f} / {r['one_core_median_ms']:<8.2f}", flush=True)
        if args.passes:
            print("   ns per row, one core: " + ", ".join(f"{k} {v:.2f}" for k, v in r["ns_per_row"].items()))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
