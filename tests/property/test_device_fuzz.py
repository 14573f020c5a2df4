"""A bounded property-based fuzz of the Python pump firmware from inside a session.

Hypothesis draws sequences of frames that a host holding the session key could send: every
request id (known or not, 0x00..0x7F), payloads of any length up to the device's bound (the
wire encoding of typed messages, and raw bytes), sequence numbers rising, repeated
(a retry) or falling (a replay), all with a valid MAC, interleaved with device ticks and
injected sensor failures. Whatever comes, no decode error reaches INTERNAL (a payload that
does not decode is BAD_PAYLOAD, ERROR 2), no exception escapes ``handle``, and the device's
invariants hold after every step: the true pressure within [0, u_max], armed only with no
fault latched, the setpoints within the ceiling.
"""

from __future__ import annotations

import contextlib
import struct
from dataclasses import replace

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.params import pump_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant

U_MAX = 55.0
N = 3
BOUND = P.request_payload_bound(N)  # the device's parser passes no longer payload

#: payloads that decode for each request (so the fuzz reaches the state machine), and near misses
_I32 = st.integers(-(2**31), 2**31 - 1)
_KPA = st.one_of(st.floats(-10.0, 80.0), st.sampled_from([0.0, U_MAX, np.nan, np.inf, -np.inf]))
_SETPOINTS = st.lists(_KPA, min_size=1, max_size=P.MAX_CHAMBERS).map(lambda u: P.SetPressure(u).pack())
_RAW_I32 = st.lists(_I32, min_size=0, max_size=8).map(lambda q: struct.pack(f"<{len(q)}i", *q))
_PAYLOAD = st.one_of(
    st.just(b""),
    _SETPOINTS,
    _RAW_I32,
    st.integers(0, 255).map(lambda f: bytes([f])),  # RESET_FAULT's u8 (any code)
    st.binary(min_size=0, max_size=BOUND),
)
_MSG_ID = st.one_of(st.sampled_from([int(m) for m in P.MsgId if m < 0x80]), st.integers(0, 0x7F))
_SEQ_STEP = st.sampled_from([1, 1, 1, 1, 2, 0, -1, -5])  # mostly rising; a retry; replays

_STEP = st.one_of(
    st.tuples(st.just("frame"), _MSG_ID, _PAYLOAD, _SEQ_STEP),
    st.tuples(st.just("tick"), st.integers(1, 60)),
    st.tuples(st.just("sensor"), st.integers(0, N - 1), st.sampled_from([None, 0.0, 70.0, np.nan])),
)


class Clock:
    def __init__(self) -> None:
        self.t = 1.0

    def __call__(self) -> float:
        return self.t


def _session():
    clock = Clock()
    params = replace(pump_params(Config.model_construct()), watchdog_s=0.2, sensor_noise_kpa=0.0)
    pump = PumpDevice(N, U_MAX, LinearPlant(), params, clock=clock)
    host = P.HostSession(P.PUMP_ADDRESS)
    reply = pump.handle(host.hello())
    assert host.hello_matches(reply)
    host.open(reply.message())
    return pump, clock, host


def _check(pump: PumpDevice) -> None:
    state = pump.snapshot()
    true = pump.true_pressure()
    assert np.all(np.isfinite(true)) and np.all(true >= -1e-9) and np.all(true <= U_MAX + 1e-9), true
    assert not (state.armed and state.fault != P.FaultCode.NONE)
    assert np.all(state.setpoints_kpa <= pump.ceiling_kpa + 1e-9) and np.all(state.setpoints_kpa >= 0)
    if not state.armed:
        assert np.all(true == 0.0)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_STEP, min_size=1, max_size=40))
def test_in_session_frames_never_reach_internal(steps):
    pump, clock, host = _session()
    seq = host.seq
    for step in steps:
        if step[0] == "tick":
            for _ in range(step[1]):
                clock.t += 0.002
                pump.tick(0.002)
        elif step[0] == "sensor":
            pump.fail_sensor(step[1], step[2])
        else:
            _, msg_id, payload, seq_step = step
            seq = max(1, seq + seq_step)
            frame = P.sign(P.Frame(P.PUMP_ADDRESS, seq, msg_id, payload, host.session), host.key)
            reply = pump.handle(frame)
            assert reply is not None and reply.seq == frame.seq
            message = reply.message()  # the device's own reply always decodes
            if isinstance(message, P.Error):
                assert message.code != P.ErrorCode.INTERNAL, (msg_id, payload.hex(), message)
                if msg_id in P.MESSAGE_TYPES and not _decodes(msg_id, payload):
                    assert message.code in (P.ErrorCode.BAD_PAYLOAD, P.ErrorCode.STALE, P.ErrorCode.NO_SESSION)
        assert pump.fault != P.FaultCode.INTERNAL
        _check(pump)


