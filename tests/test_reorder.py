"""Periodic reordering of the liquid into search-cell order (``mps.reorder_every``, issue 8).

ParticleSystem.reorder_fluid permutes the liquid's slots (FLUID and the GHOSTs it became) among themselves;
every per-particle field that survives a step goes along, ``particle_id`` names each particle by its index
at generation. What must hold: the state and the neighbour sets seen by id are unchanged by a reorder; a run
that reorders every step follows the same physics as one that never does (to round-off: the sums over a
neighbour list run in another order); a restart across reorders is bit for bit; the VTU carries ``id``.
"""
import os

import numpy as np
import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from taichi_mps.config import ConfigError, case_from_dict, load_case  # noqa: E402
from taichi_mps.geometry import FLUID, GHOST  # noqa: E402

from helpers import CASES_DIR  # noqa: E402


def dam_break(reorder_every: int, *extra):
    from taichi_mps.simulation import Simulation
    return Simulation(load_case(CASES_DIR / "dam_break.yaml", ["domain.particle_spacing=0.008", "backend.threads=1",
                                                               f"mps.reorder_every={reorder_every}", *extra]))


def by_id(st: dict, keys=("pos", "vel", "pressure", "type")) -> dict:
    inv = np.argsort(st["id"])
    return {k: st[k][inv] for k in keys}


def neighbour_sets(ps) -> dict:
    ps.build_neighbour_list()
    nb, cnt, ids = ps.neighbours.to_numpy(), ps.neighbour_count.to_numpy(), ps.particle_id.to_numpy()
    return {int(ids[i]): frozenset(ids[nb[i, :cnt[i]]].tolist()) for i in range(ps.n)}


def test_reorder_keeps_every_particle_and_its_neighbours():
    """After a reorder: the same (id -> pos, vel, pressure, type) exactly (a permutation moves values, it
    computes nothing), walls and dummies keep their slots, the liquid's slots are in non-decreasing search
    cell (x fastest), and every particle has the same neighbours by id. Then a lost liquid particle (GHOST)
    goes behind the liquid, and a carried field (the variable-density models' rho_i) moves with its particle."""
    import taichi as ti
    sim = dam_break(0)
    for _ in range(15):   # off the lattice, with pressure and velocity
        sim.step()
    ps = sim.ps
    nf = sim.num_fluid
    rho = ti.field(float, ps.n)
    rho.from_numpy(1000.0 + ps.particle_id.to_numpy())   # a carried field: rho of particle id i is 1000 + i
    ps.enable_reorder(nf, carried=[rho])
    before = ps.state_numpy()
    nb_before = neighbour_sets(ps)
    ps.reorder_fluid()
    after = ps.state_numpy()
    assert sorted(after["id"].tolist()) == list(range(ps.n))
    assert np.array_equal(after["id"][nf:], np.arange(nf, ps.n)), "a wall or dummy particle moved"
    moved = int(np.count_nonzero(after["id"][:nf] != before["id"][:nf]))
    assert moved > nf // 2, f"only {moved} of {nf} liquid particles moved: the test would not see a permutation"
    b, a = by_id(before), by_id(after)
    for k in b:
        assert np.array_equal(a[k], b[k]), k
    c = np.floor((after["pos"][:nf] - ps.box_lo) / ps.search_radius).astype(int)
    key = c[:, 1] * ps.grid_shape[0] + c[:, 0]
    assert np.all(np.diff(key) >= 0), "liquid slots not in search-cell order"
    assert neighbour_sets(ps) == nb_before
    assert np.array_equal(rho.to_numpy(), 1000.0 + after["id"])

    t = ps.type.to_numpy()
    t[3] = GHOST
    lost = int(ps.particle_id[3])
    ps.type.from_numpy(t)
    ps.reorder_fluid()
    st = ps.state_numpy()
    assert st["type"][nf - 1] == GHOST and st["id"][nf - 1] == lost
    assert np.all(st["type"][:nf - 1] == FLUID)
    assert np.array_equal(rho.to_numpy(), 1000.0 + st["id"])


def test_reorder_every_step_gives_the_same_dam_break_by_id():
    """Dam break (l0 = 8 mm, 648 liquid particles), 20 steps reordering every step against never.

    The neighbour lists hold the same pairs in another order, so every sum over them changes by round-off
    (1e-16 relative) and the PCG (warm-started, tolerance 1e-8) may stop one iteration apart. Measured: after
    20 steps positions 2.8e-17 m apart, velocity 1.7e-15 m/s, pressure 7.2e-15 of its maximum; after 60 steps
    8.6e-14 m, 5.1e-11 m/s, 6.4e-10 (a PCG stop one iteration apart). Tolerances: 1e-12 m (1.25e-10 l0), 1e-9 m/s, 1e-7 of max p (10 x the
    PCG tolerance, the most one iteration more or less can move it); every type the same."""
    a, b = dam_break(0), dam_break(1)
    for _ in range(20):
        a.step()
        b.step()
    assert a.t == b.t
    sa, sb = by_id(a.ps.state_numpy()), by_id(b.ps.state_numpy())
    assert not np.array_equal(b.ps.particle_id.to_numpy(), np.arange(b.ps.n)), "no reorder happened"
    assert np.array_equal(sa["type"], sb["type"])
    assert np.abs(sa["pos"] - sb["pos"]).max() < 1e-12
    assert np.abs(sa["vel"] - sb["vel"]).max() < 1e-9
    assert np.abs(sa["pressure"] - sb["pressure"]).max() < 1e-7 * np.abs(sa["pressure"]).max()


