"""MPS / CMPS-HS liquid (paper section 2-1, eqs. 1-3; docs/methods.md).

One semi-implicit step (``MPSFluid.step``):
  1. ``predict``: u* = u + dt (nu lap(u) + g), r* = r + dt u*, then the optional particle collision;
  2. ``assemble_ppe``: n*, free-surface test n* < beta n0, the source term and the PPE matrix;
  3. the pressure solve (``taichi_mps/pressure/``);
  4. ``correct``: u = u* - (dt / rho) grad(p), r = r* + dt (u - u*).

Choices (documented in docs/methods.md):
  * Number density and gradient use re = radius_gradient * l0, the Laplacian re = radius_laplacian * l0,
    each with its own n0 from the initial full lattice (``geometry.lattice_constants``).
  * cmps-hs: momentum-conserving gradient (Khayyer & Gotoh 2008) + higher-order source (Khayyer & Gotoh
    2009) plus a small number-density term ``density_correction * (n* - n0)/n0 / dt^2`` against volume drift.
    The HS rate is the source of fluid rows only (``wall_source: false``): wall rows carry the pressure
    without a source of their own. With wall sources the approach of fluid to a wall is counted on both
    sides of the interface, the projection over-corrects and the pressure alternates from step to step
    (still column, l0 = H/20: floor-pressure std over steps 43 % of rho g H with, 26 % without; README).
  * standard: gradient with phat_i = min p (Koshizuka) and the source -(gamma rho / dt^2)(n* - n0)/n0.
  * switches (docs/methods.md "Pressure operators"), each a ``ti.static`` branch: ``hs_kappa`` (HS rate / kappa),
    ``source_correction='ecs'`` (Khayyer & Gotoh 2011), ``gradient_correction`` and ``gradient='consistent'``
    (corrective matrix), ``wall_pressure='extrapolate'`` (Adami et al. 2012: wall rows Dirichlet at the
    value extrapolated with dp/dn = rho g.n after the last solve), ``surface_detection`` 'count' / 'asymmetry'
    (a second test for n* < beta n0; 'asymmetry' is the cmps-hs default), ``gradient_background='smoothed'``
    (the CMPS pair sum of p - P with P a tapered Shepard smoothing of p, plus the gradient of P; README "Resolution
    of a deep column").
  * ``turbulence`` (a ``MixingLength``, compiled only when given): the viscous term of the prediction takes the
    pair viscosity nu + nu_t,ij of the channel's mean-flow eddy viscosity (taichi_mps/fluid/turbulence.py).
  * Negative pressure is clipped to 0 in the gradient (not in the stored solution).
  * Dummy particles count in n only; wall particles take part in the PPE and in the free-surface test.
  * Particle roles (not types) decide what a particle does: ``moves_freely`` (fluid, and the solid
    particles of the two-fluid model), ``in_pressure_field`` (those and walls: PPE rows, gradient and
    Laplacian neighbours), every non-ghost particle counts in n.
  * Variable density (``variable_density=True``, compiled only for the two-fluid and mixed-phase coupling
    models): each particle carries rho_i. The PPE is div((1/rho) grad p) = source: the pair coefficient of
    the Laplacian is scaled by 2 rho_l / (rho_i + rho_j), the harmonic mean of the mobilities 1/rho_i and
    1/rho_j relative to 1/rho_l (the flux (1/rho) dp/dn is continuous across an interface, as for
    conduction through two layers), which keeps A symmetric; the projection is u -= (dt/rho_i) grad p with
    the same antisymmetric gradient, so pair forces stay equal and opposite (momentum conserved). The
    viscous term is (mu_l/rho_i) lap u (one dynamic viscosity, mu_l = rho_l nu). The particle collision
    exchanges momentum with the masses rho_i l0^d. With ``variable_density=False`` none of this is compiled.
"""

import numpy as np
import taichi as ti

from ..geometry import DUMMY, FLUID, GHOST, SOLID, WALL, lattice_constants, lattice_offsets
from .particles import ParticleSystem

COUNT_FRACTION = 0.85        # surface_detection 'count': sparse below this share of the lattice's neighbours
ASYMMETRY_FRACTION = 0.25    # surface_detection 'asymmetry': surface above this share of a flat surface's |a|
TINY_DISTANCE = 1e-10   # [m] floor of r in the branch-free 1/r, 1/r^2, 1/r^3 terms (their weight is 0 at r = 0;
#                        TINY_DISTANCE^3 is still a normal f32)
BACKGROUND_TAPER = (10.0, 30.0)  # gradient_background 'smoothed': P = 0 below 10 rho |g| l0, the smoothed p above 30
BACKGROUND_SUPPORT = 0.9   # gradient_background 'smoothed': P = 0 where the Shepard weights sum to less than this share
#                            of the full lattice's (the surface row: 0.66; one row under it: 0.91)


@ti.func
def weight(r, re):
    """Eq. (1): w(r) = re/r - 1 for r < re, else 0, without a branch on r: the listed neighbours reach out to the
    search radius (re_lap), so for re = re_n whether r < re is a coin toss once the liquid is off the lattice, and
    mispredicted branches on it doubled the cost of the neighbour loops (docs/performance.md, "branches on
    distance", 2026-12-18). r = 0 (a coincident pair) gives 0, as before."""
    return ti.max(re / ti.max(r, TINY_DISTANCE) - 1.0, 0.0) * ti.cast(r > 0.0, float)


def hs_lattice_factor(radius: float, d: int = 2) -> float:
    """kappa = sum_j (re/r_j) / (d n0) on the full lattice: the HS rate -sum (re/r^3) r.u_ij equals
    kappa n0 div(u) for a linear field there (1.4175 at re = 2.1 l0, d = 2), not n0 div(u)."""
    _, r = lattice_offsets(radius, d)
    n0 = np.sum(radius / r - 1.0)
    return float(np.sum(radius / r) / (d * n0))


def lattice_count(radius: float, d: int = 2) -> int:
    """Neighbours within ``radius`` (units of l0) on the full lattice (28 at 3.1 l0, d = 2)."""
    return int(len(lattice_offsets(radius, d)[1]))


