"""Tracker-pose filter: a model-predicted tip pose corrected by each tracker reading.

Process model: between two readings the tip moves as the controller's own FEM model says
it moves for the change of the *measured* chamber pressures (pump STATE, 0.05 kPa sensor
noise in the simulated rig): ``p^- = p + (dp/du)(u) du``, ``n^- = n + (dn/du)(u) du``
with the table's stored sensitivities interpolated at ``u``
(:func:`softnav.control.jacobian.interpolate_sensitivities`). Correction: a fixed
fraction ``gain`` of the innovation, ``p = p^- + gain (p_meas - p^-)`` (and the same on
the axis, renormalised), i.e. a steady-state Kalman filter whose gain is set from
measurements instead of from assumed noise covariances.

Why this and not a low-pass: a low-pass filter on the pose lags a robot that moves
``v`` per reading by ``v (1 - gain) / gain``; here the motion the model predicts is not
lagged, only the model's error is (``e_model (1 - gain) / gain`` with ``e_model`` the
unmodelled part of the motion per reading: the stiffness mismatch, the hysteresis). The
tracker noise is reduced to ``sqrt(gain / (2 - gain))`` of its RMS. Measured (lag, noise
and the closed-loop error against the gain) in docs/track.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.control.jacobian import interpolate_sensitivities
from softnav.lookup.table import SampleTable

__all__ = ["FilteredPose", "PoseFilter"]


@dataclass(frozen=True)
class FilteredPose:
    """Filter output: tip position (3,) mm and unit axis (3,)."""

    position_mm: np.ndarray
    axis: np.ndarray


class PoseFilter:
    """Complementary (fixed-gain Kalman) filter of the tip pose.

    Parameters
    ----------
    table : SampleTable
        The controller's table; must hold sensitivities (``dpos_du``, ``daxis_du``).
    gain : float
        Fraction of the innovation taken per reading, in (0, 1]; 1 returns the reading.
    u_max_kpa : float
        The pressures are clipped to ``[0, u_max]`` before the sensitivity look-up.
    k : int
        Samples blended by the sensitivity interpolation.
    """

    def __init__(self, table: SampleTable, gain: float, u_max_kpa: float, k: int = 4) -> None:
        if not (np.isfinite(gain) and 0.0 < gain <= 1.0):
            raise ValueError(f"pose filter gain must lie in (0, 1], got {gain!r}")
        if not table.has_sensitivities:
            raise ValueError("the pose filter needs a table with sensitivities (dpos_du, daxis_du)")
        self.table, self.gain, self.u_max, self.k = table, float(gain), float(u_max_kpa), int(k)
        self._p: np.ndarray | None = None
        self._n: np.ndarray | None = None
        self._u: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the estimate: the next reading starts it afresh."""
        self._p = self._n = self._u = None

    def predict(self, u_measured: np.ndarray) -> None:
        """Move the estimate by the model's motion for the pressure change since the last call."""
        u = np.clip(np.asarray(u_measured, dtype=float), 0.0, self.u_max)
        if self._p is not None and self._n is not None and self._u is not None:
            du = u - self._u
            dpos, daxis = interpolate_sensitivities(self.table, 0.5 * (u + self._u), self.k)
            self._p = self._p + dpos @ du
            n = self._n + daxis @ du
            self._n = n / np.linalg.norm(n)
        self._u = u

    def update(self, position_mm: np.ndarray, axis: np.ndarray) -> FilteredPose:
        """Correct the estimate with one reading and return it."""
        p = np.asarray(position_mm, dtype=float)
        n = np.asarray(axis, dtype=float)
        n = n / np.linalg.norm(n)
        if self._p is None or self._n is None:
            self._p, self._n = p.copy(), n.copy()
        else:
            self._p = self._p + self.gain * (p - self._p)
            m = self._n + self.gain * (n - self._n)
            self._n = m / np.linalg.norm(m)
        return FilteredPose(self._p.copy(), self._n.copy())

    def advance(self, u_measured: np.ndarray) -> FilteredPose:
        """:meth:`predict` to ``u_measured`` without a reading (a reading taken at earlier
        pressures, already applied with :meth:`update`); the estimate now."""
        self.predict(u_measured)
        if self._p is None or self._n is None:
            raise ValueError("advance before the first update")
        return FilteredPose(self._p.copy(), self._n.copy())

    def step(self, u_measured: np.ndarray, position_mm: np.ndarray, axis: np.ndarray) -> FilteredPose:
        """:meth:`predict` to the reading's pressures, then :meth:`update` with it."""
        self.predict(u_measured)
        return self.update(position_mm, axis)
