"""Reference scenarios: small simulations whose figures the docs quote against experiments and theory, shared by
the tests (which state the tolerances) and the benchmarks in tools/ (which print tables).

* :func:`surge_front`: the Martin & Moyce (1952) dam-break surge front (``tools/bench_accuracy.py``);
* :func:`still_tank`: the parasitic currents of still water (``tools/still_tank.py``);
* :func:`dam_break_impact`, :func:`compare_impact`: the wall pressure of Buchner (2002)
  (``cases/dam_break_impact.yaml``, ``tools/bench_impact.py``);
* :func:`coupled_case`: a tank of water with disks coupled by one model, the case the coupled scenarios of the
  tests (tests/scenarios.py) and the stability map (:mod:`taichi_mps.studies.stability`) are built on.

The figures of a finished run's output folder are in :mod:`taichi_mps.io.analysis`, the reference data in
:mod:`taichi_mps.data`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .config import case_from_dict
from .data import read_buchner_p1
from .geometry import FLUID


def surge_front(a: float, n: int, T_samples, mps: dict | None = None, threads: int = 2, return_sim: bool = False,
                precision: str = "f64"):
    """Dam break of a column a x 2a against the left wall of a 5a x 2.4a tank, l0 = a/n: the front
    Z = z/a at the times T = t sqrt(2g/a); z is the right edge (centre + l0/2) of the furthest fluid
    particle within 2 l0 of the floor. With ``return_sim`` also the Simulation (steps, particle count)."""
    from .simulation import Simulation

    l0 = a / n
    case = case_from_dict({"backend": {"threads": threads, "precision": precision},
                           "domain": {"tank": {"width": 5 * a, "height": 2.4 * a}, "particle_spacing": l0},
                           "fluid": {"blocks": [{"x": [0, a], "y": [0, 2 * a]}]}, "mps": dict(mps or {}),
                           "time": {"end": 1.0}})
    sim = Simulation(case)
    scale = math.sqrt(2 * 9.81 / a)
    Z = []
    for T in T_samples:
        sim.advance_to(T / scale)
        Z.append((sim.fluid_diagnostics()["front_x"] + 0.5 * l0) / a)
    return (np.array(Z), sim) if return_sim else np.array(Z)


def still_tank(mps: dict | None = None, l0: float = 0.002, size: float = 0.05, t_relax: float = 0.3,
               T: float = 0.5, damping: float = 0.9, threads: int = 1) -> dict:
    """Parasitic currents of still water: a size x size tank full to ``size`` (5 x 5 cm at l0 = 2 mm), t_relax of
    relaxation with every velocity multiplied by ``damping`` after each step, then T undamped. Returns the RMS
    fluid speed over the steps of the window (``rms_mean``) and at its end (``rms_end``) [m/s], the same over the
    particles more than 5 l0 under the surface (``rms_deep``), the steps, and the largest and mean n/n0 of the
    inner fluid at the end (``n_max``, ``n_mean``; 3 l0 off the side walls, 4 l0 under the surface)."""
    from .simulation import Simulation

    sim = Simulation(case_from_dict({"backend": {"threads": threads},
                                     "domain": {"tank": {"width": size, "height": size + 0.01}, "particle_spacing": l0},
                                     "fluid": {"blocks": [{"x": [0.0, size], "y": [0.0, size]}]},
                                     "mps": dict(mps or {}), "time": {"end": t_relax + T}}))
    fluid = sim.ps.type.to_numpy() == FLUID
    while sim.t < t_relax - 1e-12:
        sim.step(t_relax)
        sim.ps.vel.from_numpy(sim.ps.vel.to_numpy() * damping)
    rms, deep = [], []
    while sim.t < t_relax + T - 1e-12:
        sim.step(t_relax + T)
        v = sim.ps.vel.to_numpy()[fluid]
        y = sim.ps.pos.to_numpy()[fluid, 1]
        s2 = np.sum(v * v, axis=1)
        rms.append(math.sqrt(np.mean(s2)))
        deep.append(math.sqrt(np.mean(s2[y < size - 5 * l0])))
    pos = sim.ps.pos.to_numpy()[fluid]
    n = sim.fluid.number_density.to_numpy()[fluid] / sim.fluid.n0
    inner = (sim.fluid.is_surface.to_numpy()[fluid] == 0) & (pos[:, 1] < size - 4 * l0) \
        & (pos[:, 0] > 3 * l0) & (pos[:, 0] < size - 3 * l0)
    return {"rms_mean": float(np.mean(rms)), "rms_end": rms[-1], "rms_deep": float(np.mean(deep)),
            "steps": sim.steps, "n_max": float(n[inner].max()), "n_mean": float(n[inner].mean())}


# ---------------------------------------------------------------------------------------------
# Coupled scenarios (solid-liquid interaction models)
# ---------------------------------------------------------------------------------------------
def coupled_case(model: str, *, width: float, height: float, water: float | None, l0: float, cylinders: list,
                 density: float, t_end: float, gravity=(0.0, -9.81), threads: int = 2, solids: dict | None = None,
                 fluid_blocks: list | None = None, mps: dict | None = None, overlap_fraction: str = "exact"):
    """A tank width x height with water up to ``water`` (or ``fluid_blocks``) and disks
    ``[(x, y, D), ...]`` of density ``density`` coupled by ``model``."""
    blocks = fluid_blocks if fluid_blocks is not None else [{"x": [0.0, width], "y": [0.0, water]}]
    s = {"density": density, "cylinders": [{"center": [x, y], "diameter": D} for x, y, D in cylinders]}
    s.update(solids or {})
    return case_from_dict({"backend": {"threads": threads},
                           "domain": {"tank": {"width": width, "height": height}, "particle_spacing": l0},
                           "fluid": {"blocks": blocks}, "solids": s, "mps": dict(mps or {}),
                           "coupling": {"model": model, "overlap_fraction": overlap_fraction},
                           "gravity": list(gravity), "time": {"end": t_end}})


# ---------------------------------------------------------------------------------------------
# Dam-break impact on a wall (Buchner 2002; Colagrossi & Landrini 2003)
# ---------------------------------------------------------------------------------------------
IMPACT_H = 0.6                   # column height [m] (cases/dam_break_impact.yaml)
IMPACT_WINDOW = (2.7, 5.5)       # T range of the moving-average comparison
IMPACT_AVERAGE = 0.2             # width of the centred moving average [T]
IMPACT_THRESHOLD = 0.1           # arrival: first T where P = p/(rho g H) exceeds this


def moving_average(T, P, width: float = IMPACT_AVERAGE, dT: float = 0.005):
    """Centred moving average of width ``width`` of a signal P(T) sampled at any times, on a uniform grid of
    step dT: (I(T + width/2) - I(T - width/2)) / width with I the integral of the piecewise-linear P (every
    sample counts with its share of time, whatever the step). Returns (grid, average) over the grid points
    whose whole window lies inside the samples."""
    T, P = np.asarray(T, float), np.asarray(P, float)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (P[1:] + P[:-1]) * np.diff(T))])
    half = 0.5 * width
    grid = np.arange(T[0] + half, T[-1] - half + 1e-12, dT)
    return grid, (np.interp(grid + half, T, integral) - np.interp(grid - half, T, integral)) / width


def arrival_time(T, P, threshold: float = IMPACT_THRESHOLD) -> float:
    """First T at which P crosses ``threshold`` (linear interpolation between samples); NaN if never."""
    T, P = np.asarray(T, float), np.asarray(P, float)
    above = np.nonzero(P > threshold)[0]
    if not len(above):
        return float("nan")
    i = int(above[0])
    if i == 0:
        return float(T[0])
    return float(T[i - 1] + (threshold - P[i - 1]) / (P[i] - P[i - 1]) * (T[i] - T[i - 1]))


def compare_impact(T, P, T_ref=None, P_ref=None) -> dict:
    """The impact figures for a P1 record (T, P) against Buchner's (default: the shipped data):
    arrival times (first crossing of P = 0.1, raw signals), the largest difference of the 0.2-T moving
    averages over T in [2.7, 5.5] (in rho g H), and the peaks of the averages and their ratio."""
    if T_ref is None:
        T_ref, P_ref = read_buchner_p1()
    # before its first sample the experiment is dry (P = 0): pad it so both averages cover T from 0
    T_ref = np.concatenate([[0.0], [T_ref[0] - 1e-6], T_ref])
    P_ref = np.concatenate([[0.0, 0.0], P_ref])
    g_ref, a_ref = moving_average(T_ref, P_ref)
    g_sim, a_sim = moving_average(T, P)
    lo, hi = IMPACT_WINDOW
    grid = np.arange(lo, hi + 1e-9, 0.01)
    diff = np.interp(grid, g_sim, a_sim) - np.interp(grid, g_ref, a_ref)
    end = min(g_sim[-1], g_ref[-1])
    peak_sim = float(a_sim[g_sim <= end].max())
    peak_ref = float(a_ref[g_ref <= end].max())
    t_sim, t_ref = arrival_time(T, P), arrival_time(T_ref, P_ref)
    return {"arrival": t_sim, "arrival_ref": t_ref, "arrival_error": t_sim - t_ref,
            "average_max_error": float(np.abs(diff).max()), "average_rms_error": float(np.sqrt(np.mean(diff ** 2))),
            "average_max_error_at": float(grid[np.argmax(np.abs(diff))]),
            "peak": peak_sim, "peak_ref": peak_ref, "peak_ratio": peak_sim / peak_ref,
            "average": (g_sim, a_sim), "average_ref": (g_ref, a_ref)}


def dam_break_impact(n: float = 40, mps: dict | None = None, threads: int = 2, T_end: float = 6.0,
                     overrides: list[str] = ()) -> dict:
    """cases/dam_break_impact.yaml at l0 = H/n run to T_end (T = t sqrt(g/H)), sensor P1 sampled every step.
    Returns the record (T, P = p/(rho g H)), the comparison of :func:`compare_impact`, the step count and the
    wall time of the time loop [s]."""
    import time

    from .config import load_case
    from .simulation import Simulation

    sets = [f"domain.particle_spacing={IMPACT_H / n!r}", f"backend.threads={threads}"]
    sets += [f"mps.{k}={v}" for k, v in (mps or {}).items()]
    case = load_case(Path(__file__).resolve().parents[1] / "cases" / "dam_break_impact.yaml", sets + list(overrides))
    g = math.hypot(*case.gravity)
    scale = math.sqrt(g / IMPACT_H)
    rho_g_H = case.fluid.density * g * IMPACT_H
    t_end = T_end / scale
    sim = Simulation(case)
    from .config import probe_columns
    cols = probe_columns(case.probes)
    ts, rows = [0.0], [sim.probes.sample()]
    wall = time.perf_counter()
    while sim.t < t_end - 1e-12:
        sim.step(t_end)
        ts.append(sim.t)
        rows.append(sim.probes.sample())
    wall = time.perf_counter() - wall
    rows = np.array(rows)
    T, P = np.array(ts) * scale, rows[:, cols.index("P1")] / rho_g_H
    out = compare_impact(T, P)
    out.update({"T": T, "P": P, "probes": {c: rows[:, k] for k, c in enumerate(cols)}, "steps": sim.steps,
                "wall_s": wall, "l0": case.domain.particle_spacing, "particles": sim.ps.n,
                "fluid_particles": sim.num_fluid})
    return out

