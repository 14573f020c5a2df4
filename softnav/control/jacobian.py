"""Image-plane Jacobian J (2 x N): least-squares fit (paper eq. 4-5) and exact chain rule.

Fitted Jacobian
---------------
With neighbours j, image displacements ``y_j`` (the projections of ``s_j`` in
the *current* camera L; the current pointing point is the image origin) and
pressure differences ``du_j = u_j - u``, each row of J solves

    min_J  sum_j  || y_j - J du_j ||^2                    (eq. 5)

i.e. an unweighted linear model through the image origin, the paper's choice.

Analytic Jacobian
-----------------
From the FEM sensitivities ``dp/du`` and ``dn/du`` (the derivatives of the table's
Hermite interpolant at the current pressures, :func:`interpolate_sensitivities`): the target
``s = p + t n`` on S moves, to first order, in the tangent plane at s
(outward normal ``n_s``)::

    ds = (I - n n_s^T / (n_s . n)) (dp + t dn)

exact for any smooth surface (for a sphere ``n_s = (s - c) / r``; for a
mesh the hit face's normal).  In the fixed current camera the pointing point
has ``x_c = (0, 0, t)``, so ``dy = (f / t) [x_L y_L]^T ds``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.lookup.table import SampleTable


@dataclass(frozen=True)
class JacobianFit:
    """Least-squares Jacobian.

    Attributes
    ----------
    jacobian : (2, N) float
    cond : float
        2-norm condition number of the design matrix; inf if rank deficient.
    residual_rms : float
        RMS of the image residuals ``|y_j - J du_j|``.
    rank : int
        Numerical rank of the design matrix.
    """

    jacobian: np.ndarray
    cond: float
    residual_rms: float
    rank: int


def fit_jacobian(image: np.ndarray, du: np.ndarray) -> JacobianFit:
    """Least-squares fit of ``y_j = J du_j`` (paper eq. 5).

    Parameters
    ----------
    image : (h, 2) float
        Image displacements ``y_j`` relative to the image origin.
    du : (h, N) float
        Pressure differences ``u_j - u_current``.

    Returns
    -------
    JacobianFit

    Raises
    ------
    ValueError
        On inconsistent shapes or fewer samples than unknowns per row.
    """
    image, du = np.asarray(image, dtype=float), np.asarray(du, dtype=float)
    if image.ndim != 2 or image.shape[1] != 2 or du.ndim != 2 or du.shape[0] != image.shape[0]:
        raise ValueError(f"image must be (h, 2) and du (h, N) with the same h; got {image.shape}, {du.shape}")
    if du.shape[0] < du.shape[1]:
        raise ValueError(f"need at least {du.shape[1]} samples to fit, got {du.shape[0]}")
    coef, _, rank, sv = np.linalg.lstsq(du, image, rcond=None)
    jac = coef.T
    resid = image - du @ jac.T
    cond = float(sv[0] / sv[-1]) if rank == du.shape[1] else float("inf")
    rms = float(np.sqrt(np.mean(np.einsum("ij,ij->i", resid, resid))))
    return JacobianFit(jacobian=jac, cond=cond, residual_rms=rms, rank=int(rank))


def target_sensitivity(
    dpos_du: np.ndarray,
    daxis_du: np.ndarray,
    tip_axis: np.ndarray,
    distance_mm: float,
    surface_normal: np.ndarray,
) -> np.ndarray:
    """d s / d u of the targeting point through the ray-surface intersection.

    Parameters
    ----------
    dpos_du : (3, N) float
    daxis_du : (3, N) float
        Its component along the axis is removed (a unit axis only turns).
    tip_axis : (3,) float
        Unit axis n.
    distance_mm : float
        Ray parameter t of the hit (``s = p + t n``).
    surface_normal : (3,) float
        Unit normal of S at s.

    Returns
    -------
    ds_du : (3, N) float

    Raises
    ------
    ValueError
        If the axis is tangent to S at the hit (``n_s . n ~ 0``).
    """
    dn = daxis_du - np.outer(tip_axis, tip_axis @ daxis_du)
    cos_inc = float(surface_normal @ tip_axis)
    if abs(cos_inc) < 1e-9:
        raise ValueError("tip axis is tangent to the surface at the target: ds/du is unbounded")
    moved = dpos_du + distance_mm * dn
    return moved - np.outer(tip_axis, surface_normal @ moved) / cos_inc


def analytic_jacobian(
    dpos_du: np.ndarray,
    daxis_du: np.ndarray,
    tip_position: np.ndarray,
    tip_axis: np.ndarray,
    target_point: np.ndarray,
    frame: np.ndarray,
    surface_normal: np.ndarray,
    focal_mm: float = 1.0,
) -> np.ndarray:
    """Exact image-plane Jacobian at the current pose from pose sensitivities.

    Parameters
    ----------
    dpos_du : (3, N) float
    daxis_du : (3, N) float
    tip_position : (3,) float
    tip_axis : (3,) float
        Unit tip axis (= ``frame[:, 2]``).
    target_point : (3,) float
        Current pointing point s on S.
    frame : (3, 3) float
        Camera rotation (columns ``x_L, y_L, z_L``).
    surface_normal : (3,) float
        Unit normal of S at ``target_point``.
    focal_mm : float

    Returns
    -------
    jacobian : (2, N) float
    """
    distance = float(np.linalg.norm(np.asarray(target_point) - np.asarray(tip_position)))
    if distance <= 0.0:
        raise ValueError("target_point coincides with tip_position")
    ds = target_sensitivity(np.asarray(dpos_du), np.asarray(daxis_du), np.asarray(tip_axis), distance, surface_normal)
    return (focal_mm / distance) * (frame[:, :2].T @ ds)


def interpolate_sensitivities(
    table: SampleTable, u: np.ndarray, k: int = 4, power: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """``dpos_du, daxis_du`` at pressure ``u``: the derivatives of the table's interpolant.

    The table's bicubic Hermite interpolant of its samples and their exact sensitivities
    (``table.pose_map``, :class:`softnav.lookup.interp.PoseMap`), O(h^3) in the
    sensitivities; the same map gives the feedforward its poses. A table whose samples form
    no sweep layout (no ``pose_map``) falls back to the inverse-distance weights ``1 / d^power``
    of the k nearest samples in pressure space (``table.pressure_tree``; a sample at
    distance ~0 is returned exactly).

    Parameters
    ----------
    table : SampleTable
        Must hold sensitivities.
    u : (N,) float
    k : int
        Neighbours of the fallback.
    power : float
        Weight exponent of the fallback.

    Returns
    -------
    dpos_du : (3, N) float
    daxis_du : (3, N) float
    """
    dpos_du, daxis_du = table.dpos_du, table.daxis_du
    if dpos_du is None or daxis_du is None:  # i.e. not table.has_sensitivities
        raise ValueError("table has no sensitivities (dpos_du / daxis_du)")
    u = np.asarray(u, dtype=float)
    pose_map = table.pose_map
    if pose_map is not None:
        out = pose_map.evaluate(u)
        return out.dpos_du, out.daxis_du
    k = int(min(max(k, 1), table.n_samples))
    dist, idx = table.pressure_tree.query(u, k=k)
    dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
    if dist[0] < 1e-12:
        w = np.zeros(k)
        w[0] = 1.0
    else:
        w = dist**-power
        w /= w.sum()
    return np.tensordot(w, dpos_du[idx], axes=1), np.tensordot(w, daxis_du[idx], axes=1)


def interpolate_compliance(table: SampleTable, u: np.ndarray, k: int = 4, power: float = 2.0):
    """Inverse-distance-weighted tip compliance ``dpos_df (3, 3)`` mm/N, ``daxis_df (3, 3)``
    1/N at pressure ``u`` (N,), as :func:`interpolate_sensitivities` (the table must hold it)."""
    if table.dpos_df is None or table.daxis_df is None:  # i.e. not table.has_compliance
        raise ValueError("table has no tip compliance (dpos_df / daxis_df)")
    k = int(min(max(k, 1), table.n_samples))
    dist, idx = table.pressure_tree.query(np.asarray(u, dtype=float), k=k)
    dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
    w = np.zeros(k)
    if dist[0] < 1e-12:
        w[0] = 1.0
    else:
        w = dist**-power / np.sum(dist**-power)
    return np.tensordot(w, table.dpos_df[idx], axes=1), np.tensordot(w, table.daxis_df[idx], axes=1)