def background_lattice_factor(radius: float, d: int = 2) -> float:
    """f = -sum_k s_k W'(s_k) / (d sum_k W(s_k)) for the background kernel W(s) = (1 - s^2)^2, s = r/radius, the
    node itself in sum W: on the full lattice the Shepard field of a linear field has f times its gradient at a
    node (1 in the continuum limit). The smoothed background divides its gradient by f."""
    _, r = lattice_offsets(radius, d)
    s = r / radius
    return float(np.sum(4.0 * s * s * (1.0 - s * s)) / (d * (1.0 + np.sum((1.0 - s * s) ** 2))))


def background_lattice_weight(radius: float, d: int = 2) -> float:
    """1 + sum_k W(s_k), W(s) = (1 - s^2)^2, s = r/radius, on the full lattice: the Shepard weight sum of a node
    with its whole support filled (10.05 at 3.1 l0, d = 2)."""
    _, r = lattice_offsets(radius, d)
    s = r / radius
    return float(1.0 + np.sum((1.0 - s * s) ** 2))


def flat_surface_asymmetry(radius: float, d: int = 2) -> float:
    """|sum_j (r_ij/r) w_ij| / n0 at re = ``radius`` for the top row of a half lattice (a flat free
    surface): the reference of the asymmetry surface test."""
    offs, r = lattice_offsets(radius, d)
    w = radius / r - 1.0
    n0 = w.sum()
    below = offs[:, -1] <= 0
    return float(abs(np.sum((offs[below, -1] / r[below]) * w[below])) / n0)


