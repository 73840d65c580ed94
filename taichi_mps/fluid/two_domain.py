"""MIC(0)-PCG in Eisenstat's form on two CPU cores: two domains and a separator (issue 8).

The elimination order (``ParticleSystem.two_domains``) lists the rows of domain 0 (order-cell columns left of a
split column s), then domain 1 (columns from s + w on), then the separator (the w = ceil(search radius / l0)
columns between): no row of one domain couples to a row of the other, so the MIC(0) factor and both triangular
sweeps of each domain are independent, and only the separator's rows wait for both. s balances the two domains'
particles. This is MIC(0) of the same matrix in another order (one level of nested dissection): 15-20 % more
iterations than the one-domain order at 9k-20k particles, on two cores instead of one.

One kernel runs the whole solve: a parallel loop whose two tasks are the two workers (Taichi's CPU range-for
gives each task 512 consecutive items, so items 0 and ``WORKER_STRIDE`` land on different tasks), meeting at
spin barriers (a shared arrival counter, atomic read-modify-writes: sequentially consistent in Taichi's LLVM
code, so the stores before a barrier are visible after it). Worker 0 owns domain 0 and the separator, worker 1
domain 1. Each dot product is summed per worker (in row order) and the two sums added in one order, so both
workers take the same branches and the result is the same on every run, whatever the timing. Per CG iteration:
the separator's backward sweep (worker 0), barrier, both domains' backward sweeps and forward sweeps, barrier,
the separator's forward sweep, barrier, the updates, barrier (and one more at a convergence check).

A barrier waits by spinning. A worker that waits more than ``SPIN_LIMIT`` spins (seconds: the other task never
started, or was descheduled that long) raises a shared abort flag; both leave, and the solver runs the one-core
kernel on the same system instead (``PCGSolver.solve``). The two-worker kernel leaves the pressure field alone
(``scatter_solution`` copies the solution after it), so that fallback starts from the same warm start.

Fields written inside the parallel loop are written as ``a[q] = a[q] + v``, never ``a[q] += v``: Taichi turns an
augmented assignment to a global field inside a parallel loop into an atomic add.
"""
import taichi as ti

WORKER_STRIDE = 1024
SPIN_LIMIT = 1 << 27
ARRIVALS, ABORT, LIMIT = 16, 48, 32   # slots of sync, on separate cache lines


