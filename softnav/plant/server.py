"""Device side of the link: parse frames, dispatch by address, tick in real time.

A pump served on the monotonic clock ticks in a process of its own (:mod:`.tick_process`:
slew, pistons, sensors, trip, P-V check), which neither the communications thread nor a
garbage collection of this process can delay; its ``tick`` on the tick thread below then
reads that process's physics and enters what it latched into the sessions and the logs.

:class:`DeviceServer` runs three threads. The communications thread reads the line,
hands each valid frame to the logical device whose address it carries (pump
``0x01``, tracker ``0x02``; frames to other addresses get no reply) and writes the
replies. The tick thread advances every device's dynamics and safety checks (slew
limit, pistons, sensors, trip, P-V plausibility) on its own deadline, every ``tick_s``
of the monotonic clock, whatever arrives on the line: a flood of junk or of refused
frames keeps the communications thread busy, never the trip (the firmware's timer
interrupt; ``benchmarks/bench_tick.py`` measures the largest tick gap under floods).
The watchdog thread, on a third timer, closes sessions that went quiet (the pump
vents), so neither a communications thread stuck in a read or a write nor a stuck
tick can keep a pump pressurised (docs/protocol.md: an independent timer interrupt).

The threads share one interpreter: while a server runs, the interpreter's thread switch
interval is held at a quarter tick (``sys.setswitchinterval``; CPython's default, 5 ms,
lets a busy communications thread hold the tick thread off for 2.5 ticks), restored when
the last server stops.

Any exception out of a device's ``handle`` or ``tick`` is caught: the device goes
to its safe state (``fail``: the pump vents and latches INTERNAL) and the loop goes
on serving, so the host reads the fault instead of a silent line. An error of the
link itself stops the loop after venting every device.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import serial

from . import protocol as P
from .framing import Device
from .link import DEFAULT_BAUDRATE, Link, PtyPair, open_link

__all__ = ["DeviceServer", "ServerStats", "frozen_heap", "serve_port", "serve_pty"]

log = logging.getLogger(__name__)


@dataclass
class ServerStats:
    """Counters of the server loop."""

    frames: int = 0
    replies: int = 0
    unknown_address: int = 0
    ticks: int = 0
    max_tick_gap_s: float = 0.0
    #: ticks that came more than two tick periods after the one before
    late_ticks: int = 0
    device_errors: int = 0
    watchdog_checks: int = 0


def _as_devices(devices: Device | Iterable[Device]) -> dict[int, Device]:
    items = [devices] if isinstance(devices, Device) else list(devices)
    table: dict[int, Device] = {}
    for device in items:
        if device.address in table:
            raise ValueError(f"two devices share address 0x{device.address:02X}")
        table[device.address] = device
    if not table:
        raise ValueError("DeviceServer needs at least one device")
    return table


class DeviceServer:
    """Serve one or more logical devices on a byte link, in a background thread.

    Parameters
    ----------
    devices : Device or iterable of Device
        Each answers to its own ``address``.
    link : Link
        The device end of the line (pty master ``FdLink``, a serial port, ...).
        Its read timeout should be short (the loop sets it to ``tick_s / 2``).
    tick_s : float
        Period of the device ticks (dynamics, watchdog, trips), on the tick thread.
    idle_flush_s : float
        After this long without a byte, a held partial frame is declared
        truncated and rescanned (see ``FrameParser.flush``).
    clock : callable
        Monotonic seconds.
    tick_process : bool
        Tick each device that can (``start_tick_process``: the pump) in a process of its own
        while the server runs; False: every tick on the tick thread.
    """

    def __init__(
        self,
        devices: Device | Iterable[Device],
        link: Link,
        tick_s: float = 0.002,
        idle_flush_s: float = 0.02,
        clock=time.monotonic,
        tick_process: bool = True,
    ) -> None:
        if not tick_s > 0:
            raise ValueError(f"tick_s must be > 0, got {tick_s}")
        self.devices = _as_devices(devices)
        self.link = link
        self.tick_s = float(tick_s)
        self.idle_flush_s = float(idle_flush_s)
        self.stats = ServerStats()
        self.error: BaseException | None = None
        self._clock = clock
        bound = P.request_payload_bound(max(d.n_chambers for d in self.devices.values()))
        self.parser = P.FrameParser(max_payload=bound)
        self._stop = threading.Event()
        self._tick_process = bool(tick_process)
        self._errors = 0  # caught in this process's threads
        self._processes: list = []  # the devices ticking in a process of their own
        self._thread: threading.Thread | None = None
        self._ticker: threading.Thread | None = None
        self._watchdog: threading.Thread | None = None

    # ---- lifecycle
    def start(self) -> "DeviceServer":
        """Start the serving loop and the watchdog thread; returns self (RuntimeError if started twice)."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self.link.timeout = self.tick_s / 2
        if self._tick_process:  # forked before this server's threads start
            for device in self.devices.values():
                start = getattr(device, "start_tick_process", None)
                if start is not None and start(self.tick_s):
                    self._processes.append(device)
        _hold_switch_interval(self.tick_s / 4)
        self._thread = threading.Thread(target=self._run, name="softnav-device-server", daemon=True)
        self._ticker = threading.Thread(target=self._run_ticks, name="softnav-device-tick", daemon=True)
        self._watchdog = threading.Thread(target=self._run_watchdog, name="softnav-device-watchdog", daemon=True)
        self._watchdog.start()
        self._ticker.start()
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the loop; raise RuntimeError if the loop had died of an error."""
        self._stop.set()
        started = self._thread is not None
        for thread in (self._thread, self._ticker, self._watchdog):
            if thread is not None:
                thread.join(timeout)
        self._thread = self._ticker = self._watchdog = None
        self._process_counters()
        for device in self._processes:
            device.stop_tick_process()
        self._processes = []
        if started:
            _release_switch_interval()
        if self.error is not None:
            raise RuntimeError("device server loop failed") from self.error

    @property
    def running(self) -> bool:
        """Whether the serving loop's thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "DeviceServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- loop
    def _run(self) -> None:
        """The communications thread: read, parse, dispatch, reply."""
        try:
            last_byte = self._clock()
            while not self._stop.is_set():
                last_byte = self._receive(last_byte)
        except (OSError, serial.SerialException) as exc:
            self.error = exc
            log.exception("device server loop stopped: link error")
            self._fail_all(f"link error: {exc}")
        except Exception as exc:  # a bug of the loop itself: vent, then stop
            self.error = exc
            log.exception("device server loop stopped")
            self._fail_all(f"{type(exc).__name__} in the device loop: {exc}")

    def _run_watchdog(self) -> None:
        """The watchdog on its own timer: every tick, each device closes a quiet session."""
        _timer_priority()
        while not self._stop.wait(self.tick_s):
            for device in self.devices.values():
                try:
                    device.check_watchdog()
                except Exception as exc:  # the watchdog must never die: vent instead
                    log.exception("watchdog check failed")
                    self._fail(device, f"{type(exc).__name__} in the watchdog: {exc}")
            self.stats.watchdog_checks += 1

    def _fail(self, device: Device, detail: str) -> None:
        self._errors += 1
        self.stats.device_errors += 1
        try:
            device.fail(detail)
        except Exception:  # nothing more a simulator can do; firmware: hardware watchdog reset
            log.exception("device 0x%02X could not reach its safe state", device.address)

    def _fail_all(self, detail: str) -> None:
        for device in self.devices.values():
            self._fail(device, detail)

    def _receive(self, last_byte: float) -> float:
        data = self.link.read(max(1, self.link.in_waiting))
        now = self._clock()
        if data:
            self._dispatch(self.parser.feed(data))
            return now
        if self.parser.pending and now - last_byte > self.idle_flush_s:
            self._dispatch(self.parser.flush())
        return last_byte

    def _run_ticks(self) -> None:
        """The tick thread: every ``tick_s`` (a deadline, not a sleep after the work), tick each device.

        At the timer priority unless the devices tick in processes of their own: then this thread
        only keeps the books (latches, history) and runs at normal priority, so that none of its
        Python (a garbage collection included) runs at a real-time priority."""
        if not self._processes:
            _timer_priority()
        try:
            last = self._clock()
            deadline = last + self.tick_s
            while not self._stop.is_set():
                wait = deadline - self._clock()
                if wait > 0 and self._stop.wait(wait):
                    return
                now = self._clock()
                self._tick_all(now - last)
                last = now
                deadline = max(deadline + self.tick_s, now)  # a late tick does not bunch the next ones
        except Exception as exc:  # a bug of the tick loop itself: vent, then stop
            self.error = exc
            log.exception("device tick loop stopped")
            self._fail_all(f"{type(exc).__name__} in the tick loop: {exc}")

    def _tick_all(self, dt: float) -> None:
        for device in self.devices.values():
            try:
                device.tick(dt)
            except Exception as exc:  # e.g. the plant model raised: vent and latch, keep serving
                if self.stats.device_errors < 10:  # a tick failing every 2 ms: the first few in full
                    log.exception("device 0x%02X tick failed", device.address)
                self._fail(device, f"{type(exc).__name__} in tick: {exc}")
        self.stats.ticks += 1
        self.stats.max_tick_gap_s = max(self.stats.max_tick_gap_s, dt)
        self.stats.late_ticks += int(dt > 2.0 * self.tick_s)
        self._process_counters()

    def _process_counters(self) -> None:
        """With a tick process, the tick counters are its own (the safety acts there)."""
        for device in self._processes:
            shared = device.tick_process
            if shared is not None:
                self.stats.ticks, self.stats.max_tick_gap_s, self.stats.late_ticks, errors = shared.counters()
                self.stats.device_errors = self._errors + errors

    def _dispatch(self, frames: list[P.Frame]) -> None:
        for frame in frames:
            self.stats.frames += 1
            device = self.devices.get(frame.addr)
            if device is None:
                self.stats.unknown_address += 1
                log.debug("frame for unknown address 0x%02X ignored", frame.addr)
                continue
            try:
                reply = device.handle(frame)
            except Exception as exc:  # handle() catches its own; this is a last resort
                log.exception("device 0x%02X failed on a frame", device.address)
                self._fail(device, f"{type(exc).__name__} handling a frame: {exc}")
                continue
            if reply is not None:
                self.link.write(P.encode_frame(reply))
                self.stats.replies += 1


