"""The tip force estimated online from the tracker's pose and the model's compliance.

Measurement. At the measured pressures u the model predicts the free tip pose (x0(u),
n0(u)) (the table's forward map, :class:`softnav.control.openloop.ModelPose`); a force f
on the tip moves it, to first order, by the exact FEM compliance interpolated at u
(:func:`softnav.control.jacobian.interpolate_compliance`): z = [x - x0(u); n - n0(u)] =
H(u) f + v, H = [dpos_df; daxis_df] (6 x 3), v the tracker's noise plus the model's
calibrated uncertainty, R = diag(s_x^2 I_3, s_n^2 I_3).

The body's pressure. A silicone body lags its chamber pressure by a play band
(:mod:`softnav.plant.hysteresis`; ``calibrate.hysteresis_kpa``, which the calibration
fits, e.g. 0.477 +- 0.024 kPa against the ci rig's 0.5). The model is read at the play
operator's output q = clip(q_prev, u - r, u + r) of the measured pressures (r the half
band), the pressure that bends the body, not at u itself: measured on the ci loop (the
first row of docs/controller.md's "Load estimation" table), the plant's 0.5 kPa band read
at u is the largest error of the estimate (its RMS before the load 3.56 mN with the band
in the plant, 2.05 mN with the plant's band switched off, 2.75 mN with the tracker's
noise switched off instead).

Process. A random walk across the tip axis a, f_k = f_{k-1} + w, w ~ N(0, q^2 dt P_lat),
q = ``FORCE_RATE_N_SQRT_S``, P_lat = I - a a^T. The force along the axis is not estimated:
it barely moves a soft robot's tip (the ci robot: 1 mm/N along its axis against 53 mm/N
across it; a 0.5 mm reading is 0.5 N there), and a filter that carries it turns the
model's smallest axial errors into tens of mN (measured on the ci loop: 7 mN RMS along
the axis against 2.7 mN across it with the axial component held by a 10 mN prior). After
each update the estimate and its covariance are projected across the current axis
(a constrained Kalman filter, Simon, Optimal State Estimation, 2006, sec. 7.5): the
estimate is the force's component across the tip axis, with zero variance along it.

A Kalman filter on these (Bar-Shalom, Li & Kirubarajan, Estimation with Applications to
Tracking and Navigation, 2001, ch. 5): ``step(u, x, n, dt)`` predicts, updates, and returns
the estimate with its covariance. Contact: a wall pushes the tip along its inward
normal, so an estimate whose direction lies within ``CONTACT_ANGLE_DEG`` of the wall's
normal at the tip and whose size exceeds ``CONTACT_SIGMAS`` of its standard deviation
along that normal is reported as contact (:func:`contact_detected`).

The force limit. In contact the wall holds the tip: a pressure step du that would move the
free tip by dx = dpos_du du into the wall (along -nu, nu the wall's inward normal) instead
raises the wall's push f_n nu until the tip stays, nu . (dx + C nu df_n) = 0, so
df_n = a^T du with a = -dpos_du^T nu / (nu^T C nu), C = dpos_df the tip compliance
(:func:`wall_force_row`). The QP (:func:`softnav.control.ik.solve_ik`) keeps the predicted
push below ``controller.max_contact_force_n`` by CONTACT_SIGMAS of the estimate's standard
deviation along nu: a^T du <= F_max - f_n - 3 sigma_n, f_n the estimate's component along
nu. The wall is taken as a push at the tip (the estimator's model of it); the body touches
near the tip, where a push moves the tip almost as much (measured on the ci plant: the row
predicts 6.0 mN/kPa where the FEM with the wall gives 5.0, tests/verification/test_contact_plant.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.control.jacobian import interpolate_compliance
from softnav.lookup.table import SampleTable
from softnav.plant.hysteresis import play

__all__ = [
    "CONTACT_ANGLE_DEG",
    "CONTACT_SIGMAS",
    "FORCE_RATE_N_SQRT_S",
    "ForceEstimate",
    "LoadEstimator",
    "LoadedModelPose",
    "WallLimit",
    "contact_detected",
    "wall_force_row",
]

#: the random walk's rate (N / sqrt(s)): a 20 mN change is ~1 sigma of the walk over 1 s
FORCE_RATE_N_SQRT_S = 0.02
#: the prior's standard deviation (N) of every component at the start (no load known)
PRIOR_N = 0.01
#: contact: the estimate within this angle (deg) of the wall's inward normal
CONTACT_ANGLE_DEG = 45.0
#: contact: the estimate's component along the normal above this many of its sigmas
CONTACT_SIGMAS = 3.0


@dataclass(frozen=True)
class ForceEstimate:
    """force_n (3,) N and its covariance (3, 3) N^2, base frame; innovation (6,) mm / unit."""

    force_n: np.ndarray
    covariance_n2: np.ndarray
    innovation: np.ndarray


class LoadEstimator:
    """Kalman filter of the tip force (module docstring).

    Parameters
    ----------
    model : callable
        ``model(u) -> (position (3,), axis (3,))``: the free model's pose at pressures u.
    table : SampleTable
        Holds the tip compliance (``dpos_df``, ``daxis_df``).
    position_sigma_mm, axis_sigma_rad : float
        The measurement's standard deviation per component: tracker noise and model
        uncertainty combined.
    k : int
        Samples blended by the compliance interpolation.
    band_kpa : float
        The body's play band (full width, kPa; module docstring), 0 for none.
    """

    def __init__(
        self,
        model,
        table: SampleTable,
        position_sigma_mm: float,
        axis_sigma_rad: float,
        k: int = 4,
        band_kpa: float = 0.0,
    ):
        if not table.has_compliance:
            raise ValueError("load estimation needs a table with the tip compliance (dpos_df, daxis_df)")
        if not (position_sigma_mm > 0 and axis_sigma_rad > 0):
            raise ValueError(f"sigmas must be > 0, got {position_sigma_mm}, {axis_sigma_rad}")
        if not (np.isfinite(band_kpa) and band_kpa >= 0):
            raise ValueError(f"band_kpa must be finite and >= 0, got {band_kpa}")
        self.model, self.table, self.k = model, table, int(k)
        self.half_band = 0.5 * float(band_kpa)
        self.q: np.ndarray | None = None  # the body's pressure (the play's state), kPa
        self.R = np.diag([position_sigma_mm**2] * 3 + [axis_sigma_rad**2] * 3)
        self.f = np.zeros(3)
        self.P = PRIOR_N**2 * (np.eye(3) - np.diag([0.0, 0.0, 1.0]))  # across the straight robot's axis

    def compliance(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dpos_df (3, 3), daxis_df (3, 3)) of the model at ``u``."""
        return interpolate_compliance(self.table, u, self.k)

    def body_pressure(self, u: np.ndarray) -> np.ndarray:
        """The play operator's output (n,) kPa at measured pressures ``u`` (its state moves;
        from a vented body at the first call)."""
        self.q = play(np.zeros_like(u) if self.q is None else self.q, u, self.half_band)
        return self.q

    def step(self, u: np.ndarray, position_mm: np.ndarray, axis: np.ndarray, dt: float) -> ForceEstimate:
        """One reading: the pose (base frame) at measured pressures ``u``, ``dt`` s after the last."""
        u = np.asarray(u, float)
        q = self.body_pressure(u)
        x0, n0 = self.model(q)
        C, D = self.compliance(q)
        H = np.vstack([C, D])
        a = n0 / np.linalg.norm(n0)
        lateral = np.eye(3) - np.outer(a, a)
        self.P = self.P + FORCE_RATE_N_SQRT_S**2 * max(float(dt), 0.0) * lateral
        z = np.concatenate([np.asarray(position_mm, float) - x0, np.asarray(axis, float) - n0])
        nu = z - H @ self.f
        S = H @ self.P @ H.T + self.R
        K = np.linalg.solve(S, H @ self.P).T  # P H^T S^-1 (S, P symmetric)
        self.f = self.f + K @ nu
        IKH = np.eye(3) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ self.R @ K.T  # Joseph form: stays symmetric positive
        self.f, self.P = lateral @ self.f, lateral @ self.P @ lateral
        return ForceEstimate(self.f.copy(), self.P.copy(), nu)


