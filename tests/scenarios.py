"""Scenarios only the tests run: each builds a small case, runs it and returns measured quantities; the tests
state the tolerances.

The scenarios the benchmarks in tools/ share with the tests (the Martin & Moyce surge, the still tank, the Buchner
impact) and :func:`coupled_case`, the case the coupled scenarios here are built on, are in
:mod:`taichi_mps.validation`; the figures of a run's output folder in :mod:`taichi_mps.io.analysis`.
"""
from __future__ import annotations

import math

import numpy as np

from helpers import CASES_DIR
from taichi_mps.config import case_from_dict, load_case
from taichi_mps.geometry import FLUID, WALL
from taichi_mps.io.analysis import archimedes_draft, clusters, free_surface_level, wall_counts
from taichi_mps.simulation import Simulation
from taichi_mps.validation import coupled_case

__all__ = ["coupled_case", "relax", "water_level", "neutral_cylinder", "floating_cylinder", "settling_cylinder",
           "momentum_exchange", "contact_in_water", "resting_cylinder", "zhang_groups", "still_column",
           "still_column_probes"]


def relax(sim, t_hold: float, damping: float = 0.1):
    """Let the water settle for t_hold with every body held at its start (DEM state reset after each step;
    two_fluid solid particles put back) and the liquid velocity damped by the factor (1 - damping) after
    each step (dynamic relaxation: the start-up sloshing decays in ~1/damping steps while the pressure field
    stays consistent; setting the velocity to zero instead left a pressure field 4x hydrostatic)."""
    pos0 = sim.dem.pos.to_numpy().copy()
    while sim.t < t_hold - 1e-12:
        sim.step(t_hold)
        sim.ps.vel.from_numpy(sim.ps.vel.to_numpy() * (1.0 - damping))
        sim.dem.pos.from_numpy(pos0)
        sim.dem.vel.fill(0.0)
        sim.dem.omega.fill(0.0)
        sim.dem.angle.fill(0.0)
        if sim.coupling_model == "two_fluid":
            sim.coupling.after_dem(0.0)   # solid particles back to the held rigid position


def water_level(sim, exclude_x: tuple[float, float] | None = None) -> float:
    """Mean free-surface height [m]: the top liquid particle of each lattice column plus l0/2 (the top of its
    cell), averaged over the columns outside ``exclude_x``."""
    st = sim.ps.state_numpy()
    return free_surface_level(st["pos"][st["type"] == FLUID], sim.l0, exclude_x)


def neutral_cylinder(model: str, D_over_l0: float = 5.0, t_hold: float = 0.3, T: float = 1.0, threads: int = 2,
                     mps: dict | None = None):
    """Neutrally buoyant disk (D = 1 cm) at mid-depth of still water 5 cm deep (tank 5 cm), held t_hold
    while the water settles: the largest drift from its release position over T seconds, in units of D."""
    D = 0.01
    sim = Simulation(coupled_case(model, width=0.05, height=0.06, water=0.05, l0=D / D_over_l0,
                                  cylinders=[(0.025, 0.025, D)], density=1000.0, t_end=t_hold + T, threads=threads,
                                  mps=mps))
    relax(sim, t_hold)
    ref = sim.dem.pos.to_numpy()[0].copy()
    drift = 0.0
    while sim.t < t_hold + T - 1e-12:
        sim.step(t_hold + T)
        drift = max(drift, float(np.linalg.norm(sim.dem.pos.to_numpy()[0] - ref)))
    return {"drift": drift / D, "final": ((sim.dem.pos.to_numpy()[0] - ref) / D).tolist(), "steps": sim.steps}


