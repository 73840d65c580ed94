#!/usr/bin/env python3
"""What bounds the MIC(0) sweeps, and so what f32 can gain in the pressure solve.

    python -m tools.bench_sweeps                     # 9k particles (~30 s; needs a C compiler, cc)
    python -m tools.bench_sweeps --sizes 9000 80000

Captures the PPE of the dam break of cases/dam_break.yaml (the spacing for each total, as tools/bench.py; one
step after ``--warmup``) in the solver's elimination order, and times, in C (``cc -O3 -march=native``, one core),
one Eisenstat iteration's two sweeps over its rows: t = (P + L^T)^-1 p backward, then s = (P + L)^-1 (p + t)
forward, each row's sum over its ~14 entries on that side. Variants:

  f64            the solver's sweeps in f64 (values and vectors);
  f32 values     the matrix values in f32, the vectors and sums in f64 (what backend.precision f32 runs);
  all f32        values, vectors and sums in f32;
  f64, no chain  each row reads another vector instead of the sweep's own output, so no row waits for an earlier
                 one: what the same loads cost without the recurrence.

Prints ns per row and sweep and writes JSON (``--json``). The sweeps load a column index, a value and a vector
entry per matrix entry; f32 halves the value's bytes but not the loads. Measured on a 2-core CPU machine (9k / 80k),
with the rows row by row (before 2026-12-18's staggered order): f64 12.3 / 14.0, f32 values 12.3 / 13.0, all f32
15.5 / 16.3, no recurrence 8.1 / 9.4 ns: the row-to-row recurrence added about half to what the loads cost alone.
In the staggered order (``EliminationOrder.staggered_place``: no two consecutive rows couple), the same day: f64
8.43 / 8.94, f32 values 9.23 / 9.38, all f32 11.07 / 11.46, no recurrence 7.90 / 9.08 ns. So the recurrence
is gone, and f32 still gains nothing where the rows fit the caches.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402

C_SOURCE = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static void *load(const char *dir, const char *name, size_t n, size_t size) {
    char path[4096]; snprintf(path, sizeof path, "%s/%s", dir, name);
    void *p = malloc(n * size); FILE *f = fopen(path, "rb");
    if (!f || fread(p, size, n, f) != n) { fprintf(stderr, "cannot read %s\n", path); exit(2); }
    fclose(f); return p;
}
int main(int argc, char **argv) {
    const char *dir = argv[1]; int reps = atoi(argv[2]);
    int *h = load(dir, "header", 3, 4); int m = h[0], nl = h[1], nu = h[2];
    int *lp = load(dir, "lower_ptr", m + 1, 4), *li = load(dir, "lower_col", nl, 4);
    int *up = load(dir, "upper_ptr", m + 1, 4), *ui = load(dir, "upper_col", nu, 4);
    double *lv64 = load(dir, "lower_val", nl, 8), *uv64 = load(dir, "upper_val", nu, 8), *d = load(dir, "diag", m, 8);
    VAL *lv = malloc(nl * sizeof(VAL)), *uv = malloc(nu * sizeof(VAL));
    VEC *pinv = malloc(m * sizeof(VEC)), *t = calloc(m, sizeof(VEC)), *s = calloc(m, sizeof(VEC));
    VEC *p = malloc(m * sizeof(VEC)), *other = malloc(m * sizeof(VEC));
    for (int e = 0; e < nl; e++) lv[e] = (VAL)lv64[e];
    for (int e = 0; e < nu; e++) uv[e] = (VAL)uv64[e];
    for (int q = 0; q < m; q++) { pinv[q] = (VEC)(1.0 / d[q]); p[q] = (VEC)(1.0 + (q % 7) * 0.1); other[q] = p[q]; }
    double best = 1e30, check = 0.0;
    for (int round = 0; round < 5; round++) {
        struct timespec a, b; clock_gettime(CLOCK_MONOTONIC, &a);
        for (int r = 0; r < reps; r++) {
            for (int q = m - 1; q >= 0; q--) {
                SUM y = p[q];
                for (int e = up[q]; e < up[q + 1]; e++) y -= (SUM)uv[e] * BACKWARD_SOURCE[ui[e]];
                t[q] = (VEC)(y * pinv[q]);
            }
            for (int q = 0; q < m; q++) {
                SUM y = (SUM)p[q] + t[q];
                for (int e = lp[q]; e < lp[q + 1]; e++) y -= (SUM)lv[e] * FORWARD_SOURCE[li[e]];
                s[q] = (VEC)(y * pinv[q]);
            }
            check += s[m / 2];
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        double ns = ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / reps / (2.0 * m);
        if (ns < best) best = ns;
    }
    printf("%.4f %g\n", best, check);
    char path[4096]; snprintf(path, sizeof path, "%s/s_%s", dir, argv[3]);   /* the last forward sweep, for tests */
    FILE *f = fopen(path, "wb");
    for (int q = 0; q < m; q++) { double v = s[q]; fwrite(&v, 8, 1, f); }
    fclose(f);
    return 0;
}
"""
VARIANTS = {   # name: (value type, vector type, sum type, backward source, forward source)
    "f64": ("double", "double", "double", "t", "s"),
    "f32 values": ("float", "double", "double", "t", "s"),
    "all f32": ("float", "float", "float", "t", "s"),
    "f64, no chain": ("double", "double", "double", "other", "t"),
}


