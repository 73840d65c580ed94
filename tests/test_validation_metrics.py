"""The validation figures the sweep reports for single-purpose runs (taichi_mps.io.analysis): the still-water
pressure error, the floating draft against Archimedes and the settling disk's terminal speed, on synthetic
run folders whose answers are known in closed form; and the sweep's choice of the error per kind of run."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from taichi_mps.io.analysis import (archimedes_draft, floating_figures, free_surface_level, hydrostatic_figures,
                                    is_still_water, load_run, settling_figures)
from taichi_mps.io.output import VtuSeries, write_vtu
from taichi_mps.studies import sweep

RHO, G = 1000.0, 9.81
L0, W, H = 0.005, 0.1, 0.1


def lattice(width, depth, l0=L0):
    xs = (np.arange(round(width / l0)) + 0.5) * l0
    ys = (np.arange(round(depth / l0)) + 0.5) * l0
    X, Y = np.meshgrid(xs, ys)
    return np.column_stack([X.ravel(), Y.ravel()])


def write_run(path: Path, config: dict, times, particles=None, cylinders=None, vtu_times=None):
    """A minimal run folder: config.resolved.yaml, run_info.json, diagnostics.csv, and optionally the particle
    VTU series (``particles(t) -> (pos, type, pressure)``) and cylinders.csv (``cylinders(t) -> [(x, y)]``)."""
    path.mkdir(parents=True)
    (path / "config.resolved.yaml").write_text(yaml.safe_dump(config))
    (path / "run_info.json").write_text(json.dumps({"run_id": "synthetic"}))
    (path / "diagnostics.csv").write_text("t,steps\n" + "".join(f"{float(t)!r},{k}\n" for k, t in enumerate(times)))
    if particles is not None:
        series = VtuSeries(path / "particles.vtu.series")
        (path / "vtu").mkdir()
        for k, t in enumerate(times):
            if vtu_times is not None and t not in vtu_times:
                continue
            pos, typ, p = particles(t)
            write_vtu(path / "vtu" / f"particles_{k:06d}.vtu", pos,
                      {"type": typ.astype(np.int32), "pressure": p.astype(np.float64)})
            series.add(f"vtu/particles_{k:06d}.vtu", t)
    if cylinders is not None:
        rows = ["id,t,x,y"] + [f"{i},{float(t)!r},{float(x)!r},{float(y)!r}" for t in times for i, (x, y) in enumerate(cylinders(t))]
        (path / "cylinders.csv").write_text("\n".join(rows) + "\n")
    return load_run(path)


def config(l0=L0, width=W, blocks=((0.0, W, 0.0, H),), solids=None):
    c = {"domain": {"tank": {"width": width, "height": 0.12}, "particle_spacing": l0},
         "fluid": {"density": RHO, "kinematic_viscosity": 1e-6,
                   "blocks": [{"x": [x0, x1], "y": [y0, y1]} for x0, x1, y0, y1 in blocks]},
         "gravity": [0.0, -G], "time": {"end": 1.0}, "output": {"interval": 0.1}}
    if solids is not None:
        c["solids"] = solids
    return c


# ---------------------------------------------------------------------------------------------
def test_free_surface_level_is_top_of_the_cells():
    pos = lattice(W, H)
    assert free_surface_level(pos, L0) == pytest.approx(H, abs=1e-12)
    # a bump of three extra rows over columns 4-5 (x in [0.02, 0.03]) is left out by exclude_x
    bump = np.array([[x, H + (k + 0.5) * L0] for x in (0.0225, 0.0275) for k in range(3)])
    both = np.vstack([pos, bump])
    assert free_surface_level(both, L0) == pytest.approx(H + 3 * L0 * 2 / 20, abs=1e-12)
    assert free_surface_level(both, L0, (0.02, 0.03)) == pytest.approx(H, abs=1e-12)


def test_hydrostatic_figures_exact_and_biased(tmp_path):
    pos = lattice(W, H)
    exact = RHO * G * (H - pos[:, 1])
    wall = np.array([[-0.5 * L0, 0.05]])   # a wall particle (type 1) with a wild pressure is not liquid
    times = [0.0, 0.5, 1.0]

    def particles(scale):
        return lambda t: (np.vstack([pos, wall]), np.r_[np.zeros(len(pos)), 1],
                          np.r_[scale * exact, 1e6])

    run = write_run(tmp_path / "exact", config(), times, particles(1.0))
    assert is_still_water(run)
    f = hydrostatic_figures(run)
    assert f["hydro_outputs"] == 2                     # the second half: t = 0.5 and 1.0
    assert f["hydro_rms_error"] == pytest.approx(0.0, abs=1e-12)
    assert f["hydro_floor_ratio"] == pytest.approx(0.0, abs=1e-12)
    assert f["hydro_floor_scatter"] == pytest.approx(0.0, abs=1e-12)
    # 10 % too high everywhere: the error is 0.1 (H - y) / H, its RMS over the 20 rows sqrt(mean(((k+0.5)/20)^2))
    f = hydrostatic_figures(write_run(tmp_path / "high", config(), times, particles(1.1)))
    rows = (np.arange(20) + 0.5) / 20
    assert f["hydro_rms_error"] == pytest.approx(0.1 * math.sqrt(np.mean(rows ** 2)), rel=1e-9)
    assert f["hydro_floor_ratio"] == pytest.approx(0.1, rel=1e-9)


def test_hydrostatic_figures_only_for_still_water(tmp_path):
    dam = write_run(tmp_path / "dam", config(blocks=((0.0, 0.05, 0.0, H),)), [0.0, 1.0])
    assert not is_still_water(dam) and hydrostatic_figures(dam) is None


@pytest.mark.parametrize("s", [0.25, 0.5, 0.8])
def test_floating_figures_against_archimedes(tmp_path, s):
    D, depth = 0.01, 0.04
    R = D / 2
    width = 0.08
    times = [k / 100 for k in range(61)]
    y_eq = depth + R - archimedes_draft(s) * R           # centre at the Archimedes position
    liquid = lattice(width, depth, 0.0025)
    liquid = liquid[np.hypot(liquid[:, 0] - 0.04, liquid[:, 1] - y_eq) > R]

    def particles(t):
        return liquid, np.zeros(len(liquid)), np.zeros(len(liquid))

    solids = {"density": RHO * s, "cylinders": [{"center": [0.04, y_eq], "diameter": D}]}
    cfg = config(l0=0.0025, width=width, blocks=((0.0, width, 0.0, depth),), solids=solids)
    # bobbing +-0.05 R (period 0.04 s: sampled at its extremes) about 0.1 R above the equilibrium
    run = write_run(tmp_path / f"f{s}", cfg, times, particles,
                    lambda t: [(0.04, y_eq + 0.1 * R + 0.05 * R * math.sin(2 * math.pi * t / 0.04))],
                    vtu_times=times[-1:])
    f = floating_figures(run)
    assert f["draft_expected_R"] == pytest.approx(archimedes_draft(s))
    assert f["draft_error_R"] == pytest.approx(-0.1, abs=1e-9)    # 5 whole periods in the 0.2 s window
    assert f["heave_R"] == pytest.approx(0.1, abs=1e-9)
    assert settling_figures(run) is None


def test_settling_figures_terminal_speed(tmp_path):
    D, U, s = 0.01, 0.3, 2.7
    times = [k / 100 for k in range(30)]
    solids = {"density": RHO * s, "cylinders": [{"center": [0.04, 0.08], "diameter": D}]}
    cfg = config(l0=0.002, width=0.08, blocks=((0.0, 0.08, 0.0, 0.1),), solids=solids)
    run = write_run(tmp_path / "s", cfg, times, None, lambda t: [(0.04, 0.08 - U * t)])
    f = settling_figures(run)
    assert f["terminal_speed"] == pytest.approx(U, rel=1e-9)
    assert f["drag_coefficient"] == pytest.approx(2 * (s - 1) * G * math.pi * D / 4 / U ** 2, rel=1e-9)
    assert f["reynolds"] == pytest.approx(U * D / 1e-6, rel=1e-9)
    assert floating_figures(run) is None and hydrostatic_figures(run) is None


def test_sweep_error_kind_and_terminal_speed_convergence():
    rows = [{"case": "a", "status": "done", "model": "m", "l0": 0.002, "terminal_speed": 0.33, "axis_l0": "0.002"},
            {"case": "b", "status": "done", "model": "m", "l0": 0.001, "terminal_speed": 0.30, "axis_l0": "0.001"},
            {"case": "c", "status": "done", "model": "m", "l0": 0.002, "draft_error_R": -0.08},
            {"case": "d", "status": "done", "model": None, "l0": 0.005, "hydro_rms_error": 0.2,
             "front_rms_delay": None}]
    sweep._terminal_speed_convergence(rows)
    assert rows[0]["terminal_speed_vs_finest"] == pytest.approx(0.1)
    assert rows[1]["terminal_speed_vs_finest"] == 0.0 and rows[1]["finest_case"] == "b"
    sweep.assign_error(rows)
    assert [r["error_kind"] for r in rows] == ["terminal_speed_vs_finest", "terminal_speed_vs_finest",
                                              "draft_error_R", "hydro_rms_error"]
    assert rows[2]["error_metric"] == pytest.approx(0.08)
