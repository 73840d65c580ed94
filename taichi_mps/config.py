"""Case file: one typed, strict config tree, validated once at load.

Every quantity is SI (m, s, kg, Pa). Lengths given "in units of l0" say so.
Unknown keys are rejected with the closest valid key suggested; all errors are
collected and reported together, each naming its key path (``mps.pressure_solver.method``).
"""
from __future__ import annotations

import dataclasses
import datetime
import difflib
import hashlib
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

from .coupling import DEFAULT_MODEL, MODELS


class ConfigError(Exception):
    """Invalid case: ``errors`` holds one ``key.path: problem`` line per error."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        shown = self.errors[:MAX_REPORTED]
        more = len(self.errors) - len(shown)
        tail = [f"  ... and {more} more problem{'s' if more > 1 else ''}"] if more > 0 else []
        super().__init__("invalid case:\n" + "\n".join([f"  - {e}" for e in shown] + tail))


REORDER_EVERY = 0        # mps.reorder_every default: never (docs/performance.md, "Particle order": tools/bench_order.py)
MAX_REPORTED = 50        # problems printed (all are kept in ConfigError.errors)
MAX_UNKNOWN_KEYS = 10    # unknown keys reported per mapping


def _num(default=dataclasses.MISSING, *, gt=None, ge=None, lt=None, le=None, doc=""):
    md = {"gt": gt, "ge": ge, "lt": lt, "le": le, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: json.loads(json.dumps(d)), metadata=md)
    return field(default=default, metadata=md)


def _sub(cls):
    return field(default_factory=cls, metadata={})


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BackendConfig:
    arch: Literal["cpu", "cuda", "vulkan"] = "cpu"
    precision: Literal["f32", "f64"] = "f64"
    threads: Optional[int] = _num(None, ge=1, doc="CPU threads; null = all cores")


@dataclass(frozen=True)
class TankConfig:
    width: float = _num(gt=0.0, doc="inner width [m]")
    height: float = _num(gt=0.0, doc="inner height of the side walls [m]")


@dataclass(frozen=True)
class DomainConfig:
    tank: TankConfig
    particle_spacing: float = _num(gt=0.0, doc="l0 [m]")
    wall_layers: int = _num(2, ge=1, doc="wall particle layers (join the PPE)")
    dummy_layers: int = _num(2, ge=0, doc="dummy particle layers (number density only)")
    periodic: bool = False   # x wraps at the tank width: no side walls (a liquid alone or solids alone, for now)


@dataclass(frozen=True)
class BlockConfig:
    x: tuple[float, float]
    y: tuple[float, float]


@dataclass(frozen=True)
class TurbulenceConfig:
    model: Literal["none", "mixing_length"] = "none"   # mixing_length: nu_t = l_m^2 |dU/dy| of the channel's mean
    #                                 flow, l_m = kappa times the height above the floor of open liquid (damped by the
    #                                 grains' solid fraction: Li & Sawamoto 1995; taichi_mps/fluid/turbulence.py)
    karman: float = _num(0.41, gt=0.0, le=1.0, doc="von Karman constant kappa of the mixing length")
    max_solid_fraction: float = _num(0.82, gt=0.0, le=1.0, doc="phi_max: the solid fraction of a dense bed, where "
                                     "the mixing length stops growing (random packing of disks: 0.82)")


@dataclass(frozen=True)
class FluidConfig:
    blocks: list[BlockConfig]
    density: float = _num(1000.0, gt=0.0, doc="rho_l [kg/m^3]")
    kinematic_viscosity: float = _num(1.0e-6, ge=0.0, doc="nu [m^2/s]")
    turbulence: TurbulenceConfig = _sub(TurbulenceConfig)   # a closure for the unresolved turbulence (channel flows)


@dataclass(frozen=True)
class PressureSolverConfig:
    method: Literal["pcg", "direct", "amg", "auto"] = "auto"   # auto: pcg (deflated from 30k particles on the CPU; it beats amg up to 300k)
    tolerance: float = _num(1.0e-8, gt=0.0, lt=1.0, doc="relative residual |b-Ax|/|b|")
    max_iterations: int = _num(2000, ge=1)
    warm_start: bool = True
    preconditioner: Literal["mic", "jacobi"] = "mic"   # mic: MIC(0) on the CPU path, multicolour SSOR on the GPU path
    mic_tau: float = _num(0.995, ge=0.0, le=1.0, doc="MIC(0) modification: share of the dropped fill moved "
                          "onto the diagonal (0: IC(0))")
    amg_rebuild_every: int = _num(5, ge=1, doc="amg: steps between rebuilds of the multigrid hierarchy")
    deflation_block: Union[Literal["auto"], int] = "auto"   # pcg with mic on the CPU: subdomain deflation on
    #   blocks of this many l0 cells a side; 0: off; auto: 6 from 30k particles (DEFLATION_MIN_PARTICLES), else 0
    workers: Union[Literal["auto"], int] = "auto"   # pcg with mic on the CPU: 2 = two domains and a separator,
    #   solved on two cores (one when another process holds them: the same bits); 1 = one domain on one core;
    #   auto: 2 from 3000 particles (TWO_DOMAIN_MIN_PARTICLES) when backend.threads is not 1, else 1


@dataclass(frozen=True)
class CollisionConfig:
    enabled: bool = True
    distance: float = _num(0.8, gt=0.0, lt=1.0, doc="in units of l0")
    restitution: float = _num(0.2, ge=0.0, le=1.0)


@dataclass(frozen=True)
class ShiftingConfig:
    enabled: bool = False
    coefficient: float = _num(0.03, gt=0.0, le=0.5, doc="A of the shift dr = -A l0^2 grad C (units of l0^2)")
    max_shift: float = _num(0.1, gt=0.0, le=0.5, doc="cap on |dr| per step, in units of l0")


@dataclass(frozen=True)
class StabilizationConfig:
    enabled: Union[Literal["auto"], bool] = "auto"   # auto: on in a liquid without bodies deeper than 90 l0 (the
    #                                 CMPS pair sum with the background there; taichi_mps/case/resolve.py), else off
    distance: float = _num(0.95, gt=0.0, le=1.0, doc="pairs closer than this (units of l0) are pushed apart")
    strength: float = _num(1.0, gt=0.0, le=2.0, doc="share of the pair's shortfall restored per step")


@dataclass(frozen=True)
class MPSConfig:
    scheme: Literal["cmps-hs", "standard"] = "cmps-hs"
    gradient: Literal["auto", "cmps", "standard", "consistent"] = "auto"   # auto: cmps for cmps-hs, standard
    #                                 otherwise; consistent: C_i sum (p_j - p_i) r w / r^2 (GC, not antisymmetric)
    source: Literal["auto", "hs", "standard"] = "auto"       # auto: hs for cmps-hs, standard otherwise
    radius_gradient: float = _num(2.1, gt=1.0, lt=5.0, doc="re for n and gradient, in units of l0")
    radius_laplacian: float = _num(3.1, gt=1.0, lt=5.0, doc="re for the Laplacian, in units of l0")
    surface_threshold: float = _num(0.97, gt=0.0, lt=1.0, doc="beta: free surface where n* < beta n0")
    relaxation: float = _num(0.2, gt=0.0, le=1.0, doc="gamma of the standard source term")
    density_correction: float = _num(0.01, ge=0.0, le=1.0,
                                     doc="cmps-hs: weight of the (n*-n0)/n0 term added to the HS source")
    wall_source: bool = False
    # Pressure-operator cures; each off by default and compiled only when on (docs/methods.md, "Pressure operators").
    hs_kappa: bool = False          # hs source: divide the HS rate by its lattice factor kappa (1.417 at re = 2.1)
    source_correction: Literal["fixed", "ecs"] = "fixed"   # hs source: fixed density_correction term or the
    #                                 error-compensating source (ECS, Khayyer & Gotoh 2011)
    gradient_correction: bool = False   # corrective matrix on the gradient (GC, Khayyer & Gotoh 2011)
    wall_pressure: Literal["ppe", "extrapolate"] = "ppe"   # extrapolate: wall rows take p from the fluid with
    #                                 dp/dn = rho g.n (Adami, Hu & Adams 2012, MPS form), a Dirichlet value in the PPE
    gradient_background: Literal["auto", "none", "smoothed"] = "auto"   # auto: smoothed with the CMPS pair sum under
    #                                 gravity in a coupled scene or a liquid deeper than 90 l0 (DEEP_COLUMN), none
    #                                 otherwise (taichi_mps/case/resolve.py); smoothed: the CMPS pair sum of
    #                                 p - P, P a Shepard smoothing of p over 3.1 l0, plus grad P exactly
    #                                 (docs/stabilisers.md, docs/coupling.md)
    surface_detection: Literal["auto", "density", "count", "asymmetry"] = "auto"   # n* < beta n0 alone, or also a
    #                                 neighbour-count (Lee et al. 2011) or asymmetry (Khayyer, Gotoh & Shao 2009)
    #                                 test; auto: asymmetry for cmps-hs, density for standard (docs/methods.md)
    pressure_solver: PressureSolverConfig = _sub(PressureSolverConfig)
    collision: CollisionConfig = _sub(CollisionConfig)
    shifting: ShiftingConfig = _sub(ShiftingConfig)
    stabilization: StabilizationConfig = _sub(StabilizationConfig)   # dynamic stabilization (DS; docs/stabilisers.md)
    reorder_every: int = _num(REORDER_EVERY, ge=0, doc="sort the liquid particles into search-cell order every N "
                              "steps (neighbours near in memory); 0: never")


@dataclass(frozen=True)
class TimeConfig:
    end: float = _num(gt=0.0, doc="end time [s]")
    start: float = _num(0.0, le=0.0, doc="start time [s]; negative: the scene settles under gravity with the gates "
                        "closed for -start seconds before the release at t = 0")
    courant: float = _num(0.2, gt=0.0, le=1.0)
    dt_max: float = _num(1.0e-3, gt=0.0, doc="[s]")
    dt_min: float = _num(1.0e-8, gt=0.0, doc="abort when the step falls below this [s]")
    reference_speed: Optional[float] = _num(None, gt=0.0, doc="speed floor of the Courant condition [m/s]; "
                                            "null: sqrt(2 g H), H the top of the fluid")


@dataclass(frozen=True)
class FramesConfig:
    enabled: bool = True
    size: tuple[int, int] = (960, 640)
    color_by: Literal["pressure", "velocity", "number_density", "type"] = "pressure"
    view: Optional[tuple[float, float, float, float]] = _num(
        None, doc="[x0, x1, y0, y1] world region shown [m]; null: the whole scene (tank, particles, cylinders)")
    # auto: speed without liquid or with more than 100 cylinders (taichi_mps/io/render.py, AUTO_SPEED_CYLINDERS),
    # else none (one orange colour)
    color_cylinders_by: Literal["auto", "speed", "size", "none"] = "auto"
    cylinder_vrange: Optional[tuple[float, float]] = _num(
        None, doc="[lo, hi] colour range of the cylinders ([m/s] for speed, [m] for size); null: per frame, 0 to the "
        "99th percentile of the speeds, or the smallest to the largest diameter")


@dataclass(frozen=True)
class OutputConfig:
    dir: str = "out/case"
    interval: float = _num(0.01, gt=0.0, doc="output every this much simulated time [s]")
    vtu: bool = True
    frames: FramesConfig = _sub(FramesConfig)
    checkpoint_every: int = _num(10, ge=0, doc="checkpoint every N outputs (0: only at the end/Ctrl-C)")
    progress: bool = True
    probe_interval: Optional[float] = _num(None, gt=0.0, doc="probes.csv: a row every this much simulated "
                                           "time [s] (the first step at or after each multiple); null: every step")


@dataclass(frozen=True)
class StackConfig:
    origin: tuple[float, float]
    diameter: float = _num(gt=0.0)
    rows: list[int] = _num([1])
    staggered: bool = True
    spacing: Optional[float] = _num(None, gt=0.0, doc="centre distance in a row; default = diameter")


@dataclass(frozen=True)
class BedConfig:
    """A loose random bed of ``count`` grains placed in the rectangle ``x`` x ``y`` [m] without overlap, to be poured
    and settled by a DEM run (taichi_mps.geometry.bed_disks). Diameters [m]: uniform by number in
    ``diameter_range``, or ``sizes`` with their number ``fractions`` (equal when not given); ``seed`` fixes the
    draw."""
    x: tuple[float, float]
    y: tuple[float, float]
    count: int = _num(gt=0)
    diameter_range: Optional[tuple[float, float]] = None
    sizes: Optional[list[float]] = None
    fractions: Optional[list[float]] = None
    seed: int = _num(0, ge=0)


@dataclass(frozen=True)
class CylinderConfig:
    center: Optional[tuple[float, float]] = None
    diameter: Optional[float] = _num(None, gt=0.0)
    stack: Optional[StackConfig] = None
    bed: Optional[BedConfig] = None
    file: Optional[str] = None   # a CSV of x, y, diameter [m] (a run's cylinders.csv: its last time)
    fixed: bool = False          # the entry's cylinders do not move (an obstacle, a rough fixed layer)
    fixed_below: Optional[float] = _num(None, ge=0.0, doc="cylinders centred below this height [m] do not move")


@dataclass(frozen=True)
class ContactConfig:
    normal_stiffness: float = _num(1.0e5, gt=0.0, doc="k_n [N/m per unit length of cylinder]")
    tangential_stiffness: Optional[float] = _num(None, gt=0.0, doc="k_t; default 2/7 k_n")
    restitution: float = _num(0.5, gt=0.0, le=1.0)
    wall_restitution: float = _num(0.5, gt=0.0, le=1.0)
    friction: float = _num(0.3, ge=0.0)
    wall_friction: float = _num(0.3, ge=0.0)
    rolling_friction: float = _num(0.0, ge=0.0, lt=1.0,
                                   doc="mu_r: rolling-resistance moment up to mu_r R* F_n, walls too (0: none)")


@dataclass(frozen=True)
class SolidsConfig:
    cylinders: list[CylinderConfig]
    density: float = _num(2700.0, gt=0.0, doc="rho_s [kg/m^3]")
    contact: ContactConfig = _sub(ContactConfig)
    substeps: Union[Literal["auto"], int] = "auto"
    collision_resolution: float = _num(40.0, ge=10.0, doc="auto substeps: dt_dem = t_coll / this")


@dataclass(frozen=True)
class GateOpenConfig:
    start: float = _num(0.0, ge=0.0, doc="[s]")
    speed: Optional[float] = _num(None, gt=0.0, doc="lift speed [m/s]; null removes the gate at start")


@dataclass(frozen=True)
class GateConfig:
    x: float = _num(doc="x of the gate's face on the -x side [m]")
    height: float = _num(gt=0.0, doc="[m]")
    open: GateOpenConfig = _sub(GateOpenConfig)


@dataclass(frozen=True)
class ProbeConfig:
    """A sensor sampled into probes.csv (taichi_mps.fluid.probes): ``pressure`` [Pa] and ``velocity``
    [m/s] (columns NAME_u, NAME_v) at ``position`` [x, y] [m]; ``elevation``: free-surface height [m] of
    a wave gauge at ``x`` [m]."""
    name: str
    kind: Literal["pressure", "elevation", "velocity"]
    position: Optional[tuple[float, float]] = _num(None, doc="[x, y] [m] (pressure, velocity)")
    x: Optional[float] = _num(None, doc="gauge abscissa [m] (elevation)")


PROBE_KEYS = {"pressure": "position", "velocity": "position", "elevation": "x"}   # the key each kind needs
PROBE_NAME_RE = r"[A-Za-z_][A-Za-z0-9_]{0,63}"   # a CSV column (and Python/pandas identifier) name


def probe_columns(probes) -> list[str]:
    """The probes.csv columns after ``t``: NAME, or NAME_u and NAME_v for a velocity probe."""
    cols = []
    for p in probes:
        cols += [f"{p.name}_u", f"{p.name}_v"] if p.kind == "velocity" else [p.name]
    return cols


@dataclass(frozen=True)
class CouplingConfig:
    model: Literal[MODELS] = DEFAULT_MODEL   # two_fluid | overlap_single | overlap_mixed (coupling/__init__.py)
    overlap_fraction: Literal["exact", "ramp"] = "exact"   # overlap models: circle-cell area or distance ramp


@dataclass(frozen=True)
class CaseConfig:
    domain: DomainConfig
    time: TimeConfig
    name: str = "case"
    backend: BackendConfig = _sub(BackendConfig)
    fluid: Optional[FluidConfig] = None
    mps: MPSConfig = _sub(MPSConfig)
    solids: Optional[SolidsConfig] = None
    coupling: Optional[CouplingConfig] = None
    gates: list[GateConfig] = _num([])
    gravity: tuple[float, float] = (0.0, -9.81)
    probes: list[ProbeConfig] = _num([])
    output: OutputConfig = _sub(OutputConfig)

    @property
    def dim(self) -> int:
        return len(self.gravity)

    def to_dict(self) -> dict:
        return _to_plain(self)

    def physics_dict(self) -> dict:
        """The config a restart must keep: all but output settings, the name and time.end."""
        d = self.to_dict()
        d.pop("output", None)
        d.pop("name", None)
        d["time"].pop("end", None)
        if not d.get("probes"):
            d.pop("probes", None)   # no probes: the digest of a case is what it was before probes existed
        return d

    def digest(self) -> str:
        """Hash of the physics-relevant config (output settings excluded), for checkpoints."""
        return hashlib.sha256(json.dumps(self.physics_dict(), sort_keys=True).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# Generic strict builder
# ---------------------------------------------------------------------------------------------
def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if origin in (list, tuple):
        return "a list"
    return str(tp)


def _build(tp, value, path: str, errors: list[str]):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    where = path or "<case>"
    if origin is Union:
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _build(options[0], value, path, errors)
        for opt in options:
            trial: list[str] = []
            out = _build(opt, value, path, trial)
            if not trial:
                return out
        errors.append(f"{where}: expected {' or '.join(_type_name(o) for o in options)}, got {value!r}")
        return None
    if origin is Literal:
        if value in args:
            return value
        close = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        errors.append(f"{where}: {value!r} is not {_type_name(tp)}{hint}")
        return None
    if dataclasses.is_dataclass(tp):
        return _build_dataclass(tp, value, path, errors)
    if origin is list:
        if not isinstance(value, list):
            errors.append(f"{where}: expected a list, got {value!r}")
            return None
        return [_build(args[0], v, f"{path}[{i}]", errors) for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            errors.append(f"{where}: expected a list of {len(args)} values, got {value!r}")
            return None
        return tuple(_build(a, v, f"{path}[{i}]", errors) for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if math.isfinite(value):
                return float(value)
            errors.append(f"{where}: must be finite, got {value!r}")
            return None
        if isinstance(value, str):  # YAML 1.1 reads "1e-6" (no dot) as a string
            try:
                v = float(value)
                if math.isfinite(v):
                    return v
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
    errors.append(f"{where}: expected {_type_name(tp)}, got {value!r}")
    return None


def _check_bounds(f: dataclasses.Field, value, path: str, errors: list[str]):
    if value is None or not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    md = f.metadata
    for key, ok, word in (("gt", lambda v, b: v > b, ">"), ("ge", lambda v, b: v >= b, ">="),
                          ("lt", lambda v, b: v < b, "<"), ("le", lambda v, b: v <= b, "<=")):
        bound = md.get(key)
        if bound is not None and not ok(value, bound):
            errors.append(f"{path}: must be {word} {bound}, got {value!r}")


def _build_dataclass(cls, value, path: str, errors: list[str]):
    where = path or "<case>"
    if not isinstance(value, dict):
        errors.append(f"{where}: expected a mapping, got {value!r}")
        return None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [key for key in value if key not in fields]
    for key in unknown[:MAX_UNKNOWN_KEYS]:
        close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
        hint = f" (did you mean {close[0]!r}?)" if close else f" (valid keys: {', '.join(fields)})"
        errors.append(f"{path + '.' if path else ''}{key}: unknown key{hint}")
    if len(unknown) > MAX_UNKNOWN_KEYS:
        errors.append(f"{where}: {len(unknown) - MAX_UNKNOWN_KEYS:,} more unknown keys (not listed)")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name in value:
            kwargs[name] = _build(hints[name], value[name], sub, errors)
            _check_bounds(f, kwargs[name], sub, errors)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            errors.append(f"{sub}: required key is missing")
            kwargs[name] = None
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - guarded by the checks above
        errors.append(f"{where}: {exc}")
        return None


# ---------------------------------------------------------------------------------------------
# Cross-field checks (geometry that cannot be valid)
# ---------------------------------------------------------------------------------------------
def _check_bed(b: BedConfig, key: str, W: float, H: float, errors: list[str]) -> bool:
    """A bed's region inside the tank, one way of giving its diameters, and grains that fit (their area at most
    BED_FILL_LIMIT of the region's, so that the random placement finishes)."""
    from .case.limits import MAX_CYLINDERS
    from .geometry import BED_FILL_LIMIT
    n0 = len(errors)
    for name, (lo, hi), top in (("x", b.x, W), ("y", b.y, H)):
        if not (0.0 - 1e-9 <= lo < hi <= top + 1e-9):
            errors.append(f"{key}.{name}: [{lo:g}, {hi:g}] must be an interval inside the tank [0, {top:g}] m")
    if b.count > MAX_CYLINDERS:
        errors.append(f"{key}.count: {b.count:,} grains (limit {MAX_CYLINDERS:,})")
    if (b.diameter_range is None) == (b.sizes is None):
        errors.append(f"{key}: give either diameter_range [d_min, d_max] or sizes (with fractions), one of them")
    elif b.diameter_range is not None:
        lo, hi = b.diameter_range
        if not (0.0 < lo <= hi):
            errors.append(f"{key}.diameter_range: [{lo:g}, {hi:g}] must satisfy 0 < d_min <= d_max")
        if b.fractions is not None:
            errors.append(f"{key}.fractions: only with sizes")
    else:
        if not b.sizes or any(not (d > 0.0) for d in b.sizes):
            errors.append(f"{key}.sizes: a list of positive diameters [m], got {b.sizes}")
        elif b.fractions is not None and (len(b.fractions) != len(b.sizes) or any(not (f >= 0.0) for f in b.fractions)
                                          or not sum(b.fractions) > 0.0):
            errors.append(f"{key}.fractions: one non-negative number per size ({len(b.sizes)}), not all zero, "
                          f"got {b.fractions}")
    if len(errors) > n0:
        return False
    d_max = b.diameter_range[1] if b.diameter_range is not None else max(b.sizes)
    if d_max > min(b.x[1] - b.x[0], b.y[1] - b.y[0]):
        errors.append(f"{key}: the largest grain ({d_max:g} m) does not fit in the region")
        return False
    if b.diameter_range is not None:
        lo, hi = b.diameter_range
        mean_area = math.pi / 12.0 * (lo * lo + lo * hi + hi * hi)   # E[pi d^2 / 4], d uniform in [lo, hi]
    else:
        f = [1.0] * len(b.sizes) if b.fractions is None else b.fractions
        mean_area = sum(fi * math.pi * d * d / 4.0 for fi, d in zip(f, b.sizes)) / sum(f)
    share = b.count * mean_area / ((b.x[1] - b.x[0]) * (b.y[1] - b.y[0]))
    if share > BED_FILL_LIMIT:
        errors.append(f"{key}: {b.count:,} grains would cover {100 * share:.0f} % of the region, above "
                      f"{100 * BED_FILL_LIMIT:.0f} % (a loose random placement to be poured); make the region taller")
        return False
    return True


