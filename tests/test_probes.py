"""Probes (``probes:`` case section, taichi_mps/fluid/probes.py, probes.csv) and the dam-break impact of
Buchner (2002) (cases/dam_break_impact.yaml, taichi_mps.validation.dam_break_impact)."""
import copy
import csv
import math
import shutil

import numpy as np
import pytest
import yaml

from taichi_mps.config import ConfigError, case_from_dict, probe_columns

from helpers import CASES_DIR, cli  # noqa: E402

BASE = {
    "backend": {"threads": 2},
    "domain": {"tank": {"width": 0.2, "height": 0.12}, "particle_spacing": 0.005},
    "fluid": {"blocks": [{"x": [0.0, 0.05], "y": [0.0, 0.1]}]},
    "probes": [{"name": "P1", "kind": "pressure", "position": [0.2, 0.02]},
               {"name": "G1", "kind": "elevation", "x": 0.15},
               {"name": "V1", "kind": "velocity", "position": [0.03, 0.02]}],
    "time": {"end": 0.04},
    "output": {"interval": 0.01, "vtu": False, "checkpoint_every": 1, "progress": False,
               "frames": {"enabled": False}},
}


def errors_of(probes=None, **extra):
    data = copy.deepcopy(BASE)
    if probes is not None:
        data["probes"] = probes
    for key, value in extra.items():
        section, name = key.split("__")
        data.setdefault(section, {})[name] = value
    try:
        case_from_dict(data)
    except ConfigError as exc:
        return exc.errors
    return []


# ---------------------------------------------------------------------------------------------
# Config: every problem named with its key path
# ---------------------------------------------------------------------------------------------
def test_valid_probes_and_their_columns():
    case = case_from_dict(BASE)
    assert [p.kind for p in case.probes] == ["pressure", "elevation", "velocity"]
    assert probe_columns(case.probes) == ["P1", "G1", "V1_u", "V1_v"]
    assert case_from_dict(case.to_dict()) == case        # round trip (the None keys of other kinds)
    assert "probes" not in case_from_dict({**BASE, "probes": []}).physics_dict()   # digest as before probes
    moved = copy.deepcopy(BASE)
    moved["probes"][0]["position"] = [0.2, 0.03]
    assert case_from_dict(moved).digest() != case.digest()   # a restart must keep its probes


@pytest.mark.parametrize("probes, expected", [
    ([{"name": "P1", "kind": "pressur", "position": [0.1, 0.1]}],
     "probes[0].kind: 'pressur' is not one of 'pressure', 'elevation', 'velocity' (did you mean 'pressure'?)"),
    ([{"name": "P1", "kind": "pressure"}], "probes[0].position: required for a pressure probe"),
    ([{"name": "G1", "kind": "elevation"}], "probes[0].x: required for an elevation probe"),
    ([{"name": "P1", "kind": "pressure", "position": [0.1, 0.1], "x": 0.1}],
     "probes[0].x: not a key of a pressure probe (it takes position)"),
    ([{"name": "G1", "kind": "elevation", "x": 0.1, "position": [0.1, 0.1]}],
     "probes[0].position: not a key of an elevation probe (it takes x)"),
    ([{"kind": "pressure", "position": [0.1, 0.1]}], "probes[0].name: required key is missing"),
    ([{"name": "P1", "kind": "pressure", "position": [0.1, 0.1], "radius": 2}], "probes[0].radius: unknown key"),
    ([{"name": "P1", "kind": "pressure", "position": [0.21, 0.1]}],
     "probes[0].position: [0.21, 0.1] lies outside the tank [0, 0.2] x [0, 0.12]"),
    ([{"name": "P1", "kind": "pressure", "position": [0.1, -0.01]}], "probes[0].position: [0.1, -0.01] lies outside"),
    ([{"name": "G1", "kind": "elevation", "x": -0.1}], "probes[0].x: -0.1 lies outside the tank [0, 0.2]"),
    ([{"name": "P1", "kind": "pressure", "position": [0.1]}], "probes[0].position: expected a list of 2 values"),
    ([{"name": "P1", "kind": "pressure", "position": [0.1, 0.1]}, {"name": "P1", "kind": "elevation", "x": 0.1}],
     "probes[1].name: 'P1' gives the column 'P1', which probes[0] (P1) has already"),
    ([{"name": "V", "kind": "velocity", "position": [0.1, 0.1]}, {"name": "V_u", "kind": "elevation", "x": 0.1}],
     "probes[1].name: 'V_u' gives the column 'V_u', which probes[0] (V) has already"),
    ([{"name": "t", "kind": "elevation", "x": 0.1}], "probes[0].name: 't' gives the column 't', which the time column"),
    ([{"name": "P 1", "kind": "elevation", "x": 0.1}], "probes[0].name: 'P 1' is not a valid column name"),
    ([{"name": "a,b", "kind": "elevation", "x": 0.1}], "probes[0].name: 'a,b' is not a valid column name"),
    ([{"name": "1P", "kind": "elevation", "x": 0.1}], "probes[0].name: '1P' is not a valid column name"),
    ([{"name": "P1\n", "kind": "elevation", "x": 0.1}], "probes[0].name: 'P1\\n' is not a valid column name"),
    ([{"name": 7, "kind": "elevation", "x": 0.1}], "probes[0].name: expected a string, got 7"),
    ({"name": "P1"}, "probes: expected a list"),
])
def test_bad_probes_name_the_key_path(probes, expected):
    errs = errors_of(probes)
    assert any(e.startswith(expected) for e in errs), errs


