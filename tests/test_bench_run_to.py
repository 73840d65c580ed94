"""tools/bench.py --run-to: a whole dam-break run timed by windows of simulated time. The windows must tile the run
(every step counted once, each window starting where the last ended, the last reaching t_end) and the table's window
(steps warmup .. warmup + steps) must be the steps the table times, so that the ratio of the two throughputs compares
the same kind of figure."""
import pytest

from tools import bench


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


def test_late_state_is_made_once_and_every_round_starts_from_it(tmp_path):
    """--late: the first run writes the state at t >= T, a second run loads it; every round of both starts from that
    state (one thread: deterministic), so each round takes the same PPE iterations as every other."""
    f = tmp_path / "late.npz"
    cfg = {"target": 0, "spacing": 0.01, "late": 0.02, "state_file": str(f), "rounds": 2, "scheme": "cmps-hs",
           "solver": "pcg", "precision": "f64", "threads": 1, "tolerance": 1e-8, "steps": 3, "set": []}
    made = bench.worker_late(cfg)
    assert made["state_made"] and f.exists() and made["state_t"] >= 0.02
    loaded = bench.worker_late(cfg)
    assert not loaded["state_made"] and loaded["state_t"] == made["state_t"]
    its = [r["ppe_iterations"] for r in made["rounds_measured"] + loaded["rounds_measured"]]
    assert len(its) == 4 and len(set(its)) == 1 and its[0] > 0
    assert all(r["phases_ms"]["ppe_solve"] > 0 for r in loaded["rounds_measured"])
    assert not list(tmp_path.glob("*.part.npz"))   # the state was written whole, then moved into place
