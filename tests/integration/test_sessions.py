"""Protocol v2 sessions over real ptys: a second host on a busy device, the watchdog on its
own thread, and an exception in the device loop.

    host 1 --+
             +-- one pty --> DeviceServer(PumpDevice, TrackerDevice)
    host 2 --+

Both hosts open the same pty slave, as two `softnav track --port` processes on one device
would: the kernel hands each byte to whichever reads first, so host 2's reads can steal
bytes of host 1's replies (host 1 then retries). What must hold: host 2 is refused and
never changes the pump (its frames carry no or a guessed session), and host 1's run
completes with its pressures inside what its own commands and the pump dynamics allow.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.clients import DeviceBusyError, DeviceRefusedError, LinkError, PumpClient, TrackerClient
from softnav.plant.link import PtyPair, open_link
from softnav.plant.params import pump_params, tracker_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant
from softnav.plant.server import DeviceServer, serve_pty
from softnav.plant.tracker import TrackerDevice

log = logging.getLogger(__name__)

U_MAX = 55.0
WATCHDOG_S = 0.2
TICK_S = 0.002
JITTER_S = 0.1  # real-time slack on a shared machine (as in test_link_faults, which says why)


def _devices(plant=None, watchdog_s: float = WATCHDOG_S, **pump_kw):
    plant = plant or LinearPlant()
    defaults = Config.model_construct()
    params = replace(pump_params(defaults), watchdog_s=watchdog_s, **pump_kw)
    pump = PumpDevice(3, U_MAX, plant, params)
    tracker = TrackerDevice(plant, pump.true_pressure, tracker_params(defaults))
    return pump, tracker


def _within_dynamics(t, p, command_t, command_kpa, window_s: float) -> float:
    """Largest excursion (kPa; negative: inside) of the pressures ``p`` (m, n) at times ``t``
    outside the band of the commands active during the preceding ``window_s`` (0 kPa before
    the first command).

    The bound follows from the pump's dynamics alone: the slew-limited target and the pistons
    move monotonically toward the active command, so once they settle (0 -> u_max in under
    ``window_s``) the pressure lies between the commands of the last ``window_s``.
    """
    worst = -np.inf
    for ti, pi in zip(t, p):
        active = command_kpa[(command_t <= ti) & (command_t >= ti - window_s)]
        before = command_kpa[command_t < ti - window_s]
        rows = [active] + ([before[-1:]] if len(before) else [np.zeros((1, p.shape[1]))])
        band = np.vstack(rows)
        excess = np.maximum(pi - band.max(axis=0), band.min(axis=0) - pi)
        worst = max(worst, float(excess.max()))
    return worst


# ------------------------------------------------------------ second host, in process


def _rogue(path: str, stop: threading.Event, report: dict) -> None:
    """Host 2: HELLOs (refused BUSY), then raw frames with no or guessed sessions."""
    rng = np.random.default_rng(5)
    busy = sent = lost = 0
    with open_link(path, exclusive=False) as link:  # a stray program that ignores the port lock
        pump, tracker = PumpClient(link, retries=0, timeout_s=0.03), TrackerClient(link, retries=0, timeout_s=0.03)
        while not stop.is_set():
            for client in (pump, tracker):
                try:
                    client.hello()
                except DeviceBusyError:
                    busy += 1
                except LinkError:  # host 1 read the refusal's bytes: the line is shared
                    lost += 1
            # (not VENT: honoured from anyone, it would end host 1's session; T7 in test_session_threats)
            for message in (P.SetPressure([U_MAX, 0.0, U_MAX]), P.Arm(), P.Heartbeat(), P.Bye()):
                session = int(rng.integers(0, 2**16)) if rng.random() < 0.7 else P.NO_SESSION
                frame = P.make_frame(P.PUMP_ADDRESS, int(rng.integers(0, 2**16)), message, session)
                link.write(P.encode_frame(frame))  # these it only writes
                sent += 1
            time.sleep(0.5)
    report.update(busy=busy, lost=lost, sent=sent, pump_session=pump.session)


def test_second_host_refused_and_never_disturbs_the_first():
    # the ci config's 0.5 s watchdog (configs/ci.yaml: a shared runner's scheduling hiccup is
    # no frozen host): with 0.2 s, host 1's retried requests on the line the rogue shares let
    # its session expire once in a CI run with the other test worker busy (NO_SESSION)
    pump, tracker = _devices(watchdog_s=0.5)
    steps, rate_hz = 150, 50.0
    commands = []
    with serve_pty([pump, tracker], tick_s=TICK_S) as (path, server), open_link(path) as link:
        with pytest.raises(DeviceBusyError, match=r"busy: port .* locked"):  # a second softnav host: refused at open
            open_link(path)
        host1 = PumpClient(link, retries=3, timeout_s=0.04, u_max_kpa=U_MAX)
        track1 = TrackerClient(link, retries=3, timeout_s=0.04)
        host1.hello()
        track1.hello()
        host1.arm()
        stop, report = threading.Event(), {}
        rogue = threading.Thread(target=_rogue, args=(path, stop, report), daemon=True)
        t0 = time.monotonic()
        for k in range(steps):
            if k == 10:
                rogue.start()
            s = k / rate_hz
            u = np.array([25.0 + 15.0 * np.sin(2 * np.pi * s / 1.5), 10.0 + 5.0 * np.cos(2 * np.pi * s), 20.0])
            assert np.isfinite(track1.pose().t_s)
            host1.state()
            host1.set_pressure(u)
            commands.append(u)
            time.sleep(max(0.0, t0 + (k + 1) / rate_hz - time.monotonic()))
        stop.set()
        while rogue.is_alive():  # host 1 stays alive (and its session open) until host 2 has gone
            host1.heartbeat()
            track1.heartbeat()
            rogue.join(0.05)
        host1.vent()
        host1.close()
        track1.close()
        history, events = pump.history(), pump.events()
    log.info("host 1: %s; host 2: %s; server %s", host1.stats, report, server.stats)
    assert report["busy"] >= 2 and report["sent"] >= 20 and report["pump_session"] == P.NO_SESSION
    assert server.error is None
    # the pump took exactly host 1's commands (to the wire's 1 Pa), in order
    np.testing.assert_array_equal(np.round(history.command_kpa * 1000), np.round(np.array(commands) * 1000))
    kinds = [e.kind for e in events]
    assert "alarm" not in kinds and kinds.count("arm") == 1 and kinds.count("hello") == 1
    assert kinds.count("refused") >= report["sent"]
    vents = [e for e in events if e.kind == "vent"]
    assert len(vents) == 1 and vents[0].detail == "host" and vents[0].t >= history.command_t[-1]
    # measured pressures inside the band host 1's commands and the pump dynamics allow
    # (slew 250 kPa/s and 500 mm^3/s on 2 mm^3/kPa: any step of <= 55 kPa settles in 0.22 s)
    armed = history.armed
    t, p_meas = history.t[armed], history.measured_kpa[armed]
    worst = _within_dynamics(t, p_meas, history.command_t, history.command_kpa, 0.3)
    log.info("largest excursion of a measured pressure outside host 1's command band: %.3f kPa", worst)
    assert worst <= 6 * 0.05, f"a pressure left host 1's commands by {worst:.3f} kPa (noise: 0.05 kPa)"


# --------------------------------------------------- watchdog on its own thread


class StallableLink:
    """The device end of a pty whose reads can be made to hang (a stuck UART driver)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.stall = threading.Event()
        self.release = threading.Event()

    @property
    def timeout(self):
        return self.inner.timeout

    @timeout.setter
    def timeout(self, value):
        self.inner.timeout = value

    @property
    def in_waiting(self):
        return self.inner.in_waiting

    def read(self, size=1):
        if self.stall.is_set():
            self.release.wait(5.0)  # the communications thread hangs here
        return self.inner.read(size)

    def write(self, data):
        return self.inner.write(data)

    def reset_input_buffer(self):
        self.inner.reset_input_buffer()

    def close(self):
        self.inner.close()