def test_probe_interval_and_probes_without_fluid():
    assert any(e.startswith("output.probe_interval: must be > 0.0") for e in errors_of(output__probe_interval=0.0))
    data = copy.deepcopy(BASE)
    del data["fluid"]
    data["solids"] = {"cylinders": [{"center": [0.1, 0.05], "diameter": 0.01}]}
    with pytest.raises(ConfigError) as exc:
        case_from_dict(data)
    assert "probes: probes read the liquid; this case has no 'fluid' section" in exc.value.errors


def test_bad_probes_exit_2_and_write_nothing(tmp_path):
    bad = copy.deepcopy(BASE)
    bad["probes"] = [{"name": "P1", "kind": "pressure", "position": [0.3, 0.02]},
                     {"name": "P1", "kind": "elevation", "x": 0.1}]
    case = tmp_path / "bad.yaml"
    case.write_text(yaml.safe_dump(bad))
    proc = cli("run", case, "-o", tmp_path / "out", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "probes[0].position: [0.3, 0.02] lies outside the tank" in proc.stderr
    assert "probes[1].name: 'P1' gives the column 'P1', which probes[0] (P1) has already" in proc.stderr
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------
# Readings
# ---------------------------------------------------------------------------------------------
def test_probes_nothing_reaches_read_zero_and_the_floor():
    """At t = 0 and after 20 steps: probes no fluid reaches read exactly 0 (pressure, velocity) and the
    floor (a gauge over dry floor), never NaN; a gauge over the column reads its top H = 0.1 m exactly
    at t = 0 (the top row sits at H - l0/2 on the lattice)."""
    from taichi_mps.simulation import Simulation

    data = copy.deepcopy(BASE)
    data["probes"] = [{"name": "dry_p", "kind": "pressure", "position": [0.15, 0.01]},
                      {"name": "wall_p", "kind": "pressure", "position": [0.2, 0.01]},
                      {"name": "air_p", "kind": "pressure", "position": [0.025, 0.115]},
                      {"name": "dry_g", "kind": "elevation", "x": 0.18},
                      {"name": "col_g", "kind": "elevation", "x": 0.025},
                      {"name": "dry_v", "kind": "velocity", "position": [0.15, 0.05]}]
    sim = Simulation(case_from_dict(data))
    row = sim.probes.sample()
    assert row == [0.0, 0.0, 0.0, 0.0, pytest.approx(0.1, abs=1e-12), 0.0, 0.0]
    for _ in range(20):
        sim.step()
        row = sim.probes.sample()
        assert all(math.isfinite(v) for v in row)
    assert row[:4] == [0.0, 0.0, 0.0, 0.0] and row[5:] == [0.0, 0.0]


@pytest.fixture(scope="module")
def still_column_probes():
    from scenarios import still_column_probes as run
    return run({"scheme": "cmps-hs"}, T=2.0, t_settle=1.0)   # after the start-up transient, as the other still-column tests


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mid_025", "mid_050", "mid_075"])
def test_still_column_pressure_probe_reads_hydrostatic(still_column_probes, name):
    """Still column H = 0.1 m, l0 = H/20, CMPS-HS, mean over every step of t in (1, 2] s: a pressure probe at
    mid-width reads rho g (H - y) within 2 % (issue 11; the MPS liquid compresses about 1 % under its own
    weight, so the surface and the pressure sit up to ~1 % low). Measured 0.992 / 0.991 / 0.982 at
    y = 0.25 / 0.5 / 0.75 H with the default surface test (asymmetry); with n* alone the probe at 0.75 H read
    0.971."""
    value, want = still_column_probes[name]
    assert value == pytest.approx(want, rel=0.02)


@pytest.fixture(scope="module")
def face_probes(still_column_probes):
    """The face sensors in three realizations of the still column: 0.09, 0.10 and 0.11 m wide. Its start-up
    transient is chaotic and the face sensors sit where the wall-pressure bias lives, so one realization's
    reading moves with round-off: over these 3 widths x (floor, left and right wall) single realizations read
    0.977-1.032 rho g (H - y), with MIC(0) at tau = 0.97 and 0.995 alike."""
    from scenarios import still_column_probes as run
    runs = [still_column_probes] + [run({"scheme": "cmps-hs"}, T=2.0, t_settle=1.0, width=w) for w in (0.09, 0.11)]
    return {"floor": [r["floor"] for r in runs], "wall": [r[k] for r in runs for k in ("wall", "wall_right")]}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["floor", "wall"])