@ti.data_oriented
class MPSFluid:
    def __init__(self, ps: ParticleSystem, mps, *, density: float, viscosity: float, gravity,
                 variable_density: bool = False, turbulence=None):
        """``mps``: the case's mps section with every 'auto' resolved (``taichi_mps.case.resolve.resolve_mps``);
        ``density`` rho_l [kg/m^3], ``viscosity`` nu [m^2/s], ``gravity`` [m/s^2]; ``variable_density``: per-particle
        rho_i (two_fluid, overlap_mixed); ``turbulence``: a ``MixingLength`` closure (taichi_mps/fluid/turbulence.py)
        or None (nothing of it compiled)."""
        from ..case.resolve import unresolved
        if unresolved(mps):
            raise ValueError(f"MPSFluid takes a resolved mps section (taichi_mps.case.resolve.resolve_mps): "
                             f"{', '.join(unresolved(mps))} still read 'auto'")
        self.ps = ps
        self.mps = mps
        d = ps.dim
        l0 = ps.l0
        self.dim = d
        self.rho = float(density)
        self.nu = float(viscosity)
        self.gravity = ti.Vector(list(map(float, gravity)))
        self.cmps_hs = mps.scheme == "cmps-hs"
        self.cmps_gradient = mps.gradient == "cmps"
        self.consistent_gradient = mps.gradient == "consistent"   # C_i (d/n0) sum (p_j - p_i) r w / r^2
        self.hs_source = mps.source == "hs"
        radius_gradient, radius_laplacian = mps.radius_gradient, mps.radius_laplacian
        self.re_n = radius_gradient * l0
        self.re_lap = radius_laplacian * l0
        self.n0, _ = lattice_constants(radius_gradient, d)
        self.n0_lap, lam = lattice_constants(radius_laplacian, d)
        self.lam = lam * l0 * l0
        self.beta = float(mps.surface_threshold)
        self.relaxation = float(mps.relaxation)
        self.density_correction = float(mps.density_correction)
        self.wall_source = bool(mps.wall_source)
        # cures (docs/methods.md "Pressure operators"): each a ti.static switch, nothing compiled when off
        self.kappa = hs_lattice_factor(radius_gradient, d)
        self.hs_scale = 1.0 / self.kappa if mps.hs_kappa else 1.0
        self.ecs = mps.source_correction == "ecs"
        self.gradient_correction = bool(mps.gradient_correction) or self.consistent_gradient
        self.wall_extrapolate = mps.wall_pressure == "extrapolate"
        self.surface_detection = mps.surface_detection
        # the HS rate sum in assemble_ppe's one neighbour walk, except with hs_kappa and fluid-only sources: there
        # the rate 0-or-(rate/kappa) becomes a select that LLVM's fast math folds (1/kappa) into rho (rounding
        # differs in the last bit from the separate loop); that variant keeps its own loop (number_density_rate)
        self.rate_in_row_walk = self.hs_source and (self.wall_source or self.hs_scale == 1.0)
        # deep-column cure (docs/stability.md "Resolution of a deep column"): the CMPS pair sum of p - P, P smoothed p
        self.bg_smoothed = mps.gradient_background == "smoothed" and self.cmps_gradient
        self.re_bg = radius_laplacian * l0                          # the neighbour list's reach
        self.bg_factor = background_lattice_factor(radius_laplacian, d)
        self.bg_den0 = background_lattice_weight(radius_laplacian, d)
        self.bg_scale = self.rho * float(np.linalg.norm(gravity)) * l0    # rho |g| l0 [Pa]: the taper's unit
        self.count0 = lattice_count(radius_laplacian, d)          # neighbours within re_lap on the lattice
        self.asym_flat = flat_surface_asymmetry(radius_laplacian, d)   # |a| of a flat free-surface row
        collision, shifting, stabilization = mps.collision, mps.shifting, mps.stabilization
        self.collision = collision.enabled
        self.collision_distance = (collision.distance if self.collision else 0.5) * l0
        self.collision_restitution = collision.restitution if self.collision else 0.2
        self.lap_coeff = 2.0 * d / (self.lam * self.n0_lap)   # eq. (3) prefactor
        self.grad_coeff = d / self.n0                          # eq. (2) prefactor
        assert self.re_lap <= ps.search_radius + 1e-12

        n, K = ps.n, ps.max_neighbours
        self.vel_star = ti.Vector.field(d, float, n)
        self.velocity_change = ti.Vector.field(d, float, n)
        self.number_density = ti.field(float, n)
        self.source = ti.field(float, n)          # right-hand side b of A p = b
        self.is_surface = ti.field(ti.i32, n)
        self.in_system = ti.field(ti.i32, n)       # row solved in the PPE (fluid/wall, not surface)
        self.diag = ti.field(float, n)
        self.coeff = ti.field(float, (n, K))      # off-diagonal magnitudes: A_ij = -coeff
        self.p_hat = ti.field(float, n)
        self.max_speed_sq = ti.field(float, ())
        # what assemble_ppe's one neighbour walk gathers for row i (``ppe_row_sums``)
        self.row_sums = ti.types.struct(rate=float, asym=ti.types.vector(d, float), count=ti.i32)
        if self.bg_smoothed:
            self.bg_p = ti.field(float, n)              # P(r_i) [Pa]
            self.bg_grad = ti.Vector.field(d, float, n)  # grad P(r_i) [Pa/m]
        self.shifting = shifting.enabled
        if self.shifting:
            self.shift_coeff = shifting.coefficient * l0 * l0 * self.grad_coeff
            self.shift_cap = shifting.max_shift * l0
            self.shift = ti.Vector.field(d, float, n)       # dr_i [m]
            self.shift_vel = ti.Vector.field(d, float, n)   # u_i + (dr_i . grad) u_i [m/s]
        self.stabilization = stabilization.enabled
        if self.stabilization:
            self.ds_distance = stabilization.distance * l0
            self.ds_strength = stabilization.strength * self.grad_coeff
        self.turbulence = turbulence
        self.turbulent = turbulence is not None
        self.variable_density = bool(variable_density)
        if self.variable_density:
            self.density = ti.field(float, n)     # rho_i [kg/m^3]; set by the coupling model
            self.density.fill(self.rho)

    # ------------------------------------------------------------------------------------------
    # Operators (eqs. 1-3), each a sum over the neighbour list
    # ------------------------------------------------------------------------------------------
    @ti.func
    def in_pressure_field(self, j):
        """Role: PPE row, gradient and Laplacian neighbour (fluid, wall and solid particles)."""
        t = self.ps.type[j]
        return t == FLUID or t == WALL or t == SOLID

    @ti.func
    def moves_freely(self, i):
        """Role: predicted and projected by the fluid step (fluid and two-fluid solid particles)."""
        t = self.ps.type[i]
        return t == FLUID or t == SOLID

    @ti.func
    def density_of(self, i):
        """rho_i: the liquid's rho_l unless the scene needs per-particle density."""
        rho = self.rho
        if ti.static(self.variable_density):
            rho = self.density[i]
        return rho

    @ti.func
    def pair_mobility(self, i, j):
        """2 rho_l / (rho_i + rho_j): the pair's mobility 1/rho relative to the liquid's (1 at uniform density)."""
        m = 1.0
        if ti.static(self.variable_density):
            m = 2.0 * self.rho / (self.density[i] + self.density[j])
        return m

    @ti.func
    def number_density_at(self, i):
        """Eq. (1): n_i = sum_j w(|r_ij|) over every non-ghost neighbour (dummies included)."""
        n = 0.0
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            n += weight(self.ps.pair_vector(i, j).norm(), self.re_n)
        return n

    @ti.func
    def number_density_rate(self, i, vel: ti.template()):
        """HS source (Khayyer & Gotoh 2009): Dn_i/Dt = -sum_j (re/|r_ij|^3) (r_ij . u_ij), the exact
        time derivative of eq. (1)."""
        s = 0.0
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            rij = self.ps.pair_vector(i, j)
            r = rij.norm()
            s -= self.rate_pair_share(i, j, rij, r, vel)
        return s

    @ti.func
    def counts_in_rate(self, j, r):
        """Neighbour j inside re takes part in the HS rate; with ``wall_extrapolate`` walls do not: the wall's
        dp/dn = rho g.n already stops the approach to the wall, counting it in the source as well doubles the
        support (measured: floor +7.7 % over hydrostatic)."""
        inside = 0.0 < r < self.re_n
        if ti.static(self.wall_extrapolate):
            inside = inside and self.ps.type[j] != WALL
        return inside

    @ti.func
    def rate_pair_share(self, i, j, rij, r, vel: ti.template()):
        """(re/|r_ij|^3) (r_ij . u_ij) for j inside re (``counts_in_rate``), else 0: pair j's share of -Dn_i/Dt (HS
        source). Masked, not branched on r (see ``weight``)."""
        rr = ti.max(r, TINY_DISTANCE)
        uj = vel[j] * ti.cast(self.ps.type[j] != WALL, float)   # walls move along their plane (gates)
        return ti.cast(self.counts_in_rate(j, r), float) * (self.re_n / (rr * rr * rr) * rij.dot(uj - vel[i]))

    @ti.func
    def laplacian_pair_coefficient(self, i, j, w):
        """Eq. (3) off-diagonal magnitude (2d/(lambda n0)) w_ij (re_lap), times the pair mobility: -A_ij."""
        return self.lap_coeff * w * self.pair_mobility(i, j)

    @ti.func
    def laplacian(self, i, phi: ti.template()):
        """Eq. (3): (2d/(lambda n0)) sum_j (phi_j - phi_i) w_ij over fluid and wall neighbours."""
        acc = phi[i] * 0.0
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.in_pressure_field(j):
                acc += (phi[j] - phi[i]) * weight(self.ps.pair_vector(i, j).norm(), self.re_lap)
        return self.lap_coeff * acc

    @ti.func
    def local_minimum(self, i, phi: ti.template()):
        """phihat_i = min(phi_i, phi_j) over fluid/wall neighbours inside re (eq. 2 stabiliser),
        with negative values clipped to 0."""
        m = ti.max(phi[i], 0.0)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            near = self.in_pressure_field(j) & (self.ps.pair_vector(i, j).norm() < self.re_n)
            m = ti.min(m, ti.select(near, ti.max(phi[j], 0.0), m))   # no branch on r (see weight)
        return m

    @ti.func
    def gradient_standard(self, i, phi: ti.template(), phi_hat: ti.template()):
        """Eq. (2) with phihat: (d/n0) sum_j (phi_j - phihat_i) r_ij w_ij / |r_ij|^2 (phi clipped >= 0)."""
        return self._pair_gradient(i, phi, -phi_hat[i], False)

    @ti.func
    def gradient_cmps(self, i, phi: ti.template(), phi_hat: ti.template()):
        """Momentum-conserving gradient (Khayyer & Gotoh 2008):
        (d/n0) sum_j (phi_i + phi_j) r_ij w_ij / |r_ij|^2, phi clipped >= 0.

        Antisymmetric in (i, j), so pairwise forces cancel. The paper's form subtracts
        (phihat_i + phihat_j) with phihat the neighbourhood minimum; for any linear field that
        bracket is constant and the gradient vanishes (it is the gradient of phi - phihat), so a
        still column gets no support. We subtract no local minimum (only the clip at 0), which keeps
        the antisymmetry and is exact for linear fields on the lattice. ``phi_hat`` is unused here.

        Off the lattice the sum carries 2 phi_i sum_j r_ij w_ij / |r_ij|^2, which grows with phi, so with the depth
        in particle spacings (a fluid row sliding along a wall is off the wall's lattice). With
        ``gradient_background='smoothed'`` the pair sum takes q = phi - P, P the smoothed background
        (``build_background``, built first), and adds grad P(r_i): (d/n0) sum_j (q_i + q_j) r_ij w_ij / |r_ij|^2
        + grad P(r_i); the error becomes 2 q_i sum r w / r^2, q_i of the order of the pressure change over 3 l0
        whatever the depth. P is tapered to 0 below 10 rho |g| l0 (``BACKGROUND_TAPER``): near the free surface
        the plain pair sum is accurate and the one-sided Shepard sum is not. The pair part stays antisymmetric;
        grad P is a body force, so where the background is on the pressure forces no longer sum to zero."""
        g = ti.Vector.zero(float, self.dim)
        if ti.static(self.bg_smoothed):
            g = self._pair_gradient(i, phi, ti.max(phi[i], 0.0) - self.bg_p[i], True) + self.bg_grad[i]
        else:
            g = self._pair_gradient(i, phi, ti.max(phi[i], 0.0), False)
        return g

    @ti.func
    def gradient_consistent(self, i, phi: ti.template()):
        """(d/n0) sum_j (phi_j - phi_i) r_ij w_ij / |r_ij|^2 (phi clipped >= 0); with the corrective matrix
        (always on for this gradient) exact for linear fields on any arrangement, but not antisymmetric."""
        return self._pair_gradient(i, phi, -ti.max(phi[i], 0.0), False)

    @ti.func
    def _pair_gradient(self, i, phi: ti.template(), offset, shifted: ti.template()):
        """(d/n0) sum_j (phi_j + offset) r_ij w_ij / |r_ij|^2, phi_j clipped >= 0: offset = -phihat_i the
        standard gradient, +phi_i the CMPS sum, -phi_i the difference; ``shifted``: phi_j - P_j, P the smoothed
        background (gradient_background: smoothed)."""
        g = ti.Vector.zero(float, self.dim)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.in_pressure_field(j):
                rij = self.ps.pair_vector(i, j)
                r2 = rij.norm_sqr()
                w = weight(ti.sqrt(r2), self.re_n)
                f = w / ti.max(r2, TINY_DISTANCE * TINY_DISTANCE)   # 0 outside re: no branch on r (weight)
                if ti.static(shifted):
                    g += (ti.max(phi[j], 0.0) - self.bg_p[j] + offset) * rij * f
                else:
                    g += (ti.max(phi[j], 0.0) + offset) * rij * f
        return self.grad_coeff * g

    @ti.func
    def background_at(self, i, phi: ti.template()):
        """S(r_i) = sum_k W_ik phi_k / sum_k W_ik (Shepard, W = (1 - r^2/R^2)^2, R = re_lap, over the fluid/wall
        particles k within R, i itself included, phi clipped >= 0) and its gradient sum_k grad W_ik (phi_k - S_i) /
        sum_k W_ik divided by the lattice factor f (``background_lattice_factor``: exact for a linear field on the
        lattice); into bg_p and bg_grad the tapered P = F(S) and F'(S) grad S (``background_taper``)."""
        num = ti.max(phi[i], 0.0)
        den = 1.0
        dnum = ti.Vector.zero(float, self.dim)
        dden = ti.Vector.zero(float, self.dim)
        inv_r2 = 1.0 / (self.re_bg * self.re_bg)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.in_pressure_field(j):
                rij = self.ps.pair_vector(i, j)
                s2 = rij.norm_sqr() * inv_r2
                if s2 < 1.0:
                    w = (1.0 - s2) * (1.0 - s2)
                    dw = 4.0 * (1.0 - s2) * inv_r2 * rij   # d/dr_i of (1 - |r_j - r_i|^2/R^2)^2
                    pj = ti.max(phi[j], 0.0)
                    num += w * pj
                    den += w
                    dnum += dw * pj
                    dden += dw
        P = num / den
        F, dF = self.background_taper(P)
        if den < ti.static(BACKGROUND_SUPPORT) * self.bg_den0:   # truncated support (free surface, splash): the
            F = 0.0                                               # one-sided Shepard sum is not a smoothing there
            dF = 0.0
        self.bg_p[i] = F
        self.bg_grad[i] = dF * (dnum - P * dden) / (den * self.bg_factor)

    @ti.func
    def background_taper(self, u):
        """F(u) and F'(u): 0 below a rho |g| l0, u above b rho |g| l0 ((a, b) = BACKGROUND_TAPER), u smoothstep
        between: near the free surface (p small) the pair sum is the plain CMPS one, whose error 2 p_i sum r w / r^2
        is small there, while the smoothed background's is not (truncated neighbourhoods)."""
        a, b = ti.static(BACKGROUND_TAPER)
        F = u
        dF = 1.0
        if ti.static(self.bg_scale > 0.0):
            x = (u / self.bg_scale - a) / (b - a)
            if x <= 0.0:
                F = 0.0
                dF = 0.0
            elif x < 1.0:
                tau = x * x * (3.0 - 2.0 * x)
                F = u * tau
                dF = tau + u * 6.0 * x * (1.0 - x) / ((b - a) * self.bg_scale)
        return F, dF

    @ti.func
    def build_background(self, phi: ti.template()):
        """The smoothed background of phi (``gradient_background='smoothed'``) on every fluid/wall particle: fluid
        ``background_at``; wall rows P = F(p), their own pressure tapered (a Shepard sum there would miss the
        dummies, which carry no pressure)."""
        for i in range(self.ps.n):
            if self.moves_freely(i):
                self.background_at(i, phi)
            elif self.in_pressure_field(i):
                F, _ = self.background_taper(ti.max(phi[i], 0.0))
                self.bg_p[i] = F
                self.bg_grad[i] = ti.Vector.zero(float, self.dim)
            else:
                self.bg_p[i] = 0.0
                self.bg_grad[i] = ti.Vector.zero(float, self.dim)

    @ti.func
    def correction_matrix(self, i):
        """GC (Khayyer & Gotoh 2011): C_i = [(d/n0) sum_j w_ij r_ij r_ij^T / |r_ij|^2]^-1 over the gradient's
        neighbours, the identity on the full lattice; a near-singular sum (free surface, det < 0.25 of the
        lattice's 1) keeps the identity."""
        m = ti.Matrix.zero(float, self.dim, self.dim)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.in_pressure_field(j):
                rij = self.ps.pair_vector(i, j)
                r2 = rij.norm_sqr()
                w = weight(ti.sqrt(r2), self.re_n)
                if w > 0.0:
                    m += rij.outer_product(rij) * (w / r2)
        m *= self.grad_coeff
        c = ti.Matrix.identity(float, self.dim)
        if m.determinant() > 0.25:
            c = m.inverse()
        return c

    @ti.func
    def pressure_gradient(self, i, phi: ti.template(), phi_hat: ti.template()):
        g = ti.Vector.zero(float, self.dim)
        if ti.static(self.cmps_gradient):
            g = self.gradient_cmps(i, phi, phi_hat)
        elif ti.static(self.consistent_gradient):
            g = self.gradient_consistent(i, phi)
        else:
            g = self.gradient_standard(i, phi, phi_hat)
        if ti.static(self.gradient_correction):
            g = self.correction_matrix(i) @ g
        return g

    @ti.func
    def surface_pair_terms(self, sums: ti.template(), rij, r, w):
        """Neighbour j's share of the second surface test (``surface_detection``), w = w_ij at re_lap: 'count'
        counts r_ij < re_lap, 'asymmetry' adds r_ij w_ij / |r_ij| to a and counts w_ij > 0."""
        if ti.static(self.surface_detection == "count"):
            if r < self.re_lap:
                sums.count += 1
        elif ti.static(self.surface_detection == "asymmetry"):
            if w > 0.0:
                sums.asym += rij * (w / r)
                sums.count += 1

    @ti.func
    def sparse_neighbourhood(self, sums):
        """Second surface test for a particle with n* < beta n0 (``surface_detection``): 'count' (Lee et al.
        2011): fewer than COUNT_FRACTION of the lattice's neighbours within re_lap; 'asymmetry' (Khayyer,
        Gotoh & Shao 2009): |sum_j (r_ij/r) w_ij| / n0 (re_lap) above ASYMMETRY_FRACTION of a flat surface's.
        ``sums``: the row's ``surface_pair_terms``."""
        sparse = 1
        if ti.static(self.surface_detection == "count"):
            sparse = sums.count < COUNT_FRACTION * self.count0
        elif ti.static(self.surface_detection == "asymmetry"):
            # a sparse but balanced cloud (a splash drop) has a small |a| too: half the neighbours is the floor
            sparse = sums.asym.norm() > ASYMMETRY_FRACTION * self.asym_flat * self.n0_lap \
                or sums.count < 0.5 * self.count0
        return sparse

    @ti.func
    def extrapolated_wall_pressure(self, i):
        """Adami, Hu & Adams (2012) in MPS form: p_w = sum_f w_wf (p_f + rho_f g.(r_w - r_f)) / sum_f w_wf over
        the free-moving neighbours f within re_lap (dp/dn = rho g.n; walls do not accelerate); 0 without one."""
        num = 0.0
        den = 0.0
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.moves_freely(j):
                rjw = -self.ps.pair_vector(i, j)
                w = weight(rjw.norm(), self.re_lap)
                num += w * (self.ps.pressure[j] + self.density_of(j) * self.gravity.dot(rjw))
                den += w
        p = 0.0
        if den > 0.0:
            p = num / den
        return p

    # ------------------------------------------------------------------------------------------
    # The step
    # ------------------------------------------------------------------------------------------
    @ti.func
    def turbulent_viscous_term(self, i):
        """Eq. (3) with the pair viscosity nu + nu_t,ij: (2d/(lambda n0)) sum_j (nu + nu_t,ij) (u_j - u_i) w_ij over
        fluid and wall neighbours, nu_t,ij the mean of nu_t(y_i) and nu_t(y_j) (a wall neighbour: nu_t(y_i))
        [m/s^2]; the molecular and the eddy diffusion in one neighbour walk."""
        acc = self.ps.vel[i] * 0.0
        nu_i = self.turbulence.eddy_viscosity_at(self.ps.pos[i][1])
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.in_pressure_field(j):
                nu_j = nu_i
                if self.moves_freely(j):
                    nu_j = self.turbulence.eddy_viscosity_at(self.ps.pos[j][1])
                w = weight(self.ps.pair_vector(i, j).norm(), self.re_lap)
                acc += ((self.nu + 0.5 * (nu_i + nu_j)) * w) * (self.ps.vel[j] - self.ps.vel[i])
        return self.lap_coeff * acc

    @ti.kernel
    def predict(self, dt: float):
        """Explicit part: u* = u + dt (nu lap(u) + g), r* = r + dt u* (walls move with their own velocity); with the
        turbulence closure the viscous term takes the pair viscosity nu + nu_t,ij (taichi_mps/fluid/turbulence.py)."""
        for i in range(self.ps.n):
            if self.moves_freely(i):
                acc = self.gravity
                if ti.static(self.turbulent):
                    scale = 1.0
                    if ti.static(self.variable_density):
                        scale = self.rho / self.density[i]   # (mu_l + rho_l nu_t) / rho_i
                    acc += scale * self.turbulent_viscous_term(i)
                else:
                    nu = self.nu
                    if ti.static(self.variable_density):
                        nu = self.nu * self.rho / self.density[i]   # mu_l / rho_i
                    acc = nu * self.laplacian(i, self.ps.vel) + self.gravity
                self.vel_star[i] = self.ps.vel[i] + dt * acc
            else:
                self.vel_star[i] = self.ps.vel[i]
        for i in range(self.ps.n):
            if self.ps.type[i] != GHOST:
                self.ps.pos[i] += dt * self.vel_star[i]   # walls move with their own velocity (gates)

    @ti.func
    def pushes_apart(self, i, j):
        """Pair (i, j) takes part in the particle collision and in DS: j in the pressure field, and not two solid
        particles (the DEM handles body contact)."""
        return self.in_pressure_field(j) and not (self.ps.type[i] == SOLID and self.ps.type[j] == SOLID)

    @ti.func
    def pair_share(self, i, j):
        """i's share of a pair's relative-velocity change, m_j / (m_i + m_j) with m = rho l0^d (1 against a wall:
        infinitely heavy)."""
        share = 1.0
        if self.moves_freely(j):
            share = 0.5
            if ti.static(self.variable_density):
                share = self.density[j] / (self.density[i] + self.density[j])
        return share

    @ti.kernel
    def particle_collision(self, dt: float):
        """Pairs closer than collision_distance that approach exchange momentum with restitution e
        (masses rho_i l0^d; walls count as infinitely heavy; two solid particles never collide: the DEM
        handles body contact). Only compiled when mps.collision.enabled."""
        for i in range(self.ps.n):
            dv = ti.Vector.zero(float, self.dim)
            if self.moves_freely(i):
                for k in range(self.ps.neighbour_count[i]):
                    j = self.ps.neighbours[i, k]
                    if self.pushes_apart(i, j):
                        rij = self.ps.pair_vector(i, j)
                        r = rij.norm()
                        if 0.0 < r < self.collision_distance:
                            e = rij / r
                            approach = (self.vel_star[i] - self.vel_star[j]).dot(e)
                            if approach > 0.0:
                                dv -= (1.0 + self.collision_restitution) * self.pair_share(i, j) * approach * e
            self.velocity_change[i] = dv
        for i in range(self.ps.n):
            if self.moves_freely(i):
                self.vel_star[i] += self.velocity_change[i]
                self.ps.pos[i] += dt * self.velocity_change[i]

    @ti.func
    def ppe_row_sums(self, i, rate_row, surface_candidate):
        """One walk over the neighbours of PPE row i, |r_ij| computed once: the HS rate sum_j (re/r^3) r_ij . u*_ij
        (Khayyer & Gotoh 2009; only where ``rate_row``, the rows whose source uses it), the second surface test's
        sums (only for a ``surface_candidate``, n* < beta n0) and the tentative eq. (3) coefficients coeff[i, k]
        (0 for neighbours outside the pressure field; ``mask_dirichlet_neighbours`` drops the surface ones once
        every row is classified).

        n*_i stays in its own loop (``number_density_at``): LLVM vectorises that plain sum (fast math
        reassociates it into 8 partial sums), cheaply, and only that loop shape reproduces its rounding. Without
        ``rate_in_row_walk`` the rate is left to ``ppe_source``."""
        sums = self.row_sums(rate=0.0, asym=ti.Vector.zero(float, self.dim), count=0)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            rij = self.ps.pair_vector(i, j)
            r = rij.norm()
            if ti.static(self.rate_in_row_walk):
                if rate_row:
                    sums.rate -= self.rate_pair_share(i, j, rij, r, self.vel_star)
            w = weight(r, self.re_lap)
            if surface_candidate:
                self.surface_pair_terms(sums, rij, r, w)
            c = 0.0
            if self.in_pressure_field(j):
                c = self.laplacian_pair_coefficient(i, j, w)
            self.coeff[i, k] = c
        return sums

    @ti.func
    def ppe_source(self, i, t, n_star, rate_sum, dt):
        """b_i = -lap p of an inside row. cmps-hs: lap p = -(rho/(n0 dt)) Dn/Dt - c (rho/dt^2)(n*-n0)/n0 (HS
        source, Khayyer & Gotoh 2009, with the density_correction term; the rate only in fluid rows unless
        ``wall_source``), or ECS (Khayyer & Gotoh 2011); standard: gamma (rho/dt^2)(n*-n0)/n0."""
        b = 0.0
        compress = (n_star - self.n0) / self.n0
        if ti.static(self.hs_source):
            rate = 0.0
            if ti.static(self.wall_source) or t != WALL:
                if ti.static(self.rate_in_row_walk):
                    rate = self.hs_scale * rate_sum
                else:
                    rate = self.hs_scale * self.number_density_rate(i, self.vel_star)
            if ti.static(self.ecs):
                # ECS (Khayyer & Gotoh 2011): |(n-n0)/n0| (rho/(n0 dt)) Dn/Dt
                #   + |(dt/n0) Dn/Dt| (rho/dt^2)(n-n0)/n0, at n*, u* (the paper: time level k)
                b = self.rho / (self.n0 * dt) * rate * (1.0 + ti.abs(compress)) \
                    + ti.abs(dt * rate / self.n0) * self.rho / (dt * dt) * compress
            else:
                b = self.rho / (self.n0 * dt) * rate \
                    + self.density_correction * self.rho / (dt * dt) * compress
        else:
            b = self.relaxation * self.rho / (dt * dt) * compress
        return b

    @ti.func
    def mask_dirichlet_neighbours(self, i):
        """Eq. (3) row i from its tentative coefficients: A_ii = sum_j coeff_ij over every pressure-field
        neighbour; a neighbour outside the system (surface, p = 0; with ``wall_extrapolate`` a wall, p known)
        leaves the row (coeff 0) and its known c p_j moves to the right-hand side. Returns A_ii."""
        diag = 0.0
        known = 0.0   # Dirichlet wall values moved to the right-hand side
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            c = self.coeff[i, k]
            diag += c
            if not self.in_system[j]:
                if ti.static(self.wall_extrapolate):
                    if self.ps.type[j] == WALL:
                        known += c * self.ps.pressure[j]   # last extrapolated wall pressure
                self.coeff[i, k] = 0.0   # Dirichlet neighbour: p_j = 0 moves nothing to the right-hand side
        if ti.static(self.wall_extrapolate):
            self.source[i] += known
        return diag

    @ti.kernel
    def assemble_ppe(self, dt: float):
        """Source and matrix of the PPE  A p = b  with A = -lap (eq. 3), rows for fluid/wall particles
        that are not on the free surface (n* < beta n0 gets the Dirichlet condition p = 0). Two passes: n* and
        one neighbour walk per PPE row (``ppe_row_sums``), then, with every row classified, the Dirichlet masks
        (``mask_dirichlet_neighbours``)."""
        for i in range(self.ps.n):
            t = self.ps.type[i]
            n_star = 0.0
            b = 0.0
            inside = 0
            surface = 0
            # n* at three call sites, as before the fusion: LLVM vectorises each copy of the sum on its own, and
            # with f32 two copies can round differently (measured: one dummy particle's n*, last bit)
            if ti.static(self.wall_extrapolate) and t == WALL:
                n_star = self.number_density_at(i)   # Dirichlet row: p from the fluid (correct)
            elif self.in_pressure_field(i):
                n_star = self.number_density_at(i)
                candidate = n_star < self.beta * self.n0   # free surface if the second test agrees
                sums = self.ppe_row_sums(i, ti.static(self.wall_source) or t != WALL, candidate)
                if candidate and self.sparse_neighbourhood(sums):
                    surface = 1
                else:
                    inside = 1
                    b = self.ppe_source(i, t, n_star, sums.rate, dt)
            elif t == DUMMY:
                n_star = self.number_density_at(i)
            self.number_density[i] = n_star
            self.is_surface[i] = surface
            self.in_system[i] = inside
            self.source[i] = b
        for i in range(self.ps.n):
            diag = 1.0
            if self.in_system[i]:
                diag = self.mask_dirichlet_neighbours(i)
            self.diag[i] = diag

    @ti.func
    def ppe_row_product(self, i, x: ti.template()):
        """(A x)_i for the assembled PPE row i: A_ii = diag_i, A_ij = -coeff[i, k] for the k-th neighbour."""
        s = self.diag[i] * x[i]
        for k in range(self.ps.neighbour_count[i]):
            s -= self.coeff[i, k] * x[self.ps.neighbours[i, k]]
        return s

    @ti.kernel
    def correct(self, dt: float):
        """u = u* - (dt/rho_i) grad(p) (CMPS or standard gradient), r = r* + dt (u - u*)."""
        if ti.static(self.wall_extrapolate):   # wall/dummy pressure from the fresh fluid pressure
            for i in range(self.ps.n):   # reads fluid rows only, writes wall/dummy rows: one pass
                t = self.ps.type[i]
                if t == WALL or t == DUMMY:
                    self.ps.pressure[i] = self.extrapolated_wall_pressure(i)
        if ti.static(self.bg_smoothed):   # after the wall extrapolation: P reads wall pressures
            self.build_background(self.ps.pressure)
        self.max_speed_sq[None] = 0.0
        for i in range(self.ps.n):
            if self.moves_freely(i):
                if ti.static(not self.cmps_gradient and not self.consistent_gradient):
                    # phat_i of the standard gradient, in the same task (only i's own phat enters its gradient)
                    self.p_hat[i] = self.local_minimum(i, self.ps.pressure)
                u = self.vel_star[i] - dt / self.density_of(i) * self.pressure_gradient(i, self.ps.pressure, self.p_hat)
                self.ps.vel[i] = u
            elif self.ps.type[i] != GHOST:
                self.ps.vel[i] = self.vel_star[i]
        for i in range(self.ps.n):
            if self.moves_freely(i):
                self.ps.pos[i] += dt * (self.ps.vel[i] - self.vel_star[i])
                v2 = self.ps.vel[i].norm_sqr()
                if ti.math.isnan(v2):   # atomic_max would skip a NaN: count it as infinitely fast
                    v2 = ti.math.inf
                ti.atomic_max(self.max_speed_sq[None], v2)

    @ti.kernel
    def damp_velocity(self, factor: float):
        """u *= factor for the freely moving particles (dynamic relaxation of a settling period)."""
        for i in range(self.ps.n):
            if self.moves_freely(i):
                self.ps.vel[i] *= factor

    @ti.kernel
    def dynamic_stabilization(self, dt: float):
        """Dynamic Stabilization (DS) after Tsuruta, Khayyer & Gotoh (2013, Comput. Fluids 82), in our own form (the
        paper's idea; its exact weighting was not at hand): after the projection, each pair closer than
        d_s = distance l0 gets the relative velocity that restores d_s in one step, shared by mass and weighted by the
        gradient kernel, du_i = -s (d/n0) sum_{r_ij < d_s} m_j/(m_i + m_j) (d_s - r_ij)/dt
        e_ij w_ij (walls infinitely heavy: share 1; two solid particles never: the DEM holds them). Equal and
        opposite between moving particles (momentum conserved); r_i += dt du_i. Only compiled when
        mps.stabilization.enabled."""
        for i in range(self.ps.n):
            dv = ti.Vector.zero(float, self.dim)
            if self.moves_freely(i):
                for k in range(self.ps.neighbour_count[i]):
                    j = self.ps.neighbours[i, k]
                    if self.pushes_apart(i, j):
                        rij = self.ps.pair_vector(i, j)
                        r = rij.norm()
                        if 0.0 < r < self.ds_distance:
                            dv -= (self.pair_share(i, j) * (self.ds_distance - r) / dt * weight(r, self.re_n) / r) * rij
            self.velocity_change[i] = self.ds_strength * dv
        for i in range(self.ps.n):
            if self.moves_freely(i):
                self.ps.vel[i] += self.velocity_change[i]
                self.ps.pos[i] += dt * self.velocity_change[i]

    @ti.func
    def concentration_gradient(self, i):
        """(d/n0) sum_j r_ij w_ij / |r_ij|^2 over every non-ghost neighbour (dummies too): the CMPS gradient of a
        uniform field, 0 on the lattice; the direction of the denser side."""
        g = ti.Vector.zero(float, self.dim)
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            rij = self.ps.pair_vector(i, j)
            r2 = rij.norm_sqr()
            g += rij * (weight(ti.sqrt(r2), self.re_n) / ti.max(r2, TINY_DISTANCE * TINY_DISTANCE))
        return self.grad_coeff * g

    @ti.func
    def near_surface(self, i):
        """i or a neighbour within re is on the free surface (its support is truncated)."""
        near = self.is_surface[i]
        for k in range(self.ps.neighbour_count[i]):
            j = self.ps.neighbours[i, k]
            if self.is_surface[j] and self.ps.pair_vector(i, j).norm_sqr() < self.re_n * self.re_n:
                near = 1
        return near

    @ti.kernel
    def shift_particles(self):
        """Particle shifting (Lind et al. 2012, Fickian form with the MPS kernel): dr_i = -A l0^2 grad C_i, capped
        at max_shift l0; at and under the free surface only its tangential part (normal -grad C); the velocity
        carried to the new position to first order, u_i += (dr_i . grad) u_i."""
        for i in range(self.ps.n):
            dr = ti.Vector.zero(float, self.dim)
            if self.ps.type[i] == FLUID:
                gc = self.concentration_gradient(i)
                dr = -self.shift_coeff * gc
                if self.near_surface(i):
                    nrm = gc / ti.max(gc.norm(), 1e-30)
                    dr -= dr.dot(nrm) * nrm
                m = dr.norm()
                if m > self.shift_cap:
                    dr *= self.shift_cap / m
            self.shift[i] = dr
        for i in range(self.ps.n):
            u = self.ps.vel[i]
            if self.ps.type[i] == FLUID:
                du = ti.Vector.zero(float, self.dim)
                for k in range(self.ps.neighbour_count[i]):
                    j = self.ps.neighbours[i, k]
                    if self.moves_freely(j):
                        rij = self.ps.pair_vector(i, j)
                        r2 = rij.norm_sqr()
                        f = weight(ti.sqrt(r2), self.re_n) / ti.max(r2, TINY_DISTANCE * TINY_DISTANCE)
                        du += (self.ps.vel[j] - self.ps.vel[i]) * (rij.dot(self.shift[i]) * f)
                u += self.grad_coeff * du
            self.shift_vel[i] = u
        for i in range(self.ps.n):
            if self.ps.type[i] == FLUID:
                self.ps.pos[i] += self.shift[i]
                self.ps.vel[i] = self.shift_vel[i]

    @ti.kernel
    def diagnostics(self, floor_band: float) -> ti.types.vector(8, float):
        """Serial (deterministic) sums over fluid: [count, sum v^2/2, sum g y, front x, sum p, max p, max |v|, 0]."""
        out = ti.Vector.zero(float, 8)
        out[3] = -1.0e30
        out[5] = -1.0e30
        g = self.gravity.norm()
        ti.loop_config(serialize=True)
        for i in range(self.ps.n):
            if self.ps.type[i] == FLUID:
                x = self.ps.pos[i]
                v2 = self.ps.vel[i].norm_sqr()
                out[0] += 1.0
                out[1] += 0.5 * v2
                out[2] += g * x[self.dim - 1]
                if x[self.dim - 1] < floor_band:
                    out[3] = ti.max(out[3], x[0])
                out[4] += self.ps.pressure[i]
                out[5] = ti.max(out[5], self.ps.pressure[i])
                out[6] = ti.max(out[6], v2)
        out[6] = ti.sqrt(out[6])
        return out

    # test/analysis helpers ---------------------------------------------------------------------
    @ti.kernel
    def eval_gradient(self, phi: ti.template(), out: ti.template()):
        for i in range(self.ps.n):
            self.p_hat[i] = self.local_minimum(i, phi)
        if ti.static(self.bg_smoothed):
            self.build_background(phi)
        for i in range(self.ps.n):
            out[i] = self.pressure_gradient(i, phi, self.p_hat)

    @ti.kernel
    def eval_laplacian(self, phi: ti.template(), out: ti.template()):
        for i in range(self.ps.n):
            out[i] = self.laplacian(i, phi)

    @ti.kernel
    def eval_number_density(self, vel: ti.template(), n_out: ti.template(), rate_out: ti.template()):
        for i in range(self.ps.n):
            n_out[i] = self.number_density_at(i)
            rate_out[i] = self.number_density_rate(i, vel)

    @ti.kernel
    def set_wall_motion(self, start: ti.i32, end: ti.i32, velocity: ti.types.vector(2, float), remove: ti.i32):
        """Prescribe the velocity of wall/dummy particles [start, end) (a gate), or remove them."""
        for i in range(start, end):
            if self.ps.type[i] != GHOST:
                if remove:
                    self.ps.type[i] = GHOST
                    self.ps.vel[i] = ti.Vector.zero(float, self.dim)
                    self.ps.pressure[i] = 0.0
                else:
                    self.ps.vel[i] = velocity
