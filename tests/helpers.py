"""What several test files share: the shipped cases folder and the CLI run as a user runs it."""
import os
import subprocess
import sys
from pathlib import Path

CASES_DIR = Path(__file__).resolve().parent.parent / "cases"
ENV = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")


def cli(*args, cwd, timeout=180) -> subprocess.CompletedProcess:
    """``python -m taichi_mps ARGS`` in ``cwd``, output captured."""
    return subprocess.run([sys.executable, "-m", "taichi_mps", *map(str, args)], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)
