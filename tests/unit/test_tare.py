"""TARE: the pump's pressure sensors zeroed at atmosphere (docs/protocol.md, section 6).

A pump on a linear P-V plant with stated sensor offsets and gains, on a fake clock: the
readings before and after the tare against those offsets, the settle criterion, and the
refusals (armed, too soon after a vent, a zero beyond the stated tolerance)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.params import pump_params
from softnav.plant.pump import TARE_WINDOW_S, PumpDevice
from softnav.plant.robot import LinearPlant

U_MAX = 55.0
TICK_S = 0.002
NOISE_KPA = 0.05
OFFSET = (0.6, -0.4, 0.2)
GAIN = (1.01, 0.99, 1.0)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _pump(offset=OFFSET, gain=GAIN, tolerance=1.5, noise=NOISE_KPA):
    params = replace(
        pump_params(Config.model_construct()),
        sensor_noise_kpa=noise,
        sensor_offset_kpa=offset,
        sensor_gain=gain,
        sensor_tolerance_kpa=tolerance,
        watchdog_s=1.0,
        seed=11,
    )
    clock = Clock()
    pump = PumpDevice(3, U_MAX, LinearPlant(), params, clock=clock)
    host = P.HostSession(P.PUMP_ADDRESS)
    host.open(pump.handle(host.hello()).message())
    return pump, clock, host


def _run(pump, clock, host, seconds: float) -> np.ndarray:
    """Tick for ``seconds`` (heartbeats on the way); the readings (m, n) meanwhile."""
    readings = []
    for k in range(round(seconds / TICK_S)):
        clock.t += TICK_S
        pump.tick(TICK_S)
        readings.append(pump.snapshot().measured_kpa)
        if k % 25 == 0:
            pump.handle(host.request(P.Heartbeat()))
    return np.array(readings)


def _send(pump, host, message):
    return pump.handle(host.request(message)).message()


def test_tare_takes_the_offsets_out_of_the_readings():
    """Vented, the sensors read their offsets (plus noise); after TARE they read 0 within the
    residual: the mean noise of the 0.1 s window (50 readings: sd 0.05 / sqrt(50) kPa) and
    the 1 Pa the zero is stored in. Armed afterwards, the pump holds (setpoint) / gain true,
    the offset gone."""
    pump, clock, host = _pump()
    before = _run(pump, clock, host, 0.4).mean(axis=0)
    np.testing.assert_allclose(before, OFFSET, atol=5 * NOISE_KPA / np.sqrt(200))
    assert isinstance(_send(pump, host, P.Tare()), P.Ack)
    residual_sd = NOISE_KPA / np.sqrt(TARE_WINDOW_S / TICK_S)
    zero_error = np.asarray(OFFSET) - pump.sensor_zero_kpa  # what the sensors still read at 0 kPa true
    assert np.all(np.abs(zero_error) <= 4 * residual_sd + 0.0005)
    after = _run(pump, clock, host, 0.4).mean(axis=0)
    assert np.all(np.abs(after) <= 4 * np.hypot(residual_sd, NOISE_KPA / np.sqrt(200)) + 0.0005)
    assert isinstance(_send(pump, host, P.Arm()), P.Ack)
    assert isinstance(_send(pump, host, P.SetPressure([30.0, 30.0, 30.0])), P.Ack)
    _run(pump, clock, host, 0.5)
    np.testing.assert_allclose(pump.true_pressure(), 30.0 / np.asarray(GAIN), atol=4 * residual_sd / 0.99 + 1e-3)


def test_tare_waits_for_the_settle_time_after_a_vent():
    """Refused NOT_SETTLED while armed and for TARE_SETTLE_S (0.25 s) after the vent; then taken."""
    pump, clock, host = _pump()
    assert isinstance(_send(pump, host, P.Arm()), P.Ack)
    assert isinstance(_send(pump, host, P.SetPressure([20.0, 20.0, 20.0])), P.Ack)
    _run(pump, clock, host, 0.3)
    assert _send(pump, host, P.Tare()).code == P.ErrorCode.NOT_SETTLED
    assert isinstance(_send(pump, host, P.Vent()), P.Ack)
    _run(pump, clock, host, 0.24)
    assert _send(pump, host, P.Tare()).code == P.ErrorCode.NOT_SETTLED
    assert np.all(pump.sensor_zero_kpa == 0.0)
    _run(pump, clock, host, 0.02)
    assert isinstance(_send(pump, host, P.Tare()), P.Ack)
    assert [e.kind for e in pump.events()].count("tare") == 1


def test_tare_refuses_a_zero_beyond_the_stated_tolerance():
    """A sensor stuck at 3 kPa at atmosphere (tolerance 1.5): OUT_OF_RANGE, nothing zeroed."""
    pump, clock, host = _pump(noise=0.0)
    pump.fail_sensor(0, 3.0)
    _run(pump, clock, host, 0.4)
    assert _send(pump, host, P.Tare()).code == P.ErrorCode.OUT_OF_RANGE
    assert np.all(pump.sensor_zero_kpa == 0.0)


def test_tare_refuses_a_zero_that_leaves_the_span_error_beyond_the_tolerance():
    """Gain 0.97, offset +1.0 kPa: within 1.5 kPa over [0, 55] kPa as shipped (1.0 at 0, -0.65 at
    55), but with the offset zeroed the span error alone is -1.65 kPa at 55 kPa: the ceiling
    (53.5 kPa read) would be 55.15 kPa true. Refused OUT_OF_RANGE."""
    pump, clock, host = _pump(offset=(1.0, 0.0, 0.0), gain=(0.97, 1.0, 1.0), noise=0.0)
    assert (U_MAX - 1.5) / 0.97 > U_MAX  # the independent arithmetic of the docstring
    _run(pump, clock, host, 0.4)
    assert _send(pump, host, P.Tare()).code == P.ErrorCode.OUT_OF_RANGE


def test_tare_with_a_fault_latched_is_refused_and_a_reboot_forgets_it():
    pump, clock, host = _pump(noise=0.0)
    _run(pump, clock, host, 0.4)
    assert isinstance(_send(pump, host, P.Tare()), P.Ack)
    np.testing.assert_allclose(pump.sensor_zero_kpa, OFFSET, atol=1e-3)
    pump.fail_sensor(1, float("nan"))
    _run(pump, clock, host, 0.01)
    assert pump.fault == P.FaultCode.SENSOR
    assert _send(pump, host, P.Tare()).code == P.ErrorCode.FAULT_LATCHED
    pump.reboot()
    assert np.all(pump.sensor_zero_kpa == 0.0)


@pytest.mark.parametrize("n", [1, 4])
def test_tare_with_a_payload_is_bad_payload(n):
    pump, clock, host = _pump(noise=0.0)
    _run(pump, clock, host, 0.4)
    frame = P.sign(replace(host.request(P.Tare()), payload=bytes(n)), host.key)
    assert pump.handle(frame).message().code == P.ErrorCode.BAD_PAYLOAD
    assert np.all(pump.sensor_zero_kpa == 0.0)
