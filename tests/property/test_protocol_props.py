"""Hypothesis: message round trips (fixed point to within half a wire unit), and the parser against any byte stream."""

from __future__ import annotations

import contextlib
import math
from dataclasses import replace

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.params import pump_params
from softnav.plant.pump import PumpDevice, PumpParams
from softnav.plant.robot import LinearPlant

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u64 = st.integers(0, 2**64 - 1)
key16 = st.binary(min_size=16, max_size=16)
tag8 = st.binary(min_size=8, max_size=8)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
chambers = st.integers(1, P.MAX_CHAMBERS)


def _pump_params(**kw) -> PumpParams:
    """The config's default pump parameters (softnav.plant.params), with ``kw`` replaced."""
    return replace(pump_params(Config.model_construct()), **kw)


def vec(n):
    return st.lists(any_float, min_size=n, max_size=n)


@st.composite
def states(draw):
    n = draw(chambers)
    return P.State(draw(u32), draw(st.booleans()), draw(u8), draw(vec(n)), draw(vec(n)), draw(vec(n)))


messages = st.one_of(
    st.builds(P.Hello, u8, u32, key16),
    st.builds(P.HelloReply, u8, u8, u8, u16, u32, u32, any_float, any_float, any_float, u64),
    st.just(P.Arm()),
    st.just(P.Vent()),
    st.just(P.Heartbeat()),
    st.just(P.GetState()),
    st.just(P.GetPose()),
    chambers.flatmap(lambda n: st.builds(P.SetPressure, vec(n))),
    states(),
    st.builds(P.Pose, vec(3), vec(3), any_float),
    st.builds(P.ResetFault, u8),
    st.just(P.Bye()),
    st.builds(P.Ack, u8, u32),
    st.builds(P.Error, u8, u8, u32),
)

frames = st.builds(
    lambda addr, seq, msg, session, tag: replace(P.make_frame(addr, seq, msg, session), tag=tag),
    u8,
    u32,
    messages,
    u16,
    tag8,
)


@given(st.binary(max_size=64), st.binary(max_size=64))
def test_crc_continues_across_chunks(a, b):
    assert P.crc16_modbus(a + b) == P.crc16_modbus(b, P.crc16_modbus(a))


I32 = (-(2**31) + 1, 2**31 - 1, "nan")  # integer range on the wire, what NaN decodes to
U32 = (0, 2**32 - 1, 0.0)
U64 = (0, 2**64 - 2, "nan")
# wire unit of each physical field (its scale's inverse) and its integer type
_UNITS = {
    "u_max_kpa": (P.PA_PER_KPA, I32),
    "slew_kpa_s": (P.PA_PER_KPA, U32),
    "watchdog_s": (P.US_PER_S, U32),
    "setpoints_kpa": (P.PA_PER_KPA, I32),
    "measured_kpa": (P.PA_PER_KPA, I32),
    "volumes_mm3": (P.NL_PER_MM3, I32),
    "position_mm": (P.UM_PER_MM, I32),
    "axis": (P.Q30, I32),
    "t_s": (P.US_PER_S, U64),
}


def _close_to(original, decoded, scale: float, kind) -> bool:
    """Within half a wire unit where representable, the range's end beyond it; NaN as the type says."""
    lo, hi, nan = kind
    for x, y in zip(np.atleast_1d(original), np.atleast_1d(decoded)):
        x, y = float(x), float(y)
        if math.isnan(x):
            ok = math.isnan(y) if nan == "nan" else y == nan
        elif x >= (hi - 0.5) / scale:
            ok = y == hi / scale
        elif x <= (lo - 0.5) / scale:
            ok = y == lo / scale
        else:
            ok = abs(x - y) <= 0.5 / scale * (1 + 1e-9) + 1e-15 * abs(x)
        if not ok:
            return False
    return True


@given(messages)
def test_message_round_trip(message):
    msg_id, payload = P.encode_message(message)
    decoded = P.decode_message(msg_id, payload)
    assert type(decoded) is type(message)
    assert decoded.pack() == payload  # the wire form is a fixed point of decode/encode
    for name in message.__dataclass_fields__:
        a, b = getattr(message, name), getattr(decoded, name)
        if name in _UNITS:
            assert _close_to(a, b, *_UNITS[name]), (name, a, b)
        else:
            assert a == b, name


@given(frames)
def test_frame_round_trip(frame):
    assert P.decode_frame(P.encode_frame(frame)) == frame


@given(st.integers(0, 255), st.binary(max_size=300))
def test_decode_message_raises_only_protocol_error(msg_id, payload):
    with contextlib.suppress(P.ProtocolError):
        P.decode_message(msg_id, payload)


def reference_parse(stream: bytes, max_payload: int) -> list[P.Frame]:
    """The parser's rule on a whole, finished stream: greedy, one byte at a time."""
    out, i = [], 0
    while i < len(stream):
        if stream[i] == P.START_BYTE and i + 1 < len(stream):
            n = stream[i + 1]
            end = i + P.FRAME_OVERHEAD + n
            if n <= max_payload and end <= len(stream):
                body = stream[i + 1 : end - 2]
                if P.crc16_modbus(body) == int.from_bytes(stream[end - 2 : end], "little"):
                    out.append(
                        P.Frame(
                            stream[i + 2],
                            int.from_bytes(stream[i + 5 : i + 9], "little"),
                            stream[i + 9],
                            bytes(stream[i + 10 : end - 10]),
                            int.from_bytes(stream[i + 3 : i + 5], "little"),
                            bytes(stream[end - 10 : end - 2]),
                        )
                    )
                    i = end
                    continue
        i += 1
    return out


