"""The tracker registration: a rigid map x_tracker = R(w) x_base + t, R(w) = exp([w]_x).

The rotation is parametrised by its rotation vector w (rad). Its derivative is exact:
R(w + dw) = R(w) exp([J_r(w) dw]_x) + O(dw^2) with the right Jacobian of SO(3)
(Chirikjian 2011, "Stochastic Models, Information Theory, and Lie Groups" vol. 2, eq. 10.86;
Sola et al. 2018, "A micro Lie theory", eq. 143)

    J_r(w) = I - (1 - cos a) / a^2 [w]_x + (a - sin a) / a^3 [w]_x^2,   a = |w|,

so d(R v)/dw = -R [v]_x J_r(w).
"""

from __future__ import annotations

import numpy as np

__all__ = ["d_rotate", "fit_rigid", "right_jacobian", "rotation", "skew"]


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x : (3, 3) with [v]_x y = v x y."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation(w: np.ndarray) -> np.ndarray:
    """R = exp([w]_x) (Rodrigues), w : (3,) rad."""
    w = np.asarray(w, float)
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(a) / a * W + (1.0 - np.cos(a)) / a**2 * W @ W


def right_jacobian(w: np.ndarray) -> np.ndarray:
    """J_r(w) (3, 3) of the module docstring (series below |w| = 1e-6 rad)."""
    w = np.asarray(w, float)
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < 1e-6:
        return np.eye(3) - 0.5 * W + W @ W / 6.0
    return np.eye(3) - (1.0 - np.cos(a)) / a**2 * W + (a - np.sin(a)) / a**3 * W @ W


def d_rotate(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d(R(w) v)/dw : (3, 3), exact."""
    return -rotation(w) @ skew(np.asarray(v, float)) @ right_jacobian(w)


def log_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation vector w (rad) of a proper rotation R (angles below pi)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    a = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-8:
        return 0.5 * v
    return a / (2.0 * np.sin(a)) * v


def fit_rigid(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid map Y ~ R X + t of (n, 3) point sets (Kabsch / Umeyama without
    scale). Returns (w, t): the rotation vector (rad) and translation."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    mx, my = X.mean(0), Y.mean(0)
    U, _, Vt = np.linalg.svd((X - mx).T @ (Y - my))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return log_rotation(R), my - R @ mx
