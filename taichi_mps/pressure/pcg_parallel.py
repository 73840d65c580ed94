"""PCG on the GPU path: CG on the particle-indexed fields, one kernel per iteration, all loops parallel.

Preconditioned with

* ``preconditioner='mic'`` (the default; MIC(0)'s sweeps are sequential, so this is its parallel stand-in): one
  symmetric SOR sweep (SSOR, omega = SGS_OMEGA, M = (D/w + L) (D/w)^-1 (D/w + U) up to a factor, Saad, "Iterative
  methods for sparse linear systems", 2nd ed., sec. 10.2; omega = 1 is symmetric Gauss-Seidel) in a multicolour
  block order: the search cells are coloured by the parity of their indices (4 colours in 2D, 8 in 3D); two cells
  of one colour are at least one cell (= the search radius) apart, so no PPE row of one couples to a row of the
  other, and all cells of a colour are swept in parallel, the particles of a cell in list order (forward: colours
  0 .. 2^d - 1; backward: the exact reverse). That is Gauss-Seidel in one fixed global order, so M is symmetric
  positive definite and CG stays CG;
* ``preconditioner='jacobi'``: z = r / A_ii.

A device-side flag (``scalars[DONE]``) turns the iterations after convergence into no-ops, so the host launches a
batch (the last solve's count + 2, then 8 at a time) and reads the scalars once per batch: usually one host read
per solve. Convergence test as on the CPU path: |b - A p| <= tolerance |b|.
"""
import numpy as np
import taichi as ti

ITERATIONS, DONE = 4, 5   # slots of ParallelPCG.scalars
# over-relaxation of the multicolour SSOR sweeps: PCG iterations to 1e-8 on the dam break (one captured system
# after 30 steps, 9003 particles): Jacobi 187, omega = 1.0: 91, 1.2: 82, 1.4: 80, 1.6: 87 (MIC(0) on the serial
# path: 37); at 3940 particles 113 / 55 / 50 / 49 / 53 (24)
SGS_OMEGA = 1.4


