"""Dam-break impact on a wall (Buchner 2002): sensor P1 of cases/dam_break_impact.yaml against the experiment.

    python -m tools.bench_impact                                  # H/l0 = 40, 60; cmps-hs and standard
    python -m tools.bench_impact --n 30 40 --schemes cmps-hs --threads 1 -o out/bench_impact
    python -m tools.bench_impact --replot out/bench_impact     # table and plot again from the saved records

Each run is ``taichi_mps.validation.dam_break_impact`` (P1 sampled every step). Prints the table of the figures
(arrival of the impact: first crossing of P = 0.1 rho g H; the largest difference of the 0.2-T moving
averages over T in [2.7, 5.5]; the peak of the average against the experiment's) and writes into the output
folder ``impact.json`` (the figures), ``impact_<scheme>_<n>.csv`` (T, P of each run) and ``impact.png``
(raw P1 and its moving average for each run, with the experiment).
"""
import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=float, nargs="+", default=[40, 60], help="resolutions H/l0")
    ap.add_argument("--schemes", nargs="+", default=["cmps-hs", "standard"])
    ap.add_argument("--T-end", type=float, default=6.0, help="end of the run in T = t sqrt(g/H)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("-o", "--out", default="out/bench_impact")
    ap.add_argument("--replot", metavar="DIR", help="simulate nothing: recompute the figures, table and plot from "
                                                    "DIR/impact.json and the impact_<scheme>_<n>.csv records there")
    args = ap.parse_args(argv)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taichi_mps import validation as v
    from taichi_mps.data import read_buchner_p1

    out = Path(args.replot or args.out)
    out.mkdir(parents=True, exist_ok=True)
    T_ref, P_ref = read_buchner_p1()
    figures = ("arrival", "arrival_ref", "arrival_error", "average_max_error", "average_max_error_at",
               "average_rms_error", "peak", "peak_ref", "peak_ratio")
    runs = []
    if args.replot:
        for old in json.loads((out / "impact.json").read_text()):
            rec = np.loadtxt(out / f"impact_{old['scheme']}_{old['n']:g}.csv", delimiter=",", skiprows=1)
            r = v.compare_impact(rec[:, 0], rec[:, 1])
            r.update({"T": rec[:, 0], "P": rec[:, 1]})
            fig = dict(old)
            fig.update({k: r[k] for k in figures})
            runs.append((fig, r))
    for n in ([] if args.replot else args.n):
        for scheme in args.schemes:
            r = v.dam_break_impact(n, {"scheme": scheme}, threads=args.threads, T_end=args.T_end)
            fig = {k: r[k] for k in figures + ("steps", "wall_s", "l0", "particles", "fluid_particles")}
            fig.update({"n": n, "scheme": scheme})
            runs.append((fig, r))
            np.savetxt(out / f"impact_{scheme}_{n:g}.csv", np.stack([r["T"], r["P"]], 1), delimiter=",",
                       header="T,P", comments="")
            print(json.dumps(fig), flush=True)
    (out / "impact.json").write_text(json.dumps([f for f, _ in runs], indent=1) + "\n")

    print("\n| H/l0 | scheme | particles | arrival T (exp. %.2f) | max avg. diff, T in [2.7, 5.5] [rho g H] "
          "| peak of avg. (exp. %.3f) | wall [s] |" % (runs[0][0]["arrival_ref"], runs[0][0]["peak_ref"]))
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for f, _ in runs:
        print(f"| {f['n']:g} | {f['scheme']} | {f['particles']} | {f['arrival']:.2f} ({f['arrival_error']:+.2f}) "
              f"| {f['average_max_error']:.2f} (at T = {f['average_max_error_at']:.2f}; RMS {f['average_rms_error']:.2f}) "
              f"| {f['peak']:.3f} ({f['peak_ratio']:.2f}) | {f['wall_s']:.0f} |")

    fig, axes = plt.subplots(len(runs), 1, figsize=(9, 2.6 * len(runs)), sharex=True, squeeze=False)
    for ax, (f, r) in zip(axes[:, 0], runs):
        ax.plot(r["T"], r["P"], color="tab:blue", lw=0.4, alpha=0.35, label="P1, every step")
        ax.plot(*r["average"], color="tab:blue", lw=1.8, label="P1, 0.2-T moving average")
        ax.plot(T_ref, P_ref, "k.", ms=3, label="Buchner (2002)")
        ax.plot(*r["average_ref"], color="k", lw=1.2, label="experiment, 0.2-T moving average")
        ax.axvspan(*v.IMPACT_WINDOW, color="0.93", zorder=0)
        ax.set_ylim(-0.3, 2.0)
        ax.set_ylabel("P = p / (rho g H)")
        ax.set_title(f"{f['scheme']}, H/l0 = {f['n']:g}: arrival {f['arrival']:.2f} (exp. {f['arrival_ref']:.2f}), "
                     f"max avg. diff {f['average_max_error']:.2f}, peak {f['peak']:.2f} (exp. {f['peak_ref']:.2f})",
                     fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("T = t sqrt(g / H)")
    axes[-1, 0].set_xlim(1.5, max(r["T"][-1] for _, r in runs))
    fig.tight_layout()
    fig.savefig(out / "impact.png", dpi=90)
    print(f"\nwrote {out / 'impact.png'}, {out / 'impact.json'}")


if __name__ == "__main__":
    main()
