"""The three solid-liquid interaction models (paper section 2-2): overlap fraction, still water,
floating, settling, momentum exchange, contact through liquid, resolution range.

Each physics test runs every model on a small case (CPU, f64). The reference and the tolerance are stated
in each test. Where a model misses a target, the test is an xfail whose reason gives the measured figure.
"""
import math
import os

import numpy as np
import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from taichi_mps.backend import init_taichi  # noqa: E402
from taichi_mps.config import ConfigError, case_from_dict  # noqa: E402
from taichi_mps.coupling import MIN_RESOLUTION, MODELS  # noqa: E402
from taichi_mps.coupling.overlap import overlap_fraction_np  # noqa: E402
import scenarios as v  # noqa: E402  (tests/scenarios.py)

MODEL_PARAMS = [pytest.param(m, id=m) for m in MODELS]


# ---------------------------------------------------------------------------------------------
# Overlap fraction (numpy twin and kernel)
# ---------------------------------------------------------------------------------------------
def _lattice(cx, cy, r, l0, pad=2):
    i = np.arange(math.floor((cx - r) / l0) - pad, math.ceil((cx + r) / l0) + pad)
    j = np.arange(math.floor((cy - r) / l0) - pad, math.ceil((cy + r) / l0) + pad)
    ii, jj = np.meshgrid(i, j, indexing="ij")
    return (ii.ravel() + 0.5) * l0, (jj.ravel() + 0.5) * l0


def _area_errors(D_over_l0, method, samples=20):
    rng = np.random.default_rng(1)
    l0 = 1.0
    r = 0.5 * D_over_l0 * l0
    errors = []
    for _ in range(samples):
        cx, cy = rng.uniform(0, 1, 2)
        px, py = _lattice(cx, cy, r, l0)
        phi = overlap_fraction_np(px, py, cx, cy, r, l0, method)
        assert phi.min() >= 0.0 and phi.max() <= 1.0
        errors.append(abs(phi.sum() * l0 * l0 / (math.pi * r * r) - 1.0))
    return max(errors)


@pytest.mark.parametrize("D_over_l0", [4.0, 7.3, 20.0])
def test_overlap_fraction_exact_sums_to_disk_area(D_over_l0):
    """phi in [0, 1] and sum phi l0^2 = pi R^2 for the closed-form circle-cell area: the cells tile the
    plane, so only round-off remains (1e-9), for any centre position."""
    assert _area_errors(D_over_l0, "exact") < 1e-9


def test_overlap_fraction_ramp_area_converges():
    """The distance ramp's area error (largest over 20 centre positions) falls with resolution and is
    within 1 % from D/l0 = 8 (measured: 4.3 % at D/l0 = 4, 0.9 % at 8, 0.2 % at 20; the ramp over-counts
    by ~pi l0^2 / 12 / (pi R^2) on average): that is why 'exact' is the default."""
    e = [_area_errors(ratio, "ramp") for ratio in (4.0, 8.0, 20.0)]
    assert e[0] > e[1] > e[2]
    assert e[1] < 0.01 and e[2] < 0.01


def test_overlap_fraction_exact_against_monte_carlo():
    """The closed form against a fine sub-sampling of single cells (error of the sampling ~1e-3)."""
    rng = np.random.default_rng(2)
    s = (np.arange(400) + 0.5) / 400 - 0.5
    sx, sy = np.meshgrid(s, s)
    for _ in range(30):
        cx, cy = rng.uniform(-2.5, 2.5, 2)
        r = rng.uniform(0.3, 3.0)
        phi = overlap_fraction_np(0.0, 0.0, cx, cy, r, 1.0)
        sampled = np.mean((sx - cx) ** 2 + (sy - cy) ** 2 < r * r)
        assert abs(float(phi) - sampled) < 4e-3


@pytest.mark.parametrize("method", ["exact", "ramp"])
def test_overlap_fraction_continuous_as_disk_moves(method):
    """A disk moved by dx across a lattice cell changes any cell's phi by at most what one cell implies:
    exact: the swept area is at most the chord in the cell (<= sqrt(2) l0) times dx, so |dphi| <= sqrt(2) dx/l0;
    ramp: |dphi| <= dx/l0 (a distance ramp of slope 1/l0)."""
    l0, r, dx = 1.0, 2.5, 1.0 / 64
    bound = (math.sqrt(2.0) if method == "exact" else 1.0) * dx / l0 * (1 + 1e-9)
    px, py = _lattice(0.0, 0.0, r + 1.0, l0)
    prev = overlap_fraction_np(px, py, 0.0, 0.3, r, l0, method)
    worst = 0.0
    for k in range(1, 65):
        cur = overlap_fraction_np(px, py, k * dx, 0.3 + 0.5 * k * dx, r, l0, method)
        worst = max(worst, float(np.abs(cur - prev).max()))
        prev = cur
    assert worst <= bound * math.hypot(1.0, 0.5), f"largest jump {worst:.4g} for a move of {dx * math.hypot(1, .5):.4g} l0"


