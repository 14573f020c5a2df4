"""What the pump and the tracker firmware share: sessions and request handling of a device on the line.

A device takes a decoded :class:`~softnav.plant.protocol.Frame` and returns the
reply frame (``handle``), advances its dynamics and safety checks by an explicit
time step (``tick``), and closes a session that has gone quiet
(``check_watchdog``, which the server also calls from its own watchdog thread).
The server in :mod:`softnav.plant.server` feeds them from a serial line in real
time; tests can drive them directly with a fake clock. The rules are written out
in ``docs/protocol.md`` (the firmware specification); the devices themselves are
:mod:`softnav.plant.pump` and :mod:`softnav.plant.tracker`.

Sessions (protocol version 3): a HELLO carries the host's secret; the device draws a
session id and a 64-bit nonce from the operating system's random source and returns
them, and both sides derive the session key (:func:`~softnav.plant.protocol.session_key`).
Every later request must carry the session id and the frame's MAC under that key, with a
sequence number above the session's last one; replies to them are signed the same way.
While a session is alive, a HELLO is refused (ERROR BUSY) unless it is the owner's
re-HELLO (signed in the session: the pump vents, then a new session opens) or the
identical HELLO that opened the session (a retry whose reply was lost: the same reply
again, no watchdog refresh, and nothing in it a replayer can use). A VENT is honoured from
anyone: outside the session it vents and ends the session. A session with no liveness
message for ``session_timeout_s`` is closed by the watchdog (the pump vents and, if armed,
latches WATCHDOG). Until another session opens, the host of a session the watchdog closed
may still read STATE with its old key (``AFTER_EXPIRY``), so it learns why it was cut off.
"""

from __future__ import annotations

import logging
import secrets
import threading
from collections import deque
from collections.abc import Callable
from typing import NamedTuple, Protocol, cast, runtime_checkable

from . import protocol as P

__all__ = ["AFTER_EXPIRY", "Clock", "Device", "Event", "FramedDevice", "draw_boot_id"]

log = logging.getLogger(__name__)

#: Monotonic seconds (``time.monotonic`` or a fake clock in tests).
Clock = Callable[[], float]

#: Requests still answered in a session the watchdog closed, until another session opens:
#: reading why (STATE) disturbs no one (VENT is answered from anyone anyway).
AFTER_EXPIRY = frozenset({P.MsgId.GET_STATE})


class Event(NamedTuple):
    """One entry of a device event log."""

    t: float
    kind: str
    detail: str


@runtime_checkable
class Device(Protocol):
    """What the server needs from a logical device on the line."""

    address: int
    n_chambers: int

    def handle(self, frame: P.Frame) -> P.Frame | None:
        """Reply to one request frame (None: no reply)."""
        ...

    def tick(self, dt: float) -> None:
        """Advance dynamics and safety checks by ``dt`` seconds."""
        ...

    def check_watchdog(self) -> None:
        """Close a session that has gone quiet (the pump vents)."""
        ...

    def fail(self, detail: str) -> None:
        """An exception escaped the device loop: go to the safe state (vent, latch)."""
        ...


def draw_boot_id(avoid: int = 0) -> int:
    """A non-zero 32-bit boot id different from ``avoid``, from the OS random source (firmware:
    the hardware random number generator): two processes never boot alike."""
    return _draw_nonzero(32, avoid)


def _draw_nonzero(bits: int, avoid: int = 0) -> int:
    while True:
        value = secrets.randbits(bits)
        if value not in (0, avoid):
            return value


class _Session(NamedTuple):
    """One session's credentials on the device: id, key, and the HELLO that opened it."""

    id: int
    key: bytes
    hello: tuple[int, int, bytes]  # (seq, nonce, host_key) of the HELLO that opened it


