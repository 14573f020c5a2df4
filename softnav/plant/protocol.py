"""Pure encode/decode of the pump and tracker link, protocol version 3: frames, CRC, session MACs, messages.

No I/O happens here: every function maps bytes to values or values to bytes,
so the whole module can be fuzzed (see ``tests/property``) and cross-tested
against the reference C codec in ``firmware/``. ``docs/protocol.md`` is the
specification (message tables to the bit, state machine, timing, test vectors);
the frame:

======  ======  ===================================================
offset  size    field
======  ======  ===================================================
0       1       start byte ``0xA5``
1       1       payload length ``n`` (0..255, bounded by the parser)
2       1       device address (``0x01`` pump, ``0x02`` tracker)
3       2       session id, u16 little-endian (0: none, in HELLO)
5       4       sequence number, u32 little-endian
9       1       message id
10      n       payload (little-endian integers, fixed point)
10+n    8       tag: BLAKE2s-64 MAC over bytes ``1 .. 9+n`` under the session key (zeros outside a session)
18+n    2       CRC-16/MODBUS over bytes ``1 .. 17+n``, low byte first
======  ======  ===================================================

Sessions (version 3): the host's HELLO carries a 128-bit secret ``host_key`` drawn from
the operating system's random source; the HELLO_REPLY carries the session id and a
64-bit ``device_nonce`` from the device's. Both sides derive the session key
``session_key(host_key, device_nonce, session, boot_id, addr)`` (BLAKE2s-128 keyed
with ``host_key``); every later frame of the session, both ways, carries the MAC of
its bytes under that key. The device never sends ``host_key`` or the key.

Wire units (versions 2 and 3; no floating point on the wire, so an MCU without an FPU
handles every field with integer arithmetic, and two implementations agree bit
for bit): pressure i32 in Pa (1 Pa = 0.001 kPa), volume i32 in nL (0.001 mm^3),
position i32 in um, unit vector components i32 in Q2.30 (2**-30), rates u32 in
Pa/s, durations u32 in us, tracker time u64 in us. A physical value ``x`` is
put on the wire as ``floor(x * scale + 0.5)`` clamped to the field's range;
the most negative value of a signed field (and all ones in a u64 time) means
"no valid reading" and decodes to NaN (a failed sensor can still be reported).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import secrets
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = [
    "CRC_SIZE",
    "FRAME_OVERHEAD",
    "HEADER_SIZE",
    "HOST_KEY_SIZE",
    "INVALID_I32",
    "INVALID_U64",
    "KEY_SIZE",
    "MAX_CHAMBERS",
    "MAX_PAYLOAD",
    "MESSAGE_TYPES",
    "NL_PER_MM3",
    "NO_SESSION",
    "NO_TAG",
    "PA_PER_KPA",
    "PROTOCOL_VERSION",
    "PUMP_ADDRESS",
    "Q30",
    "REPLY_TO",
    "START_BYTE",
    "TAG_SIZE",
    "TARE_SETTLE_S",
    "TARE_WINDOW_S",
    "TRACKER_ADDRESS",
    "UM_PER_MM",
    "US_PER_S",
    "Ack",
    "Arm",
    "Bye",
    "DeviceKind",
    "Error",
    "ErrorCode",
    "FaultCode",
    "Frame",
    "FrameParser",
    "GetPose",
    "GetState",
    "Heartbeat",
    "Hello",
    "HelloReply",
    "HostSession",
    "Message",
    "MsgId",
    "Pose",
    "ProtocolError",
    "ResetFault",
    "SetPressure",
    "State",
    "Tare",
    "Vent",
    "crc16_modbus",
    "decode_frame",
    "decode_message",
    "encode_frame",
    "encode_message",
    "frame_tag",
    "from_fixed",
    "make_frame",
    "new_host_key",
    "reply_payload_bound",
    "request_payload_bound",
    "session_key",
    "sign",
    "to_fixed",
    "verify",
    "wire_fields",
]

PROTOCOL_VERSION = 3
START_BYTE = 0xA5
HEADER_SIZE = 10  # start, length, address, session (u16), seq (u32), msg id
TAG_SIZE = 8  # BLAKE2s-64 MAC of the frame under the session key
KEY_SIZE = 16  # the session key (BLAKE2s-128)
HOST_KEY_SIZE = 16  # the host's secret in HELLO
NO_TAG = bytes(TAG_SIZE)  # the tag of a frame outside a session
CRC_SIZE = 2
FRAME_OVERHEAD = HEADER_SIZE + TAG_SIZE + CRC_SIZE
MAX_PAYLOAD = 255  # the length field is one byte
MAX_CHAMBERS = 8  # keeps a STATE payload (7 + 12 n bytes) below MAX_PAYLOAD

PUMP_ADDRESS = 0x01
TRACKER_ADDRESS = 0x02
NO_SESSION = 0  # the session field of a HELLO (and of any frame outside a session)

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
INVALID_I32 = INT32_MIN  # "no valid reading" in a signed field: decodes to NaN
INVALID_U64 = 2**64 - 1  # "no valid reading" in the u64 tracker time

# scales: wire integer = floor(physical * scale + 0.5)
PA_PER_KPA = 1000.0
NL_PER_MM3 = 1000.0
UM_PER_MM = 1000.0
Q30 = float(2**30)
US_PER_S = 1_000_000.0

_HEADER = struct.Struct("<BBBHIB")

#: TARE's settle criterion (docs/protocol.md, section 6): the pump disarmed, no fault, and
#: vented continuously for at least TARE_SETTLE_S; the zero is the mean reading of the last
#: TARE_WINDOW_S
TARE_SETTLE_S = 0.25
TARE_WINDOW_S = 0.1


class MsgId(enum.IntEnum):
    """Message identifiers. Requests are < 0x80, replies >= 0x80."""

    HELLO = 0x01
    ARM = 0x02
    VENT = 0x03
    SET_PRESSURE = 0x04
    HEARTBEAT = 0x05
    GET_STATE = 0x06
    GET_POSE = 0x07
    RESET_FAULT = 0x08
    BYE = 0x09
    TARE = 0x0A
    ACK = 0x80
    HELLO_REPLY = 0x81
    STATE = 0x86
    POSE = 0x87
    ERROR = 0xFF


class DeviceKind(enum.IntEnum):
    """What answered a HELLO."""

    PUMP = 1
    TRACKER = 2


class ErrorCode(enum.IntEnum):
    """Codes of an ERROR reply: why a request was refused (state unchanged)."""

    UNKNOWN_MESSAGE = 1
    BAD_PAYLOAD = 2
    OUT_OF_RANGE = 3
    NOT_ARMED = 4
    FAULT_LATCHED = 5
    NO_SESSION = 6  # the request's session id is not the open session: HELLO first
    VERSION_MISMATCH = 7
    BUSY = 8  # HELLO while another host's session is alive
    FAULT_MISMATCH = 9  # RESET_FAULT names a fault that is not the latched one
    INTERNAL = 10  # the device failed handling the request (vented, INTERNAL latched)
    STALE = 11  # authentic, but its sequence number is not above the session's last one (a replay)
    NOT_SETTLED = 12  # TARE while armed, or vented for less than the settle time
    HELLO_REQUIRED = 6  # version 1 name of NO_SESSION


class FaultCode(enum.IntEnum):
    """Latched device faults (each one vents and disarms the pump)."""

    NONE = 0
    OVERPRESSURE = 1
    SENSOR = 2  # non-finite (invalid) pressure reading
    WATCHDOG = 3  # the session went quiet while armed
    SENSOR_PV = 4  # reading inconsistent with the piston volume through the P-V curve
    INTERNAL = 5  # an exception (firmware: a trap or assertion) in the device loop


class ProtocolError(ValueError):
    """A payload or frame that does not decode."""


# --------------------------------------------------------------------------- CRC


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS (reflected poly 0xA001, init 0xFFFF, no final xor).

    Parameters
    ----------
    data : bytes-like
        Bytes to checksum.
    crc : int
        Running value, to continue a checksum over several chunks.

    Returns
    -------
    crc : int
        16-bit checksum; ``crc16_modbus(b"123456789") == 0x4B37``.
    """
    table = _CRC_TABLE
    for byte in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


