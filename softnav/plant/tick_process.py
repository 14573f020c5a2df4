"""The pump's tick in a process of its own: slew, pistons, sensors, trip and P-V check.

A real pump's MCU runs its tick from a timer interrupt that its UART handler cannot delay.
In one Python process the tick thread waits for the interpreter whenever the communications
thread holds it (and the OS has preempted that thread) and for every garbage collection of
the process's heap (``benchmarks/bench_tick.py --diagnose`` measures both). So a served pump
(:class:`~softnav.plant.server.DeviceServer`) ticks in a forked child process that holds no
session, no event log and no interpreter lock of the communications process:

* the **commands** (armed, setpoints, vent, reset, failed sensors) are written by the pump in
  the communications process (:class:`~softnav.plant.pump.PumpDevice`, which keeps the
  sessions, the handlers and the logs);
* the **physics** (slew-limited target, piston volumes, true pressures, sensor readings) and
  a **latched fault** (SENSOR, OVERPRESSURE, SENSOR_PV) are written by the child, which vents
  on its own when it latches and stays vented until the pump sends a reset;
* both live in one shared block of float64 (:class:`TickShared`). Each side is the only writer
  of its half and brackets its writes with a sequence count (a seqlock): the child never waits
  for the communications process (a torn command block is read again at the next tick, the
  previous commands hold meanwhile); the pump re-reads a torn state block.

The child runs at a real-time priority (``SCHED_FIFO`` 2, above the server's timer threads at
1) where the OS allows it, with the garbage collector off (its loop allocates no reference
cycles), and records its tick gaps in a ring buffer of the block (``gaps_since``).
"""

from __future__ import annotations

import gc
import logging
import math
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass

import numpy as np

from . import protocol as P
from .robot import RobotPlant

__all__ = ["GAP_SLOTS", "TickProcess", "TickShared", "TickSpec", "sensor_fault"]

log = logging.getLogger(__name__)

#: tick gaps kept in the shared block's ring buffer (at 2 ms: the last 131 s)
GAP_SLOTS = 1 << 16

# the command half (written by the pump): scalars, then setpoints (n), failed sensors (n), sensor zeros (n)
_C_SEQ, _C_STOP, _C_ARMED, _C_ARM, _C_VENT, _C_RESET, _C_N = range(7)
# the state half (written by the child): scalars, then 6 arrays of n, then the gap ring
(
    _S_SEQ,
    _S_TICKS,
    _S_MAX_GAP,
    _S_LATE,
    _S_LATCH_EPOCH,
    _S_LATCH_FAULT,
    _S_LATCH_T,
    _S_LATCH_PV_S,
    _S_VENT_SEEN,
    _S_ERRORS,
    _S_WINDOW_COUNT,
    _S_N,
) = range(12)
_S_ARRAYS = ("target", "volumes", "pressure", "measured", "latch_measured", "latch_implied", "window_mean")


@dataclass(frozen=True)
class TickSpec:
    """What the child's tick needs of the pump: its constants (arrays (n,) float)."""

    n: int
    gain: np.ndarray
    offset: np.ndarray
    vent_volumes: np.ndarray
    ceiling_kpa: float
    trip_kpa: float
    slew_kpa_s: float
    max_piston_rate_mm3_s: float
    pv_tolerance_kpa: float
    pv_persist_s: float
    sensor_noise_kpa: float
    seed: int
    #: readings in TARE's averaging window (protocol.TARE_WINDOW_S / tick_s)
    window: int = 50


def sensor_fault(measured: np.ndarray, implied: np.ndarray, trip_kpa: float, pv_tolerance_kpa: float) -> str:
    """Classify one reading (n,) against the trip and the P-V implied reading (n,).

    Returns ``"SENSOR"`` (non-finite), ``"OVERPRESSURE"`` (above the trip), ``"PV"`` (further
    than the tolerance from the implied reading: a mismatch, latched only if it persists) or
    ``""`` (plausible). The pump's in-process tick and the tick process share it.
    """
    if not np.all(np.isfinite(measured)):
        return "SENSOR"
    if np.any(measured > trip_kpa):
        return "OVERPRESSURE"
    return "" if np.all(np.abs(measured - implied) <= pv_tolerance_kpa) else "PV"


