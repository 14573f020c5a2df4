"""Target trajectories on the cavity surface S.

Every curve is laid out around a viewing ray from the robot base (``origin``,
default the world origin) and projected onto S along rays from that origin
(:meth:`Cavity.first_hit`), so each trajectory point is where the base would
"see" it.  The origin must lie inside the cavity.

* :func:`figure_eight` -- a lemniscate (Gerono or Bernoulli) in the tangent plane at
  the hit point of the centre direction, as in the paper's experiment (Sec. IV);
* :func:`helix` -- a spherical spiral around a direction (the paper's Fig. 8);
* :func:`polyline_on_surface` with :func:`load_csv` -- a registered polyline,
  projected and resampled by arc length;
* :func:`reachable_mask` -- which points the sample table can point at.
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from softnav.geometry.cavity import Cavity, as_points
from softnav.geometry.frames import tip_frame

logger = logging.getLogger(__name__)

LEMNISCATES = ("gerono", "bernoulli")


def project_from_origin(points: np.ndarray, cavity: Cavity, origin: np.ndarray | None = None) -> np.ndarray:
    """Project points onto S along rays from ``origin``.

    Parameters
    ----------
    points : (n, 3) float
        No point may coincide with ``origin``.
    cavity : Cavity
    origin : (3,) float, optional

    Returns
    -------
    on_surface : (n, 3) float

    Raises
    ------
    ValueError
        If a ray misses S (e.g. ``origin`` outside the cavity).
    """
    origin = _origin(origin)
    pts = as_points(points)
    hits, hit = cavity.first_hit(origin, pts - origin)
    if not np.all(hit):
        raise ValueError(f"{int((~hit).sum())} projection rays from {np.asarray(origin).tolist()} miss the cavity")
    return hits


def tangent_basis(normal: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (e1, e2) of the tangent plane with unit ``normal``.

    ``e1`` is the camera ``x_L`` of a tip looking along ``view``, projected
    into the plane; ``e2 = normal x e1``.  With an outward normal and ``view``
    close to it, (e1, e2) match the image axes (x_L, y_L).
    """
    e1 = tip_frame(view)[:, 0]
    e1 = e1 - (e1 @ normal) * normal
    if np.linalg.norm(e1) < 1e-9:
        raise ValueError("view direction is tangent to the surface")
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def lemniscate(kind: str, half_width: float, n_points: int, loops: int = 1) -> np.ndarray:
    """Planar figure-eight through the origin, starting at its crossing point.

    Gerono: ``(a sin t, (a / 2) sin 2t)``; Bernoulli:
    ``(a sin t, a sin t cos t) / (1 + cos^2 t)``; ``t`` spans ``loops`` turns.

    Parameters
    ----------
    kind : {"gerono", "bernoulli"}
    half_width : float
        ``a``: the curve spans ``[-a, a]`` along its first axis.
    n_points : int
        Points per loop (the closing point of the last loop is omitted).
    loops : int

    Returns
    -------
    xy : (n_points * loops, 2) float
    """
    t = 2.0 * np.pi * np.arange(n_points * loops) / n_points
    s, c = np.sin(t), np.cos(t)
    if kind == "gerono":
        return half_width * np.column_stack([s, s * c])
    if kind == "bernoulli":
        return half_width * np.column_stack([s, s * c]) / (1.0 + c * c)[:, None]
    raise ValueError(f"lemniscate kind must be one of {LEMNISCATES}, got {kind!r}")


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(vector, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-12:
        raise ValueError(f"{name} must be a finite non-zero (3,) vector, got {vector!r}")
    return v / np.linalg.norm(v)


def _origin(origin: np.ndarray | None) -> np.ndarray:
    """The projection centre: the world origin (robot base) by default."""
    return np.zeros(3) if origin is None else as_points(origin, "origin")[0]


def _check_counts(n_points: int, loops: int) -> None:
    if n_points < 2 or loops < 1:
        raise ValueError(f"need n_points >= 2 and loops >= 1, got {n_points}, {loops}")


def figure_eight(
    cavity: Cavity,
    center_direction: np.ndarray,
    size_deg: float | None = None,
    size_mm: float | None = None,
    n_points: int = 200,
    loops: int = 1,
    kind: str = "gerono",
    origin: np.ndarray | None = None,
) -> np.ndarray:
    """Figure-eight on S around the hit point of ``center_direction``.

    Parameters
    ----------
    cavity : Cavity
    center_direction : (3,) float
        Direction from ``origin`` to the curve's centre.
    size_deg : float, optional
        Full width as an angle seen from ``origin``: ``a = D tan(size / 2)``
        with D the distance to the centre point.
    size_mm : float, optional
        Full width in the tangent plane (``a = size_mm / 2``).  Give exactly one size.
    n_points : int
        Points per loop.
    loops : int
    kind : {"gerono", "bernoulli"}
    origin : (3,) float, optional
        Projection centre (the robot base).

    Returns
    -------
    points : (n_points * loops, 3) float
        On S, starting at the centre point.
    """
    _check_counts(n_points, loops)
    if (size_deg is None) == (size_mm is None):
        raise ValueError("give exactly one of size_deg or size_mm")
    size = size_deg if size_deg is not None else size_mm
    assert size is not None  # exactly one of the two is given (checked above)
    if not np.isfinite(size) or size <= 0.0 or (size_deg is not None and size_deg >= 180.0):
        raise ValueError(f"figure-eight size must be > 0 (and < 180 deg), got {size!r}")
    origin = _origin(origin)
    view = _unit(center_direction, "center_direction")
    hits = cavity.intersect(origin, view)
    if not hits.hit[0]:
        raise ValueError("center_direction from origin does not meet the cavity")
    center, normal = hits.points[0], hits.normal[0]
    half = size_mm / 2.0 if size_mm is not None else hits.distance[0] * np.tan(np.deg2rad(size) / 2.0)
    e1, e2 = tangent_basis(normal, view)
    xy = lemniscate(kind, half, n_points, loops)
    return project_from_origin(center + xy[:, :1] * e1 + xy[:, 1:] * e2, cavity, origin)


def helix(
    cavity: Cavity,
    axis_direction: np.ndarray,
    start_deg: float,
    end_deg: float,
    turns: float,
    n_points: int,
    origin: np.ndarray | None = None,
) -> np.ndarray:
    """Spherical spiral on S: the polar angle from ``axis_direction`` goes linearly
    from ``start_deg`` to ``end_deg`` while the azimuth makes ``turns`` turns.

    Parameters
    ----------
    cavity : Cavity
    axis_direction : (3,) float
    start_deg, end_deg : float
        Polar angles in [0, 180).
    turns : float
    n_points : int
    origin : (3,) float, optional

    Returns
    -------
    points : (n_points, 3) float
    """
    _check_counts(n_points, 1)
    for name, value in (("start_deg", start_deg), ("end_deg", end_deg)):
        if not (0.0 <= value < 180.0):
            raise ValueError(f"{name} must lie in [0, 180), got {value!r}")
    origin = _origin(origin)
    axis = _unit(axis_direction, "axis_direction")
    rot = tip_frame(axis)
    s = np.linspace(0.0, 1.0, n_points)
    polar = np.deg2rad(start_deg + (end_deg - start_deg) * s)
    azimuth = 2.0 * np.pi * turns * s
    local = np.column_stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
    return project_from_origin(origin + local @ rot.T, cavity, origin)


def load_csv(path: str | Path) -> np.ndarray:
    """Read 3-D points from a CSV file (one ``x,y,z`` row per point, mm).

    A first line that is not numeric is taken as a header and skipped.

    Returns
    -------
    points : (n, 3) float

    Raises
    ------
    ValueError
        If the file is missing, has no rows, or rows are not 3 finite numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"trajectory file not found: {path}")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if lines and not _is_numeric_row(lines[0]):
        lines = lines[1:]
    if not lines:
        raise ValueError(f"{path}: no trajectory points")
    try:
        rows = [[float(x) for x in ln.split(",")] for ln in lines]
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric value ({exc})") from None
    bad = [i for i, r in enumerate(rows) if len(r) != 3]
    if bad:
        raise ValueError(f"{path}: row {bad[0] + 1} has {len(rows[bad[0]])} columns, expected 3 (x,y,z)")
    return as_points(np.array(rows), f"{path} points")


def _is_numeric_row(line: str) -> bool:
    try:
        [float(x) for x in line.split(",")]
    except ValueError:
        return False
    return True


def resample_by_arc_length(points: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Points at arc-length multiples of ``spacing_mm`` along a polyline.

    Zero-length segments are dropped; the last vertex is appended when it is
    not itself at a multiple of the spacing (so the final gap may be shorter).

    Parameters
    ----------
    points : (n, 3) float
    spacing_mm : float

    Returns
    -------
    resampled : (m, 3) float
    """
    pts = as_points(points)
    if not np.isfinite(spacing_mm) or spacing_mm <= 0.0:
        raise ValueError(f"spacing_mm must be finite and > 0, got {spacing_mm!r}")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 0.0])
    pts, seg = pts[keep], seg[seg > 0.0]
    if pts.shape[0] < 2:
        return pts.copy()
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], spacing_mm)
    if arc[-1] - s[-1] > 1e-9 * spacing_mm:
        s = np.append(s, arc[-1])
    return np.column_stack([np.interp(s, arc, pts[:, k]) for k in range(3)])


