"""MIC(0)-PCG in Eisenstat's form on two CPU cores: two domains and a separator.

The elimination order (``EliminationOrder.two_domains``, ordering.py) lists the rows of domain 0 (order-cell
columns left of a split column s), then domain 1 (columns from s + w on), then the separator (the w = ceil(search
radius / l0) columns between): no row of one domain couples to a row of the other, so the MIC(0) factor and both
triangular sweeps of each domain are independent, and only the separator's rows wait for both. s balances the two
domains' particles. Both domains are ordered row by row from the floor up, domain 0 x-ascending and domain 1
x-descending, so that each sweeps towards the separator (``EliminationOrder.two_domain_key``), the rows in staggered
pairs so that no two consecutive rows couple (``EliminationOrder.staggered_place``: the same factor). This is MIC(0)
of the same matrix in another order (one level of nested dissection): 6-10 % more iterations than the one-domain
order at 9k-20k particles (33 against 31 at 9k, 42 against 38 at 20k; 30 / 34 against 31 / 33 deflated at 80k /
300k), on two cores instead of one. With domain 1 x-ascending like domain 0, the separator lay behind domain 1's
sweep: 38, 49, 36 and 47 iterations.

One kernel runs the whole solve: a parallel loop whose two tasks are the two workers (Taichi's CPU range-for
gives each task 512 consecutive items, so items 0 and ``WORKER_STRIDE`` land on different tasks). The solve is a
sequence of phases numbered ``gen``; each has two shares, worker 0's rows (domain 0 and the separator) and worker
1's (domain 1), and a serial step (the deflation's coarse solves) is share 0 with nothing in share 1. Per CG
iteration: the separator's backward sweep; both domains' backward sweeps and forward sweeps; the separator's
forward sweep; the updates (and one more phase at a convergence check). Each dot product is summed per share (in
row order) and the two sums added in one order, so the result is the same on every run, whatever the timing and
whoever did which share, and the same compiled body runs both shares in turn on one core. ``solve`` is one loop over
the phases: the shares of the current one (``phase_share``: a branch per phase code), its sync point, then the next
phase, which every worker picks from the same sums. The claims, take-overs and waits below are thus compiled once,
not once per phase (inlined at each of the 16 phase sites they doubled the kernel's compile time: a cold first step
at 9k particles took 29 s), and each row pass appears once: the kernel compiles in ~6 s, the first step in ~9 s.

The shares are claimed, not owned (atomic max of ``gen`` on a per-share counter, sequentially consistent in
Taichi's LLVM code, as are the arrival counter and the other flags, so the stores before them are visible after):

* a worker claims its own share of the next phase as soon as it leaves a sync point, does it, and then takes the
  other worker's share too if that one is still unclaimed after ``GRACE_US`` (the other thread has not started,
  or another process holds its core). It then runs solo, and the other, finding its share taken, is *off*;
* an off worker waits for a solo worker's iteration start, where the solo one publishes the loop's state (k,
  beta, r^.z, the check ratio) and leaves ``WINDOW_US`` for the off one to claim its share of that phase; it then
  runs on from there as if it had never left. It leaves the solve if no phase ends for ``PATIENCE_US`` (plus
  ``PATIENCE_US_PER_ROW`` per row): the solo worker is then not running beside it, and spinning would take its
  core. Without this, a worker waited for the other at every sync point: when Taichi's two threads started on one
  core, or another process held one, each wait lasted a scheduler time slice;
* a sync point waits until both shares of the phase are done (an arrival counter). A worker that waits more than
  ``SPIN_LIMIT`` spins (seconds: the other was descheduled inside a share that long) raises a shared abort flag;
  both leave, and the solver runs the one-core kernel on the same system instead (``SerialPCG.solve``). The
  two-worker kernel leaves the pressure field alone (``scatter_solution`` copies the solution after it), so that
  fallback starts from the same warm start.

Times are converted to spins once (``spins_per_us``: an atomic read-modify-write per spin took ~1 ns on one 2-core
VM and ~35 ns on another).

Fields written inside the parallel loop are written as ``a[q] = a[q] + v``, never ``a[q] += v``: Taichi turns an
augmented assignment to a global field inside a parallel loop into an atomic add.
"""
import time

