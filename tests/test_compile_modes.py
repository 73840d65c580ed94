"""The suite's fast-compile build (TAICHI_MPS_FAST_COMPILE=1, set by tests/conftest.py: Taichi's IR-level
optimisation off) against the shipped optimised build: the same dam break to rounding.

Both builds run the same operations in IEEE arithmetic with Taichi's fast-math flags, so they may differ in the last
bits of a sum where LLVM reassociates differently; the PPE solve (to 1e-8) and the free surface amplify such bits
over the steps. Measured on the shipped dam break (l0 = 4 mm): the positions differed by at most 2.3e-13 l0
after 100 steps and 1.4e-6 l0 after 200 (a rounding difference grows ~5x per 10 steps once the surge runs). The bound,
1e-6 l0 after 100 steps, leaves rounding six orders of magnitude and is 1e-5 of what a frame, probe or front position
resolves (~0.1 l0), so it fails only when the two builds compute different physics.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

CASE = Path(__file__).resolve().parents[1] / "cases" / "dam_break.yaml"
CODE = """
import sys
import numpy as np
from taichi_mps.config import load_case
from taichi_mps.simulation import Simulation
sim = Simulation(load_case(sys.argv[1], ["backend.threads=1"]))
for _ in range(100):
    sim.step()
s = sim.state_numpy()
np.savez(sys.argv[2], pos=s["fluid/pos"], vel=s["fluid/vel"], type=s["fluid/type"], l0=sim.l0)
"""


def _run(tmp_path, fast: str) -> dict:
    out = tmp_path / f"state_{fast}.npz"
    env = dict(os.environ, TAICHI_MPS_FAST_COMPILE=fast, TI_SKIP_VERSION_CHECK="ON")
    proc = subprocess.run([sys.executable, "-c", CODE, str(CASE), str(out)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return dict(np.load(out))


def test_fast_compile_gives_the_optimised_builds_dam_break(tmp_path):
    opt, fast = _run(tmp_path, "0"), _run(tmp_path, "1")
    l0 = float(opt["l0"])
    assert np.array_equal(opt["type"], fast["type"])
    dx = float(np.abs(opt["pos"] - fast["pos"]).max())
    print(json.dumps({"max_dx_over_l0": dx / l0, "max_dv": float(np.abs(opt["vel"] - fast["vel"]).max())}))
    assert dx < 1e-6 * l0, dx / l0
