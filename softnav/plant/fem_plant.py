"""The simulated robot: a smooth interpolant of a "truth" FEM sweep (a :class:`RobotPlant`).

The truth sweep is computed for a robot that differs from the controller's model
(:func:`plant_config`: scaled shear modulus, optionally a denser grid), so the
closed loop meets a model mismatch as a real robot would.

Kinematics (tip pose as a function of the chamber pressures ``u``, (N,) kPa)
---------------------------------------------------------------------------
The sweep grid holds the pressures where at most two neighbouring chambers
``(k, k+1)`` are non-zero (sector ``k``; chambers 0, 1 solved, the others
filled by the rotational symmetry copies). An arbitrary ``u`` is mapped onto
the grid by the *common-mode rule*:

1. ``m = min(u)`` is the common-mode part, ``r = u - m`` the residual; for
   N = 3 the residual has a zero entry ``j``, so it lies exactly on the grid
   of sector ``k = j + 1`` with coordinates ``(a, b) = (r_k, r_{k+1})``.
   (N > 3: the sector with the largest ``r_k + r_{k+1}`` is used and the
   other residual entries are neglected. N = 2: the grid covers the whole
   box and ``m = 0``.)
2. The pose at ``r`` comes from the table's interpolant
   (:class:`softnav.lookup.interp.PoseMap`, the one every reader of a table uses): on
   each sector's grid the bicubic Hermite patch of the samples and their exact FEM
   sensitivities, O(h^4) (a cubic RBF for a face that is no complete grid or a sweep
   without sensitivities).
3. The common mode adds its first-order effect,
   ``x(u) = x(r) + m * (dx/du)(r) . 1``, with the FEM sensitivities
   ``dpos_du``, ``daxis_du`` interpolated the same way (zero if the sweep
   carries none), or the cubic Hermite between common-mode layers. For a
   constant-curvature robot this is exact: equal pressures only lengthen the
   arm. The axis is renormalised.

Pressure-volume relation (the pump is under volumetric control)
-----------------------------------------------------------------
Chamber ``k``'s displaced volume is ``v_k = V_k(p_k) - V_k(0)`` from the
sweep's ``chamber_volume_mm3`` along its single-chamber inflation (the fluid is
taken as incompressible). Cross-coupling (a neighbour's pressure squeezing a
chamber) is neglected; its size on the sweep's grid is reported in
``FemPlant.info["pv_coupling"]`` (largest change of a chamber's volume due to the
other chambers, relative to its own swing). ``V_k`` is monotone-cubic (PCHIP),
tabulated finely and inverted on the same table, so ``pressure_from_volume``
and ``volume_from_pressure`` are exact inverses; beyond the grid both
extrapolate linearly with the end slopes (so an over-filled chamber shows an
over-pressure and trips the pump).

Hysteresis and tracker noise live in the devices
(:class:`~softnav.plant.hysteresis.PlayHysteresis` feeding the
:class:`~softnav.plant.tracker.TrackerDevice`; its ``TrackerParams``); the devices
serving a plant are wired from the config by :func:`softnav.plant.rig.make_devices`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav.lookup.interp import PoseMap, split_common_mode

from .deviations import truth_config
from .robot import check_vector, interp_extrap

__all__ = ["PV_TABLE_POINTS", "FemPlant", "PoseMap", "plant_config", "split_common_mode"]

log = logging.getLogger(__name__)

#: Points of the fine table on which V_k(p) is tabulated and inverted.
PV_TABLE_POINTS = 2001
#: Two pressures closer than this (kPa) are the same grid point.
SAME_POINT_KPA = 1e-9


def plant_config(cfg):
    """The config of the simulated robot: ``cfg`` with the shear modulus scaled by
    ``cfg.plant.shear_modulus_scale`` and, if ``cfg.plant.points_per_axis`` is set, a
    denser sweep grid. Its truth sweep is what the plant interpolates.

    With ``plant.robot`` (the simulated robot in absolute terms) it is
    :func:`softnav.plant.deviations.truth_config`: that robot with its fabrication draws,
    gravity along the tilted mount, no symmetry copies (the truth stage solves every sector)."""
    if cfg.plant.robot is not None:
        return truth_config(cfg)
    robot = cfg.robot
    # every isochoric constant of the law scaled (mu for Neo-Hooke, C10.. for the others)
    material = robot.material.with_shear_scale(cfg.plant.shear_modulus_scale)
    update = {"robot": robot.model_copy(update={"material": material})}
    if cfg.plant.points_per_axis is not None:
        update["sweep"] = cfg.sweep.model_copy(update={"points_per_axis": cfg.plant.points_per_axis})
    return cfg.model_copy(update=update)


@dataclass
class _PVCurve:
    """Fine monotone table of one chamber's displaced volume against its pressure."""

    p: np.ndarray
    v: np.ndarray

    def forward(self, p: float) -> float:
        return interp_extrap(p, self.p, self.v)

    def inverse(self, v: float) -> float:
        return interp_extrap(v, self.v, self.p)