# ------------------------------------------------------------------ fixed point


def to_fixed(x: float, scale: float, lo: int = INT32_MIN + 1, hi: int = INT32_MAX, invalid: int = INVALID_I32) -> int:
    """Wire integer of a physical value: ``floor(x * scale + 0.5)`` clamped to ``[lo, hi]``; NaN -> ``invalid``."""
    x = float(x)
    if math.isnan(x):
        return invalid
    v = x * scale + 0.5  # may overflow to +-inf for huge x: clamped below
    if v >= hi:
        return hi
    if v <= lo:
        return lo
    return int(min(max(math.floor(v), lo), hi))


def from_fixed(q: int, scale: float, invalid: int = INVALID_I32) -> float:
    """Physical value of a wire integer (``invalid`` -> NaN)."""
    return math.nan if q == invalid else q / scale


def _fixed_vec(values: np.ndarray, scale: float) -> list[int]:
    return [to_fixed(v, scale) for v in values]


def _float_vec(ints, scale: float) -> np.ndarray:
    return _as_vector([from_fixed(q, scale) for q in ints], "values")


# ------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """One framed message: address, session id, sequence number, message id, raw payload and tag.

    ``tag`` is the frame's MAC under its session's key (:func:`sign`), or :data:`NO_TAG`
    (eight zero bytes) for a frame outside a session.
    """

    addr: int
    seq: int
    msg_id: int
    payload: bytes = b""
    session: int = NO_SESSION
    tag: bytes = NO_TAG

    def __post_init__(self) -> None:
        for name, value, top in (
            ("addr", self.addr, 0xFF),
            ("seq", self.seq, 0xFFFFFFFF),
            ("msg_id", self.msg_id, 0xFF),
            ("session", self.session, 0xFFFF),
        ):
            if not 0 <= int(value) <= top:
                raise ValueError(f"Frame.{name} must be in [0, {top}], got {value}")
        if len(self.payload) > MAX_PAYLOAD:
            raise ValueError(f"payload is {len(self.payload)} bytes, at most {MAX_PAYLOAD}")
        if len(self.tag) != TAG_SIZE:
            raise ValueError(f"tag must be {TAG_SIZE} bytes, got {len(self.tag)}")
        object.__setattr__(self, "payload", bytes(self.payload))
        object.__setattr__(self, "tag", bytes(self.tag))

    def message(self) -> "Message":
        """Decode the payload into its typed message (raises ProtocolError)."""
        return decode_message(self.msg_id, self.payload)


def _authenticated_bytes(frame: Frame) -> bytes:
    """Bytes ``1 .. 9+n`` of the frame (length to last payload byte): what the tag covers."""
    head = _HEADER.pack(START_BYTE, len(frame.payload), frame.addr, frame.session, frame.seq, frame.msg_id)
    return head[1:] + frame.payload


def encode_frame(frame: Frame) -> bytes:
    """Bytes on the wire for one frame (header, payload, tag, CRC low byte first)."""
    body = bytes([START_BYTE]) + _authenticated_bytes(frame) + frame.tag
    return body + struct.pack("<H", crc16_modbus(body[1:]))


def decode_frame(data: bytes, max_payload: int = MAX_PAYLOAD) -> Frame:
    """Decode exactly one complete frame; raise ProtocolError otherwise."""
    frames = FrameParser(max_payload).feed(data)
    if len(frames) != 1 or len(encode_frame(frames[0])) != len(data):
        raise ProtocolError("data is not exactly one valid frame")
    return frames[0]


# --------------------------------------------------------------- session MACs


def frame_tag(frame: Frame, key: bytes) -> bytes:
    """The frame's MAC: BLAKE2s with an 8-byte digest, keyed with ``key``, over bytes ``1 .. 9+n``."""
    return hashlib.blake2s(_authenticated_bytes(frame), digest_size=TAG_SIZE, key=key).digest()


