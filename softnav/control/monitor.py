"""The host's checks of the tracker: every reading against itself, the host clock and the model.

One checker (:class:`TrackerMonitor`) serves ``track``, ``teleop`` and ``probe``. Per
tracker reading ``y_k`` (tip position in the tracker frame, after the host's
registration) taken with the chamber pressures ``u_k`` measured by the pump:

* **plausibility** (:class:`PoseChecks`): a non-finite reading (``bad_pose``), no new
  timestamp for ``stale_periods`` periods (``stale_pose``), a tip faster than the robot
  can move (``pose_jump``);
* **clock** (``clock_jump``): between two fresh readings the tracker clock advanced
  ``dt_tracker``, the host clock ``dt_host``; ``|dt_tracker - dt_host| > clock_tolerance_s``,
  or the offset ``t_tracker - t_host`` more than ``clock_tolerance_s`` (plus 1000 ppm of the
  elapsed time: crystal drift) away from its first value. A tracker whose clock jumps
  otherwise widens the jump check's limit with its own ``dt``;
* **frozen** (``tracker_frozen``): the last ``F = frozen_readings`` readings spread less
  than the tracker's stated noise allows. With the stated per-reading RMS ``s_n`` (3-D),
  ``S = sum_i |y_i - mean(y)|^2`` is ``s_n^2 / 3`` times a chi-square of ``3 (F - 1)``
  degrees of freedom for a tracker at rest, more for a moving one; ``S`` below its
  ``1e-9`` quantile is a frozen value (a live tracker shows its noise);
* **innovation** (``innovation``, needs the model): ``r_k = y_k - h(u_k)`` with ``h`` the
  controller's forward map (:class:`softnav.control.openloop.ModelPose`); ``|r_k| >
  g sqrt(s_m^2 + s_n^2)`` with ``g = innovation_gate`` and ``s_m = model_error_mm`` (the
  calibration's held-out prediction RMS in a calibrated config);
* **innovation change** (``innovation_drift``, needs the model): the model's error is a
  bias that moves only with the pose, the tracker noise is white. Over a window of ``W``
  readings (``innovation_window_s``) the mean innovation of the last ``A = max(1, W // 5)``
  readings against the mean of the ``A`` readings ``W`` earlier: ``d = |mean r_now - mean
  r_then|`` against ``g s_n sqrt(2 / A) + e |mean h_now - mean h_then|`` with ``e =
  model_motion_error``: the noise of the two means plus the model's error on the motion it
  predicts. A drift of ``v`` mm/s reaches ``d = v W dt``; a value frozen while the model
  moves, ``d = |dh|``;
* **tracking error** (``tracking_error``, :meth:`TrackerMonitor.error`): the measured
  pointing error above ``max_error_mm`` (or no pointing) for ``max_error_s``.

Each raises :class:`PoseFault`; the loops stop in the safe state (vented, the log written,
exit code 3). :meth:`TrackerMonitor.margins` reports the largest ratio of each test
statistic to its threshold over the run (1 would have stopped it): the false-alarm margin
is its inverse (measured in docs/track.md).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from softnav.config import Config

log = logging.getLogger(__name__)

__all__ = ["FROZEN_FALSE_ALARM", "POSE_FAULTS", "MonitorParams", "PoseChecks", "PoseFault", "TrackerMonitor"]

#: run statuses of the host-side tracker checks (a safe stop, like a device fault; exit 3)
POSE_FAULTS = (
    "bad_pose",
    "stale_pose",
    "pose_jump",
    "clock_jump",
    "tracker_frozen",
    "innovation",
    "innovation_drift",
    "tracking_error",
    # controller.load_estimation: a detected wall force above controller.max_contact_force_n
    "contact_force",
)
#: false-alarm probability of one window of the frozen-value test for a tracker at rest
FROZEN_FALSE_ALARM = 1e-9
#: the tracker and host clocks may run apart by this rate (1000 ppm) before clock_jump
CLOCK_RATE_TOLERANCE = 1e-3


class PoseFault(Exception):
    """A tracker reading the host refuses to act on; ``status`` is one of :data:`POSE_FAULTS`."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class PoseChecks:
    """Host-side plausibility of the tracker readings (``cfg.track``).

    A reading is *fresh* when its timestamp is later than the last fresh one's. Checks:

    * non-finite position, axis or timestamp, or an axis that is not a unit vector within
      10 % -> ``bad_pose``;
    * no fresh reading for ``stale_periods`` periods (host clock), or a reading older than
      ``clock_tolerance_s`` on the host clock (its age from the source's clock map) ->
      ``stale_pose``;
    * the tracker clock advanced more or less than the host clock by ``clock_tolerance_s``
      between two fresh readings, or its offset from the host clock moved that much (plus
      :data:`CLOCK_RATE_TOLERANCE` of the elapsed time) since the first -> ``clock_jump``;
    * between two fresh readings ``dt`` apart (tracker clock) the tip moved more than
      ``max_tip_speed_mm_s * dt + jump_margin_mm`` or the axis turned more than
      ``max_axis_rate_deg_s * dt + jump_margin_deg`` -> ``pose_jump``. The speeds bound
      what the pistons can do to the robot, the margins the sensor noise (docs/track.md).
    """

    period_s: float
    stale_periods: int
    max_tip_speed_mm_s: float
    max_axis_rate_deg_s: float
    jump_margin_mm: float
    jump_margin_deg: float
    clock_tolerance_s: float = math.inf
    _last: tuple | None = None  # (timestamp, position, axis) of the last fresh reading
    _last_fresh_host: float = float("nan")
    _offset0: tuple[float, float] | None = None  # (t_tracker - t_host, t_host) of the first reading
    clock_ratio: float = 0.0  # the largest clock statistic / tolerance seen

    @classmethod
    def from_config(cls, cfg: Config, period_s: float | None = None) -> "PoseChecks":
        """The checks of the ``track`` section (period: ``1 / rate_hz`` unless given)."""
        tr = cfg.track
        return cls(
            1.0 / tr.rate_hz if period_s is None else period_s,
            tr.stale_periods,
            tr.max_tip_speed_mm_s,
            tr.max_axis_rate_deg_s,
            tr.jump_margin_mm,
            tr.jump_margin_deg,
            tr.clock_tolerance_s,
        )

    def check(self, pose, now: float, age_s: float | None = None) -> bool:
        """True for a fresh reading, False for a repeated one still within the stale limit;
        raises :class:`PoseFault` otherwise. ``now`` is the host clock; ``age_s`` the
        reading's age on it (a tracker source's clock map, softnav.plant.trackers): a
        reading older than ``clock_tolerance_s`` is stale however new its timestamp (its
        clock ran that far behind the host's)."""
        p = np.asarray(pose.position_mm, dtype=float)
        n = np.asarray(pose.axis, dtype=float)
        ts = float(pose.t_s)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n)) and math.isfinite(ts)):
            raise PoseFault("bad_pose", f"non-finite tracker reading: position {p.tolist()}, axis {n.tolist()}, t {ts}")
        norm = float(np.linalg.norm(n))
        if abs(norm - 1.0) > 0.1:
            raise PoseFault("bad_pose", f"tracker axis {n.tolist()} is not a unit vector (|n| = {norm:.3g})")
        if age_s is not None and math.isfinite(age_s) and age_s > self.clock_tolerance_s:
            raise PoseFault(
                "stale_pose",
                f"tracker reading {age_s * 1e3:.0f} ms old on the host clock "
                f"(track.clock_tolerance_s {self.clock_tolerance_s * 1e3:.0f} ms)",
            )
        if self._last is not None and ts <= self._last[0]:
            silent = now - self._last_fresh_host
            if silent >= self.stale_periods * self.period_s - 1e-9:
                raise PoseFault(
                    "stale_pose",
                    f"no new tracker reading for {silent * 1e3:.0f} ms ({silent / self.period_s:.1f} periods; "
                    f"limit {self.stale_periods})",
                )
            return False
        self._check_clock(ts, now)
        if self._last is not None:
            dt = ts - self._last[0]
            moved = float(np.linalg.norm(p - self._last[1]))
            turned = math.degrees(math.acos(float(np.clip(np.dot(n / norm, self._last[2]), -1.0, 1.0))))
            lim_mm = self.max_tip_speed_mm_s * dt + self.jump_margin_mm
            lim_deg = self.max_axis_rate_deg_s * dt + self.jump_margin_deg
            if moved > lim_mm or turned > lim_deg:
                raise PoseFault(
                    "pose_jump",
                    f"tracker pose jumped {moved:.1f} mm / {turned:.1f} deg in {dt * 1e3:.0f} ms "
                    f"(limits {lim_mm:.1f} mm / {lim_deg:.1f} deg)",
                )
        self._last = (ts, p, n / norm)
        self._last_fresh_host = now
        return True

    def _check_clock(self, ts: float, now: float) -> None:
        if self._offset0 is None:
            self._offset0 = (ts - now, now)
            return
        tol = self.clock_tolerance_s
        if self._last is not None:
            step = (ts - self._last[0]) - (now - self._last_fresh_host)
            self.clock_ratio = max(self.clock_ratio, abs(step) / tol)
            if abs(step) > tol:
                raise PoseFault(
                    "clock_jump",
                    f"tracker clock advanced {ts - self._last[0]:.3f} s while the host's advanced "
                    f"{now - self._last_fresh_host:.3f} s (tolerance {tol:g} s)",
                )
        moved = (ts - now) - self._offset0[0]
        allowed = tol + CLOCK_RATE_TOLERANCE * (now - self._offset0[1])
        self.clock_ratio = max(self.clock_ratio, abs(moved) / allowed)
        if abs(moved) > allowed:
            raise PoseFault(
                "clock_jump",
                f"tracker clock ran {moved:+.3f} s apart from the host's since the first reading "
                f"(tolerance {allowed:.3g} s)",
            )