def test_restart_across_reorders_is_bit_for_bit():
    """reorder_every = 3: 10 steps straight, against the state of step 4 (permuted, with ids) loaded into a new
    Simulation and run 6 more steps (reorders at steps 6 and 9). Every state array identical: the reorder is on
    the step count, and nothing it leaves behind is missing from the state."""
    from taichi_mps.simulation import Simulation
    a = dam_break(3)
    for s in range(10):
        if s == 4:
            saved = a.state_numpy()
        a.step()
    assert not np.array_equal(saved["fluid/id"], np.arange(a.ps.n))
    c = Simulation(a.case)
    c.load_state(saved)
    for _ in range(6):
        c.step()
    sa, sc = a.state_numpy(), c.state_numpy()
    assert sa.keys() == sc.keys() and "fluid/id" in sa
    for k in sa:
        assert np.array_equal(sa[k], sc[k]), k


def test_coupled_overlap_mixed_with_reorder():
    """overlap_mixed (rho_i carried across steps) with two disks, 12 steps reordering every 4 steps against
    never: the bodies move the same (positions within 1e-12 m: round-off, as the dam break above), the mixture
    density by id the same (1e-9 kg/m^3), and each liquid particle's rho is eq. 16 of its own phi,
    rho_l + (rho_s - rho_l) phi (1e-9 kg/m^3), with phi > 0 somewhere."""
    from taichi_mps.simulation import Simulation
    from taichi_mps.validation import coupled_case
    runs = []
    for k in (0, 4):
        case = coupled_case("overlap_mixed", width=0.08, height=0.08, water=0.05, l0=0.0025,
                              cylinders=[(0.02, 0.03, 0.01), (0.055, 0.045, 0.01)], density=2700.0, t_end=1.0,
                              threads=1, mps={"reorder_every": k})
        sim = Simulation(case)
        for _ in range(12):
            sim.step()
        runs.append(sim)
    a, b = runs
    assert not np.array_equal(b.ps.particle_id.to_numpy(), np.arange(b.ps.n)), "no reorder happened"
    assert np.abs(a.dem.pos.to_numpy() - b.dem.pos.to_numpy()).max() < 1e-12
    da, db = (by_id({"id": s.ps.particle_id.to_numpy(), "rho": s.fluid.density.to_numpy()}, ("rho",))["rho"]
              for s in runs)
    assert np.abs(da - db).max() < 1e-9
    phi = b.coupling.phi_total.to_numpy()
    rho = b.fluid.density.to_numpy()
    fl = b.ps.type.to_numpy() == FLUID
    assert np.count_nonzero(fl & (phi > 0.5)) > 10
    assert np.abs(rho[fl] - (1000.0 + 1700.0 * phi[fl])).max() < 1e-9


def test_vtu_has_particle_ids(tmp_path):
    """The particle VTU carries point data ``id`` (int), a permutation of 0..n-1 that follows each particle."""
    import meshio
    from taichi_mps.run import runner as runner_mod
    case = load_case(CASES_DIR / "dam_break.yaml", ["domain.particle_spacing=0.008", "backend.threads=1",
                                                    "mps.reorder_every=2", "time.end=0.01", "output.interval=0.01",
                                                    "output.frames.enabled=false", "output.progress=false"])
    out = tmp_path / "run"
    assert runner_mod.Runner(case, out_dir=out).run() == 0
    runner_mod.setup_logging(None)
    ids = []
    for name in ("particles_000000.vtu", "particles_000001.vtu"):
        m = meshio.read(out / "vtu" / name)
        i = np.asarray(m.point_data["id"]).ravel()
        assert i.dtype.kind == "i" and sorted(i.tolist()) == list(range(len(m.points)))
        ids.append(i)
    assert not np.array_equal(ids[0], ids[1]), "no reorder between the outputs"


@pytest.mark.parametrize("value, message", [(-1, ">= 0"), (1.5, "integer"), ("often", "integer")])
def test_reorder_every_is_validated(value, message):
    with pytest.raises(ConfigError) as e:
        case_from_dict({"domain": {"tank": {"width": 0.2, "height": 0.1}, "particle_spacing": 0.01},
                        "fluid": {"blocks": [{"x": [0.0, 0.05], "y": [0.0, 0.05]}]}, "time": {"end": 0.1},
                        "mps": {"reorder_every": value}})
    text = "\n".join(e.value.errors)
    assert "mps.reorder_every" in text and message in text, text
