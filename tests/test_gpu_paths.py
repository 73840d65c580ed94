"""The GPU code paths of the step, run on the CPU arch (no GPU was available to this project's tests).

``Simulation(case, gpu_paths=True)`` compiles what a CUDA run compiles: the parallel counting sorts of the
neighbour grid (and of the elimination order) and of the DEM broad phase (taichi_mps/backend/sorting.py), the
parallel PCG with its multicolour SSOR preconditioner, the per-sub-step parallel DEM kernel, and the stop
checks gathered into one status read per step (taichi_mps/backend/status.py).

* The sorts must give the serial sorts' lists bit-for-bit (same cell lists, same neighbour lists).
* The parallel PCG (both preconditioners) must give the direct solver's pressure to the tolerance of
  tests/test_solvers.py (residual 1e-10 -> max |p - p_direct| < 1e-7 max |p_direct|).
* A stepped run is not bit-identical: the PPE is solved to |r| <= 1e-8 |b| by two different preconditioned
  iterations, so the two pressures differ by up to ~kappa 1e-8 of max |p|: with kappa ~1e3
  (tests/test_solvers.py) by dp <= 1e-5 max|p| (measured: 2.5e-9 after 25 dam-break steps). The DEM's
  parallel kernel differs from the fused one at round-off (tests/test_dem.py). Over a step dt the velocity
  then moves by at most du = dt / rho * 2 dp / l0 and the positions by dt times the velocity difference
  reached; the tolerances below are those bounds summed over the steps run (each docstring gives the
  figures): far above the measured differences, far below any physical change (the runs move particles
  by ~l0).
"""
import numpy as np
import pytest

from taichi_mps.backend import init_taichi
from taichi_mps.config import case_from_dict, load_case
from helpers import CASES_DIR

DAM_L0 = 0.004   # dam break of cases/dam_break.yaml at l0 = 4 mm: 3940 particles


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    init_taichi("cpu", "f64", 2)


def dam_case(*overrides):
    return load_case(CASES_DIR / "dam_break.yaml", [f"domain.particle_spacing={DAM_L0}", "backend.threads=2",
                                                    *overrides])


# --------------------------------------------------------------------------------------------------
# sorts: bit-for-bit

