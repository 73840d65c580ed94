#!/usr/bin/env python3
"""The pressure-operator cures on the still column: floor scatter, step-to-step std, wall-row bias.

    python tools/bench_pressure.py                                  # every variant, widths 0.09 0.1
    python tools/bench_pressure.py --variants base kappa --widths 0.1 --threads 1
    python tools/bench_pressure.py --front --variants base kappa     # Martin & Moyce front at a/20 instead
    python tools/bench_pressure.py --misflags --variants base surface-count surface-asym   # dam-break p = 0 flags

A variant is a name from VARIANTS (mps keys over the default cmps-hs scheme). Columns: mean of
p / (rho g (H - y)) along the floor, its spatial scatter (noise), the time std of each floor particle's
pressure in rho g H (step_std), the bias of the floor fluid row and wall rows 1 and 2 against the hydrostatic
line through the column's own surface, kinetic energy [J/m]. Writes JSON (--json).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))   # operator_checks.py: the measurements the tests make
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

OLD = {"surface_detection": "density"}   # the free-surface test before the pressure-operator cures (n* alone)
VARIANTS = {   # mps keys over the defaults (cmps-hs)
    "base": OLD,                               # cmps-hs as before the pressure-operator cures
    "standard": {"scheme": "standard"},
    "standard+count": {"scheme": "standard", "surface_detection": "count"},
    "kappa": {**OLD, "hs_kappa": True},
    "ecs": {**OLD, "source_correction": "ecs"},
    "gc": {**OLD, "gradient_correction": True},
    "std-grad": {**OLD, "gradient": "standard"},
    "std-grad+gc": {**OLD, "gradient": "standard", "gradient_correction": True},
    "consistent": {**OLD, "gradient": "consistent"},
    "wall": {**OLD, "wall_pressure": "extrapolate"},
    "kappa+wall": {**OLD, "hs_kappa": True, "wall_pressure": "extrapolate"},
    "count": {"surface_detection": "count"},
    "asymmetry": {"surface_detection": "asymmetry"},   # the new default
    "count+kappa": {"surface_detection": "count", "hs_kappa": True},
    "count+ecs": {"surface_detection": "count", "source_correction": "ecs"},
    "count+wall": {"surface_detection": "count", "wall_pressure": "extrapolate"},
    "count+kappa+wall": {"surface_detection": "count", "hs_kappa": True, "wall_pressure": "extrapolate"},
    "count+std-grad": {"surface_detection": "count", "gradient": "standard"},
    "asymmetry+std-grad": {"surface_detection": "asymmetry", "gradient": "standard"},
    "asymmetry+smoothed": {"surface_detection": "asymmetry", "gradient_background": "smoothed"},   # deep columns
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=float, nargs="+", default=[0.09, 0.1])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--T", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--front", action="store_true",
                    help="Martin & Moyce surge front at a/20 (RMS vs experiment and vs the base variant)")
    ap.add_argument("--misflags", action="store_true",
                    help="dam break a/20: surface particles (p = 0) with a full, symmetric neighbourhood")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_pressure.json"))
    args = ap.parse_args()
    if args.front or args.misflags:
        return dam_break(args)
    from taichi_mps.backend import init_taichi
    from taichi_mps.validation import still_column

    init_taichi("cpu", "f64", args.threads)
    rows = []
    print(f"{'variant':>24} {'width':>6} {'mean':>7} {'noise':>7} {'step_std':>8} {'floor':>7} {'wall1':>7} "
          f"{'wall2':>7} {'kinetic':>9}", flush=True)
    for v in args.variants:
        for w in args.widths:
            try:
                r = still_column({**VARIANTS[v], "pressure_solver": {}}, width=w, T=args.T)
            except Exception as e:   # a variant that blows up is a result too
                print(f"{v:>24} {w:>6.3f} failed: {e}", flush=True)
                rows.append({"variant": v, "width": w, "failed": str(e)})
                continue
            rows.append({"variant": v, "width": w, **r})
            b = r["row_bias"]
            print(f"{v:>24} {w:>6.3f} {r['mean']:>7.4f} {r['noise']:>7.4f} {r['step_std']:>8.4f} "
                  f"{b['fluid_floor']:>+7.3f} {b['wall_1']:>+7.3f} {b['wall_2']:>+7.3f} {r['kinetic']:>9.2e}",
                  flush=True)
    print("\nmeans over widths:")
    for v in args.variants:
        sel = [r for r in rows if r["variant"] == v and "failed" not in r]
        if sel:
            print(f"{v:>24}  noise {np.mean([r['noise'] for r in sel]):.4f}  step_std "
                  f"{np.mean([r['step_std'] for r in sel]):.4f}  floor bias "
                  f"{np.mean([r['row_bias']['fluid_floor'] for r in sel]):+.3f}  kinetic "
                  f"{np.mean([r['kinetic'] for r in sel]):.2e}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.json}")


def dam_break(args):
    from taichi_mps.backend import init_taichi
    from operator_checks import dam_break_misflags

    from taichi_mps.io.analysis import rms_rel
    from taichi_mps.data import read_martin_moyce
    from taichi_mps.validation import surge_front

    init_taichi("cpu", "f64", args.threads)
    rows = []
    if args.misflags:
        times = (0.05, 0.1, 0.15, 0.2, 0.25)
        print(f"{'variant':>24}  flagged / with a full, symmetric neighbourhood at t = {times} s", flush=True)
        for v in args.variants:
            try:
                m = dam_break_misflags(20, times, {**VARIANTS[v]}, threads=args.threads)
            except Exception as e:
                print(f"{v:>24} failed: {e}", flush=True)
                continue
            rows.append({"variant": v, "misflags": m})
            print(f"{v:>24}  " + "  ".join(f"{r['flagged']}/{r['full']}" for r in m), flush=True)
    if args.front:
        T, Zref = read_martin_moyce()
        T, Zref = T[T <= 3.5], Zref[T <= 3.5]
        print(f"{'variant':>24} {'RMS vs exp':>10}  Z(T)", flush=True)
        for v in args.variants:
            try:
                Z = surge_front(0.05, 20, T, {**VARIANTS[v]}, threads=args.threads)
            except Exception as e:
                print(f"{v:>24} failed: {e}", flush=True)
                continue
            rows.append({"variant": v, "Z": Z.tolist(), "rms_rel_vs_experiment": rms_rel(Z, Zref)})
            print(f"{v:>24} {rms_rel(Z, Zref):>10.4f}  " + " ".join(f"{z:.3f}" for z in Z), flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