class TickShared:
    """The shared block of one pump and its tick process (float64, in memory shared across fork)."""

    def __init__(self, n: int) -> None:
        self.n = int(n)
        self._c0, self._s0 = 0, _C_N + 3 * n
        self._gap0 = self._s0 + _S_N + len(_S_ARRAYS) * n
        size = self._gap0 + GAP_SLOTS
        self._raw = mp.get_context("fork").RawArray("d", size)
        self.a = np.frombuffer(self._raw, dtype=np.float64)
        self.a[:] = 0.0
        self.a[_C_N + n : _C_N + 2 * n] = np.nan  # every sensor working
        self._error = mp.get_context("fork").RawArray("c", 240)  # the exception of an INTERNAL latch

    def write_error(self, text: str) -> None:
        """The child's: what raised in its tick (before the latch is published)."""
        self._error.value = text.encode("utf-8", "replace")[: len(self._error) - 1]

    def error_text(self) -> str:
        """What raised in the tick process's tick (its INTERNAL latch)."""
        return self._error.value.decode("utf-8", "replace")

    # ---- the command half (the pump writes, under its lock)
    def write_commands(
        self, armed: bool, setpoints: np.ndarray, stuck: np.ndarray, zero: np.ndarray, **bump: bool
    ) -> None:
        """Write the commands (``zero``: the sensors' tare, kPa); ``arm=True`` / ``vent=True`` /
        ``reset=True`` count that event once."""
        a, n = self.a, self.n
        a[_C_SEQ] += 1.0  # odd: being written
        a[_C_ARMED] = float(armed)
        a[_C_N : _C_N + n] = setpoints
        a[_C_N + n : _C_N + 2 * n] = stuck
        a[_C_N + 2 * n : _C_N + 3 * n] = zero
        for name, index in (("arm", _C_ARM), ("vent", _C_VENT), ("reset", _C_RESET)):
            if bump.get(name):
                a[index] += 1.0
        a[_C_SEQ] += 1.0

    def read_commands(self) -> np.ndarray | None:
        """A consistent copy of the command half, or None if it is being written (the child's read)."""
        a = self.a
        seq = a[_C_SEQ]
        copy = a[: self._s0].copy()
        if seq % 2.0 or a[_C_SEQ] != seq:
            return None
        return copy

    def stop(self) -> None:
        """Ask the tick process to end (it exits at its next tick)."""
        self.a[_C_STOP] = 1.0

    # ---- the state half (the child writes)
    def state_view(self) -> np.ndarray:
        """The state half of the block (a view: the child writes it)."""
        return self.a[self._s0 : self._gap0]

    def read_state(self) -> dict[str, np.ndarray | float]:
        """A consistent copy of the child's state (the pump's read; retried while torn)."""
        a = self.a
        while True:
            seq = a[self._s0 + _S_SEQ]
            copy = self.state_view().copy()
            if not seq % 2.0 and a[self._s0 + _S_SEQ] == seq:
                break
            time.sleep(0)
        out: dict[str, np.ndarray | float] = {
            "ticks": copy[_S_TICKS],
            "max_gap_s": copy[_S_MAX_GAP],
            "late": copy[_S_LATE],
            "latch_epoch": copy[_S_LATCH_EPOCH],
            "latch_fault": copy[_S_LATCH_FAULT],
            "latch_t": copy[_S_LATCH_T],
            "latch_pv_s": copy[_S_LATCH_PV_S],
            "vent_seen": copy[_S_VENT_SEEN],
            "window_count": copy[_S_WINDOW_COUNT],
        }
        for i, name in enumerate(_S_ARRAYS):
            out[name] = copy[_S_N + i * self.n : _S_N + (i + 1) * self.n]
        return out

    def latch_epoch(self) -> float:
        """The count of faults the tick process has latched (one float: cheap to poll)."""
        return float(self.a[self._s0 + _S_LATCH_EPOCH])

    def vent_epoch(self) -> float:
        """The count of vents the pump has commanded."""
        return float(self.a[_C_VENT])

    def gaps_since(self, start: int) -> np.ndarray:
        """The tick gaps (s) of ticks ``start`` .. now (at most the last ``GAP_SLOTS``)."""
        ticks = int(self.a[self._s0 + _S_TICKS])
        start = max(start, ticks - GAP_SLOTS)
        index = np.arange(start, ticks) % GAP_SLOTS
        return self.a[self._gap0 + index].copy()

    @property
    def ticks(self) -> int:
        """Ticks done by the tick process so far."""
        return int(self.a[self._s0 + _S_TICKS])

    def counters(self) -> tuple[int, float, int, int]:
        """(ticks, largest gap s, ticks later than two periods, exceptions caught) of the tick
        process so far."""
        s = self.a[self._s0 :]
        return int(s[_S_TICKS]), float(s[_S_MAX_GAP]), int(s[_S_LATE]), int(s[_S_ERRORS])