def test_watchdog_thread_vents_while_the_comms_thread_hangs():
    pump, _ = _devices(sensor_noise_kpa=0.0)
    with PtyPair() as pty:
        device_link = StallableLink(pty.master_link())
        with DeviceServer(pump, device_link, tick_s=TICK_S) as server, open_link(pty.slave_path) as link:
            client = PumpClient(link)
            client.hello()
            client.arm()
            client.set_pressure([30.0, 10.0, 20.0])
            for _ in range(8):
                time.sleep(0.05)
                client.heartbeat()
            assert pump.true_pressure()[0] == pytest.approx(30.0)
            t_last = time.monotonic()  # the last heartbeat's reply has come back
            device_link.stall.set()  # the communications thread hangs in its next read
            time.sleep(0.01)
            ticks = server.stats.ticks
            deadline = t_last + WATCHDOG_S + 5.0  # the wait ends at the alarm; the deadline only on a failure
            while not (alarms := [e for e in pump.events() if e.kind == "alarm"]) and time.monotonic() < deadline:
                time.sleep(0.005)
            assert alarms, "the watchdog thread did not vent"
            alarm = alarms[0]
            # the communications thread is stuck; the tick thread goes on (its own thread)
            assert server.stats.ticks - ticks > 10
            device_link.release.set()
    assert "WATCHDOG" in alarm.detail and pump.fault == P.FaultCode.WATCHDOG
    assert np.all(pump.true_pressure() == 0) and not pump.armed
    log.info("watchdog thread vented %.4f s after the last heartbeat (comms thread hung)", alarm.t - t_last)
    # vented by the watchdog thread within watchdog + one tick of the last heartbeat sent
    assert alarm.t - t_last <= WATCHDOG_S + TICK_S + JITTER_S
    assert server.stats.watchdog_checks > 0


