"""Reference scenarios shared by the validation tests and the accuracy benchmarks (tools/).

Each returns measured quantities; the tests state the tolerances, the tools print tables.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .config import case_from_dict
from .geometry import FLUID


MARTIN_MOYCE = "martin_moyce_1952_a2.25in.csv"
BUCHNER_P1 = "buchner_2002_dam_break_P1.csv"


def data_path(name: str) -> Path:
    """Path of a reference data file shipped in the package (``taichi_mps/data/``)."""
    from importlib import resources

    path = Path(str(resources.files("taichi_mps") / "data" / name))
    if not path.is_file():
        raise FileNotFoundError(f"reference data {name!r} not found in the package ({path})")
    return path


def read_reference_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """A reference CSV: lines starting with '#' are comments (source, units); the first other line is
    the column header. Returns (column names, float array of shape (rows, columns))."""
    lines = [ln for ln in Path(path).read_text(encoding="utf-8").splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: no header line")
    columns = [c.strip() for c in lines[0].split(",")]
    data = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"{path}: expected {len(columns)} columns {columns} in every row")
    return columns, data


def read_martin_moyce(path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T, Z) of the Martin & Moyce (1952) surge front: T = t sqrt(2g/a), Z = z/a (a = 2.25 in).
    Default: the copy shipped in ``taichi_mps/data/``."""
    _, data = read_reference_csv(path if path is not None else data_path(MARTIN_MOYCE))
    return data[:, 0], data[:, 1]


def read_buchner_p1(path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T, P) of Buchner's (2002) dam-break wall pressure, sensor P1: T = t sqrt(g/H), P = p/(rho g H)
    (H = 0.6 m). Default: the copy shipped in ``taichi_mps/data/``."""
    _, data = read_reference_csv(path if path is not None else data_path(BUCHNER_P1))
    return data[:, 0], data[:, 1]


def surge_front(a: float, n: int, T_samples, mps: dict | None = None, threads: int = 2, return_sim: bool = False):
    """Dam break of a column a x 2a against the left wall of a 5a x 2.4a tank, l0 = a/n: the front
    Z = z/a at the times T = t sqrt(2g/a); z is the right edge (centre + l0/2) of the furthest fluid
    particle within 2 l0 of the floor. With ``return_sim`` also the Simulation (steps, particle count)."""
    from .simulation import Simulation

    l0 = a / n
    case = case_from_dict({"backend": {"threads": threads},
                           "domain": {"tank": {"width": 5 * a, "height": 2.4 * a}, "particle_spacing": l0},
                           "fluid": {"blocks": [{"x": [0, a], "y": [0, 2 * a]}]}, "mps": dict(mps or {}),
                           "time": {"end": 1.0}})
    sim = Simulation(case)
    scale = math.sqrt(2 * 9.81 / a)
    Z = []
    for T in T_samples:
        sim.advance_to(T / scale)
        Z.append((sim.fluid_diagnostics()["front_x"] + 0.5 * l0) / a)
    return (np.array(Z), sim) if return_sim else np.array(Z)


def still_column(mps: dict | None = None, width: float = 0.1, T: float = 3.0, t_settle: float = 1.0) -> dict:
    """Still column H = 0.1 m, l0 = 5 mm (20 rows), sampled every step over [t_settle, T] (every step: the
    HS pressure alternates from step to step). Returns the floor row's pressure against rho g (H - y)
    (time mean of the ratio, mean spatial scatter) and the mean kinetic energy [J/m]."""
    from .simulation import Simulation

    H, l0 = 0.1, 0.005
    sim = Simulation(case_from_dict({"domain": {"tank": {"width": width, "height": 0.12}, "particle_spacing": l0},
                                     "fluid": {"blocks": [{"x": [0.0, width], "y": [0.0, H]}]},
                                     "mps": dict(mps or {}), "time": {"end": T}}))
    rho_g = sim.case.fluid.density * math.hypot(*sim.case.gravity)
    ratios, noise, kinetic = [], [], []
    while sim.t < T - 1e-12:
        sim.step(T)
        if sim.t > t_settle:
            pos = sim.ps.pos.to_numpy()
            p = sim.ps.pressure.to_numpy()
            bottom = (sim.ps.type.to_numpy() == FLUID) & (pos[:, 1] < l0)
            r = p[bottom] / (rho_g * (H - pos[bottom, 1]))
            ratios.append(r.mean())
            noise.append(r.std())
            kinetic.append(sim.fluid_diagnostics()["kinetic_energy"])
    return {"mean": float(np.mean(ratios)), "noise": float(np.mean(noise)), "kinetic": float(np.mean(kinetic))}


def rms_rel(Z, Zref) -> float:
    Z, Zref = np.asarray(Z), np.asarray(Zref)
    return float(np.sqrt(np.mean(((Z - Zref) / Zref) ** 2)))