class _Ticker:
    """The child's tick: the pump's physics and checks, from the shared commands."""

    def __init__(self, shared: TickShared, plant: RobotPlant, spec: TickSpec, initial: dict) -> None:
        self.shared, self.plant, self.spec = shared, plant, spec
        self.rng = np.random.default_rng(spec.seed + 1)
        self.target = np.asarray(initial["target"], float).copy()
        self.volumes = np.asarray(initial["volumes"], float).copy()
        self.pressure = np.asarray(initial["pressure"], float).copy()
        self.measured = self.pressure.copy()
        commands = shared.read_commands()
        if commands is None:  # written before the fork, so never torn here
            raise RuntimeError("the pump's commands were being written at the fork")
        self.commands: np.ndarray = commands
        c = commands
        self.armed = bool(c[_C_ARMED])
        self.arm_seen, self.vent_seen, self.reset_seen = c[_C_ARM], c[_C_VENT], c[_C_RESET]
        self.latched = False
        self.latch_reset = 0.0
        self.pv_bad_s = 0.0
        self.latch_epoch = 0
        self.errors = 0
        # TARE's window: the last readings since the pump vented, at the current zero
        self.window = np.zeros((spec.window, spec.n))
        self.window_count = 0
        self.window_zero = self.commands[_C_N + 2 * spec.n : _C_N + 3 * spec.n].copy()
        self.latch_info: tuple[float, float, float, np.ndarray, np.ndarray] = (
            0.0,
            0.0,
            0.0,
            self.pressure,
            self.pressure,
        )

    def apply_commands(self) -> None:
        c = self.shared.read_commands()
        if c is None:  # being written: the previous commands hold for this tick
            c = self.commands
        self.commands = c
        if c[_C_VENT] != self.vent_seen:
            self.vent_seen = c[_C_VENT]
            self.vent()
        if self.latched and c[_C_RESET] != self.latch_reset:
            self.latched = False
        if c[_C_ARM] != self.arm_seen:
            self.arm_seen = c[_C_ARM]
            if not self.latched and c[_C_ARMED]:
                self.armed = True
                self.target = np.zeros(self.spec.n)
        if not c[_C_ARMED] and self.armed:
            self.vent()

    def vent(self) -> None:
        self.armed = False
        self.target = np.zeros(self.spec.n)
        self.volumes = self.spec.vent_volumes.copy()  # no P-V model: valves open, pistons home
        self.pressure = np.zeros(self.spec.n)

    def step(self, dt: float) -> None:
        spec, n = self.spec, self.spec.n
        self.apply_commands()
        offset = self.offset()
        if self.armed:
            setpoints = self.commands[_C_N : _C_N + n]
            step = np.clip(setpoints - self.target, -spec.slew_kpa_s * dt, spec.slew_kpa_s * dt)
            self.target = np.minimum(self.target + step, spec.ceiling_kpa)
            target_v = np.asarray(self.plant.volume_from_pressure((self.target - offset) / spec.gain), float)
            target_v = np.maximum(target_v, spec.vent_volumes)  # the piston never draws back past home
            max_step = spec.max_piston_rate_mm3_s * dt
            self.volumes = self.volumes + np.clip(target_v - self.volumes, -max_step, max_step)
            self.pressure = np.array(self.plant.pressure_from_volume(self.volumes), dtype=float)
        noise = self.rng.normal(0.0, spec.sensor_noise_kpa, n)
        measured = spec.gain * self.pressure + offset + noise
        stuck = self.commands[_C_N + n : _C_N + 2 * n]
        failed = ~np.isnan(stuck)
        measured[failed] = np.where(np.isneginf(stuck[failed]), np.nan, stuck[failed])
        self.measured = measured
        self.check(dt)
        self.record_window()

    def record_window(self) -> None:
        """Keep the readings of a vented pump for TARE (restarted by arming and by a new zero)."""
        zero = self.commands[_C_N + 2 * self.spec.n : _C_N + 3 * self.spec.n]
        if self.armed or not np.array_equal(zero, self.window_zero):
            self.window_count = 0
            self.window_zero = zero.copy()
            if self.armed:
                return
        self.window[self.window_count % self.spec.window] = self.measured
        self.window_count += 1

    def offset(self) -> np.ndarray:
        """The sensors' offset (n,) kPa as they read now: the drawn offset less the tare's zero."""
        n = self.spec.n
        return self.spec.offset - self.commands[_C_N + 2 * n : _C_N + 3 * n]

    def check(self, dt: float) -> None:
        spec = self.spec
        implied = spec.gain * self.pressure + self.offset()
        kind = sensor_fault(self.measured, implied, spec.trip_kpa, spec.pv_tolerance_kpa)
        if kind == "PV":
            self.pv_bad_s += dt
            if self.pv_bad_s < spec.pv_persist_s:
                return
        elif not kind:
            self.pv_bad_s = 0.0
            return
        if self.latched:  # the first fault stands (vented already)
            if self.armed:
                self.vent()
            return
        code = {"SENSOR": P.FaultCode.SENSOR, "OVERPRESSURE": P.FaultCode.OVERPRESSURE, "PV": P.FaultCode.SENSOR_PV}
        self.latch(code[kind], implied)

    def latch(self, code: P.FaultCode, implied: np.ndarray) -> None:
        self.latched, self.latch_reset = True, self.commands[_C_RESET]
        self.latch_epoch += 1
        self.latch_info = (float(code), time.monotonic(), self.pv_bad_s, self.measured.copy(), implied.copy())
        self.pv_bad_s = 0.0
        self.vent()

    def fail(self) -> None:
        """An exception in the tick: latch INTERNAL (the first fault stands), vented either way."""
        self.errors += 1
        if self.latched:
            self.vent()
        else:
            self.latch(P.FaultCode.INTERNAL, np.full(self.spec.n, math.nan))

    def publish(self, ticks: int, max_gap: float, late: int, gap: float) -> None:
        shared, n = self.shared, self.spec.n
        s = shared.state_view()
        shared.a[shared._gap0 + (ticks - 1) % GAP_SLOTS] = gap
        s[_S_SEQ] += 1.0
        s[_S_TICKS], s[_S_MAX_GAP], s[_S_LATE] = ticks, max_gap, late
        s[_S_VENT_SEEN], s[_S_ERRORS] = self.vent_seen, self.errors
        count = min(self.window_count, self.spec.window)
        s[_S_WINDOW_COUNT] = count
        if count:
            s[_S_N + 6 * n : _S_N + 7 * n] = self.window[:count].mean(axis=0)
        if self.latch_epoch:
            code, t, pv_s, measured, implied = self.latch_info
            s[_S_LATCH_EPOCH], s[_S_LATCH_FAULT], s[_S_LATCH_T], s[_S_LATCH_PV_S] = self.latch_epoch, code, t, pv_s
            s[_S_N + 4 * n : _S_N + 5 * n] = measured
            s[_S_N + 5 * n : _S_N + 6 * n] = implied
        for i, value in enumerate((self.target, self.volumes, self.pressure, self.measured)):
            s[_S_N + i * n : _S_N + (i + 1) * n] = value
        s[_S_SEQ] += 1.0