def _check_periodic_liquid(case: CaseConfig, errors: list[str]):
    """A liquid in a periodic domain: a width that the lattice tiles, that holds 4 neighbour cells and the cells
    around its largest body, and a pressure solve of one domain without deflation (both order cells along x)."""
    from .case.limits import periodic_cells
    d, m = case.domain, case.mps
    l0, W = d.particle_spacing, d.tank.width
    nx = periodic_cells(W, m.radius_laplacian * l0)
    if case.solids is not None:   # a body's force sums the search cells around it: fewer than the row's
        from .geometry import expand_cylinders
        try:
            disks, _ = expand_cylinders(case.solids)
        except ValueError:
            disks = []
        if len(disks) and nx >= 4:
            r = max(float(x) for x in disks[:, 2])
            spanned = int(math.floor(2.0 * (r + l0) / (W / nx))) + 2   # cells of x +- (r + l0), at most
            if spanned > nx:
                errors.append(f"domain.periodic: the largest body (radius {r:g} m) spans {spanned} of the "
                              f"{nx} neighbour cells across the tank; widen the tank")
    if abs(W / l0 - round(W / l0)) > 1e-6:
        errors.append(f"domain.periodic: the tank width {W:g} m must be a whole number of particle spacings "
                      f"({W / l0:.4g} l0), so that the lattice joins itself across the boundary")
    if nx < 4:
        errors.append(f"domain.periodic: the tank width {W:g} m must hold 4 neighbour cells of mps.radius_laplacian "
                      f"x l0 = {m.radius_laplacian * l0:.4g} m (at least {4 * m.radius_laplacian * l0:.4g} m)")
    ps = m.pressure_solver
    if ps.workers not in ("auto", 1):
        errors.append(f"mps.pressure_solver.workers: {ps.workers} domains are not possible in a periodic domain "
                      "(the wrap joins them); use 'auto' or 1")
    if ps.deflation_block not in ("auto", 0):
        errors.append("mps.pressure_solver.deflation_block: deflation is not possible in a periodic domain; use 'auto' "
                      "or 0")