def test_still_column_wall_face_probe_reads_hydrostatic(face_probes, name):
    """Sensors on a wall face (the floor at y = 0, mid-width; the left and right walls at y = 0.025 m): fluid-only
    average extrapolated to the face with dp/dn = rho g . n, time mean over t in (1, 2] s, then the mean over
    the three realizations of ``face_probes``: within 2 % of rho g (H - y) (issue 11's probe target; measured
    floor 1.001, walls 1.010; with n* alone the left wall of the 0.1 m column read 1.035, the wall-pressure
    bias of issue 11's cause 3). One realization alone is not a test of it: it scatters by +-2.5 %."""
    ratios = [value / want for value, want in face_probes[name]]
    assert np.mean(ratios) == pytest.approx(1.0, rel=0.02)


@pytest.mark.slow
def test_still_column_gauges_air_and_velocity(still_column_probes):
    """Wave gauges (mid-width and 2 l0 from the wall) read H within 2 % (0.4 l0; the column compresses
    about 1 %: measured 0.984-0.993 H); the probe above the surface reads exactly 0; the velocity probe
    reads the spurious motion only (< 1 mm/s; measured 0.42 mm/s over t in (1, 2] s)."""
    r = still_column_probes
    for name in ("gauge_mid", "gauge_side"):
        assert r[name][0] == pytest.approx(r[name][1], rel=0.02)
    assert r["air"][0] == 0.0
    assert r["vel"][0] < 1e-3


# ---------------------------------------------------------------------------------------------
# probes.csv: written as the run goes, restart rules of diagnostics.csv
# ---------------------------------------------------------------------------------------------
def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def probe_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("probes")
    case = root / "tiny.yaml"
    case.write_text(yaml.safe_dump({**BASE, "output": {**BASE["output"], "probe_interval": 0.003}}))
    ref = cli("run", case, "-o", root / "ref", cwd=root)
    assert ref.returncode == 0, ref.stderr
    part = cli("run", case, "-o", root / "part", "--set", "time.end=0.02", cwd=root)
    assert part.returncode == 0, part.stderr
    return root, case


def test_probes_csv_columns_and_rows(probe_runs):
    """Header t, P1, G1, V1_u, V1_v; one row at t = 0 and then one at the first step at or after each
    multiple of output.probe_interval = 0.003 s (steps of ~1 ms: 14 rows to 0.04 s), no NaN."""
    root, _ = probe_runs
    rows = read_rows(root / "ref" / "probes.csv")
    assert rows[0] == ["t", "P1", "G1", "V1_u", "V1_v"]
    t = np.array([float(r[0]) for r in rows[1:]])
    assert t[0] == 0.0 and len(t) == 14
    assert np.all(np.diff(t) > 0)
    k = np.floor(t[1:] / 0.003 + 1e-9)
    assert np.all(np.diff(k) == 1) and np.all(t[1:] - k * 0.003 < 0.0015)
    assert all(math.isfinite(float(v)) for r in rows[1:] for v in r)


