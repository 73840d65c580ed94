"""A settling period before the release (``time.start`` < 0) and the liquid a run loses, as a user sees them: the
run's outputs from the start time on, gates shut until t = 0, and the summary line and the report naming the
liquid that left the tank."""
import os

import numpy as np
import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from taichi_mps.config import ConfigError, case_from_dict  # noqa: E402
from taichi_mps.io.analysis import LIQUID_LOSS_WARN, load_run, read_csv_columns  # noqa: E402
from taichi_mps.io.report import liquid_lost_cell  # noqa: E402
from taichi_mps.run.runner import Runner, setup_logging  # noqa: E402

CASE = {
    "name": "release",
    "backend": {"threads": 1},
    "domain": {"tank": {"width": 0.2, "height": 0.12}, "particle_spacing": 0.005},
    "fluid": {"blocks": [{"x": [0.0, 0.05], "y": [0.0, 0.1]}]},
    "gates": [{"x": 0.05, "height": 0.11, "open": {"start": 0.0, "speed": 2.0}}],
    "time": {"start": -0.03, "end": 0.04},
    "output": {"interval": 0.01, "vtu": False, "progress": False, "frames": {"enabled": False}},
}


def _run(tmp_path, data):
    try:
        r = Runner(case_from_dict(data), out_dir=tmp_path / "o")
        assert r.run() == 0
    finally:
        setup_logging(None)
    return r, tmp_path / "o"


def test_settling_before_the_release(tmp_path):
    """Outputs from t = -0.03 s; the liquid stays behind the shut gate until t = 0 (its front is the block's
    last column), and flows out under the gate once it lifts (front 2 l0 beyond its place at the release by
    t = 0.04 s)."""
    _, out = _run(tmp_path, CASE)
    d = read_csv_columns(out / "diagnostics.csv")
    t = np.asarray(d["t"], float)
    assert t[0] == pytest.approx(-0.03) and t[-1] == pytest.approx(0.04)
    front = np.asarray(d["front_x"], float)
    assert np.all(front[t <= 1e-9] < 0.05), front
    assert front[-1] > front[np.argmin(np.abs(t))] + 2 * 0.005, front


def test_a_start_after_zero_is_refused():
    with pytest.raises(ConfigError, match="time.start"):
        case_from_dict(dict(CASE, time={"start": 0.1, "end": 0.2}))


def test_liquid_lost_is_named_in_the_summary_and_the_report(tmp_path):
    """A run whose liquid leaves the tank (here: 3 % of it, counted as lost by hand after the run) says so: the
    summary line gives the count and the share, a warning names the 1 % threshold, and the report's row
    flags it; a run that loses nothing has a plain row."""
    r, out = _run(tmp_path, dict(CASE, time={"end": 0.01}))
    assert liquid_lost_cell(load_run(out)) == "0 (0.0 %)"
    lost = int(round(0.03 * r.sim.num_fluid))
    r.sim.ps.lost[None] = lost
    note = r._liquid_lost_note()
    assert note == f"; liquid lost: {lost} particles ({100.0 * lost / r.sim.num_fluid:.1f} %)"
    run = load_run(out)
    run.diagnostics["lost_particles"] = np.array([0.0, float(lost)])
    run.diagnostics["fluid_particles"] = np.array([float(r.sim.num_fluid), float(r.sim.num_fluid - lost)])
    cell = liquid_lost_cell(run)
    assert cell.startswith(f"**{lost} (3.0 %)") and f"above {100 * LIQUID_LOSS_WARN:g} %" in cell, cell
