"""The run live in 3D Slicer: an OpenIGTLink server fed from the control loop (docs/slicer.md).

Slicer's OpenIGTLinkIF connects as a client to 127.0.0.1:``port`` and receives

* TRANSFORM ``TipToTracker``: the measured tip (after the host's registration), z along
  the tip axis (:func:`softnav.plant.igtl.pose_matrix`), at the loop rate;
* TRANSFORM ``TargetToTracker``: the path point of the step (same rotation);
* TRANSFORM ``PointingToTracker``: where the tip axis meets the cavity (left out of a
  step without a pointing point);
* POLYDATA ``Body``: the robot's deformed surface at the measured pressures (a
  :class:`softnav.view.scene.SweepBody` from the sweep's stored displacements, or the
  :class:`~softnav.view.scene.ArcBody` through the tracker's axis), at ``body_hz``
  (default :data:`BODY_HZ`) while the loop runs faster than that.

Never blocking the loop: the server, the messages and the body live in a process of
their own (spawned: no thread of the publisher competes with the loop for the
interpreter; packing a body of a few thousand points and serving it is that process's
work). :meth:`IgtlPublisher.offer` writes one
fixed-size record of the step (a few hundred bytes, below the pipe's atomic-write size)
to a non-blocking pipe: it is written whole or not at all, and a full pipe (a publisher
process that fell behind) drops the step, counted, instead of waiting. The publisher
process takes the newest record (older ones waiting are replaced, counted), queues its
messages in pyigtl's server only while a client is connected, at most
:data:`softnav.plant.igtl.MAX_BACKLOG` waiting (the oldest make room, counted as dropped).
A stalled client is pyigtl's to cut off: its socket's send times out (10 ms) and the
connection closes; a client that connects later starts with the newest step. Measured
(deadline misses with publishing off, on and to a stalled client): benchmarks/bench_igtl.py,
docs/slicer.md.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

from softnav.errors import InputError
from softnav.plant.igtl import close_server, drop_backlog, open_server, pose_matrix, pyigtl, queue_message

log = logging.getLogger(__name__)

__all__ = ["BODY_HZ", "DEVICE_NAMES", "IgtlPublisher", "body_polydata"]

#: the body's POLYDATA rate (Hz): above the 10 Hz a viewer needs, below the loop rate
BODY_HZ = 15.0
#: the device names Slicer sees: (tip, target, pointing, body)
DEVICE_NAMES = ("TipToTracker", "TargetToTracker", "PointingToTracker", "Body")
#: the publisher process's start (imports, the port bound) may take this long
STARTUP_S = 30.0


def body_polydata(points: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) float32, polygons (5 q,) uint32): the VTK cell array ``[4, a, b, c,
    d, 4, ...]`` of the surface quads, as a POLYDATA message carries them."""
    q = np.asarray(quads, np.int64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quads must have shape (q, 4), got {q.shape}")
    cells = np.concatenate([np.full((len(q), 1), 4, np.int64), q], axis=1).ravel()
    return np.asarray(points, np.float32), cells.astype(np.uint32)


def _record(t_host, tip_position, tip_axis, target, pointing, pressures) -> bytes:
    """One step as little-endian doubles: t, tip (3), axis (3), target (3), pointing (3), u (n)."""
    return np.concatenate(
        [[t_host], tip_position, tip_axis, target, pointing, np.ravel(pressures)], dtype="<f8"
    ).tobytes()


class _Server:
    """The publisher process's side: the pyigtl server and the messages of one step."""

    def __init__(self, port: int, body: Any, body_hz: float) -> None:
        self.igtl = pyigtl()
        self.server = open_server(port)
        self.body, self.body_period = body, 1.0 / body_hz
        self.epoch_offset = time.time() - time.monotonic()
        self.steps = self.replaced = self.sent = self.dropped = self.bodies = self.errors = 0
        self._last_body = -np.inf

    def _queue(self, message) -> None:
        dropped = queue_message(self.server, message)
        self.sent += dropped >= 0
        self.dropped += max(dropped, 0)

    def publish(self, record: bytes) -> None:
        v = np.frombuffer(record, "<f8")
        t_host, tip, axis, target, pointing, u = v[0], v[1:4], v[4:7], v[7:10], v[10:13], v[13:]
        self.steps += 1
        if not self.server.is_connected():
            drop_backlog(self.server)  # no client: no backlog
            return
        stamp = float(t_host) + self.epoch_offset
        axis = axis if np.all(np.isfinite(axis)) else np.array([0.0, 0.0, 1.0])
        for name, where in zip(DEVICE_NAMES[:3], (tip, target, pointing)):
            if np.all(np.isfinite(where)):
                msg = self.igtl.TransformMessage(pose_matrix(where, axis), timestamp=stamp, device_name=name)
                self._queue(msg)
        now = time.monotonic()
        if self.body is not None and now - self._last_body >= self.body_period:
            self._last_body = now
            points, polygons = body_polydata(self.body.deformed(u, tip, axis), self.body.quads)
            name = DEVICE_NAMES[3]
            self._queue(self.igtl.PolyDataMessage(points=points, polygons=polygons, timestamp=stamp, device_name=name))
            self.bodies += 1

    def stats(self) -> dict[str, int]:
        return {
            "publish_steps": self.steps,
            "publish_replaced": self.replaced,
            "publish_sent": self.sent,
            "publish_dropped": self.dropped,
            "publish_bodies": self.bodies,
            "publish_errors": self.errors,
        }


def _serve(port: int, body: Any, body_hz: float, samples, control) -> None:
    """The publisher process: serve until the samples' pipe closes, then report the counters."""
    try:
        srv = _Server(port, body, body_hz)
    except (InputError, OSError) as exc:
        control.send(("error", str(exc)))
        return
    control.send(("ready", int(srv.server.server_address[1])))
    try:
        while True:
            try:
                record = samples.recv_bytes()
                while samples.poll(0):  # the newest step only
                    record = samples.recv_bytes()
                    srv.replaced += 1
            except EOFError:
                break
            try:
                srv.publish(record)
            except Exception:  # one step that cannot be published must not end the process
                srv.errors += 1
                log.exception("OpenIGTLink publishing failed for one step")
    finally:
        control.send(("stats", srv.stats()))
        close_server(srv.server)


class IgtlPublisher:
    """The OpenIGTLink server of ``--publish-igtl PORT``, in a process of its own; see the
    module docstring.

    Parameters
    ----------
    port : int
        TCP port on 127.0.0.1 (0: a free one, :attr:`port`).
    body : SweepBody or ArcBody, optional
        The deformed body (``deformed(u, tip_position, tip_axis) -> (n, 3)``, ``quads``),
        handed to the publisher process (pickled); None: no POLYDATA.
    body_hz : float

    Raises
    ------
    InputError
        The port cannot be bound.
    """

    def __init__(self, port: int, body: Any = None, body_hz: float = BODY_HZ) -> None:
        if not body_hz > 0:
            raise ValueError(f"body_hz must be > 0, got {body_hz}")
        pyigtl()  # the lab extra, checked here (one line naming it)
        ctx = mp.get_context("spawn")
        samples, self._samples = ctx.Pipe(duplex=False)
        self._control, control = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_serve, args=(int(port), body, float(body_hz), samples, control), daemon=True, name="igtl-publish"
        )
        self._proc.start()
        samples.close()
        control.close()
        kind, value = self._answer(STARTUP_S)
        if kind != "ready":
            self._proc.join(1.0)
            raise InputError(f"--publish-igtl {port}: the publisher did not start ({value})")
        self.port = int(value)
        os.set_blocking(self._samples.fileno(), False)
        self.offered = self.skipped = 0
        self.max_offer_s = 0.0
        self._stats: dict[str, Any] = {}
        self._broken = False
        log.info("publishing OpenIGTLink on 127.0.0.1:%d", self.port)

    def offer(self, t_host: float, tip_position, tip_axis, target, pointing, pressures) -> None:
        """Hand one step to the publisher: one non-blocking write, whole or not at all."""
        t0 = time.perf_counter()
        self.offered += 1
        if self._broken:
            self.skipped += 1
            return
        try:
            self._samples.send_bytes(_record(t_host, tip_position, tip_axis, target, pointing, pressures))
        except BlockingIOError:  # the publisher fell behind: drop this step
            self.skipped += 1
        except OSError as exc:  # the publisher process is gone: the run goes on without it
            self._broken = True
            self.skipped += 1
            log.error("OpenIGTLink publisher lost (%s); the run continues unpublished", exc)
        self.max_offer_s = max(self.max_offer_s, time.perf_counter() - t0)

    def stats(self) -> dict[str, Any]:
        """``publish_*`` attributes of a run: the port, steps offered and skipped (the pipe
        full), the publisher process's counters (steps taken, replaced before being taken,
        messages sent and dropped, bodies sent, errors; after :meth:`close`) and the longest
        :meth:`offer` (s)."""
        return {
            "publish_igtl_port": self.port,
            "publish_offered": self.offered,
            "publish_skipped": self.skipped,
            **self._stats,
            "publish_max_offer_s": self.max_offer_s,
        }

    def _answer(self, timeout: float) -> tuple[str, Any]:
        """The publisher process's next message, or ("error", why) without one."""
        try:
            if self._control.poll(timeout):
                return self._control.recv()
        except (EOFError, OSError):
            return "error", "the publisher process ended"
        return "error", f"no answer within {timeout:g} s"

    def finish(self) -> dict[str, Any]:
        """:meth:`close`, then :meth:`stats` (the publisher process's counters included)."""
        self.close()
        return self.stats()

    def close(self) -> None:
        """Close the pipe (the process publishes what it has, reports and ends)."""
        if self._samples.closed:
            return
        self._samples.close()
        kind, value = self._answer(5.0)
        if kind == "stats":
            self._stats = value
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)

    def __enter__(self) -> IgtlPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
