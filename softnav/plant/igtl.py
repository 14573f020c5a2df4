"""OpenIGTLink pieces shared by the tracker source, the simulated PLUS server and the publisher.

* :func:`pose_matrix` / :func:`matrix_pose`: a tip pose (position, axis) as the 4x4 of a
  TRANSFORM message and back. A 5-DOF EM sensor (the Aurora's single coil, the paper's
  tracker) measures the coil's axis and position only: its roll about the axis is
  undefined, and the rotation a tracker reports fills it with an arbitrary value. The
  axis is therefore the transform's third column ``T[:3, 2]`` (the sensor's z, the coil
  axis in NDI's and PLUS's convention), normalised, and nothing else of the rotation is
  used; ``pose_matrix`` writes the minimal rotation taking ``e_z`` to the axis (roll 0 in
  that sense) so that a receiver reading the z column gets the axis back.
* :func:`open_server`: a pyigtl ``OpenIGTLinkServer`` on the loopback interface, with the
  process's signal handlers left as they were (pyigtl would install its own for SIGINT
  and SIGTERM; softnav's stop handling keeps its own).
* :class:`PlusStream`: the simulated tracker served as PLUS Server serves a real one:
  TRANSFORM messages ``TipToTracker`` streamed at a fixed rate, stamped with the
  tracker's reading time in seconds since 1970 (the OpenIGTLink header's clock).

pyigtl's server handles one client at a time and queues outgoing messages in a deque of
100; a stream only queues while a client is connected and keeps at most
:data:`MAX_BACKLOG` waiting (:func:`queue_message`: the oldest make room), so a slow
client gets the latest pose, never a backlog.
"""

from __future__ import annotations

import importlib
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np

from softnav._optional import require
from softnav.errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "MAX_BACKLOG",
    "SIM_STREAM_HZ",
    "PlusStream",
    "close_server",
    "drop_backlog",
    "matrix_pose",
    "open_server",
    "pose_matrix",
    "pyigtl",
    "queue_message",
]

#: messages that may wait in pyigtl's send queue before a stream drops new ones
MAX_BACKLOG = 4
#: the simulated tracker's stream rate (PLUS streams at the acquisition rate): 4x the ci
#: loop's 50 Hz, so that every control step finds a reading newer than the last
SIM_STREAM_HZ = 200.0


def pyigtl() -> ModuleType:
    """The pyigtl module (the ``lab`` extra)."""
    return require("pyigtl", "lab", "OpenIGTLink (--tracker igtl://, --igtl-port, --publish-igtl)")