def floating_cylinder(model: str, s: float = 0.5, D_over_l0: float = 6.0, T: float = 0.5, t_hold: float = 0.1,
                      threads: int = 2):
    """Disk D = 1 cm of density ratio s released 0.3 R above its Archimedes position in water 4 cm deep
    (tank 8 cm): mean draft over the last 0.2 s against the Archimedes draft (in units of R), and the
    heave range (max - min of y) over the first and the last third of the run (in units of R)."""
    D, H, W = 0.01, 0.04, 0.08
    R = 0.5 * D
    y0 = H + R - archimedes_draft(s) * R + 0.3 * R
    sim = Simulation(coupled_case(model, width=W, height=0.07, water=H, l0=D / D_over_l0,
                                  cylinders=[(0.5 * W, y0, D)], density=1000.0 * s, t_end=t_hold + T,
                                  threads=threads))
    relax(sim, t_hold)
    ts, ys = [], []
    while sim.t < t_hold + T - 1e-12:
        sim.step(t_hold + T)
        ts.append(sim.t)
        ys.append(float(sim.dem.pos.to_numpy()[0, 1]))
    ts, ys = np.array(ts), np.array(ys)
    level = water_level(sim, (0.5 * W - 3 * R, 0.5 * W + 3 * R))
    draft = (level - (ys[ts > ts[-1] - 0.2].mean() - R)) / R
    n = len(ys)
    return {"draft": float(draft), "expected": archimedes_draft(s), "level": level,
            "heave_first": float(np.ptp(ys[: n // 3]) / R), "heave_last": float(np.ptp(ys[2 * n // 3:]) / R),
            "steps": sim.steps}


def settling_cylinder(model: str, D_over_l0: float, s: float = 2.7, threads: int = 2, T: float = 0.55):
    """Disk D = 1 cm, density ratio s, held 0.1 s while the water settles, then released 8 cm above the floor
    of a tank 8 cm wide with water 10 cm deep. Returns the terminal speed (mean fall speed between y = 5 D
    and 3 D: about 2 cm of fall after 3 cm of acceleration, 95 % of the terminal speed after ~2 cm at
    C_a = 1), the drag coefficient it implies, C_D = 2 (rho_s - rho_l) g (pi D / 4) / (rho_l U^2), the
    Reynolds number U D / nu, and the largest displacement of the disk once on the floor, from 0.1 s after
    it first touches it to the end [D]."""
    D, W, H = 0.01, 0.08, 0.10
    sim = Simulation(coupled_case(model, width=W, height=0.11, water=H, l0=D / D_over_l0,
                                  cylinders=[(0.5 * W, 0.08, D)], density=1000.0 * s, t_end=T, threads=threads,
                                  solids={"contact": {"normal_stiffness": 1.0e6}}))
    relax(sim, 0.1)
    ts, ps = [], []
    while sim.t < T - 1e-12:
        sim.step(T)
        ts.append(sim.t)
        ps.append(sim.dem.pos.to_numpy()[0].copy())
    ts, ps = np.array(ts), np.array(ps)
    ys = ps[:, 1]
    window = (ys <= 5.0 * D) & (ys >= 3.0 * D)
    U = float((ys[window][0] - ys[window][-1]) / (ts[window][-1] - ts[window][0])) if window.sum() > 2 else float("nan")
    g = 9.81
    cd = 2.0 * (s - 1.0) * g * math.pi * D / 4.0 / U ** 2 if U > 0 else float("nan")
    touched = np.nonzero(ys < 0.5 * D)[0]
    rest = ts > ts[touched[0]] + 0.1 if len(touched) else np.zeros(len(ts), bool)
    rest_drift = float(np.linalg.norm(np.ptp(ps[rest], axis=0)) / D) if rest.sum() > 1 else float("nan")
    return {"U": U, "C_D": cd, "Re": U * D / 1.0e-6, "landed": bool(rest.sum() > 1), "rest_drift": rest_drift,
            "steps": sim.steps}


def momentum_exchange(model: str, D_over_l0: float = 6.0, U0: float = 0.1, T: float = 0.05, s: float = 2.7,
                      threads: int = 2, mps: dict | None = None):
    """No gravity: a free blob of still liquid (6 x 6 cm, clear of the walls) with a disk D = 1 cm at its
    centre moving at U0 along x. Returns the largest change of the total momentum of liquid and solid over T,
    relative to the initial momentum M U0 (no external force acts, so it should stay constant)."""
    D = 0.01
    case = coupled_case(model, width=0.1, height=0.1, water=None, l0=D / D_over_l0, cylinders=[(0.05, 0.05, D)],
                        density=1000.0 * s, t_end=T, gravity=(0.0, 0.0), threads=threads,
                        fluid_blocks=[{"x": [0.02, 0.08], "y": [0.02, 0.08]}], mps=mps)
    case = case_from_dict({**case.to_dict(), "time": {"end": T, "reference_speed": 4.0 * U0}})
    sim = Simulation(case)
    sim.dem.vel.from_numpy(np.array([[U0, 0.0]]))
    if sim.coupling_model == "two_fluid":
        sim.coupling.after_dem(0.0)
    p0 = sim.momentum()
    ref = float(sim.dem.mass.to_numpy()[0]) * U0
    err = 0.0
    while sim.t < T - 1e-12:
        sim.step(T)
        err = max(err, float(np.linalg.norm(sim.momentum() - p0)))
    return {"error": err / ref, "body_u": float(sim.dem.vel.to_numpy()[0, 0]) / U0, "steps": sim.steps}


def contact_in_water(model: str, D_over_l0: float = 6.0, v: float = 0.3, T: float = 0.12, threads: int = 2):
    """No gravity, tank full of water: two disks D = 1 cm (aluminium) 0.05 D apart approach each other at
    +-v. Returns the peak overlap [D] and the relative normal velocity after (positive: separating) [m/s]."""
    D = 0.01
    case = coupled_case(model, width=0.08, height=0.06, water=0.06, l0=D / D_over_l0,
                        cylinders=[(0.04 - 0.525 * D, 0.03, D), (0.04 + 0.525 * D, 0.03, D)], density=2700.0,
                        t_end=T, gravity=(0.0, 0.0), threads=threads,
                        solids={"contact": {"normal_stiffness": 1.0e6, "friction": 0.0}})
    case = case_from_dict({**case.to_dict(), "time": {"end": T, "reference_speed": 1.0}})
    sim = Simulation(case)
    sim.dem.vel.from_numpy(np.array([[v, 0.0], [-v, 0.0]]))
    if sim.coupling_model == "two_fluid":
        sim.coupling.after_dem(0.0)
    sim.dem.peak_overlap(reset=True)
    while sim.t < T - 1e-12:
        sim.step(T)
    u = sim.dem.vel.to_numpy()
    return {"peak_overlap": sim.dem.peak_overlap(), "separation_speed": float(u[1, 0] - u[0, 0]),
            "gap": float(np.diff(sim.dem.pos.to_numpy()[:, 0])[0] - D) / D}


def resting_cylinder(model: str, D_over_l0: float = 4.0, T: float = 0.3, threads: int = 2):
    """Aluminium disk D = 1 cm resting on the floor under still water 4 cm deep, held 0.1 s while the water
    settles: its largest displacement over T after release [D]."""
    D = 0.01
    sim = Simulation(coupled_case(model, width=0.06, height=0.06, water=0.04, l0=D / D_over_l0,
                                  cylinders=[(0.03, 0.5 * D, D)], density=2700.0, t_end=0.1 + T, threads=threads,
                                  solids={"contact": {"normal_stiffness": 1.0e6}}))
    relax(sim, 0.1)
    ref = sim.dem.pos.to_numpy()[0].copy()
    drift = 0.0
    while sim.t < 0.1 + T - 1e-12:
        sim.step(0.1 + T)
        drift = max(drift, float(np.linalg.norm(sim.dem.pos.to_numpy()[0] - ref)))
    return {"drift": drift / D, "steps": sim.steps}


def zhang_groups(model: str, l0: float = 0.0025, threads: int = 2, times=(0.1, 0.3, 0.5)) -> dict:
    """cases/dam_break_cylinders.yaml with ``model`` at spacing l0: at each time the cylinder groups along
    x (taichi_mps.io.analysis.clusters: a surface gap wider than D starts a group) and the counts at the left
    (wall gap <= 3 D) and right (<= 2 D) walls."""
    case = load_case(CASES_DIR / "dam_break_cylinders.yaml",
                     [f"domain.particle_spacing={l0}", f"coupling.model={model}", f"backend.threads={threads}"])
    sim = Simulation(case)
    W, D = case.domain.tank.width, case.solids.cylinders[0].stack.diameter
    out = {}
    for t in times:
        sim.advance_to(t)
        x = sim.dem.pos.to_numpy()[:, 0]
        left, right = wall_counts(x, W, D)
        out[t] = {"groups": clusters(x, D), "left": left, "right": right}
    return out


# ---------------------------------------------------------------------------------------------
# A still column: the floor row's pressure, and probes
# ---------------------------------------------------------------------------------------------
def still_column(mps: dict | None = None, width: float = 0.1, T: float = 3.0, t_settle: float = 1.0,
                 backend: dict | None = None) -> dict:
    """Still column H = 0.1 m, l0 = 5 mm (20 rows), sampled every step over [t_settle, T] (every step: the
    HS pressure alternates from step to step). Returns the floor row's pressure against rho g (H - y)
    (``mean``: time mean of the ratio; ``noise``: mean spatial scatter of the ratio along the floor), the
    mean kinetic energy [J/m], ``step_std``: the time standard deviation of each floor particle's pressure
    over the steps, averaged over the floor particles, in units of rho g H, and ``row_bias``: the time-mean
    pressure of the floor fluid row and the two wall rows below it (x inside the tank) against the
    hydrostatic line rho g (h - y) through the column's own surface h (mean over lattice columns of the
    top particle's y + l0/2), minus 1; ``ppe_iterations`` (mean over all steps) and ``unconverged_steps``.
    ``backend``: the case's backend section (precision, threads)."""
    H, l0 = 0.1, 0.005
    sim = Simulation(case_from_dict({"backend": dict(backend or {}),
                                     "domain": {"tank": {"width": width, "height": 0.12}, "particle_spacing": l0},
                                     "fluid": {"blocks": [{"x": [0.0, width], "y": [0.0, H]}]},
                                     "mps": dict(mps or {}), "time": {"end": T}}))
    rho_g = sim.case.fluid.density * math.hypot(*sim.case.gravity)
    types = sim.ps.type.to_numpy()
    ratios, noise, kinetic, floor_p = [], [], [], []
    rows = {"fluid_floor": (FLUID, 0.0, l0), "wall_1": (WALL, -l0, 0.0), "wall_2": (WALL, -2 * l0, -l0)}
    row_p = {k: [] for k in rows}
    row_h = {k: [] for k in rows}
    floor_ids = None
    its = []
    while sim.t < T - 1e-12:
        sim.step(T)
        its.append(sim.last_ppe[0])
        if sim.t > t_settle:
            pos = sim.ps.pos.to_numpy().astype(np.float64)
            p = sim.ps.pressure.to_numpy().astype(np.float64)
            bottom = (types == FLUID) & (pos[:, 1] < l0)
            r = p[bottom] / (rho_g * (H - pos[bottom, 1]))
            ratios.append(r.mean())
            noise.append(r.std())
            kinetic.append(sim.fluid_diagnostics()["kinetic_energy"])
            if floor_ids is None:
                floor_ids = np.flatnonzero(bottom)
            floor_p.append(p[floor_ids] / (rho_g * H))
            h = free_surface_level(pos[types == FLUID], l0)
            inside = (pos[:, 0] > 0.0) & (pos[:, 0] < width)
            for k, (tp, y0, y1) in rows.items():
                sel = inside & (types == tp) & (pos[:, 1] >= y0) & (pos[:, 1] < y1)
                row_p[k].append(p[sel].mean())
                row_h[k].append(rho_g * np.mean(h - pos[sel, 1]))
    return {"mean": float(np.mean(ratios)), "noise": float(np.mean(noise)), "kinetic": float(np.mean(kinetic)),
            "step_std": float(np.mean(np.std(np.array(floor_p), axis=0))),
            "row_bias": {k: float(np.mean(row_p[k]) / np.mean(row_h[k]) - 1.0) for k in rows},
            "ppe_iterations": float(np.mean(its)), "unconverged_steps": sim.unconverged}


def still_column_probes(mps: dict | None = None, T: float = 2.0, t_settle: float = 1.0, threads: int = 2,
                        width: float = 0.1) -> dict:
    """Still column H = 0.1 m in a tank ``width`` wide (0.1 m: cases/hydrostatic.yaml), l0 = 5 mm, with pressure
    probes at mid-width at y = 0.025, 0.05, 0.075 m (``mid_*``), on the floor face (``floor``: y = 0) and on the
    left and right wall faces at y = 0.025 m (``wall``, ``wall_right``), a wave gauge at mid-width and one 2 l0
    from the left wall, a probe above the surface (``air``, y = 0.115 m: no fluid within 2.1 l0) and a velocity
    probe. Each probe is sampled every step and averaged over (t_settle, T]. Returns {name: (time mean,
    expected)}: pressure expected rho g (H - y), gauges H, air 0, velocity 0."""

    H, l0, W = 0.1, 0.005, float(width)
    xm = 0.5 * W
    probes = [{"name": "mid_025", "kind": "pressure", "position": [xm, 0.025]},
              {"name": "mid_050", "kind": "pressure", "position": [xm, 0.05]},
              {"name": "mid_075", "kind": "pressure", "position": [xm, 0.075]},
              {"name": "floor", "kind": "pressure", "position": [xm, 0.0]},
              {"name": "wall", "kind": "pressure", "position": [0.0, 0.025]},
              {"name": "wall_right", "kind": "pressure", "position": [W, 0.025]},
              {"name": "air", "kind": "pressure", "position": [xm, 0.115]},
              {"name": "gauge_mid", "kind": "elevation", "x": xm},
              {"name": "gauge_side", "kind": "elevation", "x": 2 * l0},
              {"name": "vel", "kind": "velocity", "position": [xm, 0.05]}]
    case = case_from_dict({"backend": {"threads": threads},
                           "domain": {"tank": {"width": W, "height": 0.12}, "particle_spacing": l0},
                           "fluid": {"blocks": [{"x": [0.0, W], "y": [0.0, H]}]}, "mps": dict(mps or {}),
                           "probes": probes, "time": {"end": T}})
    sim = Simulation(case)
    rho_g = case.fluid.density * math.hypot(*case.gravity)
    rows = []
    while sim.t < T - 1e-12:
        sim.step(T)
        if sim.t > t_settle:
            rows.append(sim.probes.sample())
    mean = np.mean(rows, axis=0)
    out, k = {}, 0
    for p in case.probes:
        if p.kind == "velocity":
            out[p.name] = (float(np.hypot(mean[k], mean[k + 1])), 0.0)
            k += 2
            continue
        want = H if p.kind == "elevation" else (rho_g * (H - p.position[1]) if p.name != "air" else 0.0)
        out[p.name] = (float(mean[k]), want)
        k += 1
    out["samples"] = len(rows)
    return out