def polyline_on_surface(
    points: np.ndarray, cavity: Cavity, spacing_mm: float, origin: np.ndarray | None = None
) -> np.ndarray:
    """Project a polyline onto S, resample it by arc length, and project again.

    The second projection puts the chord-interpolated points back on S (the
    spacing then holds to second order in spacing / curvature radius).

    Parameters
    ----------
    points : (n, 3) float
    cavity : Cavity
    spacing_mm : float
    origin : (3,) float, optional

    Returns
    -------
    on_surface : (m, 3) float
    """
    pts = as_points(points)
    # Densify first (pieces of spacing / 20), so that the projected polyline follows S
    # between the given vertices instead of cutting chords through it.
    dense = [pts[:1]]
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.ceil(20.0 * np.linalg.norm(b - a) / spacing_mm)))
        dense.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    on_s = project_from_origin(np.vstack(dense), cavity, origin)
    return project_from_origin(resample_by_arc_length(on_s, spacing_mm), cavity, origin)


def reachable_mask(points: np.ndarray, table, tol_mm: float) -> np.ndarray:
    """Whether each point lies within ``tol_mm`` of a valid sample targeting point.

    Parameters
    ----------
    points : (n, 3) float
    table : SampleTable or (m, 3) float
        A table (its ``valid_targets`` and ``target_tree`` are used) or the targeting points.
    tol_mm : float

    Returns
    -------
    reachable : (n,) bool
        False marks points farther than ``tol_mm`` from every sample target.
    """
    pts = as_points(points)
    tree = getattr(table, "target_tree", None)
    if tree is None:
        targets = as_points(table, "targets")
        tree = cKDTree(targets)
    if tree.n == 0:
        return np.zeros(pts.shape[0], dtype=bool)
    dist, _ = tree.query(pts)
    mask = dist <= tol_mm
    if not np.all(mask):
        logger.info(
            "%d of %d trajectory points farther than %g mm from any sample target",
            int((~mask).sum()),
            mask.size,
            tol_mm,
        )
    return mask


