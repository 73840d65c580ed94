"""I/O layer: atomic writes, VTU + series, diagnostics CSV, checkpoints, run info, progress."""
from __future__ import annotations

import io
import json
import os
import stat
import time

import meshio
import numpy as np
import pytest

from taichi_mps.io import output
from taichi_mps.io.output import (CheckpointError, CsvLog, VtuSeries, atomic_path, atomic_write_bytes,
                               atomic_write_text, load_checkpoint, prepare_output_dir, read_csv,
                               save_checkpoint, write_run_info, write_vtu)
from taichi_mps.io.progress import Progress


def _leftovers(d):
    """Temporary files the atomic writers may have left behind."""
    return [p.name for p in d.iterdir() if ".tmp" in p.name]


# ---------------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------------
def test_atomic_write_text_and_bytes(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "hello\n")
    assert p.read_text() == "hello\n"
    atomic_write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert _leftovers(tmp_path) == []
    mode = stat.S_IMODE(os.stat(p).st_mode)
    assert mode == output._FILE_MODE  # like an ordinary file, not mkstemp's 0600


def test_atomic_write_exception_keeps_old_file(tmp_path):
    p = tmp_path / "state.json"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("new but partial")
            raise RuntimeError("crash in mid-write")
    assert p.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_write_failed_replace_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "state.json"
    atomic_write_text(p, "old")

    def fail(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(output.os, "replace", fail)
    with pytest.raises(OSError):
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_write_vtu_exception_leaves_no_partial_file(tmp_path, monkeypatch):
    p = tmp_path / "frame_0000.vtu"

    def partial_write(path, *a, **k):
        with open(path, "w") as f:
            f.write("<?xml version=")  # half a file, then the writer dies
        raise MemoryError("boom")

    monkeypatch.setattr(meshio, "write", partial_write)
    with pytest.raises(MemoryError):
        write_vtu(p, np.zeros((3, 2)), {"p": np.zeros(3)})
    assert not p.exists()
    assert _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# VTU
# ---------------------------------------------------------------------------------------------
def test_write_vtu_roundtrip_2d(tmp_path):
    rng = np.random.default_rng(1)
    n = 37
    pts = rng.random((n, 2))
    vel = rng.random((n, 2))
    p = rng.random(n)
    typ = rng.integers(0, 3, n).astype(np.int32)
    surf = rng.random(n) > 0.5
    path = tmp_path / "f.vtu"
    write_vtu(path, pts, {"pressure": p, "velocity": vel, "type": typ, "surface": surf}, time=0.125)
    m = meshio.read(path)
    assert m.points.shape == (n, 3)
    np.testing.assert_array_equal(m.points[:, :2], pts)
    np.testing.assert_array_equal(m.points[:, 2], 0.0)
    np.testing.assert_array_equal(m.point_data["pressure"], p)
    assert m.point_data["velocity"].shape == (n, 3)
    np.testing.assert_array_equal(m.point_data["velocity"][:, :2], vel)
    np.testing.assert_array_equal(m.point_data["velocity"][:, 2], 0.0)
    np.testing.assert_array_equal(m.point_data["type"], typ)
    np.testing.assert_array_equal(m.point_data["surface"], surf.astype(np.uint8))
    assert m.cells[0].type == "vertex" and len(m.cells[0].data) == n
    assert float(m.field_data["TimeValue"][0]) == 0.125
    assert _leftovers(tmp_path) == []


def test_write_vtu_3d_and_bad_shapes(tmp_path):
    pts = np.arange(12.0).reshape(4, 3)
    write_vtu(tmp_path / "g.vtu", pts, {"v": np.ones((4, 3))})
    np.testing.assert_array_equal(meshio.read(tmp_path / "g.vtu").points, pts)
    with pytest.raises(ValueError, match="points"):
        write_vtu(tmp_path / "h.vtu", np.zeros((4, 4)), {})
    with pytest.raises(ValueError, match="'p'"):
        write_vtu(tmp_path / "h.vtu", np.zeros((4, 2)), {"p": np.zeros(5)})
    assert not (tmp_path / "h.vtu").exists()


# ---------------------------------------------------------------------------------------------
# Series index
# ---------------------------------------------------------------------------------------------
def test_series_json_add_reload_truncate(tmp_path):
    path = tmp_path / "case.vtu.series"
    s = VtuSeries(path)
    for i in range(5):
        s.add(tmp_path / f"case_{i:04d}.vtu", 0.1 * i)  # a full path is stored relative to the index
    doc = json.loads(path.read_text())
    assert doc["file-series-version"] == "1.0"
    assert [f["name"] for f in doc["files"]] == [f"case_{i:04d}.vtu" for i in range(5)]
    assert [f["time"] for f in doc["files"]] == [0.1 * i for i in range(5)]

    s2 = VtuSeries(path)  # restart: loads the index
    assert s2.times == s.times
    assert s2.truncate_after(0.2) == 2
    assert [f["name"] for f in json.loads(path.read_text())["files"]] == ["case_0000.vtu", "case_0001.vtu",
                                                                          "case_0002.vtu"]
    s2.add("vtu/case_0003.vtu", 0.3)  # relative names are relative to the index's folder
    assert VtuSeries(path).files[-1] == {"name": "vtu/case_0003.vtu", "time": 0.3}
    assert len(VtuSeries(path)) == 4
    assert _leftovers(tmp_path) == []


def test_series_add_at_earlier_time_drops_later_entries(tmp_path):
    path = tmp_path / "case.vtu.series"
    s = VtuSeries(path)
    for i in range(4):
        s.add(f"case_{i:04d}.vtu", float(i))
    fresh = VtuSeries(path)  # a new run in the same folder
    fresh.add("case_0000.vtu", 0.0)
    assert fresh.files == [{"name": "case_0000.vtu", "time": 0.0}]
    assert json.loads(path.read_text())["files"] == fresh.files


def test_series_bad_file(tmp_path):
    path = tmp_path / "bad.vtu.series"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="series"):
        VtuSeries(path)


