"""config.resolved.yaml is the case as the run read it with every 'auto' replaced by what the run chose (the
liquid's gradient, source, background and surface test, the pressure solver's method, deflation and workers), so
a user sees what ran, and a run of that file is the same run."""
import os

import numpy as np
import yaml

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from taichi_mps.config import case_from_dict, load_case  # noqa: E402
from taichi_mps.run.runner import Runner, setup_logging  # noqa: E402
from taichi_mps.simulation import Simulation  # noqa: E402

CASE = {"name": "resolved", "backend": {"threads": 1},
        "domain": {"tank": {"width": 0.1, "height": 0.08}, "particle_spacing": 0.005},
        "fluid": {"blocks": [{"x": [0.0, 0.04], "y": [0.0, 0.06]}]},
        "time": {"end": 0.01},
        "output": {"interval": 0.005, "vtu": False, "progress": False, "frames": {"enabled": False}}}


def test_every_auto_is_resolved_and_the_file_reruns_the_same(tmp_path):
    try:
        r = Runner(case_from_dict(CASE), out_dir=tmp_path / "a")
        assert r.run() == 0
    finally:
        setup_logging(None)
    text = (tmp_path / "a" / "config.resolved.yaml").read_text()
    data = yaml.safe_load(text)
    m = data["mps"]
    assert (m["gradient"], m["source"], m["gradient_background"], m["surface_detection"]) == \
        ("cmps", "hs", "none", "asymmetry")
    assert m["pressure_solver"]["method"] == "pcg" and m["pressure_solver"]["workers"] == 1
    assert text.startswith("# 'auto' resolved by this run: mps.gradient: cmps"), text[:120]
    a = Simulation(case_from_dict(CASE))
    b = Simulation(load_case(tmp_path / "a" / "config.resolved.yaml"))
    assert b.resolved_settings() == {}   # nothing left to resolve
    for _ in range(5):
        a.step()
        b.step()
    assert np.array_equal(a.ps.pos.to_numpy(), b.ps.pos.to_numpy())
