#!/usr/bin/env python3
"""Parasitic currents of still water for each stabiliser (docs/stabilisers.md): the 5 x 5 cm still tank at l0 = 2 mm,
0.3 s of relaxation (velocity x 0.9 per step), then the RMS fluid speed over 0.5 s (``validation.still_tank``).

    python -m tools.still_tank '{}' '{"gradient_background": "smoothed"}' '{"stabilization": {"enabled": true}}'

Each argument is an ``mps`` section (JSON); one JSON line per run on stdout (speeds in mm/s, wall time, ms/step).
"""
from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


def main(argv: list[str]) -> None:
    from taichi_mps.validation import still_tank

    for arg in argv or ["{}"]:
        mps = json.loads(arg)
        t0 = time.perf_counter()
        try:
            r = still_tank(mps)
            wall = time.perf_counter() - t0
            out = {"mps": mps, "rms_mean_mm_s": round(1e3 * r["rms_mean"], 2), "rms_end_mm_s": round(1e3 * r["rms_end"], 2),
                   "rms_deep_mm_s": round(1e3 * r["rms_deep"], 2), "n_max": round(r["n_max"], 4),
                   "steps": r["steps"], "wall_s": round(wall, 1), "ms_per_step": round(1e3 * wall / r["steps"], 2)}
        except Exception as e:   # a diverged variant is a result too
            out = {"mps": mps, "failed": str(e)[:200]}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