# ---------------------------------------------------------------------------------------------
# Diagnostics CSV
# ---------------------------------------------------------------------------------------------
COLS = ["t", "step", "dt", "iters"]


def _rows(path):
    return path.read_text().splitlines()


def test_csv_append_and_precision(tmp_path):
    path = tmp_path / "diag.csv"
    with CsvLog(path, COLS) as log:
        for i in range(4):
            log.append({"t": i / 3, "step": i, "dt": 1 / 3, "iters": np.int64(7)})
            assert len(_rows(path)) == i + 2  # flushed at once
        log.append({"t": 2.0, "step": 9})  # missing columns stay empty
    lines = _rows(path)
    assert lines[0] == "t,step,dt,iters"
    assert lines[-1] == "2.0,9,,"
    cols, data = read_csv(path)
    assert cols == COLS
    np.testing.assert_array_equal(data[:4, 0], [i / 3 for i in range(4)])  # bit for bit
    assert np.isnan(data[4, 2])
    with CsvLog(path, COLS) as log, pytest.raises(ValueError, match="unknown"):
        log.append({"t": 3.0, "bogus": 1})


def test_csv_truncate_after_restart(tmp_path):
    path = tmp_path / "diag.csv"
    with CsvLog(path, COLS) as log:
        for i in range(10):
            log.append({"t": 0.1 * i, "step": i, "dt": 0.1, "iters": 3})
    with CsvLog(path, COLS) as log:  # restart from a checkpoint at t = 0.4
        assert log.truncate_after(0.1 * 4) == 5
        assert [float(r.split(",")[0]) for r in _rows(path)[1:]] == [0.1 * i for i in range(5)]
        log.append({"t": 0.45, "step": 5})
    assert _rows(path)[-1].startswith("0.45,5")
    assert len(_rows(path)) == 7
    assert _leftovers(tmp_path) == []


def test_csv_fresh_run_and_crash_leftovers(tmp_path):
    path = tmp_path / "diag.csv"
    with CsvLog(path, COLS) as log:
        for i in range(5):
            log.append({"t": float(i), "step": i})
    with open(path, "a") as f:
        f.write("5.0,5,0.")  # a crash in mid-row
    with CsvLog(path, COLS) as log:  # the incomplete row is dropped, the rest continued
        assert _rows(path)[-1] == "4.0,4,,"
        log.append({"t": 2.5, "step": 3})  # earlier time: rows from 2.5 on belong to an older run
    assert [r.split(",")[0] for r in _rows(path)[1:]] == ["0.0", "1.0", "2.0", "2.5"]
    with CsvLog(path, COLS) as log:  # a fresh run starting at 0 starts the file again
        log.append({"t": 0.0, "step": 0})
    assert _rows(path) == ["t,step,dt,iters", "0.0,0,,"]
    with CsvLog(path, ["time", "energy"]) as log:  # other columns: a new file
        log.append({"time": 0.0, "energy": 1.5})
    assert _rows(path) == ["time,energy", "0.0,1.5"]


