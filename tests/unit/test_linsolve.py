"""The direct solver wrapper against SciPy's SuperLU on the same systems (symmetric
indefinite and unsymmetric modes, pattern reuse and pattern change)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from softnav.fem.linsolve import DirectSolver, default_backend

pytestmark = pytest.mark.skipif(default_backend() != "pardiso", reason="MKL PARDISO not available")


def _system(n, seed, symmetric, indefinite):
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.02, random_state=seed, format="csr")
    A = A + A.T if symmetric else A
    shift = np.where(rng.random(n) < 0.3, -1.0, 1.0) if indefinite else np.ones(n)
    A = (A + sp.diags(shift * (abs(A).sum(axis=1).A1 + 1.0))).tocsr()
    A.sort_indices()
    return A, rng.normal(size=(n, 3))


@pytest.mark.parametrize("symmetric", [True, False])
def test_solves_equal_superlu(symmetric):
    s = DirectSolver("pardiso", symmetric=symmetric)
    for seed in (1, 2):  # the second seed is a new pattern: a fresh symbolic analysis
        A, B = _system(400, seed, symmetric, indefinite=True)
        s.factorize(A)
        X = s.solve(B)
        ref = spsolve(sp.csc_matrix(A), B)
        assert np.abs(X - ref).max() < 1e-9 * np.abs(ref).max()
        # same pattern, new values: numeric factorisation only
        A2 = A.copy()
        A2.data *= 1.0 + 0.1 * np.random.default_rng(seed).random(A.nnz)
        if symmetric:
            A2 = ((A2 + A2.T) * 0.5).tocsr()
            A2.sort_indices()
        s.factorize(A2)
        ref2 = spsolve(sp.csc_matrix(A2), B)
        assert np.abs(s.solve(B) - ref2).max() < 1e-9 * np.abs(ref2).max()
    s.free()