class FramedDevice:
    """Shared request handling: sessions, MACs, replay and duplicate rules, decoding, dispatch.

    Subclasses set ``session_timeout_s`` and ``liveness`` (the message ids that keep
    a session alive) and implement ``_handlers``; ``vent_from_anyone`` (the pump) makes
    a VENT from outside the session vent and end it.
    """

    kind: P.DeviceKind
    n_chambers: int
    session_timeout_s: float
    #: message ids whose accepted request (or, for HEARTBEAT, any in-session one) feeds the session timer
    liveness: frozenset[int] = frozenset()
    #: honour VENT from outside the session (it is the safe direction), ending the session
    vent_from_anyone: bool = False

    def __init__(self, address: int, clock: Clock, max_events: int, seed: int = 0) -> None:
        self.address = int(address)
        self._clock = clock
        self._lock = threading.RLock()
        self._events: deque[Event] = deque(maxlen=max_events)
        # the last in-session request and its reply, for a retry (None reply: read again)
        self._last: tuple[tuple[int, int, bytes], P.Message | None] | None = None
        self.boot_id = 0
        self.session = P.NO_SESSION
        self._open: _Session | None = None
        self._expired: _Session | None = None
        self._last_seq = 0  # of the open (or, after expiry, the expired) session
        self._previous_id = P.NO_SESSION
        self._hello_reply: P.HelloReply | None = None
        self._reply_key: bytes | None = None  # signs the reply being built
        self._last_alive = clock()
        del seed  # credentials come from the OS random source, never from a seed

    # ---- the line
    def handle(self, frame: P.Frame) -> P.Frame | None:
        """Reply frame for a request frame (replies, id >= 0x80, get none).

        The reply carries the request's sequence number and session field, signed with
        the session key when the request was authentic in a session (else unsigned). Any
        exception while handling vents and latches a fault (``fail``) and is answered
        ERROR INTERNAL.
        """
        if frame.msg_id >= 0x80:
            return None
        with self._lock:
            self.check_watchdog()
            self._reply_key = None
            try:
                reply = self._route(frame)
            except Exception as exc:  # any fault of the device code: safe state, then answer
                log.exception("device 0x%02X failed on message 0x%02X", self.address, frame.msg_id)
                self.fail(f"{type(exc).__name__} handling 0x{frame.msg_id:02X}: {exc}")
                reply = self._error(P.ErrorCode.INTERNAL, frame.msg_id)
            return P.make_frame(self.address, frame.seq, reply, frame.session, self._reply_key)

    def _authentic_in(self, frame: P.Frame, session: _Session | None) -> bool:
        return session is not None and frame.session == session.id and P.verify(frame, session.key)

    def _route(self, frame: P.Frame) -> P.Message:
        if frame.msg_id == P.MsgId.HELLO:
            return self._hello(frame)
        if self._authentic_in(frame, self._open):
            return self._in_session(frame)
        if frame.msg_id == P.MsgId.VENT and self.vent_from_anyone:
            return self._outside_vent(f"VENT in session {frame.session}, not authentic in the open session")
        if self._open is None and self._authentic_in(frame, self._expired) and frame.msg_id in AFTER_EXPIRY:
            if frame.seq <= self._last_seq:
                return self._stale(frame)
            self._last_seq = frame.seq
            self._reply_key = cast(_Session, self._expired).key
            return self._dispatch(frame)
        detail = f"0x{frame.msg_id:02X} in session {frame.session}: not authentic in session {self.session}"
        self._event("refused", detail)
        return self._error(P.ErrorCode.NO_SESSION, frame.msg_id)

    def _in_session(self, frame: P.Frame) -> P.Message:
        """An authentic request of the open session: duplicate, stale or new."""
        key = (frame.seq, frame.msg_id, frame.payload)
        self._reply_key = cast(_Session, self._open).key
        if frame.seq == self._last_seq and self._last is not None and self._last[0] == key:
            # a retry whose reply was lost: the same reply, applied once, and no liveness (the
            # original fed the watchdog when it came; a replay of it must not keep a pump armed)
            self._event("duplicate", f"seq={frame.seq} msg=0x{frame.msg_id:02X}")
            cached = self._last[1]
            if cached is None:  # a reading from before a fault latched: read the state now
                cached = self._dispatch(frame)
                self._last = (key, cached)
            return cached
        if frame.seq <= self._last_seq:
            if frame.msg_id == P.MsgId.VENT and self.vent_from_anyone:
                self._reply_key = None
                return self._outside_vent(f"VENT replayed (seq {frame.seq} <= {self._last_seq})")
            return self._stale(frame)
        self._last_seq = frame.seq
        reply = self._dispatch(frame)
        self._last = (key, reply)
        return reply

    def _retry_after_latch(self, code: P.ErrorCode) -> None:
        """A fault just latched (and vented): a retry of the last request must not be answered
        from before it. A cached ACK (but VENT's, still true) becomes ERROR ``code``; a cached
        reading (STATE, POSE) is read again when the retry comes; ERRORs stay."""
        if self._last is None:
            return
        key, reply = self._last
        if isinstance(reply, P.Ack) and reply.msg_id != P.MsgId.VENT:
            self._last = (key, self._error(code, reply.msg_id))
        elif reply is not None and not isinstance(reply, (P.Ack, P.Error)):
            self._last = (key, None)

    def _stale(self, frame: P.Frame) -> P.Message:
        self._event("refused", f"0x{frame.msg_id:02X} seq {frame.seq} not above {self._last_seq} (a replay)")
        return self._error(P.ErrorCode.STALE, frame.msg_id)

    def _outside_vent(self, detail: str) -> P.Message:
        """VENT from anyone: the safe direction. Vent, end the open session, ACK (unsigned)."""
        self._event("outside_vent", detail)
        self._vent_request(detail)
        if self._open is not None:
            self._close_session(f"VENT from outside the session ({detail})")
        return self._ack(P.MsgId.VENT)

    def _dispatch(self, frame: P.Frame) -> P.Message:
        try:
            message = frame.message()
        except P.ProtocolError as exc:  # BYE included: a malformed request changes nothing
            self._event("refused", f"bad payload for 0x{frame.msg_id:02X}: {exc}")
            return self._error(P.ErrorCode.BAD_PAYLOAD, frame.msg_id)
        if frame.msg_id == P.MsgId.BYE:
            self._close_session("bye")
            return self._ack(P.MsgId.BYE)
        handler = self._handlers().get(frame.msg_id)
        if handler is None:
            self._event("refused", f"unknown message 0x{frame.msg_id:02X}")
            return self._error(P.ErrorCode.UNKNOWN_MESSAGE, frame.msg_id)
        return handler(message)

    # ---- sessions
    def _hello(self, frame: P.Frame) -> P.Message:
        try:
            message = cast(P.Hello, frame.message())  # decode_message maps HELLO to Hello
        except P.ProtocolError as exc:
            self._event("refused", f"bad HELLO: {exc}")
            return self._error(P.ErrorCode.BAD_PAYLOAD, P.MsgId.HELLO)
        if message.version != P.PROTOCOL_VERSION:
            self._event("refused", f"protocol version {message.version}")
            return self._error(P.ErrorCode.VERSION_MISMATCH, P.MsgId.HELLO)
        if self._open is not None:
            opened = self._open
            if frame.session == P.NO_SESSION and opened.hello == (frame.seq, message.nonce, message.host_key):
                # the identical HELLO again: a retry whose reply was lost, or a replay. The same
                # reply (it holds no secret), the watchdog not fed, nothing changed
                self._event("duplicate", f"HELLO retry, session {opened.id}")
                self._reply_key = opened.key
                return cast(P.HelloReply, self._hello_reply)
            if not self._authentic_in(frame, opened) or frame.seq <= self._last_seq:
                self._event("refused", f"HELLO in session {frame.session} while session {opened.id} is alive (BUSY)")
                return self._error(P.ErrorCode.BUSY, P.MsgId.HELLO)
            self._close_session("re-HELLO by its host")  # the pump vents first
        return self._open_session(frame, message)

    def _open_session(self, frame: P.Frame, message: P.Hello) -> P.HelloReply:
        session = _draw_nonzero(16, self._previous_id)
        nonce = secrets.randbits(64)
        key = P.session_key(message.host_key, nonce, session, self.boot_id, self.address)
        self._open = _Session(session, key, (frame.seq, message.nonce, message.host_key))
        self.session = self._previous_id = session
        self._expired = None
        self._last_seq = frame.seq
        self._last = None
        self._alive()
        self._hello_seen()
        self._event("hello", f"session={session} boot_id={self.boot_id}")
        self._hello_reply = P.HelloReply(
            P.PROTOCOL_VERSION,
            int(self.kind),
            self.n_chambers,
            session,
            self.boot_id,
            message.nonce,
            self._u_max(),
            self._slew(),
            self.session_timeout_s,
            nonce,
        )
        self._reply_key = key
        return self._hello_reply

    def _alive(self) -> None:
        self._last_alive = self._clock()

    def check_watchdog(self) -> None:
        """Close the session if no liveness message came for ``session_timeout_s`` (under the lock)."""
        with self._lock:
            if self._open is None:
                return
            silent = self._clock() - self._last_alive
            if silent > self.session_timeout_s:
                self._session_expired(silent)
                expired = self._open
                self._close_session(f"watchdog: quiet for {silent:.4f} s")
                self._expired = expired

    def _close_session(self, reason: str) -> None:
        self._event("session_closed", f"session {self.session}: {reason}")
        self._session_closing(reason)
        self.session = P.NO_SESSION
        self._open = None
        self._expired = None
        self._hello_reply = None
        self._last = None

    def _clear_session(self) -> None:
        """Forget the session without events (boot)."""
        self.session = P.NO_SESSION
        self._open = self._expired = None
        self._last_seq = 0
        self._hello_reply = None
        self._last = None

    # ---- helpers
    def events(self) -> list[Event]:
        """Copy of the event log, oldest first."""
        with self._lock:
            return list(self._events)

    def _error(self, code: P.ErrorCode, msg_id: int) -> P.Error:
        return P.Error(int(code), int(msg_id), self.boot_id)

    def _ack(self, msg_id: int) -> P.Ack:
        return P.Ack(int(msg_id), self.boot_id)

    def _event(self, kind: str, detail: str = "", t: float | None = None) -> None:
        self._events.append(Event(self._clock() if t is None else t, kind, detail))
        log.debug("%s %s: %s", type(self).__name__, kind, detail)

    # ---- hooks
    def _handlers(self) -> dict[int, Callable[[P.Message], P.Message]]:
        raise NotImplementedError

    def _hello_seen(self) -> None:
        pass

    def _session_expired(self, silent: float) -> None:
        """The watchdog is closing a quiet session (the pump vents here)."""

    def _session_closing(self, reason: str) -> None:
        """The session ends (watchdog, BYE, re-HELLO, VENT from outside)."""

    def _vent_request(self, reason: str) -> None:
        """A VENT from outside the session (``vent_from_anyone``): the pump vents here."""

    def fail(self, detail: str) -> None:
        """An exception escaped the device code: record it (the pump also vents and latches)."""
        with self._lock:
            self._event("alarm", f"INTERNAL: {detail}")

    def _u_max(self) -> float:
        return 0.0

    def _slew(self) -> float:
        return 0.0
