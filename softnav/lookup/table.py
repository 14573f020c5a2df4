"""The sample table F (paper eq. 2-3): pressures, tip poses and targeting points.

:class:`SampleTable` holds the M samples of a sweep and their targeting
points ``s_i`` (the first hit of the tip axis with the cavity surface S).  It
validates shapes once, stores read-only copies, and builds two KD-trees on
first use (cached on the instance):

* ``target_tree`` over the valid (hit) targeting points, rows ``valid_index``;
* ``pressure_tree`` over all pressures.

``target_bounds`` (a ball holding every target) and ``coarse_targets`` (a
farthest-point subsample with its covering radius) give cheap bounds on the
distance from any point to the targets, used by the FOV prefilter.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from softnav.geometry.cavity import Cavity, as_points

logger = logging.getLogger(__name__)

#: Allowed deviation of |tip_axis| from 1.
UNIT_TOL = 1e-6
#: Size of the farthest-point subsample of the targets.
N_COARSE = 256


def build_targets(
    tip_position_mm: np.ndarray, tip_axis: np.ndarray, cavity: Cavity
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targeting points ``s_i = Intersection(S, x_i)`` (paper eq. 3).

    Parameters
    ----------
    tip_position_mm : (M, 3) float
    tip_axis : (M, 3) float
    cavity : Cavity

    Returns
    -------
    target_point_mm : (M, 3) float
        First hit of the ray ``p_i + t n_i, t > 0``; NaN where not ``hit``.
    hit : (M,) bool
        The tip lies inside the cavity *and* its axis meets S.
    inside : (M,) bool
        The tip lies inside the cavity (a tip outside S gives no valid sample).
    """
    p = as_points(tip_position_mm, "tip_position_mm")
    points, hit = cavity.first_hit(p, tip_axis)
    inside = np.asarray(cavity.contains(p), dtype=bool)
    hit = hit & inside
    points = np.where(hit[:, None], points, np.nan)
    n_bad = int((~hit).sum())
    if n_bad:
        logger.info(
            "%d of %d samples have no targeting point (%d tips outside S)", n_bad, hit.size, int((~inside).sum())
        )
    return points, hit, inside