def sign(frame: Frame, key: bytes | None) -> Frame:
    """``frame`` with its tag under ``key`` (None: :data:`NO_TAG`, a frame outside a session)."""
    tag = NO_TAG if key is None else frame_tag(frame, key)
    return Frame(frame.addr, frame.seq, frame.msg_id, frame.payload, frame.session, tag)


def verify(frame: Frame, key: bytes | None) -> bool:
    """Whether ``frame`` carries the tag of ``key`` (constant-time compare; None: never)."""
    return key is not None and hmac.compare_digest(frame.tag, frame_tag(frame, key))


def session_key(host_key: bytes, device_nonce: int, session: int, boot_id: int, addr: int) -> bytes:
    """The key of one session: BLAKE2s-128 keyed with the host's secret over what the device chose.

    Parameters
    ----------
    host_key : (16,) bytes
        The host's secret from its HELLO (never sent by the device).
    device_nonce : int
        u64 the device drew for this session (HELLO_REPLY).
    session, boot_id, addr : int
        The session id, the device's boot id and its address.
    """
    if len(host_key) != HOST_KEY_SIZE:
        raise ValueError(f"host_key must be {HOST_KEY_SIZE} bytes, got {len(host_key)}")
    data = b"softnav3" + struct.pack("<QHIB", device_nonce, session, boot_id, addr)
    return hashlib.blake2s(data, digest_size=KEY_SIZE, key=host_key).digest()


def new_host_key() -> bytes:
    """A host secret for one HELLO, from the operating system's random source."""
    return secrets.token_bytes(HOST_KEY_SIZE)


@dataclass
class ParserStats:
    """Counters of what a FrameParser threw away."""

    frames: int = 0
    garbage_bytes: int = 0
    bad_length: int = 0
    bad_crc: int = 0
    truncated: int = 0


