"""Simulated pump and tracker devices: state machines without any transport.

A device takes a decoded :class:`~softnav.plant.protocol.Frame` and returns the
reply frame (``handle``), and advances its dynamics and safety checks by an
explicit time step (``tick``). The server in :mod:`softnav.plant.server` feeds
them from a serial line in real time; tests can drive them directly with a fake
clock. The rules they implement are written out in ``docs/protocol.md``.

The physics sits behind :class:`RobotPlant`: the chamber pressure-volume
relation and the tip pose as functions of chamber pressure. :class:`LinearPlant`
is a small analytic stand-in; the FEM plant implements the same Protocol.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, NamedTuple, Protocol, runtime_checkable

import numpy as np

from . import protocol as P

__all__ = [
    "RobotPlant",
    "LinearPlant",
    "Device",
    "PumpParams",
    "PumpDevice",
    "PumpHistory",
    "TrackerParams",
    "TrackerDevice",
    "Event",
]

log = logging.getLogger(__name__)

Clock = Callable[[], float]


# -------------------------------------------------------------------------- plant

@runtime_checkable
class RobotPlant(Protocol):
    """The physics a simulated device needs from a robot model."""

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        """Displaced volume (n,) mm^3 that holds chamber pressures ``p`` (n,) kPa."""
        ...

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        """Chamber pressures (n,) kPa for displaced volumes ``v`` (n,) mm^3."""
        ...

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and unit axis (3,) for chamber pressures ``p`` (n,) kPa."""
        ...


