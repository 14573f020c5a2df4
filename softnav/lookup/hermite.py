"""Bicubic Hermite (and bilinear) interpolation on a rectilinear grid: pure numpy kernels.

The sweep stores, at every grid node of a face (two chamber pressures ``x``, ``y``), the
tip pose ``f`` and its exact first derivatives ``f_x``, ``f_y`` (the FEM sensitivities).
A bicubic Hermite patch per cell needs one more value per node, the cross derivative
``f_xy``; it is estimated by finite differences of the stored first derivatives (the
standard choice when only first derivatives are known):

    f_xy ~ 0.5 (D_y f_x + D_x f_y)

with ``D`` the second-order difference of :func:`numpy.gradient` (central inside,
one-sided three-point at the edges, non-uniform spacing allowed; two points: the plain
difference). The interpolant is C1 across cells and interpolates f, f_x, f_y at the nodes.

Error order: O(h^4) in the value and O(h^3) in the first derivatives for a smooth f
(the finite-difference twist is O(h^2) and enters multiplied by h_x h_y), i.e. the error
falls ~16x per halving of the grid spacing. Exactness: the interpolant reproduces every
polynomial of total degree <= 3 and every biquadratic, since their twists are recovered
exactly by the three-point differences (tests/unit/test_hermite.py). Bilinear
interpolation of the values alone (:func:`bilinear`) is O(h^2), for comparison.

Queries outside the grid use the nearest edge cell's polynomial (extrapolation).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "basis",
    "bicubic_hermite",
    "bilinear",
    "cell_index",
    "coefficients",
    "cross_derivative",
    "evaluate",
    "gradient",
]


def _check_axis(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 1 or a.size < 2 or np.any(np.diff(a) <= 0):
        raise ValueError(f"{name} must be a strictly increasing 1-D array of >= 2 levels, got shape {a.shape}")
    return a


def gradient(f: np.ndarray, coords: np.ndarray, axis: int) -> np.ndarray:
    """Second-order finite-difference derivative of ``f`` along ``axis`` at the nodes ``coords``
    (first order with only two nodes)."""
    if coords.size >= 3:
        return np.asarray(np.gradient(f, coords, axis=axis, edge_order=2))
    return np.asarray(np.gradient(f, coords, axis=axis, edge_order=1))


def cross_derivative(x: np.ndarray, y: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """The twist ``f_xy`` at the nodes from the first derivatives: ``0.5 (D_y f_x + D_x f_y)``.

    Parameters
    ----------
    x : (nx,) float
    y : (ny,) float
    fx, fy : (nx, ny, ...) float

    Returns
    -------
    fxy : (nx, ny, ...) float
    """
    x, y = _check_axis(x, "x"), _check_axis(y, "y")
    return 0.5 * (gradient(fx, y, 1) + gradient(fy, x, 0))


def cell_index(levels: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index i of the cell [levels[i], levels[i+1]] holding each query (edge cells beyond)."""
    return np.clip(np.searchsorted(levels, q, side="right") - 1, 0, levels.size - 2)


def basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite basis (h00, h01, h10, h11) at t (q,) and its t-derivative, each (4, q)."""
    t2, t3 = t * t, t * t * t
    b = np.stack([2 * t3 - 3 * t2 + 1, -2 * t3 + 3 * t2, t3 - 2 * t2 + t, t3 - t2])
    d = np.stack([6 * t2 - 6 * t, -6 * t2 + 6 * t, 3 * t2 - 4 * t + 1, 3 * t2 - 2 * t])
    return b, d


#: monomial coefficients (columns 1, t, t^2, t^3) of the basis h00, h01, h10, h11 (rows)
BASIS_MONOMIALS = np.array([[1.0, 0, -3, 2], [0, 0, 3, -2], [0, 1, -2, 1], [0, 0, -1, 1]])


def coefficients(
    x: np.ndarray, y: np.ndarray, f: np.ndarray, fx: np.ndarray, fy: np.ndarray, fxy: np.ndarray
) -> np.ndarray:
    """The bicubic Hermite patch of every cell as monomial coefficients.

    Parameters
    ----------
    x : (nx,) float
    y : (ny,) float
        Strictly increasing grid levels.
    f, fx, fy, fxy : (nx, ny, k) float
        Values, first derivatives and twist at the nodes.

    Returns
    -------
    coef : (nx - 1, ny - 1, 4, 4, k) float
        ``p(t, s) = sum_mn coef[i, j, m, n] t^m s^n`` on cell (i, j), ``t, s`` in [0, 1].
    """
    x, y = _check_axis(x, "x"), _check_axis(y, "y")
    f = np.asarray(f, dtype=float)
    if f.ndim != 3 or f.shape[:2] != (x.size, y.size):
        raise ValueError(f"f must have shape ({x.size}, {y.size}, k), got {f.shape}")
    for name, arr in (("fx", fx), ("fy", fy), ("fxy", fxy)):
        if np.shape(arr) != f.shape:
            raise ValueError(f"{name} must have shape {f.shape}, got {np.shape(arr)}")
    hx = np.diff(x)[:, None, None, None]
    hy = np.diff(y)[None, :, None, None]

    def corners(a):  # (cx, cy, 2, 2, k): the cell's node data at (x0|x1, y0|y1)
        a = np.asarray(a, dtype=float)
        return np.stack([np.stack([a[:-1, :-1], a[:-1, 1:]], 2), np.stack([a[1:, :-1], a[1:, 1:]], 2)], 2)

    D = np.zeros((x.size - 1, y.size - 1, 4, 4, f.shape[2]))
    D[:, :, :2, :2] = corners(f)
    D[:, :, 2:, :2] = hx[..., None] * corners(fx)
    D[:, :, :2, 2:] = hy[..., None] * corners(fy)
    D[:, :, 2:, 2:] = (hx * hy)[..., None] * corners(fxy)
    return np.einsum("rm,ijrsk,sn->ijmnk", BASIS_MONOMIALS, D, BASIS_MONOMIALS)


def evaluate(
    x: np.ndarray, y: np.ndarray, coef: np.ndarray, qx: np.ndarray, qy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patches ``coef`` (:func:`coefficients`) and their first derivatives at the
    queries ``qx``, ``qy`` (q,): value, d/dx, d/dy, each (q, k)."""
    qx, qy = np.atleast_1d(np.asarray(qx, float)), np.atleast_1d(np.asarray(qy, float))
    i, j = cell_index(x, qx), cell_index(y, qy)
    hx, hy = x[i + 1] - x[i], y[j + 1] - y[j]
    t, s = (qx - x[i]) / hx, (qy - y[j]) / hy
    one, zero = np.ones_like(t), np.zeros_like(t)
    T = np.stack([one, t, t * t, t * t * t], 1)
    S = np.stack([one, s, s * s, s * s * s], 1)
    dT = np.stack([zero, one, 2 * t, 3 * t * t], 1) / hx[:, None]
    dS = np.stack([zero, one, 2 * s, 3 * s * s], 1) / hy[:, None]
    c = coef[i, j]  # (q, 4, 4, k)
    cs, cds = np.einsum("qmnk,qn->qmk", c, S), np.einsum("qmnk,qn->qmk", c, dS)
    return np.einsum("qm,qmk->qk", T, cs), np.einsum("qm,qmk->qk", dT, cs), np.einsum("qm,qmk->qk", T, cds)


def bicubic_hermite(
    x: np.ndarray,
    y: np.ndarray,
    f: np.ndarray,
    fx: np.ndarray,
    fy: np.ndarray,
    fxy: np.ndarray,
    qx: np.ndarray,
    qy: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bicubic Hermite interpolant and its first derivatives at query points: the patches of
    :func:`coefficients` evaluated by :func:`evaluate`.

    Parameters
    ----------
    x, y, f, fx, fy, fxy
        The grid and its node data, as for :func:`coefficients`.
    qx, qy : (q,) float
        Query coordinates.

    Returns
    -------
    value, d_dx, d_dy : (q, k) float
    """
    coef = coefficients(x, y, f, fx, fy, fxy)
    return evaluate(np.asarray(x, float), np.asarray(y, float), coef, qx, qy)


def bilinear(
    x: np.ndarray, y: np.ndarray, f: np.ndarray, qx: np.ndarray, qy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear interpolant of the node values ``f`` (nx, ny, k) and its derivatives, each (q, k)."""
    x, y = _check_axis(x, "x"), _check_axis(y, "y")
    f = np.asarray(f, dtype=float)
    qx, qy = np.atleast_1d(np.asarray(qx, float)), np.atleast_1d(np.asarray(qy, float))
    i, j = cell_index(x, qx), cell_index(y, qy)
    hx, hy = x[i + 1] - x[i], y[j + 1] - y[j]
    s, t = ((qx - x[i]) / hx)[:, None], ((qy - y[j]) / hy)[:, None]
    f00, f10, f01, f11 = f[i, j], f[i + 1, j], f[i, j + 1], f[i + 1, j + 1]
    value = (1 - s) * (1 - t) * f00 + s * (1 - t) * f10 + (1 - s) * t * f01 + s * t * f11
    ddx = ((1 - t) * (f10 - f00) + t * (f11 - f01)) / hx[:, None]
    ddy = ((1 - s) * (f01 - f00) + s * (f11 - f10)) / hy[:, None]
    return value, ddx, ddy
