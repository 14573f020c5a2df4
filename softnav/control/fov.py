"""Kinematic field-of-view neighbour selection (paper Sec. III.B, Fig. 3b).

A sample j is a neighbour when its targeting point ``s_j`` lies in the cone of
half-angle alpha with apex at the current tip position ``p`` and axis ``z_L``:
``angle(s_j - p, z_L) <= alpha``, optionally also ``|u_j - u| <= r_u``.
At least ``h_min > N`` neighbours are needed; if fewer are found, alpha is
widened geometrically (``alpha_k = alpha_0 * factor^k``, capped at alpha_max)
and the alpha used is reported.  Failure is a result (``ok=False`` and a
reason), not an exception.

Exact KD-tree prefilter
-----------------------
Every valid target lies within ``L = |p - c_b| + R_b`` of ``p`` (bounding ball
of the targets) and at least ``d_lb`` away (a cheap lower bound from a
farthest-point subsample, :meth:`SampleTable.target_distance_lower_bound`),
so the cone points that matter have axial depth ``tau`` in
``[d_lb cos alpha, L]``.  That range is cut into geometric segments
``[a, q a]`` (``q = 1 + 2 tan alpha``); each segment's frustum lies in the ball
centred on the axis at ``(a + b) / 2`` with radius
``sqrt(((b - a) / 2)^2 + (b tan alpha)^2)`` (and depths below ``a_0`` in a
ball at the apex).  One vectorised ``query_ball_point`` over these few balls
returns a *superset* of the cone samples, and the exact angle test runs on
it alone, so the selection is identical to a brute-force test of every
sample (``prefilter=False``).  Each widening step queries again with the
wider cone; the first, narrow query is the common case and the cheapest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.lookup.table import SampleTable

#: Above this half-angle the ball chain covers nearly everything: test all samples.
PREFILTER_MAX_DEG = 45.0
#: Relative safety margin on the covering balls' radii.
BALL_MARGIN = 1e-9
#: Depth (fraction of the far bound) below which one ball at the apex covers the cone.
APEX_FRACTION = 1e-3


@dataclass(frozen=True)
class FovSelection:
    """Result of a neighbour selection.

    Attributes
    ----------
    ok : bool
        At least ``h_min`` neighbours were found.
    indices : (h,) int
        Table rows of the neighbours (at the alpha used; all found if not ok).
    alpha_deg : float
        Half-angle used (the last one tried if not ok).
    reason : str
        Empty when ok, otherwise why the selection failed.
    """

    ok: bool
    indices: np.ndarray
    alpha_deg: float
    reason: str = ""


def alpha_schedule(alpha_deg: float, widen_factor: float, alpha_max_deg: float) -> list[float]:
    """Half-angles tried in order: ``alpha, alpha * f, ...`` then ``alpha_max``."""
    alphas = [min(alpha_deg, alpha_max_deg)]
    if widen_factor > 1.0:
        while alphas[-1] < alpha_max_deg:
            alphas.append(min(alphas[-1] * widen_factor, alpha_max_deg))
    return alphas


def covering_balls(
    apex: np.ndarray, axis: np.ndarray, alpha_rad: float, depth_lo: float, depth_hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Balls whose union holds the cone segment with axial depth in [depth_lo, depth_hi].

    Parameters
    ----------
    apex : (3,) float
    axis : (3,) float
        Unit cone axis.
    alpha_rad : float
        Half-angle, below 90 degrees.
    depth_lo, depth_hi : float
        ``0 < depth_lo <= depth_hi``.

    Returns
    -------
    centers : (k, 3) float
    radii : (k,) float
    """
    tan_a = np.tan(alpha_rad)
    ratio = 1.0 + float(np.clip(2.0 * tan_a, 0.1, 2.0))
    n_seg = max(1, int(np.ceil(np.log(depth_hi / depth_lo) / np.log(ratio))))
    edges = depth_lo * ratio ** np.arange(n_seg + 1)
    a, b = edges[:-1], edges[1:]
    centers = apex + np.outer(0.5 * (a + b), axis)
    radii = np.sqrt((0.5 * (b - a)) ** 2 + (b * tan_a) ** 2) * (1.0 + BALL_MARGIN) + BALL_MARGIN
    return centers, radii