def feed_in_pieces(stream: bytes, cuts: list[int], max_payload: int) -> list[P.Frame]:
    parser = P.FrameParser(max_payload)
    out, last = [], 0
    for cut in [*sorted(set(c % (len(stream) + 1) for c in cuts)), len(stream)]:
        out += parser.feed(stream[last:cut])
        last = cut
    return out + parser.flush()


def valid_frame_bytes():
    return frames.map(P.encode_frame)


def corrupted_frame_bytes():
    """A valid frame truncated, or with one bit flipped (never a valid frame itself)."""

    def damage(data, how, where, bit):
        where %= len(data)
        if how == "truncate":
            return data[: max(1, where)]
        flipped = bytearray(data)
        flipped[where] ^= 1 << bit
        return bytes(flipped)

    return st.builds(
        damage, valid_frame_bytes(), st.sampled_from(["truncate", "flip"]), st.integers(0, 10_000), st.integers(0, 7)
    )


garbage_no_start = st.binary(max_size=40).map(lambda b: b.replace(bytes([P.START_BYTE]), b"\x00"))


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.one_of(valid_frame_bytes(), st.binary(max_size=40), corrupted_frame_bytes()), max_size=12),
    st.lists(st.integers(0, 10_000), max_size=20),
    st.sampled_from([P.MAX_PAYLOAD, 64, 24]),
)
def test_parser_matches_reference_on_any_stream(pieces, cuts, max_payload):
    stream = b"".join(pieces)
    assert feed_in_pieces(stream, cuts, max_payload) == reference_parse(stream, max_payload)


# CRC-16 accepts a random candidate with probability 2**-16; derandomize keeps this exact
# test from failing on such a coincidence once in a few thousand runs.
@settings(max_examples=300, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(st.one_of(garbage_no_start, corrupted_frame_bytes()), frames), max_size=10),
    garbage_no_start,
    st.lists(st.integers(0, 10_000), max_size=20),
)
def test_parser_returns_exactly_the_valid_frames(pairs, tail, cuts):
    stream = b"".join(junk + P.encode_frame(frame) for junk, frame in pairs) + tail
    assert feed_in_pieces(stream, cuts, P.MAX_PAYLOAD) == [frame for _, frame in pairs]


@settings(max_examples=200)
@given(st.lists(st.lists(st.one_of(st.floats(-50, 200), any_float), min_size=3, max_size=3), max_size=30))
def test_device_never_accepts_a_setpoint_outside_limits(setpoints):
    pump = PumpDevice(3, 100.0, LinearPlant(), _pump_params(), clock=lambda: 0.0)
    host = P.HostSession(pump.address)
    host.open(pump.handle(host.hello()).message())
    pump.handle(host.request(P.Arm()))
    for u in setpoints:
        pump.handle(host.request(P.SetPressure(u)))
        pump.tick(0.01)
    history = pump.history()
    for values in (history.command_kpa, history.setpoint_kpa, history.pressure_kpa):
        assert np.all(np.isfinite(values)) and np.all(values >= 0) and np.all(values <= 100.0)


# a stray host: any frame but a VENT (honoured from anyone, the safe direction), in any
# session id (the owner's included) with any tag, changes nothing
@settings(max_examples=150)
@given(st.lists(st.tuples(st.one_of(u16, st.just(-1)), frames), max_size=25))
def test_frames_outside_the_session_never_change_the_pump(strays):
    pump = PumpDevice(3, 100.0, LinearPlant(), _pump_params(sensor_noise_kpa=0.0), clock=lambda: 0.0)
    host = P.HostSession(pump.address)
    host.open(pump.handle(host.hello()).message())
    owner = pump.session
    pump.handle(host.request(P.Arm()))
    pump.handle(host.request(P.SetPressure([10.0, 20.0, 30.0])))
    before = pump.snapshot()
    for session, frame in strays:
        if frame.msg_id == P.MsgId.VENT:
            continue
        session = owner if session < 0 else session  # -1: a guess at the owner's MAC
        reply = pump.handle(replace(frame, addr=pump.address, session=session))
        if reply is not None:
            assert reply.session == session and reply.tag == P.NO_TAG  # nothing signed for a stray
            message = reply.message()
            assert isinstance(message, P.Error) and message.code in (
                P.ErrorCode.NO_SESSION,
                P.ErrorCode.BUSY,
                P.ErrorCode.BAD_PAYLOAD,
                P.ErrorCode.VERSION_MISMATCH,
            )
    after = pump.snapshot()
    assert pump.session == owner and after.armed and after.fault == P.FaultCode.NONE
    np.testing.assert_array_equal(after.setpoints_kpa, before.setpoints_kpa)
    assert pump.history().command_kpa.tolist() == [[10.0, 20.0, 30.0]]
