"""The sweep's held-out pressures and the table's error there: how far the table's
interpolant (:class:`softnav.lookup.interp.PoseMap`) of the grid is from the FEM.

Every sweep solves ``sweep.holdout_points`` pressures besides its grid: uniform random
points (``numpy.random.default_rng(sweep.holdout_seed)``) on its face, the swept chambers
each in ``[0, upper]`` above ``sweep.common_kpa``. With the mirror copies on, a point with
``p_c1 > p_c0`` is solved at its mirror image (the table is exactly mirror symmetric, so the
error is the same). Each point is solved from the nearest converged grid point by
continuation. The error of the table there (tip position mm, axis deg; the file's
``holdout_*`` attributes: max and RMS) is what every reader of the table inherits.
"""

from __future__ import annotations

import logging

import numpy as np

from softnav.config import Config

log = logging.getLogger(__name__)

__all__ = ["holdout_pressures", "summary", "table_errors"]


def holdout_pressures(cfg: Config, levels: np.ndarray) -> np.ndarray:
    """The held-out pressures (H, N) kPa of the sweep of ``cfg`` (module docstring)."""
    s = cfg.sweep
    n_chambers = cfg.robot.geometry.n_chambers
    rng = np.random.default_rng(s.holdout_seed)
    ab = rng.uniform(float(levels[0]), float(levels[-1]), (s.holdout_points, 2))
    if s.symmetry_copies:
        ab = np.sort(ab, axis=1)[:, ::-1]  # p_c0 >= p_c1: the solved half of the face
    P = np.zeros((s.holdout_points, n_chambers))
    P[:, s.chambers[0]], P[:, s.chambers[1]] = ab[:, 0], ab[:, 1]
    return P + s.common_kpa


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1)))


def table_errors(samples: dict, holdout: dict, method: str = "hermite") -> tuple[np.ndarray, np.ndarray] | None:
    """(position error (H,) mm, axis error (H,) deg) of the table of ``samples`` at the
    held-out FEM solutions ``holdout`` (``pressure_kpa``, ``tip_position_mm``, ``tip_axis``,
    ``converged``); NaN where a point did not converge. None when the samples make no
    table (a sector sweep's part file: the error is computed on the merged file)."""
    from softnav.lookup.interp import PoseMap

    P = np.asarray(holdout["pressure_kpa"], float)
    pos_err, axis_err = np.full(len(P), np.nan), np.full(len(P), np.nan)
    if len(P) == 0:
        return pos_err, axis_err
    try:
        table = PoseMap(samples, method=method)
    except ValueError as exc:
        log.info("held-out error not computed: %s", exc)
        return None
    for h in np.flatnonzero(np.asarray(holdout["converged"], bool)):
        pred = table.evaluate(P[h])
        pos_err[h] = float(np.linalg.norm(pred.position_mm - holdout["tip_position_mm"][h]))
        axis_err[h] = float(_angle_deg(pred.axis, np.asarray(holdout["tip_axis"][h], float)))
    return pos_err, axis_err


def summary(pos_err: np.ndarray, axis_err: np.ndarray) -> dict:
    """The file attributes of the held-out error: max and RMS over the converged points
    (NaN without any), and the number of points."""
    ok = np.isfinite(pos_err)

    def stat(x, f):
        return float(f(x[ok])) if ok.any() else float("nan")

    return {
        "holdout_points": int(pos_err.size),
        "holdout_converged": int(ok.sum()),
        "holdout_position_max_mm": stat(pos_err, np.max),
        "holdout_position_rms_mm": stat(pos_err, lambda x: np.sqrt(np.mean(x * x))),
        "holdout_axis_max_deg": stat(axis_err, np.max),
        "holdout_axis_rms_deg": stat(axis_err, lambda x: np.sqrt(np.mean(x * x))),
    }