# ---------------------------------------------------- exceptions in the device loop


class RaisingPlant(LinearPlant):
    """A plant model that raises above 20 kPa (a firmware bug stand-in)."""

    def volume_from_pressure(self, p):
        if np.max(p) > 20.0:
            raise RuntimeError("model blew up")
        return super().volume_from_pressure(p)


def test_exception_in_the_device_loop_vents_latches_and_keeps_serving():
    pump, tracker = _devices(plant=RaisingPlant(), sensor_noise_kpa=0.0)
    with serve_pty([pump, tracker], tick_s=TICK_S) as (path, server), open_link(path) as link:
        client = PumpClient(link)
        client.hello()
        client.arm()
        client.set_pressure([18.0, 0.0, 0.0])
        for _ in range(6):
            time.sleep(0.05)
            client.heartbeat()
        assert pump.true_pressure()[0] == pytest.approx(18.0)
        client.set_pressure([25.0, 0.0, 0.0])  # the ramp crosses 20 kPa: the tick raises
        time.sleep(0.1)
        with pytest.raises(DeviceRefusedError) as info:
            client.heartbeat()
        assert info.value.code == P.ErrorCode.FAULT_LATCHED
        state = client.state()  # still serving
        assert state.fault == P.FaultCode.INTERNAL and not state.armed
        assert server.running and server.error is None and server.stats.device_errors >= 1
        with pytest.raises(DeviceRefusedError):
            client.arm()  # ARM does not clear it
        client.reset_fault("INTERNAL")
        client.arm()
    assert np.all(pump.history().pressure_kpa[-1] <= 20.0 + 1e-9)
    alarm = next(e for e in pump.events() if e.kind == "alarm")
    assert "RuntimeError" in alarm.detail and "model blew up" in alarm.detail


# --------------------------------------------------- two `softnav track --port` processes