def test_parallel_sort_gives_the_serial_cell_and_neighbour_lists():
    """Dam-break state after 15 steps (particles no longer on the lattice), plus two particles moved out of
    the grid box (they must turn GHOST on both paths): cell_start, cell_particles, the neighbour lists and
    the elimination order of the parallel sort equal the serial sort's exactly."""
    from taichi_mps.fluid.particles import ParticleSystem
    from taichi_mps.pressure.ordering import EliminationOrder
    from taichi_mps.simulation import Simulation

    sim = Simulation(dam_case())
    for _ in range(15):
        sim.step()
    st = sim.ps.state_numpy()
    pos, types = st["pos"].copy(), st["type"].copy()
    pos[0] = (-1.0, 0.1)
    pos[5] = (0.1, np.nan)
    ps = sim.ps
    out = {}
    for parallel in (False, True):
        q = ParticleSystem(pos, types, ps.box_lo, ps.box_hi, ps.search_radius, ps.l0, parallel_sort=parallel)
        assert q.parallel_sort == parallel
        q.build_neighbour_list()
        o = EliminationOrder(q)
        o.build()
        cnt = q.neighbour_count.to_numpy()
        nb = np.where(np.arange(q.max_neighbours)[None, :] < cnt[:, None], q.neighbours.to_numpy(), -1)
        out[parallel] = {"cell_start": q.cell_start.to_numpy(), "cell_particles": q.cell_particles.to_numpy(),
                         "neighbour_count": cnt, "neighbours": nb, "type": q.type.to_numpy(),
                         "lost": q.lost[None], "order": o.order.to_numpy()[:o.num_ordered[None]],
                         "order_rank": o.order_rank.to_numpy(), "order_start": o.order_start.to_numpy()}
    a, b = out[False], out[True]
    assert a["lost"] == 2 and np.diff(a["cell_start"]).max() > 5   # the state tests what it should
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_parallel_dem_grid_gives_the_serial_cell_lists():
    """DEM pile of 150 jittered disks (some above the tank top, in clamped cells), parallel-mode kernel with
    the serial and with the parallel broad-phase sort: the same cell counts, starts and body lists."""
    from taichi_mps.solids.dem import DEM

    rng = np.random.default_rng(3)
    n = 150
    cyl = [{"center": [0.02 + 0.011 * (i % 25), 0.006 + 0.011 * (i // 25)], "diameter": 0.01} for i in range(n)]
    case = case_from_dict({"domain": {"tank": {"width": 0.3, "height": 0.07}, "particle_spacing": 0.0025},
                           "time": {"end": 1.0}, "solids": {"density": 2700.0, "cylinders": cyl}})
    ii, jj = np.arange(n) % 15, np.arange(n) // 15
    pos = np.column_stack([0.08 + 0.0098 * ii, 0.02 + 0.0098 * jj]) + rng.uniform(-5e-4, 5e-4, (n, 2))
    out = []
    for parallel in (False, True):
        dem = DEM(case, mode="parallel", parallel_sort=parallel)
        assert dem.parallel_sort == parallel
        dem.pos.from_numpy(pos)
        dem.max_overlap(0.0)   # builds the grid
        c = dem.ncell
        out.append({"cell_of": dem.cell_of.to_numpy(), "cell_count": dem.cell_count.to_numpy(),
                    "cell_start": dem.cell_start.to_numpy()[:c], "sorted_ids": dem.sorted_ids.to_numpy()})
    assert out[0]["cell_count"].max() >= 3
    for k in out[0]:
        assert np.array_equal(out[0][k], out[1][k]), k


# --------------------------------------------------------------------------------------------------
# parallel PCG against the direct solver

@pytest.mark.parametrize("pc", ["mic", "jacobi"])
def test_parallel_pcg_matches_direct_solver(pc):
    """Still column 0.1 x 0.1 m, l0 = 5 mm (tests/test_solvers.py): two steps with the GPU paths and a
    residual tolerance of 1e-10; after each the direct solver solves the same system, and
    max |p - p_direct| < 1e-7 max |p_direct|. 'mic' on the parallel path is multicolour SSOR: it must need
    clearly fewer iterations than Jacobi (measured at step 2: SSOR 31, Jacobi 49; serial MIC(0) 22), so its
    bound, 40, is below Jacobi's count; Jacobi's bound is 60."""
    from taichi_mps.pressure.direct import DirectSolver
    from taichi_mps.simulation import Simulation

    data = {"domain": {"tank": {"width": 0.1, "height": 0.12}, "particle_spacing": 0.005},
            "fluid": {"blocks": [{"x": [0.0, 0.1], "y": [0.0, 0.1]}]}, "time": {"end": 2.0},
            "mps": {"pressure_solver": {"method": "pcg", "tolerance": 1e-10, "preconditioner": pc}}}
    sim = Simulation(case_from_dict(data), gpu_paths=True)
    assert not sim.solver.serial
    assert sim.solver.preconditioner == ("multicolour-sgs" if pc == "mic" else "jacobi")
    direct = DirectSolver(sim.fluid)
    for step in (1, 2):
        sim.step()
        it, res = sim.last_ppe
        assert res <= 1e-10
        p = sim.ps.pressure.to_numpy()
        direct.solve()
        ref = sim.ps.pressure.to_numpy()
        assert np.abs(p - ref).max() < 1e-7 * np.abs(ref).max(), step
        sim.ps.pressure.from_numpy(p)
    assert it < (40 if pc == "mic" else 60), it


# --------------------------------------------------------------------------------------------------
# stepped runs: the GPU paths against the CPU path

def _compare(a, b, *, dx: float, du: float, dp: float):
    sa, sb = a.ps.state_numpy(), b.ps.state_numpy()
    assert np.array_equal(sa["type"], sb["type"])
    fluid = sa["type"] == 0
    assert np.abs(sa["pos"] - sb["pos"])[fluid].max() < dx
    assert np.abs(sa["vel"] - sb["vel"])[fluid].max() < du
    assert np.abs(sa["pressure"] - sb["pressure"]).max() < dp * np.abs(sa["pressure"]).max()


def test_dam_break_with_gpu_paths_matches_the_cpu_path():
    """Dam break, 3940 particles, 25 steps of dt = 0.2 l0 / sqrt(2 g 2a) = 3.3e-4 s, p <= rho g 2a = 2.9 kPa:
    per step du = dt/rho * 2e-5 p_max / l0 = 4.8e-9 m/s, so over 25 steps du < 25 * 4.8e-9 = 1.2e-7 m/s and
    dx < dt * (1 + ... + 25) * 4.8e-9 = 5.1e-10 m; pressure within 1e-5 max|p| (module doc). Measured:
    dx 1.7e-13 m, du 1.2e-10 m/s, dp 2.5e-9 max|p|. Same time steps, same lost count."""
    from taichi_mps.simulation import Simulation

    a = Simulation(dam_case())
    b = Simulation(dam_case(), gpu_paths=True)
    assert (a.gpu_paths, b.gpu_paths, b.ps.parallel_sort, b.solver.serial) == (False, True, True, False)
    for _ in range(25):
        assert a.step() == b.step()
    assert a.max_speed == pytest.approx(b.max_speed, rel=1e-6)
    assert a.ps.lost[None] == b.ps.lost[None]
    _compare(a, b, dx=5.1e-10, du=1.2e-7, dp=1e-5)


def test_coupled_overlap_mixed_with_gpu_paths_matches_the_cpu_path():
    """overlap_mixed, 3 aluminium cylinders (D = 1 cm, D/l0 = 4) falling into a 6 x 5 cm pool, 20 steps of
    dt = 5.0e-4 s, p_max = 0.61 kPa: from the PPE du = 5e-4/1000 * 2e-5 * 610 / 2.5e-3 = 2.4e-9 m/s per step,
    4.9e-8 m/s over 20 steps, dx < 5e-4 * 210 * 2.4e-9 = 2.5e-10 m; the fused and the parallel DEM kernel
    differ at round-off (tests/test_dem.py: within 1e-9 over 20 ms), which the liquid inside the bodies
    follows: tolerances 1e-9 m and 1e-7 m/s for liquid and bodies. Measured: liquid 6.6e-13 m, 1.4e-10 m/s,
    dp 1.6e-9 max|p|; bodies 3.6e-14 m, 1.9e-11 m/s."""
    from taichi_mps.simulation import Simulation

    data = {"domain": {"tank": {"width": 0.06, "height": 0.08}, "particle_spacing": 0.0025},
            "fluid": {"blocks": [{"x": [0.0, 0.06], "y": [0.0, 0.05]}]}, "time": {"end": 1.0},
            "solids": {"density": 2700.0, "substeps": "auto",
                       "cylinders": [{"center": [x, 0.045], "diameter": 0.01} for x in (0.015, 0.03, 0.045)]},
            "coupling": {"model": "overlap_mixed"}}
    a = Simulation(case_from_dict(data))
    b = Simulation(case_from_dict(data), gpu_paths=True)
    assert (a.dem.mode, b.dem.mode, b.dem.parallel_sort) == ("fused", "parallel", True)
    for _ in range(20):
        assert a.step() == b.step()
    _compare(a, b, dx=1e-9, du=1e-7, dp=1e-5)
    assert np.abs(a.dem.pos.to_numpy() - b.dem.pos.to_numpy()).max() < 1e-9
    assert np.abs(a.dem.vel.to_numpy() - b.dem.vel.to_numpy()).max() < 1e-7
    assert np.abs(a.dem.vel.to_numpy()).max() > 0.01   # the bodies did move


# --------------------------------------------------------------------------------------------------
# stop checks from one status read

class _HostReads:
    """Counts Python-side reads of Taichi fields (``f[None]``, ``f[i]``, ``to_numpy``): each is a device sync
    on a GPU."""

    def __init__(self, monkeypatch):
        from taichi.lang.field import ScalarField
        from taichi.lang.matrix import MatrixField
        self.n = 0
        for cls in (ScalarField, MatrixField):
            for name in ("to_numpy", "__getitem__"):
                orig = getattr(cls, name)

                def wrapped(*a, _orig=orig, **k):
                    self.n += 1
                    return _orig(*a, **k)
                monkeypatch.setattr(cls, name, wrapped)


def test_gpu_path_reads_the_device_twice_per_coupled_step(monkeypatch):
    """With the GPU paths a coupled step reads the device at most twice (the PCG's convergence check, the
    step's status; measured 2.0): no numpy in the step loop. The CPU path reads 6 times (the overflow flag
    after each list build, the liquid speed, the lost count, the bodies' velocities and positions)."""
    from taichi_mps.simulation import Simulation

    data = {"domain": {"tank": {"width": 0.06, "height": 0.08}, "particle_spacing": 0.0025},
            "fluid": {"blocks": [{"x": [0.0, 0.06], "y": [0.0, 0.05]}]}, "time": {"end": 1.0},
            "solids": {"density": 2700.0, "cylinders": [{"center": [0.03, 0.045], "diameter": 0.01}]},
            "coupling": {"model": "overlap_mixed"}}
    counts = {}
    for gpu in (False, True):
        sim = Simulation(case_from_dict(data), gpu_paths=gpu)
        for _ in range(3):
            sim.step()
        reads = _HostReads(monkeypatch)
        for _ in range(5):
            sim.step()
        counts[gpu] = reads.n / 5
        monkeypatch.undo()
    assert counts[True] <= 2.0 < counts[False], counts


def test_status_stop_messages_equal_the_cpu_path():
    """A blow-up caught from the status read gives the CPU path's error and message: a liquid particle at
    150 m/s upwards from the surface (63 x the reference speed sqrt(2 g 2a) = 2.39 m/s: above the 50 x limit), and a body pushed
    below the floor."""
    from taichi_mps.geometry import FLUID
    from taichi_mps.simulation import Simulation, SimulationDiverged

    msgs = {}
    for gpu in (False, True):
        sim = Simulation(dam_case(), gpu_paths=gpu)
        sim.step()
        v, y = sim.ps.vel.to_numpy(), sim.ps.pos.to_numpy()[:, 1]
        v[int(np.argmax(np.where(sim.ps.type.to_numpy() == FLUID, y, -1.0)))] = (0.0, 150.0)   # top: free
        sim.ps.vel.from_numpy(v)
        with pytest.raises(SimulationDiverged) as exc:
            sim.step()
        msgs[("fluid", gpu)] = str(exc.value)
        solids = case_from_dict({"domain": {"tank": {"width": 0.1, "height": 0.1}, "particle_spacing": 0.0025},
                                 "time": {"end": 1.0}, "solids": {"density": 2700.0, "cylinders": [
                                     {"center": [0.03, 0.02], "diameter": 0.01},
                                     {"center": [0.06, 0.02], "diameter": 0.01}]}})
        sim = Simulation(solids, gpu_paths=gpu)
        sim.dem.pos.from_numpy(np.array([[0.03, 0.02], [0.06, -0.01]]))
        with pytest.raises(SimulationDiverged) as exc:
            sim.step()
        msgs[("dem", gpu)] = str(exc.value)
    assert "fluid speed" in msgs[("fluid", False)] and "cylinder 1 at" in msgs[("dem", False)]
    assert msgs[("fluid", False)] == msgs[("fluid", True)]
    assert msgs[("dem", False)] == msgs[("dem", True)]
