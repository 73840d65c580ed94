"""The repository stands alone: nothing in it points above its root, and a fresh clone finds its
reference data (taichi_mps/data/) without any folder beside it."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Built from pieces so this file does not match itself.
_UP = r"\.\." + r"[/\\]"
_SH = "sha" + "red"
OUTSIDE = [
    re.compile(_UP + _SH),                               # a folder beside the repository, by relative path
    re.compile(r"""["']""" + _SH + r"""["']"""),          # the same folder as a path component string
    re.compile("/" + "work" + "/"),                      # an absolute path of this machine
    re.compile(r"parents\[\d+\]\.parent\b"),             # the folder above the repository
    re.compile(r"ROOT\.parent\b"),
]


def repo_files() -> list[Path]:
    """Tracked files (``git ls-files``), or every file under the root outside ignored folders."""
    git = shutil.which("git")
    if git and (ROOT / ".git").exists():
        res = subprocess.run([git, "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, timeout=60)
        if res.returncode == 0:
            return [ROOT / p for p in res.stdout.decode().split("\0") if p]
    skip = {".git", ".venv", "out", "__pycache__", ".pytest_cache", "build"}
    return [p for p in ROOT.rglob("*") if p.is_file() and not (skip & set(p.relative_to(ROOT).parts))]


def test_no_reference_above_the_repository_root():
    files = [p for p in repo_files() if p.is_file()]
    assert any(p.name == "README.md" for p in files) and any(p.suffix == ".py" for p in files)
    hits = []
    for p in files:
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            for pat in OUTSIDE:
                if pat.search(line):
                    hits.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not hits, "references outside the repository:\n" + "\n".join(hits)


def test_the_patterns_catch_what_they_are_for():
    """The check above can fail: each pattern matches the kind of line it is meant to catch."""
    bad = ["see `../" + _SH + "/physics.md`", 'ROOT / "' + _SH + '" / "data"',
           "/wo" + "rk/shared/data/x.csv", "Path(__file__).resolve().parents[1]" + ".parent / 'x'",
           "DATA = ROOT" + ".parent / 'data'"]
    for line in bad:
        assert any(p.search(line) for p in OUTSIDE), line
    for line in ("shared by every renderer", "import taichi_mps.validation", "ROOT / 'cases'"):
        assert not any(p.search(line) for p in OUTSIDE), line


def test_fresh_clone_loads_the_martin_moyce_data(tmp_path):
    """``git clone`` of the repository into an empty folder (no folder beside it) reads the reference
    data from the clone's own package (committed files only; no simulation)."""
    git = shutil.which("git")
    if git is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    clone = tmp_path / "sandbox" / "taichi-mps"
    res = subprocess.run([git, "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert not (clone.parent / _SH).exists()
    code = ("import taichi_mps.data as d\n"
            "T, Z = d.read_martin_moyce()\n"
            "T2, P = d.read_buchner_p1()\n"
            "print(d.__file__)\n"
            "print(d.data_path(d.MARTIN_MOYCE))\n"
            "print(len(T), T[0], Z[0], len(T2))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(clone), TI_SKIP_VERSION_CHECK="ON")
    res = subprocess.run([sys.executable, "-c", code], cwd=clone, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    module, data, summary = res.stdout.strip().splitlines()[-3:]
    assert Path(module).resolve().is_relative_to(clone.resolve())
    assert Path(data).resolve().is_relative_to(clone.resolve())
    n, T0, Z0, n2 = summary.split()
    assert int(n) == 15 and float(T0) == pytest.approx(0.832) and float(Z0) == pytest.approx(1.217)
    assert int(n2) > 50
