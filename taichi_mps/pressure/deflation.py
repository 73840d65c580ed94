"""Subdomain deflation of the PPE for MIC(0)-PCG (iterations that do not grow with N).

The coarse space Z holds one piecewise-constant vector per block of ``block`` x ``block`` elimination-order
cells (l0 wide) that contains a row of the system. With W = A Z and the coarse matrix E = Z^T A Z (symmetric
positive definite when A is), deflated CG (DEF1, Tang, Nabben, Vuik & Erlangga 2009, J. Sci. Comput. 39,
340-370) runs CG on P A, P = I - W E^-1 Z^T, which has the block-smooth modes (the hydrostatic mode under a free
surface far above) removed from its spectrum, and recovers x = x~ + Z E^-1 Z^T (b - A x~). The true residual of
that x equals the deflated residual P (b - A x~), so the stopping test of the solver is unchanged.

Everything here is ``ti.func`` called from the PCG's kernels (fields are updated as ``a = a + v``, never ``a += v``,
which Taichi makes atomic inside the two-worker kernel's parallel loop): the block map, W (a few slots per row),
E and its Cholesky factor on the envelope of each row (skyline storage) are rebuilt every solve (the matrix
changes every step); per CG iteration the solver scatters W^T t into the coarse vector, solves with the factor
and gathers W y, a few slots per row and two triangular sweeps over the coarse rows.

The coarse solves run on one core, so their cost is the envelope's: numbered slab by slab, a block couples to
the previous slab, and an envelope is about one slab of blocks wide. Each solve numbers the blocks along the
axis whose slabs hold the fewest (``narrowest_numbering``): row by row for a water column, column by column once
the water has spread over the floor. Numbered row by row, a layer 8x wider than deep at 80k particles had
envelopes of 116 blocks (17 column by column), and at 300k the factor and coarse solves took 28 % of the
pressure solve (235 blocks; 9 % column by column).

W, E, its factor and the coarse vectors are f64 at either precision: W's entries are block sums of Laplacian
rows, which nearly cancel (a row sums to ~0 inside the liquid) and lose their digits in f32; with W != A Z the
recovered x no longer has the deflated residual, and an f32 dam break at 40k particles diverged in 37 steps. With an
f32 matrix the solver's vectors and sums are f64 too (wide.py), so W E^-1 W^T t cancels without losing digits.
"""
import math

import numpy as np
import taichi as ti