def capture(spacing: float, warmup: int, systems: int, scheme: str, threads: int = 1):
    """Run the dam break and return the PPE systems of ``systems`` consecutive steps after ``warmup``, each as the
    Taichi solver receives it (rows in the system, A_ii = diag, A_ij = -coeff, warm start = last pressure), with the
    solver's elimination order (``rank``) and its iterations."""
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    case = load_case(ROOT / "cases" / "dam_break.yaml",
                     [f"domain.particle_spacing={spacing}", f"mps.scheme={scheme}", f"backend.threads={threads}"])
    sim = Simulation(case)
    for _ in range(warmup):
        sim.step()
    out = []
    solver = sim.solver
    orig = solver.solve
    f, ps = sim.fluid, sim.ps

    for _ in range(systems):
        holder = {}

        def wrapped():
            nonlocal holder
            cnt = ps.neighbour_count.to_numpy()
            nb = ps.neighbours.to_numpy()
            coeff = f.coeff.to_numpy()
            ins = f.in_system.to_numpy().astype(bool)
            n = ps.n
            rows = np.repeat(np.arange(n), cnt)
            k = np.concatenate([np.arange(c) for c in cnt])
            cols = nb[rows, k]
            vals = -coeff[rows, k]
            keep = ins[rows] & (vals != 0.0)
            holder.update({"n": n, "in_system": ins, "diag": f.diag.to_numpy(), "b": f.source.to_numpy(),
                           "rows": rows[keep], "cols": cols[keep], "vals": vals[keep],
                           "x0": ps.pressure.to_numpy().copy()})
            t0 = time.perf_counter()
            it, res = orig()
            holder["taichi_solve_s"] = time.perf_counter() - t0
            holder["rank"] = solver.ordering.order_rank.to_numpy()
            holder["taichi_iterations"], holder["taichi_residual"] = it, res
            return it, res

        solver.solve = wrapped
        sim.step()
        holder["dt"] = sim.dt
        holder["rho"] = case.fluid.density
        out.append(holder)
    solver.solve = orig
    return sim, out


def reduced(s):
    """The system on the rows in the system, in the solver's elimination order (for MIC)."""
    import scipy.sparse as sp
    ins = s["in_system"]
    idx = np.nonzero(ins)[0]
    idx = idx[np.argsort(s["rank"][idx], kind="stable")]
    pos = -np.ones(s["n"], np.int64)
    pos[idx] = np.arange(len(idx))
    m = len(idx)
    A = sp.csr_matrix((np.concatenate([s["vals"], s["diag"][idx]]),
                       (np.concatenate([pos[s["rows"]], np.arange(m)]),
                        np.concatenate([pos[s["cols"]], np.arange(m)]))), shape=(m, m))
    A.sum_duplicates()
    return A, s["b"][idx], s["x0"][idx], idx