import numpy as np
import taichi as ti

from .wide import wide, zero

WORKER_STRIDE = 1024
SPIN_LIMIT = 1 << 27
GRACE_US = 20.0      # how long a worker waits for the other to claim its share before taking it over
WINDOW_US = 5.0      # how long a worker running solo leaves the other to rejoin at the start of an iteration
PATIENCE_US, PATIENCE_US_PER_ROW = 100.0, 0.02   # how long an off worker waits for a phase to end before it leaves
# slots of sync, on separate cache lines: LIMIT + 1, 2, 3 hold the grace, the window and the patience in spins,
# LIMIT + 4..6 the test hook; VERSION + 1..3 the state published for a rejoining worker (ints; the floats: snap)
ARRIVALS, LIMIT, ABORT, CLAIMED, TAKE_OVERS, FINISHED, VERSION = 16, 32, 48, 64, 96, 112, 128
SHARES = LIMIT + 7   # 2, read from memory as the shares' loop count: with the constant 2, LLVM unrolls the loops
#                      and the plain two-domain run's bits changed (state_hash two_domains after 30 steps)
OFF, SOLO = 0, 1   # slots of a worker's row of state
# the phases of a solve (codes, in the order they run; gen numbers the phases as they run). An iteration: the two
# backward sweeps, (deflated: the coarse solve between them,) the two forward sweeps with the products, the update,
# and (when the split residual says it may have converged) a check of the true residual
(GATHER, START, DEF_SETUP, DEF_START, FORWARD_DOMAINS, FORWARD_SEPARATOR, BACKWARD_SEPARATOR, BACKWARD_DOMAINS, COARSE,
 PRODUCT_DOMAINS, PRODUCT_SEPARATOR, UPDATE, CHECK, FINAL_CHECK, DEF_RESIDUAL, DEF_SOLVE, DEF_RECOVER, END) = range(18)