@ti.data_oriented
class BlockDeflation:
    """Coarse space of blocks of the elimination-order grid; fields sized once from that grid."""

    def __init__(self, ps, ordering, block: int):
        self.ps = ps
        self.ordering = ordering   # the solver's elimination order (ordering.py)
        self.block = int(block)
        dim = ps.dim
        self.dim = dim
        shape = ordering.order_shape
        self.block_shape = tuple(int(math.ceil(s / self.block)) for s in shape)
        self.num_blocks = int(np.prod(self.block_shape))
        reach = int(math.floor(ps.search_radius / ps.l0)) + 1        # neighbour cells apart, per axis
        self.block_reach = (self.block - 1 + reach) // self.block   # neighbour blocks apart, per axis
        per_axis = 2 * self.block_reach + 1
        self.slots = per_axis ** dim                                 # distinct blocks a row can touch
        bw = 0                                                       # largest |block key difference| of a pair
        stride = 1
        for d in range(dim):
            bw += self.block_reach * stride
            stride *= self.block_shape[d]
        self.bandwidth = bw
        n = ps.n
        self.block_of = ti.field(ti.i32, n)                 # coarse index of each ordered row, -1 outside
        self.w_start = ti.field(ti.i32, n + 1)              # W = A Z in CSR: row q's blocks and values
        self.w_block = ti.field(ti.i32, n * self.slots)     # in [w_start[q], w_start[q + 1])
        self.w_val = ti.field(ti.f64, n * self.slots)      # coarse quantities in f64 at either precision
        # coarse unknowns held: the blocks n particles fill at 1.5 x the lattice's density, plus the grid's
        # perimeter in blocks; the search grid leaves room for splashes far above the tank, so most of its blocks
        # stay empty. A solve that needs more (a rare scattered state) runs undeflated (ok = 0).
        perimeter = 2 * sum(int(np.prod(self.block_shape)) // bs for bs in self.block_shape)
        self.capacity = min(self.num_blocks, int(1.5 * n / self.block ** dim) + perimeter + 16)
        self.coarse_of_key = ti.field(ti.i32, self.num_blocks)
        self.first = ti.field(ti.i32, self.capacity)        # first column of row c of E (its envelope)
        # E, then its Cholesky factor, in skyline storage: row c's envelope [first[c], c] from env_start[c]. Sized
        # for the row-major numbering (axis 0 fastest), whose envelopes stay within the band of block keys
        self.storage = self.capacity * (bw + 1)
        self.factor = ti.field(ti.f64, self.storage)
        self.env_start = ti.field(ti.i32, self.capacity + 1)
        # occupied blocks per slab across each axis (the slabs of axis d from line_start[d]), to pick the numbering
        self.line_start = [int(sum(self.block_shape[:d])) for d in range(dim)]
        self.line_count = ti.field(ti.i32, int(sum(self.block_shape)))
        self.slowest_axis = ti.field(ti.i32, ())            # the numbering's slowest axis, last solve
        self.g = ti.field(ti.f64, self.capacity)            # coarse right-hand side, then solution
        self.g_worker = None                                 # per-worker W^T t sums (two_domain.py)
        self.num_coarse = ti.field(ti.i32, ())
        self.ok = ti.field(ti.i32, ())

    # set-up ---------------------------------------------------------------------------------------
    @ti.func
    def block_key(self, i):
        """Row-major key of the block holding particle i's elimination-order cell (ordering.order_key)."""
        k = self.ordering.order_key[i]
        key = 0
        stride = 1
        for d in ti.static(range(self.dim)):
            c = k % self.ordering.order_shape[d]
            k = k // self.ordering.order_shape[d]
            key += (c // self.block) * stride
            stride *= self.block_shape[d]
        return key

    @ti.func
    def key_at(self, t, slow):
        """Block key (row-major, axis 0 fastest) of the t-th block when the blocks are listed with axis ``slow``
        slowest and the others in order."""
        rest = t
        key = 0
        stride = 1
        for d in ti.static(range(self.dim)):
            if d != slow:
                key += (rest % self.block_shape[d]) * stride
                rest = rest // self.block_shape[d]
            stride *= self.block_shape[d]
        stride = 1
        for d in ti.static(range(self.dim)):
            if d == slow:
                key += rest * stride
            stride *= self.block_shape[d]
        return key

    @ti.func
    def mark_blocks(self, solver, m):
        """coarse_of_key: 0 for the blocks holding a row in the system, -1 for the others; block_of[q]: the block
        key of row q, -1 for the identity rows (free surface, dummies); line_count: the marked blocks per slab."""
        for key in range(self.num_blocks):
            self.coarse_of_key[key] = -1
        for j in range(self.line_count.shape[0]):
            self.line_count[j] = 0
        for q in range(m):
            key = -1
            if solver.f.in_system[self.ordering.order[q]]:
                key = self.block_key(self.ordering.order[q])
                if self.coarse_of_key[key] != 0:         # the block's first row: count it in its slabs
                    self.coarse_of_key[key] = 0
                    rest = key
                    for d in ti.static(range(self.dim)):
                        j = self.line_start[d] + rest % self.block_shape[d]
                        self.line_count[j] = self.line_count[j] + 1
                        rest = rest // self.block_shape[d]
            self.block_of[q] = key

    @ti.func
    def narrowest_numbering(self) -> ti.i32:
        """The axis to number the blocks slowest along: the one whose slabs hold the fewest blocks (least sum of
        squared counts). Numbered slab by slab, a block couples to the previous slab, so E's envelope is about
        one slab wide and the Cholesky costs ~ sum of squared slab counts: for a water column the rows (the last
        axis slowest), once the water spreads over the floor the columns (a layer 8x wider than deep at 80k
        particles: envelopes of 116 blocks numbered by rows). From the slab counts of ``mark_blocks``."""
        slow = self.dim - 1
        best = ti.i64(1 << 62)
        for d in ti.static(range(self.dim)):
            cost = ti.cast(0, ti.i64)
            for j in range(self.line_start[d], self.line_start[d] + self.block_shape[d]):
                cost += ti.cast(self.line_count[j], ti.i64) * self.line_count[j]
            if cost <= best:                     # ties: the last axis (row by row in 2D)
                best = cost
                slow = d
        return slow

    @ti.func
    def number_blocks(self, m, slow):
        """block_of[q]: compact coarse index of each row in the system (its block's place with axis ``slow``
        slowest; block_of holds the block keys until then), -1 for the identity rows; returns the number of
        coarse unknowns."""
        k = 0
        for t in range(self.num_blocks):
            key = self.key_at(t, slow)
            if self.coarse_of_key[key] >= 0:
                self.coarse_of_key[key] = k
                k += 1
        for q in range(m):
            key = self.block_of[q]
            if key >= 0:
                self.block_of[q] = self.coarse_of_key[key]
        return k

    @ti.func
    def slot_of(self, base, b, end):
        """Position of block b in the row's entries [base, end), end if absent."""
        s = base
        while s < end and self.w_block[s] != b:
            s += 1
        return s

    @ti.func
    def assemble_w(self, solver, m, k):
        """W = A Z row by row (CSR) and the envelope of E: first[c], the least block coupled to block c."""
        for c in range(k):
            self.first[c] = c
        end = 0
        for q in range(m):
            base = end
            self.w_start[q] = base
            c = self.block_of[q]
            if c >= 0:
                self.w_block[base] = c                         # first entry: the row's own block, A_qq
                self.w_val[base] = ti.cast(solver.d[q], ti.f64)
                end = base + 1
                last_b = c                                     # the columns come in cell order (the upper part
                last_s = base                                  # reversed): runs of a block
                for part in ti.static(range(2)):               # the strict lower part, then the strict upper part
                    r = solver.row_part(q, part)
                    for e in range(r[0], r[1]):
                        b = self.block_of[solver.col[e]]
                        if b != last_b:
                            last_b = b
                            last_s = self.slot_of(base, b, end)
                            if last_s == end:
                                self.w_block[end] = b
                                self.w_val[end] = 0.0
                                end += 1
                        self.w_val[last_s] = self.w_val[last_s] + ti.cast(solver.val[e], ti.f64)
                for s in range(base, end):
                    self.first[c] = ti.min(self.first[c], self.w_block[s])
        self.w_start[m] = end

    @ti.func
    def envelope_offsets(self, k) -> ti.i32:
        """env_start from the envelopes; 0 if they exceed the storage."""
        self.env_start[0] = 0
        for c in range(k):
            self.env_start[c + 1] = self.env_start[c] + c - self.first[c] + 1
        return self.env_start[k] <= self.storage

    @ti.func
    def row_origin(self, c):
        """E's (c, b), first[c] <= b <= c, is factor[row_origin(c) + b] (the skyline)."""
        return self.env_start[c] - self.first[c]

    @ti.func
    def assemble_e(self, m, k):
        """E = Z^T W on the envelopes (lower triangle)."""
        for j in range(self.env_start[k]):
            self.factor[j] = 0.0
        for q in range(m):
            c = self.block_of[q]
            if c >= 0:
                for s in range(self.w_start[q], self.w_start[q + 1]):
                    b = self.w_block[s]
                    if b <= c:
                        e = self.row_origin(c) + b
                        self.factor[e] = self.factor[e] + self.w_val[s]

    @ti.func
    def cholesky(self, k) -> ti.i32:
        """E = L L^T on each row's envelope [first[c], c] (the fill stays inside it); 0 if E is not SPD."""
        ok = 1
        for c in range(k):
            fc = self.first[c]
            row = self.row_origin(c)                    # L[c, l] at factor[row + l]
            for b in range(fc, c):
                rb = self.row_origin(b)
                s = self.factor[row + b]   # f64 (the factor's type)
                for l in range(ti.max(fc, self.first[b]), b):
                    s -= self.factor[row + l] * self.factor[rb + l]
                self.factor[row + b] = s / self.factor[rb + b]
            s = self.factor[row + c]
            for l in range(fc, c):
                s -= self.factor[row + l] * self.factor[row + l]
            if s <= 0.0:
                ok = 0
                s = 1.0
            self.factor[row + c] = ti.sqrt(s)
        return ok

    @ti.func
    def setup(self, solver, m) -> ti.i32:
        """Block map, W, E and its factor for the rows the solver gathered; returns 1 when usable. The blocks are
        numbered along the narrowest slabs; should those envelopes not fit the storage, row by row."""
        self.mark_blocks(solver, m)
        slow = self.narrowest_numbering()
        k = self.number_blocks(m, slow)
        self.num_coarse[None] = k
        ok = 0
        if 0 < k <= self.capacity:
            self.assemble_w(solver, m, k)
            ok = self.envelope_offsets(k)
            if ok == 0 and slow != self.dim - 1:
                for q in range(m):                     # back to the block keys, then numbered row by row
                    c = self.block_of[q]
                    if c >= 0:
                        self.block_of[q] = self.block_key(self.ordering.order[q])
                slow = self.dim - 1
                k = self.number_blocks(m, slow)
                self.assemble_w(solver, m, k)
                ok = self.envelope_offsets(k)
            if ok:
                self.assemble_e(m, k)
                ok = self.cholesky(k)
        self.slowest_axis[None] = slow
        self.ok[None] = ok
        return ok

    # per iteration ---------------------------------------------------------------------------------
    @ti.func
    def clear_coarse(self):
        for c in range(self.num_coarse[None]):
            self.g[c] = 0.0

    @ti.func
    def restrict_row(self, q, v):
        """g += Z^T e_q v (the coarse sum of a vector, one row at a time)."""
        c = self.block_of[q]
        if c >= 0:
            self.g[c] = self.g[c] + ti.cast(v, ti.f64)

    @ti.func
    def solve_restricted(self, v: ti.template(), m):
        """g = E^-1 Z^T v over the m ordered rows."""
        self.clear_coarse()
        for q in range(m):
            self.restrict_row(q, v[q])
        self.solve_coarse()

    @ti.func
    def restrict_w_row(self, q, v):
        """g += W^T e_q v: (Z^T A t) accumulated as the rows of t are produced."""
        vv = ti.cast(v, ti.f64)
        for s in range(self.w_start[q], self.w_start[q + 1]):
            b = self.w_block[s]
            self.g[b] = self.g[b] + self.w_val[s] * vv

    def enable_workers(self):
        """Allocate the two workers' coarse sums (two_domain.py), once."""
        if self.g_worker is None:
            self.g_worker = ti.field(ti.f64, (2, self.capacity))

    @ti.func
    def clear_worker(self, w):
        for c in range(self.num_coarse[None]):
            self.g_worker[w, c] = 0.0

    @ti.func
    def restrict_w_row_worker(self, w, q, v):
        """g_w += W^T e_q v: restrict_w_row into worker w's sums."""
        vv = ti.cast(v, ti.f64)
        for s in range(self.w_start[q], self.w_start[q + 1]):
            b = self.w_block[s]
            self.g_worker[w, b] = self.g_worker[w, b] + self.w_val[s] * vv

    @ti.func
    def combine_workers(self):
        """g = g_0 + g_1."""
        for c in range(self.num_coarse[None]):
            self.g[c] = self.g_worker[0, c] + self.g_worker[1, c]

    @ti.func
    def solve_coarse(self):
        """g = E^-1 g with the factor: forward then backward substitution on the envelopes."""
        k = self.num_coarse[None]
        for c in range(k):
            row = self.row_origin(c)
            s = self.g[c]   # f64
            for l in range(self.first[c], c):
                s -= self.factor[row + l] * self.g[l]
            self.g[c] = s / self.factor[row + c]
        for cc in range(k):
            c = k - 1 - cc
            row = self.row_origin(c)
            y = self.g[c] / self.factor[row + c]
            self.g[c] = y
            for l in range(self.first[c], c):
                self.g[l] = self.g[l] - self.factor[row + l] * y

    @ti.func
    def w_row_product(self, q):
        """(W y)_q with y = g, in f64 (the solver's arithmetic, wide.py)."""
        s = ti.cast(0.0, ti.f64)
        for t in range(self.w_start[q], self.w_start[q + 1]):
            s += self.w_val[t] * self.g[self.w_block[t]]
        return s

    @ti.func
    def z_row_product(self, q):
        """(Z y)_q with y = g, in f64."""
        s = ti.cast(0.0, ti.f64)
        c = self.block_of[q]
        if c >= 0:
            s = self.g[c]
        return s