@contextlib.contextmanager
def serve_pty(devices: Device | Iterable[Device], tick_s: float = 0.002) -> Iterator[tuple[str, DeviceServer]]:
    """Serve ``devices`` on a fresh pty; yield ``(slave_path, server)``.

    A host connects with ``open_link(slave_path)``.
    """
    with PtyPair() as pty:
        server = DeviceServer(devices, pty.master_link(), tick_s=tick_s)
        with server:
            yield pty.slave_path, server


@contextlib.contextmanager
def serve_port(
    path: str, devices: Device | Iterable[Device], baudrate: int = DEFAULT_BAUDRATE, tick_s: float = 0.002
) -> Iterator[DeviceServer]:
    """Serve ``devices`` on a serial port or pyserial URL (e.g. one end of a null-modem pair)."""
    with (
        open_link(path, baudrate=baudrate, timeout=tick_s / 2) as link,
        DeviceServer(devices, link, tick_s=tick_s) as server,
    ):
        yield server


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep the interpreter's full garbage collections short for a real-time run: move every
    object alive (the tables, models and meshes loaded before the run) to the permanent
    generation (``gc.freeze``), so that the collections during the run scan only what the
    run allocates; unfrozen after it. No collection first: it would be one more pause of
    every thread of the process (in the test suite's large heap it stalled a pump session's
    heartbeat thread past the pump's watchdog), and the garbage frozen with the heap is
    collected after the run.

    Why, measured on the paper pipeline (``plant.model: rom``, ``controller.jacobian:
    online``, the track and the simulated robot in one process, 2 ms device tick): a full
    (generation 2) collection of the loaded heap held the interpreter for up to ~150 ms,
    and it was the device's largest tick gap (a 148.3 ms gap at the instant of a 147.7 ms
    collection). Every thread of the process waits for a collection: the device's tick,
    the watchdog thread and the control loop. ``benchmarks/bench_tick.py`` (6 runs each):
    the largest gap 10.9-41.6 ms with the freeze, 24.9-125.6 ms without.

    Re-entrant and thread-safe (a pump-sim thread and a track run in one process): the first
    entry freezes, the last exit unfreezes, whichever threads they are on. It restores the
    state it found: a heap already frozen by its caller (``gc.freeze`` outside softnav) is
    neither frozen again nor unfrozen."""
    _FREEZE.enter()
    try:
        yield
    finally:
        _FREEZE.exit()


class _HeapFreeze:
    """frozen_heap's process-wide state: the depth of the open entries, and whether the
    first of them froze the heap (it does not where the heap was frozen already)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.depth = 0
        self.froze = False

    def enter(self) -> None:
        with self.lock:
            if self.depth == 0:
                self.froze = gc.get_freeze_count() == 0
                if self.froze:
                    gc.freeze()
            self.depth += 1

    def exit(self) -> None:
        with self.lock:
            self.depth -= 1
            if self.depth == 0 and self.froze:
                gc.unfreeze()
                self.froze = False


