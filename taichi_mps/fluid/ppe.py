"""Pressure Poisson equation solvers for  A p = b  assembled by ``MPSFluid.assemble_ppe``.

A is symmetric positive definite on the rows in the system: A_ii = diag_i, A_ij = -coeff[i, k] for the
k-th neighbour j. Rows outside the system hold p = 0.

* ``pcg``: conjugate gradients on persistent fields, preconditioned with MIC(0) on the CPU (Jacobi on request),
  warm-started from the last pressure. MIC(0) runs in Eisenstat's form (``_solve_eisenstat``: two triangular
  sweeps per iteration and no product with A; 1.24-1.31x faster per solve at 5k-20k particles, same
  iterations +1, ``tools/ppe_study.py --forms``). On the CPU the whole solve is one kernel: at the sizes we run, a kernel
  launch with a parallel loop (~100 us) costs more than a full matrix-vector product on one core, and the
  fixed summation order makes the result bit-reproducible. With ``workers`` 2 (auto: from TWO_DOMAIN_MIN_PARTICLES
  on 2+ threads) the order has two domains and a separator and the kernel runs on two cores, meeting at spin
  barriers (two_domain.py); otherwise its loops are serial. On GPUs (the parallel path, ``serial=False``) each
  iteration is one kernel of parallel loops, preconditioned with a multicolour SSOR (symmetric Gauss-Seidel) sweep
  on the search-cell grid (the parallel stand-in for MIC(0); Jacobi on request).
* ``direct``: Taichi's sparse Cholesky (Eigen LLT) on a freshly built matrix; the reference solution.
* ``amg``: CG preconditioned with one V(1,1)-cycle of smoothed-aggregation algebraic multigrid (pyamg,
  Vanek, Mandel & Brezina 1996) on the host; the hierarchy is rebuilt every ``amg_rebuild_every`` steps and
  used as a fixed SPD preconditioner in between. Optional extra ``amg`` (pyamg, scipy).
* ``auto``: ``pcg``, with subdomain deflation (deflation.py) from ``DEFLATION_MIN_PARTICLES`` (30k) particles
  on the CPU: deflated MIC(0)-PCG beats ``amg`` at every size measured, 150k and 300k included
  (tools/ppe_study.py --race, docs/performance.md).

Convergence test: |b - A p| <= tolerance |b| (2-norms over the rows in the system).
"""

import logging
import time

import numpy as np
import taichi as ti

from ..backend import numpy_float
from .deflation import BlockDeflation
from .two_domain import KernelChoice, TwoDomainSolve
from .wide import wide, zero

log = logging.getLogger(__name__)

ITERATIONS, DONE = 4, 5   # slots of PCGSolver.scalars on the parallel path
# over-relaxation of the parallel path's multicolour SSOR sweeps: PCG iterations to 1e-8 on the dam break
# (tools/ppe_study.py-style capture, one system after 30 steps, 9003 particles): Jacobi 187, omega = 1.0: 91,
# 1.2: 82, 1.4: 80, 1.6: 87 (MIC(0) on the serial path: 37); at 3940 particles 113 / 55 / 50 / 49 / 53 (24)
SGS_OMEGA = 1.4