class FrameParser:
    """Incremental frame parser that resynchronises on the start byte.

    Feed it any chunking of a byte stream; it returns each valid frame once.
    A candidate frame whose length exceeds ``max_payload`` or whose CRC fails
    costs one byte: the parser drops its start byte and rescans, so a valid
    frame that follows garbage, a truncated frame or a corrupted one is found.
    ``firmware/softnav_proto.c`` implements the same rule without allocation.

    Parameters
    ----------
    max_payload : int
        Longest payload accepted (<= 255). A tight bound (the longest message
        this side expects) bounds the bytes a corrupted length can swallow.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= MAX_PAYLOAD:
            raise ValueError(f"max_payload must be in [0, {MAX_PAYLOAD}], got {max_payload}")
        self.max_payload = max_payload
        self.stats = ParserStats()
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a candidate frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop any partial frame (e.g. before a retry)."""
        self.stats.garbage_bytes += len(self._buf)
        self._buf.clear()

    def flush(self) -> list[Frame]:
        """Treat the held bytes as the end of the stream and return the frames in them.

        A candidate frame still waiting for bytes is declared truncated: its
        start byte is dropped and the rest rescanned, so a valid frame hidden
        behind a corrupted length is recovered. Call it after an idle gap on
        the line (no byte for longer than a frame takes to arrive).
        """
        frames = self.feed(b"")
        while self._buf:
            self._skip("truncated")
            frames += self.feed(b"")
        return frames

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Append bytes and return every frame completed by them, in order."""
        self._buf += data
        frames: list[Frame] = []
        while True:
            status, frame = self._next()
            if status == "need":
                return frames
            if frame is not None:
                frames.append(frame)

    def _next(self) -> tuple[str, Frame | None]:
        buf = self._buf
        start = buf.find(START_BYTE)
        if start < 0:
            self.stats.garbage_bytes += len(buf)
            buf.clear()
            return "need", None
        if start:
            self.stats.garbage_bytes += start
            del buf[:start]
        if len(buf) < 2:
            return "need", None
        length = buf[1]
        if length > self.max_payload:
            return self._skip("bad_length")
        total = FRAME_OVERHEAD + length
        if len(buf) < total:
            return "need", None
        crc = buf[total - 2] | (buf[total - 1] << 8)
        if crc16_modbus(memoryview(buf)[1 : total - 2]) != crc:
            return self._skip("bad_crc")
        _, _, addr, session, seq, msg_id = _HEADER.unpack_from(buf)
        end = HEADER_SIZE + length
        frame = Frame(addr, seq, msg_id, bytes(buf[HEADER_SIZE:end]), session, bytes(buf[end : end + TAG_SIZE]))
        del buf[:total]
        self.stats.frames += 1
        return "frame", frame

    def _skip(self, counter: str) -> tuple[str, None]:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self.stats.garbage_bytes += 1
        del self._buf[:1]
        return "skip", None


# ----------------------------------------------------------------------- messages


def _as_vector(values, name: str, size: int | None = None) -> np.ndarray:
    arr = np.array(values, dtype=np.float64, copy=True).reshape(-1)
    if size is not None and arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {np.shape(values)}")
    arr.flags.writeable = False
    return arr


def _unpack(fmt: struct.Struct, payload: bytes, name: str) -> tuple:
    if len(payload) != fmt.size:
        raise ProtocolError(f"{name} payload must be {fmt.size} bytes, got {len(payload)}")
    return fmt.unpack(payload)


def _eq(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


@dataclass(frozen=True, eq=False)
class Message:
    """Base of the typed messages; ``pack``/``unpack`` map to the payload bytes.

    Physical fields are floats in host units (kPa, mm^3, mm, s); ``pack`` puts them
    on the wire in fixed point, so ``unpack(pack(m))`` equals ``m`` to within half a
    wire unit (exactly, for values that are already multiples of it).
    """

    MSG_ID: ClassVar[int]

    def pack(self) -> bytes:
        """The payload bytes (little-endian, fixed point); empty for a message without fields."""
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> "Message":
        """The message of ``payload`` (inverse of :meth:`pack`); ProtocolError if it does not decode."""
        if payload:
            raise ProtocolError(f"{cls.__name__} carries no payload, got {len(payload)} bytes")
        return cls()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_eq(getattr(self, k), getattr(other, k)) for k in self.__dataclass_fields__)

    __hash__ = None  # type: ignore[assignment]  # unhashable by design; typeshed types object.__hash__ as a method


@dataclass(frozen=True, eq=False)
class Hello(Message):
    """Host greeting: protocol version, a nonce echoed in HELLO_REPLY and the host's secret.

    The nonce (public: the device echoes it) tells a host its own HELLO_REPLY from
    another host's. ``host_key`` (16 bytes from the OS random source, :func:`new_host_key`)
    keys the session key together with the device's nonce; the device never sends it.
    """

    MSG_ID: ClassVar[int] = MsgId.HELLO
    version: int = PROTOCOL_VERSION
    nonce: int = 0
    host_key: bytes = bytes(HOST_KEY_SIZE)
    _FMT: ClassVar[struct.Struct] = struct.Struct(f"<BI{HOST_KEY_SIZE}s")

    def __post_init__(self) -> None:
        if len(self.host_key) != HOST_KEY_SIZE:
            raise ValueError(f"host_key must be {HOST_KEY_SIZE} bytes, got {len(self.host_key)}")
        object.__setattr__(self, "host_key", bytes(self.host_key))

    def pack(self) -> bytes:
        """u8 version, u32 nonce, the 16-byte host key."""
        return self._FMT.pack(self.version, self.nonce, self.host_key)

    @classmethod
    def unpack(cls, payload: bytes) -> "Hello":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 21 bytes."""
        return cls(*_unpack(cls._FMT, payload, cls.__name__))


