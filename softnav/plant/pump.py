"""The pump firmware: the device-side state machine of n power-screw cylinders.

What the firmware does, whatever the host sends (``docs/protocol.md``):

* **sessions**: every request but HELLO must carry the open session's id and its MAC
  under the session key, with a sequence number above the last; a second host's HELLO
  is refused (BUSY) while the session is alive, the owner's re-HELLO vents first, and a
  VENT is honoured from anyone (it vents and ends the session) (:mod:`.framing`);
* **arming**: ``ARM`` only inside a session and with no fault latched; arming starts
  at 0 kPa;
* **setpoint check**: every ``SET_PRESSURE`` is checked on the device against
  ``[0, u_max_kpa]`` (finite, one value per chamber) and refused with
  ``OUT_OF_RANGE`` otherwise; these are real checks, not ``assert`` (``python -O``
  keeps them);
* **slew limit**: the pressure target follows an accepted setpoint at most
  ``slew_kpa_s`` per second (both directions; a vent is immediate), and never above the
  ceiling ``u_max_kpa - sensor_tolerance_kpa`` on the sensors' scale (the true pressure
  stays <= u_max for any sensor within its stated tolerance);
* **watchdog**: a session with no ``HEARTBEAT`` / accepted ``SET_PRESSURE`` (or ARM,
  RESET_FAULT, HELLO) for ``watchdog_s`` is closed; if armed, the pump vents and
  latches ``WATCHDOG``. The check runs on the server's own watchdog thread, every
  tick and before each request;
* **fault latch**: an over-pressure, an invalid (non-finite) reading, a reading
  inconsistent with the piston volume (P-V check, ``SENSOR_PV``) or an exception in
  the device code (``INTERNAL``) vents and latches a fault; the first fault stands
  until a ``RESET_FAULT`` naming it. The vent needs no P-V model (valves open, pistons
  home), so it succeeds when the model is what failed; a retried request whose original
  was acknowledged before the latch is answered FAULT_LATCHED, never the cached ACK.

The dynamics and the checks run in :meth:`PumpDevice.tick`, which the server calls from its
own tick thread (:mod:`.server`), never from the communications thread; a served pump on the
monotonic clock ticks in a process of its own instead (:mod:`.tick_process`,
``start_tick_process``): its ``tick`` then reads that process's physics and latches into the
sessions and the logs.

The chamber physics comes from a :class:`~softnav.plant.robot.RobotPlant`.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from . import protocol as P
from .framing import Clock, FramedDevice, draw_boot_id
from .robot import RobotPlant
from .tick_process import TickProcess, TickShared, TickSpec, sensor_fault

__all__ = [
    "PV_PERSIST_S",
    "TARE_MIN_READINGS",
    "TARE_SETTLE_S",
    "TARE_WINDOW_S",
    "PumpDevice",
    "PumpHistory",
    "PumpParams",
    "setpoints_in_range",
    "step_toward",
]

log = logging.getLogger(__name__)

#: A P-V mismatch must last this long (device clock) before SENSOR_PV latches: a single
#: glitched sample (an ADC spike) does not vent, a failed sensor does within 10 ms + one tick.
PV_PERSIST_S = 0.01

#: TARE's settle criterion (protocol.TARE_SETTLE_S): disarmed, no fault, vented continuously
#: for at least that long; the zero of each sensor is the mean of its readings of the last
#: TARE_WINDOW_S, at least TARE_MIN_READINGS of them (50 at a 2 ms tick), stored in 1 Pa
TARE_SETTLE_S = P.TARE_SETTLE_S
TARE_WINDOW_S = P.TARE_WINDOW_S
TARE_MIN_READINGS = 16


@dataclass(frozen=True)
class PumpParams:
    """Pump firmware and hardware parameters.

    The fields that the config sets have no default here: build them with
    :func:`softnav.plant.params.pump_params` from the validated ``plant`` section,
    so that the config holds the only default.

    Attributes
    ----------
    watchdog_s : float
        Longest gap between liveness messages (HEARTBEAT / accepted SET_PRESSURE) of a
        session; then the session closes and, if armed, the pump vents (WATCHDOG).
    trip_factor : float
        The trip pressure is ``trip_factor * u_max_kpa`` unless ``trip_kpa`` is set.
    max_piston_rate_mm3_s : float
        Speed limit of each power-screw piston, in displaced volume per second.
    sensor_noise_kpa : float
        Standard deviation of the pressure sensor noise.
    slew_kpa_s : float
        Device-side slew limit: the pressure target moves toward a new setpoint at most
        this fast (kPa/s), reported in HELLO_REPLY.
    pv_tolerance_kpa : float
        P-V plausibility: a reading further than this from the pressure that the piston
        volume implies (through the P-V curve) for ``PV_PERSIST_S`` latches SENSOR_PV.
    seed : int
        Seeds the boot id and the sensor noise.
    trip_kpa : float or None
        Measured pressure above which the pump vents and latches OVERPRESSURE;
        None means ``trip_factor * u_max_kpa``.
    max_history : int
        Rows kept by ``history()`` (one per tick and per accepted setpoint).
    max_events : int
        Entries kept by ``events()``.
    sensor_gain, sensor_offset_kpa : tuple of float, optional
        Per-chamber pressure-sensor calibration error (``plant.deviations``): the sensor reads
        ``gain p + offset``. The firmware's P-V table was recorded against its own sensor,
        so the pump reaches the pressure its sensor reads as the setpoint: the true pressure
        is ``(setpoint - offset) / gain``, and the P-V check compares readings in sensor
        units. None: an ideal sensor (gain 1, offset 0).
    sensor_tolerance_kpa : float
        The pressure sensors' stated tolerance: ``|reading - true| <= sensor_tolerance_kpa``
        over ``[0, u_max]`` (a datasheet's total error band). The pump holds at most
        ``u_max - sensor_tolerance_kpa`` on its sensors' scale, so the true pressure stays
        <= u_max; a simulated sensor whose calibration error exceeds it is refused.
    """

    watchdog_s: float
    trip_factor: float
    max_piston_rate_mm3_s: float
    sensor_noise_kpa: float
    slew_kpa_s: float
    pv_tolerance_kpa: float
    seed: int
    trip_kpa: float | None = None
    max_history: int = 200_000
    max_events: int = 100_000
    sensor_gain: tuple[float, ...] | None = None
    sensor_offset_kpa: tuple[float, ...] | None = None
    sensor_tolerance_kpa: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sensor_gain", "sensor_offset_kpa"):
            values = getattr(self, name)
            if values is not None and not all(math.isfinite(v) for v in values):
                raise ValueError(f"PumpParams.{name} must be finite, got {values}")
        if self.sensor_gain is not None and not all(g > 0 for g in self.sensor_gain):
            raise ValueError(f"PumpParams.sensor_gain must be > 0, got {self.sensor_gain}")
        positive = ("watchdog_s", "trip_factor", "max_piston_rate_mm3_s", "slew_kpa_s", "pv_tolerance_kpa")
        for name in (*positive, "sensor_noise_kpa", "sensor_tolerance_kpa"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0 or (name in positive and value == 0):
                raise ValueError(
                    f"PumpParams.{name} must be finite and {'> 0' if name in positive else '>= 0'}, got {value}"
                )
        if self.trip_kpa is not None and not (math.isfinite(self.trip_kpa) and self.trip_kpa > 0):
            raise ValueError(f"PumpParams.trip_kpa must be finite and > 0, got {self.trip_kpa}")


@dataclass(frozen=True)
class PumpHistory:
    """What the pump did, one row per tick (and per accepted setpoint).

    Attributes
    ----------
    t : (m,) float
        Device clock.
    target_kpa : (m, n) float
        The slew-limited pressure target the pistons follow.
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
    target_kpa: np.ndarray
    setpoint_kpa: np.ndarray
    pressure_kpa: np.ndarray
    measured_kpa: np.ndarray
    volume_mm3: np.ndarray
    armed: np.ndarray
    command_t: np.ndarray
    command_kpa: np.ndarray


def setpoints_in_range(u: np.ndarray, n_chambers: int, u_max_kpa: float) -> bool:
    """The device-side check of a setpoint: ``u`` is (n_chambers,), finite and in ``[0, u_max_kpa]``."""
    return bool(u.shape == (n_chambers,) and np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= u_max_kpa))


