"""The scene: builds only the components a case needs and advances them in time.

A case with no ``solids`` compiles no DEM; a case with no ``fluid`` allocates no MPS particle and runs
the DEM alone with its own step. A case with both couples them with the model of ``coupling.model``
(:mod:`taichi_mps.coupling`); only that model is compiled. One coupled step (``Simulation.step``):

    0. every mps.reorder_every steps (on the step count): the liquid's slots sorted into search-cell order
    1. fluid predict: u* = u + dt (nu lap u + g), r* = r + dt u*, neighbour list at r*   (eqs. 6, 11, 19)
    2. coupling: phi, the interaction force f_int / F_int, mixture density            (eqs. 14-17, 22)
    3. pressure: PPE (variable density for two_fluid and overlap_mixed), collision first
    4. correction: u = u* - (dt / rho_i) grad p, r = r* + dt (u - u*)
    5. hydrodynamic force and torque on each body                                     (eqs. 8-9, 12-13, 20-21)
    6. DEM sub-steps with that force and torque held constant, plus contacts
    7. new body motion handed back to the liquid (two_fluid: rigid reset of the solid particles)
"""
from __future__ import annotations

import logging
import math
import os
import time as _time

import numpy as np
import taichi as ti

from .backend import init_from_config
from .config import CaseConfig
from .geometry import (DUMMY, FLUID, GHOST, SOLID, WALL, block_particles, domain_walls, expand_cylinders,
                       gate_particles)
from .run.invariants import bodies_outside
from .case.limits import VISCOUS_DT_FACTOR
from .case.resolve import DEEP_COLUMN, resolve_mps, resolved_keys

log = logging.getLogger("taichi_mps")


MAX_SPEED = 1.0e3   # [m/s] a liquid particle or a body faster than this: the run diverged
MAX_SPEED_FACTOR = 50.0   # a liquid particle faster than this x the reference speed (free fall from the top) too
SETTLING_DAMPING = 0.1   # before the release (t < 0) the liquid's velocity loses this share each step: dynamic
#                          relaxation, the start-up oscillation of the column decays in ~10 steps (tests/scenarios.py:
#                          relax)
LOST_BURST, LOST_BURST_SHARE = 10, 0.01   # more fluid particles than both lost in one step: the run diverged
WALL_EXIT_SHARE = 1.0e-3   # liquid lost through a wall, the floor or the ceiling, more than this share: the run diverged
#                            (a single particle through the right wall at t = 0.865 s of the 2.7k-particle dam break
#                            at its own l0, 1 in 2664, is a trace, warned of; the splash of 200 particles shot out at
#                            Courant 0.5 is not)
GPU_PATHS_ENV = "TAICHI_MPS_GPU_PATHS"   # "1": run the GPU code paths on any arch (tests, benchmarks)


class SimulationDiverged(RuntimeError):
    """The run blew up; the message says when, the figure, and the key of the limit to reduce."""