@dataclass(frozen=True, eq=False)
class HelloReply(Message):
    """Device identity and the session it opened.

    Attributes
    ----------
    version, kind, n_chambers : int
    session : int
        The new session id (non-zero, u16); every later request carries it.
    boot_id : int
        u32 drawn at power-up.
    nonce : int
        The HELLO's nonce, echoed.
    u_max_kpa : float
        Largest setpoint accepted (wire: i32 Pa; 0 for a tracker).
    slew_kpa_s : float
        Device-side slew limit of the setpoints (wire: u32 Pa/s; 0 for a tracker).
    watchdog_s : float
        A session with no liveness message for this long is closed (wire: u32 us).
    device_nonce : int
        u64 the device drew for this session from its random source (keys the session key).
    """

    MSG_ID: ClassVar[int] = MsgId.HELLO_REPLY
    version: int
    kind: int
    n_chambers: int
    session: int
    boot_id: int
    nonce: int
    u_max_kpa: float
    slew_kpa_s: float
    watchdog_s: float
    device_nonce: int = 0
    _FMT: ClassVar[struct.Struct] = struct.Struct("<BBBHIIiIIQ")

    def __post_init__(self) -> None:
        for name in ("u_max_kpa", "slew_kpa_s", "watchdog_s"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def pack(self) -> bytes:
        """The fields in class order; u_max as i32 Pa, slew as u32 Pa/s, watchdog as u32 us."""
        u32 = {"lo": 0, "hi": 2**32 - 1, "invalid": 0}
        return self._FMT.pack(
            self.version,
            self.kind,
            self.n_chambers,
            self.session,
            self.boot_id,
            self.nonce,
            to_fixed(self.u_max_kpa, PA_PER_KPA),
            to_fixed(self.slew_kpa_s, PA_PER_KPA, **u32),
            to_fixed(self.watchdog_s, US_PER_S, **u32),
            self.device_nonce,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> "HelloReply":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 33 bytes."""
        v, kind, n, session, boot, nonce, u_max, slew, wd, dn = _unpack(cls._FMT, payload, cls.__name__)
        u_max_kpa = from_fixed(u_max, PA_PER_KPA)
        return cls(v, kind, n, session, boot, nonce, u_max_kpa, slew / PA_PER_KPA, wd / US_PER_S, dn)


@dataclass(frozen=True, eq=False)
class Arm(Message):
    """Enable actuation at 0 kPa (refused while a fault is latched: RESET_FAULT first)."""

    MSG_ID: ClassVar[int] = MsgId.ARM


@dataclass(frozen=True, eq=False)
class Vent(Message):
    """Disarm and vent every chamber to 0 kPa."""

    MSG_ID: ClassVar[int] = MsgId.VENT


@dataclass(frozen=True, eq=False)
class Heartbeat(Message):
    """Host liveness; keeps the session (and the pump watchdog) alive."""

    MSG_ID: ClassVar[int] = MsgId.HEARTBEAT


@dataclass(frozen=True, eq=False)
class GetState(Message):
    """Request a STATE reply."""

    MSG_ID: ClassVar[int] = MsgId.GET_STATE


@dataclass(frozen=True, eq=False)
class GetPose(Message):
    """Request a POSE reply from the tracker."""

    MSG_ID: ClassVar[int] = MsgId.GET_POSE


@dataclass(frozen=True, eq=False)
class Bye(Message):
    """End the session: the pump vents and disarms, the session id is released."""

    MSG_ID: ClassVar[int] = MsgId.BYE


@dataclass(frozen=True, eq=False)
class Tare(Message):
    """Zero the pump's pressure sensors at atmosphere (refused unless vented and settled)."""

    MSG_ID: ClassVar[int] = MsgId.TARE


@dataclass(frozen=True, eq=False)
class ResetFault(Message):
    """Clear the latched fault ``fault`` (refused with FAULT_MISMATCH if another is latched)."""

    MSG_ID: ClassVar[int] = MsgId.RESET_FAULT
    fault: int
    _FMT: ClassVar[struct.Struct] = struct.Struct("<B")

    def pack(self) -> bytes:
        """u8 fault code."""
        return self._FMT.pack(self.fault)

    @classmethod
    def unpack(cls, payload: bytes) -> "ResetFault":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 1 byte."""
        return cls(*_unpack(cls._FMT, payload, cls.__name__))


@dataclass(frozen=True, eq=False)
class SetPressure(Message):
    """Absolute chamber pressure setpoints.

    Attributes
    ----------
    setpoints_kpa : (n,) float
        One i32 (Pa) per chamber on the wire (n = payload length / 4). NaN goes out
        as the invalid value, which the device refuses (OUT_OF_RANGE).
    """

    MSG_ID: ClassVar[int] = MsgId.SET_PRESSURE
    setpoints_kpa: np.ndarray

    def __post_init__(self) -> None:
        arr = _as_vector(self.setpoints_kpa, "setpoints_kpa")
        if not 1 <= arr.size <= MAX_CHAMBERS:
            raise ValueError(f"setpoints_kpa must have 1..{MAX_CHAMBERS} values, got {arr.size}")
        object.__setattr__(self, "setpoints_kpa", arr)

    def pack(self) -> bytes:
        """One i32 (Pa) per chamber."""
        return struct.pack(f"<{self.setpoints_kpa.size}i", *_fixed_vec(self.setpoints_kpa, PA_PER_KPA))

    @classmethod
    def unpack(cls, payload: bytes) -> "SetPressure":
        """Inverse of :meth:`pack`; ProtocolError unless 1..MAX_CHAMBERS whole i32."""
        n, rest = divmod(len(payload), 4)
        if rest or not 1 <= n <= MAX_CHAMBERS:
            raise ProtocolError(
                f"SetPressure payload must be 4..{4 * MAX_CHAMBERS} bytes in steps of 4, got {len(payload)}"
            )
        return cls(_float_vec(struct.unpack(f"<{n}i", payload), PA_PER_KPA))


@dataclass(frozen=True, eq=False)
class State(Message):
    """Pump state.

    Attributes
    ----------
    boot_id : int
        u32 drawn at boot.
    armed : bool
    fault : int
        A FaultCode; non-zero while latched.
    measured_kpa, setpoints_kpa : (n,) float
        Measured chamber pressures and the host's active setpoints (wire: i32 Pa).
    volumes_mm3 : (n,) float
        Displaced piston volumes (wire: i32 nL).
    """

    MSG_ID: ClassVar[int] = MsgId.STATE
    boot_id: int
    armed: bool
    fault: int
    measured_kpa: np.ndarray
    setpoints_kpa: np.ndarray
    volumes_mm3: np.ndarray
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBBI")

    def __post_init__(self) -> None:
        n = np.size(self.measured_kpa)
        if not 1 <= n <= MAX_CHAMBERS:
            raise ValueError(f"State needs 1..{MAX_CHAMBERS} chambers, got {n}")
        for name in ("measured_kpa", "setpoints_kpa", "volumes_mm3"):
            object.__setattr__(self, name, _as_vector(getattr(self, name), name, n))
        object.__setattr__(self, "armed", bool(self.armed))

    @property
    def n_chambers(self) -> int:
        """Number of chambers n."""
        return int(self.measured_kpa.size)

    def pack(self) -> bytes:
        """u8 n, u8 armed, u8 fault, u32 boot id; then n i32 measured (Pa), n setpoints (Pa), n volumes (nL)."""
        n = self.n_chambers
        head = self._HEAD.pack(n, int(self.armed), self.fault, self.boot_id)
        ints = (
            _fixed_vec(self.measured_kpa, PA_PER_KPA)
            + _fixed_vec(self.setpoints_kpa, PA_PER_KPA)
            + _fixed_vec(self.volumes_mm3, NL_PER_MM3)
        )
        return head + struct.pack(f"<{3 * n}i", *ints)

    @classmethod
    def unpack(cls, payload: bytes) -> "State":
        """Inverse of :meth:`pack`; ProtocolError if the length does not fit n or armed > 1."""
        head = cls._HEAD
        if len(payload) < head.size:
            raise ProtocolError(f"State payload too short: {len(payload)} bytes")
        n, armed, fault, boot_id = head.unpack_from(payload)
        if not 1 <= n <= MAX_CHAMBERS or len(payload) != head.size + 12 * n or armed > 1:
            raise ProtocolError(f"State payload of {len(payload)} bytes does not fit n={n}")
        q = struct.unpack_from(f"<{3 * n}i", payload, head.size)
        return cls(
            boot_id,
            bool(armed),
            fault,
            _float_vec(q[:n], PA_PER_KPA),
            _float_vec(q[n : 2 * n], PA_PER_KPA),
            _float_vec(q[2 * n :], NL_PER_MM3),
        )


@dataclass(frozen=True, eq=False)
class Pose(Message):
    """Tracker reading.

    Attributes
    ----------
    position_mm : (3,) float
        Tip position (wire: i32 um).
    axis : (3,) float
        Tip axis direction, unit vector as measured (wire: i32 Q2.30).
    t_s : float
        Tracker clock at the reading, seconds (wire: u64 us; ``timestamp_s`` is an alias).
    """

    MSG_ID: ClassVar[int] = MsgId.POSE
    position_mm: np.ndarray
    axis: np.ndarray
    t_s: float
    _FMT: ClassVar[struct.Struct] = struct.Struct("<Q3i3i")

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_mm", _as_vector(self.position_mm, "position_mm", 3))
        object.__setattr__(self, "axis", _as_vector(self.axis, "axis", 3))
        object.__setattr__(self, "t_s", float(self.t_s))

    @property
    def timestamp_s(self) -> float:
        """The version 1 name of ``t_s``."""
        return self.t_s

    def pack(self) -> bytes:
        """u64 time (us), 3 i32 position (um), 3 i32 axis (Q2.30)."""
        t = to_fixed(self.t_s, US_PER_S, lo=0, hi=INVALID_U64 - 1, invalid=INVALID_U64)
        return self._FMT.pack(t, *_fixed_vec(self.position_mm, UM_PER_MM), *_fixed_vec(self.axis, Q30))

    @classmethod
    def unpack(cls, payload: bytes) -> "Pose":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 32 bytes."""
        t, *q = _unpack(cls._FMT, payload, cls.__name__)
        return cls(_float_vec(q[:3], UM_PER_MM), _float_vec(q[3:], Q30), from_fixed(t, US_PER_S, INVALID_U64))


@dataclass(frozen=True, eq=False)
class Ack(Message):
    """Request accepted; echoes its message id and carries the device boot id."""

    MSG_ID: ClassVar[int] = MsgId.ACK
    msg_id: int
    boot_id: int
    _FMT: ClassVar[struct.Struct] = struct.Struct("<BI")

    def pack(self) -> bytes:
        """u8 message id, u32 boot id."""
        return self._FMT.pack(self.msg_id, self.boot_id)

    @classmethod
    def unpack(cls, payload: bytes) -> "Ack":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 5 bytes."""
        return cls(*_unpack(cls._FMT, payload, cls.__name__))


@dataclass(frozen=True, eq=False)
class Error(Message):
    """Request refused (device state unchanged): code, echoed message id, boot id."""

    MSG_ID: ClassVar[int] = MsgId.ERROR
    code: int
    msg_id: int
    boot_id: int
    _FMT: ClassVar[struct.Struct] = struct.Struct("<BBI")

    def pack(self) -> bytes:
        """u8 error code, u8 message id, u32 boot id."""
        return self._FMT.pack(self.code, self.msg_id, self.boot_id)

    @classmethod
    def unpack(cls, payload: bytes) -> "Error":
        """Inverse of :meth:`pack`; ProtocolError unless the payload is 6 bytes."""
        return cls(*_unpack(cls._FMT, payload, cls.__name__))


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.MSG_ID: cls
    for cls in (
        Hello,
        HelloReply,
        Arm,
        Vent,
        SetPressure,
        Heartbeat,
        GetState,
        State,
        GetPose,
        Pose,
        ResetFault,
        Bye,
        Tare,
        Ack,
        Error,
    )
}

#: The data reply each request expects (an ERROR may come instead of any of them).
REPLY_TO: dict[int, int] = {
    MsgId.HELLO: MsgId.HELLO_REPLY,
    MsgId.ARM: MsgId.ACK,
    MsgId.VENT: MsgId.ACK,
    MsgId.SET_PRESSURE: MsgId.ACK,
    MsgId.HEARTBEAT: MsgId.ACK,
    MsgId.GET_STATE: MsgId.STATE,
    MsgId.GET_POSE: MsgId.POSE,
    MsgId.RESET_FAULT: MsgId.ACK,
    MsgId.BYE: MsgId.ACK,
    MsgId.TARE: MsgId.ACK,
}


def wire_fields(msg_id: int, payload: bytes) -> tuple[int, ...]:
    """The payload's integer fields in wire order (docs/protocol.md), for cross-testing.

    Raises ProtocolError where ``decode_message`` would.
    """
    decode_message(msg_id, payload)  # same acceptance rule
    if msg_id == MsgId.SET_PRESSURE:
        return struct.unpack(f"<{len(payload) // 4}i", payload)
    if msg_id == MsgId.STATE:
        n = payload[0]
        return State._HEAD.unpack_from(payload) + struct.unpack_from(f"<{3 * n}i", payload, State._HEAD.size)
    if msg_id == MsgId.HELLO:
        version, nonce, host_key = Hello._FMT.unpack(payload)
        return (version, nonce, *host_key)  # the key as 16 u8
    fmt = getattr(MESSAGE_TYPES[msg_id], "_FMT", None)
    return () if fmt is None else fmt.unpack(payload)


def encode_message(message: Message) -> tuple[int, bytes]:
    """(message id, payload bytes) of a typed message."""
    payload = message.pack()
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"{type(message).__name__} payload of {len(payload)} bytes is too long")
    return message.MSG_ID, payload


def decode_message(msg_id: int, payload: bytes) -> Message:
    """Typed message from a message id and payload; ProtocolError if it does not decode."""
    cls = MESSAGE_TYPES.get(msg_id)
    if cls is None:
        raise ProtocolError(f"unknown message id 0x{msg_id:02X}")
    try:
        return cls.unpack(bytes(payload))
    except (struct.error, ValueError) as exc:
        if isinstance(exc, ProtocolError):
            raise
        raise ProtocolError(f"{cls.__name__}: {exc}") from exc


def make_frame(addr: int, seq: int, message: Message, session: int = NO_SESSION, key: bytes | None = None) -> Frame:
    """Frame carrying ``message`` to/from ``addr`` in ``session`` with sequence number ``seq``,
    signed with ``key`` (None: outside a session, :data:`NO_TAG`)."""
    msg_id, payload = encode_message(message)
    return sign(Frame(addr, seq, msg_id, payload, session), key)


def request_payload_bound(n_chambers: int) -> int:
    """Longest request payload a device with ``n_chambers`` accepts (SET_PRESSURE or HELLO)."""
    return max(4 * n_chambers, Hello._FMT.size)


def reply_payload_bound(n_chambers: int) -> int:
    """Longest reply payload from a device with ``n_chambers`` (STATE, POSE or HELLO_REPLY)."""
    return max(State._HEAD.size + 12 * n_chambers, Pose._FMT.size, HelloReply._FMT.size)


class HostSession:
    """The host's half of one session with one device: pure state, no I/O.

    Draws the HELLO's nonce and secret, derives the session key from the HELLO_REPLY,
    numbers and signs the requests and checks the tags of the replies. Sequence numbers
    rise by one per request (the device refuses one that is not above the last, STALE);
    the first is random below 2**31, so no session of a host wraps it.

    Parameters
    ----------
    addr : int
        The device's address.
    seq_start : int, optional
        First sequence number (default: random in [1, 2**31)).
    """

    def __init__(self, addr: int, seq_start: int | None = None) -> None:
        self.addr = int(addr)
        self.seq = (secrets.randbelow(2**31 - 1) + 1) if seq_start is None else int(seq_start)
        self.session = NO_SESSION
        self.key: bytes | None = None
        self._hello: Hello | None = None

    def next_seq(self) -> int:
        """The sequence number of the next request; the counter then rises by one (mod 2**32)."""
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return seq

    def hello(self) -> Frame:
        """A HELLO with a fresh nonce and secret; in an open session (the owner's re-HELLO) signed
        with its key, else outside any session."""
        self._hello = Hello(PROTOCOL_VERSION, secrets.randbelow(2**32 - 1) + 1, new_host_key())
        return make_frame(self.addr, self.next_seq(), self._hello, self.session, self.key)

    def reply_key(self, reply: "HelloReply") -> bytes:
        """The session key a HELLO_REPLY to the last :meth:`hello` implies."""
        if self._hello is None:
            raise ValueError("no HELLO sent")
        return session_key(self._hello.host_key, reply.device_nonce, reply.session, reply.boot_id, self.addr)

    def hello_matches(self, frame: Frame) -> bool:
        """Whether ``frame`` is an authentic HELLO_REPLY to the last :meth:`hello` (nonce and tag)."""
        if self._hello is None or frame.msg_id != MsgId.HELLO_REPLY:
            return False
        try:
            reply = HelloReply.unpack(frame.payload)
        except ProtocolError:
            return False
        return reply.nonce == self._hello.nonce and verify(frame, self.reply_key(reply))

    def open(self, reply: "HelloReply") -> None:
        """Take the session a (checked) HELLO_REPLY opened."""
        self.key = self.reply_key(reply)
        self.session = reply.session

    def close(self) -> None:
        """Forget the session and its key (no I/O: BYE is the caller's)."""
        self.session = NO_SESSION
        self.key = None

    def request(self, message: Message) -> Frame:
        """The next request frame of the session (signed; outside one: :data:`NO_TAG`)."""
        return make_frame(self.addr, self.next_seq(), message, self.session, self.key)
