"""ECSW: energy-conserving sampling and weighting (Farhat, Avery, Chapman & Cortial 2014,
IJNME 98, 625-662; Farhat, Chapman & Avery 2015, IJNME 102).

The training matrix G has one column per element and, for every training state s, the n
rows Phi_e^T f_e(u_s) / |b_s| (the element's projected force, scaled so that every state
counts alike); b = G 1 is the unreduced projected force. ECSW looks for a sparse w >= 0
with |G w - b| <= tol |b| by the Lawson-Hanson non-negative least squares, stopped as
soon as the tolerance is met (the active set grows one element per outer iteration, so the
early stop is what makes w sparse). Positive weights keep the reduced tangent a weighted
sum of element tangents: it stays symmetric positive semi-definite where theirs are,
which is why ECSW (not DEIM, whose oblique projection of the force destroys the
symmetry and the energy structure of a hyperelastic model; Farhat 2014, Sec. 1) is used.
"""

from __future__ import annotations

import math

import numpy as np


def nnls_sparse(  # noqa: PLR0915  # one active-set loop; its three closures share the Cholesky factor's state
    G: np.ndarray,
    b: np.ndarray,
    tol: float,
    max_elements: int | None = None,
):
    """Lawson-Hanson active-set NNLS, stopped at |G w - b| <= tol |b|.

    G : (m, E) float; b : (m,) float. Returns (w (E,) float >= 0, relative residual).
    Works on the Gram matrix G^T G (E, E) and G^T b, formed once, so that each outer
    iteration costs a solve with the active set's (k, k) Cholesky factor instead of a least
    squares of (m, k): on the paper robot (m ~ 1500-4000 rows, E ~ 1152 cells, k ~ 100-300)
    the difference between seconds and minutes. The factor grows by one bordered row per
    added element (O(k^2)) and is refactored only when an element is dropped; one product
    M w per outer iteration gives both the residual and the gradient. Measured on 4 paper
    boxes' training matrices (1488 x 1152, 268-324 kept): 0.31-0.49 s against 0.57-0.90 s
    with a fresh Cholesky per iteration, the same elements, weights within 5e-9. The
    squared condition number is harmless at the tolerances used (>= 1e-4); a failed
    Cholesky falls back to least squares.
    """
    import scipy.linalg as sl

    _, E = G.shape
    bb = float(b @ b)
    w = np.zeros(E)
    if bb == 0.0:
        return w, 0.0
    M = G.T @ G
    c = G.T @ b
    active = np.zeros(E, bool)
    cap = E if max_elements is None else min(E, max_elements)
    order: list[int] = []  # the active set in the order of the factor's rows
    L = np.zeros((0, 0))  # lower Cholesky factor of M[order][:, order]

    def refactor():
        nonlocal L
        idx = np.asarray(order, np.int64)
        L = np.linalg.cholesky(M[np.ix_(idx, idx)]) if idx.size else np.zeros((0, 0))

    def append(j):
        nonlocal L
        k = len(order)
        col = M[np.asarray(order, np.int64), j] if k else np.zeros(0)
        ell = sl.solve_triangular(L, col, lower=True, check_finite=False) if k else col
        d2 = float(M[j, j] - ell @ ell)
        if not d2 > 1e-14 * max(float(M[j, j]), 1e-300):
            raise np.linalg.LinAlgError("the Gram matrix of the active set is singular")
        Ln = np.zeros((k + 1, k + 1))
        Ln[:k, :k] = L
        Ln[k, :k] = ell
        Ln[k, k] = math.sqrt(d2)
        L = Ln
        order.append(j)

    def sub(idx):
        if L.shape[0] == idx.size:
            try:
                y = sl.solve_triangular(L, c[idx], lower=True, check_finite=False)
                return sl.solve_triangular(L.T, y, lower=False, check_finite=False)
            except (np.linalg.LinAlgError, sl.LinAlgError, ValueError):
                pass
        return np.linalg.lstsq(G[:, idx], b, rcond=None)[0]

    factored = True
    for _ in range(3 * cap):
        Mw = M @ w  # one product per outer iteration gives the residual and the gradient
        if math.sqrt(max(bb - 2.0 * float(w @ c) + float(w @ Mw), 0.0) / bb) <= tol or active.sum() >= cap:
            break
        grad = c - Mw
        grad[active] = -np.inf
        j = int(np.argmax(grad))
        if grad[j] <= 0.0:
            break
        active[j] = True
        try:
            if factored:
                append(j)
            else:
                order.append(j)
        except np.linalg.LinAlgError:
            order.append(j)
            factored = False
        while True:
            idx = np.asarray(order, np.int64)
            z = sub(idx) if factored else np.linalg.lstsq(G[:, idx], b, rcond=None)[0]
            if np.all(z > 0.0):
                w[:] = 0.0
                w[idx] = z
                break
            # step from w towards z until the first weight reaches zero, and drop it
            wi = w[idx]
            neg = z <= 0.0
            alpha = float(np.min(wi[neg] / np.maximum(wi[neg] - z[neg], 1e-300)))
            w[idx] = wi + alpha * (z - wi)
            drop = idx[w[idx] <= 1e-14 * max(1.0, float(w.max()))]
            active[drop] = False
            w[drop] = 0.0
            gone = set(drop.tolist())
            order[:] = [i for i in order if i not in gone]
            try:
                refactor()
                factored = True
            except np.linalg.LinAlgError:
                factored = False
            if not active.any():
                break
    return w, float(np.linalg.norm(b - G @ w)) / math.sqrt(bb)