def reference_path(t, cavity: Cavity, csv_path: str | Path | None = None) -> np.ndarray:
    """The target points on S of a ``trajectory`` config section, (R, 3) mm.

    Parameters
    ----------
    t : softnav.config.Trajectory
        The section: ``kind`` picks the figure-eight (the paper), a helix, or a CSV polyline.
    cavity : Cavity
    csv_path : path, optional
        The CSV polyline to use (already resolved); replaces the section's kind when given,
        and is required for ``kind = 'csv'``.

    Raises
    ------
    ValueError
        Bad parameters or an unreadable CSV (the message says which).
    """
    if csv_path is not None:
        one = polyline_on_surface(load_csv(csv_path), cavity, t.spacing_mm)
        return np.vstack([one] * t.loops)
    if t.kind == "csv":
        raise ValueError("trajectory.kind = 'csv' needs trajectory.csv_file or --trajectory")
    if t.kind == "helix":
        return helix(
            cavity,
            np.asarray(t.center_direction),
            t.helix_start_deg,
            t.helix_end_deg,
            t.helix_turns,
            t.points_per_loop * t.loops,
        )
    return figure_eight(
        cavity, np.asarray(t.center_direction), t.size_deg, t.size_mm, t.points_per_loop, t.loops, t.shape
    )
