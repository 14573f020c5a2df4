"""Sparse direct solver for the (non-symmetric) tangent, reusing the symbolic analysis.

The follower pressure makes the tangent non-symmetric, so MKL PARDISO (pypardiso) runs in
real non-symmetric mode (mtype 11). The sparsity pattern of the tangent is fixed for a
model, so the fill-reducing ordering / symbolic factorisation (phase 11) is done once per
pattern and each Newton iteration pays only the numeric factorisation (phase 22) and the
back-substitutions (phase 33). SuperLU is the fallback where pypardiso is not installed.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

log = logging.getLogger(__name__)


def default_backend() -> str:
    try:
        import pypardiso  # noqa: F401

        return "pardiso"
    except ImportError:  # pragma: no cover - non-x86 machines
        return "superlu"


class DirectSolver:
    """``factorize(A)`` then ``solve(b)``; A is CSR with a pattern fixed between calls."""

    def __init__(self, backend: str | None = None):
        self.backend = backend or default_backend()
        self._pattern = None
        self._A = None
        if self.backend == "pardiso":
            import pypardiso

            self._s = pypardiso.PyPardisoSolver(mtype=11)
            self._s.set_iparm(1, 1)  # non-default iparms
            self._s.set_iparm(2, 2)  # METIS ordering
            self._s.set_iparm(10, 13)  # pivot perturbation 1e-13 (MKL default for mtype 11)
            self._s.set_iparm(11, 1)  # scaling (default for mtype 11)
            self._s.set_iparm(13, 1)  # weighted matching (default for mtype 11)

    def factorize(self, A: sp.csr_matrix) -> None:
        if self.backend != "pardiso":
            from scipy.sparse.linalg import splu

            self._lu = splu(sp.csc_matrix(A))
            return
        if not A.has_sorted_indices:
            A.sort_indices()
        key = (A.shape[0], A.nnz)
        s = self._s
        b = np.zeros((A.shape[0], 1))
        if self._pattern is None or self._pattern[0] != key or not (
            np.array_equal(self._pattern[1], A.indptr) and np.array_equal(self._pattern[2], A.indices)
        ):
            if self._pattern is not None:
                self.free()
            self._pattern = (key, A.indptr.copy(), A.indices.copy())
            s.set_phase(11)
            s._call_pardiso(A, b)
        self._A = A
        s.set_phase(22)
        s._call_pardiso(A, b)

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self.backend != "pardiso":
            return self._lu.solve(b)
        self._s.set_phase(33)
        return self._s._call_pardiso(self._A, np.asfortranarray(b, dtype=float))

    def free(self) -> None:
        if self.backend == "pardiso" and self._pattern is not None:
            self._s.set_phase(-1)
            self._s._call_pardiso(self._A if self._A is not None else sp.eye(1, format="csr"), np.zeros((1, 1)))
            self._pattern = None
