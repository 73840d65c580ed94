#!/usr/bin/env python3
"""The GPU code paths of the step against the CPU ones, measured on the CPU arch (prints a table, writes JSON).

    python tools/bench_gpu_paths.py                   # dam break at ~9k particles, 1 thread
    python tools/bench_gpu_paths.py --size 20000 --threads 2

1. Neighbour-list build (``ParticleSystem._counting_sort``: bin, sort, list) with the serial and with the
   parallel counting sort, and the DEM sub-step kernel with either broad-phase sort (150 disks): ms per call.
   The ratio is what the CPU would lose on the parallel sort (why it keeps the serial one).
2. PPE: one system captured after ``--steps`` steps, solved from the same warm start by the serial MIC(0)-PCG
   (CPU path) and the parallel PCG with Jacobi and with multicolour SSOR (GPU path): iterations, ms.
3. Per step of the dam break: kernel launches and host reads (``field[None]``, ``field[i]``, ``to_numpy``;
   each is a device sync on a GPU) on the CPU path and on the GPU path.
Timings on a shared machine are noisy: compare ratios from one run. Nothing here ran on a GPU.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))


def race_ms(fns: dict, repeat: int) -> dict:
    """Best time [ms] of each callable, calls interleaved (a shared machine's load hits all alike)."""
    import taichi as ti
    best = {k: float("inf") for k in fns}
    for k, fn in fns.items():
        fn()
    for _ in range(repeat):
        for k, fn in fns.items():
            ti.sync()
            t = time.perf_counter()
            fn()
            ti.sync()
            best[k] = min(best[k], 1e3 * (time.perf_counter() - t))
    return best


def best_ms(fn, repeat: int) -> float:
    import taichi as ti
    fn()
    ts = []
    for _ in range(repeat):
        ti.sync()
        t = time.perf_counter()
        fn()
        ti.sync()
        ts.append(time.perf_counter() - t)
    return 1e3 * min(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=9000, help="particles of the dam break (fluid + walls)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=30, help="steps before the PPE capture")
    ap.add_argument("--repeat", type=int, default=100)
    ap.add_argument("--json", default=str(ROOT / "out" / "bench_gpu_paths.json"))
    args = ap.parse_args()

    import taichi as ti
    from bench import HostReads, LaunchCounter, spacing_for
    from taichi_mps.backend import init_taichi
    from taichi_mps.config import case_from_dict, load_case
    from taichi_mps.fluid.particles import ParticleSystem
    from taichi_mps.pressure.pcg_parallel import ParallelPCG
    from taichi_mps.pressure.pcg_serial import SerialPCG
    from taichi_mps.simulation import Simulation
    from taichi_mps.solids.dem import DEM

    init_taichi("cpu", "f64", args.threads)
    l0 = spacing_for(args.size)
    case = load_case(ROOT / "cases" / "dam_break.yaml", [f"domain.particle_spacing={l0}",
                                                          f"backend.threads={args.threads}"])
    out = {"size": args.size, "spacing": l0, "threads": args.threads}

    # 1. sorts
    sim = Simulation(case)
    for _ in range(args.steps):
        sim.step()
    st = sim.ps.state_numpy()
    ps = sim.ps
    grids = {("parallel" if parallel else "serial"): ParticleSystem(
        st["pos"], st["type"], ps.box_lo, ps.box_hi, ps.search_radius, ps.l0, parallel_sort=parallel)
        for parallel in (False, True)}
    sort = race_ms({k: q._counting_sort for k, q in grids.items()}, args.repeat)
    rng = np.random.default_rng(3)
    cyl = [{"center": [0.02 + 0.011 * (i % 25), 0.006 + 0.011 * (i // 25)], "diameter": 0.01} for i in range(150)]
    dcase = case_from_dict({"domain": {"tank": {"width": 0.3, "height": 0.2}, "particle_spacing": 0.0025},
                            "time": {"end": 1.0}, "solids": {"density": 2700.0, "cylinders": cyl}})
    dems = {}
    for parallel in (False, True):
        dem = DEM(dcase, mode="parallel", parallel_sort=parallel)
        dem.vel.from_numpy(rng.normal(0.0, 0.01, (dem.n, 2)))
        dems["dem_substep_" + ("parallel" if parallel else "serial")] = (
            lambda dem=dem: dem._substep_parallel(0.0, 1e-6, 0))
    sort.update(race_ms(dems, args.repeat))
    out["sort_ms"] = sort
    out["neighbour_build_ratio_parallel_over_serial"] = sort["parallel"] / sort["serial"]

    # 2. PPE on one captured system
    gsim = Simulation(case, gpu_paths=True)   # same state, the GPU-path fields for the parallel solvers
    gsim.load_state(sim.state_numpy())
    gsim.ps.build_neighbour_list()
    gsim.fluid.predict(sim.dt)
    gsim.ps.build_neighbour_list()
    gsim.fluid.assemble_ppe(sim.dt)
    p0 = gsim.ps.pressure.to_numpy()
    ppe = {}
    solvers = {"mic(0), serial (CPU path)": SerialPCG(gsim.fluid, 1e-8, 2000),
               "jacobi, parallel": ParallelPCG(gsim.fluid, 1e-8, 2000, preconditioner="jacobi"),
               "multicolour ssor, parallel (GPU path)": ParallelPCG(gsim.fluid, 1e-8, 2000)}
    for name, s in solvers.items():
        def solve(s=s):
            gsim.ps.pressure.from_numpy(p0)
            return s.solve()
        it, res = solve()
        ppe[name] = {"iterations": it, "residual": res, "ms": best_ms(solve, max(3, args.repeat // 20))}
    out["ppe"] = ppe

    # 3. launches and host reads per step
    launches, reads = LaunchCounter(), HostReads()
    per_step = {}
    for gpu in (False, True):
        s = Simulation(case, gpu_paths=gpu)
        s.load_state(sim.state_numpy())
        for _ in range(3):
            s.step()
        launches.counts.clear()
        reads.n = 0
        launches.active = reads.active = True
        n = 10
        t = time.perf_counter()
        for _ in range(n):
            s.step()
        ti.sync()
        wall = time.perf_counter() - t
        launches.active = reads.active = False
        per_step["gpu path" if gpu else "cpu path"] = {
            "launches": sum(launches.counts.values()) / n, "host_reads": reads.n / n, "ms_on_cpu": 1e3 * wall / n,
            "ppe_iterations": s.last_ppe[0]}
    out["per_step"] = per_step

    print(f"dam break, {sim.ps.n} particles (l0 = {l0 * 1e3:.3g} mm), {args.threads} thread(s), CPU arch")
    print(f"neighbour-list build: serial sort {sort['serial']:.2f} ms, parallel sort {sort['parallel']:.2f} ms "
          f"(x{out['neighbour_build_ratio_parallel_over_serial']:.2f}); DEM sub-step (150 disks): serial grid "
          f"{sort['dem_substep_serial']:.3f} ms, parallel grid {sort['dem_substep_parallel']:.3f} ms")
    for k, v in ppe.items():
        print(f"PPE {k:<40} {v['iterations']:>5} iterations {v['ms']:>8.1f} ms")
    for k, v in per_step.items():
        print(f"per step, {k}: {v['launches']:.1f} launches, {v['host_reads']:.1f} host reads, "
              f"{v['ms_on_cpu']:.1f} ms on the CPU")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
