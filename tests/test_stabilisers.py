"""The MPS stabilisers (docs/stabilisers.md): dynamic stabilization (DS), particle shifting, and the still tank's
parasitic currents with the defaults.

Each test states the measured figure and why its bound is what it is.
"""
import numpy as np
import pytest

from operator_checks import lattice_block
from taichi_mps.backend import init_taichi
from taichi_mps.config import StabilizationConfig


@pytest.fixture(autouse=True)
def _taichi():
    init_taichi("cpu", "f64", 1)


def _pair_distances(pos):
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    return d[np.triu_indices(len(pos), 1)]


def test_dynamic_stabilization_conserves_momentum_and_separates_close_pairs():
    """A free 12 x 12 block jittered by 0.2 l0 (closest pair 0.70 l0), random velocities, one DS pass (threshold
    0.9 l0, dt = 1 ms): the summed velocity of the equal-mass particles must not change (every pair term is equal and
    opposite: round-off, measured ~1e-17 of the summed |du|), pairs beyond the threshold give nothing (a lattice
    block at pitch l0 is left exactly as it is), and the closest pair moves apart."""
    l0, dt = 0.01, 1e-3
    ds = StabilizationConfig(enabled=True, distance=0.9)
    ps, fluid, pos = lattice_block(12, 12, l0, jitter=0.2, seed=3, mps={"stabilization": ds})
    rng = np.random.default_rng(1)
    v0 = rng.normal(0.0, 0.1, pos.shape)
    ps.vel.from_numpy(v0)
    before = _pair_distances(pos).min()
    assert before < 0.8 * l0
    fluid.dynamic_stabilization(dt)
    v1 = ps.vel.to_numpy()
    du = v1 - v0
    assert np.abs(du).sum() > 0.0
    assert np.abs(du.sum(axis=0)).max() < 1e-12 * np.abs(du).sum()
    after = _pair_distances(ps.pos.to_numpy()).min()
    assert after > before
    np.testing.assert_allclose(ps.pos.to_numpy() - pos, dt * du, atol=1e-15)

    ps, fluid, pos = lattice_block(8, 8, l0, mps={"stabilization": ds})
    ps.vel.from_numpy(v0[:len(pos)])
    fluid.dynamic_stabilization(dt)
    assert np.array_equal(ps.vel.to_numpy(), v0[:len(pos)])
    assert np.array_equal(ps.pos.to_numpy(), pos)


def test_shifting_keeps_every_particle_and_keeps_them_inside():
    """Particle shifting (coefficient 0.1, cap 0.1 l0 per step) through a small dam break (column 4 x 8 cm,
    l0 = 4 mm, tank 20 cm) to t = 0.15 s, past the impact on the right wall: no particle lost or turned ghost,
    every fluid particle inside the tank, and the shift moved the particles (the run differs from one without)."""
    from taichi_mps.config import case_from_dict
    from taichi_mps.geometry import FLUID
    from taichi_mps.simulation import Simulation

    def run(shifting):
        sim = Simulation(case_from_dict({
            "backend": {"threads": 1},
            "domain": {"tank": {"width": 0.2, "height": 0.12}, "particle_spacing": 0.004},
            "fluid": {"blocks": [{"x": [0.0, 0.04], "y": [0.0, 0.08]}]},
            "mps": {"shifting": {"enabled": shifting, "coefficient": 0.1}}, "time": {"end": 0.15}}))
        n_fluid = int((sim.ps.type.to_numpy() == FLUID).sum())
        sim.advance_to(0.15)
        types = sim.ps.type.to_numpy()
        return sim, n_fluid, types

    sim, n0, types = run(True)
    fluid = types == FLUID
    assert int(fluid.sum()) == n0 and int(sim.ps.lost[None]) == 0
    pos = sim.ps.pos.to_numpy()[fluid]
    assert pos[:, 0].min() > 0.0 and pos[:, 0].max() < 0.2 and pos[:, 1].min() > 0.0
    plain, _, _ = run(False)
    assert not np.allclose(plain.ps.pos.to_numpy()[fluid], pos)


# The still tank (validation.still_tank: 5 x 5 cm, l0 = 2 mm, 0.3 s relaxed with u x 0.9 per step, then the RMS fluid
# speed over 0.5 s). Target: <= 2 mm/s. Without a stabiliser the square start lattice gives way at depth to a
# rearranged one (a grain boundary from the floor corners, up to 30 mm/s on it): the pair sum's 2 p_i sum r w / r^2
# pushes the compressed lattice over. The smoothed background removes most of that force, DS at 0.95 l0 stops the
# pairs that start the rearrangement; together the lattice holds and only the surface rows move.
QUIET = {"gradient_background": "smoothed", "stabilization": {"enabled": True, "distance": 0.95}}


@pytest.fixture(scope="module")
def quiet_tank():
    from taichi_mps.validation import still_tank
    init_taichi("cpu", "f64", 1)
    return still_tank(QUIET)


def test_still_tank_quieter_with_smoothed_background_and_ds(quiet_tank):
    """Smoothed background + DS (0.95 l0): RMS 2.24 mm/s over the window, 1.77 mm/s at its end (2.12 and 2.20 mm/s
    mean in two other realisations: PPE tolerance 1e-9, 1e-7), against 7.32 mm/s with the defaults, 4.33 with the
    smoothed background alone and 7.06-8.10 with DS alone (docs/stabilisers.md). Asserted: under 3 mm/s, and
    decaying (end below the mean)."""
    assert quiet_tank["rms_mean"] < 3e-3
    assert quiet_tank["rms_end"] < quiet_tank["rms_mean"]


@pytest.mark.xfail(strict=True, reason="smoothed background + DS: 2.24 mm/s mean over the window (2.06-2.32 over "
                   "realisations and neighbouring settings, 1.3-1.8 at its end), just above the 2 mm/s target; the "
                   "surface rows still move")
def test_still_tank_meets_the_target_with_smoothed_background_and_ds(quiet_tank):
    assert quiet_tank["rms_mean"] <= 2e-3


@pytest.mark.xfail(strict=True, reason="defaults (CMPS-HS, no background, no DS): 7.32 mm/s mean, 8.67 at the end; "
                   "the square lattice rearranges at depth during the window")
def test_still_tank_parasitic_currents_with_the_defaults():
    from taichi_mps.validation import still_tank
    assert still_tank({})["rms_mean"] <= 2e-3