@ti.data_oriented
class TwoDomainSolve:
    """The two-worker kernel of a ``SerialPCG`` (its serial CSR fields, MIC(0) in Eisenstat's form, deflated or not)."""

    def __init__(self, solver, spin_limit: int = SPIN_LIMIT, hooks: bool = False):
        """spin_limit: a test lowers it to force an abort. hooks: compile the test hook ``hold`` in (worker 1 holds
        back at the start of phase hold[0]: before claiming its share, until worker 0 takes it, when hold[1] = 1;
        after claiming it, for hold[2] spins, when hold[1] = 2); off, it costs nothing."""
        self.s = solver
        self.ps = solver.ps
        self.ordering = solver.ordering
        self.spin_limit = int(spin_limit)
        self.hooks = bool(hooks)
        self.hold = (0, 0, 0)
        self.sync = ti.field(ti.i32, 144)
        self.snap = ti.field(ti.f64, 16)          # the solver's sums are f64 at either precision (wide.py)
        self.state = ti.field(ti.i32, (2, 32))   # per worker: OFF, SOLO; a worker's row is 128 bytes
        self.turns = ti.field(ti.i32, (2, 2))    # worker w's shares in its turns: (w, 1 - w), read from memory: with
        #                                          the share index computed (w = j on one core), LLVM specialised the
        #                                          one-core path, and its bits differed from the two-core path's
        self.turns.from_numpy(np.array([[0, 1], [1, 0]], dtype=np.int32))
        per_us = self.spins_per_us()
        self.grace, self.window = max(1, int(GRACE_US * per_us)), max(1, int(WINDOW_US * per_us))
        self.patience = max(1, int(max(PATIENCE_US, PATIENCE_US_PER_ROW * solver.x.shape[0]) * per_us))
        self.partial = ti.field(ti.f64, (2, 16))  # per-worker sums; a worker's row is 128 bytes
        if solver.deflate:
            solver.deflation.enable_workers()

    # synchronisation -------------------------------------------------------------------------------
    @ti.kernel
    def _spin(self, n: ti.i32) -> ti.i32:
        """n spins of the waits' loop (an atomic read of a slot that stays 0)."""
        k = 0
        for _ in range(1):
            while k < n and ti.atomic_add(self.sync[ABORT + 8], 0) == 0:
                k += 1
        return k

    def spins_per_us(self) -> float:
        """Spins of a wait per microsecond on this machine (measured: ~1000 on one 2-core VM, ~30 on another), so
        that the grace and the window are times."""
        self._spin(1)
        best = float("inf")
        n = 1 << 14
        for _ in range(3):
            t0 = time.perf_counter()
            self._spin(n)
            best = min(best, time.perf_counter() - t0)
        return n / max(best * 1e6, 1e-3)

    @ti.func
    def wait(self, gen) -> ti.i32:
        """Wait until both shares of every phase up to ``gen`` are done; returns the abort flag."""
        spins = 0
        while ti.atomic_add(self.sync[ARRIVALS], 0) < 2 * gen:
            spins += 1
            if spins > self.sync[LIMIT]:
                ti.atomic_max(self.sync[ABORT], 1)
            if spins % 1024 == 0:
                if ti.atomic_add(self.sync[ABORT], 0) != 0:
                    break
        return ti.atomic_add(self.sync[ABORT], 0)

    @ti.func
    def claim(self, w, gen) -> ti.i32:
        """Take share w of phase ``gen``: 1 unless the other worker took it first."""
        return ti.atomic_max(self.sync[CLAIMED + 16 * w], gen) < gen

    @ti.func
    def take_own(self, me, two, gen):
        """Claim this worker's share of the next phase ``gen`` (at the start and right after each sync point).
        Failing means the other worker took it, having found this one absent: this one is off until it rejoins."""
        if two:
            if self.state[me, OFF] == 0:
                if ti.static(self.hooks):
                    if me == 1 and gen == self.sync[LIMIT + 4] and self.sync[LIMIT + 5] == 1:   # hold: before
                        spins = 0
                        while ti.atomic_add(self.sync[CLAIMED + 16], 0) < gen and spins < self.sync[LIMIT]:
                            spins += 1
                if not self.claim(me, gen):
                    self.state[me, OFF] = 1
                elif ti.static(self.hooks):
                    if me == 1 and gen == self.sync[LIMIT + 4] and self.sync[LIMIT + 5] == 2:   # hold: after
                        spins = 0
                        while spins < self.sync[LIMIT + 6] and ti.atomic_add(self.sync[ABORT], 0) == 0:
                            spins += 1

    @ti.func
    def share(self, j, me, two, gen, entry) -> ti.i32:
        """Which share of phase ``gen`` this worker does in its turn j (0: its own, 1: the other's), -1 for none.
        One core: both in turn. Two workers: its own, claimed at the last sync point; then the other's if the other
        worker has not claimed it within the grace (it is descheduled, or off): this worker then runs solo, leaving
        the other a short window to rejoin at the start of each iteration (``entry``: phase 1 of an iteration)."""
        w = -1
        if two == 0:
            w = self.turns[0, j]
        elif self.state[me, OFF] == 0:
            if j == 0:
                w = self.turns[me, 0]
            else:
                other = self.turns[me, 1]
                limit = self.sync[LIMIT + 1]
                if self.state[me, SOLO]:
                    limit = 0
                    if entry:
                        limit = self.sync[LIMIT + 2]
                spins = 0
                while spins < limit and ti.atomic_add(self.sync[CLAIMED + 16 * other], 0) < gen:
                    spins += 1
                if self.claim(other, gen):
                    w = other
                    if self.state[me, SOLO] == 0:
                        self.state[me, SOLO] = 1
                        ti.atomic_add(self.sync[TAKE_OVERS], 1)
                elif self.state[me, SOLO]:        # the other worker claimed it: it rejoined
                    self.state[me, SOLO] = 0
        return w

    @ti.func
    def publish(self, k, gen, checks, deflated, beta, rz, ratio2, bb):
        """A solo worker, at the start of iteration k (whose first phase is ``gen``): the state a worker that is off
        needs to rejoin there. The version is stored last (a sequentially consistent atomic)."""
        self.sync[VERSION + 1] = k
        self.sync[VERSION + 2] = checks
        self.sync[VERSION + 3] = deflated
        self.snap[0] = beta
        self.snap[1] = rz
        self.snap[2] = ratio2
        self.snap[3] = bb
        ti.atomic_max(self.sync[VERSION], gen)

    @ti.func
    def rejoin(self, me):
        """An off worker waits for a published iteration start and claims its share of that phase; it stays off if
        the solo worker took that share first (it tries the next one), if the solve ends without it, or if no phase
        ends for ``LIMIT + 3`` spins: the solo worker is then not running beside it (the two threads share a core,
        or another process holds the other one), and spinning on would only take time from it. Returns the phase
        it rejoined at (0: none)."""
        tried = 0
        at = 0
        seen = ti.atomic_add(self.sync[ARRIVALS], 0)
        idle = 0
        while at == 0 and idle < self.sync[LIMIT + 3] and ti.atomic_add(self.sync[FINISHED], 0) == 0:
            v = ti.atomic_add(self.sync[VERSION], 0)
            if v > tried:
                tried = v
                if self.claim(me, v):
                    at = v
            arrivals = ti.atomic_add(self.sync[ARRIVALS], 0)
            idle += 1
            if arrivals != seen:
                seen = arrivals
                idle = 0
        if at:
            self.state[me, OFF] = 0
        return at

    @ti.func
    def done(self, two):
        """A share of the current phase is done."""
        if two:
            ti.atomic_add(self.sync[ARRIVALS], 1)

    # row-range passes ---------------------------------------------------------------------------------
    @ti.func
    def residual(self, lo, hi) -> ti.types.vector(2, ti.f64):
        """r = b - A x on rows [lo, hi); returns [sum b^2, sum r^2]."""
        bb = zero()
        rr = zero()
        for q in range(lo, hi):
            r = self.s.b[q] - self.s.row_product(q, self.s.x)
            self.s.r[q] = r
            bb += self.s.b[q] * self.s.b[q]
            rr += r * r
        return ti.Vector([bb, rr], ti.f64)

    @ti.func
    def forward(self, lo, hi):
        """r^ = (P + L)^-1 r on rows [lo, hi), in place."""
        self.s.forward_rows(self.s.r, self.s.r, lo, hi)

    @ti.func
    def split_start(self, lo, hi) -> ti.types.vector(2, ti.f64):
        """z = P r^, p^ = 0; returns [r^ . z, |r^|^2]."""
        rz = zero()
        hh = zero()
        for q in range(lo, hi):
            self.s.z[q] = self.s.pdiag[q] * self.s.r[q]
            self.s.p[q] = 0.0
            rz += self.s.r[q] * self.s.z[q]
            hh += self.s.r[q] * self.s.r[q]
        return ti.Vector([rz, hh], ti.f64)

    @ti.func
    def backward_direction(self, w, lo, hi, beta, deflated):
        """p^ = z + beta p^ and t = (P + L^T)^-1 p^ on rows [lo, hi), last row first (deflated: W^T t into
        worker w's coarse sums as t is produced)."""
        for qq in range(hi - lo):
            q = hi - 1 - qq
            pq_ = self.s.z[q] + beta * self.s.p[q]
            self.s.p[q] = pq_
            y = pq_
            for e in range(self.s.row_upper[q], self.s.row_end[q]):
                y -= wide(self.s.val[e]) * self.s.t[self.s.col[e]]
            self.s.t[q] = y * self.s.pinv[q]
            if ti.static(self.s.deflate):
                if deflated:
                    self.s.deflation.restrict_w_row_worker(w, q, self.s.t[q])

    @ti.func
    def forward_product(self, lo, hi, deflated) -> ti.f64:
        """s = (P + L)^-1 (p^ + (D - 2P) t - W y) into Ap on rows [lo, hi); returns sum p^ . (t + s)."""
        pq = zero()
        for q in range(lo, hi):
            y = self.s.p[q] + (wide(self.s.d[q]) - 2.0 * self.s.pdiag[q]) * self.s.t[q]
            if ti.static(self.s.deflate):
                if deflated:
                    y -= self.s.deflation.w_row_product(q)
            for e in range(self.s.row_start[q], self.s.row_mid[q]):
                y -= wide(self.s.val[e]) * self.s.Ap[self.s.col[e]]
            self.s.Ap[q] = y * self.s.pinv[q]
            pq += self.s.p[q] * (self.s.t[q] + self.s.Ap[q])
        return pq

    @ti.func
    def update(self, lo, hi, alpha) -> ti.types.vector(2, ti.f64):
        """x += alpha t, r^ -= alpha (t + s), z = P r^; returns [r^ . z, |r^|^2]."""
        rz = zero()
        hh = zero()
        for q in range(lo, hi):
            self.s.x[q] = self.s.x[q] + alpha * self.s.t[q]
            r = self.s.r[q] - alpha * (self.s.t[q] + self.s.Ap[q])
            self.s.r[q] = r
            z = self.s.pdiag[q] * r
            self.s.z[q] = z
            rz += r * z
            hh += r * r
        return ti.Vector([rz, hh], ti.f64)

    @ti.func
    def lower_norm(self, lo, hi) -> ti.f64:
        """sum |((P + L) r^)_q|^2 over rows [lo, hi): the true residual's share."""
        acc = zero()
        for q in range(lo, hi):
            y = self.s.lower_row_product(q, self.s.r)
            acc += y * y
        return acc

    @ti.func
    def deflate_rows(self, lo, hi) -> ti.f64:
        """r -= W y (y = E^-1 Z^T r) on rows [lo, hi); returns their sum r^2."""
        rr = zero()
        for q in range(lo, hi):
            r = self.s.r[q] - self.s.deflation.w_row_product(q)
            self.s.r[q] = r
            rr += r * r
        return rr

    @ti.func
    def residual_into_ap(self, lo, hi):
        """Ap = b - A x on rows [lo, hi)."""
        for q in range(lo, hi):
            self.s.Ap[q] = self.s.b[q] - self.s.row_product(q, self.s.x)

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
        n0 = self.ordering.domain_split[1]
        n01 = n0 + self.ordering.domain_split[2]
        out = ti.Vector([0, n0, n01, self.ordering.num_ordered[None]])
        if w == 1:
            out = ti.Vector([n0, n01, n01, n01])
        return out

    @ti.func
    def sync_point(self, me, two, gen) -> ti.i32:
        """The end of phase ``gen``. Two workers: wait for both of its shares, then claim this worker's share of the
        next phase (a worker that is off does neither); returns the abort flag. One core: a sequentially consistent
        atomic that does nothing but keep the compiler from carrying a stored sum past it, as a wait does."""
        aborted = 0
        if two:
            if self.state[me, OFF] == 0:
                aborted = self.wait(gen)
                self.take_own(me, two, gen + 1)
        else:
            ti.atomic_add(self.sync[ARRIVALS], 0)
        return aborted

    @ti.func
    def is_off(self, me, two) -> ti.i32:
        out = 0
        if two:
            out = self.state[me, OFF]
        return out

    @ti.func
    def combined(self, slot) -> ti.f64:
        return self.partial[0, slot] + self.partial[1, slot]

    @ti.func
    def after_iterations(self, deflated) -> ti.i32:
        """The phase after the last check of the iterations: the deflated solution's recovery, or the end."""
        out = END
        if deflated:
            out = DEF_RESIDUAL
        return out

    @ti.func
    def part(self, q, k) -> ti.types.vector(2, ti.i32):
        """[lo, hi) of part k of a share's rows (``rows``): 0 the domain's, 1 the separator's."""
        out = ti.Vector([q[0], q[1]])
        if k == 1:
            out = ti.Vector([q[2], q[3]])
        return out

    @ti.func
    def phase_share(self, phase, w, warm, beta, alpha, deflated):
        """Share w of ``phase`` (a phase code): the passes over its rows, its sums into ``partial[w]`` (slots 0-7).
        A serial phase is share 0; share 1 of it does nothing. Each pass appears once (on the rows of one part, or
        summed over both in a loop whose count is read from memory, so that LLVM does not copy its body), which
        keeps the kernel's compile time down."""
        q = self.rows(w)
        on_separator = phase == START or phase == FORWARD_SEPARATOR or phase == BACKWARD_SEPARATOR or \
            phase == PRODUCT_SEPARATOR
        one = self.part(q, ti.cast(on_separator, ti.i32))   # the rows of a single-part pass
        if phase == GATHER:                          # every row gathered, the domains factored (below)
            for k in range(self.sync[SHARES]):
                r = self.part(q, k)
                self.s.gather_rows(r[0], r[1], r[0] * self.ps.max_neighbours, warm)   # from the range's own entry
                self.s.upper_sums(r[0], r[1])
        if phase == GATHER or phase == START:        # MIC(0): the domain's diagonal, then the separator's
            self.s.factor_rows(one[0], one[1])
        if phase == FORWARD_DOMAINS or phase == FORWARD_SEPARATOR:
            self.forward(one[0], one[1])
        if phase == BACKWARD_SEPARATOR or phase == BACKWARD_DOMAINS:   # BACKWARD_SEPARATOR: an iteration's first
            if ti.static(self.s.deflate):
                if deflated and phase == BACKWARD_SEPARATOR:
                    self.s.deflation.clear_worker(w)
            self.backward_direction(w, one[0], one[1], beta, deflated)
        if (phase == BACKWARD_DOMAINS and deflated == 0) or phase == PRODUCT_DOMAINS or phase == PRODUCT_SEPARATOR:
            base = zero()                            # deflated: y between the sweeps, in phases of their own
            if phase == PRODUCT_SEPARATOR:
                base = self.partial[w, 4]
            self.partial[w, 4] = base + self.forward_product(one[0], one[1], deflated)
        if phase == START or phase == FORWARD_SEPARATOR or phase == UPDATE or phase == CHECK or \
                phase == FINAL_CHECK or phase == DEF_START or phase == DEF_RESIDUAL or phase == DEF_RECOVER:
            sums = ti.Vector([0.0, 0.0], ti.f64)     # passes over both parts, summed in part order
            for k in range(self.sync[SHARES]):
                r = self.part(q, k)
                if phase == START:                   # r = b - A x: [b^2, r^2]
                    sums += self.residual(r[0], r[1])
                elif phase == FORWARD_SEPARATOR:
                    sums += self.split_start(r[0], r[1])
                elif phase == UPDATE:
                    sums += self.update(r[0], r[1], alpha)
                elif phase == CHECK or phase == FINAL_CHECK:   # |b - A x|^2 = |(P + L) r^|^2
                    sums[0] += self.lower_norm(r[0], r[1])
                elif ti.static(self.s.deflate):
                    if phase == DEF_START:           # DEF1: r~ = P r = r - W E^-1 Z^T r
                        sums[1] += self.deflate_rows(r[0], r[1])
                    elif phase == DEF_RESIDUAL:      # x = x~ + Z E^-1 Z^T (b - A x~)
                        self.residual_into_ap(r[0], r[1])
                    else:
                        self.recover(r[0], r[1])
            if phase == START:
                self.partial[w, 0] = sums[0]
                self.partial[w, 1] = sums[1]
            elif phase == FORWARD_SEPARATOR:
                self.partial[w, 2] = sums[0]
                self.partial[w, 3] = sums[1]
            elif phase == UPDATE:
                self.partial[w, 5] = sums[0]
                self.partial[w, 6] = sums[1]
            elif phase == CHECK or phase == FINAL_CHECK:
                self.partial[w, 7] = sums[0]
            elif phase == DEF_START:
                self.partial[w, 1] = sums[1]
        if ti.static(self.s.deflate):                # the serial steps (share 0)
            if w == 0:
                if phase == DEF_SETUP:
                    m = self.ordering.num_ordered[None]
                    self.sync[ABORT + 4] = self.s.deflation.setup(self.s, m)
                    if self.sync[ABORT + 4]:
                        self.s.deflation.solve_restricted(self.s.r, m)
                elif phase == COARSE:                # y = E^-1 (g_0 + g_1)
                    self.s.deflation.combine_workers()
                    self.s.deflation.solve_coarse()
                elif phase == DEF_SOLVE:
                    self.s.deflation.solve_restricted(self.s.Ap, self.ordering.num_ordered[None])

    @ti.func
    def solve(self, me, two, tol, max_it, warm):
        """The PCG solve as worker ``me`` when two workers run (``two``), or as both in turn on one core: a loop over
        phases, numbered ``gen``, each of two shares (``phase_share``) and ending at a sync point, after which every
        worker picks the next phase from the same sums. Every sum is per share, then share 0's + share 1's, whoever
        did them: the same bits on one core, on two, or when one worker took over the other's shares. A worker that
        is off at a phase's start rejoins at a solo worker's iteration start, with its state, or leaves."""
        tol2 = tol * tol
        gen = 0
        phase = GATHER
        aborted = 0
        bb = zero()
        rr = zero()
        rz = zero()
        rz_new = zero()
        hh = zero()
        ratio2 = zero()
        beta = zero()
        alpha = zero()
        it = 0
        k = 0
        checks = 0
        deflated = 0
        self.take_own(me, two, 1)
        while phase != END:
            gen += 1
            if self.is_off(me, two):
                at = self.rejoin(me)
                phase = END
                if at:
                    gen = at
                    phase = BACKWARD_SEPARATOR
                    k = self.sync[VERSION + 1]
                    checks = self.sync[VERSION + 2]
                    deflated = self.sync[VERSION + 3]
                    beta = self.snap[0]
                    rz = self.snap[1]
                    ratio2 = self.snap[2]
                    bb = self.snap[3]
                    it = k
            elif phase == BACKWARD_SEPARATOR and two:
                if self.state[me, SOLO]:
                    self.publish(k, gen, checks, deflated, beta, rz, ratio2, bb)
            if phase == BACKWARD_SEPARATOR and k >= max_it:
                phase = FINAL_CHECK                   # with the gen a solo worker published: one that rejoins
                #                                       here does its share of the final check
            if phase != END:
                for j in range(self.sync[SHARES]):
                    w = self.share(j, me, two, gen, phase == BACKWARD_SEPARATOR)
                    if w >= 0:
                        self.phase_share(phase, w, warm, beta, alpha, deflated)
                        self.done(two)
                if phase != DEF_RECOVER:              # the last phase: the kernel's end joins the workers
                    aborted = aborted | self.sync_point(me, two, gen)
                nxt = phase + 1                      # the next phase (by default the next code), from the sums
                if aborted:                          # that every worker holds
                    nxt = END
                elif phase == START:
                    bb = self.combined(0)
                    rr = self.combined(1)
                    nxt = END
                    if rr > tol2 * bb and bb > 0.0:
                        nxt = FORWARD_DOMAINS
                        if ti.static(self.s.deflate):
                            nxt = DEF_SETUP
                elif phase == DEF_SETUP:
                    deflated = self.sync[ABORT + 4]
                    if deflated == 0:
                        nxt = FORWARD_DOMAINS
                elif phase == DEF_START:
                    rr = self.combined(1)
                elif phase == FORWARD_SEPARATOR:
                    rz = self.combined(2)
                    hh = self.combined(3)
                    ratio2 = rr / hh
                    beta = 0.0
                    k = 0
                elif phase == BACKWARD_DOMAINS:
                    if deflated == 0:
                        nxt = PRODUCT_SEPARATOR
                elif phase == PRODUCT_SEPARATOR:
                    alpha = rz / self.combined(4)
                elif phase == UPDATE or phase == CHECK:
                    nxt = BACKWARD_SEPARATOR          # the next iteration, unless
                    if phase == UPDATE:
                        rz_new = self.combined(5)
                        hh = self.combined(6)
                        it = k + 1
                        if ratio2 * hh <= tol2 * bb:  # the split residual says it may have converged
                            nxt = CHECK
                    else:
                        rr = self.combined(7)
                        checks += 1
                        if rr <= tol2 * bb:
                            nxt = self.after_iterations(deflated)
                        else:
                            ratio2 = rr / hh
                    if nxt == BACKWARD_SEPARATOR:
                        beta = rz_new / rz
                        rz = rz_new
                        k += 1
                elif phase == FINAL_CHECK:
                    rr = self.combined(7)
                    nxt = self.after_iterations(deflated)
                phase = nxt
        if self.is_off(me, two) == 0:                # both workers hold the same values: the same bits
            if two:
                ti.atomic_max(self.sync[FINISHED], 1)
            res = 0.0
            if bb > 0.0:
                res = ti.cast(ti.sqrt(rr / bb), float)
            self.s.scalars[0] = ti.cast(it, float)
            self.s.scalars[1] = res
            self.s.scalars[2] = ti.cast(checks, float)

    @ti.kernel
    def _run(self, tol: float, max_it: ti.i32, warm: ti.i32, two: ti.i32, spin_limit: ti.i32, grace: ti.i32,
             window: ti.i32, patience: ti.i32, hold: ti.types.vector(3, ti.i32)) -> ti.types.vector(5, float):
        """The whole solve, on two workers (``two`` = 1) or on one (0: worker 0 does both shares in turn); returns
        [iterations, residual, true-residual checks, aborted, take-overs (times a worker took the other's shares)]. One
        compiled body with one call of ``solve`` serves both, so both do the same operations in the same order: the
        same bits (two kernels compiled from the same functions did not always: fast-math lets LLVM vectorise a
        reduction in one and not the other). The pressure is left alone: ``scatter_solution`` copies x after a
        solve that did not abort."""
        self.sync[ARRIVALS] = 0
        self.sync[ABORT] = 0
        self.sync[LIMIT] = spin_limit
        self.sync[LIMIT + 1] = grace
        self.sync[LIMIT + 2] = window
        self.sync[LIMIT + 3] = patience
        self.sync[LIMIT + 4] = hold[0]
        self.sync[LIMIT + 5] = hold[1]
        self.sync[LIMIT + 6] = hold[2]
        self.sync[SHARES] = 2
        self.sync[FINISHED] = 0
        self.sync[VERSION] = 0
        self.sync[CLAIMED] = 0
        self.sync[CLAIMED + 16] = 0
        self.sync[TAKE_OVERS] = 0
        for w in ti.static(range(2)):
            self.state[w, OFF] = 0
            self.state[w, SOLO] = 0
        for item in range(2 * WORKER_STRIDE):
            if item % WORKER_STRIDE == 0:
                me = item // WORKER_STRIDE
                if two != 0 or me == 0:
                    self.solve(me, two, tol, max_it, warm)
        return ti.Vector([self.s.scalars[0], self.s.scalars[1], self.s.scalars[2],
                          ti.cast(self.sync[ABORT], float), ti.cast(self.sync[TAKE_OVERS], float)])

    def run(self, tol: float, max_it: int, warm: int, two: int):
        return self._run(tol, max_it, warm, two, self.spin_limit, self.grace, self.window, self.patience,
                         ti.Vector(self.hold))

    def run_one_core(self, tol: float, max_it: int, warm: int):
        return self.run(tol, max_it, warm, 0)

    def run_two_cores(self, tol: float, max_it: int, warm: int):
        return self.run(tol, max_it, warm, 1)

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
