"""Tracker sources through the real libraries: pyigtl's server and client over loopback,
scikit-surgerynditracker's NDITracker (its dummy type, and a fake of the ndicapy serial
layer beneath it); the 4x4 <-> pose rule of a 5-DOF sensor; the clock map."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from softnav.control.monitor import PoseChecks, PoseFault
from softnav.errors import InputError
from softnav.plant import trackers
from softnav.plant.clients import LinkError
from softnav.plant.igtl import close_server, matrix_pose, open_server, pose_matrix
from softnav.plant.trackers import ClockMap, IgtlTracker, NdiTracker, open_tracker, parse_tracker_url

ROOT = Path(__file__).resolve().parents[2]
pyigtl = pytest.importorskip("pyigtl")
nditracker = pytest.importorskip("sksurgerynditracker.nditracker")


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


# ------------------------------------------------------------------ 4x4 <-> pose


@pytest.mark.parametrize("roll", [0.0, 70.0, -135.0])
def test_the_axis_is_the_z_column_whatever_the_undefined_roll(roll):
    """A 5-DOF sensor's rotation carries an arbitrary roll about the coil axis: tilting
    e_z by 30 deg about x gives the axis (0, -sin 30, cos 30) for every roll."""
    T = np.eye(4)
    T[:3, :3] = rot("x", 30.0) @ rot("z", roll)
    T[:3, 3] = [1.0, -2.0, 3.0]
    p, a = matrix_pose(T)
    np.testing.assert_allclose(a, [0.0, -0.5, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(p, [1.0, -2.0, 3.0])


@pytest.mark.parametrize("axis", [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0.3, -0.4, 0.866]])
def test_pose_matrix_is_a_rotation_whose_z_column_is_the_axis(axis):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    T = pose_matrix([4.0, 5.0, 6.0], a)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(matrix_pose(T)[1], a, atol=1e-12)


def test_a_non_finite_or_degenerate_matrix_is_no_pose():
    T = np.eye(4)
    T[0, 0] = np.nan
    assert np.all(np.isnan(matrix_pose(T)[0]))
    T = np.eye(4)
    T[:3, 2] = 0.0
    assert np.all(np.isnan(matrix_pose(T)[1]))


# ------------------------------------------------------------------ the clock map


def test_stream_clock_map_recovers_the_offset_above_the_least_delay():
    """Tracker clock = host clock + 1000 s; delays 2 ms + exponential (mean 5 ms): the offset
    is -1000 s + the least delay, each latency its delay less the least one."""
    rng = np.random.default_rng(1)
    cm = ClockMap(window=64)
    t_true = np.arange(300) * 0.01
    delays = 0.002 + rng.exponential(0.005, 300)
    for t, d in zip(t_true, delays):
        timing = cm.observe(t + 1000.0, t + d)
    floor = delays[-64:].min()
    assert cm.offset_s == pytest.approx(-1000.0 + floor, abs=1e-9)
    assert timing.latency_s == pytest.approx(delays[-1] - floor, abs=1e-9)
    assert min(cm.latencies_s) >= -1e-12  # never before it was taken


def test_request_reply_clock_map_is_cristians_estimate():
    """Round trips of 1-10 ms, the tracker stamping at the request's midpoint: the offset is
    exact to its shortest round trip's asymmetry (here none), latency half a round trip."""
    rng = np.random.default_rng(2)
    cm = ClockMap()
    for k in range(100):
        t_sent, rtt = k * 0.02, rng.uniform(0.001, 0.010)
        timing = cm.observe(t_sent + rtt / 2 - 5.0, t_sent + rtt, t_sent)  # tracker 5 s behind
    assert cm.offset_s == pytest.approx(5.0, abs=1e-9)
    assert timing.latency_s == pytest.approx(rtt / 2, abs=1e-9)


def test_a_repeated_timestamp_adds_no_sample():
    cm = ClockMap()
    cm.observe(1.0, 1.5)
    cm.observe(1.0, 1.9)  # the same reading, read again later
    assert cm.offset_s == pytest.approx(0.5) and len(cm.latencies_s) == 1


# ------------------------------------------------------------------ igtl over loopback


@pytest.fixture
def plus():
    server = open_server(0)
    yield server
    close_server(server)


def _send(server, T, t, name="TipToTracker", status=None):
    msg = pyigtl.TransformMessage(T, timestamp=t, device_name=name)
    if status is not None:
        msg.header_version = 2
        msg.metadata = {"TransformStatus": status}
    server.send_message(msg, wait=True)


