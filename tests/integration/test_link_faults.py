"""Real-time tests over real ptys: watchdog latency, device reset, fault injection.

Topology of the fault tests (two pty pairs, a relay thread between them):

    PumpClient --pty B--> FaultProxy --pty A--> DeviceServer(PumpDevice, TrackerDevice)
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.clients import (
    DeviceRefusedError,
    DeviceResetError,
    LinkError,
    PumpClient,
    TrackerClient,
)
from softnav.plant.direct import DirectLink, FakeClock
from softnav.plant.link import open_link
from softnav.plant.params import pump_params, tracker_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant
from softnav.plant.server import serve_pty
from softnav.plant.tracker import TrackerDevice

try:
    from .fault_proxy import FaultProxy, FaultRates
except ImportError:  # tests/ laid out without packages
    from fault_proxy import FaultProxy, FaultRates

log = logging.getLogger(__name__)

U_MAX = 100.0
WATCHDOG_S = 0.2
TICK_S = 0.002
# Real-time slack on top of "watchdog_s + one tick" over real ptys and threads. The exact
# bound is test_watchdog_vents_within_watchdog_plus_one_tick_on_the_fake_clock's; here the
# threads wait for a core: on 2 shared cores the vent came 0.1-6 ms past the watchdog at
# load 2-6, but the device loop's ticks stalled up to 21 ms (and 40 ms under the paper
# pipeline: frozen_heap in softnav/plant/server.py), so 100 ms is well beyond that noise
# and still catches a watchdog that never fires or waits for a stalled loop.
JITTER_S = 0.1


def _devices(seed: int = 0, clock=time.monotonic):
    plant = LinearPlant()
    defaults = Config.model_construct()  # the config's default plant section
    params = replace(pump_params(defaults), watchdog_s=WATCHDOG_S, seed=seed)
    pump = PumpDevice(3, U_MAX, plant, params, clock=clock)
    tracker = TrackerDevice(plant, pump.true_pressure, tracker_params(defaults), clock=clock)
    return pump, tracker


def _last_alarm_after(pump: PumpDevice, t: float):
    alarms = [e for e in pump.events() if e.kind == "alarm" and e.t >= t]
    assert alarms, "no alarm recorded"
    return alarms[0]


def test_watchdog_vents_within_watchdog_plus_one_tick_on_the_fake_clock():
    """The firmware's rule, exactly: the first watchdog check after ``watchdog_s`` of silence
    vents, so the alarm comes later than ``watchdog_s`` and at most one tick after it. On
    the fake clock (the same firmware and client, no thread) no scheduler can blur it."""
    fake = FakeClock(tick_s=TICK_S)
    pump, tracker = _devices(clock=fake)
    fake.devices = [pump, tracker]
    client = PumpClient(DirectLink([pump, tracker]))
    for phase_s in (0.0, 0.0007, 0.0013):  # the device's ticks this far behind the last heartbeat
        client.hello()
        client.arm()
        client.set_pressure([30.0, 10.0, 20.0])
        for _ in range(5):
            fake.sleep(0.05)
            client.heartbeat()
        t_last = fake()
        client.heartbeat()  # the last sign of life
        fake.sleep(phase_s)  # one short tick: the later ones fall phase_s off the heartbeat's grid
        fake.sleep(WATCHDOG_S - TICK_S)
        assert pump.armed  # not early
        fake.sleep(3 * TICK_S)
        assert not pump.armed and pump.fault == P.FaultCode.WATCHDOG
        alarm = _last_alarm_after(pump, t_last)
        assert "WATCHDOG" in alarm.detail
        assert WATCHDOG_S < alarm.t - t_last <= WATCHDOG_S + TICK_S + 1e-12
        assert np.all(pump.true_pressure() == 0)
        client.hello()
        client.reset_fault(P.FaultCode.WATCHDOG)


def test_watchdog_vents_within_watchdog_plus_one_tick():
    pump, _ = _devices()
    late, seen = [], []
    with serve_pty(pump, tick_s=TICK_S) as (path, server), open_link(path) as link:
        client = PumpClient(link)
        for _trial in range(3):
            client.hello()
            client.arm()
            client.set_pressure([30.0, 10.0, 20.0])
            for _ in range(5):
                time.sleep(0.05)
                client.heartbeat()
            t_write = time.monotonic()
            client.heartbeat()  # the last sign of life
            t_reply = time.monotonic()
            deadline = t_reply + WATCHDOG_S + 5.0  # ends at the vent; the deadline only on a failure
            while client.state().armed:  # GET_STATE does not feed the watchdog (nor keeps the session)
                assert time.monotonic() < deadline, "the watchdog did not vent"
                time.sleep(0.001)
            seen.append(time.monotonic() - t_reply)
            alarm = _last_alarm_after(pump, t_write)
            assert "WATCHDOG" in alarm.detail
            assert alarm.t - t_write > WATCHDOG_S  # never early
            late.append(alarm.t - t_reply)
            with pytest.raises(DeviceRefusedError) as info:  # the watchdog closed the quiet session
                client.heartbeat()
            assert info.value.code == P.ErrorCode.NO_SESSION
            client.hello()  # a new session; the fault stays latched until named
            state = client.state()
            assert state.fault == P.FaultCode.WATCHDOG and not state.armed
            assert np.all(state.setpoints_kpa == 0) and np.all(pump.true_pressure() == 0)
            client.reset_fault(P.FaultCode.WATCHDOG)
        tick_gap = server.stats.max_tick_gap_s
    log.info(
        "watchdog vent latency after last heartbeat reply: %s s (host saw %s s); max tick gap %.4f s",
        np.round(late, 4),
        np.round(seen, 4),
        tick_gap,
    )
    assert max(late) <= WATCHDOG_S + TICK_S + JITTER_S


def test_device_reboot_is_detected_over_the_link():
    pump, _ = _devices()
    with serve_pty(pump, tick_s=TICK_S) as (path, _server), open_link(path) as link:
        client = PumpClient(link)
        client.hello()
        client.arm()
        client.set_pressure([10.0, 10.0, 10.0])
        pump.reboot()
        with pytest.raises(DeviceResetError):
            client.heartbeat()
        assert not pump.armed


def test_refused_setpoint_over_the_link_bypassing_the_host_check():
    pump, _ = _devices()
    with serve_pty(pump, tick_s=TICK_S) as (path, _server), open_link(path) as link:
        client = PumpClient(link)
        client.hello()
        client.arm()
        with pytest.raises(DeviceRefusedError) as info:
            client._safe(P.SetPressure([U_MAX * 2, 0.0, 0.0]))  # what a buggy host might send
        assert info.value.code == P.ErrorCode.OUT_OF_RANGE
        assert pump.armed and np.all(pump.snapshot().setpoints_kpa == 0)


def test_pump_and_tracker_share_one_line():
    pump, tracker = _devices()
    with serve_pty([pump, tracker], tick_s=TICK_S) as (path, _server), open_link(path) as link:
        pumpc, trackc = PumpClient(link), TrackerClient(link)
        assert pumpc.hello().kind == P.DeviceKind.PUMP
        assert trackc.hello().kind == P.DeviceKind.TRACKER
        pumpc.arm()
        pumpc.set_pressure([60.0, 0.0, 0.0])
        for _ in range(40):  # pistons need ~0.24 s at 500 mm^3/s
            time.sleep(0.01)
            pumpc.heartbeat()
        pose = trackc.pose()
        true_pos, _ = LinearPlant().tip_pose(np.array([60.0, 0.0, 0.0]))
        assert np.linalg.norm(pose.position_mm - true_pos) < 3.0
        pumpc.vent()


# ----------------------------------------------------------------- fault injection

# Per-byte rates. A STATE reply is 53 bytes (protocol v2), so "noisy" damages ~1.6 % of them
# (retries recover), "harsh" ~15 % and "storm" ~80 % (four losses in a row become likely: LinkError).
FAULT_CASES = {
    "clean": FaultRates(),
    "noisy": FaultRates(flip=1e-4, drop=1e-4, duplicate=1e-4, delay=1e-3, max_delay_s=0.01),
    "harsh": FaultRates(flip=1e-3, drop=1e-3, duplicate=1e-3, delay=2e-3, max_delay_s=0.02),
    "storm": FaultRates(flip=1e-2, drop=1e-2, duplicate=1e-2, delay=5e-3, max_delay_s=0.02),
    "cut": FaultRates(flip=1e-4, drop=1e-4, cut_after_s=0.25),
}
N_LOOPS = 200


def run_exchanges(client: PumpClient, rng: np.random.Generator) -> tuple[str, int]:
    """The control-loop stand-in: set_pressure, heartbeat, state, N_LOOPS times."""
    done = 0
    try:
        client.hello()
        client.arm()
        for done in range(1, N_LOOPS + 1):  # noqa: B007  # read after the loop: the progress a failure reports
            client.set_pressure(rng.uniform(0.0, client.u_max_kpa, 3))
            client.heartbeat()
            client.state()
        client.vent()
        return "completed", done
    except LinkError:
        return "link_error", done
    except DeviceRefusedError as exc:  # e.g. the watchdog fired (and closed the session) during a long outage
        assert exc.code in (P.ErrorCode.FAULT_LATCHED, P.ErrorCode.NOT_ARMED, P.ErrorCode.NO_SESSION)
        return "refused", done


def _assert_never_outside_limits(pump: PumpDevice) -> None:
    history = pump.history()
    tol = 1e-9 * U_MAX
    for name in ("command_kpa", "setpoint_kpa", "pressure_kpa"):
        values = getattr(history, name)
        assert np.all(np.isfinite(values)), name
        assert values.min(initial=0.0) >= -tol and values.max(initial=0.0) <= U_MAX + tol, name


@pytest.mark.parametrize("case", list(FAULT_CASES))
def test_fault_injection_loop_is_safe(case):
    rates = FAULT_CASES[case]
    pump, tracker = _devices(seed=11)
    rng = np.random.default_rng(7)
    with (
        serve_pty([pump, tracker], tick_s=TICK_S) as (device_path, server),
        FaultProxy(device_path, rates, seed=3) as proxy,
        open_link(proxy.host_path) as link,
    ):
        # 45 ms per attempt: long enough for scheduler stalls of three Python threads (server,
        # proxy, client) on a loaded machine, short enough that all 4 attempts (180 ms) fit
        # in the 200 ms watchdog, so retried requests still arrive before it trips
        client = PumpClient(link, retries=3, timeout_s=0.045)
        t0 = time.monotonic()
        outcome, done = run_exchanges(client, rng)
        elapsed = time.monotonic() - t0
        if outcome != "completed":
            time.sleep(WATCHDOG_S + 0.05)  # the vent may not have got through: watchdog
        state = pump.snapshot()
        kinds = [e.kind for e in pump.events()]
    log.info(
        "fault case %s: %s after %d loops in %.2f s; client %s; up %s; down %s; device duplicates %d, alarms %d",
        case,
        outcome,
        done,
        elapsed,
        client.stats,
        proxy.up.stats,
        proxy.down.stats,
        kinds.count("duplicate"),
        kinds.count("alarm"),
    )
    if outcome != "completed":
        assert not state.armed and np.all(state.setpoints_kpa == 0)
        assert np.all(pump.true_pressure() == 0)
        last_command = pump.history().command_t.max(initial=-np.inf)
        if pump.history().armed.any():  # (a storm can stop the first HELLO: then nothing was armed)
            assert any(e.kind == "vent" and e.t >= last_command for e in pump.events())
    else:
        assert done == N_LOOPS and not state.armed
    if case == "clean":  # no retries needed, bar a rare scheduler stall on a shared machine
        assert outcome == "completed" and client.stats.timeouts <= 0.01 * client.stats.requests
    if case == "noisy":  # retries absorb sparse faults (4 losses in a row: p ~ 1e-6)
        assert outcome == "completed" and client.stats.timeouts > 0
    if case == "cut":
        assert outcome in ("link_error", "refused")
    _assert_never_outside_limits(pump)
    assert server.error is None