@ti.data_oriented
class PCGSolver:
    """Preconditioned CG for the PPE.

    Serial path (CPU): the rows are copied into a CSR matrix in elimination order (a counting sort on
    l0-sized cells, rows of cells bottom to top: neighbours sit close in memory and the order is
    spatially coherent), split per row into the entries before and after the diagonal. CG vectors are in that
    order; MIC(0) sweeps run over the split rows without index lookups.
    Parallel path (GPU): CG on the particle-indexed fields, preconditioned with

    * ``preconditioner='mic'`` (the default): one symmetric SOR sweep (SSOR, omega = SGS_OMEGA,
      M = (D/w + L) (D/w)^-1 (D/w + U) up to a factor, Saad, "Iterative methods for sparse linear systems",
      2nd ed., sec. 10.2; omega = 1 is symmetric Gauss-Seidel) in a
      multicolour block order: the search cells are coloured by the parity of their indices (4 colours in 2D,
      8 in 3D); two cells of one colour are at least one cell (= the search radius) apart, so no PPE row of
      one couples to a row of the other, and all cells of a colour are swept in parallel, the particles of a
      cell in list order (forward: colours 0 .. 2^d - 1; backward: the exact reverse). That is Gauss-Seidel in
      one fixed global order, so M is symmetric positive definite and CG stays CG;
    * ``preconditioner='jacobi'``: z = r / A_ii.

    Each iteration is one kernel; a device-side flag (``scalars[DONE]``) turns the iterations after
    convergence into no-ops, so the host launches a batch (the last solve's count + 2, then 8 at a time)
    and reads the scalars once per batch: usually one host read per solve.
    """

    def __init__(self, fluid, tolerance: float, max_iterations: int, warm_start: bool = True,
                 serial: bool = True, preconditioner: str = "mic", mic_tau: float = 0.995, eisenstat: bool = True,
                 sgs_omega: float = SGS_OMEGA, deflation_block: int = 0, workers: int = 1):
        self.f = fluid
        self.ps = fluid.ps
        n = self.ps.n
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.warm_start = warm_start
        self.serial = serial
        # the serial (CPU) path keeps its vectors in f64 at either precision: with backend.precision f32 only the
        # matrix and the preconditioner are f32 (wide.py)
        vec = ti.f64 if serial else float
        self.narrow = ti.lang.impl.current_cfg().default_fp == ti.f32   # f32 matrix (backend.precision f32)
        self.r = ti.field(vec, n)
        self.z = ti.field(vec, n)
        self.p = ti.field(vec, n)
        self.Ap = ti.field(vec, n)
        self.scalars = ti.field(float, 6)   # rz, |b|^2, |r|^2, pAp, iterations, done (parallel variant)
        self.mic = preconditioner == "mic" and serial   # MIC(0) sweeps are sequential: serial path only
        self.sgs = preconditioner == "mic" and not serial   # its parallel counterpart: multicolour SGS
        self.preconditioner = "mic" if self.mic else "multicolour-sgs" if self.sgs else "jacobi"
        self.mic_tau = float(mic_tau)
        self.eisenstat = bool(eisenstat) and self.mic    # MIC(0)-PCG in Eisenstat's form (_solve_eisenstat)
        self.true_residual_checks = 0                    # Eisenstat form: |b - A p| evaluations in the last solve
        self.deflate = self.eisenstat and int(deflation_block) > 0   # subdomain deflation (deflation.py)
        self.sgs_omega = float(sgs_omega)
        g = self.ps.grid_shape   # multicolour SGS: (parity, cells per axis, cells) of each colour
        self.colours = []
        for colour in range(2 ** self.ps.dim):
            par = [(colour >> d) & 1 for d in range(self.ps.dim)]
            half = [(g[d] - par[d] + 1) // 2 for d in range(self.ps.dim)]
            self.colours.append((par, half, int(np.prod(half))))
        if serial:
            nnz = n * self.ps.max_neighbours
            self.x = ti.field(vec, n)
            self.b = ti.field(vec, n)
            self.d = ti.field(float, n)        # A_qq
            self.pdiag = ti.field(vec, n)      # preconditioner diagonal (f32 matrix: 1 / pinv, see factor_rows)
            self.pinv = ti.field(float, n)     # 1 / pdiag: a multiply, not a divide, on the sweeps' critical path
            self.upper_sum = ti.field(float, n)
            # a row's strict lower part is [row_start, row_mid), its strict upper part [row_upper, row_end): each
            # range of rows (gather_rows) stores the lower parts from its start up and the upper parts from its end
            # down, so that each sweep streams only the half it reads
            self.row_start = ti.field(ti.i32, n)
            self.row_mid = ti.field(ti.i32, n)     # one past the lower part's last entry
            self.row_upper = ti.field(ti.i32, n)   # the upper part's first entry
            self.row_end = ti.field(ti.i32, n)     # one past the upper part's last entry
            if self.eisenstat:
                self.t = ti.field(vec, n)        # (P + L^T)^-1 p^: the search direction in x
            if self.deflate:
                self.deflation = BlockDeflation(self.ps, deflation_block)
            self.col = ti.field(ti.i32, nnz)
            self.val = ti.field(float, nnz)      # A_qc (negative off-diagonals)
        wide = self.ps.order_shape[0] > 2 * self.ps.separator_width + 2   # room for two domains beside the separator
        self.workers = 2 if (workers == 2 and self.eisenstat and wide) else 1
        if self.workers == 2:                    # two domains and a separator (two_domain.py)
            self.ps.two_domains = True
            self.two_domain = TwoDomainSolve(self)
            self.kernel_choice = KernelChoice(ti.lang.impl.current_cfg().cpu_max_num_threads >= 2)
            self.solves_on = {True: 0, False: 0}   # solves on two workers / on one (KernelChoice)
            self.take_overs = 0                    # times one worker took over the other's shares (two_domain.py)
        self.iterations = 0
        self.residual = 0.0

    # serial path ------------------------------------------------------------------------------
    @ti.func
    def gather_ordered_system(self, warm):
        """Copy the PPE rows into cell-ordered CSR; rows outside the system are identity rows."""
        m = self.ps.num_ordered[None]
        self.gather_rows(0, m, 0, warm)

    @ti.func
    def gather_rows(self, lo, hi, e0, warm):
        """Ordered rows [lo, hi) into CSR in the entries [e0, e0 + (hi - lo) max_neighbours) (the two-domain solve
        gathers each range of rows into its own): the rows' lower parts from e0 up, in row order, their upper parts
        from the end down, each row's below the previous row's. A sweep then reads one contiguous stream (the forward
        sweep upwards from e0, the backward sweep, last row first, upwards from the upper parts' lowest entry) and
        not both halves of every row: 1.2x faster sweeps at 80k particles, 1.5x at 300k (docs/performance.md). The
        two never meet: a row has at most max_neighbours entries."""
        e = e0
        u = e0 + (hi - lo) * self.ps.max_neighbours
        for q in range(lo, hi):
            i = self.ps.order[q]
            self.row_start[q] = e
            self.row_end[q] = u
            self.d[q] = 1.0
            self.b[q] = 0.0
            self.x[q] = 0.0
            if self.f.in_system[i]:
                self.d[q] = self.f.diag[i]
                self.b[q] = self.f.source[i]
                if warm:
                    self.x[q] = self.ps.pressure[i]
                for k in range(self.ps.neighbour_count[i]):
                    c = self.f.coeff[i, k]
                    if c != 0.0:
                        col = self.ps.order_rank[self.ps.neighbours[i, k]]
                        if col < q:
                            self.col[e] = col
                            self.val[e] = -c
                            e += 1
                        else:
                            u -= 1
                            self.col[u] = col
                            self.val[u] = -c
            self.row_mid[q] = e
            self.row_upper[q] = u

    @ti.func
    def scatter_solution(self):
        for i in range(self.ps.n):
            self.ps.pressure[i] = 0.0
        for q in range(self.ps.num_ordered[None]):
            i = self.ps.order[q]
            if self.f.in_system[i]:
                self.ps.pressure[i] = ti.cast(self.x[q], float)

    @ti.func
    def row_part(self, q, part: ti.template()) -> ti.types.vector(2, ti.i32):
        """[first, last + 1) of row q's entries in its strict lower part (part 0) or strict upper part (1): the two
        are stored apart (``gather_rows``)."""
        out = ti.Vector([self.row_start[q], self.row_mid[q]])
        if ti.static(part == 1):
            out = ti.Vector([self.row_upper[q], self.row_end[q]])
        return out

    @ti.func
    def row_product(self, q, v: ti.template()):
        """(A v)_q in f64 (wide.py): the diagonal's term, then the row's entries in their order."""
        s = wide(self.d[q]) * v[q]
        for part in ti.static(range(2)):
            r = self.row_part(q, part)
            for e in range(r[0], r[1]):
                s += wide(self.val[e]) * v[self.col[e]]
        return s

    @ti.func
    def lower_row_product(self, q, v: ti.template()):
        """((P + L) v)_q in f64: the preconditioner diagonal's term, then the strict lower part's entries."""
        s = self.pdiag[q] * v[q]
        for e in range(self.row_start[q], self.row_mid[q]):
            s += wide(self.val[e]) * v[self.col[e]]
        return s

    @ti.func
    def matvec(self, x: ti.template(), y: ti.template(), m) -> float:
        """y = A x over the ordered rows; returns x . y."""
        xy = zero()
        for q in range(m):
            s = self.row_product(q, x)
            y[q] = s
            xy += x[q] * s
        return xy

    @ti.func
    def factor_mic(self, m):
        """Modified incomplete Cholesky without fill, MIC(0): M = (D + L) D^-1 (D + L^T) with L the
        strict lower part of A (cell order) and d_q = A_qq - sum_{c<q} (A_qc/d_c)[A_qc + tau (U_c - A_qc)],
        U_c = sum_{k>c} A_ck: the tau term moves the dropped fill onto the diagonal (Gustafsson)."""
        self.upper_sums(0, m)
        self.factor_rows(0, m)

    @ti.func
    def upper_sums(self, lo, hi):
        """U_q = sum_{c>q} A_qc on rows [lo, hi)."""
        for q in range(lo, hi):
            u = 0.0
            for e in range(self.row_upper[q], self.row_end[q]):
                u += self.val[e]
            self.upper_sum[q] = u

    @ti.func
    def factor_rows(self, lo, hi):
        """The MIC(0) diagonal d_q of rows [lo, hi), in order, in f64 arithmetic. With an f32 matrix, pdiag is
        1 / pinv exactly (in f64) rather than d_q: Eisenstat's form multiplies by pinv in its sweeps and by pdiag
        elsewhere, and with pdiag != 1 / pinv it solves (A + 2 (1 / pinv - pdiag)) x = b, a diagonal error of
        ~1e-7 in f32 that the solution feels through the condition number."""
        for q in range(lo, hi):
            d = wide(self.d[q])
            for e in range(self.row_start[q], self.row_mid[q]):
                a = self.val[e]
                c = self.col[e]
                d -= a * wide(self.pinv[c]) * (a + self.mic_tau * (self.upper_sum[c] - a))
            if d < 0.25 * self.d[q]:
                d = self.d[q]
            pinv = ti.cast(1.0 / d, float)
            self.pinv[q] = pinv
            if ti.static(self.narrow):
                self.pdiag[q] = 1.0 / wide(pinv)
            else:
                self.pdiag[q] = d

    @ti.func
    def precondition(self, m):
        """z = M^-1 r: MIC(0) forward and backward sweeps, or Jacobi."""
        if ti.static(self.mic):
            self.forward_solve(self.r, self.z, m)
            for qq in range(m):   # z = (P + L^T)^-1 P z
                q = m - 1 - qq
                s = zero()
                for e in range(self.row_upper[q], self.row_end[q]):
                    s += wide(self.val[e]) * self.z[self.col[e]]
                self.z[q] -= s * self.pinv[q]
        else:
            for q in range(m):
                self.z[q] = self.r[q] / self.d[q]

    @ti.func
    def start_serial(self, warm, m):
        """Gather the rows, factor MIC(0) (when it is the preconditioner), r = b - A x; returns [|b|^2, |r|^2]."""
        self.gather_ordered_system(warm)
        if ti.static(self.mic):
            self.factor_mic(m)
        bb = zero()
        rr = zero()
        for q in range(m):
            r = self.b[q] - self.row_product(q, self.x)
            self.r[q] = r
            bb += self.b[q] * self.b[q]
            rr += r * r
        return ti.Vector([bb, rr], ti.f64)

    @ti.kernel
    def _solve_serial(self, tol: float, max_it: ti.i32, warm: ti.i32) -> ti.types.vector(2, float):
        """The whole PCG solve in one kernel; every loop is serial (fixed summation order)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            m = self.ps.num_ordered[None]
            norms = self.start_serial(warm, m)
            bb = norms[0]
            rr = norms[1]
            it = 0
            if rr > tol * tol * bb and bb > 0.0:
                self.precondition(m)
                rz = zero()
                for q in range(m):
                    self.p[q] = self.z[q]
                    rz += self.r[q] * self.z[q]
                for k in range(max_it):
                    pAp = self.matvec(self.p, self.Ap, m)
                    alpha = rz / pAp
                    rr = zero()
                    for q in range(m):
                        self.x[q] += alpha * self.p[q]
                        self.r[q] -= alpha * self.Ap[q]
                        rr += self.r[q] * self.r[q]
                    it = k + 1
                    if rr <= tol * tol * bb:
                        break
                    self.precondition(m)
                    rz_new = zero()
                    for q in range(m):
                        rz_new += self.r[q] * self.z[q]
                    beta = rz_new / rz
                    rz = rz_new
                    for q in range(m):
                        self.p[q] = self.z[q] + beta * self.p[q]
            self.scatter_solution()
            res = 0.0
            if bb > 0.0:
                res = ti.cast(ti.sqrt(rr / bb), float)
            self.scalars[0] = ti.cast(it, float)
            self.scalars[1] = res
        return ti.Vector([self.scalars[0], self.scalars[1]])

    # Eisenstat's form of MIC(0)-PCG ------------------------------------------------------------------
    @ti.func
    def forward_rows(self, rhs: ti.template(), out: ti.template(), lo, hi):
        """out = (P + L)^-1 rhs on rows [lo, hi) (P = pdiag, L the strict lower part of A), in order; in place
        allowed."""
        for q in range(lo, hi):
            y = wide(rhs[q])
            for e in range(self.row_start[q], self.row_mid[q]):
                y -= wide(self.val[e]) * out[self.col[e]]
            out[q] = y * self.pinv[q]

    @ti.func
    def forward_solve(self, rhs: ti.template(), out: ti.template(), m):
        self.forward_rows(rhs, out, 0, m)

    @ti.func
    def lower_product_norm(self, v: ti.template(), m) -> float:
        """|(P + L) v|^2: the true residual |b - A x|^2 from the split residual v = (P + L)^-1 (b - A x)."""
        s = zero()
        for q in range(m):
            y = self.lower_row_product(q, v)
            s += y * y
        return s

    @ti.func
    def deflate_residual(self, m) -> float:
        """r = P r = r - W E^-1 Z^T r (DEF1's start: Z^T r = 0 afterwards); returns |r|^2."""
        self.deflation.solve_restricted(self.r, m)
        rr = zero()
        for q in range(m):
            r = self.r[q] - self.deflation.w_row_product(q)
            self.r[q] = r
            rr += r * r
        return rr

    @ti.func
    def deflation_recover(self, m):
        """x = x~ + Z E^-1 Z^T (b - A x~): the solution of A x = b from the deflated system's (its residual
        b - A x is the deflated residual P (b - A x~))."""
        for q in range(m):
            self.Ap[q] = self.b[q] - self.row_product(q, self.x)
        self.deflation.solve_restricted(self.Ap, m)
        for q in range(m):
            self.x[q] = self.x[q] + self.deflation.z_row_product(q)

    @ti.kernel
    def _solve_eisenstat(self, tol: float, max_it: ti.i32, warm: ti.i32) -> ti.types.vector(3, float):
        """MIC(0)-PCG as CG on the split system (Eisenstat 1981, SIAM J. Sci. Stat. Comput. 2, 1-4).

        With A = L + D + L^T and M = (P + L) P^-1 (P + L^T), PCG with M is CG, preconditioned by P, on
        A^ = (P + L)^-1 A (P + L^T)^-1 = (P + L^T)^-1 + (P + L)^-1 [I + (D - 2P)(P + L^T)^-1], so one product
        A^ v costs one backward and one forward sweep, t = (P + L^T)^-1 v, A^ v = t + (P + L)^-1 (v + (D - 2P) t),
        and no product with A: each iteration reads the matrix once instead of twice. Same iterates as
        ``_solve_serial`` in exact arithmetic. The split residual r^ = (P + L)^-1 r is what the recursion
        updates; |r| = |(P + L) r^| is evaluated only when |r^| times the last measured ratio |r| / |r^| says
        the tolerance is reached, so the stopping test stays |b - A p| <= tol |b| (at most a few
        half-sweeps per solve; the solve may run an iteration past the first one that meets it)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            m = self.ps.num_ordered[None]
            norms = self.start_serial(warm, m)
            bb = norms[0]
            rr = norms[1]
            it = 0
            checks = 0
            done = 0
            deflated = 0
            if rr > tol * tol * bb and bb > 0.0:
                if ti.static(self.deflate):                    # DEF1: r~ = P r = r - W E^-1 Z^T r
                    deflated = self.deflation.setup(self, m)
                    if deflated:
                        rr = self.deflate_residual(m)
                self.forward_solve(self.r, self.r, m)          # r^ = (P + L)^-1 r
                rz = zero()
                hh = zero()
                for q in range(m):
                    self.z[q] = self.pdiag[q] * self.r[q]
                    self.p[q] = 0.0
                    rz += self.r[q] * self.z[q]
                    hh += self.r[q] * self.r[q]
                ratio2 = rr / hh                                 # (|r| / |r^|)^2, updated at every check
                beta = zero()
                for k in range(max_it):
                    if ti.static(self.deflate):
                        if deflated:
                            self.deflation.clear_coarse()
                    for qq in range(m):                          # p^ = z + beta p^ and t = (P + L^T)^-1 p^
                        q = m - 1 - qq
                        pq_ = self.z[q] + beta * self.p[q]
                        self.p[q] = pq_
                        y = pq_
                        for e in range(self.row_upper[q], self.row_end[q]):
                            y -= wide(self.val[e]) * self.t[self.col[e]]
                        self.t[q] = y * self.pinv[q]
                        if ti.static(self.deflate):              # g = W^T t as t is produced
                            if deflated:
                                self.deflation.restrict_w_row(q, self.t[q])
                    if ti.static(self.deflate):                  # y = E^-1 W^T t
                        if deflated:
                            self.deflation.solve_coarse()
                    pq = zero()
                    for q in range(m):                           # s = (P + L)^-1 (p^ + (D - 2P) t - W y), in Ap
                        y = self.p[q] + (wide(self.d[q]) - 2.0 * self.pdiag[q]) * self.t[q]
                        if ti.static(self.deflate):
                            if deflated:
                                y -= self.deflation.w_row_product(q)
                        for e in range(self.row_start[q], self.row_mid[q]):
                            y -= wide(self.val[e]) * self.Ap[self.col[e]]
                        ap = y * self.pinv[q]
                        self.Ap[q] = ap
                        pq += self.p[q] * (self.t[q] + ap)
                    alpha = rz / pq
                    rz_new = zero()
                    hh = zero()
                    for q in range(m):                           # x += alpha t: t is the direction in x
                        self.x[q] = self.x[q] + alpha * self.t[q]
                        r = self.r[q] - alpha * (self.t[q] + self.Ap[q])
                        self.r[q] = r
                        z = self.pdiag[q] * r
                        self.z[q] = z
                        rz_new += r * z
                        hh += r * r
                    it = k + 1
                    if ratio2 * hh <= tol * tol * bb:
                        rr = self.lower_product_norm(self.r, m)
                        checks += 1
                        if rr <= tol * tol * bb:
                            done = 1
                            break
                        ratio2 = rr / hh
                    beta = rz_new / rz
                    rz = rz_new
                if not done:                                     # stopped at max_it: the true residual
                    rr = self.lower_product_norm(self.r, m)
                if ti.static(self.deflate):                      # x = x~ + Z E^-1 Z^T (b - A x~)
                    if deflated:
                        self.deflation_recover(m)
            self.scatter_solution()
            res = 0.0
            if bb > 0.0:
                res = ti.cast(ti.sqrt(rr / bb), float)
            self.scalars[0] = ti.cast(it, float)
            self.scalars[1] = res
            self.scalars[2] = ti.cast(checks, float)
        return ti.Vector([self.scalars[0], self.scalars[1], self.scalars[2]])

    # parallel variant (GPU) ----------------------------------------------------------------------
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

    def _solve_two_domains(self, tol: float):
        """The two-domain solve on two cores or one, as KernelChoice says (the same bits either way)."""
        choice = self.kernel_choice
        parallel = choice.next()
        warm = int(self.warm_start)
        self.solves_on[parallel] += 1
        t0 = time.perf_counter()
        it, res, checks, aborted, take_overs = self.two_domain.run(tol, self.max_iterations, warm, int(parallel))
        self.take_overs += int(take_overs)
        if aborted:
            choice.aborted()
            log.warning("the two-worker pressure solve waited seconds at a barrier (the second core did not run "
                        "alongside the first); solving on one core from now on")
            it, res, checks, _, _ = self.two_domain.run_one_core(tol, self.max_iterations, warm)
        else:
            choice.record(parallel, time.perf_counter() - t0, int(it))
        self.two_domain.scatter_solution()
        return it, res, checks

    def reordered(self):
        """The particles were permuted (ParticleSystem.reorder_fluid): nothing kept depends on their order."""

    def solve(self) -> tuple[int, float]:
        tol = self.tolerance
        if self.serial:
            self.ps.build_elimination_order()
            if self.workers == 2:
                it, res, checks = self._solve_two_domains(tol)
                self.true_residual_checks = int(checks)
            elif self.eisenstat:
                it, res, checks = self._solve_eisenstat(tol, self.max_iterations, int(self.warm_start))
                self.true_residual_checks = int(checks)
            else:
                it, res = self._solve_serial(tol, self.max_iterations, int(self.warm_start))
            self.iterations, self.residual = int(it), float(res)
        else:
            self.iterations, self.residual = self._solve_parallel(tol)
        return self.iterations, self.residual


@ti.data_oriented
class DirectSolver:
    """Sparse Cholesky of the assembled matrix (rebuilt every step: the neighbour pattern changes)."""

    def __init__(self, fluid, tolerance: float = 0.0, **_):
        self.f = fluid
        self.ps = fluid.ps
        n = self.ps.n
        self.max_triplets = n * (self.ps.max_neighbours + 1)
        self.b = ti.ndarray(float, n)
        self.iterations = 0
        self.residual = 0.0
        self.fp = ti.lang.impl.get_runtime().default_fp

    @ti.kernel
    def _fill(self, A: ti.types.sparse_matrix_builder(), b: ti.types.ndarray()):
        for i in range(self.ps.n):
            A[i, i] += self.f.diag[i]
            b[i] = 0.0
            if self.f.in_system[i]:
                b[i] = self.f.source[i]
                for k in range(self.ps.neighbour_count[i]):
                    c = self.f.coeff[i, k]
                    if c != 0.0:
                        A[i, self.ps.neighbours[i, k]] += -c

    @ti.kernel
    def _residual(self) -> ti.types.vector(2, float):
        rr = 0.0
        bb = 0.0
        ti.loop_config(serialize=True)
        for i in range(self.ps.n):
            if self.f.in_system[i]:
                rr += (self.f.source[i] - self.f.ppe_row_product(i, self.ps.pressure)) ** 2
                bb += self.f.source[i] ** 2
            else:
                self.ps.pressure[i] = 0.0
        return ti.Vector([rr, bb])

    def reordered(self):
        """The particles were permuted (ParticleSystem.reorder_fluid): nothing kept depends on their order."""

    def solve(self) -> tuple[int, float]:
        n = self.ps.n
        builder = ti.linalg.SparseMatrixBuilder(n, n, max_num_triplets=self.max_triplets, dtype=self.fp)
        self._fill(builder, self.b)
        A = builder.build()
        solver = ti.linalg.SparseSolver(dtype=self.fp, solver_type="LLT")
        solver.analyze_pattern(A)
        solver.factorize(A)
        x = solver.solve(self.b)
        if not solver.info():
            raise FloatingPointError("direct PPE solver failed (matrix not positive definite)")
        self.ps.pressure.from_numpy(np.asarray(x.to_numpy() if hasattr(x, 'to_numpy') else x))
        rr, bb = self._residual()
        self.iterations = 1
        self.residual = float(np.sqrt(rr / bb)) if bb > 0 else 0.0
        return self.iterations, self.residual


# Subdomain deflation of MIC(0)-PCG (deflation.py) on blocks of DEFLATION_BLOCK l0 cells a side, from this many
# particles (tools/ppe_study.py --deflation 4 6 8: same systems, interleaved, to 1e-8, 1 thread): the iterations fall
# from 29 / 37 / 50 / 71 to 22 / 25 / 28 / 29 at 9k / 20k / 40k / 80k (95 -> 30 at 150k, 130 -> 31 at 300k), but
# the set-up (~1 ms at 9k) and a few W slots per row in every sweep cost more than that saves below ~25k: 0.93x at
# 9k, 0.91x at 20k, 1.31x at 40k, 1.74x at 80k, 1.9x at 150k, 2.7x at 300k. Against AMG-PCG (--race, hierarchy
# rebuilt every 5 steps) the deflated MIC(0) wins 1.27x at 150k and 1.33x at 300k, so ``auto`` never picks AMG.
DEFLATION_MIN_PARTICLES = 30_000
DEFLATION_BLOCK = 6

# Two domains and a separator on two cores (two_domain.py) from this many particles: the dam break's whole step,
# tools/bench.py, 2 threads, runs alternating with the one-domain solver, ms per step one domain / two: 5k 8.3-8.8
# / 6.6-10.3 (a wash: the two-worker solves vary 2x from run to run at this size), 9k 15.0-16.1 / 10.3-12.2 when on
# two cores, 20k 36-44 / 26-34, 40k 76-89 / 55-68, 80k 164-176 / 127-132 (PPE iterations 28 / 33, 33 / 38, 41 / 49,
# 29 / 35 and 29 / 36 deflated); at 1k-3k forced onto two cores 2.3 / 2.6-2.8, 4.2-4.6 / 3.5-3.8, 5.3-6.4 / 4.3-4.6.
# Since the take-overs (two_domain.py) the two-worker solve no longer varies 2x at 5k. Re-measured on a later machine
# (same command, workers 1 / 2 forced, 3 rounds alternating, 80 steps after 30; 60 after 30 at 5k): 1.5k 3.55-3.74
# / 3.75-4.26 ms, 2.5k 4.88-6.49 / 4.07-6.39, 3.5k 7.10-8.05 / 5.84-6.08, 5k 10.7-11.3 / 6.3-7.7 (PPE iterations 22 /
# 25, 25 / 29, 27 / 32, 29 / 34). The phases outside the solve run faster too (3.5k: neighbours 2.1-2.4 / 1.35-1.64
# ms): with one worker the second core idles through the serial solve and is slow to start the next parallel loop.
# With domain 1 swept towards the separator (particles.py two_domain_key), below the threshold still no gain: 1.5k
# 3.16-3.42 / 3.28-3.63 ms, 2.5k 4.75-5.48 / 4.78-5.16 (22 / 23 and 25 / 26 iterations), 3 rounds.
TWO_DOMAIN_MIN_PARTICLES = 3_000


@ti.data_oriented
class AMGSolver:
    """CG with a smoothed-aggregation AMG preconditioner (pyamg) on the particle-indexed system (host numpy).

    The system is n x n over all particles, with identity rows (b = 0, p = 0) outside the PPE, so its size
    never changes and a hierarchy built on an earlier step stays a valid SPD preconditioner for a later
    matrix (only less sharp as the particles move): it is rebuilt every ``rebuild_every`` steps.
    Convergence test as ``pcg``: |b - A p| <= tolerance |b| (2-norms), warm start from the last pressure.
    """

    def __init__(self, fluid, tolerance: float, max_iterations: int, warm_start: bool = True,
                 rebuild_every: int = 1):
        import pyamg  # noqa: F401  (a missing extra is reported by the config check before we get here)
        import scipy.sparse  # noqa: F401  (loads scipy's BLAS before the controller below looks)
        try:   # one BLAS thread inside the solve: multithreaded OpenBLAS on a busy 2-core machine made
            from threadpoolctl import ThreadpoolController   # the coarse solve and set-up 10-100x slower
            self.blas = ThreadpoolController()
        except ImportError:
            self.blas = None
        self.f = fluid
        self.ps = fluid.ps
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.warm_start = warm_start
        self.rebuild_every = max(1, int(rebuild_every))
        self.calls = 0
        self.builds = 0
        self.levels = None
        self.coarse = None
        self.iterations = 0
        self.residual = 0.0
        self.setup_time = 0.0   # wall time in hierarchy builds [s] (benchmarks)
        self.np_dtype = numpy_float()
        n = self.ps.n
        self.indptr = np.zeros(n + 1, np.int32)   # host CSR buffers, filled by _export every step
        self.indices = np.zeros(n * (self.ps.max_neighbours + 1), np.int32)
        self.data = np.zeros(n * (self.ps.max_neighbours + 1), self.np_dtype)
        self.b = np.zeros(n, self.np_dtype)
        self.x0 = np.zeros(n, self.np_dtype)
        self.ins = np.zeros(n, np.int32)

    @ti.kernel
    def _export(self, indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
                b: ti.types.ndarray(), x: ti.types.ndarray(), ins: ti.types.ndarray()):
        """Write the system as CSR straight into host arrays (numpy memory on the CPU: no field copies);
        one serial pass in particle order, the diagonal first in each row; identity rows outside."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            e = 0
            for i in range(self.ps.n):
                indptr[i] = e
                indices[e] = i
                data[e] = 1.0
                b[i] = 0.0
                x[i] = 0.0
                ins[i] = self.f.in_system[i]
                if self.f.in_system[i]:
                    data[e] = self.f.diag[i]
                    b[i] = self.f.source[i]
                    x[i] = self.ps.pressure[i]
                e += 1
                if self.f.in_system[i]:
                    for k in range(self.ps.neighbour_count[i]):
                        c = self.f.coeff[i, k]
                        if c != 0.0:
                            indices[e] = self.ps.neighbours[i, k]
                            data[e] = -c
                            e += 1
            indptr[self.ps.n] = e

    def matrix(self):
        import scipy.sparse as sp
        n = self.ps.n
        self._export(self.indptr, self.indices, self.data, self.b, self.x0, self.ins)
        nnz = int(self.indptr[n])
        A = sp.csr_matrix((self.data[:nnz], self.indices[:nnz], self.indptr), shape=(n, n), copy=False)
        return A, self.b.copy(), self.ins.astype(bool)

    def _vcycle(self, levels, lvl: int, b):
        """One V(1,1)-cycle from a zero start (forward GS before, backward GS after: an SPD preconditioner)."""
        if lvl == len(levels) - 1:
            return self.coarse(levels[-1].A, b)
        L = levels[lvl]
        x = np.zeros_like(b)
        L.presmoother(L.A, x, b)
        x += L.P @ self._vcycle(levels, lvl + 1, L.R @ (b - L.A @ x))
        L.postsmoother(L.A, x, b)
        return x

    def _build(self, A):
        import time as _t
        import pyamg
        t0 = _t.perf_counter()
        A = A.copy()   # the hierarchy keeps its matrix; the host buffers are rewritten every step
        A.sort_indices()
        # 'local' prolongation-smoother weights: a row-sum bound instead of an Arnoldi estimate of
        # rho(D^-1 A), whose dense vector work dominated the set-up (10x on a loaded 2-core machine)
        # one forward Gauss-Seidel sweep before and one backward after: the V-cycle stays symmetric (an SPD
        # preconditioner) at half the cost of pyamg's default symmetric sweeps
        ml = pyamg.smoothed_aggregation_solver(A, symmetry="symmetric", max_coarse=500, coarse_solver="splu",
                                               smooth=("jacobi", {"weighting": "local"}),
                                               presmoother=("gauss_seidel", {"sweep": "forward"}),
                                               postsmoother=("gauss_seidel", {"sweep": "backward"}))
        self.levels = ml.levels
        self.coarse = ml.coarse_solver
        self.setup_time += _t.perf_counter() - t0
        self.builds += 1

    def reordered(self):
        """The particles were permuted (ParticleSystem.reorder_fluid): the hierarchy, built on the old order,
        would precondition the permuted matrix badly; rebuild it at the next solve."""
        self.levels = None

    def solve(self) -> tuple[int, float]:
        if self.blas is None:
            return self._solve()
        with self.blas.limit(limits=1, user_api="blas"):
            return self._solve()

    def _solve(self) -> tuple[int, float]:
        A, b, ins = self.matrix()
        if self.levels is None or self.calls % self.rebuild_every == 0:
            self._build(A)
        self.calls += 1
        dot = _dot
        x = self.x0.copy() if self.warm_start else np.zeros_like(b)
        bb = dot(b, b)
        r = b - A @ x
        rr = dot(r, r)
        tol2 = self.tolerance ** 2 * bb
        it = 0
        if bb > 0.0 and rr > tol2:
            z = self._vcycle(self.levels, 0, r)
            p = z.copy()
            rz = dot(r, z)
            for it in range(1, self.max_iterations + 1):
                Ap = A @ p
                alpha = rz / dot(p, Ap)
                x += alpha * p
                r -= alpha * Ap
                rr = dot(r, r)
                if rr <= tol2:
                    break
                z = self._vcycle(self.levels, 0, r)
                rz_new = dot(r, z)
                p = z + (rz_new / rz) * p
                rz = rz_new
        x[~ins] = 0.0
        self.ps.pressure.from_numpy(x.astype(self.np_dtype))
        self.iterations = it
        self.residual = float(np.sqrt(rr / bb)) if bb > 0 else 0.0
        return self.iterations, self.residual


def _dot(a, b) -> float:
    """a . b without BLAS: a multithreaded BLAS dot on a busy machine cost ~10 ms per call (measured)."""
    return float(np.add.reduce(a * b))


def resolve_method(cfg) -> str:
    """mps.pressure_solver.method with 'auto' resolved: pcg at any size and arch (deflated from
    DEFLATION_MIN_PARTICLES on the CPU; it beat AMG at every size measured, up to 300k particles)."""
    return "pcg" if cfg.method == "auto" else cfg.method


def resolve_deflation_block(cfg, num_particles: int) -> int:
    """mps.pressure_solver.deflation_block with 'auto' resolved (see DEFLATION_MIN_PARTICLES), at either
    precision (f32 deflates since its solver vectors and sums are f64: wide.py)."""
    if cfg.deflation_block != "auto":
        return int(cfg.deflation_block)
    return DEFLATION_BLOCK if num_particles >= DEFLATION_MIN_PARTICLES else 0   # PCGSolver: MIC(0) path only


def resolve_workers(cfg, num_particles: int, parallel: bool = False, threads: int | None = None) -> int:
    """mps.pressure_solver.workers with 'auto' resolved: 2 (two domains, two_domain.py) from
    TWO_DOMAIN_MIN_PARTICLES on the CPU path when Taichi runs 2 or more CPU threads (``threads``: None = Taichi's
    setting), else 1. PCGSolver runs two domains only with MIC(0) in Eisenstat's form."""
    if cfg.workers != "auto":
        return int(cfg.workers)
    if threads is None:
        threads = ti.lang.impl.current_cfg().cpu_max_num_threads
    return 2 if not parallel and threads >= 2 and num_particles >= TWO_DOMAIN_MIN_PARTICLES else 1


def make_pressure_solver(fluid, cfg, arch: str = "cpu", parallel: bool | None = None):
    """The solver of ``cfg.method`` ('auto' resolved); its ``method`` attribute names the one chosen.
    ``parallel``: the PCG's parallel (GPU) path; None = by arch (tests force it on the CPU)."""
    parallel = arch != "cpu" if parallel is None else parallel
    method = resolve_method(cfg)
    if method in ("amg", "direct") and arch != "cpu":
        raise ValueError(f"mps.pressure_solver.method: '{method}' runs on the CPU backend only; use 'pcg'")
    if method == "amg":
        solver = AMGSolver(fluid, cfg.tolerance, cfg.max_iterations, cfg.warm_start, cfg.amg_rebuild_every)
    elif method == "direct":
        solver = DirectSolver(fluid, cfg.tolerance)
    else:
        solver = PCGSolver(fluid, cfg.tolerance, cfg.max_iterations, cfg.warm_start, serial=not parallel,
                           preconditioner=cfg.preconditioner, mic_tau=cfg.mic_tau,
                           deflation_block=resolve_deflation_block(cfg, fluid.ps.n),
                           workers=resolve_workers(cfg, fluid.ps.n, parallel))
    solver.method = method
    return solver