class FemPlant:
    """Smooth pressure-to-pose map (:class:`PoseMap`) and P-V relation from a truth sweep
    (see module docstring).

    Parameters
    ----------
    samples : dict
        ``SweepData.samples``: ``pressure_kpa`` (M, N), ``tip_position_mm`` (M, 3),
        ``tip_axis`` (M, 3), ``chamber_volume_mm3`` (M, N), ``converged`` (M,) and
        optionally ``dpos_du``, ``daxis_du`` (M, 3, N).
    kernel : str
        Kernel of ``scipy.interpolate.RBFInterpolator`` (faces without a grid).
    method : {"hermite", "linear", "rbf"}
        The interpolant's (:class:`softnav.lookup.interp.PoseMap`).

    Attributes
    ----------
    n_chambers : int
    upper_kpa : float
        Largest swept pressure.
    info : dict
        Sample counts per sector, whether sensitivities were used, P-V coupling.
    """

    def __init__(self, samples: dict, kernel: str = "cubic", method: str = "hermite") -> None:
        self.samples = samples  # the sweep's samples (the tip compliance of softnav.plant.loads)
        self.pose_map = PoseMap(samples, kernel, method)
        self.n_chambers, self.upper_kpa, ok = self.pose_map.n_chambers, self.pose_map.upper_kpa, self.pose_map.ok
        u = np.asarray(samples["pressure_kpa"], dtype=float)
        volume = np.asarray(samples["chamber_volume_mm3"], float)
        self._pv = [_pv_curve(u[ok], volume[ok], k) for k in range(self.n_chambers)]
        self.info = {**self.pose_map.info, "pv_coupling": _pv_coupling(u[ok], volume[ok], self._pv)}

    @classmethod
    def from_file(cls, path: str | Path, **kwargs) -> "FemPlant":
        """Plant from a sweep.h5 file (``softnav.io.schema.read_sweep``)."""
        from softnav.io.schema import read_sweep

        return cls(read_sweep(path).samples, **kwargs)

    # ---- RobotPlant
    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) for chamber pressures ``p`` (N,) kPa."""
        return self.pose_map.tip_pose(p)

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Displaced volumes (N,) mm^3 holding chamber pressures ``p`` (N,) kPa."""
        u = check_vector(p, self.n_chambers, "p")
        return np.array([c.forward(x) for c, x in zip(self._pv, u)])

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Chamber pressures (N,) kPa for displaced volumes ``v`` (N,) mm^3."""
        vol = check_vector(v, self.n_chambers, "v")
        return np.array([c.inverse(x) for c, x in zip(self._pv, vol)])


def _single_chamber_rows(u: np.ndarray, k: int) -> np.ndarray:
    others = np.delete(np.arange(u.shape[1]), k)
    return np.all(np.abs(u[:, others]) <= SAME_POINT_KPA, axis=1)


def _pv_curve(u: np.ndarray, volume: np.ndarray, k: int) -> _PVCurve:
    from scipy.interpolate import PchipInterpolator

    rows = _single_chamber_rows(u, k) & np.isfinite(volume[:, k])
    p, idx = np.unique(u[rows, k], return_index=True)
    v = volume[rows, k][idx]
    if p.size < 2 or p[0] > SAME_POINT_KPA:
        raise ValueError(
            f"chamber {k}: need finite chamber_volume_mm3 at 0 kPa and at least one "
            "more single-chamber pressure in the truth sweep"
        )
    if np.any(np.diff(v) <= 0):
        raise ValueError(
            f"chamber {k}: volume is not strictly increasing with pressure "
            f"({v.tolist()} mm^3 at {p.tolist()} kPa); the P-V relation cannot be inverted"
        )
    fine = np.linspace(p[0], p[-1], PV_TABLE_POINTS)
    vf = PchipInterpolator(p, v - v[0])(fine)
    return _PVCurve(fine, vf)


def _pv_coupling(u: np.ndarray, volume: np.ndarray, curves: list[_PVCurve]) -> float:
    """Largest |V_k(u) - V_k(u_k e_k)| over the samples, relative to chamber k's swing."""
    worst = 0.0
    for k, curve in enumerate(curves):
        rows = np.isfinite(volume[:, k])
        v0 = volume[_single_chamber_rows(u, k) & rows, k].min()
        own = np.array([curve.forward(x) for x in u[rows, k]])
        swing = curve.v[-1] - curve.v[0]
        worst = max(worst, float(np.max(np.abs(volume[rows, k] - v0 - own)) / swing))
    return worst