@pytest.fixture(scope="module")
def track_files(tmp_path_factory, ci_config):
    from softnav.io import schema
    from softnav.plant.synthetic import pcc_sweep_data
    from softnav.stages import LOOKUP
    from softnav.stages.base import RunContext

    d = tmp_path_factory.mktemp("sessions")
    u_max = ci_config.robot.u_max_kpa
    schema.write_sweep(d / "model.h5", pcc_sweep_data(u_max, 15))
    schema.write_sweep(d / "truth.h5", pcc_sweep_data(u_max, 21, bend_rad_per_kpa=2.2 / 60.0 / 1.1))
    LOOKUP.run(ci_config, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    return d


def _track_cfg(ci_config, steps: int):
    c = ci_config
    return c.model_copy(
        update={
            "track": c.track.model_copy(update={"rate_hz": 50.0, "max_steps": steps}),
            "trajectory": c.trajectory.model_copy(
                update={"kind": "figure_eight", "points_per_loop": 300, "loops": 2, "size_deg": 40.0, "size_mm": None}
            ),
        }
    )


def _softnav(*args) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "softnav", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


@pytest.mark.slow
def test_two_track_processes_on_one_device(track_files, ci_config, tmp_path):
    import yaml

    from softnav.io import schema
    from softnav.plant.fem_plant import FemPlant
    from softnav.plant.rig import make_devices

    steps = 500  # 10 s at 50 Hz: host 2 starts (a few s of imports) while host 1 runs
    cfg = _track_cfg(ci_config, steps)
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    pump, tracker = make_devices(cfg, FemPlant.from_file(track_files / "truth.h5"))
    lookup = track_files / "lookup.h5"
    with serve_pty([pump, tracker]) as (path, server):
        first = _softnav(
            "track", cfg_file, "--lookup", lookup, "--port", path, "-o", tmp_path / "one.h5", "--no-progress"
        )
        deadline = time.monotonic() + 60
        while not pump.armed:
            assert first.poll() is None and time.monotonic() < deadline, "host 1 did not arm the pump"
            time.sleep(0.02)
        t_second = time.monotonic()
        second = _softnav(
            "track", cfg_file, "--lookup", lookup, "--port", path, "-o", tmp_path / "two.h5", "--no-progress"
        )
        _out2, err2 = second.communicate(timeout=120)
        second_done = time.monotonic()
        still_running = first.poll() is None
        out1, err1 = first.communicate(timeout=180)
        history, events = pump.history(), pump.events()
    log.info("host 2 took %.1f s; host 1 stdout %s; stderr tail %s", second_done - t_second, out1, err1[-500:])
    # host 2: refused with one line and exit code 2, nothing written, no traceback
    assert still_running, "host 1 had finished before host 2 asked: the test proves nothing"
    assert second.returncode == 2, err2
    lines = [line for line in err2.splitlines() if line.strip()]
    assert len(lines) == 1 and "busy" in lines[0] and lines[0].startswith("error:"), err2
    assert "Traceback" not in err2 and not (tmp_path / "two.h5").exists()
    # host 1: completed with its usual statistics
    assert first.returncode == 0, err1
    assert "completed" in out1
    data = schema.read_track(tmp_path / "one.h5")
    assert data.attrs["status"] == "completed" and data.n_steps == steps
    # the device took exactly host 1's commands, and saw host 2's HELLO refused
    logged = np.asarray(data.steps["command_kpa"], dtype=float)
    np.testing.assert_array_equal(np.round(history.command_kpa * 1000), np.round(logged * 1000))
    # host 2 stopped at the port lock: it sent nothing and read nothing
    assert not [e for e in events if e.kind == "refused"]
    log.info("device duplicates (host 1 retries that reached it): %d", [e.kind for e in events].count("duplicate"))
    assert not [e for e in events if e.kind == "alarm"]
    assert [e.kind for e in events].count("hello") == 1
    # its measured pressures inside the band its commands and the pump dynamics allow
    # (slew 250 kPa/s; pistons 500 mm^3/s on the FEM chambers: settled well inside 0.5 s)
    armed = history.armed
    worst = _within_dynamics(history.t[armed], history.measured_kpa[armed], history.command_t, history.command_kpa, 0.5)
    log.info("largest excursion of a measured pressure outside host 1's command band: %.3f kPa", worst)
    assert worst <= 6 * 0.05, f"a pressure left host 1's commands by {worst:.3f} kPa (noise: 0.05 kPa)"
    assert server.error is None


def test_track_past_the_port_lock_meets_the_session(track_files, ci_config, tmp_path, monkeypatch):
    """A `softnav track` that gets past the port lock (told not to take it) is refused by the
    session: HELLO -> BUSY -> DeviceBusyError, one line, exit code 2; the holder's pump unchanged."""
    import yaml
    from typer.testing import CliRunner

    from softnav.cli import app
    from softnav.plant import link as link_module

    cfg = _track_cfg(ci_config, 20)
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    pump, tracker = _devices()
    original = link_module.open_link
    monkeypatch.setattr(link_module, "open_link", lambda url, **kw: original(url, **{**kw, "exclusive": False}))
    with serve_pty([pump, tracker], tick_s=TICK_S) as (path, _server), original(path) as link:
        holder = PumpClient(link, retries=3, timeout_s=0.04)
        holder.hello()
        holder.arm()
        holder.set_pressure([12.0, 3.0, 0.0])
        stop = threading.Event()

        def keep_alive():
            while not stop.is_set():
                # a LinkError: the other host read our reply off the shared line: resend
                with contextlib.suppress(LinkError):
                    holder.heartbeat()
                time.sleep(0.04)

        alive = threading.Thread(target=keep_alive, daemon=True)
        alive.start()
        res = CliRunner().invoke(
            app,
            [
                "track",
                str(cfg_file),
                "--lookup",
                str(track_files / "lookup.h5"),
                "--port",
                path,
                "-o",
                str(tmp_path / "three.h5"),
            ],
        )
        stop.set()
        alive.join(2)
        session, armed, setpoints = pump.session, pump.armed, pump.snapshot().setpoints_kpa.tolist()
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith("error:") and "busy" in lines[0] and "another host holds its session" in lines[0]
    assert not (tmp_path / "three.h5").exists()
    assert session == holder.session and armed and setpoints == [12.0, 3.0, 0.0]
    kinds = [e.kind for e in pump.events()]
    assert "alarm" not in kinds and kinds.count("hello") == 1 and kinds.count("arm") == 1


# --------------------------------------- a rogue that ignores the lock, against `softnav track`


class TapLink:
    """The device end of a pty that records every byte the device reads (a wiretap on the hosts'
    transmit line: more than a program on the line sees, which reads only the device's output)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.rx = bytearray()
        self.lock = threading.Lock()

    @property
    def timeout(self):
        return self.inner.timeout

    @timeout.setter
    def timeout(self, value):
        self.inner.timeout = value

    @property
    def in_waiting(self):
        return self.inner.in_waiting

    def read(self, size=1):
        data = self.inner.read(size)
        with self.lock:
            self.rx += data
        return data

    def write(self, data):
        return self.inner.write(data)

    def reset_input_buffer(self):
        self.inner.reset_input_buffer()

    def close(self):
        self.inner.close()


def _rogue_takeover(fd: int, tap: TapLink, pump, stop: threading.Event, report: dict) -> None:
    """Takeover HELLOs with every candidate session id (all 65536, shuffled; the ids and boot id
    seen on the line first), unsigned and with random tags, and replays of everything the owner
    sent (its HELLO included); counts the HELLO_REPLYs to its own nonces."""
    from softnav.plant.link import FdLink

    rng = np.random.default_rng()
    link = FdLink(fd, timeout=0.002, own=True)
    parser = P.FrameParser()
    nonces: set[int] = set()
    seen_sessions: set[int] = set()
    sent = replies = replayed = 0
    order = list(rng.permutation(2**16))
    while not stop.is_set():
        for frame in parser.feed(link.read(4096)):  # what the device sends: ids, boot ids
            seen_sessions.add(frame.session)
            if frame.msg_id == P.MsgId.HELLO_REPLY and frame.message().nonce in nonces:
                replies += 1
        with tap.lock:
            owner_frames = [f for f in P.FrameParser().feed(bytes(tap.rx)) if f.msg_id != P.MsgId.VENT]
        guesses = [*sorted(seen_sessions), 0, pump.boot_id & 0xFFFF, pump.boot_id >> 16, *order[:64]]
        del order[:64]
        burst = bytearray()
        for session in guesses:
            nonce = int(rng.integers(1, 2**32))
            nonces.add(nonce)
            hello = P.make_frame(P.PUMP_ADDRESS, int(rng.integers(0, 2**32)), P.Hello(nonce=nonce), int(session))
            if rng.random() < 0.5:
                hello = replace(hello, tag=rng.bytes(8))
            burst += P.encode_frame(hello)
            sent += 1
        for frame in owner_frames[-20:]:  # replays of the owner's latest frames, and of its HELLO
            burst += P.encode_frame(frame)
            replayed += 1
        for frame in owner_frames[:2]:
            burst += P.encode_frame(frame)
            replayed += 1
        link.write(bytes(burst))
        time.sleep(0.01)
        if not order:
            order = list(rng.permutation(2**16))
    link.close()
    report.update(sent=sent, replies=replies, replayed=replayed, sessions_seen=len(seen_sessions))


@pytest.mark.slow
def test_rogue_ignoring_the_lock_gets_no_session_and_the_pump_ends_vented(track_files, ci_config, tmp_path):
    """While `softnav track --port` runs, a program on the line that ignores the port lock sends
    takeover HELLOs with every session id (and the ids it reads off the line, 0, the boot id) and
    replays every frame the owner sent: it gets no session; the host stops with the pump vented;
    a fresh host afterwards finds the pump disarmed at <= 1 kPa (docs/protocol.md, threat model)."""
    import yaml

    from softnav.plant.fem_plant import FemPlant
    from softnav.plant.rig import make_devices

    steps = 300
    cfg = _track_cfg(ci_config, steps)
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    pump, tracker = make_devices(cfg, FemPlant.from_file(track_files / "truth.h5"))
    with PtyPair() as pty:
        tap = TapLink(pty.master_link())
        with DeviceServer([pump, tracker], tap, tick_s=TICK_S) as server:
            host = _softnav(
                "track", cfg_file, "--lookup", track_files / "lookup.h5", "--port", pty.slave_path,
                "-o", tmp_path / "run.h5", "--no-progress",
            )  # fmt: skip
            deadline = time.monotonic() + 60
            while not pump.armed:
                assert host.poll() is None and time.monotonic() < deadline, "the host did not arm the pump"
                time.sleep(0.02)
            owner = pump.session
            stop, report = threading.Event(), {}
            rogue = threading.Thread(target=_rogue_takeover, args=(os.dup(pty.slave), tap, pump, stop, report))
            rogue.start()
            while pump.session == owner and time.monotonic() < deadline + 120:
                time.sleep(0.002)
            stop.set()  # the owner's session has ended: the takeover attempts are over
            rogue.join(10)
            out, err = host.communicate(timeout=30)
            t_end = time.monotonic()
            # a fresh host afterwards (a replayed HELLO of the owner may have opened a session
            # nobody holds the key of, after the owner's BYE: it expires within the watchdog time)
            time.sleep(pump.session_timeout_s + 0.05)
            with open_link(pty.slave_path) as link:
                fresh = PumpClient(link, retries=3, timeout_s=0.04)
                fresh.hello()
                state = fresh.state()
                fresh.close()
            events = pump.events()
    log.info("rogue %s; host exit %d, %s %s; server %s", report, host.returncode, out.strip(), err[-300:], server.stats)
    assert report["sent"] > 2000 and report["replayed"] > 200  # ids tried, the owner's frames replayed
    # from the owner's HELLO to the end of its session no other session opened
    opened = [i for i, e in enumerate(events) if e.kind == "hello"]
    closed = next(i for i, e in enumerate(events) if e.kind == "session_closed" and f"session {owner}:" in e.detail)
    assert f"session={owner} " in events[opened[0]].detail and not [i for i in opened if opened[0] < i < closed]
    log.info("the owner's session ended: %s", events[closed].detail)
    # nothing but the owner armed the pump (afterwards, the free device may take any HELLO)
    assert [e.kind for e in events].count("arm") == 1
    assert any(e.kind == "refused" and "BUSY" in e.detail for e in events)
    assert any(e.kind == "refused" and "a replay" in e.detail for e in events)
    # the host stopped with the pump vented (completed, or aborted with a truthful report)
    assert host.returncode in (0, 1), err
    assert "completed" in out if host.returncode == 0 else ("pump vented" in err or "not confirmed" in err)
    vents = [e for e in events if e.kind == "vent" and e.t <= t_end]
    assert vents and not [e for e in events if e.kind == "alarm" and "INTERNAL" in e.detail]
    assert not state.armed and np.all(state.measured_kpa <= 1.0), state