def _check_case(case: CaseConfig, errors: list[str]):
    from .geometry import expand_cylinders, cylinder_overlaps

    from .case.limits import check_magnitudes
    if check_magnitudes(case, errors):
        return   # the checks below would compute with the absurd value
    d = case.domain
    l0 = d.particle_spacing
    W, H = d.tank.width, d.tank.height
    if case.dim != 2:
        errors.append(f"gravity: only 2D cases are supported for now (got {case.dim} components)")
    if l0 > 0.25 * min(W, H):
        errors.append(f"domain.particle_spacing: {l0} is too coarse for a {W} x {H} tank (need >= 4 particles across)")
    view = case.output.frames.view
    if view is not None:
        x0, x1, y0, y1 = view
        if not x1 > x0:
            errors.append(f"output.frames.view: x1 = {x1} must be > x0 = {x0} (view is [x0, x1, y0, y1] in m)")
        if not y1 > y0:
            errors.append(f"output.frames.view: y1 = {y1} must be > y0 = {y0} (view is [x0, x1, y0, y1] in m)")
    crange = case.output.frames.cylinder_vrange
    if crange is not None and not crange[1] > crange[0]:
        errors.append(f"output.frames.cylinder_vrange: hi = {crange[1]} must be > lo = {crange[0]} "
                      "(the range is [lo, hi], in m/s for speed and m for size)")
    if case.fluid is None and case.solids is None:
        errors.append("<case>: nothing to simulate: give a 'fluid' section, a 'solids' section, or both")
    if d.periodic and case.fluid is not None:
        _check_periodic_liquid(case, errors)
    if case.fluid is not None and case.fluid.turbulence.model != "none" and not d.periodic:
        errors.append(f"fluid.turbulence.model: {case.fluid.turbulence.model} is a closure of a channel's mean flow "
                      "(averaged along x) and needs domain.periodic: true")
    m = case.mps
    if m.pressure_solver.method == "amg":
        import importlib.util
        amg_available = lambda: all(importlib.util.find_spec(mod) for mod in ("pyamg", "scipy"))  # noqa: E731
        if case.backend.arch != "cpu":
            errors.append(f"mps.pressure_solver.method: 'amg' runs on the CPU backend only (backend.arch is "
                          f"{case.backend.arch}); use 'pcg'")
        elif not amg_available():
            errors.append("mps.pressure_solver.method: 'amg' needs pyamg and scipy, which are not installed "
                          "(pip install -e '.[amg]'), or use 'pcg'")
    wk = m.pressure_solver.workers
    if isinstance(wk, int) or wk != "auto":
        if wk not in (1, 2) or isinstance(wk, bool):
            errors.append(f"mps.pressure_solver.workers: must be 'auto', 1 or 2, got {wk!r}")
        elif wk == 2 and m.pressure_solver.method in ("amg", "direct"):
            errors.append(f"mps.pressure_solver.workers: 2 splits the PCG solver's MIC(0) sweeps; method is "
                          f"'{m.pressure_solver.method}' (use method pcg or auto, or workers 1)")
        elif wk == 2 and m.pressure_solver.preconditioner != "mic":
            errors.append("mps.pressure_solver.workers: 2 needs preconditioner mic, not jacobi; use workers 1")
        elif wk == 2 and case.backend.arch != "cpu":
            errors.append(f"mps.pressure_solver.workers: 2 is for the CPU backend (backend.arch is "
                          f"{case.backend.arch}: the GPU path solves in parallel on its own); use auto or 1")
    db = m.pressure_solver.deflation_block
    if isinstance(db, int):
        if db != 0 and not 2 <= db <= 64:
            errors.append(f"mps.pressure_solver.deflation_block: must be 'auto', 0 (off) or an integer from 2 to 64 "
                          f"(l0 cells per block side), got {db}")
        elif db != 0 and m.pressure_solver.method in ("amg", "direct"):
            errors.append(f"mps.pressure_solver.deflation_block: deflates the PCG solver; method is "
                          f"'{m.pressure_solver.method}' (use method pcg or auto, or deflation_block 0)")
        elif db != 0 and m.pressure_solver.preconditioner != "mic":
            errors.append("mps.pressure_solver.deflation_block: needs preconditioner mic (MIC(0) in Eisenstat's "
                          "form), not jacobi; use deflation_block 0 with jacobi")
    if m.gradient_background == "smoothed" and (m.gradient in ("standard", "consistent")
                                            or (m.gradient == "auto" and m.scheme == "standard")):
        errors.append(f"mps.gradient_background: '{m.gradient_background}' shifts the CMPS pair sum only "
                      "(mps.gradient: cmps, or auto with scheme cmps-hs); use 'none' with this gradient")
    if m.radius_laplacian < m.radius_gradient:
        errors.append(f"mps.radius_laplacian: {m.radius_laplacian} must be >= mps.radius_gradient ({m.radius_gradient})")
    t = case.time
    if t.dt_min >= t.dt_max:
        errors.append(f"time.dt_min: {t.dt_min} must be < time.dt_max ({t.dt_max})")
    if case.fluid is not None:
        if not case.fluid.blocks:
            errors.append("fluid.blocks: at least one block is required")
        for i, b in enumerate(case.fluid.blocks):
            for axis, lim in (("x", W), ("y", H)):
                lo, hi = getattr(b, axis)
                key = f"fluid.blocks[{i}].{axis}"
                if hi <= lo:
                    errors.append(f"{key}: empty interval [{lo}, {hi}]")
                elif lo < -1e-12 or hi > lim + 1e-12:
                    errors.append(f"{key}: [{lo}, {hi}] lies outside the tank [0, {lim}]")
                elif round((hi - lo) / l0) < 1:
                    errors.append(f"{key}: [{lo}, {hi}] is thinner than one particle spacing ({l0})")
    for i, g in enumerate(case.gates):
        if not (0.0 < g.x < W):
            errors.append(f"gates[{i}].x: {g.x} lies outside the tank (0, {W})")
        if g.height > H + 1e-12:
            errors.append(f"gates[{i}].height: {g.height} is higher than the tank ({H})")
    ok = True
    if case.solids is not None:
        s = case.solids
        if isinstance(s.substeps, int) and s.substeps < 1:
            errors.append(f"solids.substeps: must be 'auto' or an integer >= 1, got {s.substeps}")
        if not s.cylinders:
            errors.append("solids.cylinders: at least one cylinder is required")
        ok = True
        for i, c in enumerate(s.cylinders):
            key = f"solids.cylinders[{i}]"
            explicit = c.center is not None or c.diameter is not None
            kinds = [k for k, given in (("center+diameter", explicit), ("stack", c.stack is not None),
                                        ("bed", c.bed is not None), ("file", c.file is not None)) if given]
            if len(kinds) > 1:
                errors.append(f"{key}: give one of center+diameter, stack, bed or file, not {' and '.join(kinds)}")
                ok = False
            elif c.bed is not None:
                ok = _check_bed(c.bed, f"{key}.bed", W, H, errors) and ok
            elif c.file is not None:
                from .geometry import read_bed_file
                try:
                    read_bed_file(c.file)
                except ValueError as exc:
                    errors.append(f"{key}.file: {exc}")
                    ok = False
            elif c.stack is not None:
                if not c.stack.rows or any(r < 1 for r in c.stack.rows):
                    errors.append(f"{key}.stack.rows: each row needs at least one cylinder, got {c.stack.rows}")
                    ok = False
                if c.stack.spacing is not None and c.stack.spacing < c.stack.diameter:
                    errors.append(f"{key}.stack.spacing: {c.stack.spacing} < diameter {c.stack.diameter} (overlap)")
                    ok = False
                from .case.limits import MAX_CYLINDERS
                if ok and sum(c.stack.rows) > MAX_CYLINDERS:
                    errors.append(f"{key}.stack.rows: {sum(c.stack.rows):,} cylinders (limit {MAX_CYLINDERS:,})")
                    ok = False
                if ok:   # the stack's box, before its disks are made (a huge stack is refused at once)
                    from .geometry import stack_extent
                    x0, x1, y0, y1 = stack_extent(c.stack.origin, c.stack.diameter, c.stack.rows,
                                                  c.stack.staggered, c.stack.spacing)
                    if x0 < -1e-9 or x1 > W + 1e-9 or y0 < -1e-9 or y1 > H + 1e-9:
                        errors.append(f"{key}.stack: {sum(c.stack.rows):,} cylinders in {len(c.stack.rows):,} rows span "
                                      f"x in [{x0:.4g}, {x1:.4g}], y in [{y0:.4g}, {y1:.4g}] m, outside the tank "
                                      f"[0, {W:g}] x [0, {H:g}] m")
                        ok = False
            elif c.center is None or c.diameter is None:
                errors.append(f"{key}: needs both center and diameter (or a stack, a bed or a file)")
                ok = False
        if ok:
            try:
                disks, owner = expand_cylinders(s)
            except ValueError as exc:   # a bed whose grains find no place
                errors.append(str(exc))
                disks, owner = [], []
            from .geometry import BED_FILE_OVERLAP
            from_file = [c.file is not None for c in s.cylinders]
            for k, (x, y, r) in enumerate(disks):
                key = f"solids.cylinders[{owner[k]}]"
                slack = 1e-9 + (BED_FILE_OVERLAP * 2.0 * r if from_file[owner[k]] else 0.0)   # a settled bed's wall contacts
                ends = (x < 0.0 or x >= W) if d.periodic else (x - r < -slack or x + r > W + slack)   # wraps: the centre
                if ends or y - r < -slack or y + r > H + slack:
                    errors.append(f"{key}: cylinder at ({x:.4g}, {y:.4g}) with radius {r:.4g} lies outside the tank")
                    break
            if d.periodic and len(disks):
                from .case.limits import DEM_CELL_FACTOR
                cell = DEM_CELL_FACTOR * max(float(r) for r in disks[:, 2])
                if W < 3.0 * cell:
                    errors.append(f"domain.periodic: the tank width {W:g} m must be at least 3 x {DEM_CELL_FACTOR} x the "
                                  f"largest radius ({3.0 * cell:.4g} m) in a periodic domain")
            overlaps = cylinder_overlaps(disks)
            if overlaps:   # a settled bed read from a file keeps its contacts' overlaps (its weight on the springs)
                overlaps = [(a, b, depth) for a, b, depth in overlaps
                            if not (from_file[owner[a]] and from_file[owner[b]]
                                    and depth <= BED_FILE_OVERLAP * 2.0 * min(disks[a][2], disks[b][2]))]
            for a, b, depth in overlaps[:5]:
                errors.append(f"solids.cylinders[{owner[a]}]: cylinder {a} overlaps cylinder {b} "
                              f"(from solids.cylinders[{owner[b]}]) by {depth:.3g} m")
            thick = 4.0 * l0   # the gate plate: x to x + 4 l0 (taichi_mps.solids.gates.GATE_THICKNESS_L0)
            for gi, g in enumerate(case.gates):
                for k, (x, y, r) in enumerate(disks):
                    if g.x - r + 1e-9 < x < g.x + thick + r - 1e-9 and y - r < g.height - 1e-9:
                        errors.append(f"gates[{gi}]: the gate plate x in [{g.x}, {g.x + thick:.4g}] cuts "
                                      f"cylinder {k} (solids.cylinders[{owner[k]}])")
                        break
    if case.fluid is not None:
        thick = (d.wall_layers + d.dummy_layers) * l0
        for gi, g in enumerate(case.gates):
            if not (0.0 < g.x < W):
                continue
            for i, b in enumerate(case.fluid.blocks):
                if b.x[0] < g.x + thick - 1e-9 and b.x[1] > g.x + 1e-9 and b.y[0] < g.height - 1e-9:
                    errors.append(f"fluid.blocks[{i}]: overlaps the plate of gates[{gi}] "
                                  f"(x in [{g.x}, {g.x + thick:.4g}], y < {g.height})")
    _check_probes(case, errors)
    if case.coupling is not None and (case.fluid is None or case.solids is None):
        missing = "fluid" if case.fluid is None else "solids"
        errors.append(f"coupling: a solid-liquid interaction model needs both 'fluid' and 'solids'; "
                      f"this case has no '{missing}' section (remove 'coupling' or add '{missing}')")
    if case.fluid is not None and case.solids is not None and ok:
        from .coupling import MIN_RESOLUTION
        disks, owner = expand_cylinders(case.solids)
        for k, (x, y, r) in enumerate(disks):
            if 2 * r / l0 < MIN_RESOLUTION - 1e-9:
                errors.append(f"solids.cylinders[{owner[k]}]: diameter {2 * r:g} m is {2 * r / l0:.3g} particle "
                              f"spacings; the coupling models need D / l0 >= {MIN_RESOLUTION:g} (a smaller disk "
                              f"covers too few particles to carry a force): use domain.particle_spacing <= "
                              f"{2 * r / MIN_RESOLUTION:.4g}")
                break
    from .case.limits import check_limits
    check_limits(case, errors)


