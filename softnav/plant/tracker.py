"""The EM tracker: a device that answers GET_POSE with the plant's tip pose plus sensor noise.

The pose comes from a :class:`~softnav.plant.robot.RobotPlant` at the chamber
pressures of a pressure source (the pump's true pressures), optionally through a
:class:`~softnav.plant.hysteresis.PlayHysteresis`; :func:`noisy_pose` adds the
position and axis noise of :class:`TrackerParams`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import protocol as P
from .framing import Clock, FramedDevice, draw_boot_id
from .hysteresis import PlayHysteresis
from .robot import RobotPlant

__all__ = ["TrackerDevice", "TrackerParams", "noisy_pose"]


@dataclass(frozen=True)
class TrackerParams:
    """EM tracker noise.

    The fields that the config sets have no default here: build them with
    :func:`softnav.plant.params.tracker_params` from the validated ``plant`` section
    (whose defaults are a typical 5-DOF EM sensor's accuracy).

    Attributes
    ----------
    position_noise_mm : float
        RMS of the 3-D position error (per-axis sigma = this / sqrt(3)).
    axis_noise_deg : float
        RMS angle between the measured and the true axis.
    session_timeout_s : float
        A session with no request for this long is closed (another host may then HELLO).
    seed : int
        Seeds the noise and the boot id when no generator is given.
    max_events : int
        Entries kept by ``events()``.
    """

    position_noise_mm: float
    axis_noise_deg: float
    session_timeout_s: float
    seed: int
    max_events: int = 10_000

    def __post_init__(self) -> None:
        for name in ("position_noise_mm", "axis_noise_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"TrackerParams.{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(self.session_timeout_s) and self.session_timeout_s > 0):
            raise ValueError(f"TrackerParams.session_timeout_s must be finite and > 0, got {self.session_timeout_s}")


def noisy_pose(
    position: np.ndarray, axis: np.ndarray, params: TrackerParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Pose (3,), (3,) with Gaussian position noise and a small random axis tilt."""
    position = np.asarray(position, dtype=float) + rng.normal(0.0, params.position_noise_mm / math.sqrt(3.0), 3)
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    tilt = rng.normal(0.0, math.radians(params.axis_noise_deg) / math.sqrt(2.0), 3)
    tilt -= (tilt @ axis) * axis  # perpendicular: two components, RMS angle = axis_noise
    tilted = axis + tilt
    return position, tilted / np.linalg.norm(tilted)


class TrackerDevice(FramedDevice):
    """EM tracker on the tip: answers GET_POSE with the plant's noisy tip pose.

    Parameters
    ----------
    plant : RobotPlant
    pressure_source : callable
        Returns the current chamber pressures (n,) kPa, e.g. ``pump.true_pressure``.
    params : TrackerParams
    rng : numpy.random.Generator, optional
        Noise source; default ``default_rng(params.seed)``.
    clock : callable
        Timestamps of the readings.
    address : int
    hysteresis : PlayHysteresis, optional
        Body hysteresis between the chamber pressures and the pose: fed with
        ``pressure_source()`` every tick and before every reading; the pose is
        taken at its effective pressures. None: the pose follows the pressures.
    sensor_frame : callable, optional
        ``(position, axis) -> (position, axis)``: what the tracker measures of the true
        pose (registration, coil offset; :class:`softnav.plant.deviations.SensorFrame`),
        applied before the noise. None: the true pose itself. ``true_pose`` is never
        transformed.
    """

    kind = P.DeviceKind.TRACKER
    n_chambers = 0
    liveness = frozenset({P.MsgId.GET_POSE, P.MsgId.HEARTBEAT})

    def __init__(
        self,
        plant: RobotPlant,
        pressure_source: Callable[[], np.ndarray],
        params: TrackerParams,
        rng: np.random.Generator | None = None,
        clock: Clock = time.monotonic,
        address: int = P.TRACKER_ADDRESS,
        hysteresis: PlayHysteresis | None = None,
        sensor_frame: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        super().__init__(address, clock, params.max_events, seed=params.seed)
        self._sensor_frame = sensor_frame
        self.params = params
        self.session_timeout_s = params.session_timeout_s
        self._plant = plant
        self._pressure_source = pressure_source
        self._hysteresis = hysteresis
        self._rng = rng if rng is not None else np.random.default_rng(params.seed)
        self.load = None  # a softnav.plant.loads.LoadedPlant under the plant (plant.tip_load), or None
        self.boot_id = draw_boot_id()
        self._event("boot", f"boot_id={self.boot_id}")

    def body_pressure(self) -> np.ndarray:
        """Pressures (n,) kPa that set the pose now (after the hysteresis, if any)."""
        p = np.asarray(self._pressure_source(), dtype=float)
        return p if self._hysteresis is None else self._hysteresis.update(p)

    def true_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free tip position (3,) mm and axis (3,) now."""
        with self._lock:
            return self._plant.tip_pose(self.body_pressure())

    def true_tip_force_n(self) -> np.ndarray:
        """(3,) N, base frame: the force on the tip now (zero without plant.tip_load)."""
        return np.zeros(3) if self.load is None else self.load.tip_force_n()

    def measure(self) -> P.Pose:
        """One noisy reading of the tip pose now."""
        with self._lock:
            position, axis = self._plant.tip_pose(self.body_pressure())
            if self._sensor_frame is not None:
                position, axis = self._sensor_frame(position, axis)
            position, axis = noisy_pose(position, axis, self.params, self._rng)
            return P.Pose(position, axis, self._clock())

    def tick(self, dt: float) -> None:
        """Advance the hysteresis state and close a quiet session (the tracker has no other
        dynamics); a plant with a state of its own (``prefetch``: the rom plant) is handed
        the body pressures, without waiting for it."""
        with self._lock:
            self.check_watchdog()
            prefetch = getattr(self._plant, "prefetch", None)
            if prefetch is not None:
                prefetch(self.body_pressure())
            elif self._hysteresis is not None:
                self.body_pressure()

    def _handlers(self):
        return {P.MsgId.GET_POSE: self._on_get_pose, P.MsgId.HEARTBEAT: self._on_heartbeat}

    def _on_heartbeat(self, _: P.Heartbeat) -> P.Message:
        self._alive()
        return self._ack(P.MsgId.HEARTBEAT)

    def _on_get_pose(self, _: P.GetPose) -> P.Message:
        self._alive()
        return self.measure()