_FREEZE = _HeapFreeze()


def _timer_priority() -> None:
    """Run the calling thread (the tick or the watchdog thread) at the lowest real-time priority
    (``SCHED_FIFO`` 1) where the OS allows it, as the firmware's timer interrupts preempt its
    main loop: on a loaded machine the scheduler then wakes the tick on time. Where it is
    not allowed (no privilege, another OS), the thread stays at normal priority."""
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        return
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(1))  # 0: the calling thread (Linux)
    except (OSError, AttributeError) as exc:
        log.debug("device timer thread at normal priority: %s", exc)


_SWITCH: list[float] = []  # the interpreter's switch interval before the first running server


def _hold_switch_interval(interval_s: float) -> None:
    """Lower the interpreter's thread switch interval to ``interval_s`` (never raise it)
    while a server runs: a thread waiting for the interpreter gets it within that long."""
    if not _SWITCH:
        _SWITCH.append(sys.getswitchinterval())
    else:
        _SWITCH.append(_SWITCH[-1])
    sys.setswitchinterval(min(sys.getswitchinterval(), interval_s))


def _release_switch_interval() -> None:
    """Undo one ``_hold_switch_interval``; the last running server restores the old interval."""
    if _SWITCH:
        previous = _SWITCH.pop()
        if not _SWITCH:
            sys.setswitchinterval(previous)
