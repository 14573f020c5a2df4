"""Tracker sources: the tip pose from the rig's link, an OpenIGTLink server or an NDI tracker.

Every source has the interface of :class:`~softnav.plant.clients.TrackerClient`
(``hello()``, ``pose() -> Pose``, ``close()``) and gives the host the same record: a
:class:`~softnav.plant.protocol.Pose` (position mm, unit axis, the tracker's own
timestamp ``t_s``), checked by the same :class:`softnav.control.monitor.TrackerMonitor`
and logged the same way. On top of it each source keeps :attr:`Source.timing`, the last
reading's times on the host's clock (:class:`ClockMap`), and its refusals:

* ``rig`` (:class:`RigTracker`): softnav's protocol at the tracker address of the pump's
  line (docs/protocol.md), request/reply;
* ``igtl`` (:class:`IgtlTracker`): the TRANSFORM messages named ``tracker.device_name``
  from an OpenIGTLink server (PLUS Server, ``softnav pump-sim --igtl-port``), received by
  pyigtl's client in a process of its own; the axis is the transform's z column
  (:func:`softnav.plant.igtl.matrix_pose`: a 5-DOF sensor's roll is undefined). A message
  whose metadata ``TransformStatus`` is not ``OK`` (PLUS's mark of an invalid tool) or
  whose matrix is not finite is refused;
* ``ndi`` (:class:`NdiTracker`): scikit-surgerynditracker's ``get_frame`` (port handles,
  host timestamps, frame numbers, 4x4 tracking, quality); the tool ``tracker.ndi_tool``
  is the tip sensor, a NaN frame (missing tool) or a quality (RMS fit error, mm) above
  ``tracker.ndi_max_error_mm`` is refused; the tracker's clock is its frame counter.

A refused reading is not handed on: :meth:`Source.pose` returns the last accepted
reading again (same timestamp), which the monitor treats as a repeated reading (the
command holds) and, after ``track.stale_periods`` periods, as ``stale_pose`` (a safe
stop). No accepted reading within :data:`CONNECT_TIMEOUT_S` of ``hello()`` is a
:class:`~softnav.plant.clients.LinkError` (status ``link_error``).

One clock (:class:`ClockMap`): the tracker's timestamps are mapped onto the host's
monotonic clock, its latency measured per reading, and the age of the reading in use
(:meth:`Source.age_s`) is what the control loop is told.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from softnav._optional import require
from softnav.errors import InputError

from . import protocol as P
from .clients import LinkError, TrackerClient
from .igtl import matrix_pose, pyigtl

log = logging.getLogger(__name__)

__all__ = [
    "CONNECT_TIMEOUT_S",
    "NDI_FRAME_HZ",
    "ClockMap",
    "IgtlTracker",
    "NdiTracker",
    "ReadingTime",
    "RigTracker",
    "Source",
    "ndi_settings",
    "open_tracker",
    "parse_tracker_url",
]

#: ``hello()`` waits this long for the first accepted reading of a streaming source
CONNECT_TIMEOUT_S = 5.0
#: the frame counter's rate of an NDI tracker, Hz (its clock: frame number / rate). NDI's
#: API guide: the Aurora measures at 40 Hz, the Polaris at 60 Hz
NDI_FRAME_HZ = {"aurora": 40.0, "polaris": 60.0, "vega": 60.0, "dummy": 60.0}


@dataclass(frozen=True)
class ReadingTime:
    """One reading's times: the tracker's own ``t_tracker_s``, mapped onto the host clock
    ``t_host_s``, and the host time it was received ``t_received_s`` (all s)."""

    t_tracker_s: float
    t_host_s: float
    t_received_s: float

    @property
    def latency_s(self) -> float:
        """Received minus taken, on the host clock."""
        return self.t_received_s - self.t_host_s


class ClockMap:
    """The tracker's clock mapped onto the host's: ``t_host = t_tracker + offset``.

    A one-way stream carries no round trip: the offset is the smallest ``t_received -
    t_tracker`` over the last ``window`` new readings (the reading that waited least; its
    own transport time, the floor no one-way timestamp reveals, stays in the offset, so
    the latency is measured above that floor). Request/reply (``t_sent`` given, the rig
    and the NDI) is Cristian's estimate: the offset of the reading with the shortest round
    trip in the window, taken at the midpoint of its request and reply, so that the
    latency of a reading is half its round trip plus its extra delay. The window lets the
    offset follow the drift of the two crystals (1000 ppm at most: 0.25 ms per 256
    readings at 1 kHz).

    Parameters
    ----------
    window : int
        New readings the offset is estimated over.
    """

    def __init__(self, window: int = 256) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._samples: deque[tuple[float, float]] = deque(maxlen=int(window))  # (delay key, offset)
        self.offset_s = float("nan")
        self.latencies_s: list[float] = []
        self._last_tracker: float | None = None

    def observe(self, t_tracker: float, t_received: float, t_sent: float | None = None) -> ReadingTime:
        """Map one reading; a new tracker timestamp updates the offset and adds a latency."""
        if self._last_tracker is None or t_tracker != self._last_tracker:
            if t_sent is None:
                key, offset = t_received - t_tracker, t_received - t_tracker
            else:
                key, offset = t_received - t_sent, 0.5 * (t_sent + t_received) - t_tracker
            self._samples.append((key, offset))
            self.offset_s = min(self._samples)[1]
            self._last_tracker = t_tracker
            self.latencies_s.append(t_received - (t_tracker + self.offset_s))
        return ReadingTime(t_tracker, t_tracker + self.offset_s, t_received)

    def to_host(self, t_tracker: float) -> float:
        """``t_tracker`` on the host clock (NaN before the first reading)."""
        return t_tracker + self.offset_s


class Source:
    """What every tracker source shares: the clock map, the last accepted reading and
    the refusal counts. Subclasses implement ``hello``, ``pose`` and ``close``."""

    name = "tracker"

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.clock_map = ClockMap()
        self.timing: ReadingTime | None = None
        self.refused: Counter[str] = Counter()
        self.readings = 0
        self._last: P.Pose | None = None

    def pose(self) -> P.Pose:
        """One reading (the last accepted one again when it is refused or nothing is new)."""
        raise NotImplementedError

    def age_s(self, now: float) -> float:
        """Age (s) at host time ``now`` of the reading :meth:`pose` returned last (NaN before one)."""
        return float("nan") if self.timing is None else now - self.timing.t_host_s

    def _accept(self, pose: P.Pose, t_received: float, t_sent: float | None = None) -> P.Pose:
        self.timing = self.clock_map.observe(pose.t_s, t_received, t_sent)
        self.readings += 1
        self._last = pose
        return pose

    def _refuse(self, reason: str) -> P.Pose:
        """Count a refused reading; hand on the last accepted one (NaN before any)."""
        if not self.refused:
            log.warning("%s: reading refused (%s); the last accepted reading stands", self.name, reason)
        self.refused[reason] += 1
        if self._last is None:
            return P.Pose(np.full(3, np.nan), np.full(3, np.nan), float("nan"))
        return self._last

    def _wait_first(self, what: str) -> None:
        """Read until one reading is accepted, or LinkError after CONNECT_TIMEOUT_S."""
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        while self._last is None:
            self.pose()
            if self._last is None:
                if time.monotonic() > deadline:
                    why = ", ".join(f"{k} x{v}" for k, v in self.refused.items()) or "no message"
                    raise LinkError(f"{what}: no valid reading within {CONNECT_TIMEOUT_S:g} s ({why})")
                time.sleep(0.005)

    def stats(self) -> dict[str, Any]:
        """``tracker_*`` attributes of a run: the source, readings accepted and refused (by
        reason), the latency's median, 95th percentile and maximum (ms), the clock offset."""
        lat = np.asarray(self.clock_map.latencies_s, float) * 1e3
        out: dict[str, Any] = {
            "tracker_source": self.name,
            "tracker_readings": self.readings,
            "tracker_refused": int(sum(self.refused.values())),
            "tracker_refused_reasons": ", ".join(f"{k}: {v}" for k, v in sorted(self.refused.items())),
            "tracker_clock_offset_s": float(self.clock_map.offset_s),
        }
        for label, q in (("median", 50.0), ("p95", 95.0), ("max", 100.0)):
            out[f"tracker_latency_{label}_ms"] = float(np.percentile(lat, q)) if lat.size else float("nan")
        return out