def step_toward(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move each entry of ``current`` (n,) toward ``target`` (n,) by at most ``max_step``."""
    return current + np.clip(target - current, -max_step, max_step)


class PumpDevice(FramedDevice):
    """Three (or n) power-screw cylinders under volumetric control, with device-side safety.

    Parameters
    ----------
    n_chambers : int
    u_max_kpa : float
        Largest setpoint accepted.
    plant : RobotPlant
        Chamber pressure-volume relation (the physics, and the firmware's P-V
        calibration used by the plausibility check).
    params : PumpParams
    clock : callable
        Monotonic seconds; the watchdog and the event log read it.
    address : int
        Device address byte on the line.
    """

    kind = P.DeviceKind.PUMP
    liveness = frozenset({P.MsgId.HEARTBEAT, P.MsgId.SET_PRESSURE, P.MsgId.ARM, P.MsgId.RESET_FAULT})
    vent_from_anyone = True
    _armed: bool
    _fault: P.FaultCode
    _setpoints: np.ndarray
    _target: np.ndarray
    _volumes: np.ndarray
    _pressure: np.ndarray
    _measured: np.ndarray

    def __init__(
        self,
        n_chambers: int,
        u_max_kpa: float,
        plant: RobotPlant,
        params: PumpParams,
        clock: Clock = time.monotonic,
        address: int = P.PUMP_ADDRESS,
    ) -> None:
        if not 1 <= n_chambers <= P.MAX_CHAMBERS:
            raise ValueError(f"n_chambers must be in [1, {P.MAX_CHAMBERS}], got {n_chambers}")
        if not (math.isfinite(u_max_kpa) and u_max_kpa > 0):
            raise ValueError(f"u_max_kpa must be finite and > 0, got {u_max_kpa}")
        super().__init__(address, clock, params.max_events, seed=params.seed)
        self.n_chambers = int(n_chambers)
        self.u_max_kpa = float(u_max_kpa)
        self.params = params
        self.session_timeout_s = params.watchdog_s
        self.trip_kpa = params.trip_kpa if params.trip_kpa is not None else params.trip_factor * u_max_kpa
        self._plant = plant
        self._rng = np.random.default_rng(params.seed)
        self._history: deque[tuple] = deque(maxlen=params.max_history)
        self._commands: deque[tuple[float, np.ndarray]] = deque(maxlen=params.max_history)
        self._stuck = np.full(self.n_chambers, np.nan)  # failed sensors (fail_sensor), NaN: working
        gain, offset = params.sensor_gain, params.sensor_offset_kpa
        self._gain = np.ones(self.n_chambers) if gain is None else np.asarray(gain, float)
        self._offset = np.zeros(self.n_chambers) if offset is None else np.asarray(offset, float)
        if self._gain.shape != (self.n_chambers,) or self._offset.shape != (self.n_chambers,):
            raise ValueError(f"PumpParams.sensor_gain / sensor_offset_kpa: need {self.n_chambers} values each")
        self._pv_bad_s = 0.0
        #: the pistons' home, where the chambers hold atmosphere (the P-V model once, at power-up)
        self._vent_volumes = np.array(plant.volume_from_pressure(np.zeros(self.n_chambers)), dtype=float)
        self.sensor_tolerance_kpa = float(params.sensor_tolerance_kpa)
        self._check_sensor_tolerance()
        self._zero = np.zeros(self.n_chambers)  # the sensors' tare (kPa), subtracted from every reading
        self._vented_at = 0.0  # device clock of the vent the pump is in (boot, VENT, fault, session end)
        #: the highest pressure the pump holds, on its sensors' scale: u_max less the sensors'
        #: stated tolerance, so that the true pressure stays <= u_max (a setpoint above is clamped)
        self.ceiling_kpa = self.u_max_kpa - self.sensor_tolerance_kpa
        self._shared: TickShared | None = None  # the tick process's block while one runs
        self._ticker: TickProcess | None = None
        self._latch_seen = 0.0
        self._boot()

    # ---- public state
    @property
    def armed(self) -> bool:
        """Whether actuation is enabled: ARM accepted and no vent since (VENT, session end, fault, reboot)."""
        return self._armed

    @property
    def fault(self) -> P.FaultCode:
        """The latched fault (``FaultCode.NONE`` while none)."""
        return self._fault

    def snapshot(self) -> P.State:
        """The STATE message the device would send now."""
        with self._lock:
            self._sync()
            return P.State(self.boot_id, self._armed, int(self._fault), self._measured, self._setpoints, self._volumes)

    def true_pressure(self) -> np.ndarray:
        """Noise-free chamber pressures (n,) kPa from the plant."""
        with self._lock:
            self._sync()
            return self._pressure.copy()

    def history(self) -> PumpHistory:
        """Arrays of everything recorded since construction."""
        with self._lock:
            rows = list(self._history)
            commands = list(self._commands)
        n = self.n_chambers
        cols = list(zip(*rows)) if rows else [()] * 7
        target, setpoint, pressure, measured, volume = (
            np.array(c, dtype=float).reshape(len(rows), n) for c in cols[1:6]
        )
        return PumpHistory(
            np.array(cols[0], dtype=float),
            target,
            setpoint,
            pressure,
            measured,
            volume,
            np.array(cols[6], dtype=bool),
            np.array([c[0] for c in commands], dtype=float),
            np.array([c[1] for c in commands], dtype=float).reshape(len(commands), n),
        )

    def _check_sensor_tolerance(self) -> None:
        """The simulated sensors' calibration error over [0, u_max] within their stated tolerance."""
        if not self.sensor_tolerance_kpa < self.u_max_kpa:
            raise ValueError(f"sensor_tolerance_kpa = {self.sensor_tolerance_kpa} must be below u_max {self.u_max_kpa}")
        error = self._error_band(self._offset)
        if np.any(error > self.sensor_tolerance_kpa):
            raise ValueError(
                f"the pressure sensors read up to {error.max():.4g} kPa off the true pressure over [0, "
                f"{self.u_max_kpa}] kPa (gain {self._gain.tolist()}, offset {self._offset.tolist()}): above "
                f"their stated tolerance sensor_tolerance_kpa = {self.sensor_tolerance_kpa}"
            )

    def _error_band(self, offset: np.ndarray) -> np.ndarray:
        """The largest |reading - true| (n,) kPa over [0, u_max] of sensors reading ``gain p + offset``."""
        # reading - true = (gain - 1) p + offset: linear in p, largest at p = 0 or u_max
        return np.maximum(np.abs(offset), np.abs((self._gain - 1.0) * self.u_max_kpa + offset))

    def true_from_reading(self, reading_kpa: np.ndarray) -> np.ndarray:
        """The true pressures (n,) kPa at which the sensors read ``reading_kpa`` (n,)."""
        return (np.asarray(reading_kpa, dtype=float) - self._reading_offset()) / self._gain

    def _reading_offset(self) -> np.ndarray:
        """What the sensors read at atmosphere (n,) kPa, noise aside: the offset less the tare."""
        return self._offset - self._zero

    @property
    def sensor_zero_kpa(self) -> np.ndarray:
        """The zero (n,) kPa the last TARE took (0 since boot without one)."""
        with self._lock:
            return self._zero.copy()

    def reboot(self) -> None:
        """Simulate a power cycle: new boot id, vented, disarmed, fault and session cleared."""
        with self._lock:
            self._boot()

    def fail_sensor(self, chamber: int, reading_kpa: float | None) -> None:
        """Fault injection: chamber ``chamber``'s pressure sensor reads ``reading_kpa`` from now on
        (e.g. 0.0: failed low; NaN: no reading); None repairs it."""
        with self._lock:
            self._stuck[chamber] = np.nan if reading_kpa is None else reading_kpa
            if reading_kpa is not None and math.isnan(reading_kpa):
                self._stuck[chamber] = -np.inf  # marker: reads NaN
            self._event("sensor_injected", f"chamber {chamber}: {reading_kpa}")
            self._push()

    # ---- the tick process
    def start_tick_process(self, tick_s: float) -> bool:
        """Tick in a forked process of its own every ``tick_s`` (:mod:`.tick_process`); False (and
        ticking stays in ``tick``) where that cannot hold: a clock other than ``time.monotonic``,
        or a platform without fork."""
        if self._clock is not time.monotonic or not hasattr(os, "fork") or self._ticker is not None:
            return False
        with self._lock:
            self._shared = TickShared(self.n_chambers)
            self._push()
            spec = TickSpec(
                self.n_chambers, self._gain, self._offset, self._vent_volumes, self.ceiling_kpa, self.trip_kpa,
                self.params.slew_kpa_s, self.params.max_piston_rate_mm3_s, self.params.pv_tolerance_kpa,
                PV_PERSIST_S, self.params.sensor_noise_kpa, self.params.seed, max(1, round(TARE_WINDOW_S / tick_s)),
            )  # fmt: skip
            initial = {"target": self._target, "volumes": self._volumes, "pressure": self._pressure}
            self._ticker = TickProcess(self._shared, self._plant, spec, initial, tick_s)
            self._latch_seen = 0.0
            self._ticker.start()
        return True

    def stop_tick_process(self) -> None:
        """Stop the tick process (its last state read first); the pump ticks in ``tick`` again."""
        if self._ticker is None:
            return
        with self._lock:
            self._sync()
            self._ticker.stop()
            self._ticker = None
            self._shared = None

    @property
    def tick_process(self) -> TickShared | None:
        """The running tick process's shared block (its tick counts and gaps), or None."""
        return self._shared

    def _push(self, **bump: bool) -> None:
        """Hand the commands to the tick process (under the lock)."""
        if self._shared is not None:
            self._shared.write_commands(self._armed, self._setpoints, self._stuck, self._zero, **bump)

    def _sync(self) -> None:
        """Read the tick process's physics and latch what it latched (under the lock)."""
        shared = self._shared
        if shared is None:
            return
        s = shared.read_state()
        if s["vent_seen"] == shared.vent_epoch():  # else a vent it has not seen: vented here already
            self._target, self._volumes = np.asarray(s["target"]), np.asarray(s["volumes"])
            self._pressure, self._measured = np.asarray(s["pressure"]), np.asarray(s["measured"])
        if s["latch_epoch"] != self._latch_seen:
            self._latch_seen = float(s["latch_epoch"])
            fault = P.FaultCode(int(s["latch_fault"]))
            detail = (
                shared.error_text()
                if fault == P.FaultCode.INTERNAL
                else f"measured {np.asarray(s['latch_measured']).tolist()} kPa, trip {self.trip_kpa}, piston "
                f"volume implies {np.asarray(s['latch_implied']).tolist()} kPa (tolerance "
                f"{self.params.pv_tolerance_kpa} kPa for {float(s['latch_pv_s']):.4f} s)"
            )
            self._latch(fault, f"{detail} (tick process)", t=float(s["latch_t"]))

    # ---- dynamics
    def tick(self, dt: float) -> None:
        """Advance the slew ramp and the pistons by ``dt`` seconds, read the sensors, run the safety checks."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        with self._lock:
            self.check_watchdog()
            if self._ticker is not None and self._shared is not None and not self._ticker.alive:
                self._shared = None  # no tick acts any more: tick here
                self._latch(P.FaultCode.INTERNAL, "the tick process ended (the pump ticks in its tick thread now)")
            if self._shared is not None:  # the physics and the checks are the tick process's
                self._sync()
                self._record()
                return
            if self._armed:  # the pistons hold what the sensors read as the target, at most the ceiling
                self._move_pistons(dt)
            else:  # the vent valve is open: atmosphere (true 0 kPa), whatever the P-V model
                self._volumes = self._vent_volumes.copy()
                self._pressure = np.zeros(self.n_chambers)
            self._read_sensors()
            self._record()  # the reading that may trip is kept, then the vent's row
            self._check_sensors(dt)

    def _move_pistons(self, dt: float) -> None:
        """Slew the target toward the setpoints, move the pistons toward the volume that holds it."""
        self._target = np.minimum(
            step_toward(self._target, self._setpoints, self.params.slew_kpa_s * dt), self.ceiling_kpa
        )
        # the piston never draws back past its home (vent) volume: a syringe pump at a 0 kPa
        # setpoint vents to atmosphere, it does not suck (a sensor zero's residual would)
        target_v = np.maximum(
            self._plant.volume_from_pressure(self.true_from_reading(self._target)), self._vent_volumes
        )
        max_step = self.params.max_piston_rate_mm3_s * dt
        self._volumes = step_toward(self._volumes, np.asarray(target_v, dtype=float), max_step)
        self._pressure = np.array(self._plant.pressure_from_volume(self._volumes), dtype=float)

    def fail(self, detail: str) -> None:
        """An exception escaped the device code: vent and latch INTERNAL."""
        with self._lock:
            self._latch(P.FaultCode.INTERNAL, detail)

    # ---- internals
    def _boot(self) -> None:
        self.boot_id = draw_boot_id(self.boot_id)
        self._armed = False
        self._fault = P.FaultCode.NONE
        self._clear_session()
        self._setpoints = np.zeros(self.n_chambers)
        self._target = np.zeros(self.n_chambers)
        self._volumes = self._vent_volumes.copy()
        self._pressure = np.zeros(self.n_chambers)
        self._pv_bad_s = 0.0
        self._zero = np.zeros(self.n_chambers)  # the tare is in RAM: a reboot loses it
        self._vented_at = self._clock()
        self._alive()
        self._read_sensors()
        self._push(vent=True, reset=True)
        self._event("boot", f"boot_id={self.boot_id}")
        self._record()

    def _read_sensors(self) -> None:
        """The sensor readings (n,) of the true pressures ``_pressure``: calibration error, noise, failures."""
        noise = self._rng.normal(0.0, self.params.sensor_noise_kpa, self.n_chambers)
        measured = self._gain * self._pressure + self._reading_offset() + noise
        stuck = ~np.isnan(self._stuck)
        measured[stuck] = np.where(np.isneginf(self._stuck[stuck]), np.nan, self._stuck[stuck])
        self._measured = measured

    def _record(self) -> None:
        self._history.append(
            (
                self._clock(),
                self._target.copy(),
                self._setpoints.copy(),
                self._pressure.copy(),
                self._measured.copy(),
                self._volumes.copy(),
                self._armed,
            )
        )

    def _check_sensors(self, dt: float) -> None:
        measured = self._measured
        # P-V plausibility: the pistons' displaced volume implies a pressure through the P-V curve
        # (evaluated by the tick that moved them; vented: atmosphere), read by a sensor
        implied = self._gain * self._pressure + self._reading_offset()
        kind = sensor_fault(measured, implied, self.trip_kpa, self.params.pv_tolerance_kpa)
        if kind == "SENSOR":
            self._latch(P.FaultCode.SENSOR, f"non-finite reading {measured.tolist()}")
        elif kind == "OVERPRESSURE":
            self._latch(P.FaultCode.OVERPRESSURE, f"measured {measured.tolist()} > trip {self.trip_kpa}")
        elif not kind:
            self._pv_bad_s = 0.0
        else:
            self._pv_bad_s += dt
            if self._pv_bad_s >= PV_PERSIST_S:
                self._latch(
                    P.FaultCode.SENSOR_PV,
                    f"measured {measured.tolist()} kPa, piston volume implies {implied.tolist()} kPa "
                    f"(tolerance {self.params.pv_tolerance_kpa} kPa for {self._pv_bad_s:.4f} s)",
                )

    def check_watchdog(self) -> None:
        """Latch what the tick process latched, then close a quiet session (before every request too)."""
        with self._lock:
            if self._shared is not None and self._shared.latch_epoch() != self._latch_seen:
                self._sync()  # one float polled per request; the whole state only on a new latch
            super().check_watchdog()

    def _session_expired(self, silent: float) -> None:
        if self._armed:  # a disarmed pump is vented already
            self._latch(P.FaultCode.WATCHDOG, f"no heartbeat for {silent:.4f} s")

    def _session_closing(self, reason: str) -> None:
        # BYE, the owner's re-HELLO, a VENT from outside: vented before the session ends (the
        # watchdog has latched WATCHDOG, which vented, if the pump was armed)
        if self._armed or np.any(self._setpoints):
            self._vent(f"session ends: {reason}")

    def _vent_request(self, reason: str) -> None:
        self._vent(f"VENT from outside the session: {reason}")

    def _latch(self, fault: P.FaultCode, detail: str, t: float | None = None) -> None:
        if self._fault != P.FaultCode.NONE:
            if self._armed:
                self._vent(f"fault {self._fault.name} still latched")
            return  # the first fault stands
        self._fault = fault
        self._pv_bad_s = 0.0
        self._retry_after_latch(P.ErrorCode.FAULT_LATCHED)
        log.warning("pump fault %s: %s", fault.name, detail)
        self._event("alarm", f"{fault.name}: {detail}", t)
        self._vent(f"fault {fault.name}")

    def _vent(self, reason: str) -> None:
        if self._armed or np.any(self._pressure):  # a vent of a vented pump does not restart its settling
            self._vented_at = self._clock()
        self._armed = False
        self._setpoints = np.zeros(self.n_chambers)
        self._target = np.zeros(self.n_chambers)
        # the vent valve open: chambers at atmosphere, pistons home. No P-V model here: a vent
        # must succeed when the model is what failed
        self._volumes = self._vent_volumes.copy()
        self._pressure = np.zeros(self.n_chambers)
        self._read_sensors()
        self._push(vent=True)
        self._event("vent", reason)
        self._record()

    # ---- request handlers
    def _handlers(self):
        return {
            P.MsgId.ARM: self._on_arm,
            P.MsgId.VENT: self._on_vent,
            P.MsgId.SET_PRESSURE: self._on_set_pressure,
            P.MsgId.HEARTBEAT: self._on_heartbeat,
            P.MsgId.GET_STATE: self._on_get_state,
            P.MsgId.RESET_FAULT: self._on_reset_fault,
            P.MsgId.TARE: self._on_tare,
        }

    def _u_max(self) -> float:
        return self.u_max_kpa

    def _slew(self) -> float:
        return self.params.slew_kpa_s

    def _on_arm(self, _: P.Arm) -> P.Message:
        if self._fault != P.FaultCode.NONE:
            self._event("refused", f"ARM with {self._fault.name} latched (RESET_FAULT first)")
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.ARM)
        if not self._armed:
            self._armed = True
            self._setpoints = np.zeros(self.n_chambers)
            self._target = np.zeros(self.n_chambers)
            self._push(arm=True)
            self._event("arm", f"session={self.session}")
        self._alive()
        return self._ack(P.MsgId.ARM)

    def _on_reset_fault(self, message: P.ResetFault) -> P.Message:
        if self._fault == P.FaultCode.NONE or message.fault != self._fault:
            self._event("refused", f"RESET_FAULT {message.fault}, latched {self._fault.name}")
            return self._error(P.ErrorCode.FAULT_MISMATCH, P.MsgId.RESET_FAULT)
        self._event("reset", f"cleared {self._fault.name}")
        self._fault = P.FaultCode.NONE
        self._push(reset=True)
        self._alive()
        return self._ack(P.MsgId.RESET_FAULT)

    def _on_tare(self, _: P.Tare) -> P.Message:
        """Zero the sensors at atmosphere: vented and settled, each zero within the stated tolerance."""
        if self._fault != P.FaultCode.NONE:
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.TARE)
        now = self._clock()
        if self._armed:
            self._event("refused", "TARE while armed (VENT first)")
            return self._error(P.ErrorCode.NOT_SETTLED, P.MsgId.TARE)
        count, mean = self._tare_window(now)
        if now - self._vented_at < TARE_SETTLE_S or count < TARE_MIN_READINGS:
            # not a refusal of the host: the chambers settle, the host asks again
            self._event(
                "tare_wait", f"vented {now - self._vented_at:.3f} s (settle {TARE_SETTLE_S} s), {count} readings"
            )
            return self._error(P.ErrorCode.NOT_SETTLED, P.MsgId.TARE)
        zero = np.round((self._zero + mean) * P.PA_PER_KPA) / P.PA_PER_KPA  # in Pa, an i32
        # a zero beyond the stated tolerance (a failed sensor, not an offset), or one that would leave
        # the error over [0, u_max] beyond it (the ceiling's margin); tolerance unstated (0): the P-V one
        bound = self.sensor_tolerance_kpa if self.sensor_tolerance_kpa > 0 else self.params.pv_tolerance_kpa
        band = self._error_band(self._offset - zero) if self.sensor_tolerance_kpa > 0 else np.zeros(self.n_chambers)
        if not (np.all(np.abs(zero) <= bound) and np.all(band <= bound)):  # NaN readings too
            self._event("refused", f"TARE: zero {zero.tolist()} kPa, error band {band.tolist()} beyond {bound} kPa")
            return self._error(P.ErrorCode.OUT_OF_RANGE, P.MsgId.TARE)
        self._zero = zero
        self._push()
        self._await_ticks(2)  # the ACK once the zero is in the readings (the tick process's next ticks)
        self._event("tare", f"zero {self._zero.tolist()} kPa from {count} readings")
        return self._ack(P.MsgId.TARE)

    def _await_ticks(self, n: int, timeout_s: float = 0.05) -> None:
        """Wait (at most ``timeout_s``) until the tick process has ticked ``n`` more times, so
        that what was just pushed shows in the next reading; no tick process: nothing to wait for."""
        shared = self._shared
        if shared is None:
            return
        start, deadline = shared.ticks, time.monotonic() + timeout_s
        while shared.ticks < start + n and time.monotonic() < deadline:
            time.sleep(0.0005)
        self._sync()

    def _tare_window(self, now: float) -> tuple[int, np.ndarray]:
        """(count, mean (n,) kPa) of the vented readings of the last TARE_WINDOW_S: the tick
        process's own window when one ticks (every one of its readings), else the history's."""
        if self._shared is not None:
            s = self._shared.read_state()
            count = int(s["window_count"])
            return count, np.asarray(s["window_mean"]) if count else np.zeros(self.n_chambers)
        rows = [r[4] for r in reversed(self._history) if r[0] >= now - TARE_WINDOW_S and not r[6]]
        return len(rows), np.mean(rows, axis=0) if rows else np.zeros(self.n_chambers)

    def _on_vent(self, _: P.Vent) -> P.Message:
        self._vent("host")
        return self._ack(P.MsgId.VENT)

    def _on_set_pressure(self, message: P.SetPressure) -> P.Message:
        u = message.setpoints_kpa
        if u.shape != (self.n_chambers,):
            self._event("refused", f"{u.size} setpoints for {self.n_chambers} chambers")
            return self._error(P.ErrorCode.BAD_PAYLOAD, P.MsgId.SET_PRESSURE)
        if not setpoints_in_range(u, self.n_chambers, self.u_max_kpa):
            self._event("refused", f"setpoints {u.tolist()} outside [0, {self.u_max_kpa}]")
            return self._error(P.ErrorCode.OUT_OF_RANGE, P.MsgId.SET_PRESSURE)
        if self._fault != P.FaultCode.NONE:
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.SET_PRESSURE)
        if not self._armed:
            return self._error(P.ErrorCode.NOT_ARMED, P.MsgId.SET_PRESSURE)
        self._setpoints = np.minimum(u, self.ceiling_kpa)  # the true pressure stays <= u_max
        self._push()
        self._alive()
        self._commands.append((self._clock(), u.copy()))
        clamped = "" if np.all(u <= self.ceiling_kpa) else f" (held at most {self.ceiling_kpa} kPa)"
        self._event("setpoint", f"{u.tolist()}{clamped}")
        self._record()
        return self._ack(P.MsgId.SET_PRESSURE)

    def _on_heartbeat(self, _: P.Heartbeat) -> P.Message:
        self._alive()  # the host is alive even while a fault is latched (it may read STATE and reset)
        if self._fault != P.FaultCode.NONE:
            return self._error(P.ErrorCode.FAULT_LATCHED, P.MsgId.HEARTBEAT)
        return self._ack(P.MsgId.HEARTBEAT)

    def _on_get_state(self, _: P.GetState) -> P.Message:
        return self.snapshot()
