"""Every case shipped in cases/ runs: a few steps of each, through the Python API the command line uses
(``load_case`` with ``--set`` overrides, then ``Runner``), end with exit code 0 and leave a complete output
folder (run_info.json, diagnostics.csv to the end time, checkpoints, and the VTU series, cylinders.csv,
probes.csv where the case asks for them; frames off, see below). The physics is checked elsewhere; this catches a
shipped case that no longer loads, sets up or steps."""
from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from helpers import CASES_DIR  # noqa: E402

from taichi_mps.config import load_case  # noqa: E402
from taichi_mps.io.analysis import read_csv_columns  # noqa: E402
from taichi_mps.run.runner import Runner, setup_logging  # noqa: E402

CASES = sorted(CASES_DIR.glob("*.yaml"))
T_END = 0.002
# a few steps: to 2 ms (dt_max is 1 ms), one core, every millisecond an output; a settling period
# (time.start < 0, the Zhang case: -0.3 s) cut to 2 ms before the release
SHORT = [f"time.end={T_END}", "output.interval=0.001", "backend.threads=1", "output.progress=false",
         "output.frames.enabled=false"]
# No frames here: GGUI's software Vulkan segfaulted once in CI, rendering the first case's frame in a test worker
# that had run other files before (a user's run is its own process); frames are tested in test_frames / test_render.


def test_the_shipped_cases_are_all_here():
    assert {p.name for p in CASES} >= {"dam_break.yaml", "dam_break_cylinders.yaml", "dam_break_impact.yaml",
                                       "dry_collapse.yaml", "floating_cylinder.yaml", "hydrostatic.yaml",
                                       "settling_cylinder.yaml"}


@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_shipped_case_runs_a_few_steps(path, tmp_path):
    overrides = list(SHORT)
    if load_case(path).time.start < 0.0:
        overrides.append(f"time.start={-T_END}")
    case = load_case(path, overrides)
    out = tmp_path / path.stem
    try:
        runner = Runner(case, out_dir=out, command_line=["taichi-mps", "run", str(path), "-o", str(out)]
                        + [a for o in overrides for a in ("--set", o)])
        code = runner.run()
    finally:
        setup_logging(None)
    assert code == 0, (out / "run.log").read_text()[-3000:] if (out / "run.log").exists() else code

    info = json.loads((out / "run_info.json").read_text())
    assert info["run_id"]
    assert (out / "config.resolved.yaml").is_file() and (out / "run.log").is_file()
    d = read_csv_columns(out / "diagnostics.csv")
    t = [float(x) for x in d["t"]]
    assert t[0] == pytest.approx(case.time.start) and t[-1] == pytest.approx(T_END)
    assert max(int(float(s)) for s in d["steps"]) > 0
    latest = out / "checkpoints" / "latest.txt"
    assert (out / "checkpoints" / latest.read_text().strip()).is_file()
    if case.output.vtu and case.fluid is not None:
        assert (out / "particles.vtu.series").is_file()
        assert any((out / "vtu").glob("particles_*.vtu"))
    if case.solids is not None:
        assert (out / "cylinders.csv").stat().st_size > 0
        if case.output.vtu:
            assert (out / "cylinders.vtu.series").is_file()
    if case.probes:
        lines = (out / "probes.csv").read_text().splitlines()
        header = lines[0].split(",")   # t, then NAME (NAME_u, NAME_v for a velocity probe) per probe
        assert header[0] == "t" and len(lines) > 1
        assert all(any(h == p.name or h.startswith(p.name + "_") for h in header) for p in case.probes), header
    assert not (out / "frames").exists()   # frames off (see SHORT)