@dataclass(frozen=True)
class MonitorParams:
    """Thresholds of the model and frozen-value tests (module docstring).

    Attributes
    ----------
    noise_mm : float
        The tracker's stated per-reading position RMS (3-D); 0: no frozen-value test.
    model_error_mm : float
        RMS of the model's tip-position prediction.
    motion_error : float
        Relative error of the model's predicted motion.
    gate : float
        Gate of the innovation tests, in RMS units.
    window : int
        Readings of the innovation-change window ``W``.
    frozen : int
        Readings of the frozen-value test ``F``.
    max_error_mm, max_error_s : float
        The tracking-error supervisor's bound and duration.
    """

    noise_mm: float
    model_error_mm: float
    motion_error: float
    gate: float
    window: int
    frozen: int
    max_error_mm: float
    max_error_s: float

    @classmethod
    def from_config(cls, cfg: Config, period_s: float) -> "MonitorParams":
        """The ``track`` section's tests at one reading every ``period_s``."""
        tr = cfg.track
        return cls(
            tr.tracker_noise_mm,
            tr.model_error_mm,
            tr.model_motion_error,
            tr.innovation_gate,
            max(5, round(tr.innovation_window_s / period_s)),
            tr.frozen_readings,
            tr.max_error_mm,
            tr.max_error_s,
        )

    @property
    def average(self) -> int:
        """Readings averaged at each end of the innovation-change window, ``A``."""
        return max(1, self.window // 5)

    @property
    def frozen_floor(self) -> float:
        """``S`` (mm^2) below which the last ``F`` readings count as frozen (0: no test)."""
        dof = 3 * (self.frozen - 1)
        return float(self.noise_mm**2 / 3.0 * chi2.ppf(FROZEN_FALSE_ALARM, dof))


class TrackerMonitor:
    """The shared tracker checker of ``track``, ``teleop`` and ``probe`` (module docstring).

    Parameters
    ----------
    checks : PoseChecks
    params : MonitorParams
    model : callable, optional
        ``model(u) -> (tip position (3,) mm, tip axis (3,))`` at the measured pressures
        ``u`` (N,) kPa, in the frame of the registered readings; None: no innovation tests.
    """

    def __init__(
        self,
        checks: PoseChecks,
        params: MonitorParams,
        model: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        self.checks, self.params, self.model = checks, params, model
        self._y: deque = deque(maxlen=params.frozen)
        self._rh: deque = deque(maxlen=params.window + params.average)
        self._above_since: float | None = None
        self._ratios = {"innovation": 0.0, "innovation_drift": 0.0, "tracker_frozen": 0.0, "tracking_error": 0.0}

    @classmethod
    def from_config(cls, cfg: Config, model=None, period_s: float | None = None) -> "TrackerMonitor":
        """The checks of ``cfg.track`` at one reading every ``period_s`` (default ``1 / rate_hz``)."""
        period = 1.0 / cfg.track.rate_hz if period_s is None else period_s
        return cls(PoseChecks.from_config(cfg, period), MonitorParams.from_config(cfg, period), model)

    @staticmethod
    def table_model(table):
        """The controller's forward map of ``table`` (:class:`~softnav.control.openloop.ModelPose`),
        or None (with a warning) for a table without sensitivities."""
        from softnav.control.openloop import ModelPose

        if not table.has_sensitivities:
            log.warning("the table has no sensitivities: the tracker is not checked against the model")
            return None
        return ModelPose(table)

    def check(self, pose, pressures, now: float, age_s: float | None = None) -> bool:
        """All tests of one reading (``pose`` registered, ``pressures`` (N,) kPa measured with
        it, ``now`` the host clock, ``age_s`` its age on it if known): True for a fresh
        reading, False for a repeated one; raises :class:`PoseFault`."""
        if not self.checks.check(pose, now, age_s):
            return False
        y = np.asarray(pose.position_mm, dtype=float)
        self._frozen(y, np.asarray(pose.axis, dtype=float))
        if self.model is not None:
            u = np.asarray(pressures, dtype=float)
            if not np.all(np.isfinite(u)):
                raise PoseFault("bad_pose", f"non-finite measured pressures {u.tolist()} with the tracker reading")
            h = np.asarray(self.model(u)[0], dtype=float)
            self._innovation(y - h, h)
        return True

    def _frozen(self, y: np.ndarray, axis: np.ndarray) -> None:
        prm = self.params
        self._y.append(np.concatenate([y, axis]))
        if prm.noise_mm <= 0 or len(self._y) < prm.frozen:
            return
        arr = np.asarray(self._y)
        spread = float(np.sum((arr[:, :3] - arr[:, :3].mean(axis=0)) ** 2))
        floor = prm.frozen_floor
        self._ratio("tracker_frozen", floor / max(spread, 1e-300))
        if spread < floor:
            same = bool(np.all(arr == arr[-1]))
            raise PoseFault(
                "tracker_frozen",
                f"the last {prm.frozen} tracker readings spread {math.sqrt(spread / prm.frozen):.4f} mm RMS "
                f"({'identical' if same else 'below the stated noise'}; a live tracker shows its "
                f"{prm.noise_mm:g} mm noise)",
            )

    def _innovation(self, r: np.ndarray, h: np.ndarray) -> None:
        prm = self.params
        sigma = math.hypot(prm.model_error_mm, prm.noise_mm)
        size = float(np.linalg.norm(r))
        self._ratio("innovation", size / (prm.gate * sigma))
        if size > prm.gate * sigma:
            raise PoseFault(
                "innovation",
                f"tracker reading {size:.1f} mm from the model's pose at the measured pressures "
                f"(gate {prm.gate:g} x {sigma:.2f} mm)",
            )
        self._rh.append(np.concatenate([r, h]))
        if len(self._rh) < prm.window + prm.average:
            return
        arr, a = np.asarray(self._rh), prm.average
        now, then = arr[-a:].mean(axis=0), arr[:a].mean(axis=0)
        change = float(np.linalg.norm(now[:3] - then[:3]))
        moved = float(np.linalg.norm(now[3:] - then[3:]))
        limit = prm.gate * prm.noise_mm * math.sqrt(2.0 / a) + prm.motion_error * moved
        self._ratio("innovation_drift", change / max(limit, 1e-300))
        if change > limit:
            raise PoseFault(
                "innovation_drift",
                f"the innovation moved {change:.1f} mm in {prm.window} readings while the model moved "
                f"{moved:.1f} mm (limit {limit:.2f} mm)",
            )

    def error(self, t: float, error_mm: float) -> None:
        """The tracking-error supervisor: raises ``tracking_error`` once the measured pointing
        error (NaN: no pointing) has stayed above ``max_error_mm`` for ``max_error_s``."""
        prm = self.params
        if math.isfinite(error_mm) and error_mm <= prm.max_error_mm:
            self._above_since = None
            return
        if self._above_since is None:
            self._above_since = t
        held = t - self._above_since
        self._ratio("tracking_error", held / prm.max_error_s)
        if held >= prm.max_error_s:
            raise PoseFault(
                "tracking_error",
                f"pointing error above {prm.max_error_mm:g} mm for {held:.2f} s (now {error_mm:.1f} mm)",
            )

    def _ratio(self, name: str, value: float) -> None:
        self._ratios[name] = max(self._ratios[name], value)

    def margins(self) -> dict[str, float]:
        """The largest statistic / threshold ratio of each test over the run so far (>= 1
        stops a run): ``clock_jump``, ``innovation``, ``innovation_drift``, ``tracker_frozen``,
        ``tracking_error``."""
        return {"clock_jump": self.checks.clock_ratio, **self._ratios}
