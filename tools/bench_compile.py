#!/usr/bin/env python3
"""Compile time by kernel: a case built and stepped in a fresh process with an empty Taichi offline cache (what CI
and a first run see), or with a warm one (``--warm``: the cache of the previous run of this tool).

    python -m tools.bench_compile                                  # cases/dam_break.yaml, 3 steps, optimised build
    python -m tools.bench_compile --case cases/dam_break_cylinders.yaml --set coupling.model=overlap_mixed
    python -m tools.bench_compile --fast                           # TAICHI_MPS_FAST_COMPILE=1, as the test suite
    PYTHONPATH=/path/to/other/checkout python -m tools.bench_compile   # another version of the package

Every kernel call that compiles a new instance (or loads it from the cache) is timed, Taichi's own field copies
(from_numpy, to_numpy, fill) included; the steps and ``Simulation.state_numpy`` run once. Prints seconds and
instances per kernel, the total, and writes JSON (``--json``). Compile times on shared machines drift: compare
versions in interleaved runs.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(cfg: dict) -> dict:
    from taichi.lang import kernel_impl

    import taichi_mps
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    stats = defaultdict(lambda: [0, 0.0])
    call = kernel_impl.Kernel.__call__

    def timed(self, *args, **kwargs):
        before = len(self.compiled_kernels)
        t0 = time.perf_counter()
        out = call(self, *args, **kwargs)
        if len(self.compiled_kernels) > before:
            s = stats[self.func.__qualname__]
            s[0] += 1
            s[1] += time.perf_counter() - t0
        return out

    kernel_impl.Kernel.__call__ = timed
    t0 = time.perf_counter()
    sim = Simulation(load_case(cfg["case"], [f"backend.threads={cfg['threads']}"] + cfg["set"]))
    t1 = time.perf_counter()
    for _ in range(cfg["steps"]):
        sim.step()
    sim.state_numpy()
    t2 = time.perf_counter()
    kernels = sorted(({"kernel": k, "instances": n, "s": s} for k, (n, s) in stats.items()), key=lambda r: -r["s"])
    return {"case": cfg["case"], "set": cfg["set"], "fast": cfg["fast"], "warm": cfg["warm"], "init_s": t1 - t0,
            "steps_s": t2 - t1, "compile_s": sum(r["s"] for r in kernels),
            "instances": sum(r["instances"] for r in kernels), "kernels": kernels,
            "package": str(Path(taichi_mps.__file__).parent)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--case", default=str(ROOT / "cases" / "dam_break.yaml"))
    ap.add_argument("--set", action="append", default=[], help="case override KEY=VALUE (repeatable)")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fast", action="store_true", help="TAICHI_MPS_FAST_COMPILE=1 (the test suite's build)")
    ap.add_argument("--warm", action="store_true", help="reuse the offline cache of the last run of this tool")
    ap.add_argument("--top", type=int, default=15, help="kernels listed")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_compile.json"))
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    cache = Path(tempfile.gettempdir()) / "taichi_mps_bench_compile_cache"
    if not args.warm and cache.exists():
        shutil.rmtree(cache)
    cfg = {"case": str(Path(args.case).resolve()), "set": args.set, "steps": args.steps, "threads": args.threads,
           "fast": args.fast, "warm": args.warm}
    env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT)), "TI_SKIP_VERSION_CHECK": "ON",
           "TI_OFFLINE_CACHE_FILE_PATH": str(cache), "TAICHI_MPS_FAST_COMPILE": "1" if args.fast else "0"}
    p = subprocess.run([sys.executable, "-m", "tools.bench_compile", "--worker", json.dumps(cfg)], capture_output=True,
                       text=True, cwd=ROOT, env=env)
    if p.returncode != 0:
        sys.exit(f"the run failed:\n{p.stderr[-2000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"{'s':>7} {'inst':>5}  kernel")
    for k in r["kernels"][:args.top]:
        print(f"{k['s']:7.2f} {k['instances']:5d}  {k['kernel']}")
    print(f"{r['compile_s']:7.2f} {r['instances']:5d}  all ({'warm' if args.warm else 'cold'} cache, "
          f"{'fast' if args.fast else 'optimised'} build; Simulation built in {r['init_s']:.2f} s, "
          f"{args.steps} steps + state in {r['steps_s']:.2f} s)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(r, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
