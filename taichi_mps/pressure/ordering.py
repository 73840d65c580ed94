"""The elimination order of the serial PCG (pcg_serial.py): the order its CSR rows, MIC(0) factor and sweeps run in.

A second counting sort of the particles, on cells of size l0 (the search grid's cells are the search radius
wide): rows of cells bottom to top, x fastest (17-20 % fewer MIC-PCG iterations than the search-grid order), two
rows at a time in staggered pairs (``staggered_place``), so that no two consecutive rows of the sweeps couple.
With ``two_domains`` (the two-worker solve, two_domain.py) the order lists two domains and then the separator
between them, so that no row of one domain couples to a row of the other.

Within a cell the particles keep their index order (a stable counting sort, serial or parallel as the particle
system's ``parallel_sort``): the order, and every sum over it, is the same at any thread count.
"""
import math

import numpy as np
import taichi as ti

from ..geometry import GHOST
from ..backend.sorting import parallel_counting_sort, scan_blocks


@ti.data_oriented
class EliminationOrder:
    """The rows of the pressure solve in elimination order, rebuilt by ``build`` before every solve.

    ``order[q]``: the particle of row q (q < ``num_ordered[None]``); ``order_rank[i]``: the row of particle i (-1:
    a ghost); ``order_key[i]``: particle i's order cell (row-major, x fastest; the deflation's blocks group these
    cells); with ``two_domains``, ``domain_split``: the split column s and the rows of domain 0, of domain 1 and of
    the separator. Set ``two_domains`` before the first ``build`` (it is compiled in).
    """

    def __init__(self, ps):
        self.ps = ps
        n, dim, l0 = ps.n, ps.dim, ps.l0
        self.dim, self.l0, self.box_lo = dim, l0, ps.box_lo
        self.order_shape = tuple(int(math.ceil((h - lo) / l0)) for lo, h in zip(ps.box_lo, ps.box_hi))
        self.num_order_cells = int(np.prod(self.order_shape))
        # The order's fields form an SNode tree of their own, apart from the solver's: with them (num_ordered, the
        # loops' row count, among them) in the tree of the vectors the sweeps write, LLVM compiled the one-domain
        # MIC(0)-PCG loops differently, and the bits changed (tools/state_hash.py, the default configuration).
        # Before, they were fields of the particle system, in its tree; a tree of their own gives the same bits.
        fb = ti.FieldsBuilder()

        def field(shape=None):
            f = ti.field(ti.i32)
            (fb.dense(ti.i, shape) if shape else fb).place(f)
            return f

        self.order_count = field(self.num_order_cells)
        self.order_start = field(self.num_order_cells + 1)
        self.order_key = field(n)          # the particle's order cell (row-major, x fastest)
        self.order_sort_key = field(n)     # the cell's place in the elimination order (the sort key)
        # two-domain order (workers = 2): columns of order cells [0, s) first, then [s + w, nx), then the separator
        # [s, s + w), w = ceil(search radius / l0) columns wide, so that no row of the first domain couples to a row
        # of the second; s balances the two domains' particles
        self.two_domains = False   # set by the serial PCG (workers = 2) before the first solve
        self.separator_width = int(math.ceil(ps.search_radius / l0 - 1e-9))
        # rows of order cells are listed in pairs, staggered (staggered_place): coupled cells lie at most
        # separator_width columns apart, so the stagger keeps every coupled pair in the row-by-row order's sequence
        # (the same MIC(0) factor) and no two consecutive rows of the solve couple
        self.stagger = self.separator_width + 1
        self.order_rows = self.num_order_cells // self.order_shape[0]
        self.column_count = field(self.order_shape[0])
        self.domain_split = field(4)       # s, rows of domain 0, of domain 1, of the separator
        self.order = field(n)              # particle indices in elimination order
        self.order_rank = field(n)         # position of each particle in that order (-1: ghost)
        self.num_ordered = field()
        self.scan_block = field(scan_blocks(self.num_order_cells))   # the parallel sort's chunk totals
        self.tree = fb.finalize()

    @ti.func
    def order_cell(self, x):
        k = 0
        for dd in ti.static(range(self.dim)):
            d = ti.static(self.dim - 1 - dd)
            c = ti.cast(ti.floor((x[d] - self.box_lo[d]) / self.l0), ti.i32)
            c = ti.min(ti.max(c, 0), self.order_shape[d] - 1)
            k = k * self.order_shape[d] + c
        return k

    @ti.func
    def staggered_place(self, x, row, width):
        """Place of order cell (x, row) among the cells of a block of columns ``width`` wide, x counted from where
        its sweeps start, rows from the floor up (a bijection onto [0, width * rows)). Rows go in pairs (2P, 2P + 1),
        and a pair's cells by t = x + S h (h = row - 2P, S = ``stagger``), ties row 2P first. Row-by-row order
        would list all of row 2P first; since coupled cells lie at most S - 1 columns apart, every coupled pair
        keeps its order (the same lower triangle, so the same MIC(0) factor and iterations), while consecutive
        rows of the sweeps, S columns apart where both rows of a pair have cells, do not couple: each sweep runs two
        independent chains of rows and the row-to-row recurrence no longer stalls it (tools/bench_sweeps.py: 12.4 to
        8.4 ns per row and sweep at 9k particles in C). Only the first and last S cells of a pair's rows, and the
        particles sharing a cell, still follow a row they couple to."""
        pair = row // 2
        place = 2 * pair * width + x
        if 2 * pair + 1 < self.order_rows:        # the last row of an odd count has no partner: row by row
            if row == 2 * pair:
                place += ti.min(ti.max(x - self.stagger, 0), width)    # the partner row's cells with t < x
            else:
                place += ti.min(x + self.stagger + 1, width)          # row 2P's cells with t <= x + S
        return place

    @ti.func
    def one_domain_key(self, k):
        """Place of order cell k (row-major, x fastest) in the one-domain order: rows from the floor up, x
        ascending, in staggered pairs (``staggered_place``)."""
        nx = self.order_shape[0]
        return self.staggered_place(k % nx, k // nx, nx)

    @ti.func
    def two_domain_key(self, k, s):
        """Place of order cell k (row-major, x fastest) in the two-domain order with split column s: a
        bijection of [0, num_order_cells) that lists domain 0 (columns < s), domain 1 (columns >= s + w), then
        the separator, each from the floor up (the domains in staggered pairs of rows, ``staggered_place``; the
        separator, narrower than the stagger, row by row); inside a row domain 0 runs towards the separator (x
        ascending) and domain 1 too (x descending), so that in both the separator, eliminated last, lies where the
        rows still to come lie, as in the one-domain order (the iterations this saves: two_domain.py)."""
        nx = self.order_shape[0]
        w = self.separator_width
        cx = k % nx
        rest = k // nx
        rows = self.order_rows
        key = 0
        if cx < s:
            key = self.staggered_place(cx, rest, s)
        elif cx >= s + w:
            key = s * rows + self.staggered_place(nx - 1 - cx, rest, nx - s - w)
        else:
            key = (nx - w) * rows + rest * w + (cx - s)
        return key

    @ti.func
    def sort(self):
        """``order`` from ``order_sort_key``: the particle system's counting sort (serial or parallel, the same
        bits), with this order's own chunk totals for the parallel one (there are more order cells than search
        cells)."""
        if ti.static(self.ps.parallel_sort):
            parallel_counting_sort(self.ps.n, self.order_sort_key, self.num_order_cells, self.order_count,
                                   self.order_start, self.order, self.scan_block)
        else:
            self.ps.sort_by_key_serial(self.order_sort_key, self.num_order_cells, self.order_count, self.order_start,
                                       self.order)

    @ti.kernel
    def build(self):
        """Order of the pressure solve: counting sort of the non-ghost particles on l0-sized cells (two domains and
        a separator with ``two_domains``: the split column from the particles' column counts, then the cells'
        places in that order as the keys; one domain: the keys in the same pass as the cells)."""
        for i in range(self.ps.n):
            self.order_key[i] = -1
            self.order_rank[i] = -1
            self.order_sort_key[i] = -1
            if self.ps.type[i] != GHOST:
                k = self.order_cell(self.ps.pos[i])
                self.order_key[i] = k
                if ti.static(not self.two_domains):
                    self.order_sort_key[i] = self.one_domain_key(k)
        if ti.static(self.two_domains):
            nx = self.order_shape[0]
            w = self.separator_width
            for c in range(nx):
                self.column_count[c] = 0
            for i in range(self.ps.n):
                if self.order_key[i] >= 0:
                    ti.atomic_add(self.column_count[self.order_key[i] % nx], 1)
            ti.loop_config(serialize=True)
            for _ in range(1):   # s: the split that balances domain 0 against domain 1
                total = 0
                for c in range(nx):
                    total += self.column_count[c]
                best = 0
                best_gap = total + 1
                left = 0
                for s in range(ti.max(nx - w + 1, 1)):
                    right = total - left
                    for c in range(s, ti.min(s + w, nx)):
                        right -= self.column_count[c]
                    gap = ti.abs(left - right)
                    if gap < best_gap:
                        best_gap = gap
                        best = s
                    left += self.column_count[s]
                self.domain_split[0] = best
            for i in range(self.ps.n):      # the cells' places in the order, once s is known: the sort keys
                if self.order_key[i] >= 0:
                    self.order_sort_key[i] = self.two_domain_key(self.order_key[i], self.domain_split[0])
        self.sort()
        self.num_ordered[None] = self.order_start[self.num_order_cells]
        if ti.static(self.two_domains):   # the rows of domain 0, domain 1 and the separator
            rows = self.order_rows
            s = self.domain_split[0]
            n01 = self.order_start[(self.order_shape[0] - self.separator_width) * rows]
            self.domain_split[1] = self.order_start[s * rows]
            self.domain_split[2] = n01 - self.domain_split[1]
            self.domain_split[3] = self.num_ordered[None] - n01
        for q in range(self.num_ordered[None]):
            self.order_rank[self.order[q]] = q
