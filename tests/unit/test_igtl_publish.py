"""The OpenIGTLink publisher with the real pyigtl server and client over loopback: what a
client receives, and a stalled client that costs the offering loop nothing."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from softnav.view.igtl_publish import IgtlPublisher, body_polydata
from softnav.view.scene import ArcBody

pyigtl = pytest.importorskip("pyigtl")


def BigBody(n: int) -> ArcBody:
    """An arc body of about ``n`` points (12 n bytes of POLYDATA points per frame)."""
    return ArcBody(60.0, 11.0, rings=max(2, n // 100), around=100)


def _wait(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_body_polydata_is_vtks_cell_array():
    pts, cells = body_polydata(np.zeros((5, 3)), np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))
    assert pts.dtype == np.float32 and cells.tolist() == [4, 0, 1, 2, 3, 4, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="quads"):
        body_polydata(np.zeros((3, 3)), np.array([[0, 1, 2]]))


@pytest.mark.slow  # the publisher process's start: ~1 s idle, 4 s on a loaded machine
def test_a_client_receives_the_steps_transforms_and_the_body():
    with IgtlPublisher(0, BigBody(200), body_hz=1000.0) as pub:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", pub.port)
        try:
            _wait(client.is_connected)
            time.sleep(0.05)  # the server side accepts
            pub.offer(time.monotonic(), [1.0, 2.0, 3.0], [0.0, 0.6, 0.8], [4.0, 5.0, 6.0], [np.nan] * 3, [1.0, 2.0])
            tip = client.wait_for_message("TipToTracker", timeout=3)
            target = client.wait_for_message("TargetToTracker", timeout=3)
            np.testing.assert_allclose(tip.matrix[:3, 3], [1, 2, 3])
            np.testing.assert_allclose(tip.matrix[:3, 2], [0.0, 0.6, 0.8], atol=1e-6)  # z: the tip axis
            np.testing.assert_allclose(target.matrix[:3, 3], [4, 5, 6])
            # no pointing point: no PointingToTracker
            assert client.wait_for_message("PointingToTracker", timeout=0.2) is None
        finally:
            client.stop()
        stats = pub.finish()
    assert stats["publish_sent"] == 3 and stats["publish_bodies"] == 1 and stats["publish_errors"] == 0


def _cut_off(sock: socket.socket) -> bool:
    """True once the peer closed ``sock`` (reading what was buffered before the close)."""
    sock.settimeout(2.0)
    try:
        while sock.recv(1 << 20):
            pass
    except TimeoutError:
        return False
    except ConnectionResetError:
        return True
    return True


@pytest.mark.slow
def test_a_stalled_client_never_holds_the_offering_loop():
    """A client that connects and never reads (a frozen Slicer): 250 steps offered at 2 ms
    with a 1.2 MB body each 10 ms fill the socket buffers within a second; every offer
    returns at once (well inside a 20 ms control period even on a loaded machine), pyigtl's
    send times out and drops the stalled client, and a fresh client then gets the newest step."""
    pub = IgtlPublisher(0, BigBody(100_000), body_hz=100.0)
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        stalled.connect(("127.0.0.1", pub.port))
        time.sleep(0.05)  # the server side accepts
        worst = 0.0
        for k in range(250):
            t0 = time.perf_counter()
            pub.offer(time.monotonic(), [k, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 9.0], [0.0, 0.0, 9.0], [k])
            worst = max(worst, time.perf_counter() - t0)
            time.sleep(0.002)
        assert worst < 0.02, worst
        assert _cut_off(stalled)  # the server dropped the stalled client
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", pub.port)
        try:
            _wait(client.is_connected)
            got, deadline = None, time.monotonic() + 5.0
            while got is None and time.monotonic() < deadline:  # until the server side has accepted
                pub.offer(time.monotonic(), [123.0, 0, 0], [0, 0, 1.0], [0, 0, 9.0], [0, 0, 9.0], [0.0])
                msg = client.wait_for_message("TipToTracker", timeout=0.05)
                got = msg if msg is not None and msg.matrix[0, 3] == 123.0 else None
            assert got is not None
        finally:
            client.stop()
    finally:
        stalled.close()
        stats = pub.finish()
    assert stats["publish_dropped"] + stats["publish_replaced"] > 0  # what it could not send was dropped


@pytest.mark.slow
def test_a_busy_port_is_one_line_and_a_dead_publisher_costs_the_run_nothing():
    from softnav.errors import InputError

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        with pytest.raises(InputError, match=rf"--publish-igtl {taken.getsockname()[1]}: the publisher did not start"):
            IgtlPublisher(taken.getsockname()[1])
    finally:
        taken.close()
    pub = IgtlPublisher(0)
    pub._proc.kill()  # the publisher process dies mid-run
    pub._proc.join(5)
    for k in range(50):  # the loop goes on: each offer returns, the steps are counted as skipped
        pub.offer(time.monotonic(), [k, 0, 0], [0, 0, 1.0], [0, 0, 9.0], [0, 0, 9.0], [0.0])
    stats = pub.finish()
    assert stats["publish_offered"] == 50 and stats["publish_skipped"] >= 49
