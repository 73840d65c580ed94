"""Checks of a case against what a run can afford, done at validation (no Taichi, no allocation).

* particle count and memory: estimated from the geometry and compared with this machine's memory,
* output count: time.end / output.interval at most MAX_OUTPUTS,
* frame size: each side in [MIN_FRAME_SIDE, MAX_FRAME_SIDE] and the image within memory,
* output.dir not empty,
* the viscous step limit VISCOUS_DT_FACTOR l0^2 / nu not below time.dt_min.
"""
from __future__ import annotations

import math
import os

MAX_OUTPUTS = 100_000
MIN_FRAME_SIDE = 8
MAX_FRAME_SIDE = 8192
# dt <= c l0^2 / nu (explicit viscosity). The forward-Euler bound of the MPS Laplacian on the full
# lattice is 2 / max eigenvalue = 1.0 l0^2 / nu at re = 3.1 l0 (max eigenvalue 2.0 nu / l0^2, the
# checkerboard mode); c = 0.125 keeps a factor 8 for compressed and disordered neighbourhoods.
VISCOUS_DT_FACTOR = 0.125
# Measured peak RSS (f64, CPU, dam break, build + 3 steps): 136 MB at 3.9k particles, 253 MB at 47.8k:
# ~125 MB base and 2.67 kB per particle; the estimate below gives 2.76 kB per particle + 200 MB.
BASE_MEMORY = 200 * 1024 ** 2       # Python, Taichi runtime and LLVM
INDEX_LIMIT = 2 ** 31 - 1           # Taichi fields are indexed with i32


def available_memory() -> int | None:
    """Bytes of memory available to a new process (MemAvailable), or the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _fmt_bytes(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if b < 1000 or unit == "PB":
            return f"{b:.3g} {unit}"
        b /= 1000.0
    return f"{b:.3g} PB"  # pragma: no cover


def estimate(case) -> dict:
    """Particle counts, grid cells and bytes a run of ``case`` allocates (an upper estimate)."""
    d = case.domain
    l0 = d.particle_spacing
    L = d.wall_layers + d.dummy_layers
    nx, ny = round(d.tank.width / l0), round(d.tank.height / l0)
    walls = (nx + 2 * L) * (ny + L) - nx * ny
    gates = sum(L * round(g.height / l0) for g in case.gates)
    out = {"fluid": 0, "walls": walls + gates, "cells": 0, "bytes": BASE_MEMORY + 24 * (walls + gates)}
    if case.fluid is not None:
        fluid = sum(max(0, round((b.x[1] - b.x[0]) / l0)) * max(0, round((b.y[1] - b.y[0]) / l0))
                    for b in case.fluid.blocks)
        n = fluid + walls + gates
        re = case.mps.radius_laplacian
        k = int(1.8 * math.pi * re * re) + 8           # ParticleSystem.max_neighbours
        top = max([d.tank.height] + [g.height for g in case.gates])
        w = d.tank.width + 2 * (L + 1) * l0
        h = 3.0 * top + 2 * (L + 1) * l0
        cells = math.ceil(w / (re * l0)) * math.ceil(h / (re * l0))
        order_cells = math.ceil(w / l0) * math.ceil(h / l0)
        # per particle: state, neighbour list (4k), PPE coefficients (8k), CSR copy (12k), ~240 B of
        # scalar fields; +60 % for numpy copies at set-up and output (fitted to the measurement above)
        per = 236 + 24 * k
        if case.mps.pressure_solver.method == "direct":
            per += 3 * 16 * (k + 1)                     # triplets and the Cholesky factor
        out.update(fluid=fluid, n=n, k=k, cells=cells + order_cells,
                   bytes=BASE_MEMORY + 1.6 * (per * n + 8 * (cells + order_cells)))
    return out


def check_limits(case, errors: list[str]) -> None:
    o, t = case.output, case.time
    if not o.dir.strip():
        errors.append("output.dir: empty; give a folder (a run never writes into the current folder by default)")
    count = math.floor(t.end / o.interval * (1 + 1e-12)) + 1
    if count > MAX_OUTPUTS:
        errors.append(f"output.interval: {o.interval:g} s with time.end = {t.end:g} s gives {count:,} output times "
                      f"(limit {MAX_OUTPUTS:,}); use output.interval >= {t.end / (MAX_OUTPUTS - 1):.3g} s")
    size = o.frames.size
    bad = []
    if size is not None and all(isinstance(v, int) for v in size):
        bad = [v for v in size if not (MIN_FRAME_SIDE <= v <= MAX_FRAME_SIDE)]
        if bad:
            errors.append(f"output.frames.size: {list(size)}: each side must be {MIN_FRAME_SIDE} to "
                          f"{MAX_FRAME_SIDE} pixels")
    mem = available_memory()
    try:
        est = estimate(case)
    except (ArithmeticError, ValueError):   # pragma: no cover - bounds are checked before
        return
    if case.fluid is not None:
        if est["n"] * est["k"] > INDEX_LIMIT or est["cells"] > INDEX_LIMIT:
            errors.append(f"domain.particle_spacing: {case.domain.particle_spacing:g} m gives about "
                          f"{est['n']:.3g} particles and {est['cells']:.3g} grid cells, beyond what 32-bit "
                          "indices address; use a coarser particle_spacing")
            return
    elif est["walls"] > INDEX_LIMIT:
        errors.append(f"domain.particle_spacing: {case.domain.particle_spacing:g} m gives about "
                      f"{est['walls']:.3g} wall particles; use a coarser particle_spacing")
        return
    if mem is not None:
        need = est["bytes"]
        if o.frames.enabled and size is not None and all(isinstance(v, int) for v in size) and not bad:
            need += 16 * size[0] * size[1]
        if need > mem:
            what = (f"about {est['fluid']:,} fluid and {est['walls']:,} wall/dummy particles"
                    if case.fluid is not None else f"about {est['walls']:,} wall particles")
            errors.append(f"domain.particle_spacing: {case.domain.particle_spacing:g} m gives {what}, needing "
                          f"about {_fmt_bytes(need)} of memory; this machine has {_fmt_bytes(mem)} available "
                          "(use a coarser particle_spacing, a smaller tank or fewer blocks)")
    if case.fluid is not None and case.fluid.kinematic_viscosity > 0:
        dt_visc = VISCOUS_DT_FACTOR * case.domain.particle_spacing ** 2 / case.fluid.kinematic_viscosity
        if dt_visc < t.dt_min:
            errors.append(f"fluid.kinematic_viscosity: {case.fluid.kinematic_viscosity:g} m^2/s limits the step to "
                          f"{VISCOUS_DT_FACTOR} l0^2/nu = {dt_visc:.3g} s, below time.dt_min = {t.dt_min:g} s")
