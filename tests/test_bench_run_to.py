"""tools/bench.py --run-to: a whole dam-break run timed by windows of simulated time. The windows must tile the run
(every step counted once, each window starting where the last ended, the last reaching t_end) and the table's window
(steps warmup .. warmup + steps) must be the steps the table times, so that the ratio of the two throughputs compares
the same kind of figure."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench  # noqa: E402


def test_run_to_windows_tile_the_run():
    """l0 = 1 cm (the column 15 x 29 particles), to t = 0.05 s in 4 windows, the table's window steps 3..8."""
    cfg = {"target": 0, "spacing": 0.01, "run_to": 0.05, "windows": 4, "scheme": "cmps-hs", "solver": "pcg",
           "precision": "f64", "threads": 1, "tolerance": 1e-8, "steps": 5, "warmup": 3, "set": []}
    r = bench.worker_run_to(cfg)
    assert r["stopped"] is None
    run, windows = r["run"], r["windows"]
    assert len(windows) == 4
    assert sum(w["steps"] for w in windows) == run["steps"]
    assert 0.0 < windows[0]["t_from"] < 0.05 / 4   # from the end of the first step (it compiles: not timed)
    for a, b in zip(windows, windows[1:]):
        assert b["t_from"] == a["t_to"]
    for k, w in enumerate(windows[:-1]):          # each window ends on the first step at or past its edge
        assert w["t_to"] >= 0.05 * (k + 1) / 4 - 1e-12
        assert w["t_to"] - w["dt"] * 1.5 < 0.05 * (k + 1) / 4   # dt: the window's mean step; within one step
    assert windows[-1]["t_to"] == pytest.approx(run["t_reached"]) and run["t_reached"] >= 0.05
    assert all(w["ppe_iterations"] > 0 and w["ppe_iterations_max"] >= w["ppe_iterations"] for w in windows)
    tab = r["table_window"]
    assert tab["steps"] == 5
    # the table's 5 steps are part of the run: their wall time is at most the run's
    assert tab["ms_per_step"] * 5 <= run["wall_s"] * 1e3 + 1e-9
    assert run["throughput_vs_table"] == pytest.approx(tab["ms_per_step"] / run["ms_per_step"])
