#!/usr/bin/env python3
"""Cost of a bed of grains: the coupled step of cases/bedload_channel.yaml (1,000 grains under 30,720 liquid
particles in a periodic channel) against the same liquid without grains, per coupling model, and the DEM alone
by the number of bodies (tools/bench_dem.py, to 20,000).

    python -m tools.bench_bed [--models overlap_mixed ...] [--steps 30] [--warmup 20] [--tiles 2]
                              [--dem-sizes 1000 ... 20000]

``--tiles 2`` repeats the channel along x: 2,000 grains under 61,440 liquid particles; ``--no-closure`` runs the
liquid without its mixing-length closure (its cost is the difference).

Each configuration runs in its own process: ``--warmup`` steps from the start (the damped settling) compile and
warm up, then ``--steps`` steps are timed (ms per step, split into the liquid, the coupling and the DEM by
``Simulation.phase_time``). "ratio" is the coupled step over the liquid-only step of the same run of this tool.
Prints a table and one JSON line per row (``--json`` writes them all).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "bedload_channel.yaml"


def tile_channel(data: dict, tiles: int, tmp: str) -> None:
    """The case ``data`` widened ``tiles`` times along x, its bed file repeated (written under ``tmp``)."""
    import numpy as np

    from taichi_mps.geometry import read_bed_file
    from tools.bed_file import write_bed_file
    W = float(data["domain"]["tank"]["width"])
    data["domain"]["tank"]["width"] = tiles * W
    data["fluid"]["blocks"][0]["x"] = [0.0, tiles * W]
    entry = data["solids"]["cylinders"][0]
    bed = read_bed_file(CASE.parent / entry["file"])
    path = Path(tmp) / f"bed_x{tiles}.csv"
    write_bed_file(path, np.concatenate([bed + np.array([k * W, 0.0, 0.0]) for k in range(tiles)]))
    entry["file"] = str(path)


def worker(cfg: dict) -> dict:
    """One configuration: model 'none' is the liquid alone (solids and coupling removed)."""
    import yaml

    from taichi_mps.config import case_from_dict
    from taichi_mps.simulation import Simulation
    from tools.bench import timed_steps

    data = yaml.safe_load(CASE.read_text())
    data["backend"]["threads"] = cfg["threads"]
    if not cfg.get("closure", True):
        data["fluid"].pop("turbulence", None)
    tiles = cfg.get("tiles", 1)
    if tiles > 1:   # the channel repeated along x: tiles x the grains and the liquid
        tile_channel(data, tiles, cfg["tmp"])
    if cfg["model"] == "none":
        data.pop("solids")
        data.pop("coupling")
    else:
        data["coupling"]["model"] = cfg["model"]
    t0 = time.perf_counter()
    sim = Simulation(case_from_dict(data, base_dir=CASE.parent))
    init_s = time.perf_counter() - t0
    n = cfg["steps"]
    wall, ph, fluid = timed_steps(sim, cfg["warmup"], n)
    return {**cfg, "bodies": sim.dem.n if sim.dem is not None else 0, "fluid_particles": sim.num_fluid,
            "ms_per_step": wall / n * 1e3, "fluid_ms": fluid, "coupling_ms": ph.get("coupling", 0.0),
            "dem_ms": ph.get("dem", 0.0), "init_s": init_s,
            "dem_substeps_per_step": sim.dem.substeps_done / sim.steps if sim.dem is not None else 0.0}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["overlap_mixed", "overlap_single", "two_fluid"])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tiles", type=int, default=1, help="repeat the channel (its grains and liquid) along x")
    ap.add_argument("--no-closure", action="store_true", help="the liquid without its mixing-length closure")
    ap.add_argument("--dem-sizes", nargs="*", type=int, default=[1000, 2000, 5000, 10000, 20000])
    ap.add_argument("--dem-steps", type=int, default=100)
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    rows = []
    tmp = tempfile.mkdtemp(prefix="bench_bed_")
    for model in ["none"] + list(args.models):
        cfg = {"model": model, "steps": args.steps, "warmup": args.warmup, "threads": args.threads,
               "tiles": args.tiles, "tmp": tmp, "closure": not args.no_closure}
        out = subprocess.run([sys.executable, "-m", "tools.bench_bed", "--worker", json.dumps(cfg)], cwd=ROOT,
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["ms_per_step"]
    print(f"\n{'model':<16} {'bodies':>6} {'ms/step':>8} {'ratio':>6} {'liquid':>7} {'coupling':>8} {'DEM':>6} "
          f"{'substeps':>8}")
    for r in rows:
        print(f"{r['model']:<16} {r['bodies']:>6} {r['ms_per_step']:>8.1f} {r['ms_per_step'] / base:>6.2f} "
              f"{r['fluid_ms']:>7.1f} {r['coupling_ms']:>8.1f} {r['dem_ms']:>6.1f} {r['dem_substeps_per_step']:>8.1f}")
    dem_rows = []
    if args.dem_sizes:
        from tools import bench_dem
        dem_rows = bench_dem.run(sizes=args.dem_sizes, steps=args.dem_steps)
        print()
        print(bench_dem.table(dem_rows))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"coupled": rows, "dem": dem_rows}, indent=1))


if __name__ == "__main__":
    main()
