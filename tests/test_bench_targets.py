"""tools/bench_targets.py's verdicts on made-up measurements (no Taichi): the table must say met only where the
median round meets the target, and fit the cost exponent of ms/step ~ N^k."""
import pytest

from tools import bench_targets as bt


def run(n, ms, init=0.5, first=1.5):
    return {"particles": n, "ms_per_step": ms, "particle_steps_per_s": n / ms * 1e3, "init_s": init,
            "first_step_s": first}


def whole(steps_per_s, stopped=None):
    return {"particles": 9003, "run_to": 0.3, "set": [], "stopped": stopped,
            "run": {"particle_steps_per_s": steps_per_s, "t_reached": 0.1 if stopped else 0.3}}


def test_exponent_of_a_power_law():
    """ms = c N^1.25 exactly: the fit gives 1.25 (to round-off)."""
    pts = [(n, 3e-4 * n ** 1.25) for n in (5000, 9000, 20000, 80000, 300000)]
    assert bt.fit_exponent(pts) == pytest.approx(1.25, abs=1e-12)


def test_verdicts():
    """9k: rounds at 900k, 600k, 500k particle-steps/s (target 800k): best meets it, the median does not;
    20k: 800k, 500k, 444k; the exponent of the fastest rounds ln(25/10)/ln(20/9) = 1.15 and of the medians
    ln(40/15)/ln(20/9) = 1.23, both above 1.1; start-up from the rounds after the first only (the first one compiles);
    whole runs to 0.3 s at 850k, 700k, 750k (one that diverged, named in the row, and one that failed left out): in
    some rounds; all diverged: not measured."""
    runs = {"9000": [run(9000, 10.0, first=30.0), run(9000, 15.0), run(9000, 18.0)],
            "20000": [run(20000, 25.0), run(20000, 40.0), run(20000, 45.0)],
            "80000": [{"error": ["boom"]}]}
    res = {"runs": runs,
           "precision": {"9000": {"ratio_per_round": [1.2, 1.6, 1.3], "ppe_iterations": {"f64": 28, "f32": 29}}},
           "coupled": {"two_fluid": [{"coupling_ms": 1.0, "ms_per_step": 10.0}, {"coupling_ms": 3.0, "ms_per_step": 10.0}]},
           "whole_runs": [whole(850e3), whole(700e3), whole(750e3), whole(990e3, stopped="diverged"),
                          {"error": ["boom"]}]}
    rows = {r["target"]: r for r in bt.verdicts(res)}
    assert rows["800k particle-steps/s at 9.0k"]["verdict"] == "in some rounds"
    assert rows["800k particle-steps/s at 9.0k"]["median"] == "600k"
    assert rows["700k particle-steps/s at 20.0k"]["verdict"] == "in some rounds"
    assert not any("80.0k" in t for t in rows)                     # a failed size gives no row
    k = next(r for t, r in rows.items() if t.startswith("cost per step"))
    assert (k["best"], k["median"], k["verdict"]) == ("k = 1.15 (fastest rounds)", "k = 1.23", "not met")
    f32 = next(r for t, r in rows.items() if t.startswith("f32"))
    assert (f32["best"], f32["median"], f32["verdict"]) == ("1.60x", "1.30x", "in some rounds")
    st = next(r for t, r in rows.items() if t.startswith("start-up"))
    assert (st["best"], st["verdict"]) == ("2.00 s", "met")       # the 30 s first round is left out
    assert rows["Zhang case, two_fluid: coupling <= 25% of the step"]["median"] == "20.0%"
    assert "| verdict |" in bt.table(list(rows.values()))
    w = rows["800k particle-steps/s at 9.0k, whole run to 0.3 s (1 of 4 runs diverged, at t = 0.100 s)"]
    assert (w["best"], w["median"], w["verdict"]) == ("850k", "750k", "in some rounds")   # the failed run left out
    res["whole_runs"] = [whole(990e3, stopped="diverged")]
    w = [r for r in bt.verdicts(res) if "whole run" in r["target"]]
    assert len(w) == 1 and w[0]["verdict"] == "not measured" and "1 of 1 runs diverged" in w[0]["target"]
