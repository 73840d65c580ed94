#!/usr/bin/env python3
"""The deep-column divergence of CMPS-HS (docs/validation.md "Stability map", "Resolution of a deep column").

    python -m tools.deep_column --l0 0.004 0.0025 0.002 0.0016 --T 0.3                 # default, a few minutes
    python -m tools.deep_column --l0 0.0016 --T 0.3 --mps gradient_background=smoothed
    python -m tools.deep_column --plot out/deep_column/default.json out/deep_column/smoothed.json

Runs `cases/dam_break.yaml` (column 0.146 x 0.292 m) at each l0, one thread, the steps landing on the 0.01 s output
times as `taichi-mps run` does (the divergence time is chaotic: other steps give other times), and records every
step: t, dt, PPE iterations, the largest and the mean fluid pressure, and the step-to-step alternation of the
pressure, |p(n+1) - 2 p(n) + p(n-1)| / 4 in rho g H (the amplitude of a +-A alternation), RMS over the fluid within
2.1 l0 of a wall and over the rest. Writes one JSON per call (--json); --plot draws the near-wall alternation
against t, one panel per JSON file.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def run(l0: float, T: float, overrides: list[str]) -> dict:
    from taichi_mps.config import load_case
    from taichi_mps.geometry import FLUID
    from taichi_mps.run.runner import next_output_time
    from taichi_mps.simulation import Simulation, SimulationDiverged

    case = load_case(ROOT / "cases" / "dam_break.yaml",
                     [f"domain.particle_spacing={l0}", f"time.end={T}", "backend.threads=1",
                      "output.frames.enabled=false", "output.vtu=false"] + [f"mps.{o}" for o in overrides])
    sim = Simulation(case)
    ps = sim.ps
    fluid = ps.type.to_numpy() == FLUID
    W = case.domain.tank.width
    rgH = case.fluid.density * 9.81 * max(b.y[1] for b in case.fluid.blocks)
    last, rows, status, w0 = [], [], "ok", time.perf_counter()
    try:
        while sim.t < T - 1e-12:
            sim.step(next_output_time(sim.t, 0.01, T))
            p = ps.pressure.to_numpy()
            x = ps.pos.to_numpy() / l0
            last = (last + [p])[-3:]
            near = fluid & ((x[:, 0] < 2.1) | (x[:, 1] < 2.1) | (x[:, 0] > W / l0 - 2.1))
            row = [sim.t, sim.dt, sim.last_ppe[0], p[fluid].max() / rgH, p[fluid].mean() / rgH, None, None]
            if len(last) == 3:
                a = np.abs(last[2] - 2.0 * last[1] + last[0]) / 4.0 / rgH
                row[5] = float(np.sqrt(np.mean(a[near] ** 2)))
                row[6] = float(np.sqrt(np.mean(a[fluid & ~near] ** 2)))
            rows.append(row)
    except SimulationDiverged as e:
        status = str(e)
    return {"l0": l0, "H_over_l0": 0.292 / l0, "mps": overrides, "steps": sim.steps, "t": sim.t, "status": status,
            "wall_s": time.perf_counter() - w0,
            "columns": ["t", "dt", "ppe_iterations", "max_p", "mean_p", "alternation_near_wall", "alternation_rest"],
            "rows": rows}


def plot(files: list[str], out: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(files), figsize=(6 * len(files), 4.2), sharey=True, squeeze=False)
    for ax, fn in zip(axes[0], files):
        runs = json.loads(Path(fn).read_text())
        for r in sorted(runs, key=lambda r: -r["l0"]):
            a = np.array([[row[0], np.nan if row[5] is None else row[5]] for row in r["rows"]])
            k = 20   # 20-step running RMS
            smooth = np.sqrt(np.convolve(np.nan_to_num(a[:, 1]) ** 2, np.ones(k) / k, mode="same"))
            tail = "" if r["status"] == "ok" else f", diverged {r['t']:.3f} s"
            ax.semilogy(a[:, 0], smooth, label=f"l0 = {r['l0'] * 1e3:g} mm (H/l0 = {r['H_over_l0']:.0f}){tail}")
        ax.set_title(" ".join(runs[0]["mps"]) or "default")
        ax.set_xlabel("t [s]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("near-wall step-to-step alternation of p, RMS [rho g H]")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--l0", type=float, nargs="+", default=[0.004, 0.0032, 0.0025, 0.002, 0.0016, 0.00125])
    ap.add_argument("--T", type=float, default=0.3, help="end time [s]")
    ap.add_argument("--mps", nargs="*", default=[], metavar="KEY=VALUE",
                    help="mps settings, e.g. gradient_background=smoothed")
    ap.add_argument("--json", default=None, help="default: out/deep_column/<mps settings or 'default'>.json")
    ap.add_argument("--plot", nargs="+", default=None, metavar="JSON", help="plot these files instead of running")
    ap.add_argument("--figure", default=str(ROOT / "out" / "deep_column" / "alternation.png"))
    args = ap.parse_args()
    if args.plot:
        Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        return plot(args.plot, args.figure)
    name = "_".join(args.mps).replace("=", "-") or "default"
    path = Path(args.json or ROOT / "out" / "deep_column" / f"{name}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    runs = []
    for l0 in args.l0:
        r = run(l0, args.T, args.mps)
        runs.append(r)
        print(f"l0 = {l0:g} m (H/l0 = {r['H_over_l0']:.0f}): {r['steps']} steps to t = {r['t']:.4f} s, "
              f"{r['wall_s']:.0f} s wall; {r['status'][:100]}", flush=True)
        path.write_text(json.dumps(runs))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
