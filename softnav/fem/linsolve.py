"""Sparse direct solver for the tangent, reusing the symbolic analysis.

MKL PARDISO (pypardiso) runs in real symmetric indefinite mode (mtype -2, Bunch-Kaufman
pivoting on the upper triangle) when the model's tangent is symmetric (the robot's: see
softnav.fem.model), otherwise in real non-symmetric mode (mtype 11). Indefinite rather
than Cholesky because Newton iterates far from equilibrium need not be stable states.
Measured on the paper mesh (4629 dofs, 1 thread): numeric factorisation 18.5 ms (-2)
against 30.1 ms (11). The sparsity pattern of the tangent is fixed for a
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
    """The linear solver backend: pardiso where pypardiso imports, else superlu."""
    try:
        import pypardiso  # noqa: F401

        return "pardiso"
    except ImportError:  # pragma: no cover - non-x86 machines
        return "superlu"


class DirectSolver:
    """``factorize(A)`` then ``solve(b)``; A is CSR with a pattern fixed between calls."""

    def __init__(self, backend: str | None = None, symmetric: bool = False):
        self.backend = backend or default_backend()
        self.symmetric = symmetric
        self._pattern: tuple | None = None
        self._A = None
        self.factorizations = 0
        if self.backend == "pardiso":
            import pypardiso

            self._s = pypardiso.PyPardisoSolver(mtype=-2 if symmetric else 11)
            self._s.set_iparm(1, 1)  # non-default iparms
            self._s.set_iparm(2, 2)  # METIS ordering
            if symmetric:
                self._s.set_iparm(10, 8)  # pivot perturbation 1e-8 (MKL default for mtype -2)
                self._s.set_iparm(11, 0)
                self._s.set_iparm(13, 0)
            else:
                self._s.set_iparm(10, 13)  # pivot perturbation 1e-13 (MKL default for mtype 11)
                self._s.set_iparm(11, 1)  # scaling (default for mtype 11)
                self._s.set_iparm(13, 1)  # weighted matching (default for mtype 11)

    def factorize(self, A: sp.csr_matrix) -> None:
        """Factorise A (reusing the symbolic analysis while its pattern stays the same)."""
        if self.backend != "pardiso":
            from scipy.sparse.linalg import splu

            self._lu = splu(sp.csc_matrix(A))
            return
        self.factorizations += 1
        if not A.has_sorted_indices:
            A.sort_indices()
        key = (A.shape[0], A.nnz)
        s = self._s
        b = np.zeros((A.shape[0], 1))
        new = (
            self._pattern is None
            or self._pattern[0] != key
            or not (np.array_equal(self._pattern[1], A.indptr) and np.array_equal(self._pattern[2], A.indices))
        )
        if new:
            if self._pattern is not None:
                self.free()
            self._pattern = (key, A.indptr.copy(), A.indices.copy())
            if self.symmetric:
                U = sp.triu(A, format="csr")
                U.sort_indices()
                rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
                self._upper = A.indices >= rows
                self._U = U
        if self.symmetric:
            self._U.data[:] = A.data[self._upper]
            M = self._U
        else:
            M = A
        if new:
            s.set_phase(11)
            s._call_pardiso(M, b)
        self._A = M
        s.set_phase(22)
        s._call_pardiso(M, b)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with A x = b, for the last factorised A."""
        if self.backend != "pardiso":
            return self._lu.solve(b)
        self._s.set_phase(33)
        return self._s._call_pardiso(self._A, np.asfortranarray(b, dtype=float))

    def free(self) -> None:
        """Release the factorisation's memory."""
        if self.backend == "pardiso" and self._pattern is not None:
            self._s.set_phase(-1)
            self._s._call_pardiso(self._A if self._A is not None else sp.eye(1, format="csr"), np.zeros((1, 1)))
            self._pattern = None
