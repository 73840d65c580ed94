#!/usr/bin/env python
"""DEM benchmark: cost per sub-step and contacts per second for 100, 1,000 and 10,000 cylinders.

Scene: D = 1 cm aluminium disks (rho 2700) in a staggered (hexagonal) packing, neighbours touching, in a
box just wide enough, compressing under gravity with small random velocities (1 cm/s), default contact
parameters (k_n = 1e5 N/m). After a warm-up (compilation plus WARMUP_SUBSTEPS sub-steps, by which time
gravity has loaded the packing: about 1.8-2.2 contacts per disk, i.e. 4 touching neighbours each)
``steps`` sub-steps are timed between ti.sync() calls. "contacts" counts the disk-disk pairs plus
disk-wall contacts with overlap > 0 (mean of the counts before and after the timed run); contacts/s =
contacts * sub-steps / time. ns per body-sub-step would stay flat for a purely linear cost (on the
2-core dev VM it rises ~1.5x from 1,000 to 10,000 bodies as the data leaves the caches).

    .venv/bin/python -m tools.bench_dem [--sizes 100 1000 10000] [--steps 200] [--json out/bench_dem.json]

``run(sizes, steps)`` returns the rows as a list of dicts (tools/bench.py calls it).
"""
import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402
import taichi as ti  # noqa: E402

from taichi_mps.backend import init_taichi  # noqa: E402
from taichi_mps.config import case_from_dict  # noqa: E402

WARMUP_SUBSTEPS = 300
D = 0.01


def packing_case(n: int, precision: str = "f64"):
    """n disks in a staggered packing (rows of ncol, the last one partial) in a tight box."""
    ncol = max(1, int(math.ceil(math.sqrt(n))))
    full, rest = divmod(n, ncol)
    rows = [ncol] * full + ([rest] if rest else [])
    s = D
    width = (ncol + 0.5) * s + 0.1 * D
    height = len(rows) * s * math.sqrt(3.0) / 2.0 + 2.0 * D
    return case_from_dict({
        "name": f"bench_dem_{n}",
        "backend": {"arch": "cpu", "precision": precision},
        "domain": {"tank": {"width": width, "height": height}, "particle_spacing": min(width, height) / 8},
        "time": {"end": 1.0},
        "solids": {"density": 2700.0, "cylinders": [{"stack": {
            "origin": [0.0, 0.0], "diameter": D, "rows": rows, "staggered": True, "spacing": s}}]},
    })


def bench_one(n: int, steps: int, mode: str = "auto", precision: str = "f64") -> dict:
    from taichi_mps.solids.dem import DEM

    case = packing_case(n, precision)
    dem = DEM(case, mode=mode)
    assert dem.num_bodies == n
    rng = np.random.default_rng(0)
    dem.vel.from_numpy(rng.normal(0.0, 0.01, (n, 2)).astype(dem.pos.to_numpy().dtype))
    h = dem.dt_dem
    t0 = time.perf_counter()
    dem.advance(0.0, WARMUP_SUBSTEPS * h)
    ti.sync()
    warm = time.perf_counter() - t0
    c0 = dem.contact_counts()
    t = WARMUP_SUBSTEPS * h
    t1 = time.perf_counter()
    dem.advance(t, steps * h)
    ti.sync()
    el = time.perf_counter() - t1
    c1 = dem.contact_counts()
    contacts = 0.5 * (c0["pairs"] + c0["walls"] + c1["pairs"] + c1["walls"])
    return {"bodies": n, "mode": dem.mode, "substeps": steps, "dt_dem": h,
            "time_per_substep_us": el / steps * 1e6,
            "ns_per_body_substep": el / steps / n * 1e9,
            "contacts": contacts, "contacts_per_body": contacts / n,
            "contacts_per_s": contacts * steps / el,
            "overflow": c1["overflow"], "max_overlap": dem.max_overlap(t + steps * h),
            "warmup_s": warm}


def run(sizes=(100, 1000, 10000), steps=200, modes=("auto",), arch="cpu", precision="f64",
        threads=None, init=True) -> list[dict]:
    """Benchmark each size (and mode: 'auto', 'fused', 'parallel'); returns one dict per run."""
    if init:
        init_taichi(arch, precision, threads)
    rows = []
    for n in sizes:
        for mode in modes:
            row = bench_one(int(n), int(steps), mode, precision)
            row.update(arch=arch, precision=precision, threads=threads)
            rows.append(row)
    return rows


def table(rows) -> str:
    head = (f"{'bodies':>7} {'mode':>8} {'substeps':>8} {'us/substep':>11} {'ns/body/sub':>11} "
            f"{'contacts':>9} {'contacts/s':>11} {'overlap/D':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['bodies']:>7} {r['mode']:>8} {r['substeps']:>8} {r['time_per_substep_us']:>11.1f} "
                     f"{r['ns_per_body_substep']:>11.1f} {r['contacts']:>9.0f} {r['contacts_per_s']:>11.3g} "
                     f"{r['max_overlap']:>9.4f}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--steps", type=int, default=200, help="timed sub-steps per size")
    ap.add_argument("--modes", nargs="+", default=["auto"], choices=["auto", "fused", "parallel"])
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan"])
    ap.add_argument("--precision", default="f64", choices=["f32", "f64"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default="out/bench_dem.json")
    a = ap.parse_args(argv)
    rows = run(a.sizes, a.steps, a.modes, a.arch, a.precision, a.threads)
    print(table(rows))
    out = {"benchmark": "dem", "taichi": ".".join(map(str, ti.__version__)), "python": platform.python_version(),
           "machine": platform.machine(), "cpu_count": os.cpu_count(), "rows": rows}
    p = Path(a.json)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
