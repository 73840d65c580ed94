#!/usr/bin/env python3
"""The pressure-operator cures of issue 11 on the still column: floor scatter, step-to-step std, wall-row bias.

    python tools/bench_pressure.py                                  # every variant, widths 0.09 0.1
    python tools/bench_pressure.py --variants base kappa --widths 0.1 --threads 1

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
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

VARIANTS = {
    "base": {},
    "standard": {"scheme": "standard"},
    "kappa": {"hs_kappa": True},
    "ecs": {"source_correction": "ecs"},
    "kappa+ecs": {"hs_kappa": True, "source_correction": "ecs"},
    "gc": {"gradient_correction": True},
    "std-grad": {"gradient": "standard"},
    "std-grad+gc": {"gradient": "standard", "gradient_correction": True},
    "consistent": {"gradient": "consistent"},
    "wall": {"wall_pressure": "extrapolate"},
    "ecs+wall": {"source_correction": "ecs", "wall_pressure": "extrapolate"},
    "kappa+consistent": {"hs_kappa": True, "gradient": "consistent"},
    "kappa+wall+consistent": {"hs_kappa": True, "wall_pressure": "extrapolate", "gradient": "consistent"},
    "std-grad+kappa": {"gradient": "standard", "hs_kappa": True},
    "std-grad+kappa+wall": {"gradient": "standard", "hs_kappa": True, "wall_pressure": "extrapolate"},
    "surface-count": {"surface_detection": "count"},
    "surface-asym": {"surface_detection": "asymmetry"},
    "kappa+wall": {"hs_kappa": True, "wall_pressure": "extrapolate"},
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", type=float, nargs="+", default=[0.09, 0.1])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--T", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_pressure.json"))
    args = ap.parse_args()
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


if __name__ == "__main__":
    main()
