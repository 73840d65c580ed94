#!/usr/bin/env python3
"""Accuracy against cost: the Martin & Moyce dam break at several resolutions and schemes.

    python -m tools.bench_accuracy                       # a/l0 = 10, 20, 40; both schemes (a few minutes)
    python -m tools.bench_accuracy --n 10 20 40 80 --schemes cmps-hs
    python -m tools.bench_accuracy --n 20 40 --schemes cmps-hs --mps gradient_background=smoothed

Column a x 2a (a = 0.05 m) against the left wall of a 5a x 2.4a tank. For each run: the surge front
Z = z/a at the experiment's times T = t sqrt(2g/a) <= 3.5, the relative RMS error against
the Martin & Moyce (1952) data shipped in taichi_mps/data/, the RMS difference to the finest run of the same scheme
(self-convergence), wall time and steps. Prints a table, writes JSON (--json).
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def front(n: int, scheme: str, T_samples, a: float = 0.05, threads: int = 2, tolerance: float = 1e-8,
          precision: str = "f64", mps: dict | None = None):
    """Front Z(T) at l0 = a/n (taichi_mps.validation.surge_front), wall time, steps, particles."""
    from taichi_mps.backend import init_taichi
    from taichi_mps.validation import surge_front

    init_taichi("cpu", precision, threads)
    t0 = time.perf_counter()
    Z, sim = surge_front(a, n, T_samples, {"scheme": scheme, "pressure_solver": {"tolerance": tolerance}, **(mps or {})},
                         threads=threads, return_sim=True, precision=precision)
    return Z, time.perf_counter() - t0, sim.steps, sim.ps.n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10, 20, 40], help="a / l0")
    ap.add_argument("--schemes", nargs="+", default=["cmps-hs", "standard"])
    ap.add_argument("--tolerance", type=float, default=1e-8)
    ap.add_argument("--precisions", nargs="+", default=["f64"], help="f64 and/or f32")
    ap.add_argument("--mps", nargs="*", default=[], metavar="KEY=VALUE",
                    help="extra mps settings for every run (YAML values), e.g. gradient_background=smoothed")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_accuracy.json"))
    args = ap.parse_args()
    import yaml
    extra = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.mps)}
    from taichi_mps.io.analysis import rms_rel
    from taichi_mps.data import read_martin_moyce

    T, Zref = read_martin_moyce()
    m = T <= 3.5
    T, Zref = T[m], Zref[m]
    rows = []
    print(f"{'scheme':>8} {'prec':>4} {'a/l0':>5} {'N':>6} {'steps':>6} {'wall s':>7} {'RMS vs exp':>10} "
          f"{'RMS vs finest':>13}  Z(T)")
    for scheme, precision in itertools.product(args.schemes, args.precisions):
        runs = []
        for n in sorted(args.n):
            Z, wall, steps, N = front(n, scheme, T, tolerance=args.tolerance, precision=precision, mps=extra,
                                      threads=args.threads)
            runs.append({"scheme": scheme, "mps": extra, "precision": precision, "a_over_l0": n, "particles": N, "steps": steps,
                         "wall_s": wall, "Z": Z.tolist(), "rms_rel_vs_experiment": rms_rel(Z, Zref)})
        finest = np.array(runs[-1]["Z"])
        for r in runs:
            r["rms_rel_vs_finest"] = rms_rel(r["Z"], finest)
            print(f"{scheme:>8} {precision:>4} {r['a_over_l0']:>5} {r['particles']:>6} {r['steps']:>6} {r['wall_s']:>7.1f} "
                  f"{r['rms_rel_vs_experiment']:>10.4f} {r['rms_rel_vs_finest']:>13.4f}  "
                  + " ".join(f"{z:.3f}" for z in r["Z"]))
        rows += runs
    print("experiment Z(T):", " ".join(f"{z:.3f}" for z in Zref), "at T =", " ".join(f"{t:.3f}" for t in T))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"T": T.tolist(), "Z_experiment": Zref.tolist(), "runs": rows}, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