def _wait(cond, timeout=2.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline
        time.sleep(0.002)


@pytest.mark.slow  # the receiver process's start: ~1 s idle, several on a loaded machine
def test_igtl_source_reads_plus_transforms_and_refuses_invalid_ones(plus):
    port = plus.server_address[1]
    src = IgtlTracker("127.0.0.1", port)
    T = np.eye(4)
    T[:3, :3] = rot("x", 30.0) @ rot("z", 50.0)
    T[:3, 3] = [10.0, 20.0, 30.0]
    stamps: list[float] = []  # PLUS's clock: seconds since 1970 when sent

    def send_now(matrix, status=None):
        stamps.append(time.time())
        _send(plus, matrix, stamps[-1], status=status)

    feeder = threading.Thread(target=lambda: _wait(lambda: plus.is_connected(), 30) or send_now(T))
    feeder.start()
    src.hello()
    feeder.join()
    epoch = stamps[0]
    p0 = src.pose()
    np.testing.assert_allclose(p0.position_mm, [10, 20, 30], atol=1e-5)
    np.testing.assert_allclose(p0.axis, [0.0, -0.5, math.sqrt(3) / 2], atol=1e-6)
    assert p0.t_s == pytest.approx(epoch, abs=1e-6)  # the tracker's own clock
    assert src.pose().t_s == p0.t_s  # nothing new: the same reading (the monitor's "repeated")
    # PLUS marks an invalid tool with TransformStatus; a NaN matrix is no pose either
    send_now(T, status="INVALID")
    _wait(lambda: src.pose() is not None and src.refused["TransformStatus not OK"] == 1)
    bad = T.copy()
    bad[0, 3] = np.nan
    send_now(bad)
    _wait(lambda: src.pose() is not None and src.refused["non-finite transform"] == 1)
    assert src.pose().t_s == p0.t_s  # refused: the last accepted reading stands
    moved = T.copy()
    moved[:3, 3] += 1.0
    send_now(moved)
    _wait(lambda: src.pose().t_s == pytest.approx(stamps[-1], abs=1e-6))
    stats = src.stats()
    assert stats["tracker_readings"] == 2 and stats["tracker_refused"] == 2
    # the clock map: the tracker's epoch clock on the host's monotonic one, offset by the
    # least loopback delay (the receiver stamps arrivals on this host's monotonic clock)
    assert src.clock_map.offset_s == pytest.approx(time.monotonic() - time.time(), abs=0.1)
    assert 0.0 <= src.age_s(time.monotonic()) < 2.0
    src.close()


@pytest.mark.slow
def test_igtl_source_without_a_server_is_a_link_error(monkeypatch):
    monkeypatch.setattr(trackers, "CONNECT_TIMEOUT_S", 0.2)
    with _free() as port:  # a port no one listens on
        pass
    src = IgtlTracker("127.0.0.1", port)
    with pytest.raises(LinkError, match="no valid reading within"):
        src.hello()
    src.close()


class _free:
    def __enter__(self):
        import socket

        self.s = socket.socket()
        self.s.bind(("127.0.0.1", 0))
        return self.s.getsockname()[1]

    def __exit__(self, *exc):
        self.s.close()


# ------------------------------------------------------------------ ndi through scikit-surgerynditracker


def test_ndi_dummy_tracker_reports_a_missing_tool_as_refused(tmp_path, monkeypatch):
    """The library's dummy tracker type: one tool (a ROM file), every frame NaN (missing)."""
    monkeypatch.setattr(trackers, "CONNECT_TIMEOUT_S", 0.1)
    rom = tmp_path / "tool.rom"
    rom.write_bytes(b"\0")
    src = NdiTracker({"tracker type": "dummy", "romfiles": [str(rom)]}, tool=0)
    with pytest.raises(LinkError, match="missing tool"):
        src.hello()
    assert src.refused["missing tool"] >= 1 and src.readings == 0
    assert np.all(np.isnan(src.pose().position_mm))  # before any accepted reading: NaN (bad_pose)


def test_ndi_dummy_without_the_configured_tool_is_an_input_error():
    src = NdiTracker({"tracker type": "dummy"}, tool=0)
    with pytest.raises(InputError, match=r"tracker.ndi_tool = 0: the dummy tracker reports 0 tool"):
        src.hello()


class FakeAurora:
    """ndicapy's calls as NDITracker makes them, answering as an Aurora with one wired 5-DOF
    sensor on port handle 0x0A would; ``frames`` are (frame number, transform | "MISSING"),
    the transform NDI's (qw, qx, qy, qz, x, y, z, error)."""

    HANDLE = 0x0A

    def __init__(self, frames):
        self.frames = list(frames)
        self.commands: list[str] = []
        self._phsr_calls = 0
        self._frame = None

    def install(self, monkeypatch):
        nd = nditracker.ndicapy
        for name in ("ndiProbe", "ndiOpen", "ndiClose", "ndiCommand", "ndiGetError", "ndiVER"):
            monkeypatch.setattr(nd, name, getattr(self, name))
        monkeypatch.setattr(nd, "ndiGetPHSRNumberOfHandles", self.handles)
        monkeypatch.setattr(nd, "ndiGetPHSRHandle", lambda dev, i: self.HANDLE)
        monkeypatch.setattr(nd, "ndiGetBXFrame", lambda dev, h: self._frame[0])
        monkeypatch.setattr(nd, "ndiGetBXTransform", lambda dev, h: self._frame[1])

    def ndiProbe(self, name):
        return nditracker.ndicapy.NDI_OKAY

    def ndiOpen(self, name):
        return self  # the device handle

    def ndiClose(self, dev):
        self.commands.append("close")

    def ndiCommand(self, dev, command):
        self.commands.append(command)
        if command.startswith("BX"):
            self._frame = self.frames.pop(0)

    def ndiGetError(self, dev):
        return nditracker.ndicapy.NDI_OKAY

    def ndiVER(self, dev, n):
        return "Freeze Tag: AURORA Rev 011\n"

    def handles(self, dev):
        # PHSR:02 (ports to initialise) lists the sensor once; PHSR:03 (to enable) lists it
        self._phsr_calls += 1
        return 0 if self._phsr_calls == 2 else 1


def _q(deg_x: float, deg_z: float) -> tuple:
    """(qw, qx, qy, qz) of R_x(deg_x) R_z(deg_z) (a tilt and an arbitrary roll)."""
    a, b = math.radians(deg_x) / 2, math.radians(deg_z) / 2
    qx = np.array([math.cos(a), math.sin(a), 0, 0])
    qz = np.array([math.cos(b), 0, 0, math.sin(b)])
    w1, v1, w2, v2 = qx[0], qx[1:], qz[0], qz[1:]
    return (w1 * w2 - v1 @ v2, *(w1 * v2 + w2 * v1 + np.cross(v1, v2)))


def test_ndi_source_through_nditracker_refuses_missing_and_poor_frames(monkeypatch):
    good1 = (*_q(30.0, 40.0), 1.0, 2.0, 3.0, 0.2)
    poor = (*_q(30.0, 40.0), 5.0, 2.0, 3.0, 2.5)  # error 2.5 mm > ndi_max_error_mm 1.0
    good2 = (*_q(30.0, -80.0), 1.5, 2.0, 3.0, 0.3)
    fake = FakeAurora([(100, good1), (101, "MISSING"), (102, poor), (104, good2)])
    fake.install(monkeypatch)
    src = NdiTracker({"tracker type": "aurora", "serial port": "/dev/ttyFAKE"}, tool=0, max_error_mm=1.0)
    src.hello()  # reads the first frame
    assert "TSTART:" in fake.commands and any(c.startswith("PENA:0a") for c in fake.commands)
    first = src._last
    np.testing.assert_allclose(first.position_mm, [1, 2, 3])
    np.testing.assert_allclose(first.axis, [0.0, -0.5, math.sqrt(3) / 2], atol=1e-12)
    assert first.t_s == pytest.approx(100 / 40.0)  # the Aurora's 40 Hz frame counter
    checks = PoseChecks(0.02, 3, 400.0, 600.0, 5.0, 3.0)
    assert checks.check(first, 0.0)
    missing, poor_ = src.pose(), src.pose()
    assert missing is first and poor_ is first  # refused: the last accepted reading again
    assert src.refused == {"missing tool": 1, "quality": 1}
    assert not checks.check(missing, 0.02) and not checks.check(poor_, 0.04)  # repeated: hold
    second = src.pose()
    assert second.t_s == pytest.approx(104 / 40.0) and second.position_mm[0] == pytest.approx(1.5)
    np.testing.assert_allclose(second.axis, [0.0, -0.5, math.sqrt(3) / 2], atol=1e-12)  # roll ignored
    assert checks.check(second, 0.06)
    src.close()
    assert "close" in fake.commands


def test_ndi_frames_refused_for_longer_than_the_stale_limit_stop_the_run(monkeypatch):
    good = (*_q(0.0, 0.0), 0.0, 0.0, 50.0, 0.1)
    fake = FakeAurora([(1, good)] + [(k, "MISSING") for k in range(2, 10)])
    fake.install(monkeypatch)
    src = NdiTracker({"tracker type": "aurora", "serial port": "/dev/ttyFAKE"})
    src.hello()
    checks = PoseChecks(0.02, 3, 400.0, 600.0, 5.0, 3.0)
    assert checks.check(src._last, 0.0)
    with pytest.raises(PoseFault) as err:
        for k in range(1, 8):
            checks.check(src.pose(), 0.02 * k)
    assert err.value.status == "stale_pose"


# ------------------------------------------------------------------ addresses


def test_tracker_addresses(ci_config):
    assert parse_tracker_url("igtl://127.0.0.1:18944") == ("igtl", "127.0.0.1", 18944)
    assert parse_tracker_url("ndi:///dev/ttyUSB0") == ("ndi", "/dev/ttyUSB0", None)
    assert parse_tracker_url("ndi://COM3") == ("ndi", "COM3", None)
    for bad in ("igtl://host", "tcp://x:1", "igtl://:5"):
        with pytest.raises(InputError, match="--tracker"):
            parse_tracker_url(bad)
    src = open_tracker(ci_config, "igtl://127.0.0.1:5000")
    assert isinstance(src, IgtlTracker) and src.device_name == "TipToTracker" and src.port == 5000
    ndi_cfg = ci_config.model_copy(update={"tracker": ci_config.tracker.model_copy(update={"source": "ndi"})})
    with pytest.raises(InputError, match=r"tracker\.source = ndi: give its address"):
        open_tracker(ndi_cfg, None)
    with pytest.raises(InputError, match=r"the config's tracker\.source is ndi"):
        open_tracker(ndi_cfg, "igtl://127.0.0.1:5000")
    assert open_tracker(ndi_cfg, "ndi:///dev/ttyUSB0").settings == {
        "tracker type": "aurora",
        "serial port": "/dev/ttyUSB0",
    }


def test_bad_lab_flags_are_one_line_and_exit_2():
    from typer.testing import CliRunner

    from softnav.cli import app

    ci = str(ROOT / "configs" / "ci.yaml")
    for args, msg in (
        (["track", ci, "--lookup", ci, "-o", "t.h5", "--tracker", "tcp://x:1"], "--tracker 'tcp://x:1': expected"),
        (["track", ci, "--lookup", ci, "-o", "t.h5", "--publish-igtl", "0"], "--publish-igtl 0: expected a TCP port"),
        (["pump-sim", ci, "--igtl-port", "70000"], "--igtl-port 70000: expected a TCP port"),
    ):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2 and res.output.strip().splitlines() == [f"error: {res.output.strip()[7:]}"]
        assert msg in res.output, res.output


def test_a_reading_older_than_the_clock_tolerance_is_stale():
    """A reading whose age on the host clock exceeds track.clock_tolerance_s (a buffered or
    replayed stream) stops the run however new its timestamp."""
    checks = PoseChecks(0.02, 3, 400.0, 600.0, 5.0, 3.0, clock_tolerance_s=0.25)
    from softnav.plant import protocol as P

    pose = P.Pose(np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0)
    assert checks.check(pose, 0.0, age_s=0.1)
    with pytest.raises(PoseFault, match="ms old on the host clock") as err:
        checks.check(P.Pose(np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.02), 0.02, age_s=0.3)
    assert err.value.status == "stale_pose"


@pytest.mark.slow
def test_igtl_source_refuses_a_message_of_another_type_under_the_name(plus):
    src = IgtlTracker("127.0.0.1", plus.server_address[1])
    feeder = threading.Thread(
        target=lambda: _wait(plus.is_connected, 5) or _send(plus, np.eye(4), time.time()), daemon=True
    )
    feeder.start()
    src.hello()
    feeder.join()
    plus.send_message(pyigtl.StringMessage("not a pose", device_name="TipToTracker"), wait=True)
    _wait(lambda: src.pose() is not None and src.refused["not a TRANSFORM"] == 1)
    src.close()


def test_ndi_tracker_not_found_is_a_link_error(monkeypatch):
    fake = FakeAurora([])
    fake.install(monkeypatch)
    monkeypatch.setattr(nditracker.ndicapy, "ndiOpen", lambda name: None)  # no device answers
    with pytest.raises(LinkError, match="NDI aurora tracker: Could not connect"):
        NdiTracker({"tracker type": "aurora", "serial port": "/dev/ttyNONE"}).hello()


def test_a_stream_without_a_client_holds_no_backlog_and_a_slow_one_at_most_four(plus):
    from softnav.plant.igtl import MAX_BACKLOG, queue_message

    msg = pyigtl.TransformMessage(np.eye(4), device_name="TipToTracker")
    assert queue_message(plus, msg) == -1 and len(plus.outgoing_messages) == 0  # nobody to send to
    assert plus.server_address[0] == "127.0.0.1"  # loopback only
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", plus.server_address[1])
    try:
        _wait(plus.is_connected)
        dropped = 0
        for _ in range(2000):  # faster than the server's send thread drains (10 ms polls)
            d = queue_message(plus, msg)
            assert d >= 0 and len(plus.outgoing_messages) <= MAX_BACKLOG
            dropped += d
        assert dropped > 0  # the oldest made room
    finally:
        client.stop()