def build_fluid_particles(case: CaseConfig, solid: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """All MPS particles: fluid blocks, then ``solid`` particles (two-fluid cylinders, which replace the
    fluid on their lattice nodes), tank walls, gate walls. Returns positions, types, gate index ranges."""
    d = case.domain
    l0 = d.particle_spacing
    blocks = [block_particles(b.x, b.y, l0) for b in case.fluid.blocks]
    keys = np.unique(np.round(np.concatenate(blocks) / (0.5 * l0)).astype(np.int64), axis=0)
    if solid is not None and len(solid):
        if d.periodic:   # a disk across x = 0 = W: its nodes on the other side
            solid = np.column_stack([np.mod(solid[:, 0], d.tank.width), solid[:, 1]])
        taken = {tuple(k) for k in np.round(solid / (0.5 * l0)).astype(np.int64)}
        keys = keys[[tuple(k) not in taken for k in keys]]
    else:
        solid = np.zeros((0, 2))
    fluid = keys * (0.5 * l0)
    walls, wtypes = domain_walls(d)
    pos = [fluid, solid, walls]
    types = [np.full(len(fluid), FLUID, np.int32), np.full(len(solid), SOLID, np.int32), wtypes]
    gate_ranges = []
    start = len(fluid) + len(solid) + len(walls)
    for g in case.gates:
        gp, gt = gate_particles(g.x, g.height, l0, d.wall_layers, d.dummy_layers)
        pos.append(gp)
        types.append(gt)
        gate_ranges.append((start, start + len(gp)))
        start += len(gp)
    positions = np.concatenate(pos)
    types = np.concatenate(types)
    return positions, types, gate_ranges


class Simulation:
    """Owns the components of one case and the simulated clock.

    ``step()`` advances one time step; ``run()`` in :mod:`taichi_mps.run.runner` adds output and checkpoints.

    ``gpu_paths``: the GPU code paths (parallel counting sorts for the neighbour and DEM grids, the parallel
    PCG, the parallel DEM sub-step kernel, the per-step checks gathered into one status read). None: on
    GPUs, or on any arch when the environment variable TAICHI_MPS_GPU_PATHS is 1 (how the tests and
    tools/bench.py run them on the CPU); a test may pass True.
    """

    def __init__(self, case: CaseConfig, gpu_paths: bool | None = None):
        self.case = case
        self.backend = init_from_config(case.backend)
        if gpu_paths is None:
            gpu_paths = case.backend.arch != "cpu" or os.environ.get(GPU_PATHS_ENV, "") == "1"
        self.gpu_paths = bool(gpu_paths)
        self.status = None   # StepStatus on the GPU path
        self.t = float(case.time.start)   # negative: a settling period before the release at t = 0
        self.steps = 0
        self.dt = case.time.dt_max
        self.last_ppe = (0, 0.0)
        self.max_speed = 0.0   # of the liquid (none in a DEM-only case)
        self.unconverged = 0   # PCG solves that hit max_iterations
        self.ps = None
        self.probes = None    # taichi_mps.fluid.probes.Probes when the case has probes
        self.fluid = None
        self.mps = None       # the mps section with every 'auto' resolved (case/resolve.py)
        self.solver = None
        self.dem = None
        self.coupling = None
        self.coupling_model = None
        self.coupling_wall = 0.0   # wall time in the coupling hooks [s]
        self.step_wall = 0.0       # wall time in step() [s]
        self.gates = []
        self.gate_ranges = []
        l0 = case.domain.particle_spacing
        self.l0 = l0
        self.phase_time = {"neighbours": 0.0, "explicit": 0.0, "ppe_assembly": 0.0, "ppe_solve": 0.0,
                           "projection": 0.0, "coupling": 0.0, "dem": 0.0}
        self.timing = False
        self.dt_limit = "time.dt_max"   # what set the last step (choose_dt): the key a divergence names
        self._lost_before = 0           # particles the neighbour grid had lost after the last step
        self._wall_exits = 0            # of those, the ones that left through a wall, the floor or the ceiling
        self._body_top = math.inf       # bodies above this [m] have blown up (set with the DEM)
        if case.gates:
            from .solids.gates import GateMotion
            self.gates = [GateMotion(g, l0) for g in case.gates]
        if case.solids is not None:
            from .solids.dem import DEM
            self.dem = DEM(case, **({"mode": "parallel", "parallel_sort": True} if self.gpu_paths else {}))
            if self.dem.n:   # 3 x the top: the tank's or the highest body's at start
                self._body_top = 3.0 * max(case.domain.tank.height, float(self.dem.pos.to_numpy()[:, 1].max()))
        if case.fluid is not None and case.solids is not None:
            from .config import CouplingConfig
            self.coupling_config = case.coupling or CouplingConfig()
            self.coupling_model = self.coupling_config.model
            if case.coupling is None:
                log.info("fluid and solids without a 'coupling' section: using the default model %s "
                         "(set coupling.model to two_fluid, overlap_single or overlap_mixed)", self.coupling_model)
        if case.fluid is not None:
            self._build_fluid()
        if self.gpu_paths:
            from .backend.status import StepStatus
            self.status = StepStatus(self.ps, self.fluid, self.dem, case.domain.tank.width, self._body_top)
        self.notes = self._step_limit_notes()   # logged by the runner once its log is set up

    def _step_limit_notes(self) -> list[str]:
        """Why dt may stay below time.dt_max, with the key that causes it."""
        tc = self.case.time
        notes = []
        if self.fluid is not None and self.viscous_dt < tc.dt_max:
            notes.append(f"time step limited to {self.viscous_dt:.3g} s (time.dt_max = {tc.dt_max:g} s) by the viscous "
                         f"limit {VISCOUS_DT_FACTOR} l0^2/nu: fluid.kinematic_viscosity = "
                         f"{self.case.fluid.kinematic_viscosity:g} m^2/s, domain.particle_spacing = {self.l0:g} m")
        if self.fluid is None and self.dem is not None and self.dem.stable_dt() < tc.dt_max:
            s = self.case.solids
            notes.append(f"time step cut to {self.dem.stable_dt():.3g} s (time.dt_max = {tc.dt_max:g} s) by the DEM: "
                         f"solids.contact.normal_stiffness = {s.contact.normal_stiffness:g} N/m gives a collision time "
                         f"of {self.dem.t_coll:.3g} s, sub-steps of {self.dem.dt_dem:.3g} s "
                         f"(solids.collision_resolution = {s.collision_resolution:g}) and solids.substeps = {s.substeps}")
        return notes

    # ------------------------------------------------------------------------------------------
    def _build_fluid(self):
        from .fluid.mps import MPSFluid
        from .fluid.particles import ParticleSystem
        from .pressure import make_pressure_solver

        case = self.case
        d = case.domain
        l0 = d.particle_spacing
        solid, body_of = None, None
        if self.coupling_model == "two_fluid":
            from .coupling.two_fluid import solid_particles
            solid, body_of = solid_particles(expand_cylinders(case.solids)[0], l0)
        positions, types, self.gate_ranges = build_fluid_particles(case, solid)
        layers = d.wall_layers + d.dummy_layers
        lo = (-(layers + 1) * l0, -(layers + 1) * l0)
        top = max([d.tank.height] + [g.height for g in case.gates])
        hi = (d.tank.width + (layers + 1) * l0, 3.0 * top + (layers + 1) * l0)  # room for run-up jets
        self.ps = ParticleSystem(positions, types, lo, hi, search_radius=case.mps.radius_laplacian * l0, l0=l0,
                                 parallel_sort=self.gpu_paths, periodic_width=d.tank.width if d.periodic else None)
        threads = ti.lang.impl.current_cfg().cpu_max_num_threads
        depth = max(b.y[1] for b in case.fluid.blocks) / l0
        self.mps = m = resolve_mps(case.mps, coupled=self.coupling_model is not None, gravity=case.gravity,
                                   num_particles=len(positions), depth=depth, parallel=self.gpu_paths,
                                   threads=threads, periodic=d.periodic)
        self.turbulence = None
        tb = case.fluid.turbulence
        if tb.model == "mixing_length":
            from .fluid.turbulence import MixingLength
            self.turbulence = MixingLength(l0=l0, width=d.tank.width, top=hi[1], karman=tb.karman,
                                           max_solid_fraction=tb.max_solid_fraction,
                                           diameters=None if self.dem is None else 2.0 * self.dem.radius.to_numpy())
        self.fluid = MPSFluid(self.ps, m, density=case.fluid.density, viscosity=case.fluid.kinematic_viscosity,
                              gravity=case.gravity, variable_density=self._variable_density(),
                              turbulence=self.turbulence)
        self.solver = make_pressure_solver(self.fluid, m.pressure_solver, case.backend.arch, parallel=self.gpu_paths)
        if case.backend.arch != "cpu":
            from .backend import BackendError
            self.ps.build_neighbour_list()
            bad = self.ps.verify_neighbour_list()
            if bad:
                raise BackendError(f"backend.arch: {case.backend.arch} built a wrong neighbour list on this "
                                   f"machine ({bad} of 256 sampled particles differ from a brute-force count); "
                                   "its driver miscompiles the kernel: use arch cpu (or cuda)")
        if self.coupling_model is not None:
            from .coupling import make_coupling
            self.coupling = make_coupling(self.coupling_model, self.fluid, self.dem, self.coupling_config,
                                          case.solids.density, int((types == FLUID).sum()), body_of)
        self.reorder_every = m.reorder_every
        if self.reorder_every:   # the liquid is the first block of slots (build_fluid_particles)
            self.ps.enable_reorder(int((types == FLUID).sum()),
                                   carried=[self.fluid.density] if self.fluid.variable_density else [])
        if case.probes:
            from .fluid.probes import Probes
            faces = [(0, 0.0, 1.0), (0, round(d.tank.width / l0) * l0, -1.0), (1, 0.0, 1.0)]   # lattice faces
            if d.periodic:
                faces = faces[2:]   # the floor alone
            self.probes = Probes(self.ps, case.probes, radius=m.radius_gradient, density=case.fluid.density,
                                 gravity=case.gravity, faces=faces)
        self.num_fluid = int((types == FLUID).sum())
        self.num_solid = int((types == SOLID).sum())
        self.num_wall = int((types == WALL).sum())
        self.num_dummy = int((types == DUMMY).sum())
        self.max_speed = 0.0
        self.fluid_top = max(b.y[1] for b in case.fluid.blocks)   # H of the reference speed and colour ranges
        g = math.hypot(*case.gravity)
        self.reference_speed = case.time.reference_speed or math.sqrt(2.0 * g * self.fluid_top)
        nu = case.fluid.kinematic_viscosity
        self.viscous_dt = VISCOUS_DT_FACTOR * l0 * l0 / nu if nu > 0 else math.inf
        self._warn_deep_column(l0)

    def _warn_deep_column(self, l0: float):
        """One warning when the CMPS pair sum runs without the background (set to 'none') in a column deeper than
        DEEP_COLUMN l0, where the dam break diverged in some runs from 97 l0 and in every run from 146
        (docs/stability.md, "Resolution of a deep column"); 'auto' puts the background there."""
        if self.fluid.cmps_gradient and not self.fluid.bg_smoothed and self.fluid_top / l0 > DEEP_COLUMN:
            log.warning("deep column: the liquid is %.0f l0 deep with the CMPS gradient and no background; the dam "
                        "break diverged in some runs from 97 l0 and in every run from 146 l0 (docs/stability.md, "
                        "\"Resolution of a deep column\"): set mps.gradient_background: auto or smoothed "
                        "(or mps.gradient: standard)", self.fluid_top / l0)

    def _variable_density(self) -> bool:
        from .coupling import needs_variable_density
        return self.coupling_model is not None and needs_variable_density(self.coupling_model)

    def resolved_settings(self) -> dict:
        """Every 'auto' of the case's mps section as this run resolved it, {dotted key: value}
        (``taichi_mps.case.resolve``; written into the run's config.resolved.yaml), with the workers the serial PCG
        runs (one where its order has no room for two domains). ``solids.substeps: auto`` stays a rule (the count
        follows dt) and is not listed."""
        if self.fluid is None:
            return {}
        out = resolved_keys(self.case.mps, self.mps)
        if "mps.pressure_solver.workers" in out:
            out["mps.pressure_solver.workers"] = getattr(self.solver, "workers", 1)
        return out

    def describe(self) -> str:
        parts = []
        if self.fluid is not None:
            m = self.case.mps
            parts.append(f"{self.num_fluid} fluid, {self.num_wall} wall, {self.num_dummy} dummy particles "
                         f"(l0 = {self.l0:g} m, {m.scheme}, PPE {self.solver.method}"
                         + (" from 'auto'" if m.pressure_solver.method == "auto" else "")
                         + (f", deflation on {self.solver.deflation.block} l0 blocks"
                            if getattr(self.solver, "deflate", False) else "")
                         + (", two domains on two cores" if getattr(self.solver, "workers", 1) == 2 else "") + ")")
        if self.dem is not None:
            parts.append(f"{self.dem.num_bodies} cylinders (DEM sub-step {self.dem.dt_dem:.3g} s)")
        if self.coupling is not None:
            parts.append(f"coupling {self.coupling_model}"
                         + (f" ({self.num_solid} solid particles)" if self.num_solid else ""))
        if self.gpu_paths and self.case.backend.arch == "cpu":
            parts.append("GPU code paths forced on the CPU")
        return "; ".join(parts)

    # ------------------------------------------------------------------------------------------
    def choose_dt(self, t_limit: float | None = None) -> float:
        """Courant-limited step: dt = min(dt_max, courant l0 / max(max|u|, u_ref)), shortened to land on t_limit.

        u_ref = sqrt(2 g H) (``time.reference_speed``) is the speed a free surface can reach falling from
        the top of the fluid; without this floor CMPS-HS is unstable once dt exceeds ~0.3 l0 / (1 m/s)
        while the flow is still slow (measured: dam break with l0 = a/40 blows up at dt = 1e-3 s).
        Explicit viscosity adds dt <= VISCOUS_DT_FACTOR l0^2 / nu (taichi_mps.case.limits).

        Landing on ``t_limit`` (the next output time): the remaining time is cut into n = ceil(remaining / dt)
        equal steps, so no step is much shorter than its neighbours. The pressure's 1/dt and 1/dt^2 source
        terms amplify the velocity-divergence noise in a short step: with the old rule (the last one or two
        steps shortened) the still column (cases/hydrostatic.yaml, l0 = 5 mm, t in [1, 2] s) read a floor
        pressure of 1.54 rho g (H - y) at the output times (CMPS-HS; 1.28 standard) and a step-to-step std of
        0.36 (0.30); with equal steps 0.93 (1.03) and 0.23 (0.13)."""
        tc = self.case.time
        dt = tc.dt_max
        self.dt_limit = "time.dt_max"
        if self.fluid is not None:
            dt_c = tc.courant * self.l0 / max(self.max_speed, self.reference_speed)
            if dt_c < dt:
                dt, self.dt_limit = dt_c, "time.courant"
            if self.viscous_dt < dt:
                dt, self.dt_limit = self.viscous_dt, "viscous"
        if self.fluid is None and self.dem is not None:
            dt_dem = self.dem.stable_dt()
            if dt_dem < dt:
                dt, self.dt_limit = dt_dem, "dem"
        if t_limit is not None:   # n equal steps to t_limit, none longer than dt (see the docstring)
            remaining = t_limit - self.t
            dt = remaining / max(1, math.ceil(remaining / dt * (1.0 - 1e-9)))
        if not dt >= tc.dt_min and (t_limit is None or t_limit - self.t > tc.dt_min):
            speed = f" (max speed {self.max_speed:.3g} m/s)" if self.fluid is not None else ""
            raise SimulationDiverged(f"diverged at t = {self.t:.6g} s: the time step {dt:.3g} s fell below time.dt_min = "
                                     f"{tc.dt_min:g} s{speed}; {self.limit_hint()}")
        return dt

    def limit_hint(self, dt: float | None = None) -> str:
        """What set the step that diverged, with its key and value: the limit to reduce."""
        tc = self.case.time
        dt = self.dt if dt is None else dt
        lim = self.dt_limit
        if self.dem is not None and self.fluid is not None and self._dem_substep_too_long(dt):
            return self.dem_hint(max(dt, self._slow_flow_dt()))   # the DEM blew up first and took the liquid along
        if lim == "time.courant":
            return (f"the step dt = {dt:.3g} s is set by the Courant limit dt = time.courant l0 / max(|u|, u_ref): "
                    f"reduce time.courant (now {tc.courant})" + self._courant_causes())
        if lim == "viscous" and self.turbulence is not None:
            return (f"the step dt = {dt:.3g} s is set by the viscous limit {VISCOUS_DT_FACTOR} l0^2/(nu + nu_t) with "
                    f"the eddy viscosity of fluid.turbulence (max nu_t {self.turbulence.max_nu_t:.3g} m^2/s)")
        if lim == "viscous":
            return (f"the step dt = {dt:.3g} s is set by the viscous limit {VISCOUS_DT_FACTOR} l0^2/nu "
                    f"(fluid.kinematic_viscosity = {self.case.fluid.kinematic_viscosity:g} m^2/s): reduce "
                    f"domain.particle_spacing or the viscosity")
        if lim == "dem":
            return self.dem_hint(dt)
        return (f"the step dt = {dt:.3g} s is set by time.dt_max (below the Courant limit): reduce time.dt_max "
                f"(now {tc.dt_max}) or time.courant (now {tc.courant})")

    def _courant_causes(self) -> str:
        """What else in the case lengthens the Courant step or destabilises it: a reference speed below
        sqrt(2 g H), bodies much lighter than the liquid."""
        out = ""
        tc, g = self.case.time, math.hypot(*self.case.gravity)
        natural = math.sqrt(2.0 * g * self.fluid_top) if self.fluid is not None else 0.0
        if tc.reference_speed is not None and tc.reference_speed < 0.5 * natural:
            out += (f"; time.reference_speed = {tc.reference_speed:g} m/s is below sqrt(2 g H) = {natural:.3g} m/s, "
                    "so the step is longer than a falling surface allows: raise it or remove it")
        if self.coupling is not None:
            ratio = self.case.solids.density / self.case.fluid.density
            if ratio < 0.5:
                out += (f"; solids.density / fluid.density = {ratio:.3g}: the explicit liquid-body exchange is least "
                        "stable for light bodies")
        return out

    def _slow_flow_dt(self) -> float:
        """The step of the slow flow, before a blow-up shortens it: min(dt_max, courant l0 / u_ref, viscous)."""
        tc = self.case.time
        return min(tc.dt_max, tc.courant * self.l0 / self.reference_speed, self.viscous_dt)

    def _dem_substep_too_long(self, dt: float) -> bool:
        """A fixed solids.substeps gives sub-steps above t_coll / solids.collision_resolution (at this dt or at the
        slow-flow step: a blow-up shortens dt after the fact)."""
        if not isinstance(self.case.solids.substeps, int):
            return False
        return max(dt, self._slow_flow_dt()) / self.dem.substeps_for(dt) > self.dem.dt_dem * (1.0 + 1e-9)

    def dem_hint(self, dt: float) -> str:
        """The DEM key that sets (or should set) the sub-step, for a body that blew up."""
        s = self.case.solids
        if self.fluid is not None and self._dem_substep_too_long(dt):
            dt = max(dt, self._slow_flow_dt())
        n = self.dem.substeps_for(dt)
        h = dt / n
        k = f"solids.contact.normal_stiffness = {s.contact.normal_stiffness:g} N/m"
        if h > self.dem.dt_dem * (1.0 + 1e-9):
            return (f"the DEM sub-step dt / solids.substeps = {h:.3g} s (solids.substeps = {s.substeps}) is above "
                    f"t_coll / solids.collision_resolution = {self.dem.dt_dem:.3g} s set by {k}: set solids.substeps: "
                    f"auto (now {s.substeps}) or lower solids.contact.normal_stiffness")
        if self.fluid is not None:
            ratio = s.density / self.case.fluid.density
            light = (f"; solids.density / fluid.density = {ratio:.3g}: the explicit exchange is least stable for light "
                     "bodies" if ratio < 1.0 else "")
            return (f"the liquid-body exchange is explicit once per step dt = {dt:.3g} s (DEM sub-step {h:.3g} s, "
                    f"{k}{light}): reduce time.courant (now {self.case.time.courant})")
        return (f"the DEM sub-step {h:.3g} s = t_coll / solids.collision_resolution ({k}): raise "
                f"solids.collision_resolution (now {s.collision_resolution:g})")

    def _tick(self, phase, t0):
        if self.timing:
            import taichi as ti
            ti.sync()
            t1 = _time.perf_counter()
            self.phase_time[phase] += t1 - t0
            return t1
        return t0

    def _update_gates(self, t: float, dt: float):
        if not self.gate_ranges:
            return
        for g, (a, b) in zip(self.gates, self.gate_ranges):
            state = g.fluid_state(t, dt)
            if state is not None:
                self.fluid.set_wall_motion(a, b, *state)

    def _update_eddy_viscosity(self):
        """The mixing-length closure's profiles from this step's start (taichi_mps/fluid/turbulence.py), and the
        explicit eddy diffusion's step limit VISCOUS_DT_FACTOR l0^2 / (nu + max nu_t) for the next step."""
        tb = self.turbulence
        if self.dem is not None:
            tb.set_bodies(self.dem.pos.to_numpy()[:, 1])
        liquid = self.ps.type.to_numpy() == FLUID   # read each step: a lost particle leaves the liquid
        tb.set_flow(self.ps.pos.to_numpy()[liquid, 1], self.ps.vel.to_numpy()[liquid, 0])
        nu = self.case.fluid.kinematic_viscosity + tb.max_nu_t
        self.viscous_dt = VISCOUS_DT_FACTOR * self.l0 * self.l0 / nu if nu > 0 else math.inf

    def fluid_step(self, dt: float):
        """Steps 1-5 of the module doc. The CPU path checks for a blow-up as it goes; the GPU path
        (``self.status``) leaves the figures on the device for the one read in ``step``."""
        ps, fluid = self.ps, self.fluid
        check = self.status is None
        t0 = _time.perf_counter() if self.timing else 0.0
        if self.reorder_every and self.steps % self.reorder_every == 0:   # on the step count: restarts repeat it
            ps.reorder_fluid()
            self.solver.reordered()
        ps.build_neighbour_list(check)
        t0 = self._tick("neighbours", t0)
        self._update_gates(self.t, dt)
        if self.turbulence is not None:
            self._update_eddy_viscosity()
        fluid.predict(dt)
        t0 = self._tick("explicit", t0)
        ps.build_neighbour_list(check)
        t0 = self._tick("neighbours", t0)
        if self.coupling is not None:
            t0 = self._coupling_hook(self.coupling.after_predict, dt, t0)
        if fluid.collision:
            fluid.particle_collision(dt)
        fluid.assemble_ppe(dt)
        t0 = self._tick("ppe_assembly", t0)
        self.last_ppe = self.solver.solve()
        t0 = self._tick("ppe_solve", t0)
        tol = self.case.mps.pressure_solver.tolerance
        if self.last_ppe[1] > tol * (1.0 + 1e-6) and self.solver.method != "direct":
            self.unconverged += 1
            if self.unconverged in (1, 10, 100) or self.unconverged % 1000 == 0:
                log.warning("PPE not converged at t = %.6g s: residual %.2e > tolerance %.1e after %d iterations "
                            "(%d such steps so far; raise mps.pressure_solver.max_iterations)",
                            self.t, self.last_ppe[1], tol, self.last_ppe[0], self.unconverged)
        fluid.correct(dt)
        if check:
            self.max_speed = math.sqrt(fluid.max_speed_sq[None])
        if fluid.stabilization:   # before the bodies read the liquid (two_fluid: before the rigid reset)
            fluid.dynamic_stabilization(dt)
        t0 = self._tick("projection", t0)
        if self.coupling is not None:
            t0 = self._coupling_hook(self.coupling.body_forces, dt, t0)
        if fluid.shifting:
            fluid.shift_particles()
            t0 = self._tick("projection", t0)
        if check:
            self._check_fluid(dt, int(self.ps.lost[None]))

    def _check_fluid(self, dt: float, lost: int):
        """Stop rules of the liquid: speed (absolute and against the reference speed), a burst of lost
        particles (``lost``: the count after this step)."""
        if not math.isfinite(self.max_speed) or self.max_speed > MAX_SPEED:
            raise SimulationDiverged(f"diverged at t = {self.t:.6g} s: fluid speed {self.max_speed:.3g} m/s (above "
                                     f"{MAX_SPEED:g} m/s or not a number: the run blew up); {self.limit_hint(dt)}")
        u_ref = self.reference_speed
        if u_ref > 0.0 and self.max_speed > MAX_SPEED_FACTOR * u_ref:
            raise SimulationDiverged(f"diverged at t = {self.t:.6g} s: fluid speed {self.max_speed:.3g} m/s, "
                                     f"{self.max_speed / u_ref:.0f} x the reference speed {u_ref:.3g} m/s (sqrt(2 g H) or "
                                     f"time.reference_speed; limit {MAX_SPEED_FACTOR:g} x: the run blew up); "
                                     f"{self.limit_hint(dt)}")
        burst = lost - self._lost_before
        self._lost_before = lost
        if burst > max(LOST_BURST, LOST_BURST_SHARE * self.num_fluid):
            raise SimulationDiverged(f"diverged at t = {self.t:.6g} s: {burst} fluid particles left the domain in one "
                                     f"step (splashes leave one by one; a burst is a blow-up); {self.limit_hint(dt)}")
        if burst > 0:
            self._check_lost_exit(dt)

    def _lost_places(self):
        """x, y of the lost liquid particles and where they left the grid box: through the floor, the ceiling, or a
        side wall more than its thickness below its top."""
        p = self.ps.pos.to_numpy()[self.ps.type.to_numpy() == GHOST]
        (x0, y0), (x1, y1) = self.ps.box_lo, self.ps.box_hi
        x, y = p[:, 0], p[:, 1]
        below_top = self.case.domain.tank.height + y0   # y0 = -(wall and dummy layers + 1) l0
        floor, ceiling = y < y0, y > y1
        side = ((x < x0) | (x > x1)) & (y < below_top) & ~floor & ~ceiling
        return x, y, floor, ceiling, side

    def _check_lost_exit(self, dt: float):
        """Where the lost liquid left the grid box: over a side wall's top it may (a splash leaves the tank), but
        through the floor, through a side wall more than its thickness below its top, or through the box's
        ceiling (3 x the top) it passed through a wall or was shot out by the pressure. Each such particle is
        warned of with its place; once they are more than WALL_EXIT_SHARE of the liquid (a trace: at least one in
        a liquid of fewer than 1000 particles) the step is too long for the scheme, and the run stops."""
        x, y, floor, ceiling, side = self._lost_places()
        (x0, _), (_, y1) = self.ps.box_lo, self.ps.box_hi
        bad = np.flatnonzero(floor | ceiling | side)
        if len(bad) <= self._wall_exits:
            return
        self._wall_exits = len(bad)
        k = bad[-1]
        if floor[k]:
            what = f"passed through the floor (it left the tank at x = {x[k]:.4g} m, y = {y[k]:.4g} m)"
        elif ceiling[k]:
            what = (f"was thrown above the domain's ceiling, y = {y1:.3g} m (about 3 x the tank's top), "
                    f"at x = {x[k]:.4g} m: the pressure shot it out")
        else:
            what = (f"passed through the {'left' if x[k] < x0 else 'right'} wall (it left the tank at "
                    f"x = {x[k]:.4g} m, y = {y[k]:.4g} m, below the wall's top)")
        if len(bad) > WALL_EXIT_SHARE * self.num_fluid:
            raise SimulationDiverged(f"diverged at t = {self.t:.6g} s: a fluid particle {what} ({len(bad)} of "
                                     f"{self.num_fluid} so far, above {100 * WALL_EXIT_SHARE:g} % of the liquid); "
                                     f"{self.limit_hint(dt)}")
        log.warning("t = %.6g s: a fluid particle %s; %d of %d so far (the run stops above %g %% of the liquid)",
                    self.t, what, len(bad), self.num_fluid, 100 * WALL_EXIT_SHARE)

    def _coupling_hook(self, hook, dt: float, t0: float) -> float:
        """Run one coupling hook, adding its wall time to coupling_wall (and to the 'coupling' phase)."""
        c0 = _time.perf_counter()
        hook(dt)
        self.coupling_wall += _time.perf_counter() - c0
        return self._tick("coupling", t0)

    def coupling_share(self) -> float:
        """Share of the stepping wall time spent in the coupling hooks so far (CPU kernels run synchronously,
        so no device sync is needed to time them there)."""
        return self.coupling_wall / self.step_wall if self.step_wall > 0 else 0.0

    def step(self, t_limit: float | None = None) -> float:
        s0 = _time.perf_counter()
        dt = self.choose_dt(t_limit)
        if self.fluid is not None:
            self.fluid_step(dt)
        if self.dem is not None:
            t0 = _time.perf_counter() if self.timing else 0.0
            self.dem.advance(self.t, dt)
            if self.status is None:
                self._check_bodies(dt)
            t0 = self._tick("dem", t0)
            if self.coupling is not None:
                self._coupling_hook(self.coupling.after_dem, dt, t0)
        if self.status is not None:
            self._check_status(dt)
        if self.t + dt <= 1e-12 and self.fluid is not None:
            self.fluid.damp_velocity(1.0 - SETTLING_DAMPING)   # settling before the release (time.start < 0)
        self.dt = dt
        self.t += dt
        self.steps += 1
        self.step_wall += _time.perf_counter() - s0
        return dt

    def _check_bodies(self, dt: float):
        """A body faster than MAX_SPEED, not finite, with its centre through a side wall or the floor
        (x outside [0, W], y < 0: the walls are infinitely high, so only a blow-up gets it there) or thrown
        above 3 x the top (the tank's or the highest body's at start) stops the run."""
        if not self.dem.n:
            return
        vel, pos = self.dem.vel.to_numpy(), self.dem.pos.to_numpy()
        vmax = float(np.sqrt((vel * vel).sum(1).max()))
        out = bodies_outside(pos, self.case.domain.tank.width, self._body_top)
        if math.isfinite(vmax) and vmax <= MAX_SPEED and not len(out):
            return
        self._bodies_diverged(dt, vmax, out, pos)

    def _check_status(self, dt: float):
        """The GPU path's stop checks from one status read, in the CPU path's order and words: neighbour
        overflow, liquid speed, lost particles, then the bodies."""
        from .backend.status import BODY_OUT, BODY_SPEED_SQ, FLUID_SPEED_SQ, LOST, OVERFLOW
        v = self.status.read()
        if self.fluid is not None:
            if v[OVERFLOW]:
                self.ps.raise_overflow()
            self.max_speed = math.sqrt(v[FLUID_SPEED_SQ])
            self._check_fluid(dt, int(v[LOST]))
        if self.status.dem is not None:
            vmax = math.sqrt(v[BODY_SPEED_SQ])
            if math.isfinite(vmax) and vmax <= MAX_SPEED and v[BODY_OUT] >= self.dem.n:
                return
            pos = self.dem.pos.to_numpy()   # a blow-up: the message names the body
            self._bodies_diverged(dt, vmax, bodies_outside(pos, self.case.domain.tank.width, self._body_top), pos)

    def _bodies_diverged(self, dt: float, vmax: float, out, pos):
        what = (f"cylinder {out[0]} at ({pos[out[0], 0]:.3g}, {pos[out[0], 1]:.3g}) m left the tank (through a wall "
                f"or the floor, or above {self._body_top:.3g} m)" if len(out)
                else f"cylinder speed {vmax:.3g} m/s (above {MAX_SPEED:g} m/s)")
        raise SimulationDiverged(f"diverged at t = {self.t + dt:.6g} s: {what}: the bodies blew up; {self.dem_hint(dt)}")

    def advance_to(self, t_end: float):
        while self.t < t_end - 1e-12:
            self.step(t_end)

    # ------------------------------------------------------------------------------------------
    def fluid_diagnostics(self) -> dict:
        if self.fluid is None:
            return {}
        v = self.fluid.diagnostics(2.0 * self.l0).to_numpy()
        n = max(v[0], 1.0)
        m = self.case.fluid.density * self.l0 ** self.ps.dim
        it, res = self.last_ppe
        return {"fluid_particles": int(v[0]), "ppe_iterations": it, "ppe_residual": res,
                "max_speed": v[6], "kinetic_energy": m * v[1], "potential_energy": m * v[2],
                "front_x": v[3] if v[3] > -1e29 else float("nan"),
                "mean_pressure": v[4] / n, "max_pressure": v[5] if v[5] > -1e29 else 0.0,
                "lost_particles": int(self.ps.lost[None])}

    def state_numpy(self) -> dict:
        s = {"t": np.array(self.t), "steps": np.array(self.steps), "dt": np.array(self.dt)}
        if self.fluid is not None:
            s.update({f"fluid/{k}": v for k, v in self.ps.state_numpy().items()})
            s["fluid/max_speed"] = np.array(self.max_speed)
        if self.dem is not None:
            s.update({f"dem/{k}": v for k, v in self.dem.state_numpy().items()})
        if self.coupling is not None:
            s.update({f"coupling/{k}": v for k, v in self.coupling.state_numpy().items()})
        return s

    def momentum(self) -> np.ndarray:
        """Total momentum [kg m/s per m] of liquid and solids: with a coupling model the liquid outside the
        bodies (overlap models: weighted by 1 - phi) plus M_b U_b of every body."""
        p = np.zeros(2)
        if self.coupling is not None:
            p += self.coupling.liquid_momentum()
        elif self.fluid is not None:
            m = self.case.fluid.density * self.l0 ** self.ps.dim
            st = self.ps.state_numpy()
            p += m * st["vel"][st["type"] == FLUID].sum(0)
        if self.dem is not None:
            p += (self.dem.mass.to_numpy()[:, None] * self.dem.vel.to_numpy()).sum(0)
        return p

    def load_state(self, s: dict):
        self.t, self.steps, self.dt = float(s["t"]), int(s["steps"]), float(s["dt"])
        if self.fluid is not None:
            self.ps.load_state({k[6:]: v for k, v in s.items() if k.startswith("fluid/")})
            self._lost_before = int(self.ps.lost[None])
            _, _, floor, ceiling, side = self._lost_places()
            self._wall_exits = int((floor | ceiling | side).sum())
            self.max_speed = float(s["fluid/max_speed"])
        if self.dem is not None:
            self.dem.load_state({k[4:]: v for k, v in s.items() if k.startswith("dem/")})
        if self.coupling is not None:
            self.coupling.load_state({k[9:]: v for k, v in s.items() if k.startswith("coupling/")})
