"""MIC(0)-PCG on the CPU path: the serial solve of the PPE, one kernel per solve.

The rows are copied into a CSR matrix in elimination order (ordering.py: a counting sort on l0-sized cells, rows of
cells bottom to top in staggered pairs: neighbours sit close in memory and the order is spatially coherent), split
per row into the entries before and after the diagonal. CG vectors are in that order; MIC(0) sweeps run over the
split rows without index lookups.

MIC(0) runs in Eisenstat's form (``_solve_eisenstat``: two triangular sweeps per iteration and no product with A;
1.24-1.31x faster per solve at 5k-20k particles, same iterations +1, docs/performance.md). The
textbook form (``eisenstat=False``) and Jacobi (``preconditioner='jacobi'``) run in ``_solve_serial``. The whole
solve is one kernel: at the sizes we run, a kernel launch with a parallel loop (~100 us) costs more than a full
matrix-vector product on one core, and the fixed summation order makes the result bit-reproducible. With
``workers`` 2 the order has two domains and a separator and the kernel runs on two cores, meeting at spin barriers
(two_domain.py); with ``deflation_block`` > 0 the iteration is deflated on blocks of the order's cells
(deflation.py). The vectors and sums are f64 at either storage precision (wide.py).

Convergence test: |b - A p| <= tolerance |b| (2-norms over the rows in the system).
"""

import logging
import time

import taichi as ti

from .deflation import BlockDeflation
from .ordering import EliminationOrder
from .two_domain import KernelChoice, TwoDomainSolve
from .wide import wide, zero

log = logging.getLogger(__name__)


@ti.data_oriented
class SerialPCG:
    """Preconditioned CG for the PPE on the CPU path (module doc): MIC(0) in Eisenstat's form by default."""

    def __init__(self, fluid, tolerance: float, max_iterations: int, warm_start: bool = True,
                 preconditioner: str = "mic", mic_tau: float = 0.995, eisenstat: bool = True,
                 deflation_block: int = 0, workers: int = 1):
        self.f = fluid
        self.ps = fluid.ps
        self.ordering = EliminationOrder(self.ps)
        n = self.ps.n
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.warm_start = warm_start
        self.serial = True
        # the vectors are f64 at either precision: with backend.precision f32 only the matrix and the
        # preconditioner are f32 (wide.py)
        vec = ti.f64
        self.narrow = ti.lang.impl.current_cfg().default_fp == ti.f32   # f32 matrix (backend.precision f32)
        self.r = ti.field(vec, n)
        self.z = ti.field(vec, n)
        self.p = ti.field(vec, n)
        self.Ap = ti.field(vec, n)
        self.scalars = ti.field(float, 3)   # iterations, residual, true-residual checks of the last solve
        self.mic = preconditioner == "mic"
        self.preconditioner = "mic" if self.mic else "jacobi"
        self.mic_tau = float(mic_tau)
        self.eisenstat = bool(eisenstat) and self.mic    # MIC(0)-PCG in Eisenstat's form (_solve_eisenstat)
        self.true_residual_checks = 0                    # Eisenstat form: |b - A p| evaluations in the last solve
        self.deflate = self.eisenstat and int(deflation_block) > 0   # subdomain deflation (deflation.py)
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
            self.deflation = BlockDeflation(self.ps, self.ordering, deflation_block)
        self.col = ti.field(ti.i32, nnz)
        self.val = ti.field(float, nnz)      # A_qc (negative off-diagonals)
        o = self.ordering
        two_fit = o.order_shape[0] > 2 * o.separator_width + 2   # room for two domains beside the separator
        self.workers = 2 if (workers == 2 and self.eisenstat and two_fit) else 1
        if self.workers == 2:                    # two domains and a separator (two_domain.py)
            o.two_domains = True
            self.two_domain = TwoDomainSolve(self)
            self.kernel_choice = KernelChoice(ti.lang.impl.current_cfg().cpu_max_num_threads >= 2)
            self.solves_on = {True: 0, False: 0}   # solves on two workers / on one (KernelChoice)
            self.take_overs = 0                    # times one worker took over the other's shares (two_domain.py)
        self.iterations = 0
        self.residual = 0.0

    @ti.func
    def gather_ordered_system(self, warm):
        """Copy the PPE rows into cell-ordered CSR; rows outside the system are identity rows."""
        m = self.ordering.num_ordered[None]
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
            i = self.ordering.order[q]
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
                        col = self.ordering.order_rank[self.ps.neighbours[i, k]]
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
        for q in range(self.ordering.num_ordered[None]):
            i = self.ordering.order[q]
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
            m = self.ordering.num_ordered[None]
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
            m = self.ordering.num_ordered[None]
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
        self.ordering.build()
        if self.workers == 2:
            it, res, checks = self._solve_two_domains(tol)
            self.true_residual_checks = int(checks)
        elif self.eisenstat:
            it, res, checks = self._solve_eisenstat(tol, self.max_iterations, int(self.warm_start))
            self.true_residual_checks = int(checks)
        else:
            it, res = self._solve_serial(tol, self.max_iterations, int(self.warm_start))
        self.iterations, self.residual = int(it), float(res)
        return self.iterations, self.residual
