#!/usr/bin/env python3
"""Accuracy cost of f32: the still column of taichi_mps.validation.still_column in f64 and f32.

    python tools/bench_precision.py                  # f64 and f32, each to 1e-8 and to 1e-6 (~2 min)
    python tools/bench_precision.py --T 3 --widths 0.08 0.1

Column H = 0.1 m, l0 = 5 mm, CMPS-HS, floor row sampled every step over [1 s, T]: the time mean of
p / (rho g (H - y)) (hydrostatic error = mean - 1), its spatial scatter along the floor (pressure noise) and the
spurious kinetic energy [J/m]. Each precision runs to 1e-8 (the default) and to 1e-6: in f32 the solver's vectors and
sums are f64 (taichi_mps/pressure/wide.py), so it converges to 1e-8 too. Prints a table and writes JSON (--json).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def column(precision: str, tolerance: float, width: float, T: float, threads: int) -> dict:
    from taichi_mps.validation import still_column

    r = still_column({"pressure_solver": {"tolerance": tolerance}}, width=width, T=T,
                     backend={"precision": precision, "threads": threads})
    return {"precision": precision, "tolerance": tolerance, "width": width, "T": T,
            "hydrostatic_error": r["mean"] - 1.0, "noise": r["noise"], "kinetic": r["kinetic"],
            "ppe_iterations": r["ppe_iterations"], "unconverged_steps": r["unconverged_steps"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=float, nargs="+", default=[0.1])
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_precision.json"))
    args = ap.parse_args()
    rows = []
    print(f"{'prec':>4} {'tol':>6} {'width':>6} {'p/p_hyd - 1':>11} {'noise':>7} {'kinetic':>9} {'PPE it':>6} {'unconv':>6}")
    for w in args.widths:
        for prec, tol in (("f64", 1e-8), ("f64", 1e-6), ("f32", 1e-8), ("f32", 1e-6)):
            r = column(prec, tol, w, args.T, args.threads)
            rows.append(r)
            print(f"{prec:>4} {tol:>6.0e} {w:>6.3f} {r['hydrostatic_error']:>11.4f} {r['noise']:>7.4f} "
                  f"{r['kinetic']:>9.2e} {r['ppe_iterations']:>6.1f} {r['unconverged_steps']:>6}", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