def cone_candidates(table: SampleTable, apex: np.ndarray, axis: np.ndarray, alpha_deg: float) -> np.ndarray:
    """Positions in ``table.valid_index`` of a superset of the samples inside the cone.

    Parameters
    ----------
    table : SampleTable
    apex : (3,) float
    axis : (3,) float
        Unit cone axis.
    alpha_deg : float
        Half-angle.

    Returns
    -------
    rows : (k,) int
        Indices into ``table.valid_targets`` (not table rows).
    """
    m = table.valid_index.size
    if m == 0:
        return np.empty(0, dtype=np.intp)
    if alpha_deg >= PREFILTER_MAX_DEG:
        return np.arange(m)
    center, radius = table.target_bounds
    depth_hi = float(np.linalg.norm(apex - center)) + radius
    alpha = np.deg2rad(alpha_deg)
    floor = APEX_FRACTION * depth_hi
    depth_lo = max(table.target_distance_lower_bound(apex) * np.cos(alpha), floor)
    centers, radii = covering_balls(apex, axis, alpha, depth_lo, max(depth_hi, depth_lo))
    if depth_lo <= floor:  # depths in [0, floor] lie within floor / cos(alpha) of the apex
        centers = np.vstack([apex, centers])
        radii = np.concatenate([[floor / np.cos(alpha) * (1.0 + BALL_MARGIN)], radii])
    found = table.target_tree.query_ball_point(centers, radii, return_sorted=False)
    return np.unique(np.concatenate([np.asarray(f, dtype=np.intp) for f in found]))


def cone_cosines(points: np.ndarray, apex: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(n,) cosine of the angle between ``points - apex`` and the unit ``axis`` (-1 at the apex)."""
    rel = points - apex
    dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    dots = rel @ axis
    return np.where(dist > 0.0, dots / np.where(dist > 0.0, dist, 1.0), -1.0)


def cone_members(
    table: SampleTable,
    apex: np.ndarray,
    axis: np.ndarray,
    alpha_deg: float,
    u_current: np.ndarray | None = None,
    pressure_radius_kpa: float | None = None,
    prefilter: bool = True,
) -> np.ndarray:
    """Table rows whose targets lie in the cone (and the pressure ball, if given).

    Parameters
    ----------
    table : SampleTable
    apex : (3,) float
    axis : (3,) float
    alpha_deg : float
    u_current : (N,) float, optional
    pressure_radius_kpa : float, optional
    prefilter : bool

    Returns
    -------
    rows : (h,) int
        Sorted table rows.
    """
    pos = cone_candidates(table, apex, axis, alpha_deg) if prefilter else np.arange(table.valid_index.size)
    cosines = cone_cosines(table.valid_targets[pos], apex, axis)
    rows = table.valid_index[pos[cosines >= np.cos(np.deg2rad(alpha_deg))]]
    if pressure_radius_kpa is not None and rows.size:
        du = table.pressure_kpa[rows] - u_current
        rows = rows[np.einsum("ij,ij->i", du, du) <= pressure_radius_kpa**2]
    return rows


def select_neighbours(
    table: SampleTable,
    tip_position: np.ndarray,
    axis: np.ndarray,
    u_current: np.ndarray,
    alpha_deg: float,
    h_min: int,
    widen_factor: float = 1.5,
    alpha_max_deg: float | None = None,
    pressure_radius_kpa: float | None = None,
    prefilter: bool = True,
) -> FovSelection:
    """Samples whose targeting points lie in the kinematic FOV cone.

    Parameters
    ----------
    table : SampleTable
    tip_position : (3,) float
        Cone apex ``p``.
    axis : (3,) float
        Unit camera axis ``z_L``.
    u_current : (N,) float
        Current pressures (used only with ``pressure_radius_kpa``).
    alpha_deg : float
        Initial half-angle.
    h_min : int
        Neighbours needed (``> N`` for a determined fit).
    widen_factor : float
        Growth of alpha per retry (1 disables widening).
    alpha_max_deg : float, optional
        Largest half-angle tried (default ``alpha_deg``).
    pressure_radius_kpa : float, optional
        Keep only samples with ``|u_j - u_current| <= r``.
    prefilter : bool
        Use the exact KD-tree prefilter (False: test every sample; same result).

    Returns
    -------
    FovSelection
    """
    alpha_max_deg = alpha_deg if alpha_max_deg is None else alpha_max_deg
    for alpha in alpha_schedule(alpha_deg, widen_factor, alpha_max_deg):
        rows = cone_members(table, tip_position, axis, alpha, u_current, pressure_radius_kpa, prefilter)
        if rows.size >= h_min:
            return FovSelection(ok=True, indices=rows, alpha_deg=alpha)
    reason = f"only {rows.size} samples within {alpha:.3g} deg (need h_min={h_min})"
    return FovSelection(ok=False, indices=rows, alpha_deg=alpha, reason=reason)
