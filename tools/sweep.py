"""``python tools/sweep.py GRID.yaml ...`` is ``taichi-mps sweep GRID.yaml ...``: the code is
taichi_mps/studies/sweep.py (this file stays so that the older command keeps working)."""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from taichi_mps.studies.sweep import *  # noqa: E402,F401,F403
from taichi_mps.studies.sweep import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