def _float_array(value, shape: tuple, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _compliance(samples: dict, rows: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The tip compliance of a lookup's ``rows`` (dpos_df, daxis_df), or (None, None)
    without it or (with a warning) where it is not finite."""
    c, d = samples.get("dpos_df"), samples.get("daxis_df")
    if c is None or d is None:
        return None, None
    c, d = np.asarray(c)[rows], np.asarray(d)[rows]
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(d))):
        logger.warning("lookup: non-finite tip compliance on converged rows; table built without it")
        return None, None
    return c, d


@dataclass(frozen=True, eq=False)
class SampleTable:
    """M samples of the pressure-to-pose map with their targeting points.

    Parameters
    ----------
    pressure_kpa : (M, N) float
    tip_position_mm : (M, 3) float
    tip_axis : (M, 3) float
        Unit vectors (within ``UNIT_TOL``).
    target_point_mm : (M, 3) float
        Finite where ``hit``; anything (NaN by convention) elsewhere.
    hit : (M,) bool
    dpos_du : (M, 3, N) float, optional
        Exact FEM sensitivities d p / d u (mm / kPa).
    daxis_du : (M, 3, N) float, optional
        d n / d u (1 / kPa); required together with ``dpos_du``.
    dpos_df, daxis_df : (M, 3, 3) float, optional
        The exact tip compliance d p / d f (mm / N) and d n / d f (1 / N), f a force on the
        tip face; given together (or both omitted).
    nodes : dict, optional
        The sweep samples the table's interpolant (:attr:`pose_map`) is built from
        (``pressure_kpa``, ``tip_position_mm``, ``tip_axis``, ``dpos_du``, ``daxis_du``,
        ``converged``; lookup.h5 /nodes) when the rows are resampled from it
        (``lookup.points_per_axis``); None: the rows are the nodes.

    Raises
    ------
    ValueError
        On any shape mismatch, non-finite data, or a non-unit axis.
    """

    pressure_kpa: np.ndarray
    tip_position_mm: np.ndarray
    tip_axis: np.ndarray
    target_point_mm: np.ndarray
    hit: np.ndarray
    dpos_du: np.ndarray | None = None
    daxis_du: np.ndarray | None = None
    dpos_df: np.ndarray | None = None
    daxis_df: np.ndarray | None = None
    nodes: dict | None = None

    def __post_init__(self) -> None:
        u = np.asarray(self.pressure_kpa)
        if u.ndim != 2 or u.shape[0] == 0 or u.shape[1] == 0:
            raise ValueError(f"pressure_kpa must have shape (M, N) with M, N >= 1, got {u.shape}")
        m, n = u.shape
        fields = {
            "pressure_kpa": _float_array(u, (m, n), "pressure_kpa"),
            "tip_position_mm": _float_array(self.tip_position_mm, (m, 3), "tip_position_mm"),
            "tip_axis": _float_array(self.tip_axis, (m, 3), "tip_axis"),
            "target_point_mm": _float_array(self.target_point_mm, (m, 3), "target_point_mm"),
        }
        hit = np.array(self.hit, dtype=bool, copy=True)
        if hit.shape != (m,):
            raise ValueError(f"hit must have shape ({m},), got {hit.shape}")
        hit.flags.writeable = False
        fields["hit"] = hit
        fields.update(self._sensitivities(m, n))
        for name, value in fields.items():
            object.__setattr__(self, name, value)
        self._check_values()

    def _sensitivities(self, m: int, n: int) -> dict:
        if (self.dpos_du is None) != (self.daxis_du is None):
            raise ValueError("dpos_du and daxis_du must be given together (or both omitted)")
        out = {}
        if self.dpos_du is not None:
            out["dpos_du"] = _float_array(self.dpos_du, (m, 3, n), "dpos_du")
            out["daxis_du"] = _float_array(self.daxis_du, (m, 3, n), "daxis_du")
        if (self.dpos_df is None) != (self.daxis_df is None):
            raise ValueError("dpos_df and daxis_df must be given together (or both omitted)")
        if self.dpos_df is not None:
            out["dpos_df"] = _float_array(self.dpos_df, (m, 3, 3), "dpos_df")
            out["daxis_df"] = _float_array(self.daxis_df, (m, 3, 3), "daxis_df")
        return out

    def _check_values(self) -> None:
        for name in ("pressure_kpa", "tip_position_mm", "tip_axis", "dpos_du", "daxis_du", "dpos_df", "daxis_df"):
            value = getattr(self, name)
            if value is not None and not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be finite")
        if not np.all(np.isfinite(self.target_point_mm[self.hit])):
            raise ValueError("target_point_mm must be finite where hit is True")
        dev = np.abs(np.linalg.norm(self.tip_axis, axis=1) - 1.0)
        if np.any(dev > UNIT_TOL):
            raise ValueError(f"tip_axis must be unit vectors (max |norm - 1| = {dev.max():.3g} > {UNIT_TOL})")

    @classmethod
    def from_sweep(
        cls,
        pressure_kpa: np.ndarray,
        tip_position_mm: np.ndarray,
        tip_axis: np.ndarray,
        cavity: Cavity,
        dpos_du: np.ndarray | None = None,
        daxis_du: np.ndarray | None = None,
    ) -> "SampleTable":
        """Build a table from sweep results by intersecting each tip axis with ``cavity``."""
        targets, hit, _ = build_targets(tip_position_mm, tip_axis, cavity)
        return cls(pressure_kpa, tip_position_mm, tip_axis, targets, hit, dpos_du, daxis_du)

    @classmethod
    def from_lookup(cls, source, with_sensitivities: bool | None = None) -> "SampleTable":
        """Table of the converged samples of a lookup file (or of its :class:`LookupData`).

        Non-converged rows (flagged in the file, possibly holding NaN) are left out of
        the table; rows without a targeting point stay in it with ``hit = False``.
        Tip axes are renormalised (sweep files store them to solver precision).

        Parameters
        ----------
        source : path or softnav.io.schema.LookupData
        with_sensitivities : bool, optional
            Carry ``dpos_du`` / ``daxis_du`` (needed by the analytic Jacobian).  Default:
            when they are finite on every converged row (otherwise they are omitted and
            a warning is logged).

        Raises
        ------
        softnav.errors.InputError
            If the file is unreadable (see :func:`softnav.io.schema.read_lookup`).
        ValueError
            If the converged rows hold non-finite values.
        """
        data = source
        if not hasattr(source, "samples"):
            from softnav.io.schema import read_lookup

            data = read_lookup(source)
        s = data.samples
        rows = np.flatnonzero(np.asarray(s["converged"], dtype=bool))
        n_dropped = s["converged"].size - rows.size
        if n_dropped:
            logger.info("lookup: %d non-converged samples left out of the table", n_dropped)
        axis = np.asarray(s["tip_axis"], dtype=float)[rows]
        axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
        sens = (s["dpos_du"][rows], s["daxis_du"][rows])
        if with_sensitivities is None:
            with_sensitivities = bool(np.all(np.isfinite(sens[0])) and np.all(np.isfinite(sens[1])))
            if not with_sensitivities:
                logger.warning("lookup: non-finite sensitivities on converged rows; table built without them")
        if not with_sensitivities:
            sens = (None, None)
        comp = _compliance(s, rows)
        return cls(
            s["pressure_kpa"][rows],
            s["tip_position_mm"][rows],
            axis,
            s["target_point_mm"][rows],
            s["hit"][rows],
            *sens,
            *comp,
            nodes=getattr(data, "nodes", None),
        )

    @property
    def n_samples(self) -> int:
        """M."""
        return self.pressure_kpa.shape[0]

    @property
    def n_chambers(self) -> int:
        """N."""
        return self.pressure_kpa.shape[1]

    @property
    def has_compliance(self) -> bool:
        """Whether ``dpos_df`` and ``daxis_df`` are stored."""
        return self.dpos_df is not None

    @property
    def has_sensitivities(self) -> bool:
        """Whether ``dpos_du`` and ``daxis_du`` are stored."""
        return self.dpos_du is not None

    @cached_property
    def pose_map(self):
        """The table's interpolant of pose and sensitivities (:class:`softnav.lookup.interp.PoseMap`,
        bicubic Hermite on the sweep's faces), or None for a table without sensitivities or
        whose samples form no sweep layout (fewer than 6 per sector)."""
        from softnav.lookup.interp import PoseMap

        if not self.has_sensitivities:
            return None
        nodes = self.nodes
        if nodes is None:
            nodes = {
                "pressure_kpa": self.pressure_kpa,
                "tip_position_mm": self.tip_position_mm,
                "tip_axis": self.tip_axis,
                "dpos_du": self.dpos_du,
                "daxis_du": self.daxis_du,
            }
        try:
            return PoseMap(nodes)
        except ValueError as exc:
            logger.info("table: no interpolant of its samples (%s)", exc)
            return None

    @cached_property
    def valid_index(self) -> np.ndarray:
        """(m,) int: rows with a targeting point, the row order of ``target_tree``."""
        return np.flatnonzero(self.hit)

    @cached_property
    def valid_targets(self) -> np.ndarray:
        """(m, 3) float: targeting points of the valid rows."""
        return self.target_point_mm[self.valid_index]

    @cached_property
    def target_tree(self) -> cKDTree:
        """KD-tree over ``valid_targets``."""
        return cKDTree(self.valid_targets)

    @cached_property
    def pressure_tree(self) -> cKDTree:
        """KD-tree over all ``pressure_kpa`` rows."""
        return cKDTree(self.pressure_kpa)

    @cached_property
    def target_bounds(self) -> tuple[np.ndarray, float]:
        """(center (3,), radius) of a ball holding every valid targeting point."""
        if self.valid_index.size == 0:
            return np.zeros(3), 0.0
        lo, hi = self.valid_targets.min(axis=0), self.valid_targets.max(axis=0)
        center = 0.5 * (lo + hi)
        return center, float(np.linalg.norm(self.valid_targets - center, axis=1).max())

    @cached_property
    def coarse_targets(self) -> tuple[np.ndarray, float]:
        """(points (k, 3), coverage): a farthest-point subsample of ``valid_targets``
        and the largest distance from any valid target to its nearest subsample point.

        ``min_k |x - points_k| - coverage`` is a lower bound on the distance
        from x to the nearest valid target.
        """
        targets = self.valid_targets
        if targets.shape[0] == 0:
            return np.zeros((0, 3)), 0.0
        chosen = farthest_point_indices(targets, min(N_COARSE, targets.shape[0]))
        coverage = float(cKDTree(targets[chosen]).query(targets)[0].max())
        return targets[chosen], coverage

    def target_distance_lower_bound(self, point: np.ndarray) -> float:
        """Cheap lower bound (mm) on the distance from ``point`` (3,) to the nearest valid target."""
        coarse, coverage = self.coarse_targets
        if coarse.shape[0] == 0:
            return float("inf")
        rel = coarse - point
        return max(0.0, float(np.sqrt(np.einsum("ij,ij->i", rel, rel).min())) - coverage)


def farthest_point_indices(points: np.ndarray, k: int) -> np.ndarray:
    """Greedy farthest-point sampling, starting from row 0.

    Parameters
    ----------
    points : (m, 3) float
    k : int
        Number of indices, 1 <= k <= m.

    Returns
    -------
    indices : (k,) int
    """
    chosen = np.zeros(k, dtype=np.intp)
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen
