"""The solver a case asks for: ``make_pressure_solver``, and the resolution of ``auto`` in
``mps.pressure_solver`` (method, deflation_block, workers) with the measurements that set the thresholds."""
import taichi as ti

from .amg import AMGSolver
from .direct import DirectSolver
from .pcg_parallel import ParallelPCG
from .pcg_serial import SerialPCG

# Subdomain deflation of MIC(0)-PCG (deflation.py) on blocks of DEFLATION_BLOCK l0 cells a side, from this many
# particles (docs/performance.md: blocks of 4, 6 and 8 on the same captured systems, interleaved, to 1e-8, 1 thread):
# the iterations fall from 29 / 37 / 50 / 71 to 22 / 25 / 28 / 29 at 9k / 20k / 40k / 80k (95 -> 30 at 150k, 130 -> 31
# at 300k), but the set-up (~1 ms at 9k) and a few W slots per row in every sweep cost more than that saves below
# ~25k: 0.93x at 9k, 0.91x at 20k, 1.31x at 40k, 1.74x at 80k, 1.9x at 150k, 2.7x at 300k. Against AMG-PCG (hierarchy
# rebuilt every 5 steps) the deflated MIC(0) wins 1.27x at 150k and 1.33x at 300k, so ``auto`` never picks AMG.
DEFLATION_MIN_PARTICLES = 30_000
DEFLATION_BLOCK = 6

# Two domains and a separator on two cores (two_domain.py) from this many particles: the dam break's whole step,
# tools/bench.py, 2 threads, runs alternating with the one-domain solver, ms per step one domain / two: 5k 8.3-8.8
# / 6.6-10.3 (a wash: the two-worker solves vary 2x from run to run at this size), 9k 15.0-16.1 / 10.3-12.2 when on
# two cores, 20k 36-44 / 26-34, 40k 76-89 / 55-68, 80k 164-176 / 127-132 (PPE iterations 28 / 33, 33 / 38, 41 / 49,
# 29 / 35 and 29 / 36 deflated); at 1k-3k forced onto two cores 2.3 / 2.6-2.8, 4.2-4.6 / 3.5-3.8, 5.3-6.4 / 4.3-4.6.
# Since the take-overs (two_domain.py) the two-worker solve no longer varies 2x at 5k. Re-measured on a later machine
# (same command, workers 1 / 2 forced, 3 rounds alternating, 80 steps after 30; 60 after 30 at 5k): 1.5k 3.55-3.74
# / 3.75-4.26 ms, 2.5k 4.88-6.49 / 4.07-6.39, 3.5k 7.10-8.05 / 5.84-6.08, 5k 10.7-11.3 / 6.3-7.7 (PPE iterations 22 /
# 25, 25 / 29, 27 / 32, 29 / 34). The phases outside the solve run faster too (3.5k: neighbours 2.1-2.4 / 1.35-1.64
# ms): with one worker the second core idles through the serial solve and is slow to start the next parallel loop.
# With domain 1 swept towards the separator (ordering.py two_domain_key), below the threshold still no gain: 1.5k
# 3.16-3.42 / 3.28-3.63 ms, 2.5k 4.75-5.48 / 4.78-5.16 (22 / 23 and 25 / 26 iterations), 3 rounds.
TWO_DOMAIN_MIN_PARTICLES = 3_000


def resolve_method(cfg) -> str:
    """mps.pressure_solver.method with 'auto' resolved: pcg at any size and arch (deflated from
    DEFLATION_MIN_PARTICLES on the CPU; it beat AMG at every size measured, up to 300k particles)."""
    return "pcg" if cfg.method == "auto" else cfg.method


def resolve_deflation_block(cfg, num_particles: int) -> int:
    """mps.pressure_solver.deflation_block with 'auto' resolved (see DEFLATION_MIN_PARTICLES), at either
    precision (f32 deflates since its solver vectors and sums are f64: wide.py)."""
    if cfg.deflation_block != "auto":
        return int(cfg.deflation_block)
    return DEFLATION_BLOCK if num_particles >= DEFLATION_MIN_PARTICLES else 0   # SerialPCG: MIC(0) path only


def resolve_workers(cfg, num_particles: int, parallel: bool = False, threads: int | None = None) -> int:
    """mps.pressure_solver.workers with 'auto' resolved: 2 (two domains, two_domain.py) from
    TWO_DOMAIN_MIN_PARTICLES on the CPU path when Taichi runs 2 or more CPU threads (``threads``: None = Taichi's
    setting), else 1. SerialPCG runs two domains only with MIC(0) in Eisenstat's form."""
    if cfg.workers != "auto":
        return int(cfg.workers)
    if threads is None:
        threads = ti.lang.impl.current_cfg().cpu_max_num_threads
    return 2 if not parallel and threads >= 2 and num_particles >= TWO_DOMAIN_MIN_PARTICLES else 1


def make_pressure_solver(fluid, cfg, arch: str = "cpu", parallel: bool | None = None):
    """The solver of ``cfg.method`` ('auto' resolved); its ``method`` attribute names the one chosen.
    ``parallel``: the PCG's parallel (GPU) path; None = by arch (tests force it on the CPU)."""
    parallel = arch != "cpu" if parallel is None else parallel
    method = resolve_method(cfg)
    if method in ("amg", "direct") and arch != "cpu":
        raise ValueError(f"mps.pressure_solver.method: '{method}' runs on the CPU backend only; use 'pcg'")
    if method == "amg":
        solver = AMGSolver(fluid, cfg.tolerance, cfg.max_iterations, cfg.warm_start, cfg.amg_rebuild_every)
    elif method == "direct":
        solver = DirectSolver(fluid, cfg.tolerance)
    elif parallel:
        solver = ParallelPCG(fluid, cfg.tolerance, cfg.max_iterations, cfg.warm_start,
                             preconditioner=cfg.preconditioner)
    else:
        solver = SerialPCG(fluid, cfg.tolerance, cfg.max_iterations, cfg.warm_start, preconditioner=cfg.preconditioner,
                           mic_tau=cfg.mic_tau, deflation_block=resolve_deflation_block(cfg, fluid.ps.n),
                           workers=resolve_workers(cfg, fluid.ps.n, parallel))
    solver.method = method
    return solver
