"""The device acts on its own tick: trips under a flood of the line, a vent that needs no P-V model.

host (PumpClient) / flooder --one pty--> DeviceServer(PumpDevice): comms, tick, watchdog threads
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.clients import PumpClient
from softnav.plant.link import PtyPair, open_link
from softnav.plant.params import pump_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant
from softnav.plant.server import DeviceServer

U_MAX = 55.0
TICK_S = 0.002
JITTER_S = 0.005  # scheduling allowance on a shared machine (as in test_link_faults)


class FailingPlant(LinearPlant):
    """A linear P-V relation that raises once ``broken`` is set (a model that fails mid-run)."""

    def __init__(self) -> None:
        super().__init__()
        self.broken = multiprocessing.get_context("fork").Event()  # seen by the pump's tick process too

    def volume_from_pressure(self, p):
        if self.broken.is_set():
            raise FloatingPointError("P-V model diverged")
        return super().volume_from_pressure(p)

    def pressure_from_volume(self, v):
        if self.broken.is_set():
            raise FloatingPointError("P-V model diverged")
        return super().pressure_from_volume(v)


def _pump(plant, **kw) -> PumpDevice:
    params = replace(pump_params(Config.model_construct()), watchdog_s=0.5, sensor_noise_kpa=0.0, **kw)
    return PumpDevice(3, U_MAX, plant, params)


def test_the_vent_needs_no_pv_model():
    """The chambers at 40 kPa, then the P-V model raises in the tick: the pump latches INTERNAL
    and vents: true 0 kPa, disarmed, the sensors read 0; the host reads that state over the line."""
    plant = FailingPlant()
    pump = _pump(plant)
    with PtyPair() as pty, DeviceServer(pump, pty.master_link(), tick_s=TICK_S) as server:
        with open_link(pty.slave_path) as link:
            client = PumpClient(link)
            client.hello()
            client.arm()
            client.set_pressure([40.0, 40.0, 40.0])
            deadline = time.monotonic() + 2.0
            while pump.true_pressure()[0] < 40.0 - 1e-9 and time.monotonic() < deadline:
                client.heartbeat()
                time.sleep(0.02)
            assert pump.true_pressure() == pytest.approx([40.0] * 3)
            plant.broken.set()
            time.sleep(0.05)
            state = client.state()
        assert server.stats.device_errors > 0
    assert pump.fault == P.FaultCode.INTERNAL and not pump.armed
    assert np.all(pump.true_pressure() == 0.0)
    assert state.fault == P.FaultCode.INTERNAL and not state.armed
    assert np.all(state.measured_kpa == 0.0) and np.all(state.setpoints_kpa == 0.0)
    vent = [e for e in pump.events() if e.kind == "vent"]
    assert vent and "INTERNAL" in vent[-1].detail


def _refused_frames(n: int) -> bytes:
    rng = np.random.default_rng(3)
    return b"".join(
        P.encode_frame(P.Frame(P.PUMP_ADDRESS, i + 1, P.MsgId.HEARTBEAT, b"", int(s), rng.bytes(P.TAG_SIZE)))
        for i, s in enumerate(rng.integers(1, 0x10000, n))
    )


def _flood(path: str, data: bytes, stop: threading.Event) -> None:
    """Write ``data`` to the pty slave ``path`` again and again until ``stop``, draining replies."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        view, sent = memoryview(data), 0
        while not stop.is_set():
            try:
                sent += os.write(fd, view[sent % len(view) : sent % len(view) + 4096])
            except BlockingIOError:
                time.sleep(0.0002)
            with contextlib.suppress(BlockingIOError):
                os.read(fd, 65536)
    finally:
        os.close(fd)


def _consumed(server: DeviceServer) -> int:
    """Bytes dropped and frames parsed by the server's parser so far."""
    st = server.parser.stats
    return st.garbage_bytes + st.bad_length + st.bad_crc + server.stats.frames