def capture_system(size: int, warmup: int) -> dict:
    """The ordered PPE of one dam-break step after ``warmup`` steps: lower / upper CSR and the diagonal."""
    import scipy.sparse as sp

    from tools.bench import spacing_for

    _, systems = capture(spacing_for(size), warmup, 1, "cmps-hs")
    A, _, _, _ = reduced(systems[0])
    A = A.tocsr()
    lower, upper = sp.tril(A, -1).tocsr(), sp.triu(A, 1).tocsr()
    lower.sort_indices()
    upper.sort_indices()
    return {"particles": int(systems[0]["n"]), "rows": A.shape[0], "lower": lower, "upper": upper,
            "diag": A.diagonal()}


def write_system(system: dict, folder: Path) -> None:
    lower, upper = system["lower"], system["upper"]
    np.array([system["rows"], lower.nnz, upper.nnz], np.int32).tofile(folder / "header")
    for name, mat in (("lower", lower), ("upper", upper)):
        mat.indptr.astype(np.int32).tofile(folder / f"{name}_ptr")
        mat.indices.astype(np.int32).tofile(folder / f"{name}_col")
        mat.data.astype(np.float64).tofile(folder / f"{name}_val")
    system["diag"].astype(np.float64).tofile(folder / "diag")


def executable(folder: Path, name: str) -> Path:
    """The compiled program of variant ``name``; it leaves its last forward sweep s (f64) in ``sweep_output``."""
    return folder / ("sweep_" + name.replace(" ", "_").replace(",", ""))


def sweep_output(folder: Path, name: str) -> Path:
    exe = executable(folder, name)
    return exe.with_name("s_" + exe.name)


def time_variants(folder: Path, cc: str, reps: int) -> dict:
    """ns per row and sweep of each variant (best of 5 timings of ``reps`` iterations)."""
    out = {}
    for name, (val, vec, acc, back, fwd) in VARIANTS.items():
        exe = executable(folder, name)
        src = exe.with_suffix(".c")
        src.write_text(C_SOURCE)
        subprocess.run([cc, "-O3", "-march=native", f"-DVAL={val}", f"-DVEC={vec}", f"-DSUM={acc}",
                        f"-DBACKWARD_SOURCE={back}", f"-DFORWARD_SOURCE={fwd}", "-o", str(exe), str(src)], check=True)
        ns, _ = subprocess.run([str(exe), str(folder), str(reps), exe.name], check=True, capture_output=True,
                               text=True).stdout.split()
        out[name] = float(ns)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[9000])
    ap.add_argument("--warmup", type=int, default=20, help="dam-break steps before the system is captured")
    ap.add_argument("--reps", type=int, default=0, help="iterations per timing (default: ~0.2 s worth)")
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_sweeps.json"))
    args = ap.parse_args()
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        sys.exit("bench_sweeps: needs a C compiler (cc or gcc on PATH; Debian: apt-get install gcc)")
    rows = []
    print(f"{'particles':>9} {'rows':>6} {'entries/row':>11} " + " ".join(f"{v:>14}" for v in VARIANTS)
          + "   (ns per row and sweep, best of 5)")
    for size in args.sizes:
        system = capture_system(size, args.warmup)
        entries = (system["lower"].nnz + system["upper"].nnz) / (2 * system["rows"])
        reps = args.reps or max(20, int(2e8 / (system["rows"] * 2 * entries * 10)))
        with tempfile.TemporaryDirectory() as tmp:
            write_system(system, Path(tmp))
            ns = time_variants(Path(tmp), cc, reps)
        rows.append({"particles": system["particles"], "rows": system["rows"], "entries_per_row_and_side": entries,
                     "ns_per_row_sweep": ns})
        print(f"{system['particles']:>9} {system['rows']:>6} {entries:>11.1f} "
              + " ".join(f"{ns[v]:>14.2f}" for v in VARIANTS), flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