def test_probes_csv_continues_and_rewinds_bit_for_bit(probe_runs, tmp_path):
    """Continue a run stopped at 0.02 s to 0.04 s, and rewind a finished run to its 0.01 s checkpoint
    (--overwrite): probes.csv is the uninterrupted run's file byte for byte (no duplicate, no lost row)."""
    root, case = probe_runs
    want = (root / "ref" / "probes.csv").read_bytes()
    part = tmp_path / "part"
    shutil.copytree(root / "part", part)
    ckpt = (part / "checkpoints" / "latest.txt").read_text().strip()
    proc = cli("run", case, "-o", part, "--restart", part / "checkpoints" / ckpt, cwd=root)
    assert proc.returncode == 0, proc.stderr
    assert (part / "probes.csv").read_bytes() == want
    ref = tmp_path / "ref"
    shutil.copytree(root / "ref", ref)
    from taichi_mps.io.output import load_checkpoint
    first = next(p for p in sorted((ref / "checkpoints").glob("checkpoint_step*.npz"))
                 if abs(load_checkpoint(p)[1]["t"] - 0.01) < 1e-12)
    proc = cli("run", case, "-o", ref, "--restart", first, "--overwrite", cwd=root)
    assert proc.returncode == 0, proc.stderr
    assert (ref / "probes.csv").read_bytes() == want


def test_overwrite_clears_probes_csv(probe_runs, tmp_path):
    """--overwrite clears the folder: a new run to 0.01 s keeps none of the earlier run's rows (its file is
    the earlier run's rows up to 0.01 s: the same steps)."""
    root, case = probe_runs
    out = tmp_path / "ref"
    shutil.copytree(root / "ref", out)
    proc = cli("run", case, "-o", out, "--overwrite", "--set", "time.end=0.01", cwd=root)
    assert proc.returncode == 0, proc.stderr
    rows = read_rows(out / "probes.csv")
    assert rows == [r for r in read_rows(root / "ref" / "probes.csv") if r[0] == "t" or float(r[0]) <= 0.01]
    assert float(rows[-1][0]) <= 0.01 and len(rows) == 5   # header, t = 0 and three rows


def test_a_killed_run_keeps_its_probe_rows(tmp_path):
    """SIGKILL during a run: probes.csv holds complete rows, in time order, up to at least the output time
    before the last diagnostics row (rows are flushed at every output time)."""
    import subprocess
    import sys
    import time

    from helpers import ENV

    data = {**BASE, "time": {"end": 5.0}, "output": {**BASE["output"], "checkpoint_every": 0}}
    case = tmp_path / "long.yaml"
    case.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "taichi_mps", "run", str(case), "-o", str(out)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            diag = out / "diagnostics.csv"
            if diag.exists() and len(read_rows(diag)) >= 5:   # header, t = 0 and three more outputs
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.kill()
    finally:
        proc.wait()
    t_out = [float(r[0]) for r in read_rows(out / "diagnostics.csv")[1:]]
    rows = read_rows(out / "probes.csv")
    assert rows[0] == ["t", "P1", "G1", "V1_u", "V1_v"]
    assert all(len(r) == 5 for r in rows[1:-1])      # the last line may be cut off by the kill
    t = [float(r[0]) for r in rows[1:-1]]
    assert t == sorted(t) and len(set(t)) == len(t)
    assert t[-1] >= t_out[-2] - 1e-12


# ---------------------------------------------------------------------------------------------
# Dam-break impact: Buchner (2002), sensor P1
# ---------------------------------------------------------------------------------------------
def test_impact_case_ships_sensor_p1():
    from taichi_mps.config import load_case
    case = load_case(CASES_DIR / "dam_break_impact.yaml")
    p1 = next(p for p in case.probes if p.name == "P1")
    assert p1.kind == "pressure" and p1.position == (3.22, 0.16)
    assert case.domain.tank.width == 3.22 and case.fluid.blocks[0].x == (0.0, 1.2) and case.fluid.blocks[0].y == (0.0, 0.6)


def test_impact_comparison_of_the_experiment_with_itself():
    """compare_impact of Buchner's record against itself: zero errors, the experiment's arrival T = 2.48; the
    moving average of a constant is that constant."""
    from taichi_mps.data import read_buchner_p1
    from taichi_mps.validation import compare_impact
    T, P = read_buchner_p1()
    c = compare_impact(np.concatenate([[0.0, T[0] - 1e-6], T]), np.concatenate([[0.0, 0.0], P]))
    assert c["arrival_error"] == 0.0 and c["average_max_error"] < 1e-12 and c["peak_ratio"] == 1.0
    assert c["arrival_ref"] == pytest.approx(2.478, abs=0.005)
    from taichi_mps.validation import moving_average
    g, a = moving_average([0.0, 0.3, 0.31, 1.0], [0.5, 0.5, 0.5, 0.5])
    assert g[0] == pytest.approx(0.1) and g[-1] <= 0.9 + 1e-9 and np.allclose(a, 0.5)