def _check_probes(case: CaseConfig, errors: list[str]):
    """Probes: the key its kind needs and no other, inside the tank, unique CSV-safe names."""
    import re

    if case.probes and case.fluid is None:
        errors.append("probes: probes read the liquid; this case has no 'fluid' section")
        return
    W, H = case.domain.tank.width, case.domain.tank.height
    seen: dict[str, str] = {"t": "the time column"}
    for i, p in enumerate(case.probes):
        key = f"probes[{i}]"
        if p is None:
            continue
        need = PROBE_KEYS.get(p.kind)
        if need is None:
            continue   # the kind itself was reported
        a = "an" if p.kind[0] in "aeiou" else "a"
        for k in ("position", "x"):
            if k == need and getattr(p, k) is None:
                errors.append(f"{key}.{k}: required for {a} {p.kind} probe")
            elif k != need and getattr(p, k) is not None:
                errors.append(f"{key}.{k}: not a key of {a} {p.kind} probe (it takes {need})")
        if p.position is not None and need == "position":
            x, y = p.position
            if not (-1e-12 <= x <= W + 1e-12 and -1e-12 <= y <= H + 1e-12):
                errors.append(f"{key}.position: [{x:g}, {y:g}] lies outside the tank [0, {W:g}] x [0, {H:g}] "
                              "(a sensor on a wall face sits on the face: x = 0, x = width or y = 0)")
        if p.x is not None and need == "x" and not (-1e-12 <= p.x <= W + 1e-12):
            errors.append(f"{key}.x: {p.x:g} lies outside the tank [0, {W:g}]")
        if not re.fullmatch(PROBE_NAME_RE, p.name):
            errors.append(f"{key}.name: {p.name!r} is not a valid column name (letters, digits and _, "
                          "starting with a letter or _, at most 64 characters)")
            continue
        for col in probe_columns([p]):
            if col in seen:
                errors.append(f"{key}.name: {p.name!r} gives the column {col!r}, which {seen[col]} has already")
            else:
                seen[col] = f"probes[{i}] ({p.name})"


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------
def parse_override(text: str) -> tuple[list, Any]:
    """``a.b[0].c=value`` -> (['a', 'b', 0, 'c'], yaml-parsed value)."""
    if "=" not in text:
        raise ConfigError([f"--set {text!r}: expected key=value"])
    key, raw = text.split("=", 1)
    parts: list = []
    for token in key.strip().replace("]", "").replace("[", ".").split("."):
        if token == "":
            continue
        digits = token[1:] if token.startswith("-") else token
        parts.append(int(token) if digits.isascii() and digits.isdigit() else token)   # [-1]: the last item
    if not parts:
        raise ConfigError([f"--set {text!r}: empty key"])
    from .case.safeyaml import YamlLimitError, safe_load
    try:
        value = safe_load(raw)
    except YamlLimitError as exc:
        raise ConfigError([f"--set {key}: {e}" for e in exc.errors]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"--set {key}: cannot parse value {raw!r}: {exc}"])
    return parts, value


