"""Fake-clock replay of the closed loop: :class:`ClosedLoop` against the simulated robot
without a serial line, a pty or real time, for studies of the control law (the gain,
pose-filter and Jacobian figures of docs/controller.md and docs/track.md). A study tool,
not part of the package (it lived in softnav.control.replay up to ad132db): run from the
repository root with ``sys.path.insert(0, "studies"); from replay import replay``.

The loop is the real one (:class:`softnav.control.loop.ClosedLoop`, same controller,
checks, filter, approach and log); the clients are replaced by direct calls:

* the pump is the volumetric model of :mod:`softnav.plant.pump` without the firmware
  (pistons move the displaced volume towards the setpoint's at most
  ``plant.max_piston_rate_mm3_s``; pressure from the plant's pressure-volume curves;
  Gaussian sensor noise ``plant.sensor_noise_kpa``), ticked every ``tick_s``;
* the tracker is the rig's own :class:`softnav.plant.tracker.TrackerDevice` (noise,
  hysteresis), on the fake clock;
* with ``plant.deviations`` the plant is served on the fabricated rig as
  :func:`softnav.plant.rig.make_devices` does it (mount, line compliance, sensor gain and
  offset, tracker registration and coil offset; docs/probe.md).

After each command the plant runs for one period, so every step sees the pose one
period after the last command, as in real time without delays. No watchdog, no link
faults: :func:`softnav.stages.track` and the integration tests cover those.

Knobs for studies (:func:`replay`): ``pump_speedup`` multiplies the piston rate;
``noise`` scales the tracker's and the pressure sensor's noise (0: none); the config's
``plant`` section sets the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from softnav.config import Config
from softnav.control.controller import Controller, controller_params
from softnav.control.loop import ClosedLoop, TrackLog, run_steps, summarise

__all__ = ["ReplayResult", "ReplayRig", "replay"]


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class _Reading:
    measured_kpa: np.ndarray


class ReplayRig:
    """Pump model + tracker device on a fake clock, with the client interfaces the loop uses."""

    def __init__(self, cfg: Config, plant, pump_speedup: float = 1.0, noise: float = 1.0, tick_s: float = 0.002):
        from softnav.plant import params
        from softnav.plant.deviations import rig_plant, sensor_calibration, sensor_frame
        from softnav.plant.pump import step_toward
        from softnav.plant.tracker import TrackerDevice

        self._step_toward = step_toward
        self.clock = _Clock()
        # the fabricated rig of plant.deviations (docs/probe.md), as make_devices wires it
        plant = rig_plant(cfg, plant)
        self.plant = plant
        dev = cfg.plant.deviations
        n_ch = cfg.robot.geometry.n_chambers
        self._gain: np.ndarray = np.ones(n_ch)
        self._offset: np.ndarray = np.zeros(n_ch)
        if dev is not None:
            self._gain, self._offset = sensor_calibration(dev, n_ch)
        self.n = cfg.robot.geometry.n_chambers
        self.rate = cfg.plant.max_piston_rate_mm3_s * pump_speedup
        self.sensor_noise = cfg.plant.sensor_noise_kpa * noise
        self.period = 1.0 / cfg.track.rate_hz
        self.tick_s = tick_s
        self.rng = np.random.default_rng(cfg.plant.seed)
        tp = params.tracker_params(cfg)
        tp = replace(tp, position_noise_mm=tp.position_noise_mm * noise, axis_noise_deg=tp.axis_noise_deg * noise)
        self._setpoints = np.zeros(self.n)
        self._volumes = np.array(plant.volume_from_pressure(np.zeros(self.n)), dtype=float)
        self._pressure = np.zeros(self.n)
        self.tracker_device = TrackerDevice(
            plant,
            self.true_pressure,
            tp,
            clock=self.clock,
            hysteresis=params.hysteresis(cfg),
            sensor_frame=None if dev is None else sensor_frame(dev),
        )
        self.pump = self  # the loop's "robot" interface: robot.pump.events(), robot.tracker.true_pose()
        self.tracker = self.tracker_device
        self.tracker_client = _TrackerClient(self)

    # ---- the physics
    def true_pressure(self) -> np.ndarray:
        return self._pressure.copy()

    def advance(self, seconds: float) -> None:
        end = self.clock.t + seconds
        while self.clock.t < end - 1e-12:
            dt = min(self.tick_s, end - self.clock.t)
            true_target = (self._setpoints - self._offset) / self._gain  # the sensor's error (PumpDevice)
            target = np.asarray(self.plant.volume_from_pressure(true_target), dtype=float)
            self._volumes = self._step_toward(self._volumes, target, self.rate * dt)
            self._pressure = np.asarray(self.plant.pressure_from_volume(self._volumes), dtype=float)
            self.clock.t += dt
            self.tracker_device.tick(dt)

    # ---- the pump client interface
    def hello(self) -> None:
        pass

    def arm(self) -> None:
        self._setpoints = np.zeros(self.n)

    def vent(self) -> None:
        self._setpoints = np.zeros(self.n)

    def heartbeat(self) -> None:
        pass

    def set_pressure(self, u) -> None:
        self._setpoints = np.asarray(u, dtype=float).copy()
        self.advance(self.period)

    def state(self) -> _Reading:
        reading = self._gain * self._pressure + self._offset
        return _Reading(reading + self.rng.normal(0.0, self.sensor_noise, self.n))

    def events(self) -> list:
        return []


class _TrackerClient:
    def __init__(self, rig: ReplayRig) -> None:
        self.rig = rig

    def hello(self) -> None:
        pass

    def pose(self):
        return self.rig.tracker_device.measure()


@dataclass(frozen=True)
class ReplayResult:
    """The loop's summary (:func:`softnav.control.loop.summarise`) and its step arrays."""

    summary: dict
    steps: dict
    loop: ClosedLoop


def replay(
    cfg: Config,
    table,
    cavity,
    ref: np.ndarray,
    plant,
    n_steps: int | None = None,
    pump_speedup: float = 1.0,
    noise: float = 1.0,
    controller: Controller | None = None,
) -> ReplayResult:
    """Run the loop of ``cfg`` on the fake clock; ``cfg.track.realtime`` is ignored (never sleeps).

    Parameters
    ----------
    cfg : Config
    table : SampleTable
        The controller's lookup table.
    cavity : Cavity
    ref : (R, 3) float
        The path on S.
    plant : RobotPlant
        The simulated robot (e.g. :class:`softnav.plant.fem_plant.FemPlant` of the truth sweep).
    n_steps : int, optional
        Path steps (default ``len(ref) - 1``).
    pump_speedup, noise : float
        See the module docstring.
    """
    from pathlib import Path

    from softnav.control.loop import device_events
    from softnav.io import schema

    cfg = cfg.model_copy(update={"track": cfg.track.model_copy(update={"realtime": False})})
    rig = ReplayRig(cfg, plant, pump_speedup, noise)
    ctrl = controller if controller is not None else Controller(table, cavity, controller_params(cfg))
    log_ = TrackLog(cfg.robot.geometry.n_chambers)
    loop = ClosedLoop(cfg, ctrl, cavity, ref, rig, rig.tracker_client, rig, log_, clock=rig.clock)
    n = len(ref) - 1 if n_steps is None else n_steps
    status, message = run_steps(loop, n, progress=False)
    data = schema.TrackData(steps=log_.steps(), events=device_events(log_, None, loop.t0), attrs={})
    return ReplayResult(summarise(data, status, message, Path("replay"), 0.0), data.steps, loop)