def _run(shared: TickShared, plant: RobotPlant, spec: TickSpec, initial: dict, tick_s: float) -> None:
    """The child's loop: a tick every ``tick_s`` (a deadline), until the pump stops it."""
    gc.disable()
    gc.freeze()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the pump's to handle: it stops this
    with _quiet():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(2))  # above the server's timer threads (1)
    ticker = _Ticker(shared, plant, spec, initial)
    ticks, late, max_gap = 0, 0, 0.0
    last = time.monotonic()
    deadline = last + tick_s
    while not shared.a[_C_STOP]:
        wait = deadline - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        dt = now - last
        last = now
        deadline = max(deadline + tick_s, now)
        try:
            ticker.step(dt)
        except Exception as exc:  # e.g. the P-V model raised: vent, latch INTERNAL (no logging in a fork)
            if not ticker.latched:
                shared.write_error(f"{type(exc).__name__} in tick: {exc}")
            ticker.fail()
        ticks += 1
        max_gap = max(max_gap, dt)
        late += int(dt > 2.0 * tick_s)
        ticker.publish(ticks, max_gap, late, dt)


class _quiet:
    """Suppress what the OS refuses (a real-time priority without the privilege)."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, value, tb) -> bool:
        return kind is not None and issubclass(kind, (OSError, AttributeError))


class TickProcess:
    """The forked child that ticks one pump; ``start`` / ``stop``."""

    def __init__(self, shared: TickShared, plant: RobotPlant, spec: TickSpec, initial: dict, tick_s: float) -> None:
        self.shared = shared
        ctx = mp.get_context("fork")
        self._process = ctx.Process(
            target=_run, args=(shared, plant, spec, initial, tick_s), name="softnav-pump-tick", daemon=True
        )

    def start(self, timeout: float = 5.0) -> None:
        """Fork the tick process (it ticks until ``stop``) and wait for its first tick, so
        that no reading is served before the sensors have made one."""
        self._process.start()
        deadline = time.monotonic() + timeout
        while self.shared.ticks < 1 and self._process.is_alive() and time.monotonic() < deadline:
            time.sleep(0.001)

    def stop(self, timeout: float = 2.0) -> None:
        """End the tick process (killed if it does not exit within ``timeout`` s)."""
        self.shared.stop()
        self._process.join(timeout)
        if self._process.is_alive():  # a stuck child: the OS ends it
            self._process.kill()
            self._process.join(timeout)

    @property
    def pid(self) -> int | None:
        """The tick process's id (None before ``start``)."""
        return self._process.pid

    @property
    def alive(self) -> bool:
        """Whether the tick process runs."""
        return self._process.is_alive()