def apply_override(data: dict, parts: list, value, text: str):
    for i, p in enumerate(parts):
        if isinstance(p, int) and dataclasses.is_dataclass(_schema_type(parts[:i])):
            names = ", ".join(f.name for f in dataclasses.fields(_schema_type(parts[:i])))
            raise ConfigError([f"--set {text}: {_key_path(parts[:i])} is a mapping, not a list: use "
                               f"{_key_path(parts[:i])}.KEY=VALUE (keys: {names})"])
    node = data
    for i, p in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(node, list):
            _check_index(node, p, parts[:i], text)
            node = node[p]
            continue
        if not isinstance(node, dict):
            raise ConfigError([f"--set {text}: {'.'.join(map(str, parts[:i]))} is not a mapping"])
        _check_key(node, p, parts[:i], text)
        if p not in node or node[p] is None:
            default = _schema_default(parts[:i + 1])   # e.g. gravity[1]=... starts from the default gravity
            node[p] = default if isinstance(default, list) else ([] if isinstance(nxt, int) else {})
        node = node[p]
    last = parts[-1]
    if isinstance(node, list):
        _check_index(node, last, parts[:-1], text)
        node[last] = value
    elif isinstance(node, dict):
        _check_key(node, last, parts[:-1], text)
        node[last] = value
    else:
        raise ConfigError([f"--set {text}: cannot set a key inside a {type(node).__name__}"])