def pose_matrix(position_mm, axis) -> np.ndarray:
    """(4, 4) float: translation ``position_mm``, rotation the minimal one taking ``e_z`` to
    ``axis`` (normalised; the identity for ``e_z``, a half turn about ``e_x`` for ``-e_z``)."""
    p = np.asarray(position_mm, float)
    a = np.asarray(axis, float)
    if p.shape != (3,) or a.shape != (3,):
        raise ValueError(f"position and axis must have shape (3,), got {p.shape}, {a.shape}")
    a = a / np.linalg.norm(a)
    c = float(a[2])
    v = np.array([-a[1], a[0], 0.0])  # e_z x a
    if c < -1.0 + 1e-12:
        R = np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        R = np.eye(3) + vx + vx @ vx / (1.0 + c)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def matrix_pose(T) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), axis (3,)) of a 4x4 transform: ``T[:3, 3]`` and the normalised third
    column ``T[:3, 2]`` (the sensor's z: the only direction a 5-DOF sensor defines).
    NaN for a non-finite matrix or a zero z column."""
    T = np.asarray(T, float)
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 transform, got shape {T.shape}")
    p, z = T[:3, 3].copy(), T[:3, 2].copy()
    norm = float(np.linalg.norm(z))
    if not (np.all(np.isfinite(T)) and norm > 1e-9):
        return np.full(3, np.nan), np.full(3, np.nan)
    return p, z / norm


class _KeepSignals:
    """Stands in for the ``signal`` module inside pyigtl while a server is built: pyigtl's
    server installs SIGINT and SIGTERM handlers of its own (and only can from the main
    thread); softnav's commands keep theirs (Ctrl-C vents, SIGTERM stops pump-sim)."""

    SIGINT, SIGTERM = signal.SIGINT, signal.SIGTERM

    @staticmethod
    def signal(signum, handler):
        return signal.getsignal(signum)


_build_lock = threading.Lock()


def open_server(port: int) -> Any:
    """A started pyigtl OpenIGTLinkServer on 127.0.0.1:``port`` (0: a free port; the bound
    one is ``server.server_address[1]``), from any thread, the process's signal handlers
    untouched. A port that cannot be bound is an InputError. Close with :func:`close_server`."""
    igtl = pyigtl()
    comm: Any = importlib.import_module("pyigtl.comm")
    with _build_lock:
        saved, comm.signal = comm.signal, _KeepSignals
        try:
            return igtl.OpenIGTLinkServer(port=int(port), local_server=True)
        except OSError as exc:
            raise InputError(f"OpenIGTLink port {port}: cannot listen on 127.0.0.1 ({exc.strerror or exc})") from None
        finally:
            comm.signal = saved


def close_server(server) -> None:
    """Stop a server of :func:`open_server` (its connection closed, the port freed)."""
    server.communication_thread_stop_requested = True
    server.shutdown()
    server.server_close()


def queue_message(server, message) -> int:
    """Queue ``message`` without waiting; the number of messages it displaced (-1: not
    queued, no client is connected). A server without a client holds no backlog (what
    waits is dropped, so that a client connecting later starts with the newest), and
    at most :data:`MAX_BACKLOG` messages wait: the oldest ones make room (pyigtl's
    ``outgoing_messages`` deque, under its own lock)."""
    with server.lock_outgoing_messages:
        queue = server.outgoing_messages
        if not server.is_connected():
            queue.clear()
            return -1
        dropped = 0
        while len(queue) >= MAX_BACKLOG:
            queue.popleft()
            dropped += 1
        queue.append(message)
    return dropped


def drop_backlog(server) -> None:
    """Drop what waits in the server's send queue."""
    with server.lock_outgoing_messages:
        server.outgoing_messages.clear()


class PlusStream:
    """The simulated tracker as a PLUS Server: TRANSFORM ``device_name`` at ``rate_hz``.

    Parameters
    ----------
    measure : callable
        ``() -> P.Pose``: one reading (``TrackerDevice.measure``), tracker time ``t_s`` on
        the monotonic clock.
    port : int
        TCP port on 127.0.0.1 (0: a free one, :attr:`port`).
    device_name : str
    rate_hz : float
    """

    def __init__(
        self,
        measure: Callable[[], Any],
        port: int,
        device_name: str = "TipToTracker",
        rate_hz: float = SIM_STREAM_HZ,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.measure, self.device_name, self.period = measure, device_name, 1.0 / rate_hz
        self.server = open_server(port)
        self.port = int(self.server.server_address[1])
        # the tracker's clock (monotonic) as seconds since 1970, as PLUS stamps its messages
        self.epoch_offset = time.time() - time.monotonic()
        self.sent = self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="plus-stream", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        igtl = pyigtl()
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            if self.server.is_connected():
                pose = self.measure()
                msg = igtl.TransformMessage(
                    pose_matrix(pose.position_mm, pose.axis),
                    timestamp=pose.t_s + self.epoch_offset,
                    device_name=self.device_name,
                )
                dropped = queue_message(self.server, msg)
                self.sent += dropped >= 0
                self.dropped += max(dropped, 0)
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            next_t = max(next_t, time.monotonic() - self.period)  # late: no burst

    def close(self) -> None:
        """Stop streaming and close the server."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        close_server(self.server)

    def __enter__(self) -> PlusStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