@pytest.mark.parametrize("method", ["exact", "ramp"])
def test_overlap_kernel_matches_numpy(method):
    """The Taichi kernel's phi equals the numpy twin for every liquid particle of a coupled case."""
    from taichi_mps.simulation import Simulation
    D, l0 = 0.01, 0.0017
    sim = Simulation(v.coupled_case("overlap_single", width=0.04, height=0.04, water=0.03, l0=l0,
                                    cylinders=[(0.0203, 0.0151, D)], density=2700.0, t_end=0.1,
                                    overlap_fraction=method))
    sim.coupling.after_predict(1e-4)
    st = sim.ps.state_numpy()
    fluid = st["type"] == 0
    want = overlap_fraction_np(st["pos"][fluid, 0], st["pos"][fluid, 1], 0.0203, 0.0151, 0.5 * D, l0, method)
    got = sim.coupling.phi_total.to_numpy()[fluid]
    assert np.abs(got - want).max() < 1e-9
    assert want.sum() > 0


# ---------------------------------------------------------------------------------------------
# Validation of the case section
# ---------------------------------------------------------------------------------------------
BASE = {"domain": {"tank": {"width": 0.06, "height": 0.06}, "particle_spacing": 0.002},
        "fluid": {"blocks": [{"x": [0, 0.06], "y": [0, 0.04]}]},
        "solids": {"cylinders": [{"center": [0.03, 0.02], "diameter": 0.01}]}, "time": {"end": 0.1}}


def _case(**changes):
    import copy
    d = copy.deepcopy(BASE)
    for k, val in changes.items():
        if val is None:
            d.pop(k, None)
        else:
            d[k] = val
    return d


def test_coupling_default_model_and_choices():
    assert case_from_dict(_case()).coupling is None   # the Simulation picks the default (and logs it)
    for m in MODELS:
        assert case_from_dict(_case(coupling={"model": m})).coupling.model == m
    with pytest.raises(ConfigError, match=r"coupling.model: 'overlap' is not one of .*did you mean"):
        case_from_dict(_case(coupling={"model": "overlap"}))
    with pytest.raises(ConfigError, match=r"coupling.overlap_fractoin: unknown key"):
        case_from_dict(_case(coupling={"overlap_fractoin": "exact"}))


@pytest.mark.parametrize("drop", ["fluid", "solids"])
def test_coupling_without_both_phases_is_refused(drop):
    with pytest.raises(ConfigError, match=rf"coupling: .*has no '{drop}' section"):
        case_from_dict(_case(coupling={"model": "two_fluid"}, **{drop: None}))


def test_resolution_below_minimum_is_refused():
    """D / l0 < MIN_RESOLUTION (4): the validator names the cylinder, the ratio and the spacing to use."""
    d = _case(domain={"tank": {"width": 0.06, "height": 0.06}, "particle_spacing": 0.003})
    with pytest.raises(ConfigError) as exc:
        case_from_dict(d)
    msg = str(exc.value)
    assert "solids.cylinders[0]" in msg and "3.33 particle spacings" in msg and "D / l0 >= 4" in msg
    assert "domain.particle_spacing <= 0.0025" in msg


def test_default_model_is_logged_once(caplog):
    from taichi_mps.simulation import Simulation
    init_taichi("cpu", "f64", 2)
    with caplog.at_level("INFO", logger="taichi_mps"):
        sim = Simulation(case_from_dict(_case()))
    assert sim.coupling_model == "overlap_mixed"
    assert sum("default model overlap_mixed" in r.getMessage() for r in caplog.records) == 1


# ---------------------------------------------------------------------------------------------
# Physics, every model
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("model", MODEL_PARAMS)
def test_resolution_range_runs_without_nan(model):
    """From D/l0 = 4 (the smallest accepted) to 20, a heavy disk settling in water runs 30 steps with finite
    positions, velocities and pressures."""
    from taichi_mps.simulation import Simulation
    for ratio in (MIN_RESOLUTION, 9.0, 20.0):
        D = 0.01
        sim = Simulation(v.coupled_case(model, width=0.03, height=0.04, water=0.03, l0=D / ratio,
                                        cylinders=[(0.015, 0.015, D)], density=2700.0, t_end=1.0))
        for _ in range(30):
            sim.step()
        st = sim.ps.state_numpy()
        for key in ("pos", "vel", "pressure"):
            assert np.isfinite(st[key]).all(), f"D/l0 = {ratio}: {key} not finite"
        assert np.isfinite(sim.dem.pos.to_numpy()).all() and np.isfinite(sim.dem.vel.to_numpy()).all()