@ti.data_oriented
class TwoDomainSolve:
    """The two-worker kernel of a ``PCGSolver`` (its serial CSR fields, MIC(0) in Eisenstat's form, deflated or not)."""

    def __init__(self, solver, spin_limit: int = SPIN_LIMIT):   # spin_limit: a test lowers it to force an abort
        self.s = solver
        self.ps = solver.ps
        self.spin_limit = int(spin_limit)
        self.sync = ti.field(ti.i32, 64)
        self.partial = ti.field(float, (2, 16))   # per-worker sums; a worker's row is 128 bytes
        if solver.deflate:
            solver.deflation.enable_workers()

    # synchronisation -------------------------------------------------------------------------------
    @ti.func
    def barrier(self, gen) -> ti.i32:
        """Wait until both workers have arrived ``gen`` times; returns the abort flag."""
        ti.atomic_add(self.sync[ARRIVALS], 1)
        spins = 0
        while ti.atomic_add(self.sync[ARRIVALS], 0) < 2 * gen:
            spins += 1
            if spins > self.sync[LIMIT]:
                ti.atomic_max(self.sync[ABORT], 1)
            if spins % 1024 == 0:
                if ti.atomic_add(self.sync[ABORT], 0) != 0:
                    break
        return ti.atomic_add(self.sync[ABORT], 0)

    # row-range passes ---------------------------------------------------------------------------------
    @ti.func
    def upper_sums(self, lo, hi):
        for q in range(lo, hi):
            u = 0.0
            for e in range(self.s.row_mid[q], self.s.row_end[q]):
                u += self.s.val[e]
            self.s.upper_sum[q] = u

    @ti.func
    def factor(self, lo, hi):
        """The MIC(0) diagonal of rows [lo, hi) (PCGSolver.factor_mic), in order."""
        for q in range(lo, hi):
            d = self.s.d[q]
            for e in range(self.s.row_start[q], self.s.row_mid[q]):
                a = self.s.val[e]
                c = self.s.col[e]
                d -= a * self.s.pinv[c] * (a + self.s.mic_tau * (self.s.upper_sum[c] - a))
            if d < 0.25 * self.s.d[q]:
                d = self.s.d[q]
            self.s.pdiag[q] = d
            self.s.pinv[q] = 1.0 / d

    @ti.func
    def residual(self, lo, hi) -> ti.types.vector(2, float):
        """r = b - A x on rows [lo, hi); returns [sum b^2, sum r^2]."""
        bb = 0.0
        rr = 0.0
        for q in range(lo, hi):
            y = self.s.d[q] * self.s.x[q]
            for e in range(self.s.row_start[q], self.s.row_end[q]):
                y += self.s.val[e] * self.s.x[self.s.col[e]]
            r = self.s.b[q] - y
            self.s.r[q] = r
            bb += self.s.b[q] * self.s.b[q]
            rr += r * r
        return ti.Vector([bb, rr])

    @ti.func
    def forward(self, lo, hi):
        """r^ = (P + L)^-1 r on rows [lo, hi), in place."""
        for q in range(lo, hi):
            y = self.s.r[q]
            for e in range(self.s.row_start[q], self.s.row_mid[q]):
                y -= self.s.val[e] * self.s.r[self.s.col[e]]
            self.s.r[q] = y * self.s.pinv[q]

    @ti.func
    def split_start(self, lo, hi) -> ti.types.vector(2, float):
        """z = P r^, p^ = 0; returns [r^ . z, |r^|^2]."""
        rz = 0.0
        hh = 0.0
        for q in range(lo, hi):
            self.s.z[q] = self.s.pdiag[q] * self.s.r[q]
            self.s.p[q] = 0.0
            rz += self.s.r[q] * self.s.z[q]
            hh += self.s.r[q] * self.s.r[q]
        return ti.Vector([rz, hh])

    @ti.func
    def backward_direction(self, w, lo, hi, beta, deflated):
        """p^ = z + beta p^ and t = (P + L^T)^-1 p^ on rows [lo, hi), last row first (deflated: W^T t into
        worker w's coarse sums as t is produced)."""
        for qq in range(hi - lo):
            q = hi - 1 - qq
            pq_ = self.s.z[q] + beta * self.s.p[q]
            self.s.p[q] = pq_
            y = pq_
            for e in range(self.s.row_mid[q], self.s.row_end[q]):
                y -= self.s.val[e] * self.s.t[self.s.col[e]]
            self.s.t[q] = y * self.s.pinv[q]
            if ti.static(self.s.deflate):
                if deflated:
                    self.s.deflation.restrict_w_row_worker(w, q, self.s.t[q])

    @ti.func
    def forward_product(self, lo, hi, deflated) -> float:
        """s = (P + L)^-1 (p^ + (D - 2P) t - W y) into Ap on rows [lo, hi); returns sum p^ . (t + s)."""
        pq = 0.0
        for q in range(lo, hi):
            y = self.s.p[q] + (self.s.d[q] - 2.0 * self.s.pdiag[q]) * self.s.t[q]
            if ti.static(self.s.deflate):
                if deflated:
                    y -= self.s.deflation.w_row_product(q)
            for e in range(self.s.row_start[q], self.s.row_mid[q]):
                y -= self.s.val[e] * self.s.Ap[self.s.col[e]]
            self.s.Ap[q] = y * self.s.pinv[q]
            pq += self.s.p[q] * (self.s.t[q] + self.s.Ap[q])
        return pq

    @ti.func
    def update(self, lo, hi, alpha) -> ti.types.vector(2, float):
        """x += alpha t, r^ -= alpha (t + s), z = P r^; returns [r^ . z, |r^|^2]."""
        rz = 0.0
        hh = 0.0
        for q in range(lo, hi):
            self.s.x[q] = self.s.x[q] + alpha * self.s.t[q]
            r = self.s.r[q] - alpha * (self.s.t[q] + self.s.Ap[q])
            self.s.r[q] = r
            z = self.s.pdiag[q] * r
            self.s.z[q] = z
            rz += r * z
            hh += r * r
        return ti.Vector([rz, hh])

    @ti.func
    def lower_norm(self, lo, hi) -> float:
        """sum |((P + L) r^)_q|^2 over rows [lo, hi): the true residual's share."""
        acc = 0.0
        for q in range(lo, hi):
            y = self.s.pdiag[q] * self.s.r[q]
            for e in range(self.s.row_start[q], self.s.row_mid[q]):
                y += self.s.val[e] * self.s.r[self.s.col[e]]
            acc += y * y
        return acc

    @ti.func
    def deflate_rows(self, lo, hi) -> float:
        """r -= W y (y = E^-1 Z^T r) on rows [lo, hi); returns their sum r^2."""
        rr = 0.0
        for q in range(lo, hi):
            r = self.s.r[q] - self.s.deflation.w_row_product(q)
            self.s.r[q] = r
            rr += r * r
        return rr

    @ti.func
    def residual_into_ap(self, lo, hi):
        """Ap = b - A x on rows [lo, hi)."""
        for q in range(lo, hi):
            y = self.s.d[q] * self.s.x[q]
            for e in range(self.s.row_start[q], self.s.row_end[q]):
                y += self.s.val[e] * self.s.x[self.s.col[e]]
            self.s.Ap[q] = self.s.b[q] - y

    @ti.func
    def recover(self, lo, hi):
        """x += Z y on rows [lo, hi)."""
        for q in range(lo, hi):
            self.s.x[q] = self.s.x[q] + self.s.deflation.z_row_product(q)

    @ti.kernel
    def scatter_solution(self):
        """After ``run`` (when no barrier timed out: otherwise the one-core kernel solves again from the same warm
        start, which a partial scatter would have changed)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            self.s.scatter_solution()

    # the solve -----------------------------------------------------------------------------------------
    @ti.func
    def rows(self, w) -> ti.types.vector(4, ti.i32):
        """[lo, hi) of worker w's domain and [slo, shi) of its share of the separator (worker 0: all of it)."""
        n0 = self.ps.domain_split[1]
        n01 = n0 + self.ps.domain_split[2]
        out = ti.Vector([0, n0, n01, self.ps.num_ordered[None]])
        if w == 1:
            out = ti.Vector([n0, n01, n01, n01])
        return out

    @ti.func
    def sync_point(self, two, gen) -> ti.i32:
        """A barrier when two workers run (returns the abort flag); else a sequentially consistent atomic that does
        nothing but keep the compiler from carrying a stored sum past it, as a barrier does."""
        aborted = 0
        if two:
            aborted = self.barrier(gen)
        else:
            ti.atomic_add(self.sync[ARRIVALS], 0)
        return aborted

    @ti.func
    def true_residual_sq(self, wa, wb, two, gen) -> float:
        """|b - A x|^2 = |(P + L) r^|^2 over all rows: each worker's share, then their sum (sync point ``gen``)."""
        for w in range(wa, wb):
            q = self.rows(w)
            self.partial[w, 7] = self.lower_norm(q[0], q[1]) + self.lower_norm(q[2], q[3])
        self.sync_point(two, gen)
        return self.combined(7)

    @ti.func
    def combined(self, slot) -> float:
        return self.partial[0, slot] + self.partial[1, slot]

    @ti.func
    def solve(self, wa, wb, two, tol, max_it, warm):
        """The PCG solve for workers [wa, wb): one of them when two workers run (``two``; a barrier where they
        meet), both in turn when one does. Every sum is per worker, then worker 0's + worker 1's."""
        deflate = ti.static(self.s.deflate)
        mx = self.ps.max_neighbours
        gen = 0
        tol2 = tol * tol
        for w in range(wa, wb):
            q = self.rows(w)
            self.s.gather_rows(q[0], q[1], q[0] * mx, warm)   # each range from its own first entry
            self.s.gather_rows(q[2], q[3], q[2] * mx, warm)
            self.upper_sums(q[0], q[1])
            self.upper_sums(q[2], q[3])
            self.factor(q[0], q[1])
        gen += 1
        aborted = self.sync_point(two, gen)     # every row gathered, the domains factored
        for w in range(wa, wb):
            q = self.rows(w)
            self.factor(q[2], q[3])
            start = self.residual(q[0], q[1]) + self.residual(q[2], q[3])
            self.partial[w, 0] = start[0]
            self.partial[w, 1] = start[1]
        gen += 1
        aborted = aborted | self.sync_point(two, gen)
        bb = self.combined(0)
        rr = self.combined(1)
        it = 0
        checks = 0
        done = 0
        deflated = 0
        if rr > tol2 * bb and bb > 0.0 and aborted == 0:
            if ti.static(deflate):                    # DEF1: r~ = P r = r - W E^-1 Z^T r (worker 0 sets up)
                if wa == 0:
                    m = self.ps.num_ordered[None]
                    self.sync[ABORT + 4] = self.s.deflation.setup(self.s, m)
                    if self.sync[ABORT + 4]:
                        self.s.deflation.solve_restricted(self.s.r, m)
                gen += 1
                aborted = aborted | self.sync_point(two, gen)
                deflated = self.sync[ABORT + 4]
                if deflated:
                    for w in range(wa, wb):
                        q = self.rows(w)
                        self.partial[w, 1] = self.deflate_rows(q[0], q[1]) + self.deflate_rows(q[2], q[3])
                    gen += 1
                    aborted = aborted | self.sync_point(two, gen)
                    rr = self.combined(1)
            for w in range(wa, wb):
                q = self.rows(w)
                self.forward(q[0], q[1])
            gen += 1
            aborted = aborted | self.sync_point(two, gen)
            for w in range(wa, wb):
                q = self.rows(w)
                self.forward(q[2], q[3])
                sums = self.split_start(q[0], q[1]) + self.split_start(q[2], q[3])
                self.partial[w, 2] = sums[0]
                self.partial[w, 3] = sums[1]
            gen += 1
            aborted = aborted | self.sync_point(two, gen)
            rz = self.combined(2)
            hh = self.combined(3)
            ratio2 = rr / hh
            beta = 0.0
            for k in range(max_it):
                for w in range(wa, wb):
                    q = self.rows(w)
                    if ti.static(deflate):
                        if deflated:
                            self.s.deflation.clear_worker(w)
                    self.backward_direction(w, q[2], q[3], beta, deflated)
                gen += 1
                aborted = aborted | self.sync_point(two, gen)
                if aborted:
                    break
                for w in range(wa, wb):
                    q = self.rows(w)
                    self.backward_direction(w, q[0], q[1], beta, deflated)
                if ti.static(deflate):                # y = E^-1 (g_0 + g_1) (worker 0)
                    if deflated:
                        gen += 1
                        self.sync_point(two, gen)
                        if wa == 0:
                            self.s.deflation.combine_workers()
                            self.s.deflation.solve_coarse()
                        gen += 1
                        self.sync_point(two, gen)
                for w in range(wa, wb):
                    q = self.rows(w)
                    self.partial[w, 4] = self.forward_product(q[0], q[1], deflated)
                gen += 1
                self.sync_point(two, gen)
                for w in range(wa, wb):
                    q = self.rows(w)
                    self.partial[w, 4] = self.partial[w, 4] + self.forward_product(q[2], q[3], deflated)
                gen += 1
                self.sync_point(two, gen)
                alpha = rz / self.combined(4)
                for w in range(wa, wb):
                    q = self.rows(w)
                    sums2 = self.update(q[0], q[1], alpha) + self.update(q[2], q[3], alpha)
                    self.partial[w, 5] = sums2[0]
                    self.partial[w, 6] = sums2[1]
                gen += 1
                self.sync_point(two, gen)
                rz_new = self.combined(5)
                hh = self.combined(6)
                it = k + 1
                if ratio2 * hh <= tol2 * bb:
                    gen += 1
                    rr = self.true_residual_sq(wa, wb, two, gen)
                    checks += 1
                    if rr <= tol2 * bb:
                        done = 1
                        break
                    ratio2 = rr / hh
                beta = rz_new / rz
                rz = rz_new
            if not done and aborted == 0:
                gen += 1
                rr = self.true_residual_sq(wa, wb, two, gen)
            if ti.static(deflate):                    # x = x~ + Z E^-1 Z^T (b - A x~)
                if deflated and aborted == 0:
                    for w in range(wa, wb):
                        q = self.rows(w)
                        self.residual_into_ap(q[0], q[1])
                        self.residual_into_ap(q[2], q[3])
                    gen += 1
                    self.sync_point(two, gen)
                    if wa == 0:
                        self.s.deflation.solve_restricted(self.s.Ap, self.ps.num_ordered[None])
                    gen += 1
                    self.sync_point(two, gen)
                    for w in range(wa, wb):
                        q = self.rows(w)
                        self.recover(q[0], q[1])
                        self.recover(q[2], q[3])
        if wa == 0:
            res = 0.0
            if bb > 0.0:
                res = ti.sqrt(rr / bb)
            self.s.scalars[0] = ti.cast(it, float)
            self.s.scalars[1] = res
            self.s.scalars[2] = ti.cast(checks, float)

    @ti.kernel
    def _run(self, tol: float, max_it: ti.i32, warm: ti.i32, two: ti.i32, spin_limit: ti.i32) -> ti.types.vector(4, float):
        """The whole solve, on two workers (``two`` = 1) or on one (0: worker 0 does both shares in turn); returns
        [iterations, residual, true-residual checks, aborted]. One compiled body with one call of ``solve`` serves
        both, so both do the same operations in the same order: the same bits (two kernels compiled from the same
        functions did not always: fast-math lets LLVM vectorise a reduction in one and not the other). The pressure
        is left alone: ``scatter_solution`` copies x after a solve that did not abort."""
        self.sync[ARRIVALS] = 0
        self.sync[ABORT] = 0
        self.sync[LIMIT] = spin_limit
        for item in range(2 * WORKER_STRIDE):
            if item % WORKER_STRIDE == 0:
                w = item // WORKER_STRIDE
                wa = w
                wb = w + 1
                if two == 0:
                    wa = 0
                    wb = 2
                if two != 0 or w == 0:
                    self.solve(wa, wb, two, tol, max_it, warm)
        return ti.Vector([self.s.scalars[0], self.s.scalars[1], self.s.scalars[2],
                          ti.cast(self.sync[ABORT], float)])

    def run(self, tol: float, max_it: int, warm: int, two: int):
        return self._run(tol, max_it, warm, two, self.spin_limit)

    def run_one_core(self, tol: float, max_it: int, warm: int):
        return self._run(tol, max_it, warm, 0, self.spin_limit)

    def run_two_cores(self, tol: float, max_it: int, warm: int):
        return self._run(tol, max_it, warm, 1, self.spin_limit)