def _check_vector(x, n: int, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


def constant_curvature_tip(bend_rad: float, phi_rad: float, length_mm: float
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Tip of a constant-curvature arc from the origin along +z.

    Parameters
    ----------
    bend_rad : float
        Total bending angle of the arc.
    phi_rad : float
        Direction of the bending plane about z.
    length_mm : float
        Arc length.

    Returns
    -------
    position : (3,) float
    axis : (3,) float
        Unit tangent at the tip.
    """
    half = 0.5 * bend_rad
    # (1 - cos t) / t and sin t / t, both regular at t = 0
    lateral = length_mm * math.sin(half) * (math.sin(half) / half if half else 0.0)
    along = length_mm * (math.sin(bend_rad) / bend_rad if bend_rad else 1.0)
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    position = np.array([lateral * c, lateral * s, along])
    axis = np.array([math.sin(bend_rad) * c, math.sin(bend_rad) * s, math.cos(bend_rad)])
    return position, axis


@dataclass(frozen=True)
class LinearPlant:
    """Analytic plant for tests: linear chamber compliance, constant-curvature bending.

    Chamber ``i`` sits at angle ``2 pi i / n`` around the axis; inflating it bends the
    tip away from it by ``bend_rad_per_kpa`` per kPa of imbalance, and the mean
    pressure lengthens the arm by ``elongation_per_kpa``.
    """

    n_chambers: int = 3
    compliance_mm3_per_kpa: float = 2.0
    length_mm: float = 60.0
    bend_rad_per_kpa: float = 0.02
    elongation_per_kpa: float = 0.001

    def __post_init__(self) -> None:
        if not 1 <= self.n_chambers <= P.MAX_CHAMBERS:
            raise ValueError(f"n_chambers must be in [1, {P.MAX_CHAMBERS}], got {self.n_chambers}")
        for name in ("compliance_mm3_per_kpa", "length_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")

    def volume_from_pressure(self, p: np.ndarray) -> np.ndarray:
        return self.compliance_mm3_per_kpa * _check_vector(p, self.n_chambers, "p")

    def pressure_from_volume(self, v: np.ndarray) -> np.ndarray:
        return _check_vector(v, self.n_chambers, "v") / self.compliance_mm3_per_kpa

    def tip_pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _check_vector(p, self.n_chambers, "p")
        angles = 2.0 * np.pi * np.arange(self.n_chambers) / self.n_chambers
        push = -np.array([p @ np.cos(angles), p @ np.sin(angles)])  # away from inflated side
        bend = self.bend_rad_per_kpa * float(np.hypot(*push))
        phi = float(np.arctan2(push[1], push[0]))
        length = self.length_mm * (1.0 + self.elongation_per_kpa * float(p.mean()))
        return constant_curvature_tip(bend, phi, length)


# --------------------------------------------------------------------- framework

class Event(NamedTuple):
    """One entry of a device event log."""

    t: float
    kind: str
    detail: str


@runtime_checkable
class Device(Protocol):
    """What the server needs from a logical device on the line."""

    address: int
    n_chambers: int

    def handle(self, frame: P.Frame) -> P.Frame | None:
        """Reply to one request frame (None: no reply)."""
        ...

    def tick(self, dt: float) -> None:
        """Advance dynamics and safety checks by ``dt`` seconds."""
        ...


def _draw_boot_id(rng: np.random.Generator, avoid: int = 0) -> int:
    while True:
        boot_id = int(rng.integers(1, 2**32))
        if boot_id != avoid:
            return boot_id


class _FramedDevice:
    """Shared request handling: duplicate suppression, decoding, dispatch, replies."""

    kind: P.DeviceKind
    n_chambers: int

    def __init__(self, address: int, clock: Clock, max_events: int) -> None:
        self.address = int(address)
        self._clock = clock
        self._lock = threading.RLock()
        self._events: deque[Event] = deque(maxlen=max_events)
        self._last: tuple[tuple[int, int, bytes], P.Frame] | None = None
        self.boot_id = 0

    def handle(self, frame: P.Frame) -> P.Frame | None:
        """Reply frame for a request frame; the same request twice in a row is applied once.

        Replies (message id >= 0x80) are ignored: no reply, nothing cached.
        """
        if frame.msg_id >= 0x80:
            return None
        key = (frame.seq, frame.msg_id, frame.payload)
        with self._lock:
            self._before_request()
            if self._last is not None and self._last[0] == key:
                self._event("duplicate", f"seq={frame.seq} msg=0x{frame.msg_id:02X}")
                return self._last[1]
            reply = P.make_frame(self.address, frame.seq, self._dispatch(frame))
            self._last = (key, reply)
            return reply

    def events(self) -> list[Event]:
        """Copy of the event log, oldest first."""
        with self._lock:
            return list(self._events)

    def _dispatch(self, frame: P.Frame) -> P.Message:
        handler = self._handlers().get(frame.msg_id)
        if handler is None:
            return self._error(P.ErrorCode.UNKNOWN_MESSAGE, frame.msg_id)
        try:
            message = frame.message()
        except P.ProtocolError as exc:
            self._event("refused", f"bad payload for 0x{frame.msg_id:02X}: {exc}")
            return self._error(P.ErrorCode.BAD_PAYLOAD, frame.msg_id)
        return handler(message)

    def _on_hello(self, message: P.Hello) -> P.Message:
        if message.version != P.PROTOCOL_VERSION:
            self._event("refused", f"protocol version {message.version}")
            return self._error(P.ErrorCode.VERSION_MISMATCH, P.MsgId.HELLO)
        self._hello_seen()
        self._event("hello", f"boot_id={self.boot_id}")
        return P.HelloReply(P.PROTOCOL_VERSION, self.boot_id, self.n_chambers,
                            self._u_max(), int(self.kind))

    def _error(self, code: P.ErrorCode, msg_id: int) -> P.Error:
        return P.Error(int(code), int(msg_id), self.boot_id)

    def _ack(self, msg_id: int) -> P.Ack:
        return P.Ack(int(msg_id), self.boot_id)

    def _event(self, kind: str, detail: str = "") -> None:
        self._events.append(Event(self._clock(), kind, detail))
        log.debug("%s %s: %s", type(self).__name__, kind, detail)

    # hooks
    def _handlers(self) -> dict[int, Callable[[P.Message], P.Message]]:
        raise NotImplementedError

    def _before_request(self) -> None:
        pass

    def _hello_seen(self) -> None:
        pass

    def _u_max(self) -> float:
        return 0.0


# --------------------------------------------------------------------------- pump

@dataclass(frozen=True)
class PumpParams:
    """Pump firmware and hardware parameters.

    Attributes
    ----------
    watchdog_s : float
        Longest gap between accepted HEARTBEAT / SET_PRESSURE while armed.
    trip_kpa : float or None
        Measured pressure above which the pump vents and latches OVERPRESSURE;
        None means ``trip_factor * u_max_kpa``.
    trip_factor : float
    max_piston_rate_mm3_s : float
        Speed limit of each power-screw piston, in displaced volume per second.
    sensor_noise_kpa : float
        Standard deviation of the pressure sensor noise.
    seed : int
        Seeds the boot id and the sensor noise.
    max_history : int
        Rows kept by ``history()`` (one per tick and per accepted setpoint).
    max_events : int
    """

    watchdog_s: float = 0.2
    trip_kpa: float | None = None
    trip_factor: float = 1.1
    max_piston_rate_mm3_s: float = 500.0
    sensor_noise_kpa: float = 0.05
    seed: int = 0
    max_history: int = 200_000
    max_events: int = 100_000

    def __post_init__(self) -> None:
        positive = ("watchdog_s", "trip_factor", "max_piston_rate_mm3_s")
        for name in positive + ("sensor_noise_kpa",):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0 or (name in positive and value == 0):
                raise ValueError(f"PumpParams.{name} must be finite and "
                                 f"{'> 0' if name in positive else '>= 0'}, got {value}")
        if self.trip_kpa is not None and not (math.isfinite(self.trip_kpa) and self.trip_kpa > 0):
            raise ValueError(f"PumpParams.trip_kpa must be finite and > 0, got {self.trip_kpa}")


@dataclass(frozen=True)
class PumpHistory:
    """What the pump did, one row per tick (and per accepted setpoint).

    Attributes
    ----------
    t : (m,) float
        Device clock.
    setpoint_kpa, pressure_kpa, measured_kpa, volume_mm3 : (m, n) float
        Active setpoints, true chamber pressure (plant, noise-free), sensor
        reading and displaced piston volume.
    armed : (m,) bool
    command_t : (k,) float
        Times of the accepted SET_PRESSURE requests.
    command_kpa : (k, n) float
        The setpoints they commanded.
    """

    t: np.ndarray
    setpoint_kpa: np.ndarray
    pressure_kpa: np.ndarray
    measured_kpa: np.ndarray
    volume_mm3: np.ndarray
    armed: np.ndarray
    command_t: np.ndarray
    command_kpa: np.ndarray


def step_toward(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move each entry of ``current`` (n,) toward ``target`` (n,) by at most ``max_step``."""
    return current + np.clip(target - current, -max_step, max_step)


class PumpDevice(_FramedDevice):
    """Three (or n) power-screw cylinders under volumetric control, with device-side safety.

    Parameters
    ----------
    n_chambers : int
    u_max_kpa : float
        Largest setpoint accepted.
    plant : RobotPlant
        Chamber pressure-volume relation.
    params : PumpParams
    clock : callable
        Monotonic seconds; the watchdog and the event log read it.
    address : int
        Device address byte on the line.
    """

    kind = P.DeviceKind.PUMP

    def __init__(self, n_chambers: int, u_max_kpa: float, plant: RobotPlant,
                 params: PumpParams = PumpParams(), clock: Clock = time.monotonic,
                 address: int = P.PUMP_ADDRESS) -> None:
        if not 1 <= n_chambers <= P.MAX_CHAMBERS:
            raise ValueError(f"n_chambers must be in [1, {P.MAX_CHAMBERS}], got {n_chambers}")
        if not (math.isfinite(u_max_kpa) and u_max_kpa > 0):
            raise ValueError(f"u_max_kpa must be finite and > 0, got {u_max_kpa}")
        super().__init__(address, clock, params.max_events)
        self.n_chambers = int(n_chambers)
        self.u_max_kpa = float(u_max_kpa)
        self.params = params
        self.trip_kpa = params.trip_kpa if params.trip_kpa is not None else params.trip_factor * u_max_kpa
        self._plant = plant
        self._rng = np.random.default_rng(params.seed)
        self._history: deque[tuple] = deque(maxlen=params.max_history)
        self._commands: deque[tuple[float, np.ndarray]] = deque(maxlen=params.max_history)
        self._boot()

    # ---- public state
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def fault(self) -> P.FaultCode:
        return self._fault

    def snapshot(self) -> P.State:
        """The STATE message the device would send now."""
        with self._lock:
            return P.State(self.boot_id, self._armed, int(self._fault), self._measured,
                           self._setpoints, self._volumes)

    def true_pressure(self) -> np.ndarray:
        """Noise-free chamber pressures (n,) kPa from the plant."""
        with self._lock:
            return self._pressure.copy()

    def history(self) -> PumpHistory:
        """Arrays of everything recorded since construction."""
        with self._lock:
            rows = list(self._history)
            commands = list(self._commands)
        n = self.n_chambers
        cols = list(zip(*rows)) if rows else [()] * 6
        stack = [np.array(c, dtype=float).reshape(len(rows), n) for c in cols[1:5]]
        return PumpHistory(np.array(cols[0], dtype=float), *stack, np.array(cols[5], dtype=bool),
                           np.array([c[0] for c in commands], dtype=float),
                           np.array([c[1] for c in commands], dtype=float).reshape(len(commands), n))

    def reboot(self) -> None:
        """Simulate a power cycle: new boot id, vented, disarmed, fault and session cleared."""
        with self._lock:
            self._boot()

    # ---- dynamics
    def tick(self, dt: float) -> None:
        """Advance the pistons by ``dt`` seconds, read the sensors, run the safety checks."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        with self._lock:
            self._check_watchdog()
            target = self._plant.volume_from_pressure(self._setpoints)
            max_step = self.params.max_piston_rate_mm3_s * dt
            self._volumes = step_toward(self._volumes, np.asarray(target, dtype=float), max_step)
            self._sense()
            self._record()  # the reading that may trip is kept, then the vent's row
            self._check_sensors()

    # ---- internals
    def _boot(self) -> None:
        self.boot_id = _draw_boot_id(self._rng, self.boot_id)
        self._armed = False
        self._fault = P.FaultCode.NONE
        self._hello = False
        self._last = None
        self._setpoints = np.zeros(self.n_chambers)
        self._volumes = self._zero_volume()
        self._last_alive = self._clock()
        self._sense()
        self._event("boot", f"boot_id={self.boot_id}")
        self._record()

    def _zero_volume(self) -> np.ndarray:
        return np.array(self._plant.volume_from_pressure(np.zeros(self.n_chambers)), dtype=float)

    def _sense(self) -> None:
        self._pressure = np.array(self._plant.pressure_from_volume(self._volumes), dtype=float)
        noise = self._rng.normal(0.0, self.params.sensor_noise_kpa, self.n_chambers)
        self._measured = self._pressure + noise

    def _record(self) -> None:
        self._history.append((self._clock(), self._setpoints.copy(), self._pressure.copy(),
                              self._measured.copy(), self._volumes.copy(), self._armed))

    def _check_sensors(self) -> None:
        if not np.all(np.isfinite(self._measured)):
            self._latch(P.FaultCode.SENSOR, f"non-finite reading {self._measured.tolist()}")
        elif np.any(self._measured > self.trip_kpa):
            self._latch(P.FaultCode.OVERPRESSURE,
                        f"measured {self._measured.tolist()} > trip {self.trip_kpa}")

    def _check_watchdog(self) -> None:
        if self._armed:
            silent = self._clock() - self._last_alive
            if silent > self.params.watchdog_s:
                self._latch(P.FaultCode.WATCHDOG, f"no heartbeat for {silent:.4f} s")

    def _latch(self, fault: P.FaultCode, detail: str) -> None:
        if self._fault != P.FaultCode.NONE and not self._armed:
            return  # already latched and vented: the first fault stands
        self._fault = fault
        self._hello = False
        log.warning("pump fault %s: %s", fault.name, detail)
        self._event("alarm", f"{fault.name}: {detail}")
        self._vent(f"fault {fault.name}")

    def _vent(self, reason: str) -> None:
        self._armed = False
        self._setpoints = np.zeros(self.n_chambers)
        self._volumes = self._zero_volume()  # vent valve open: chambers at atmosphere
        self._sense()
        self._event("vent", reason)
        self._record()

    # ---- request handlers
    def _handlers(self):
        return {P.MsgId.HELLO: self._on_hello, P.MsgId.ARM: self._on_arm,
                P.MsgId.VENT: self._on_vent, P.MsgId.SET_PRESSURE: self._on_set_pressure,
                P.MsgId.HEARTBEAT: self._on_heartbeat, P.MsgId.GET_STATE: self._on_get_state}

    def _before_request(self) -> None:
        self._check_watchdog()

    def _hello_seen(self) -> None:
        self._hello = True

    def _u_max(self) -> float:
        return self.u_max_kpa

    def _on_arm(self, _: P.Arm) -> P.Message:
        if not self._hello:
            self._event("refused", "ARM before HELLO")
            return self._error(P.ErrorCode.HELLO_REQUIRED, P.MsgId.ARM)
        if self._fault != P.FaultCode.NONE:
            self._event("reset", f"cleared {self._fault.name}")
            self._fault = P.FaultCode.NONE
        if not self._armed:
            self._armed = True
            self._setpoints = np.zeros(self.n_chambers)
            self._event("arm")
        self._last_alive = self._clock()
        return self._ack(P.MsgId.ARM)

    def _on_vent(self, _: P.Vent) -> P.Message:
        self._vent("host")
        return self._ack(P.MsgId.VENT)

    def _on_set_pressure(self, message: P.SetPressure) -> P.Message:
        u = message.setpoints_kpa
        if u.shape != (self.n_chambers,):
            self._event("refused", f"{u.size} setpoints for {self.n_chambers} chambers")
            return self._error(P.ErrorCode.BAD_PAYLOAD, P.MsgId.SET_PRESSURE)
        if not (np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= self.u_max_kpa)):
            self._event("refused", f"setpoints {u.tolist()} outside [0, {self.u_max_kpa}]")
            return self._error(P.ErrorCode.OUT_OF_RANGE, P.MsgId.SET_PRESSURE)
        if self._fault != P.FaultCode.NONE:
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.SET_PRESSURE)
        if not self._armed:
            return self._error(P.ErrorCode.NOT_ARMED, P.MsgId.SET_PRESSURE)
        self._setpoints = u.copy()
        self._last_alive = self._clock()
        self._commands.append((self._clock(), u.copy()))
        self._event("setpoint", str(u.tolist()))
        self._record()
        return self._ack(P.MsgId.SET_PRESSURE)

    def _on_heartbeat(self, _: P.Heartbeat) -> P.Message:
        if self._fault != P.FaultCode.NONE:
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.HEARTBEAT)
        if self._armed:
            self._last_alive = self._clock()
        return self._ack(P.MsgId.HEARTBEAT)

    def _on_get_state(self, _: P.GetState) -> P.Message:
        return self.snapshot()


# ------------------------------------------------------------------------ tracker

@dataclass(frozen=True)
class TrackerParams:
    """EM tracker noise (defaults: a typical 5-DOF EM sensor's accuracy).

    Attributes
    ----------
    position_noise_mm : float
        RMS of the 3-D position error (per-axis sigma = this / sqrt(3)).
    axis_noise_deg : float
        RMS angle between the measured and the true axis.
    seed : int
        Seeds the noise and the boot id when no generator is given.
    """

    position_noise_mm: float = 0.5
    axis_noise_deg: float = 0.3
    seed: int = 1
    max_events: int = 10_000

    def __post_init__(self) -> None:
        for name in ("position_noise_mm", "axis_noise_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"TrackerParams.{name} must be finite and >= 0, got {value}")


def noisy_pose(position: np.ndarray, axis: np.ndarray, params: TrackerParams,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pose (3,), (3,) with Gaussian position noise and a small random axis tilt."""
    position = np.asarray(position, dtype=float) + rng.normal(
        0.0, params.position_noise_mm / math.sqrt(3.0), 3)
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    tilt = rng.normal(0.0, math.radians(params.axis_noise_deg) / math.sqrt(2.0), 3)
    tilt -= (tilt @ axis) * axis  # perpendicular: two components, RMS angle = axis_noise
    tilted = axis + tilt
    return position, tilted / np.linalg.norm(tilted)


class TrackerDevice(_FramedDevice):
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
    """

    kind = P.DeviceKind.TRACKER
    n_chambers = 0

    def __init__(self, plant: RobotPlant, pressure_source: Callable[[], np.ndarray],
                 params: TrackerParams = TrackerParams(), rng: np.random.Generator | None = None,
                 clock: Clock = time.monotonic, address: int = P.TRACKER_ADDRESS,
                 hysteresis=None) -> None:
        super().__init__(address, clock, params.max_events)
        self.params = params
        self._plant = plant
        self._pressure_source = pressure_source
        self._hysteresis = hysteresis
        self._rng = rng if rng is not None else np.random.default_rng(params.seed)
        self.boot_id = _draw_boot_id(self._rng)
        self._event("boot", f"boot_id={self.boot_id}")

    def body_pressure(self) -> np.ndarray:
        """Pressures (n,) kPa that set the pose now (after the hysteresis, if any)."""
        p = np.asarray(self._pressure_source(), dtype=float)
        return p if self._hysteresis is None else self._hysteresis.update(p)

    def true_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free tip position (3,) mm and axis (3,) now."""
        with self._lock:
            return self._plant.tip_pose(self.body_pressure())

    def measure(self) -> P.Pose:
        """One noisy reading of the tip pose now."""
        with self._lock:
            position, axis = self._plant.tip_pose(self.body_pressure())
            position, axis = noisy_pose(position, axis, self.params, self._rng)
            return P.Pose(position, axis, self._clock())

    def tick(self, dt: float) -> None:
        """Advance the hysteresis state (the tracker has no other dynamics)."""
        if self._hysteresis is not None:
            with self._lock:
                self.body_pressure()

    def _handlers(self):
        return {P.MsgId.HELLO: self._on_hello, P.MsgId.GET_POSE: self._on_get_pose,
                P.MsgId.HEARTBEAT: lambda _: self._ack(P.MsgId.HEARTBEAT)}

    def _on_get_pose(self, _: P.GetPose) -> P.Message:
        return self.measure()
