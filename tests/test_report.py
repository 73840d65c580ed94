"""``taichi-mps report`` and taichi_mps.io.analysis: clustering and wall counts on synthetic positions, the
report of two tiny runs (the cylinder dam break at l0 = 2.5 mm and the dry collapse, 0.12 s each) and
bad input."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_mps.io.analysis import clusters, nearest_index, wall_counts, wall_gaps
from taichi_mps.cli import main

REPO = Path(__file__).resolve().parents[1]
D, W = 0.01, 0.26


# ---------------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------------
def test_clusters_known_groups_in_any_order():
    # touching pair + one at 0.5 D gap | gap 1.5 D | two | far away
    x = np.array([0.0, 0.01, 0.025, 0.05, 0.06, 0.2])
    rng = np.random.default_rng(3)
    for _ in range(5):
        assert clusters(rng.permutation(x), D) == [3, 2, 1]
    assert clusters([], D) == []
    assert clusters([0.1], D) == [1]


def test_clusters_gap_threshold_is_one_diameter():
    assert clusters([0.0, 0.0199], D) == [2]          # surface gap 0.99 D: same group
    assert clusters([0.0, 0.0201], D) == [1, 1]       # 1.01 D: a new group
    # other radii: the gap is between surfaces
    assert clusters([0.0, 0.03], D, radii=[0.01, 0.01]) == [2]     # gap 0.01 = D: not wider
    assert clusters([0.0, 0.0302], D, radii=[0.01, 0.01]) == [1, 1]


def test_wall_counts_definition():
    R = D / 2
    left_in, left_out = R + 3 * D - 1e-9, R + 3 * D + 1e-4       # wall gap 3 D: counted; a bit more: not
    right_in, right_out = W - R - 2 * D + 1e-9, W - R - 2 * D - 1e-4
    x = np.array([R, left_in, left_out, 0.13, right_out, right_in, W - R])
    assert wall_counts(x, W, D) == (2, 2)
    lg, rg = wall_gaps(x, W, R)
    assert lg[0] == pytest.approx(0.0) and rg[-1] == pytest.approx(0.0)


def test_nearest_index_tolerance():
    t = [0.0, 0.02, 0.04]
    assert nearest_index(t, 0.021, 0.01) == 1
    assert nearest_index(t, 0.1, 0.01) is None
    assert nearest_index([], 0.0, 1.0) is None


# ---------------------------------------------------------------------------------------------
# Two tiny runs
# ---------------------------------------------------------------------------------------------
def _run(case: str, out: Path, *overrides: str) -> None:
    cmd = [sys.executable, "-m", "taichi_mps", "run", str(REPO / "cases" / case), "-o", str(out), "--no-progress",
           "--set", "time.end=0.12", "--set", "output.interval=0.02", "--set", "output.frames.enabled=false",
           "--set", "output.checkpoint_every=0"]
    for o in overrides:
        cmd += ["--set", o]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("report_runs")
    wet, dry = base / "wet", base / "dry"
    _run("dam_break_cylinders.yaml", wet, "domain.particle_spacing=0.0025", "time.start=-0.02")   # a short settling
    _run("dry_collapse.yaml", dry)
    return wet, dry


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "rep"
    assert main(["report", str(runs[0]), str(runs[1]), "-o", str(out)]) == 0
    return out


def _png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _table(md: str) -> dict[str, list[str]]:
    rows = {}
    for line in md.splitlines():
        if line.startswith("| ") and not line.startswith("| ---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def test_report_files_and_pngs(report):
    from taichi_mps.io.report import CELL_W, DPI, PLOTS

    for name in PLOTS + ("report.md",):
        assert (report / name).is_file(), name
    assert not list(report.glob(".*.tmp*"))
    snap = _png(report / "snapshots.png")
    assert snap.shape[1] == round((0.9 + CELL_W * 2 + 1.1) * DPI)           # two runs as columns
    assert 0.75 * snap.shape[1] < snap.shape[0] < 1.2 * snap.shape[1]        # three times as rows
    # filled orange disks (the cylinders) and coloured liquid (viridis: green/blue, not grey)
    orange = np.all(np.abs(snap - [0xF2, 0x8E, 0x2B]) < 20, axis=2)
    assert orange.sum() > 3000
    rgb_spread = snap.max(axis=2) - snap.min(axis=2)
    liquid = (rgb_spread > 60) & ~orange & (snap[..., 1] > snap[..., 0])
    assert liquid.sum() > 2000
    for name in PLOTS[1:]:
        img = _png(report / name)
        assert img.shape[1] == 700 and img.shape[0] >= 300, name
        assert img.std() > 10, f"{name} looks blank"
        assert (img.min(axis=2) < 200).mean() > 0.01, f"{name}: almost nothing drawn"


def _nearest_rows(path: Path, t: float, dt: float) -> list[dict]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    times = sorted({float(r["t"]) for r in rows})
    tn = min(times, key=lambda s: abs(s - t))
    if abs(tn - t) > dt / 2 + 1e-9:
        return []
    return [r for r in rows if abs(float(r["t"]) - tn) < 1e-12]


def _groups_from_csv(rows: list[dict]) -> list[int]:
    xs = sorted(float(r["x"]) for r in rows)
    sizes, n = [], 1
    for a, b in zip(xs, xs[1:]):
        if b - a - D > D:
            sizes.append(n)
            n = 1
        else:
            n += 1
    return sizes + [n]


def test_report_numbers_equal_the_csvs(runs, report):
    table = _table((report / "report.md").read_text())
    assert table["figure"] == ["wet (overlap_mixed)", "dry (DEM only)"]
    for col, run in enumerate(runs):
        for t in (0.1, 0.3, 0.5):
            rows = _nearest_rows(run / "cylinders.csv", t, 0.02)
            g = table[f"groups at {t:g} s (sizes, left to right)"][col]
            r_cell = table[f"at the right wall (gap <= 2 D) at {t:g} s"][col]
            l_cell = table[f"at the left wall (gap <= 3 D) at {t:g} s"][col]
            if not rows:   # the runs end at 0.12 s
                assert g == r_cell == l_cell == "n/a"
                continue
            sizes = _groups_from_csv(rows)
            assert g == f"{len(sizes)} ({', '.join(map(str, sizes))})"
            xs = np.array([float(r["x"]) for r in rows])
            assert int(r_cell) == int(np.sum(W - xs - D / 2 <= 2 * D))
            assert int(l_cell) == int(np.sum(xs - D / 2 <= 3 * D))
            diag = _nearest_rows(run / "diagnostics.csv", t, 0.02)[0]
            com = table[f"cylinders' centre of mass x, y at {t:g} s [m]"][col]
            assert com == f"{float(diag['dem_com_x']):.4f}, {float(diag['dem_com_y']):.4f}"
            front = table[f"water front x at {t:g} s [m]"][col]
            assert front == (f"{float(diag['front_x']):.4f}" if col == 0 else "n/a")
    # the stack starts against the left wall: many cylinders there at 0.1 s, none at the right wall
    assert int(table["at the left wall (gap <= 3 D) at 0.1 s"][0]) >= 10
    assert table["coupling model"][0] == "overlap_mixed"


def test_report_bad_input_writes_nothing(runs, tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["report", str(tmp_path / "missing"), "-o", str(out)]) == 2
    assert "missing: no such folder" in capsys.readouterr().err
    not_run = tmp_path / "notrun"
    not_run.mkdir()
    (not_run / "x.txt").write_text("x")
    assert main(["report", str(runs[0]), str(not_run), "-o", str(out)]) == 2
    assert "not a taichi-mps run folder" in capsys.readouterr().err
    empty = tmp_path / "empty_run"
    empty.mkdir()
    for name in ("run_info.json", "config.resolved.yaml"):
        shutil.copy(runs[1] / name, empty / name)
    assert main(["report", str(empty), "-o", str(out)]) == 2
    assert "no output (diagnostics.csv missing)" in capsys.readouterr().err
    (empty / "diagnostics.csv").write_text((runs[1] / "diagnostics.csv").read_text().splitlines()[0] + "\n")
    assert main(["report", str(empty), "-o", str(out)]) == 2
    assert "no output (diagnostics.csv has no rows)" in capsys.readouterr().err
    assert main(["report", str(runs[1]), "-o", str(out), "--times", "0.1,abc"]) == 2
    assert "--times" in capsys.readouterr().err
    # a VTU file listed in the series but gone: found before anything is written
    broken = tmp_path / "broken"
    shutil.copytree(runs[1], broken)
    (broken / "vtu" / "cylinders_000005.vtu").unlink()           # t = 0.1 s
    assert main(["report", str(broken), "-o", str(out)]) == 2
    assert "cylinders_000005.vtu: listed in the VTU series but missing" in capsys.readouterr().err
    assert not out.exists()


def test_report_cli_subprocess(runs, tmp_path):
    """The installed entry point: one run, times of our choosing; exit 0, the table has a column per run."""
    out = tmp_path / "rep1"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "taichi_mps", "report", str(runs[1]), "-o", str(out),
                           "--times", "0.04,0.12", "--color-by", "pressure"], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    table = _table((out / "report.md").read_text())
    assert table["figure"] == ["dry (DEM only)"]
    assert table["output time used for 0.12 s [s]"] == ["0.12"]
    assert json.loads((runs[1] / "run_info.json").read_text())["cylinders"] == 33


def test_front_against_martin_moyce_finds_a_start_delay():
    """A synthetic dam-break run whose front runs dT = 0.2 ahead of the Martin & Moyce curve (as the
    simulations do: the experiment's gate starts it late): the raw RMS error is large, the fitted start
    delay is 0.2 and the error after it is ~0."""
    import math

    from taichi_mps.io.analysis import RunData, front_against_martin_moyce
    from taichi_mps.data import read_martin_moyce

    a, l0, g = 0.05715, 0.005715, 9.81
    T, Z = read_martin_moyce()
    Ts = np.linspace(0.0, 3.6, 200)
    Zs = np.interp(Ts + 0.2, T, Z)
    scale = math.sqrt(2 * g / a)
    cfg = {"domain": {"particle_spacing": l0, "tank": {"width": 5 * a}}, "gravity": [0.0, -g],
           "fluid": {"blocks": [{"x": [0.0, a], "y": [0.0, 2 * a]}]}, "output": {"interval": 0.001}}
    run = RunData(path=Path("."), name="synthetic", model=None, config=cfg, run_info={},
                  diagnostics={"t": Ts / scale, "front_x": Zs * a - 0.5 * l0}, cylinders=None, width=5 * a,
                  diameter=None, interval=0.001)
    m = front_against_martin_moyce(run)
    assert m["delay_T"] == pytest.approx(0.2, abs=0.011)
    assert m["rms_delay"] < 0.01 < 0.05 < m["rms_raw"]
    cfg["solids"] = {"cylinders": []}          # not a plain dam break: no metric
    assert front_against_martin_moyce(run) is None