@pytest.fixture(scope="module")
def impact():
    from taichi_mps.validation import dam_break_impact
    return dam_break_impact(20, {"scheme": "cmps-hs"}, threads=2, T_end=6.0)


IMPACT_FIGURES = ("measured at H/l0 = 20, CMPS-HS (asymmetry surface test, MIC(0) in Eisenstat's form, tau = 0.995): "
                  "arrival T = 2.80 against 2.48 (+0.32); the moving average is 0.89 rho g H below the experiment's "
                  "at T = 2.83 (RMS 0.43 over [2.7, 5.5]). These figures move with round-off (the CPU's code "
                  "generation, the step): with dt_max = 0.90 / 0.95 / 1.0 ms arrival +0.15 / +0.34 / +0.32, largest "
                  "difference 0.87 / 1.11 / 0.89, all far outside the targets; an earlier machine gave +0.32, 0.66 "
                  "and 0.34. The water reaches "
                  "the wall at the experiment's time, but the run-up sheet over the sensor is 1-2 particles thick "
                  "(H/l0 = 30, T = 2.6-2.75: 2-6 fluid particles within 2.1 l0, n*/n0 0.4-0.9, all free surface, "
                  "p = 0); H/l0 = 30 / 40 / 60 with n* alone: arrival +0.31 / +0.26 / +0.17, average 0.65 / 0.69 / 0.67 "
                  "off (tools/bench_impact.py)")


@pytest.mark.slow
@pytest.mark.xfail(reason=IMPACT_FIGURES, strict=True)
def test_impact_arrives_at_the_experiments_time(impact):
    """Issue 11: the impact (first P1 > 0.1 rho g H) arrives within 0.1 T of the experiment's (T = 2.48)."""
    assert abs(impact["arrival_error"]) <= 0.1


@pytest.mark.slow
@pytest.mark.xfail(reason=IMPACT_FIGURES, strict=True)
def test_impact_moving_average_follows_the_experiment(impact):
    """Issue 11: the 0.2-T moving average of P1 within 0.05 rho g H of the experiment's over T in [2.7, 5.5]."""
    assert impact["average_max_error"] <= 0.05


@pytest.mark.slow
@pytest.mark.xfail(reason="the peak of the average is the top of a noisy bump that moves with round-off, so it "
                   "lands inside or outside 20 % by chance: at H/l0 = 20 0.70 / 0.85 / 0.995 of the experiment's with "
                   "dt_max = 0.95 / 1.0 / 0.90 ms on this machine, 0.72-0.96 over 11 realizations on an earlier one, "
                   "and 0.725 for the mean record of the three; H/l0 = 30 / 40 / 60 gave 0.80 / 0.69 / 0.74 with n* "
                   "alone (README)", strict=False)
def test_impact_peak_of_the_average(impact):
    """Issue 11: the peak of the 0.2-T moving average within 20 % of the experiment's (0.750 rho g H, the
    second bump at T = 5.85). Not met robustly at H/l0 = 20 (see the xfail's figures): a realization may pass."""
    assert impact["peak_ratio"] == pytest.approx(1.0, abs=0.2)


@pytest.mark.slow
def test_impact_run_is_sane(impact):
    """What the impact run must do at any resolution: P1 finite throughout, dry (exactly 0) until the front
    has crossed the 2.02 m to the wall (T < 2, the front moves at most 2 sqrt(gH): T >= 1.68), and wet after
    the impact: its mean over T in [4, 5.5] above 0.1 rho g H (the experiment's: 0.54; measured 0.30 / 0.31 /
    0.28 with dt_max = 1.0 / 0.95 / 0.90 ms). The mean, not the smallest value of the 0.2-T moving average,
    which dips with round-off between the run-up's surges (-0.03 / 0.06 / 0.08 for the same three runs)."""
    T, P = impact["T"], impact["P"]
    assert np.all(np.isfinite(P))
    assert np.all(P[T < 1.68] == 0.0)
    window = (T >= 4.0) & (T <= 5.5)
    assert window.sum() > 100 and P[window].mean() > 0.1
