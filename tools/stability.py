"""``python tools/stability.py ...`` is ``taichi-mps stability ...`` with the default output folder under the
repository's out/: the code is taichi_mps/studies/stability.py (this file stays so that the older command
keeps working)."""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from taichi_mps.studies.stability import *  # noqa: E402,F401,F403
from taichi_mps.studies.stability import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(out_root=REPO))