class LoadedModelPose:
    """The forward map under the estimated load: ``model(u)`` moved by the compliance at u
    times ``estimator.f`` (the pose a payload or a wall gives the controller's model)."""

    def __init__(self, model, estimator: LoadEstimator) -> None:
        self.model, self.estimator = model, estimator

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip position mm, unit tip axis) at ``u`` (N,) kPa under the estimated force."""
        x, n = self.model(u)
        C, D = self.estimator.compliance(u)
        m = n + D @ self.estimator.f
        return x + C @ self.estimator.f, m / np.linalg.norm(m)


def contact_detected(est: ForceEstimate, wall_normal: np.ndarray) -> bool:
    """Whether the estimate is a wall's push: along ``wall_normal`` (3,), the wall's normal
    into the cavity at the tip, within CONTACT_ANGLE_DEG, and above CONTACT_SIGMAS of its
    standard deviation along it."""
    nrm = np.asarray(wall_normal, float)
    nrm = nrm / np.linalg.norm(nrm)
    f = est.force_n
    size = float(np.linalg.norm(f))
    along = float(f @ nrm)
    sigma = float(np.sqrt(max(nrm @ est.covariance_n2 @ nrm, 0.0)))
    return size > 0 and along >= size * np.cos(np.radians(CONTACT_ANGLE_DEG)) and along > CONTACT_SIGMAS * sigma


@dataclass(frozen=True)
class WallLimit:
    """A detected contact for the QP: ``normal`` (3,) the wall's inward unit normal at the
    tip, ``force_n`` the estimated push along it (N) and ``sigma_n`` its standard deviation
    (N), ``limit_n`` the most it may reach."""

    normal: np.ndarray
    force_n: float
    limit_n: float
    sigma_n: float = 0.0

    @classmethod
    def of(cls, est: ForceEstimate, wall_normal: np.ndarray, limit_n: float) -> "WallLimit":
        """The contact of estimate ``est`` against the wall's inward normal (3,)."""
        nu = np.asarray(wall_normal, float)
        nu = nu / np.linalg.norm(nu)
        sigma = float(np.sqrt(max(nu @ est.covariance_n2 @ nu, 0.0)))
        return cls(nu, float(est.force_n @ nu), float(limit_n), sigma)