class RigTracker(Source):
    """The simulated rig's tracker on the device link (a :class:`TrackerClient`), timed."""

    name = "rig"

    def __init__(self, client: TrackerClient, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
        self.client = client

    def hello(self) -> P.HelloReply:
        """The device's handshake."""
        return self.client.hello()

    def pose(self) -> P.Pose:
        """One GET_POSE; its round trip times the reading."""
        t0 = self.clock()
        pose = self.client.pose()
        return self._accept(pose, self.clock(), t0)

    def close(self) -> None:
        """BYE to the tracker."""
        self.client.close()


#: the receiver process's start (imports, the client thread) may take this long
RECEIVER_STARTUP_S = 30.0
#: one received message to the control process: t_received, timestamp, is a TRANSFORM,
#: status OK, the 4x4 row by row (little-endian doubles; 160 bytes, an atomic pipe write)
_RECORD_DOUBLES = 20


def _receive(host: str, port: int, device_name: str, out) -> None:
    """The igtl source's receiver process: pyigtl's client, every new message of the
    device forwarded as one record (received on this host's monotonic clock) until the
    control process closes the pipe."""
    igtl = pyigtl()
    client = igtl.OpenIGTLinkClient(host=host, port=port)
    out.send_bytes(b"ready")
    try:
        while True:
            with client.lock_incoming_messages:
                msg = client.incoming_messages.pop(device_name, None)
            if msg is None:
                time.sleep(0.0005)
                continue
            now = time.monotonic()
            is_transform = getattr(msg, "message_type", "") == "TRANSFORM"
            status = str((getattr(msg, "metadata", None) or {}).get("TransformStatus", "OK")).upper() == "OK"
            T = np.asarray(msg.matrix, float).ravel() if is_transform else np.full(16, np.nan)
            record = np.concatenate([[now, float(msg.timestamp), is_transform, status], T]).astype("<f8")
            out.send_bytes(record.tobytes())
    except (BrokenPipeError, EOFError, OSError):
        pass
    finally:
        client.stop()


class IgtlTracker(Source):
    """TRANSFORM messages ``device_name`` of an OpenIGTLink server at ``host:port``.

    pyigtl's client runs in a receiver process of its own (spawned, :func:`_receive`): no
    thread of it shares the control process's interpreter; each message reaches the
    control process as one record on a pipe, stamped when it arrived (the latency is then
    the transport's, not the wait for the next step). :meth:`pose` takes every record
    waiting, in order (refusals counted, each accepted one a sample of the clock map), and
    returns the newest accepted reading.
    """

    name = "igtl"

    def __init__(
        self, host: str, port: int, device_name: str = "TipToTracker", clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(clock)
        self.host, self.port, self.device_name = host, int(port), device_name
        self._conn: Any = None
        self._proc: Any = None

    @property
    def address(self) -> str:
        """``igtl://HOST:PORT``."""
        return f"igtl://{self.host}:{self.port}"

    def hello(self) -> None:
        """Start the receiver process and wait for the first accepted TRANSFORM."""
        import multiprocessing as mp

        pyigtl()  # the lab extra, checked here (one line naming it)
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_receive, args=(self.host, self.port, self.device_name, child), daemon=True, name="igtl-receive"
        )
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(RECEIVER_STARTUP_S) and self._conn.recv_bytes() == b"ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            raise LinkError(f"{self.address}: the OpenIGTLink receiver did not start")
        self._wait_first(f"{self.address} TRANSFORM {self.device_name!r}")

    def pose(self) -> P.Pose:
        """The newest accepted TRANSFORM received since the last call, or the last one again."""
        try:
            while self._conn is not None and self._conn.poll(0):
                self._take(np.frombuffer(self._conn.recv_bytes(), "<f8"))
        except (EOFError, OSError):  # the receiver is gone: no new readings (the monitor: stale)
            self._conn = None
        if self._last is None:
            return P.Pose(np.full(3, np.nan), np.full(3, np.nan), float("nan"))
        return self._last

    def _take(self, r: np.ndarray) -> None:
        """Accept or refuse one received record."""
        if r.size != _RECORD_DOUBLES:
            self._refuse("malformed record")
        elif not r[2]:
            self._refuse("not a TRANSFORM")
        elif not r[3]:
            self._refuse("TransformStatus not OK")
        else:
            position, axis = matrix_pose(r[4:].reshape(4, 4))
            if not (np.all(np.isfinite(position)) and math.isfinite(r[1])):
                self._refuse("non-finite transform")
            else:
                self._accept(P.Pose(position, axis, float(r[1])), float(r[0]))

    def close(self) -> None:
        """End the receiver process."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.terminate()  # it holds nothing of the run: its socket closes with it
            self._proc.join(2.0)
            self._proc = None


def ndi_settings(tracker_cfg, serial_port: str | None) -> dict:
    """scikit-surgerynditracker's settings for ``tracker`` (config) on ``serial_port``."""
    settings: dict[str, Any] = {"tracker type": tracker_cfg.ndi_type}
    if serial_port:
        settings["serial port"] = serial_port
    if tracker_cfg.ndi_tool_files:
        settings["romfiles"] = [str(f) for f in tracker_cfg.ndi_tool_files]
    return settings


class NdiTracker(Source):
    """An NDI Aurora or Polaris through scikit-surgerynditracker.

    Parameters
    ----------
    settings : dict
        ``NDITracker``'s configuration (:func:`ndi_settings`; ``"tracker type": "dummy"``
        in the tests: no device, every frame missing).
    tool : int
        Index of the tip sensor among the tracker's port handles.
    max_error_mm : float
        Frames whose quality (RMS fit error) exceeds it are refused.
    """

    name = "ndi"

    def __init__(
        self, settings: dict, tool: int = 0, max_error_mm: float = 1.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(clock)
        self.settings, self.tool, self.max_error_mm = dict(settings), int(tool), float(max_error_mm)
        self.kind = str(self.settings.get("tracker type", ""))
        self.frame_hz = NDI_FRAME_HZ.get(self.kind, 60.0)
        self._device: Any = None

    def hello(self) -> None:
        """Open the tracker, start tracking and wait for the first accepted frame."""
        nd = require("sksurgerynditracker.nditracker", "lab", "the NDI tracker (tracker.source: ndi)")
        try:
            self._device = nd.NDITracker(self.settings)
            if self.kind != "dummy":  # the dummy has no device to start
                self._device.start_tracking()
        except (OSError, ValueError, KeyError) as exc:
            raise LinkError(f"NDI {self.kind} tracker: {exc}") from None
        n = len(self._device.get_tool_descriptions()[0])
        if self.tool >= n:
            raise InputError(f"tracker.ndi_tool = {self.tool}: the {self.kind} tracker reports {n} tool(s)")
        self._wait_first(f"NDI {self.kind} tool {self.tool}")

    def pose(self) -> P.Pose:
        """One ``get_frame``: the tip tool's transform, or the last accepted one if refused."""
        t0 = self.clock()
        _, _, frames, tracking, quality = self._device.get_frame()
        t1 = self.clock()
        T = np.asarray(tracking[self.tool], float)
        q = float(quality[self.tool])
        position, axis = matrix_pose(T)
        if not np.all(np.isfinite(position)):
            return self._refuse("missing tool")
        if not q <= self.max_error_mm:
            return self._refuse("quality")
        return self._accept(P.Pose(position, axis, float(frames[self.tool]) / self.frame_hz), t1, t0)

    def close(self) -> None:
        """Stop tracking and close the port."""
        if self._device is not None:
            try:
                self._device.close() if self.kind != "dummy" else None
            finally:
                self._device = None


def parse_tracker_url(url: str) -> tuple[str, str, int | None]:
    """(scheme, host or serial port, TCP port) of ``--tracker``: ``igtl://HOST:PORT``,
    ``ndi://SERIAL`` (``ndi:///dev/ttyUSB0``, ``ndi://COM3``; ``ndi://`` probes the serial
    ports), ``rig`` (the device link). An InputError names a bad one."""
    if url == "rig":
        return "rig", "", None
    parts = urlsplit(url)
    if parts.scheme == "igtl":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise InputError(f"--tracker {url!r}: expected igtl://HOST:PORT")
        return "igtl", parts.hostname, port
    if parts.scheme == "ndi":
        return "ndi", (parts.netloc + parts.path) or "", None
    raise InputError(f"--tracker {url!r}: expected igtl://HOST:PORT, ndi://SERIAL_PORT or rig")


def open_tracker(cfg, url: str | None, link=None, clock: Callable[[], float] = time.monotonic) -> Source:
    """The tracker source of ``cfg.tracker`` (its ``source``) at ``url`` (``--tracker``;
    its scheme chooses the source when the config says ``rig``, the simulated default).

    ``link``: the device link a ``rig`` source speaks on (with ``cfg.track``'s retries).
    """
    tc = cfg.tracker
    scheme, where, port = parse_tracker_url(url) if url else (tc.source, "", None)
    if url and tc.source not in ("rig", scheme):
        raise InputError(f"--tracker {url!r}: the config's tracker.source is {tc.source}")
    if scheme == "rig":
        if link is None:
            raise InputError("tracker.source = rig: the tracker is reached on the device link (--port)")
        return RigTracker(TrackerClient(link, cfg.track.retries, cfg.track.timeout_s), clock)
    if not url:
        example = "igtl://127.0.0.1:18944" if scheme == "igtl" else "ndi:///dev/ttyUSB0"
        raise InputError(f"tracker.source = {scheme}: give its address, --tracker {example}")
    if scheme == "igtl":
        assert port is not None  # parse_tracker_url checked it
        return IgtlTracker(where, port, tc.device_name, clock)
    return NdiTracker(ndi_settings(tc, where or None), tc.ndi_tool, tc.ndi_max_error_mm, clock)