def test_csv_several_rows_per_time(tmp_path):
    path = tmp_path / "cylinders.csv"
    cols = ["id", "t", "x"]
    with CsvLog(path, cols) as log:
        assert log.time_column == "t"
        for t in (0.0, 0.1, 0.2):
            for k in range(3):
                log.append({"id": k, "t": t, "x": k + t})
    assert len(_rows(path)) == 1 + 9
    with CsvLog(path, cols) as log:  # restart at t = 0.1: the rows at 0.1 are kept, those at 0.2 go
        log.truncate_after(0.1)
        for k in range(3):
            log.append({"id": k, "t": 0.15, "x": 0.0})
    assert [r.split(",")[1] for r in _rows(path)[1:]] == ["0.0"] * 3 + ["0.1"] * 3 + ["0.15"] * 3
    with CsvLog(path, cols) as log:  # a fresh run: its first rows replace everything from t = 0 on
        for k in range(3):
            log.append({"id": k, "t": 0.0, "x": 1.0})
    assert _rows(path) == ["id,t,x", "0,0.0,1.0", "1,0.0,1.0", "2,0.0,1.0"]


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------
def test_checkpoint_roundtrip(tmp_path):
    rng = np.random.default_rng(2)
    arrays = {"x": rng.random((100, 2)), "type": rng.integers(0, 4, 100).astype(np.int32),
              "fs": rng.random(100) > 0.5, "disks": np.zeros((0, 3))}
    meta = {"t": np.float64(0.25), "step": np.int64(1234), "digest": "abc", "dt": 1 / 3}
    path = tmp_path / "ckpt_0001.npz"
    save_checkpoint(path, arrays, meta)
    got, m = load_checkpoint(path)
    assert set(got) == set(arrays)
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        np.testing.assert_array_equal(got[k], v)
    assert m == {"t": 0.25, "step": 1234, "digest": "abc", "dt": 1 / 3}
    save_checkpoint(tmp_path / "z.npz", arrays, meta, compress=True)
    np.testing.assert_array_equal(load_checkpoint(tmp_path / "z.npz")[0]["x"], arrays["x"])
    assert _leftovers(tmp_path) == []


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.npz")
    text = tmp_path / "case.yaml"
    text.write_text("domain: {}\n")
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(text)
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(tmp_path / "empty.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a taichi-mps checkpoint"):
        load_checkpoint(tmp_path / "plain.npz")
    save_checkpoint(tmp_path / "good.npz", {"x": np.zeros(1000)}, {"t": 1.0})
    raw = (tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "cut.npz")
    assert issubclass(CheckpointError, ValueError)
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path / "bad.npz", {"__checkpoint__": np.zeros(1)}, {})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "bad.npz", {"x": np.zeros(1)}, {"f": object()})
    assert not (tmp_path / "bad.npz").exists()


def test_checkpoint_failed_write_keeps_previous(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.npz"
    save_checkpoint(path, {"x": np.arange(3.0)}, {"t": 1.0})

    def dying_savez(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"x": np.arange(5.0)}, {"t": 2.0})
    arrays, meta = load_checkpoint(path)
    assert meta == {"t": 1.0} and len(arrays["x"]) == 3
    assert _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Run info and output folder
# ---------------------------------------------------------------------------------------------
def test_run_info(tmp_path):
    path = tmp_path / "run_info.json"
    write_run_info(path, {"arch": "cpu", "precision": "f64", "threads": 2, "digest": np.str_("ab")})
    info = json.loads(path.read_text())
    for key in ("start_time", "command_line", "hostname", "platform", "versions"):
        assert key in info
    for pkg in ("python", "taichi", "numpy", "meshio"):
        assert info["versions"][pkg]
    assert info["versions"]["taichi"].startswith("1.7")
    assert info["arch"] == "cpu" and info["threads"] == 2 and info["digest"] == "ab"
    assert isinstance(info["command_line"], list)
    assert "T" in info["start_time"]


def test_prepare_output_dir_never_deletes(tmp_path, caplog):
    out = tmp_path / "a" / "b"
    assert prepare_output_dir(out, restart=False) == out and out.is_dir()
    keep = out / "case_0042.vtu"
    keep.write_text("previous run")
    with caplog.at_level("WARNING", logger="taichi_mps"):
        prepare_output_dir(out, restart=False)
    assert sum("already holds" in r.message for r in caplog.records) == 1
    prepare_output_dir(out, restart=True)
    assert keep.read_text() == "previous run"
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        prepare_output_dir(tmp_path / "file", restart=False)
    assert (tmp_path / "file").read_text() == "x"


# ---------------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------------
def test_progress_plain_is_throttled():
    buf = io.StringIO()
    t_wall = time.monotonic()
    with Progress(1.0, stream=buf, interval=0.1) as prog:
        step = 0
        while time.monotonic() - t_wall < 0.35:
            prog.update(step * 1e-5, step, {"dt": 1e-5, "iters": 12})
            step += 1
    lines = buf.getvalue().splitlines()
    assert step > 1000
    assert 2 <= len(lines) <= 7  # a line per 0.1 s plus the last one, not one per step
    assert lines[0].startswith("t = 0 / 1 s")
    assert lines[-1].startswith("done: ") and f"step {step - 1}" in lines[-1]
    assert "steps/s" in lines[1] and "ETA" in lines[1] and "iters=12" in lines[1]


def test_progress_disabled_and_interrupted():
    buf = io.StringIO()
    with Progress(1.0, enabled=False, stream=buf) as prog:
        prog.update(0.5, 10, None)
    assert buf.getvalue() == ""
    with pytest.raises(KeyboardInterrupt):
        with Progress(1.0, stream=buf) as prog:
            prog.update(0.1, 1, None)
            raise KeyboardInterrupt
    assert buf.getvalue().splitlines()[-1].startswith("stopped: t = 0.1")


def test_progress_rich_path_runs():
    buf = io.StringIO()
    with Progress(2.0, stream=buf, use_rich=True, refresh=0.0) as prog:
        for i in range(50):
            prog.update(0.01 * i, i, {"dt": 0.01})
    assert "step 49" in buf.getvalue()
