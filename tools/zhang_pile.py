#!/usr/bin/env python3
"""The forces on the Zhang et al. (2009) cylinder pile (cases/dam_break_cylinders.yaml) and its transport.

    python -m tools.zhang_pile still [--set KEY=VALUE ...]        # gate kept shut: forces on the resting pile
    python -m tools.zhang_pile release [--set KEY=VALUE ...]      # groups, pile pressure and force after release
    python -m tools.zhang_pile snapshots -0.01 0.01 0.03 --png docs/zhang_pile_pressure.png

``still``: the gate never opens (``--frozen``: the disks held where they start); the pile's vertical fluid force
against Archimedes (rho_l g V of the 33 disks) with its step-to-step standard deviation, the floor and contact load
against the submerged weight, the horizontal force against the weight and the largest disk speed, over the last
0.1 s before ``--T`` (default 0.3 s, after the case's settling; ``--set time.start=0`` for none).
``release``: at 0.01 and 0.03 s the mean and least pressure of the liquid within 0.6 D of a disk centre, with
rho g (0.12 m - y) beside it; the groups (a surface gap wider than D starts one), the left / right wall counts
and the mean centre x at 0.1, 0.3 and 0.5 s; the liquid lost; the fluid force on the pile averaged over
(0, 0.1] s. Prints one JSON line. ``snapshots``: the liquid coloured by pressure around the pile.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

D = 0.01   # cylinder diameter of the case [m]


def _sim(overrides: list[str]):
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation
    case = load_case(ROOT / "cases" / "dam_break_cylinders.yaml", overrides + ["output.frames.enabled=false"])
    return case, Simulation(case)


def still(overrides: list[str], T: float = 0.3, frozen: bool = False) -> dict:
    case, sim = _sim(overrides + ["gates[0].open.start=100"])
    if frozen:   # a diagnostic: the disks never move (the DEM is not advanced), the liquid around them does
        sim.dem.advance = lambda t, dt: None
    V = sim.dem.n * math.pi * D * D / 4
    rho_l, rho_s, g = case.fluid.density, case.solids.density, 9.81
    t_end = T
    F, C, speed = [], [], []
    while sim.t < t_end - 1e-12:
        sim.step(t_end)
        if sim.t > t_end - 0.1:
            F.append(sim.coupling.hydro_force.to_numpy().sum(axis=0))
            C.append(sim.dem.force.to_numpy().sum(axis=0))
            speed.append(float(np.hypot(*sim.dem.vel.to_numpy().T).max()))
    Fs = np.array(F)
    F, C = Fs.mean(axis=0), np.mean(C, axis=0)
    return {"overrides": overrides, "vertical_force_over_archimedes": F[1] / (rho_l * g * V),
            "vertical_force_step_std_over_archimedes": float(Fs[:, 1].std()) / (rho_l * g * V),
            "contact_over_submerged_weight": C[1] / ((rho_s - rho_l) * g * V),
            "horizontal_force_over_weight": F[0] / (rho_s * g * V),
            "largest_disk_speed_mm_s": 1000.0 * float(np.max(speed))}


def _pile_pressure(sim) -> tuple[float, float, float]:
    from taichi_mps.geometry import FLUID
    pos, p, typ = sim.ps.pos.to_numpy(), sim.ps.pressure.to_numpy(), sim.ps.type.to_numpy()
    c = sim.dem.pos.to_numpy()
    d = np.min(np.hypot(pos[:, None, 0] - c[None, :, 0], pos[:, None, 1] - c[None, :, 1]), axis=1)
    sel = (typ == FLUID) & (d < 0.6 * D) & (pos[:, 0] < 0.06) & (pos[:, 1] < 0.05)
    return float(p[sel].mean()), float(p[sel].min()), float(np.mean(1000.0 * 9.81 * (0.12 - pos[sel, 1])))


def release(overrides: list[str]) -> dict:
    from taichi_mps.io.analysis import clusters, wall_counts
    case, sim = _sim(overrides)
    W = case.domain.tank.width
    out, F = {"overrides": overrides}, []
    for k in range(1, 51):
        t = 0.01 * k
        sim.advance_to(t)
        F.append(sim.coupling.hydro_force.to_numpy().sum(axis=0))
        if k in (1, 3):
            mean, least, hydro = _pile_pressure(sim)
            out[f"pile_pressure_{t:.2f}"] = {"mean": mean, "min": least, "hydrostatic": hydro}
        if k in (10, 30, 50):
            x = sim.dem.pos.to_numpy()[:, 0]
            left, right = wall_counts(x, W, D)
            out[f"{t:.1f}"] = {"groups": clusters(x, D), "left": left, "right": right,
                               "mean_x": float(x.mean()), "liquid_lost": int(sim.ps.lost[None])}
    out["pile_force_0_0.1"] = np.mean(F[:10], axis=0).tolist()
    return out


def snapshots(overrides: list[str], times: list[float], png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from taichi_mps.geometry import FLUID
    _, sim = _sim(overrides)
    fig, axs = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.6), squeeze=False)
    for ax, t in zip(axs[0], times):
        sim.advance_to(t)
        pos, p, typ = sim.ps.pos.to_numpy(), sim.ps.pressure.to_numpy(), sim.ps.type.to_numpy()
        f = typ == FLUID
        sc = ax.scatter(pos[f, 0], pos[f, 1], c=p[f], s=4, cmap="RdBu_r", vmin=-1500, vmax=1500)
        for (x, y), r in zip(sim.dem.pos.to_numpy(), sim.dem.radius.to_numpy()):
            ax.add_patch(plt.Circle((x, y), r, fill=False, lw=0.5))
        ax.set_xlim(0, 0.1), ax.set_ylim(0, 0.13), ax.set_aspect("equal")
        ax.set_title(f"t = {t:g} s"), ax.set_xlabel("x [m]")
    axs[0][0].set_ylabel("y [m]")
    fig.colorbar(sc, ax=axs[0].tolist(), label="pressure [Pa]")
    fig.savefig(png, dpi=90)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=["still", "release", "snapshots"])
    ap.add_argument("times", nargs="*", type=float, help="snapshots: the times [s]")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a case override")
    ap.add_argument("--png", type=Path, default=Path("zhang_pile_pressure.png"))
    ap.add_argument("--frozen", action="store_true", help="still: hold every disk where it starts (no DEM)")
    ap.add_argument("--T", type=float, default=0.3, help="still: end time [s]; the figures are over its last 0.1 s")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    if a.mode == "snapshots":
        snapshots(a.set, a.times or [-0.01, 0.01, 0.03], a.png)
        return 0
    r = still(a.set, a.T, a.frozen) if a.mode == "still" else release(a.set)
    r["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