def _key_path(parts) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<case>"


def _check_index(node: list, p, parts, text):
    if not isinstance(p, int):
        raise ConfigError([f"--set {text}: {_key_path(parts)} is a list: index it with [N], not .{p}"])
    if not -len(node) <= p < len(node):
        raise ConfigError([f"--set {text}: index {p} out of range ({_key_path(parts)} has {len(node)} items)"])


def _schema_type(parts):
    """The declared type at a key path (None when the path leaves the schema)."""
    tp = CaseConfig
    for p in parts:
        while typing.get_origin(tp) is Union:
            opts = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(opts) != 1:
                return None
            tp = opts[0]
        if dataclasses.is_dataclass(tp) and isinstance(p, str):
            hints = typing.get_type_hints(tp)
            if p not in hints:
                return None
            tp = hints[p]
        elif typing.get_origin(tp) in (list, tuple) and isinstance(p, int):
            args = typing.get_args(tp)
            tp = args[0] if typing.get_origin(tp) is list else (args[p] if p < len(args) else None)
        else:
            return None
    while typing.get_origin(tp) is Union:
        opts = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(opts) != 1:
            return None
        tp = opts[0]
    return tp


def _schema_default(parts):
    """The default value (plain) of the key at ``parts``, or None."""
    parent = _schema_type(parts[:-1])
    if not dataclasses.is_dataclass(parent) or not isinstance(parts[-1], str):
        return None
    for f in dataclasses.fields(parent):
        if f.name == parts[-1]:
            if f.default is not dataclasses.MISSING:
                return _to_plain(f.default) if isinstance(f.default, (list, tuple)) else None
            if f.default_factory is not dataclasses.MISSING:
                v = f.default_factory()
                return _to_plain(v) if isinstance(v, (list, tuple)) else None
    return None