def wall_force_row(dpos_du: np.ndarray, compliance: np.ndarray, wall: WallLimit) -> tuple[np.ndarray, float]:
    """The force limit as a row of the QP, ``a^T du <= b`` (module docstring).

    dpos_du : (3, N) mm/kPa, the tip's pressure sensitivities; compliance : (3, 3) mm/N,
    the tip compliance dpos_df. Returns a (N,) N/kPa (the push's growth per pressure step)
    and b = limit_n - force_n - CONTACT_SIGMAS sigma_n (N)."""
    dpos_du, compliance = np.asarray(dpos_du, float), np.asarray(compliance, float)
    if dpos_du.ndim != 2 or dpos_du.shape[0] != 3 or compliance.shape != (3, 3):
        raise ValueError(f"expected dpos_du (3, N), compliance (3, 3); got {dpos_du.shape}, {compliance.shape}")
    nu = np.asarray(wall.normal, float)
    nu = nu / np.linalg.norm(nu)
    c = float(nu @ compliance @ nu)
    if not c > 0:
        raise ValueError(f"the tip compliance along the wall's normal must be > 0 mm/N, got {c}")
    return -(dpos_du.T @ nu) / c, float(wall.limit_n - wall.force_n - CONTACT_SIGMAS * wall.sigma_n)