class KernelChoice:
    """Which kernel runs the next solve, two workers or one: both give the same bits, so the choice is about speed
    only, made from the measured cost per iteration. Another process on the cores stalls the spinning workers
    (two such runs on two cores: 2.5x slower steps); a one-core solve between two-worker ones costs those that
    follow (each worker's half of the matrix has to come back into its core's cache: at 9k particles alternating
    runs measured 130-480 us per iteration against 125-150 us on two cores alone, 205 us on one). Hence:

    * at the start, after the two-worker solve that compiles, ``PROBE`` one-core solves give the one-core cost;
    * on two workers, the run stays there while the median of the last ``WINDOW`` solves is below ``MARGIN`` times
      that cost, and moves to one core when they are not (a lasting slow-down: another process took a core);
    * on one core (whose cost is then measured at every solve), ``PROBE`` two-worker solves are tried after
      ``interval`` solves (doubling, up to 1024, while they lose) and the run goes back when their median wins.
    """

    PROBE = 3
    WINDOW = 8
    MARGIN = 2.0   # leave two workers when twice as slow as one core: on the idle machine the medians of 8 crossed
    #                1.0 and 1.3 by noise alone at 5k-9k particles (3-70 % of the solves left on two workers), while
    #                another process on the cores makes them 3x slower or worse

    def __init__(self, two_cores: bool):
        self.two_cores = bool(two_cores)
        self.parallel = True                      # the kernel in use
        self.samples = {True: [], False: []}      # seconds per (iteration + 2), newest last
        self.compiled = False
        self.probing = 0                          # two-worker solves left in the current probe
        self.interval = 32
        self.since = 0
        self.aborts = 0

    def next(self) -> bool:
        """True: the two-worker kernel."""
        if not self.two_cores:
            return False
        if not self.compiled:
            return True
        if len(self.samples[False]) < self.PROBE:
            return False
        if not self.parallel and self.probing == 0 and self.since >= self.interval:
            self.probing = self.PROBE
            self.samples[True] = []
        return True if self.probing else self.parallel

    @staticmethod
    def _median(v):
        v = sorted(v)
        return v[len(v) // 2]

    def record(self, parallel: bool, seconds: float, iterations: int):
        """The wall time of a solve with ``iterations`` iterations on the kernel ``next`` chose."""
        if not self.compiled:                     # the first call compiles
            self.compiled = True
            return
        v = self.samples[parallel]
        v.append(seconds / (iterations + 2))
        del v[:-self.WINDOW]
        one = self.samples[False]
        if len(one) < self.PROBE:
            return
        if self.probing:
            self.probing -= 1
            if self.probing == 0:
                self.since = 0
                if self._median(self.samples[True]) < self._median(one):
                    self.parallel = True
                else:
                    self.interval = min(2 * self.interval, 1024)
        elif self.parallel:
            if len(self.samples[True]) >= self.PROBE and self._median(self.samples[True]) > self.MARGIN * self._median(one):
                self.parallel = False
                self.since = 0
                self.interval = 32
        else:
            self.since += 1

    def aborted(self):
        """The second worker did not run alongside the first for seconds: one core from now on."""
        self.aborts += 1
        self.two_cores = False
        self.parallel = False
