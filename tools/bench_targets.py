#!/usr/bin/env python3
"""Issue 8's performance targets, each measured and judged by one command.

    python tools/bench_targets.py                  # ~10-15 min on 2 cores: 3 rounds of every measurement
    python tools/bench_targets.py --rounds 1 --no-300k   # ~3 min: a first look
    python tools/bench_targets.py --replot out/bench_targets.json   # the table again from a saved run

What runs (2 threads, f64, CMPS-HS, PPE to 1e-8, the dam break of cases/dam_break.yaml; each configuration in its
own process through ``tools/bench.py``'s workers, so the figures are the ones ``tools/bench.py`` prints):

* throughput at 9k, 20k and 80k particles and the cost exponent k of ms/step ~ N^k over 5k-300k: ``--rounds``
  rounds, the sizes interleaved inside each round (the machine's speed drifts; every size sees every period);
* f32 against f64: ``tools/bench.py --precision-race`` at 9k and 80k (alternating f64 / f32 blocks in one
  process, both to 1e-6, since f32 cannot reach 1e-8), the ratio f64 / f32 of each round;
* start-up: building the Simulation and the first step (``init_s`` + ``first_step_s``) at 9k in the rounds after
  the first, when the offline cache is warm;
* the coupled Zhang case (cases/dam_break_cylinders.yaml, each model): the coupling hooks' share of the step.

A target is *met* when the median over rounds meets it, *in some rounds* when only the best round does. The
table gives best and median; the JSON (``--json``, default out/bench_targets.json) every round.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

THROUGHPUT = {9000: 800e3, 20000: 700e3, 80000: 500e3}   # particle-steps/s the issue asks for, by target size
EXPONENT_SIZES = (5000, 9000, 20000, 80000, 300000)
MAX_EXPONENT = 1.1
MIN_F32_SPEEDUP = 1.5
MAX_STARTUP_S = 5.0
MAX_COUPLING_SHARE = 0.25
MODELS = ("two_fluid", "overlap_single", "overlap_mixed")


def fit_exponent(points) -> float:
    """Least-squares slope of log(ms/step) against log(N) over (N, ms/step) points."""
    xs = [math.log(n) for n, _ in points]
    ys = [math.log(t) for _, t in points]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx


def judge(best_ok: bool, median_ok: bool) -> str:
    return "met" if median_ok else ("in some rounds" if best_ok else "not met")


def verdicts(res: dict) -> list[dict]:
    """One row per target from the measurements ``res`` (what ``measure`` returns): target, best, median and
    verdict. Pure: the table can be made again from a saved JSON."""
    rows = []
    runs = res["runs"]   # {size: [row per round]} from tools/bench.py's worker
    for size, goal in THROUGHPUT.items():
        ok = [r for r in runs.get(str(size), []) if "error" not in r]
        if not ok:
            continue
        rates = [r["particle_steps_per_s"] for r in ok]
        n = ok[0]["particles"]
        rows.append({"target": f"{goal / 1e3:.0f}k particle-steps/s at {n / 1e3:.1f}k",
                     "best": f"{max(rates) / 1e3:.0f}k", "median": f"{statistics.median(rates) / 1e3:.0f}k",
                     "verdict": judge(max(rates) >= goal, statistics.median(rates) >= goal)})
    sizes = [s for s in EXPONENT_SIZES if any("error" not in r for r in runs.get(str(s), []))]
    if len(sizes) >= 2:
        def pts(pick):
            out = []
            for s in sizes:
                ms = [r["ms_per_step"] for r in runs[str(s)] if "error" not in r]
                out.append((next(r["particles"] for r in runs[str(s)] if "error" not in r), pick(ms)))
            return out
        k_best, k_med = fit_exponent(pts(min)), fit_exponent(pts(statistics.median))
        lo, hi = sizes[0], sizes[-1]
        rows.append({"target": f"cost per step ~ N^k, k <= {MAX_EXPONENT} ({lo / 1e3:.0f}k-{hi / 1e3:.0f}k)",
                     "best": f"k = {k_best:.2f} (fastest rounds)", "median": f"k = {k_med:.2f}",
                     "verdict": judge(k_best <= MAX_EXPONENT, k_med <= MAX_EXPONENT)})
    for size, race in res.get("precision", {}).items():
        if "error" in race:
            rows.append({"target": f"f32 >= {MIN_F32_SPEEDUP}x f64 at {int(size) / 1e3:.0f}k", "best": "error",
                         "median": str(race["error"]), "verdict": "not measured"})
            continue
        ratios = race["ratio_per_round"]
        its = race["ppe_iterations"]
        rows.append({"target": f"f32 >= {MIN_F32_SPEEDUP}x f64 at {int(size) / 1e3:.0f}k (PPE to 1e-6; "
                               f"{its['f64']:.0f} / {its['f32']:.0f} it.)",
                     "best": f"{max(ratios):.2f}x", "median": f"{statistics.median(ratios):.2f}x",
                     "verdict": judge(max(ratios) >= MIN_F32_SPEEDUP, statistics.median(ratios) >= MIN_F32_SPEEDUP)})
    warm = [r for r in runs.get("9000", [])[1:] if "error" not in r]
    if not warm:
        rows.append({"target": f"start-up (build + first step) < {MAX_STARTUP_S:g} s, cache warm, 9k", "best": "-",
                     "median": "-", "verdict": "not measured (needs --rounds 2 or more: the first round fills the cache)"})
    else:
        st = [r["init_s"] + r["first_step_s"] for r in warm]
        rows.append({"target": f"start-up (build + first step) < {MAX_STARTUP_S:g} s, cache warm, 9k",
                     "best": f"{min(st):.2f} s", "median": f"{statistics.median(st):.2f} s",
                     "verdict": judge(min(st) < MAX_STARTUP_S, statistics.median(st) < MAX_STARTUP_S)})
    for model, rs in res.get("coupled", {}).items():
        ok = [r for r in rs if "error" not in r]
        if not ok:
            continue
        share = [r["coupling_ms"] / r["ms_per_step"] for r in ok]
        rows.append({"target": f"Zhang case, {model}: coupling <= {MAX_COUPLING_SHARE:.0%} of the step",
                     "best": f"{min(share):.1%}", "median": f"{statistics.median(share):.1%}",
                     "verdict": judge(min(share) <= MAX_COUPLING_SHARE, statistics.median(share) <= MAX_COUPLING_SHARE)})
    return rows


def measure(rounds: int, with_300k: bool, steps: int, warmup: int, log=print) -> dict:
    from bench import run_config, spacing_for

    sizes = [s for s in EXPONENT_SIZES if with_300k or s < 300000]
    runs = {str(s): [] for s in sizes}
    for k in range(rounds):
        for s in sizes:
            big = s >= 150000
            cfg = {"target": s, "spacing": spacing_for(s), "scheme": "cmps-hs", "solver": "pcg",
                   "steps": 5 if big else steps, "warmup": 5 if big else warmup, "threads": 2, "tolerance": 1e-8,
                   "precision": "f64", "repeat": k, "profile": False, "set": [], "gpu_paths": False}
            r = run_config(cfg)
            runs[str(s)].append(r)
            log(f"round {k + 1}/{rounds}  {s:>6}: " + (f"ERROR {r['error']}" if "error" in r else
                f"{r['particles']} particles, {r['ms_per_step']:.2f} ms/step, {r['particle_steps_per_s'] / 1e3:.0f}k "
                f"particle-steps/s, PPE {r['ppe_iterations']:.0f} it., build {r['init_s']:.2f} s + first step "
                f"{r['first_step_s']:.2f} s"))
    precision = {}
    for s in (9000, 80000):
        cfg = {"spacing": spacing_for(s), "precisions": ["f64", "f32"], "rounds": max(rounds, 2), "threads": 2,
               "steps": 15 if s < 50000 else 6, "warmup": 10 if s < 50000 else 5,
               "tolerance_f64": 1e-6, "tolerance_f32": 1e-6}
        r = run_config(cfg)
        precision[str(s)] = r
        log(f"f64 / f32 at {s}: " + (f"ERROR {r['error']}" if "error" in r else
            ", ".join(f"{x:.2f}" for x in r["ratio_per_round"])))
    coupled = {m: [] for m in MODELS}
    for k in range(rounds):
        for m in MODELS:
            r = run_config({"spacing": 0.0025, "model": m, "threads": 2, "steps": 30, "warmup": 20})
            coupled[m].append(r)
            log(f"coupled {m} round {k + 1}: " + (f"ERROR {r['error']}" if "error" in r else
                f"{r['ms_per_step']:.2f} ms/step, coupling {r['coupling_ms']:.2f} ms"))
    return {"rounds": rounds, "runs": runs, "precision": precision, "coupled": coupled}


def table(rows) -> str:
    w = max(len(r["target"]) for r in rows)
    lines = [f"| {'target':<{w}} | best | median | verdict |", f"| {'-' * w} | --- | --- | --- |"]
    lines += [f"| {r['target']:<{w}} | {r['best']} | {r['median']} | {r['verdict']} |" for r in rows]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-300k", action="store_true", help="leave out 300k particles (exponent over 5k-80k)")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--replot", help="a saved JSON of this tool: print its table, measure nothing")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_targets.json"))
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if args.replot:
        res = json.loads(Path(args.replot).read_text())
    else:
        res = measure(args.rounds, not args.no_300k, args.steps, args.warmup, log=lambda s: print(s, flush=True))
    rows = verdicts(res)
    res["verdicts"] = rows
    print(table(rows))
    if not args.replot:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
