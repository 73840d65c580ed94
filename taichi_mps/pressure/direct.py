"""The direct PPE solve: Taichi's sparse Cholesky (Eigen LLT) on a freshly built matrix, the reference solution
(``mps.pressure_solver.method: direct``, CPU only)."""
import numpy as np
import taichi as ti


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