@pytest.mark.slow
@pytest.mark.parametrize("model", MODEL_PARAMS)
def test_momentum_exchange_no_gravity(model):
    """No gravity, a free blob of still liquid clear of the walls, an aluminium disk moving at U0 inside:
    no external force, so the momentum of liquid plus solid stays M U0.
    * two_fluid with the defaults, the CMPS gradient (without gravity it runs without its smoothed background,
      whose grad P is a body force): exactly (antisymmetric pair forces, symmetric viscous pairs, pairwise
      collisions, a rigid connection that keeps the group's momentum): 1e-9 (round-off over 60 steps).
    * two_fluid with the standard gradient (not antisymmetric): the pair forces differ by the gradient's
      truncation error; measured 0.63 %, tested below 1 %.
    * overlap models: the liquid gets f_int (eq. 14/22) and the disk the integral of the liquid's force
      (eq. 12/20); they are not equal and opposite: the difference is the momentum change of the liquid
      inside the disk, at most rho_l V |U_end - U0|. Tolerance: that bound (about 0.1 M U0 here).
    Physics check for all: the disk slows to M / (M + M_a) U0 = 0.73 U0 (potential flow, C_a = 1) within 5 %."""
    r = v.momentum_exchange(model)
    if model == "two_fluid":
        assert r["error"] < 1e-9, r
        standard = v.momentum_exchange(model, mps={"gradient": "standard"})
        assert standard["error"] < 0.01, standard
    else:
        bound = (1.0 / 2.7) * abs(1.0 - r["body_u"])
        assert r["error"] < bound, r
    assert abs(r["body_u"] - 2.7 / 3.7) < 0.05 * 2.7 / 3.7, r


@pytest.mark.slow
@pytest.mark.parametrize("model", MODEL_PARAMS)
def test_contact_through_liquid(model):
    """Two aluminium disks 0.05 D apart approaching at +-0.3 m/s in water (no gravity, k_n = 1e6 N/m):
    they touch, the DEM contact separates them (positive separation speed, gap grown), and the overlap
    stays below 1 % of D (the linear spring's own estimate: v sqrt(m_eff / k_n) = 0.6 % D without water)."""
    r = v.contact_in_water(model)
    assert 0.0 < r["peak_overlap"] < 0.01, r
    assert r["separation_speed"] > 0.0 and r["gap"] > 0.05, r


@pytest.mark.slow
def test_coupled_restart_is_bit_for_bit(tmp_path):
    """A two_fluid run of the Zhang case from -0.02 s (damped settling) to 0.04 s, and the same run stopped at 0.02 s and continued with
    --restart: every state array of the final checkpoints is identical (fixed-order body sums, no float
    atomics; the solid particles' rigid offsets and masses are rebuilt from the case)."""
    from helpers import CASES_DIR, cli
    from taichi_mps.io.output import load_checkpoint
    case = CASES_DIR / "dam_break_cylinders.yaml"
    common = ["--set", "domain.particle_spacing=0.0025", "--set", "coupling.model=two_fluid", "--set", "time.start=-0.02",
              "--set",
              "output.interval=0.02", "--set", "output.frames.enabled=false", "--no-progress"]
    a, b = tmp_path / "A", tmp_path / "B"
    assert cli("run", case, "-o", a, "--set", "time.end=0.04", *common, cwd=tmp_path).returncode == 0
    assert cli("run", case, "-o", b, "--set", "time.end=0.02", *common, cwd=tmp_path).returncode == 0
    first = sorted((b / "checkpoints").glob("*.npz"))[-1]
    proc = cli("run", case, "-o", b, "--restart", first, "--set", "time.end=0.04", *common, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    sa, _ = load_checkpoint(sorted((a / "checkpoints").glob("*.npz"))[-1])
    sb, _ = load_checkpoint(sorted((b / "checkpoints").glob("*.npz"))[-1])
    assert sa.keys() == sb.keys() and "fluid/pos" in sa and "dem/x" in sa
    for key in sa:
        assert np.array_equal(sa[key], sb[key]), key
