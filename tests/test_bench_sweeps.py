"""tools/bench_sweeps.py times the sweeps it says it times: on a small SPD system (the 5-point Laplacian of a
12 x 10 grid plus a diagonal shift) the C kernel's forward sweep s = (D + L)^-1 (p + t), t = (D + L^T)^-1 p, matches
scipy's triangular solves, to round-off in f64 and to f32's precision with f32 values. Needs a C compiler."""
import shutil

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve_triangular

from tools import bench_sweeps as bs

CC = shutil.which("cc") or shutil.which("gcc")


@pytest.mark.skipif(CC is None, reason="no C compiler (cc / gcc) on PATH")
def test_c_sweeps_match_scipy(tmp_path):
    nx, ny = 12, 10
    lap = sp.kronsum(sp.diags([-1, 2, -1], [-1, 0, 1], (nx, nx)), sp.diags([-1, 2, -1], [-1, 0, 1], (ny, ny)))
    A = (lap + 0.1 * sp.eye(nx * ny)).tocsr()
    lower, upper = sp.tril(A, -1).tocsr(), sp.triu(A, 1).tocsr()
    lower.sort_indices()
    upper.sort_indices()
    m = A.shape[0]
    bs.write_system({"rows": m, "lower": lower, "upper": upper, "diag": A.diagonal()}, tmp_path)
    ns = bs.time_variants(tmp_path, CC, 3)
    assert set(ns) == set(bs.VARIANTS) and all(v > 0 for v in ns.values())
    p = 1.0 + (np.arange(m) % 7) * 0.1                     # the C program's p
    d = sp.diags(A.diagonal())
    t = spsolve_triangular((upper + d).tocsr(), p, lower=False)
    s = spsolve_triangular((lower + d).tocsr(), p + t, lower=True)
    for name, rtol in (("f64", 1e-13), ("f32 values", 1e-6)):
        got = np.fromfile(bs.sweep_output(tmp_path, name), np.float64)
        np.testing.assert_allclose(got, s, rtol=rtol, err_msg=name)
