#!/usr/bin/env python3
"""The performance targets, each measured and judged by one command.

    python -m tools.bench_targets                  # ~10-15 min on 2 cores: 3 rounds of every measurement
    python -m tools.bench_targets --rounds 1 --no-300k   # ~3 min: a first look
    python -m tools.bench_targets --replot out/bench_targets.json   # the table again from a saved run
    python -m tools.bench_targets --run-to 0.3     # + the 9k dam break run whole to t = 0.3 s in each round

What runs (2 threads, f64, CMPS-HS, PPE to 1e-8, the dam break of cases/dam_break.yaml; each configuration in its
own process through ``tools/bench.py``'s workers, so the figures are the ones ``tools/bench.py`` prints):

* throughput at 9k, 20k and 80k particles and the cost exponent k of ms/step ~ N^k over 5k-300k: ``--rounds``
  rounds, the sizes interleaved inside each round (the machine's speed drifts; every size sees every period);
* f32 against f64: ``tools/bench.py --precision-race`` at 9k and 80k (alternating f64 / f32 blocks in one
  process, both to 1e-8: f32 keeps its solver vectors in f64, taichi_mps/pressure/wide.py), the ratio f64 / f32 of
  each round;
* start-up: building the Simulation and the first step (``init_s`` + ``first_step_s``) at 9k in the rounds after
  the first, when the offline cache is warm;
* the coupled Zhang case (cases/dam_break_cylinders.yaml, each model): the coupling hooks' share of the step;
* with ``--run-to T``: the 9k dam break from the start to t = T s in each round (``tools/bench.py --run-to``), its
  whole-run throughput judged against the 9k target too. The table's steps are the column's first ones, still on
  its lattice; a user's run spends most of its steps after that, where the PPE takes more iterations. The 9k
  column is 117 l0 deep, where the default CMPS gradient diverges in some runs (README "Resolution of a deep
  column"): a run that diverges gives no figure, and the row says when it diverged; ``--run-to-set KEY=VALUE``
  sets the whole runs' case (``mps.gradient=standard`` held to 1 s in both 9k runs tried to 1 s).

A target is *met* when the median over rounds meets it, *in some rounds* when only the best round does. The
table gives best and median; the JSON (``--json``, default out/bench_targets.json) every round.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from tools.bench import fit_exponent, fluid_config, precision_config, run_config, write_json

ROOT = Path(__file__).resolve().parents[1]

THROUGHPUT = {9000: 800e3, 20000: 700e3, 80000: 500e3}   # particle-steps/s targets, by target size
EXPONENT_SIZES = (5000, 9000, 20000, 80000, 300000)
MAX_EXPONENT = 1.1
MIN_F32_SPEEDUP = 1.5
PRECISION_TOLERANCE = 1e-8   # the targets' PPE tolerance, at both precisions
MAX_STARTUP_S = 5.0
MAX_COUPLING_SHARE = 0.25
MODELS = ("two_fluid", "overlap_single", "overlap_mixed")


def judge(best_ok: bool, median_ok: bool) -> str:
    return "met" if median_ok else ("in some rounds" if best_ok else "not met")


def target_row(target: str, values, best, ok, fmt) -> dict:
    """The row of one target over the rounds' ``values``: ``best`` picks the best round (max or min), ``ok`` says
    whether a value meets the target, ``fmt`` writes a value."""
    b, med = best(values), statistics.median(values)
    return {"target": target, "best": fmt(b), "median": fmt(med), "verdict": judge(ok(b), ok(med))}


def verdicts(res: dict) -> list[dict]:
    """One row per target from the measurements ``res`` (what ``measure`` returns): target, best, median and
    verdict. Pure: the table can be made again from a saved JSON."""
    rows = []
    runs = {s: [r for r in rs if "error" not in r] for s, rs in res["runs"].items()}   # tools/bench.py's rows
    for size, goal in THROUGHPUT.items():
        ok = runs.get(str(size), [])
        if ok:
            rows.append(target_row(f"{goal / 1e3:.0f}k particle-steps/s at {ok[0]['particles'] / 1e3:.1f}k",
                                   [r["particle_steps_per_s"] for r in ok], max, lambda v, g=goal: v >= g,
                                   lambda v: f"{v / 1e3:.0f}k"))
    sizes = [s for s in EXPONENT_SIZES if runs.get(str(s))]
    if len(sizes) >= 2:
        def exponent(pick):
            return fit_exponent([(runs[str(s)][0]["particles"], pick([r["ms_per_step"] for r in runs[str(s)]]))
                                 for s in sizes])
        k_best, k_med = exponent(min), exponent(statistics.median)
        rows.append({"target": f"cost per step ~ N^k, k <= {MAX_EXPONENT} ({sizes[0] / 1e3:.0f}k-{sizes[-1] / 1e3:.0f}k)",
                     "best": f"k = {k_best:.2f} (fastest rounds)", "median": f"k = {k_med:.2f}",
                     "verdict": judge(k_best <= MAX_EXPONENT, k_med <= MAX_EXPONENT)})
    ran = [r for r in res.get("whole_runs", []) if "error" not in r]
    if ran:   # a run that diverged is no throughput figure: it says how far it got instead
        goal = THROUGHPUT[9000]
        held = [r for r in ran if r.get("stopped") is None]
        sets = "".join(f", {x}" for x in ran[0].get("set", []))
        target = f"{goal / 1e3:.0f}k particle-steps/s at {ran[0]['particles'] / 1e3:.1f}k, whole run to {ran[0]['run_to']:g} s{sets}"
        if len(held) < len(ran):
            target += f" ({len(ran) - len(held)} of {len(ran)} runs diverged, at t = " + \
                ", ".join(f"{r['run']['t_reached']:.3f}" for r in ran if r.get("stopped") is not None) + " s)"
        if held:
            rows.append(target_row(target, [r["run"]["particle_steps_per_s"] for r in held], max,
                                   lambda v: v >= goal, lambda v: f"{v / 1e3:.0f}k"))
        else:
            rows.append({"target": target, "best": "-", "median": "-", "verdict": "not measured"})
    for size, race in res.get("precision", {}).items():
        target = f"f32 >= {MIN_F32_SPEEDUP}x f64 at {int(size) / 1e3:.0f}k"
        if "error" in race:
            rows.append({"target": target, "best": "error", "median": str(race["error"]), "verdict": "not measured"})
            continue
        its = race["ppe_iterations"]
        tol = race.get("tolerance", 1e-6)   # runs saved before f32 could reach 1e-8 raced to 1e-6
        rows.append(target_row(f"{target} (PPE to {tol:.0e}; {its['f64']:.0f} / {its['f32']:.0f} it.)",
                               race["ratio_per_round"], max, lambda v: v >= MIN_F32_SPEEDUP, lambda v: f"{v:.2f}x"))
    target = f"start-up (build + first step) < {MAX_STARTUP_S:g} s, cache warm, 9k"
    warm = [r for r in res["runs"].get("9000", [])[1:] if "error" not in r]   # after the round that fills the cache
    if warm:
        rows.append(target_row(target, [r["init_s"] + r["first_step_s"] for r in warm], min,
                               lambda v: v < MAX_STARTUP_S, lambda v: f"{v:.2f} s"))
    else:
        rows.append({"target": target, "best": "-", "median": "-",
                     "verdict": "not measured (needs --rounds 2 or more: the first round fills the cache)"})
    for model, rs in res.get("coupled", {}).items():
        ok = [r for r in rs if "error" not in r]
        if ok:
            rows.append(target_row(f"Zhang case, {model}: coupling <= {MAX_COUPLING_SHARE:.0%} of the step",
                                   [r["coupling_ms"] / r["ms_per_step"] for r in ok], min,
                                   lambda v: v <= MAX_COUPLING_SHARE, lambda v: f"{v:.1%}"))
    return rows


def whole_run_config(run_to: float, steps: int, warmup: int, sets=()) -> dict:
    """The 9k dam break from the start to t = ``run_to`` s (``tools/bench.py``'s ``worker_run_to``), with the case
    overrides ``sets``."""
    return {**fluid_config(9000, scheme="cmps-hs", solver="pcg", steps=steps, warmup=warmup, threads=2, tolerance=1e-8,
                           sets=sets), "run_to": run_to, "windows": 3}


def measure(rounds: int, with_300k: bool, steps: int, warmup: int, log=print, run_to: float = 0.0,
            run_to_set=()) -> dict:
    sizes = [s for s in EXPONENT_SIZES if with_300k or s < 300000]
    runs = {str(s): [] for s in sizes}
    whole_runs = []
    for k in range(rounds):
        if run_to > 0.0:
            r = run_config(whole_run_config(run_to, steps, warmup, run_to_set))
            whole_runs.append(r)
            log(f"round {k + 1}/{rounds}  whole run to {run_to:g} s: " + (f"ERROR {r['error']}" if "error" in r else
                f"{r['run']['steps']} steps, {r['run']['particle_steps_per_s'] / 1e3:.0f}k particle-steps/s "
                f"({r['run'].get('throughput_vs_table', float('nan')):.2f}x the table's steps in the same run)"
                + (f", stopped: {r['stopped']}" if r.get("stopped") else "")))
        for s in sizes:
            big = s >= 150000
            r = run_config(fluid_config(s, scheme="cmps-hs", solver="pcg", steps=5 if big else steps,
                                        warmup=5 if big else warmup, threads=2, tolerance=1e-8, repeat=k))
            runs[str(s)].append(r)
            log(f"round {k + 1}/{rounds}  {s:>6}: " + (f"ERROR {r['error']}" if "error" in r else
                f"{r['particles']} particles, {r['ms_per_step']:.2f} ms/step, {r['particle_steps_per_s'] / 1e3:.0f}k "
                f"particle-steps/s, PPE {r['ppe_iterations']:.0f} it., build {r['init_s']:.2f} s + first step "
                f"{r['first_step_s']:.2f} s"))
    precision = {}
    for s in (9000, 80000):
        small = s < 50000
        r = run_config(precision_config(s, rounds=max(rounds, 2), threads=2, steps=15 if small else 6,
                                        warmup=10 if small else 5, tolerance_f64=PRECISION_TOLERANCE,
                                        tolerance_f32=PRECISION_TOLERANCE))
        r["tolerance"] = PRECISION_TOLERANCE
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
    return {"rounds": rounds, "runs": runs, "precision": precision, "coupled": coupled, "whole_runs": whole_runs}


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
    ap.add_argument("--run-to", type=float, default=0.0, metavar="T",
                    help="also run the 9k dam break whole to t = T s in each round (default: off)")
    ap.add_argument("--run-to-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a case override for the --run-to runs only (repeatable); the 9k column is 117 l0 deep, "
                         "where the default gradient diverges in some runs (docs/performance.md 'Resolution of a deep column')")
    ap.add_argument("--replot", help="a saved JSON of this tool: print its table, measure nothing")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_targets.json"))
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if args.replot:
        res = json.loads(Path(args.replot).read_text())
    else:
        res = measure(args.rounds, not args.no_300k, args.steps, args.warmup, log=lambda s: print(s, flush=True),
                      run_to=args.run_to, run_to_set=args.run_to_set)
    rows = verdicts(res)
    res["verdicts"] = rows
    print(table(rows))
    if not args.replot:
        write_json(args.json, res)


if __name__ == "__main__":
    main()