def _check_key(node: dict, p, parts, text):
    if isinstance(p, int):
        keys = ", ".join(map(str, node)) if node else "none given yet"
        raise ConfigError([f"--set {text}: {_key_path(parts)} is a mapping, not a list: use "
                           f"{_key_path(parts)}.KEY=VALUE (keys: {keys})"])


def _plain_copy(obj):
    """Deep copy of parsed YAML as plain dicts, lists and scalars (tuples become lists, keys text).

    YAML 1.1 reads an unquoted ``2024-01-01`` as a date: it is kept as its text, so ``name: 2024-01-01``
    works and a date where a number belongs is reported like any other wrong type.
    """
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else str(_plain_copy(k)): _plain_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain_copy(v) for v in obj]
    if isinstance(obj, (datetime.date, datetime.time)):
        return obj.isoformat()
    return obj


def _files_from(data: dict, base_dir: Path) -> None:
    """Make the relative paths of the case's data files (solids.cylinders[i].file) absolute, from ``base_dir`` (the
    case file's folder), so that a case and its bed file travel together and the resolved copy of a run finds it."""
    solids = data.get("solids")
    cylinders = solids.get("cylinders") if isinstance(solids, dict) else None
    for entry in cylinders if isinstance(cylinders, list) else ():
        if isinstance(entry, dict) and isinstance(entry.get("file"), str) and not Path(entry["file"]).is_absolute():
            entry["file"] = str((base_dir / entry["file"]).resolve())


