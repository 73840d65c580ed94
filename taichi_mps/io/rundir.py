"""Output-folder rules: which run a folder holds, and what a new run or a restart may do with it.

A run never deletes or rewrites output it did not write itself. Each run has a run id (in
``run_info.json`` and in every checkpoint's metadata).

* A fresh run needs a missing or empty folder. A folder holding another run is refused (exit 2) unless
  ``--overwrite`` is given; then it is cleared as a whole first. A non-empty folder that is not a
  taichi-mps output folder (no ``run_info.json``) is never cleared.
* A restart into the folder of its own run (same run id) continues it when the checkpoint is the
  newest one there: what that run wrote after the checkpoint (a run killed or diverged after it)
  is dropped and written again. From an older checkpoint it is refused unless ``--overwrite``:
  then everything of that run after the checkpoint (rows, series entries, VTU/PNG files, later
  checkpoints) is removed, so series, diagnostics and checkpoints agree.
* A restart into a missing or empty folder starts a new run there (a branch) from the checkpoint.
* A restart into a folder holding another run is treated like a fresh run into it.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

CKPT_RE = re.compile(r"^checkpoint_step(\d{9})\.npz$")
INDEXED_RE = re.compile(r"^(?:particles|cylinders|frame)_(\d{6})\.(?:vtu|png)$")


class OutputDirError(Exception):
    """The output folder cannot be used as asked (bad input: exit 2)."""


def new_run_id() -> str:
    return uuid.uuid4().hex[:16]


@dataclass
class FolderState:
    path: Path
    exists: bool = False
    entries: list[str] = field(default_factory=list)
    run_info: Optional[dict] = None
    checkpoints: list[tuple[int, str]] = field(default_factory=list)   # (steps, name), ascending

    @property
    def run_id(self) -> Optional[str]:
        return (self.run_info or {}).get("run_id")

    def describe(self) -> str:
        n = len(self.entries)
        if self.run_info is None:
            shown = ", ".join(sorted(self.entries)[:5]) + (", ..." if n > 5 else "")
            return f"{n} entries ({shown}) and no run_info.json: it is not a taichi-mps output folder"
        ri = self.run_info
        last = f", newest checkpoint {self.checkpoints[-1][1]}" if self.checkpoints else ", no checkpoint"
        return (f"the run {ri.get('run_id', '(no run id)')} of case {ri.get('case', '?')!r} started "
                f"{ri.get('start_time', '?')} ({n} entries{last})")


def inspect(path) -> FolderState:
    path = Path(path)
    st = FolderState(path)
    if not path.is_dir():
        return st
    st.exists = True
    st.entries = [p.name for p in path.iterdir()]
    info = path / "run_info.json"
    if info.is_file():
        try:
            doc = json.loads(info.read_text(encoding="utf-8"))
            st.run_info = doc if isinstance(doc, dict) else {}
        except (OSError, ValueError, UnicodeDecodeError):
            st.run_info = {}
    ck = path / "checkpoints"
    if ck.is_dir():
        st.checkpoints = sorted((int(m.group(1)), p.name) for p in ck.iterdir() if (m := CKPT_RE.match(p.name)))
    return st


def check_output_path(path) -> None:
    """A file where a folder should be, or a folder that cannot be written: OutputDirError / PermissionError."""
    path = Path(path)
    if str(path).strip() == "":
        raise OutputDirError("output folder: empty path")
    probe = path
    while True:
        if probe.exists():
            if not probe.is_dir():
                what = "the output folder" if probe == path else f"a parent folder of {path}"
                raise OutputDirError(f"output dir {path}: {probe} exists and is not a folder ({what}); "
                                     "choose another -o")
            if not os.access(probe, os.W_OK | os.X_OK):
                raise PermissionError(f"output dir {path}: {probe} is not writable")
            return
        parent = probe.parent
        if parent == probe:
            return
        probe = parent


@dataclass
class Plan:
    mode: str          # fresh | clear | continue | rewind | branch
    run_id: str
    state: FolderState
    parent_run_id: Optional[str] = None


def plan(path, overwrite: bool, restart_meta: Optional[dict] = None, restart_path=None) -> Plan:
    """Decide what a run may do with ``path`` (nothing is changed here)."""
    check_output_path(path)
    st = inspect(path)
    how = ("choose another folder with -o, or pass --overwrite to clear it and start again" if restart_meta is None
           else "choose another folder with -o (the restart then starts a new run there from the checkpoint), "
                "or pass --overwrite to clear it")
    if restart_meta is not None:
        rid = restart_meta.get("run_id")
        same = st.exists and rid is not None and st.run_id == rid
        if not same and rid is None and st.run_info is not None and st.run_id is None and restart_path is not None:
            # a checkpoint and folder from before run ids: the same run when the checkpoint lies in its folder
            try:
                same = Path(restart_path).resolve().parent == (Path(path) / "checkpoints").resolve()
            except OSError:
                same = False
        if same:
            rid = rid or new_run_id()
            steps = int(restart_meta.get("steps", -1))
            later = [name for s, name in st.checkpoints if s > steps]
            if not later:
                return Plan("continue", rid, st)
            if overwrite:
                return Plan("rewind", rid, st)
            raise OutputDirError(
                f"output dir {path} holds this run up to checkpoint {later[-1]}, after {Path(restart_path).name} "
                f"(t = {restart_meta.get('t', float('nan')):.6g} s): restarting here would discard "
                f"{len(later)} later checkpoint(s) and the output after it. Restart from "
                f"{path}/checkpoints/{later[-1]} to continue, use -o NEW_FOLDER to branch from this checkpoint, "
                "or --overwrite to drop everything of this run after the checkpoint")
        if not st.entries:
            return Plan("branch", new_run_id(), st, parent_run_id=rid)
    elif not st.entries:
        return Plan("fresh", new_run_id(), st)
    # a folder holding something else
    if st.run_info is None:
        raise OutputDirError(f"output dir {path} holds {st.describe()}; it is never cleared, even with "
                             "--overwrite: choose another folder with -o")
    if not overwrite:
        raise OutputDirError(f"output dir {path} already holds {st.describe()}; {how}")
    return Plan("clear", new_run_id(), st,
                parent_run_id=restart_meta.get("run_id") if restart_meta is not None else None)


def clear_folder(path) -> None:
    """Remove everything in ``path`` (a taichi-mps output folder, checked by :func:`plan`)."""
    for p in Path(path).iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def drop_after(path, output_index: int, steps: int) -> list[str]:
    """Remove this run's VTU/PNG files with an index above ``output_index`` and checkpoints after ``steps``."""
    path = Path(path)
    removed = []
    for sub in ("vtu", "frames"):
        d = path / sub
        if d.is_dir():
            for p in d.iterdir():
                m = INDEXED_RE.match(p.name)
                if m and int(m.group(1)) > output_index:
                    p.unlink()
                    removed.append(f"{sub}/{p.name}")
    d = path / "checkpoints"
    if d.is_dir():
        for p in d.iterdir():
            m = CKPT_RE.match(p.name)
            if m and int(m.group(1)) > steps:
                p.unlink()
                removed.append(f"checkpoints/{p.name}")
    return removed


def config_diff(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Key paths whose values differ between two plain config dicts: 'key: old -> new'."""
    out = []
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(old) + [k for k in new if k not in old]:
            sub = f"{prefix}.{k}" if prefix else str(k)
            if k not in new:
                out.append(f"{sub}: {old[k]!r} in the checkpoint, absent now")
            elif k not in old:
                out.append(f"{sub}: absent in the checkpoint, {new[k]!r} now")
            else:
                out += config_diff(old[k], new[k], sub)
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new)):
            out += config_diff(a, b, f"{prefix}[{i}]")
        return out
    if old != new:
        out.append(f"{prefix or '<case>'}: {old!r} in the checkpoint, {new!r} now")
    return out
