"""CG preconditioned with one V(1,1)-cycle of smoothed-aggregation algebraic multigrid (pyamg, Vanek, Mandel &
Brezina 1996) on the host (``mps.pressure_solver.method: amg``, CPU only; the optional extra ``amg``: pyamg, scipy,
threadpoolctl). The hierarchy is rebuilt every ``amg_rebuild_every`` steps and used as a fixed SPD preconditioner in
between. ``auto`` never picks it: deflated MIC(0)-PCG beat it at every size measured (factory.py).
"""
import numpy as np
import taichi as ti

from ..backend import numpy_float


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