@ti.data_oriented
class ParallelPCG:
    """Preconditioned CG for the PPE on the GPU path (module doc): multicolour SSOR by default."""

    def __init__(self, fluid, tolerance: float, max_iterations: int, warm_start: bool = True,
                 preconditioner: str = "mic", sgs_omega: float = SGS_OMEGA):
        self.f = fluid
        self.ps = fluid.ps
        n = self.ps.n
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.warm_start = warm_start
        self.serial = False
        self.r = ti.field(float, n)
        self.z = ti.field(float, n)
        self.p = ti.field(float, n)
        self.Ap = ti.field(float, n)
        self.scalars = ti.field(float, 6)   # rz, |b|^2, |r|^2, pAp, iterations, done
        self.sgs = preconditioner == "mic"   # MIC(0) asked: its parallel counterpart, multicolour SSOR
        self.preconditioner = "multicolour-sgs" if self.sgs else "jacobi"
        self.sgs_omega = float(sgs_omega)
        g = self.ps.grid_shape   # multicolour SGS: (parity, cells per axis, cells) of each colour
        self.colours = []
        for colour in range(2 ** self.ps.dim):
            par = [(colour >> d) & 1 for d in range(self.ps.dim)]
            half = [(g[d] - par[d] + 1) // 2 for d in range(self.ps.dim)]
            self.colours.append((par, half, int(np.prod(half))))
        self.iterations = 0
        self.residual = 0.0

    @ti.func
    def _par_precondition(self):
        """z = M^-1 r on the particle-indexed fields (rows outside the system: z = 0, as r = 0 there)."""
        done = self.scalars[DONE]
        if ti.static(self.sgs):
            for i in range(self.ps.n):
                if done == 0.0:
                    self.z[i] = 0.0
            for colour in ti.static(range(2 ** self.ps.dim)):   # forward sweep
                self._sgs_sweep(colour, True, done)
            for colour in ti.static(list(reversed(range(2 ** self.ps.dim)))):   # backward: the reverse order
                self._sgs_sweep(colour, False, done)
        else:
            for i in range(self.ps.n):
                if done == 0.0:
                    z = 0.0
                    if self.f.in_system[i]:
                        z = self.r[i] / self.f.diag[i]
                    self.z[i] = z

    @ti.func
    def _sgs_sweep(self, colour: ti.template(), forward: ti.template(), done):
        """Gauss-Seidel over the cells of one colour (parallel over cells, serial in a cell):
        z_i = (r_i + sum_k coeff_ik z_j) / A_ii with the current z (A_ij = -coeff_ik)."""
        dim = ti.static(self.ps.dim)
        par = ti.static(self.colours[colour][0])   # index parity of this colour's cells
        half = ti.static(self.colours[colour][1])  # their number along each axis
        for t in range(self.colours[colour][2]):
            rem = t
            k = 0
            for d in ti.static(range(dim)):   # t -> cell (2 t_d + parity_d), flattened as ParticleSystem.flat
                k += (2 * (rem % half[d]) + par[d]) * self.ps.cell_stride[d]
                rem //= half[d]
            if done == 0.0:
                a, b = self.ps.cell_start[k], self.ps.cell_start[k + 1]
                for qq in range(b - a):
                    q = a + qq
                    if ti.static(not forward):
                        q = b - 1 - qq
                    i = self.ps.cell_particles[q]
                    if self.f.in_system[i]:
                        s = self.r[i]
                        for e in range(self.ps.neighbour_count[i]):
                            s += self.f.coeff[i, e] * self.z[self.ps.neighbours[i, e]]
                        if ti.static(self.sgs_omega == 1.0):
                            self.z[i] = s / self.f.diag[i]
                        else:
                            self.z[i] = (1.0 - self.sgs_omega) * self.z[i] + self.sgs_omega * s / self.f.diag[i]

    @ti.kernel
    def _par_init(self, warm: ti.i32, tol: float):
        x = ti.static(self.ps.pressure)
        for k in range(6):
            self.scalars[k] = 0.0
        for i in range(self.ps.n):
            if not self.f.in_system[i] or not warm:
                x[i] = 0.0
        for i in range(self.ps.n):
            r = 0.0
            if self.f.in_system[i]:
                r = self.f.source[i] - self.f.ppe_row_product(i, x)
                self.scalars[1] += self.f.source[i] ** 2
            self.r[i] = r
            self.scalars[2] += r * r
        self._par_precondition()
        for i in range(self.ps.n):
            self.p[i] = self.z[i]
            self.scalars[0] += self.r[i] * self.z[i]
        if self.scalars[1] <= 0.0 or self.scalars[2] <= tol * tol * self.scalars[1]:
            self.scalars[DONE] = 1.0

    @ti.kernel
    def _par_iterate(self, tol: float):
        """One PCG iteration; a no-op once scalars[DONE] is set (the test is the serial path's)."""
        x = ti.static(self.ps.pressure)
        done = self.scalars[DONE]
        if done == 0.0:
            self.scalars[3] = 0.0
        for i in range(self.ps.n):
            if done == 0.0:
                s = 0.0
                if self.f.in_system[i]:
                    s = self.f.ppe_row_product(i, self.p)
                self.Ap[i] = s
                self.scalars[3] += self.p[i] * s
        alpha = 0.0
        if done == 0.0:
            alpha = self.scalars[0] / self.scalars[3]
            self.scalars[2] = 0.0
        for i in range(self.ps.n):
            if done == 0.0:
                x[i] += alpha * self.p[i]
                self.r[i] -= alpha * self.Ap[i]
                self.scalars[2] += self.r[i] * self.r[i]
        if done == 0.0:
            self.scalars[ITERATIONS] += 1.0
            if self.scalars[2] <= tol * tol * self.scalars[1]:
                self.scalars[DONE] = 1.0
        self._par_precondition()   # reads the flag again: skipped after convergence
        done = self.scalars[DONE]
        rz_old = self.scalars[0]
        if done == 0.0:
            self.scalars[0] = 0.0
        for i in range(self.ps.n):
            if done == 0.0:
                self.scalars[0] += self.r[i] * self.z[i]
        beta = 0.0
        if done == 0.0:
            beta = self.scalars[0] / rz_old
        for i in range(self.ps.n):
            if done == 0.0:
                self.p[i] = self.z[i] + beta * self.p[i]

    def _solve_parallel(self, tol: float):
        self._par_init(int(self.warm_start), tol)
        batch = self.iterations + 2   # the warm-started count changes little from step to step
        launched = 0
        while True:
            k = min(batch, self.max_iterations - launched)
            for _ in range(k):
                self._par_iterate(tol)
            launched += k
            s = self.scalars.to_numpy()   # the one host read of a solve that converges within the batch
            if s[DONE] or launched >= self.max_iterations:
                break
            batch = 8
        it, bb, rr = int(s[ITERATIONS]), s[1], s[2]
        return it, (float(np.sqrt(rr / bb)) if bb > 0 else 0.0)

    def reordered(self):
        """The particles were permuted (ParticleSystem.reorder_fluid): nothing kept depends on their order."""

    def solve(self) -> tuple[int, float]:
        self.iterations, self.residual = self._solve_parallel(self.tolerance)
        return self.iterations, self.residual