@pytest.mark.parametrize("kind", ["junk", "refused"])
def test_the_trip_acts_within_ticks_under_a_flood(kind):
    """A flood of junk bytes or of refused frames keeps the communications thread busy; a sensor
    that fails high meanwhile latches OVERPRESSURE within two ticks (plus scheduling jitter), and
    the device ticks on (before the tick thread the ticks waited for the line: 15-30 ms gaps)."""
    pump = _pump(LinearPlant())
    data = np.random.default_rng(5).bytes(1 << 16) if kind == "junk" else _refused_frames(5000)
    stop = threading.Event()
    with PtyPair() as pty, DeviceServer(pump, pty.master_link(), tick_s=TICK_S) as server:
        flooder = threading.Thread(target=_flood, args=(pty.slave_path, data, stop), daemon=True)
        flooder.start()
        time.sleep(0.5)
        parsed = _consumed(server)
        ticks = server.stats.ticks
        t_fail = time.monotonic()
        pump.fail_sensor(0, 1.5 * pump.trip_kpa)
        deadline = t_fail + 1.0
        while pump.fault == P.FaultCode.NONE and time.monotonic() < deadline:
            time.sleep(0.0005)
        time.sleep(0.2)
        stop.set()
        flooder.join(2.0)
        assert _consumed(server) > parsed  # the flood was being read
        assert server.stats.ticks - ticks > 0.5 * 0.2 / TICK_S
    alarm = next(e for e in pump.events() if e.kind == "alarm")
    assert pump.fault == P.FaultCode.OVERPRESSURE and "OVERPRESSURE" in alarm.detail
    assert alarm.t - t_fail <= 2 * TICK_S + JITTER_S


def test_tare_over_the_line_zeroes_the_tick_process_sensors():
    """A served pump (its tick in its own process) with drawn sensor offsets: the host's TARE right
    after HELLO waits for the settle time (NOT_SETTLED meanwhile), then the readings that the tick
    process makes are 0 within the noise; armed, the chambers hold setpoint / gain true."""
    offset, gain = (0.6, -0.4, 0.2), (1.01, 0.99, 1.0)
    pump = _pump(LinearPlant(), sensor_offset_kpa=offset, sensor_gain=gain, sensor_tolerance_kpa=1.5)
    with PtyPair() as pty, DeviceServer(pump, pty.master_link(), tick_s=TICK_S):
        assert pump.tick_process is not None
        with open_link(pty.slave_path) as link:
            client = PumpClient(link)
            client.hello()
            before = np.mean([client.state().measured_kpa for _ in range(10)], axis=0)
            t0 = time.monotonic()
            client.tare()
            waited = time.monotonic() - t0
            after = np.mean([client.state().measured_kpa for _ in range(10)], axis=0)
            client.arm()
            client.set_pressure([30.0, 30.0, 30.0])
            deadline = time.monotonic() + 2.0
            while np.any(np.abs(pump.true_pressure() - 30.0 / np.asarray(gain)) > 1e-3):
                assert time.monotonic() < deadline, pump.true_pressure()
                client.heartbeat()
                time.sleep(0.02)
            client.close()
    np.testing.assert_allclose(before, offset, atol=1e-9)  # noise-free sensors: the drawn offsets
    np.testing.assert_allclose(pump.sensor_zero_kpa, offset, atol=5e-4)  # stored in 1 Pa
    assert np.all(np.abs(after) <= 5e-4)
    assert 0.0 < waited < 1.0 and "tare" in [e.kind for e in pump.events()]


def test_a_tick_process_that_dies_vents_and_latches_internal():
    """The tick process killed (SIGKILL) while the chambers hold 30 kPa: the pump latches INTERNAL
    and vents (true 0 kPa, disarmed), the host reads that over the line, and the pump goes on
    ticking in its tick thread."""
    pump = _pump(LinearPlant())
    with (
        PtyPair() as pty,
        DeviceServer(pump, pty.master_link(), tick_s=TICK_S) as server,
        open_link(pty.slave_path) as link,
    ):
        client = PumpClient(link)
        client.hello()
        client.arm()
        client.set_pressure([30.0, 30.0, 30.0])
        deadline = time.monotonic() + 2.0
        while pump.true_pressure()[0] < 30.0 - 1e-9:
            assert time.monotonic() < deadline
            client.heartbeat()
            time.sleep(0.02)
        os.kill(pump._ticker.pid, signal.SIGKILL)
        time.sleep(0.1)
        state = client.state()
        ticks = server.stats.ticks
        time.sleep(0.05)
        assert server.stats.ticks > ticks  # the tick thread ticks the pump now
    assert pump.fault == P.FaultCode.INTERNAL and not pump.armed
    assert np.all(pump.true_pressure() == 0.0)
    assert state.fault == P.FaultCode.INTERNAL and not state.armed and np.all(state.measured_kpa == 0.0)
