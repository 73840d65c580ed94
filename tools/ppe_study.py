#!/usr/bin/env python3
"""Why does our PPE need ~38 MIC(0)-PCG iterations where a C++ MPS code reports 16 Jacobi-CG?

    python tools/ppe_study.py --sizes 5000 9000 20000            # table + out/ppe_study.json
    python tools/ppe_study.py --sizes 9000 --amg                 # add pyamg smoothed-aggregation PCG
    python tools/ppe_study.py --forms --sizes 5000 9000 20000 --warmup 30 --systems 5   # MIC(0): textbook
                                                                 # form against Eisenstat's (what runs)
    python tools/ppe_study.py --taus 0.97 0.99 0.995 0.998 --sizes 5000 9000 20000 40000 --warmup 20 --systems 15
    python tools/ppe_study.py --deflation 4 6 8 --sizes 9000 20000 40000 80000 --warmup 20 --systems 3 --repeats 3
    python tools/ppe_study.py --taus 0.97 0.995 --case cases/dam_break_cylinders.yaml --set coupling.model=two_fluid

Runs the dam break of cases/dam_break.yaml (CMPS-HS, PCG to 1e-8, 1 thread) for ``--warmup`` steps, then
captures the PPE system A p = b of the next ``--systems`` steps exactly as the Taichi solver receives it
(rows in the system, A_ii = diag, A_ij = -coeff, warm start = last pressure) and solves each copy with CG
variants written in numpy/scipy. Iteration counts depend on the matrix, the preconditioner, the start and
the stopping test only, so they transfer to the Taichi kernels (the MIC(0) variant here reproduces the
Taichi solver's count; both are printed). Each answer is compared with a sparse LU solve of the same
system: err = |p - p_direct|_2 / |p_direct|_2.

Variants (all stop at |r| <= tol * ref with tol = 1e-8 unless named otherwise):
  jacobi / mic             ref = |b|_2, warm start (what the code does; jacobi = symmetric diagonal
                           scaling D^-1/2 A D^-1/2 + plain CG in exact arithmetic)
  *-cold                   zero start
  *-r0                     ref = |r0|_2 (initial residual; with a warm start r0 < b, so stricter)
  *-inf                    |r|_inf <= tol |b|_inf
  *-scaled                 the residual measured on the diagonally scaled system: |D^-1/2 r| <= tol |D^-1/2 b|
  *-kappa=K                A + rho K / dt^2 I: a compressibility K [1/Pa] on the diagonal (0.45e-9 is the
                           textbook water value of Koshizuka's sample code)
  amg                      pyamg smoothed aggregation V(1,1) as preconditioner (``--amg``), setup timed;
  amg-reuse-k              the hierarchy built k steps earlier (on the particle-indexed system, identity
                           rows outside) reused as a fixed preconditioner
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402


def capture(spacing: float, warmup: int, systems: int, scheme: str, threads: int = 1):
    """Run the dam break and return the PPE systems of ``systems`` consecutive steps after ``warmup``."""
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


def mic0(A, tau=0.995):
    """MIC(0) of ptr SerialPCG.factor_mic: returns (L strict lower CSR, pdiag)."""
    import scipy.sparse as sp
    A = A.tocsr()
    m = A.shape[0]
    L = sp.tril(A, -1).tocsr()
    U = sp.triu(A, 1).tocsr()
    upper_sum = np.asarray(U.sum(axis=1)).ravel()
    d = A.diagonal().copy()
    pd = np.empty(m)
    ip, ix, dv = L.indptr, L.indices, L.data
    for q in range(m):
        dq = d[q]
        for e in range(ip[q], ip[q + 1]):
            a = dv[e]
            c = ix[e]
            dq -= a / pd[c] * (a + tau * (upper_sum[c] - a))
        if dq < 0.25 * d[q]:
            dq = d[q]
        pd[q] = dq
    return L, pd


def make_mic_apply(A):
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve_triangular
    L, pd = mic0(A)
    m = A.shape[0]
    lower = (L + sp.diags(pd)).tocsr()
    upper = (L.T + sp.diags(pd)).tocsr()

    def apply(r):
        y = spsolve_triangular(lower, r, lower=True)
        return spsolve_triangular(upper, pd * y, lower=False)
    return apply


def pcg(A, b, x0, M=None, tol=1e-8, norm="b2", maxit=5000, W=None, stop_at=None):
    """CG with preconditioner M (callable); stopping test by ``norm``. Returns (x, iterations);
    ``stop_at=k`` stops after k iterations and returns (x, |r|_2 / |b|_2) instead."""
    x = x0.copy()
    r = b - A @ x

    def nrm(v):
        if norm == "inf":
            return np.abs(v).max()
        if norm == "scaled":
            return np.linalg.norm(W * v)
        return np.linalg.norm(v)
    ref = {"b2": nrm(b), "inf": nrm(b), "scaled": nrm(b), "r0": nrm(r)}[norm]
    if ref == 0.0 or nrm(r) <= tol * ref:
        return x, 0
    z = M(r) if M else r
    p = z.copy()
    rz = r @ z
    for k in range(1, maxit + 1):
        Ap = A @ p
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        if stop_at == k:
            return x, float(np.linalg.norm(r) / np.linalg.norm(b))
        if nrm(r) <= tol * ref:
            return x, k
        z = M(r) if M else r
        rz_new = r @ z
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, maxit


def study(systems, amg: bool, tol=1e-8, full_variants=True):
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu
    res = {}

    def add(name, its, err, extra=None):
        d = res.setdefault(name, {"iterations": [], "err": [], **({k: [] for k in (extra or {})})})
        d["iterations"].append(its)
        d["err"].append(err)
        for k, v in (extra or {}).items():
            d[k].append(v)

    hier = []   # AMG hierarchies of earlier steps, on the full particle-indexed system
    for si, s in enumerate(systems):
        A, b, x0, idx = reduced(s)
        ref = splu(A.tocsc()).solve(b)
        nref = np.linalg.norm(ref)
        err = lambda x: float(np.linalg.norm(x - ref) / nref)  # noqa: E731
        add("taichi-mic", s["taichi_iterations"], float("nan"), {"solve_ms": s["taichi_solve_s"] * 1e3})
        dinv = 1.0 / A.diagonal()
        jac = lambda r: dinv * r  # noqa: E731
        t0 = time.perf_counter()
        mic = make_mic_apply(A) if full_variants else None
        for pre, M in (("jacobi", jac), ("mic", mic)):
            if M is None:
                continue
            x, k = pcg(A, b, x0, M, tol); add(pre, k, err(x))
            x, k = pcg(A, b, np.zeros_like(b), M, tol); add(pre + "-cold", k, err(x))
            x, k = pcg(A, b, x0, M, tol, norm="r0"); add(pre + "-r0", k, err(x))
            x, k = pcg(A, b, x0, M, tol, norm="inf"); add(pre + "-inf", k, err(x))
            x, k = pcg(A, b, x0, M, tol, norm="scaled", W=np.sqrt(dinv)); add(pre + "-scaled", k, err(x))
        for kappa in ((0.45e-9, 4.5e-9, 4.5e-8) if full_variants else ()):
            shift = s["rho"] * kappa / s["dt"] ** 2
            Ak = (A + shift * sp.eye(A.shape[0])).tocsr()
            dk = 1.0 / Ak.diagonal()
            x, k = pcg(Ak, b, x0, lambda r: dk * r, tol)
            add(f"jacobi-kappa={kappa:g}", k, err(x), {"shift_over_diag": shift * float(np.mean(dinv))})
        x, rel = pcg(A, b, x0, jac, tol, stop_at=16)
        add("jacobi-16-iterations", 16, err(x), {"rel_residual": rel})
        for t2 in ((1e-6, 1e-4) if full_variants else ()):
            x, k = pcg(A, b, x0, jac, t2); add(f"jacobi-tol={t2:g}", k, err(x))
        if amg:
            import pyamg
            n = s["n"]
            full = sp.csr_matrix((np.concatenate([s["vals"], np.where(s["in_system"], s["diag"], 1.0)]),
                                  (np.concatenate([s["rows"], np.arange(n)]), np.concatenate([s["cols"], np.arange(n)]))),
                                 shape=(n, n))
            bf = np.where(s["in_system"], s["b"], 0.0)
            xf0 = np.where(s["in_system"], s["x0"], 0.0)
            reff = np.zeros(n); reff[idx] = ref
            errf = lambda x: float(np.linalg.norm(x[idx] - ref) / nref)  # noqa: E731
            t0 = time.perf_counter()
            ml = pyamg.smoothed_aggregation_solver(full, symmetry="symmetric", max_coarse=500)
            t_setup = time.perf_counter() - t0
            Mf = ml.aspreconditioner(cycle="V")
            Mf(bf)   # first call: one-time set-up inside pyamg/scipy, not per step
            t0 = time.perf_counter()
            x, k = pcg(full, bf, xf0, Mf, tol)
            t_solve = time.perf_counter() - t0
            add("amg", k, errf(x), {"setup_ms": t_setup * 1e3, "solve_ms": t_solve * 1e3, "levels": len(ml.levels)})
            hier.append(Mf)
            for age in (1, 4):
                if len(hier) > age:
                    t0 = time.perf_counter()
                    x, k = pcg(full, bf, xf0, hier[-1 - age], tol)
                    add(f"amg-reuse-{age}", k, errf(x), {"solve_ms": (time.perf_counter() - t0) * 1e3})
            if mic is None:
                continue
            t0 = time.perf_counter()
            x, k = pcg(A, b, x0, mic, tol)
            add("mic-python", k, err(x), {"solve_ms": (time.perf_counter() - t0) * 1e3})
    summary = {}
    for name, d in res.items():
        summary[name] = {k: float(np.nanmean(v)) if len(v) else float("nan") for k, v in d.items()}
        summary[name]["iterations_min"] = int(min(d["iterations"]))
        summary[name]["iterations_max"] = int(max(d["iterations"]))
    return summary


def race(spacing: float, warmup: int, steps: int, repeats: int = 3, ages=(1, 5), scheme="cmps-hs"):
    """Same process, same systems: the Taichi MIC(0)-PCG solve against taichi_mps' AMGSolver (set-up, solve
    with this step's hierarchy, solve with the hierarchy of ``age`` steps earlier), each timed ``repeats``
    times interleaved from the same warm start; the minimum of each is kept (the machine is shared)."""
    from taichi_mps.config import load_case
    from taichi_mps.pressure import DEFLATION_BLOCK
    from taichi_mps.pressure.amg import AMGSolver
    from taichi_mps.pressure.pcg_serial import SerialPCG as PCGSolver
    from taichi_mps.simulation import Simulation

    case = load_case(ROOT / "cases" / "dam_break.yaml",
                     [f"domain.particle_spacing={spacing}", f"mps.scheme={scheme}", "backend.threads=1",
                      "mps.pressure_solver.method=pcg", "mps.pressure_solver.deflation_block=0"])
    sim = Simulation(case)
    for _ in range(warmup):
        sim.step()
    mic = sim.solver
    orig = mic.solve
    cfg = case.mps.pressure_solver
    amg = AMGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True)
    deflated = PCGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True, deflation_block=DEFLATION_BLOCK)
    ps = sim.ps
    rows, past = [], []

    def timed(fn):
        t0 = time.perf_counter()
        out = fn()
        return time.perf_counter() - t0, out

    def wrapped():
        x0 = ps.pressure.to_numpy()
        rec = {k: [] for k in ("mic", "mic_deflated", "transfer", "setup", "amg")}
        with (amg.blas.limit(limits=1, user_api="blas") if amg.blas else _null()):
            for _ in range(repeats):
                ps.pressure.from_numpy(x0)
                t, (it_mic, _r) = timed(orig)
                rec["mic"].append(t)
                ps.pressure.from_numpy(x0)
                t, (it_def, _r) = timed(deflated.solve)
                rec["mic_deflated"].append(t)
                t, (A, b, ins) = timed(amg.matrix)
                rec["transfer"].append(t)
                t, _ = timed(lambda: amg._build(A))
                rec["setup"].append(t)
                ps.pressure.from_numpy(x0)
                amg.calls, amg.rebuild_every = 1, 10**9   # keep this hierarchy
                t, (it_amg, _r) = timed(amg._solve)
                rec["amg"].append(t)
            here = (amg.levels, amg.coarse)
            row = {k: min(v) * 1e3 for k, v in rec.items()}
            row.update({"mic_iterations": it_mic, "mic_deflated_iterations": it_def, "amg_iterations": it_amg})
            for age in ages:
                if len(past) >= age:
                    amg.levels, amg.coarse = past[-age]
                    ps.pressure.from_numpy(x0)
                    t, (it, _r) = timed(amg._solve)
                    row[f"amg_reuse{age}"] = t * 1e3
                    row[f"amg_reuse{age}_iterations"] = it
            past.append(here)
            del past[:-max(ages)]
        ps.pressure.from_numpy(x0)
        res = orig()   # the run goes on with the MIC(0)-PCG pressure
        rows.append(row)
        return res

    mic.solve = wrapped
    for _ in range(steps):
        sim.step()
    mic.solve = orig
    keys = rows[-1].keys()
    return sim, {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}


def warm_dam_break(spacing: float, scheme: str, warmup: int, extra=()):
    """The dam break of cases/dam_break.yaml at this spacing and scheme (1 thread), stepped ``warmup`` times."""
    from taichi_mps.config import load_case
    from taichi_mps.simulation import Simulation

    case = load_case(ROOT / "cases" / "dam_break.yaml",
                     [f"domain.particle_spacing={spacing}", f"mps.scheme={scheme}", "backend.threads=1", *extra])
    sim = Simulation(case)
    for _ in range(warmup):
        sim.step()
    return sim


def mean_over_solves(sim, steps: int, measure):
    """Step ``sim`` ``steps`` times; before each step's own solve, ``measure()`` returns a dict of figures for the
    system just assembled. Returns their means."""
    orig = sim.solver.solve
    rows = []

    def wrapped():
        rows.append(measure())
        return orig()

    sim.solver.solve = wrapped
    try:
        for _ in range(steps):
            sim.step()
    finally:
        sim.solver.solve = orig
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[-1]}


def solve_interleaved(ps, solvers: dict, repeats: int):
    """Each solver of ``solvers`` solves the current system ``repeats`` times, interleaved, from the same start
    (the pressure now in ``ps``, restored afterwards). Returns ({name: best seconds}, {name: (it, res, p)})."""
    x0 = ps.pressure.to_numpy()
    rec = {k: [] for k in solvers}
    out = {}
    for _ in range(repeats):
        for name, solver in solvers.items():
            ps.pressure.from_numpy(x0)
            t0 = time.perf_counter()
            it, res = solver.solve()
            rec[name].append(time.perf_counter() - t0)
            out[name] = (it, res, ps.pressure.to_numpy())
    ps.pressure.from_numpy(x0)
    return {k: min(v) for k, v in rec.items()}, out


def race_forms(spacing: float, warmup: int, steps: int, repeats: int = 5, scheme="cmps-hs"):
    """Same process, same systems: MIC(0)-PCG in the textbook form (matrix product + two triangular sweeps
    per iteration) against Eisenstat's form (two sweeps, no product; what runs), each timed ``repeats``
    times interleaved from the same warm start; minimum kept. Also the largest pressure difference."""
    from taichi_mps.pressure.pcg_serial import SerialPCG as PCGSolver

    sim = warm_dam_break(spacing, scheme, warmup)
    cfg = sim.case.mps.pressure_solver
    forms = {"textbook": PCGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True, eisenstat=False),
             "eisenstat": PCGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True, eisenstat=True)}

    def measure():
        best, out = solve_interleaved(sim.ps, forms, repeats)
        p_ref = out["textbook"][2]
        row = {f"{k}_ms": v * 1e3 for k, v in best.items()}
        row.update({f"{k}_iterations": out[k][0] for k in forms})
        row["eisenstat_checks"] = forms["eisenstat"].true_residual_checks
        row["max_dp_over_p"] = float(np.abs(out["eisenstat"][2] - p_ref).max() / max(np.abs(p_ref).max(), 1e-300))
        return row

    return sim, mean_over_solves(sim, steps, measure)


def race_deflation(spacing: float, warmup: int, steps: int, repeats: int, blocks, scheme="cmps-hs"):
    """Same process, same systems: MIC(0)-PCG (Eisenstat's form) with subdomain deflation on blocks of each
    size in ``blocks`` (0 = none), each timed ``repeats`` times interleaved from the same warm start, minimum
    kept; iterations, coarse unknowns and the largest pressure difference from the undeflated solve."""
    from taichi_mps.pressure.pcg_serial import SerialPCG as PCGSolver

    sim = warm_dam_break(spacing, scheme, warmup, ["mps.pressure_solver.deflation_block=0"])
    cfg = sim.case.mps.pressure_solver
    solvers = {b: PCGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True, deflation_block=b) for b in blocks}

    def measure():
        best, out = solve_interleaved(sim.ps, solvers, repeats)
        ref = out[min(solvers)][2]
        row = {}
        for b, solver in solvers.items():
            row[f"b{b}_ms"] = best[b] * 1e3
            row[f"b{b}_iterations"] = out[b][0]
            row[f"b{b}_coarse"] = solver.deflation.num_coarse[None] if solver.deflate else 0
            row[f"b{b}_max_dp_over_p"] = float(np.abs(out[b][2] - ref).max() / max(np.abs(ref).max(), 1e-300))
        return row

    return sim, mean_over_solves(sim, steps, measure)


def tau_scan(case_path, overrides, warmup: int, steps: int, taus):
    """Mean and largest MIC(0)-PCG iteration counts for each modification parameter tau on the same systems:
    ``steps`` steps after ``warmup`` of the case, each system solved from the same warm start by one solver per
    tau (the run goes on with the configured one)."""
    from taichi_mps.config import load_case
    from taichi_mps.pressure.pcg_serial import SerialPCG as PCGSolver
    from taichi_mps.simulation import Simulation

    case = load_case(case_path, list(overrides))
    sim = Simulation(case)
    cfg = case.mps.pressure_solver
    solvers = {t: PCGSolver(sim.fluid, cfg.tolerance, cfg.max_iterations, True, mic_tau=t) for t in taus}
    hist = {t: [] for t in taus}
    ps = sim.ps
    orig = sim.solver.solve
    counting = [False]

    def wrapped():
        if counting[0]:
            x0 = ps.pressure.to_numpy()
            for t, solver in solvers.items():
                ps.pressure.from_numpy(x0)
                it, res = solver.solve()
                hist[t].append(it if res <= cfg.tolerance * (1 + 1e-6) else float("inf"))
            ps.pressure.from_numpy(x0)
        return orig()

    sim.solver.solve = wrapped
    for k in range(warmup + steps):
        counting[0] = k >= warmup
        sim.step()
    return sim, {str(t): {"mean": float(np.mean(v)), "max": float(np.max(v))} for t, v in hist.items()}


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def write_json(path, rows):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(rows, indent=2))
    print(f"wrote {path}")


def main():
    from bench import spacing_for
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 9000, 20000])
    ap.add_argument("--warmup", type=int, default=60)
    ap.add_argument("--systems", type=int, default=3)
    ap.add_argument("--scheme", default="cmps-hs")
    ap.add_argument("--amg", action="store_true")
    ap.add_argument("--only-amg", action="store_true", help="skip the numpy MIC, kappa and tolerance variants "
                    "(large N: the numpy MIC sweeps are slow)")
    ap.add_argument("--race", action="store_true", help="time MIC(0)-PCG against AMGSolver on the same "
                    "systems in one process (set-up, solve, hierarchy reuse), --systems steps after --warmup")
    ap.add_argument("--forms", action="store_true", help="time MIC(0)-PCG in the textbook form against "
                    "Eisenstat's form (what runs) on the same systems, --systems steps after --warmup")
    ap.add_argument("--deflation", type=int, nargs="+", help="MIC(0)-PCG with subdomain deflation on blocks of these "
                    "sizes (l0 cells a side) against none, same systems interleaved (--repeats)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--taus", type=float, nargs="+", help="MIC(0) iterations against the modification parameter "
                    "tau on --systems steps after --warmup of --case (default the dam break at each --sizes)")
    ap.add_argument("--case", help="--taus: a case file instead of the dam break (its own resolution)")
    ap.add_argument("--set", nargs="*", default=[], help="--taus: overrides for --case, key=value")
    ap.add_argument("--json", default=str(ROOT / "out" / "ppe_study.json"))
    args = ap.parse_args()
    import taichi as ti  # noqa: F401
    allrows = {}
    if args.taus:
        runs = ([(args.case, list(args.set))] if args.case else
                [(ROOT / "cases" / "dam_break.yaml", [f"domain.particle_spacing={spacing_for(n)}",
                                                       f"mps.scheme={args.scheme}", "backend.threads=1"])
                 for n in args.sizes])
        print(f"{'case':>40} {'N':>7} " + " ".join(f"{'tau ' + str(t):>14}" for t in args.taus), flush=True)
        for path, sets in runs:
            sim, r = tau_scan(path, sets, args.warmup, args.systems, args.taus)
            name = f"{Path(path).stem} {' '.join(sets)}"[:40]
            allrows[f"{name} {sim.ps.n}"] = {"particles": sim.ps.n, "iterations": r}
            print(f"{name:>40} {sim.ps.n:>7} " + " ".join(f"{r[str(t)]['mean']:>8.1f} ({r[str(t)]['max']:>3.0f})"
                                                       for t in args.taus), flush=True)
        write_json(args.json, allrows)
        return
    if args.deflation is not None:
        blocks = sorted(set(args.deflation) | {0})
        print(f"{'N':>7} {'rows':>7} " + " ".join(f"{'b' + str(b) + ' it':>7} {'coarse':>6} {'ms':>8} {'dp/p':>7}"
                                                 for b in blocks) + "  speed-up of each against b0", flush=True)
        for size in args.sizes:
            sim, r = race_deflation(spacing_for(size), args.warmup, args.systems, args.repeats, blocks,
                                    scheme=args.scheme)
            r["particles"], r["rows"] = sim.ps.n, int(sim.fluid.in_system.to_numpy().sum())
            allrows[str(size)] = r
            print(f"{r['particles']:>7} {r['rows']:>7} " + " ".join(
                f"{r[f'b{b}_iterations']:>7.1f} {r[f'b{b}_coarse']:>6.0f} {r[f'b{b}_ms']:>8.2f} "
                f"{r[f'b{b}_max_dp_over_p']:>7.0e}" for b in blocks) + "  " +
                " ".join(f"{r['b0_ms'] / r[f'b{b}_ms']:.2f}" for b in blocks if b), flush=True)
        write_json(args.json, allrows)
        return
    if args.forms:
        print(f"{'N':>7} {'rows':>7} {'it':>6} {'it Eis.':>7} {'checks':>6} {'textbook ms':>11} {'Eisenstat ms':>12} "
              f"{'speed-up':>8} {'max dp/p':>9}", flush=True)
        for size in args.sizes:
            sim, r = race_forms(spacing_for(size), args.warmup, args.systems, args.repeats, scheme=args.scheme)
            r["particles"], r["rows"] = sim.ps.n, int(sim.fluid.in_system.to_numpy().sum())
            allrows[str(size)] = r
            print(f"{r['particles']:>7} {r['rows']:>7} {r['textbook_iterations']:>6.1f} {r['eisenstat_iterations']:>7.1f} "
                  f"{r['eisenstat_checks']:>6.1f} {r['textbook_ms']:>11.2f} {r['eisenstat_ms']:>12.2f} "
                  f"{r['textbook_ms'] / r['eisenstat_ms']:>8.2f} {r['max_dp_over_p']:>9.1e}", flush=True)
        write_json(args.json, allrows)
        return
    if args.race:
        print(f"{'N':>7} {'rows':>7} {'MIC it':>6} {'MIC ms':>8} {'defl it':>7} {'defl ms':>8} {'AMG it':>6} {'xfer ms':>8} {'setup ms':>8} "
              f"{'AMG ms':>8} {'reuse1 it':>9} {'reuse1 ms':>9} {'reuse5 it':>9} {'reuse5 ms':>9}", flush=True)
        for size in args.sizes:
            sim, r = race(spacing_for(size), args.warmup, args.systems, scheme=args.scheme)
            r["particles"], r["rows"] = sim.ps.n, int(sim.fluid.in_system.to_numpy().sum())
            allrows[str(size)] = r
            print(f"{r['particles']:>7} {r['rows']:>7} {r['mic_iterations']:>6.1f} {r['mic']:>8.1f} "
                  f"{r['mic_deflated_iterations']:>7.1f} {r['mic_deflated']:>8.1f} "
                  f"{r['amg_iterations']:>6.1f} {r['transfer']:>8.1f} {r['setup']:>8.1f} {r['amg']:>8.1f} "
                  f"{r.get('amg_reuse1_iterations', float('nan')):>9.1f} {r.get('amg_reuse1', float('nan')):>9.1f} "
                  f"{r.get('amg_reuse5_iterations', float('nan')):>9.1f} {r.get('amg_reuse5', float('nan')):>9.1f}",
                  flush=True)
        write_json(args.json, allrows)
        return
    for size in args.sizes:
        spacing = spacing_for(size)
        sim, systems = capture(spacing, args.warmup, args.systems, args.scheme)
        m = int(systems[-1]["in_system"].sum())
        summ = study(systems, args.amg or args.only_amg, full_variants=not args.only_amg)
        allrows[str(size)] = {"particles": sim.ps.n, "rows": m, "spacing": spacing, "dt": sim.dt, "variants": summ}
        print(f"\nN = {sim.ps.n} particles, {m} rows, l0 = {spacing:g} m, dt = {sim.dt:.3g} s, "
              f"steps {args.warmup + 1}-{args.warmup + args.systems}", flush=True)
        print(f"{'variant':>24} {'it mean':>8} {'min':>4} {'max':>4} {'|p-p_direct|/|p|':>17}  extra")
        for name, d in summ.items():
            extra = {k: round(v, 4 if k == 'shift_over_diag' else 2) for k, v in d.items()
                     if k not in ("iterations", "err", "iterations_min", "iterations_max")}
            if "shift_over_diag" in extra:
                extra["shift_over_diag"] = f"{d['shift_over_diag']:.2e}"
            print(f"{name:>24} {d['iterations']:>8.1f} {d['iterations_min']:>4} {d['iterations_max']:>4} "
                  f"{d['err']:>17.2e}  {extra if extra else ''}", flush=True)
    write_json(args.json, allrows)


if __name__ == "__main__":
    main()