def case_from_dict(data: Any, overrides: list[str] = (), base_dir: Path | None = None) -> CaseConfig:
    """The validated case of a mapping (a parsed case file), ``overrides`` (``--set`` texts) applied first; relative
    data-file paths are taken from ``base_dir`` (the case file's folder; default: the working directory)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"<case>: the case file must be a mapping, got {type(data).__name__}"])
    data = _plain_copy(data)
    for text in overrides:
        parts, value = parse_override(text)
        apply_override(data, parts, _plain_copy(value), text)
    _files_from(data, Path(base_dir) if base_dir is not None else Path.cwd())
    errors: list[str] = []
    case = _build_dataclass(CaseConfig, data, "", errors)
    if not errors:
        _check_case(case, errors)
    if errors:
        raise ConfigError(errors)
    return case


def load_case(path: str | Path, overrides: list[str] = ()) -> CaseConfig:
    from .case.safeyaml import YamlLimitError, read_limited, safe_load

    path = Path(path)
    if not path.exists():   # pipes and /dev/stdin are not regular files, but readable
        raise ConfigError([f"<case>: case file not found: {path}"])
    if path.is_dir():
        raise ConfigError([f"<case>: {path} is a folder, not a case file"])
    try:
        data = safe_load(read_limited(path).decode("utf-8"))
    except YamlLimitError as exc:
        raise ConfigError(exc.errors) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"<case>: {path} is not valid YAML: {exc}"])
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"<case>: cannot read {path}: {exc}"])
    return case_from_dict(data, overrides, base_dir=path.parent)


def dump_case(case: CaseConfig, resolved: dict | None = None) -> str:
    """The case as YAML; ``resolved`` ({dotted key: value}) replaces those keys' 'auto' by what a run chose, and a
    header comment names them."""
    data = case.to_dict()
    head = ""
    if resolved:
        for key, value in resolved.items():
            node, *path, last = [data] + key.split(".")
            for part in path:
                node = node[part]
            node[last] = value
        head = "# 'auto' resolved by this run: " + ", ".join(f"{k}: {v}" for k, v in resolved.items()) + "\n"
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