def _decodes(msg_id: int, payload: bytes) -> bool:
    try:
        P.decode_message(msg_id, payload)
        return True
    except P.ProtocolError:
        return False


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x7F), st.binary(min_size=0, max_size=BOUND))
def test_any_request_payload_decodes_or_raises_protocol_error(msg_id, payload):
    """The decoder's only failure is ProtocolError (what the device turns into BAD_PAYLOAD)."""
    with contextlib.suppress(P.ProtocolError):
        P.decode_message(msg_id, payload)


def test_a_retry_after_a_latch_is_not_answered_from_the_cache():
    """A SET acknowledged, then a sensor fault latches (SENSOR) and vents: the host's retry of
    that SET (a lost ACK) gets ERROR 5 FAULT_LATCHED, not the cached ACK; a retried GET_STATE
    reads the state after the latch."""
    pump, clock, host = _session()
    assert isinstance(pump.handle(host.request(P.Arm())).message(), P.Ack)
    set_frame = host.request(P.SetPressure([30.0, 10.0, 20.0]))
    assert isinstance(pump.handle(set_frame).message(), P.Ack)
    assert isinstance(pump.handle(set_frame).message(), P.Ack)  # a retry before any fault: the same ACK
    pump.fail_sensor(0, float("nan"))
    clock.t += 0.002
    pump.tick(0.002)
    assert pump.fault == P.FaultCode.SENSOR and not pump.armed
    retry = pump.handle(set_frame).message()
    assert isinstance(retry, P.Error) and retry.code == P.ErrorCode.FAULT_LATCHED
    assert np.all(pump.snapshot().setpoints_kpa == 0) and np.all(pump.true_pressure() == 0)
    # a GET_STATE answered before a latch, retried after it: read again
    pump, clock, host = _session()
    assert isinstance(pump.handle(host.request(P.Arm())).message(), P.Ack)
    get = host.request(P.GetState())
    assert pump.handle(get).message().armed
    pump.fail_sensor(1, 70.0)  # reads above the trip
    clock.t += 0.002
    pump.tick(0.002)
    again = pump.handle(get).message()
    assert isinstance(again, P.State) and not again.armed and again.fault == P.FaultCode.OVERPRESSURE


class _Sink:
    """The device end of a line for the server's own parse-and-dispatch path: collects replies."""

    timeout = 0.001
    in_waiting = 0

    def __init__(self) -> None:
        self.out = bytearray()

    def read(self, size: int = 1) -> bytes:
        return b""

    def write(self, data: bytes) -> int:
        self.out += data
        return len(data)

    def reset_input_buffer(self) -> None:
        pass

    def close(self) -> None:
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.one_of(
            st.binary(min_size=1, max_size=64),  # line noise, with start bytes
            st.tuples(_MSG_ID, _PAYLOAD),  # a valid-MAC request
        ),
        min_size=1,
        max_size=30,
    ),
    st.integers(1, 40),
)
def test_the_servers_parse_and_dispatch_path_never_fails_the_device(chunks, chunk_size):
    """Line noise and in-session frames, cut into any chunks, through the server's parser and
    dispatcher: no exception reaches the server (no INTERNAL), every reply decodes."""
    from softnav.plant.server import DeviceServer

    pump, _, host = _session()
    sink = _Sink()
    server = DeviceServer(pump, sink)  # not started: its parse-and-dispatch path, driven here
    stream = bytearray()
    for chunk in chunks:
        if isinstance(chunk, bytes):
            stream += chunk
        else:
            frame = P.sign(P.Frame(P.PUMP_ADDRESS, host.next_seq(), chunk[0], chunk[1], host.session), host.key)
            stream += P.encode_frame(frame)
    for i in range(0, len(stream), chunk_size):
        server._dispatch(server.parser.feed(bytes(stream[i : i + chunk_size])))
    server._dispatch(server.parser.flush())
    assert server.stats.device_errors == 0 and pump.fault != P.FaultCode.INTERNAL
    replies = P.FrameParser(max_payload=P.reply_payload_bound(N)).feed(bytes(sink.out))
    assert len(replies) == server.stats.replies
    for reply in replies:
        message = reply.message()
        assert not (isinstance(message, P.Error) and message.code == P.ErrorCode.INTERNAL)
    _check(pump)
