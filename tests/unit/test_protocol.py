"""Protocol encode/decode, parser resync, device state machine and client rules."""

from __future__ import annotations

import math
import weakref
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.errors import SoftnavError
from softnav.plant import protocol as P
from softnav.plant.clients import (
    DeviceBusyError,
    DeviceRefusedError,
    DeviceResetError,
    LinkError,
    PumpClient,
    TrackerClient,
)
from softnav.plant.link import open_link
from softnav.plant.params import pump_params, tracker_params
from softnav.plant.pump import PV_PERSIST_S, PumpDevice, PumpParams
from softnav.plant.robot import LinearPlant, RobotPlant
from softnav.plant.tracker import TrackerDevice, TrackerParams

U_MAX = 100.0


def _pump_params(**kw) -> PumpParams:
    """The config's default pump parameters (softnav.plant.params), with ``kw`` replaced."""
    return replace(pump_params(Config.model_construct()), **kw)


def _tracker_params(**kw) -> TrackerParams:
    """The config's default tracker parameters (softnav.plant.params), with ``kw`` replaced."""
    return replace(tracker_params(Config.model_construct()), **kw)


EXAMPLES = [
    P.Hello(P.PROTOCOL_VERSION, 0x01020304, bytes(range(16))),
    P.HelloReply(3, int(P.DeviceKind.PUMP), 3, 0x1234, 0xDEADBEEF, 77, 120.5, 250.0, 0.2, 2**64 - 3),
    P.Arm(),
    P.Vent(),
    P.SetPressure([0.0, 12.5, 99.75]),
    P.Heartbeat(),
    P.GetState(),
    P.State(7, True, int(P.FaultCode.NONE), [1.0, 2.0, 3.0], [1.5, 2.5, 3.5], [4.0, 5.0, 6.0]),
    P.GetPose(),
    P.Pose([1.0, -2.0, 60.0], [0.0, 0.5, -0.75], 12.25),
    P.ResetFault(int(P.FaultCode.WATCHDOG)),
    P.Bye(),
    P.Tare(),
    P.Ack(int(P.MsgId.SET_PRESSURE), 42),
    P.Error(int(P.ErrorCode.OUT_OF_RANGE), int(P.MsgId.SET_PRESSURE), 42),
]


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


# ----------------------------------------------------------------------- CRC, frames


def test_crc_test_vector():
    assert P.crc16_modbus(b"123456789") == 0x4B37


def test_crc_empty_and_continuation():
    assert P.crc16_modbus(b"") == 0xFFFF
    assert P.crc16_modbus(b"6789", P.crc16_modbus(b"12345")) == 0x4B37


def test_frame_layout_golden():
    frame = P.Frame(P.PUMP_ADDRESS, 0x04030102, P.MsgId.HEARTBEAT, session=0xBEEF, tag=bytes(range(8)))
    data = P.encode_frame(frame)
    assert data[:10] == bytes([0xA5, 0x00, 0x01, 0xEF, 0xBE, 0x02, 0x01, 0x03, 0x04, 0x05])
    assert data[10:18] == bytes(range(8))  # the tag, after the (empty) payload
    crc = P.crc16_modbus(data[1:18])
    assert data[18:] == bytes([crc & 0xFF, crc >> 8])
    assert len(data) == P.FRAME_OVERHEAD == 20


@pytest.mark.parametrize(
    "x, scale, q",
    [
        (0.0005, 1000.0, 1),  # floor(x * scale + 0.5): halves round up
        (-0.0005, 1000.0, 0),
        (-0.0015, 1000.0, -1),
        (12.3456, 1000.0, 12346),
        (-0.75, 2.0**30, -805306368),
        (1.0, 2.0**30, 1073741824),
        (math.inf, 1000.0, 2**31 - 1),  # saturates
        (-math.inf, 1000.0, -(2**31) + 1),  # the most negative value is reserved
        (math.nan, 1000.0, -(2**31)),  # "no valid reading"
    ],
)
def test_fixed_point_rule(x, scale, q):
    assert P.to_fixed(x, scale) == q
    back = P.from_fixed(q, scale)
    assert math.isnan(back) if math.isnan(x) else (math.isinf(x) or abs(back - x) <= 0.5 / scale)


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_every_message(message):
    # every example value is a multiple of its wire unit, so the round trip is exact
    frame = P.make_frame(P.PUMP_ADDRESS, 513, message, session=0x4321)
    data = P.encode_frame(frame)
    assert P.decode_frame(data) == frame
    decoded = P.decode_frame(data).message()
    assert type(decoded) is type(message)
    assert decoded == message
    assert decoded.pack() == message.pack()


def test_every_message_type_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(P.MESSAGE_TYPES.values())


@pytest.mark.parametrize(
    "msg_id, payload",
    [
        (P.MsgId.HELLO, b""),
        (P.MsgId.HELLO, b"\x02"),
        (P.MsgId.HELLO, b"\x03" + b"\x00" * 4),  # a version 2 HELLO: no host key
        (P.MsgId.BYE, b"\x00" * 12),
        (P.MsgId.ARM, b"\x00"),
        (P.MsgId.SET_PRESSURE, b"\x00" * 7),
        (P.MsgId.SET_PRESSURE, b"\x00" * 36),
        (P.MsgId.SET_PRESSURE, b""),
        (P.MsgId.STATE, b"\x03" + b"\x00" * 10),
        (P.MsgId.STATE, b"\x01\x02" + b"\x00" * 17),
        (P.MsgId.POSE, b"\x00" * 31),
        (P.MsgId.RESET_FAULT, b""),
        (P.MsgId.ACK, b"\x00"),
        (0x42, b""),
    ],
)
def test_bad_payloads_raise_protocol_error(msg_id, payload):
    with pytest.raises(P.ProtocolError):
        P.decode_message(msg_id, payload)


def test_message_shapes_checked():
    with pytest.raises(ValueError, match="position_mm"):
        P.Pose([1.0, 2.0], [0.0, 0.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="setpoints_kpa"):
        P.SetPressure([])
    with pytest.raises(ValueError, match="seq"):
        P.Frame(1, 2**32, 1)
    with pytest.raises(ValueError, match="tag"):
        P.Frame(1, 1, 1, tag=b"\x00")


# -------------------------------------------------------------------------- parser


def _frames(n: int) -> list[P.Frame]:
    return [P.make_frame(P.PUMP_ADDRESS, i, EXAMPLES[i % len(EXAMPLES)]) for i in range(n)]


def test_parser_split_at_every_byte():
    frames = _frames(5)
    stream = b"".join(P.encode_frame(f) for f in frames)
    parser = P.FrameParser()
    out = []
    for i in range(len(stream)):
        out += parser.feed(stream[i : i + 1])
    assert out == frames
    assert parser.pending == 0


def test_parser_resyncs_after_garbage_bad_crc_and_truncation():
    good = _frames(3)
    corrupt = bytearray(P.encode_frame(good[0]))
    corrupt[-3] ^= 0x10
    truncated = P.encode_frame(good[1])[:-4]
    stream = (
        b"\x00\xff\xa5"
        + bytes(corrupt)
        + P.encode_frame(good[0])
        + truncated
        + P.encode_frame(good[1])
        + b"junk"
        + P.encode_frame(good[2])
    )
    parser = P.FrameParser()
    assert parser.feed(stream) + parser.flush() == good
    assert parser.stats.bad_crc >= 2


def test_parser_length_bound_rejects_at_once():
    frame = P.make_frame(P.PUMP_ADDRESS, 9, P.Heartbeat())
    parser = P.FrameParser(max_payload=24)
    # a start byte with an absurd length right before a valid frame: no stall
    assert parser.feed(b"\xa5\xf0" + P.encode_frame(frame)) == [frame]
    assert parser.stats.bad_length == 1


def test_parser_flush_recovers_frame_behind_a_corrupted_length():
    frame = P.make_frame(P.PUMP_ADDRESS, 3, P.GetState())
    parser = P.FrameParser()
    assert parser.feed(b"\xa5\xc8" + P.encode_frame(frame)) == []  # waiting for 200 bytes
    assert parser.flush() == [frame]
    assert parser.pending == 0


# ------------------------------------------------------------------------ devices


def _pump(params: PumpParams | None = None, plant: RobotPlant | None = None):
    params = params or _pump_params()
    clock = FakeClock()
    plant = plant or LinearPlant()
    return PumpDevice(3, U_MAX, plant, params, clock=clock), clock


#: the test host's (session, key) on each device, from the last HELLO_REPLY it got
_OWNERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
OWNER = object()  # sign with the test host's key when the frame carries its session


def _send(device, seq: int, message: P.Message, session: int | None = None, key=OWNER) -> P.Frame:
    """The reply frame to ``message`` sent in ``session`` (default: the device's open session),
    signed with ``key`` (default: the test host's, for its own session; else unsigned)."""
    if session is None:
        session = P.NO_SESSION if isinstance(message, P.Hello) else device.session
    owner = _OWNERS.get(device)
    if key is OWNER:
        key = owner[1] if owner is not None and session == owner[0] else None
    reply = device.handle(P.make_frame(device.address, seq, message, session, key))
    assert reply is not None and reply.seq == seq and reply.addr == device.address
    assert reply.session == session  # every reply carries the request's session field back
    if isinstance(message, P.Hello) and reply.msg_id == P.MsgId.HELLO_REPLY:
        r = reply.message()
        k = P.session_key(message.host_key, r.device_nonce, r.session, r.boot_id, device.address)
        assert P.verify(reply, k)  # the HELLO_REPLY is signed with the key it implies
        _OWNERS[device] = (r.session, k)
    elif owner is not None and key == owner[1]:
        # replies in the session are signed; a refusal outside it (the session closed) is not
        unsigned_ok = reply.msg_id == P.MsgId.ERROR or message.MSG_ID == P.MsgId.VENT  # VENT: from anyone
        assert P.verify(reply, key) or (unsigned_ok and reply.tag == P.NO_TAG)
    return reply


def _request(device, seq: int, message: P.Message, session: int | None = None, key=OWNER) -> P.Message:
    return _send(device, seq, message, session, key).message()


def _armed_pump(**kw):
    pump, clock = _pump(**kw)
    assert isinstance(_request(pump, 0, P.Hello(nonce=1)), P.HelloReply)
    assert isinstance(_request(pump, 1, P.Arm()), P.Ack)
    return pump, clock


def _code(reply: P.Message) -> int:
    assert isinstance(reply, P.Error), reply
    return reply.code


def test_linear_plant_satisfies_protocol_and_bends_away():
    plant = LinearPlant()
    assert isinstance(plant, RobotPlant)
    pos, axis = plant.tip_pose(np.zeros(3))
    np.testing.assert_allclose(pos, [0.0, 0.0, 60.0])
    np.testing.assert_allclose(axis, [0.0, 0.0, 1.0])
    pos, axis = plant.tip_pose(np.array([50.0, 0.0, 0.0]))
    assert pos[0] < 0 and abs(pos[1]) < 1e-9 and math.isclose(np.linalg.norm(axis), 1.0)
    np.testing.assert_allclose(
        plant.pressure_from_volume(plant.volume_from_pressure(np.array([1.0, 2.0, 3.0]))), [1.0, 2.0, 3.0]
    )
    with pytest.raises(ValueError, match=r"\(3,\)"):
        plant.tip_pose(np.zeros(2))


def test_pump_boots_vented_disarmed_and_refuses_until_a_session():
    pump, _ = _pump()
    state = pump.snapshot()
    assert not state.armed and state.fault == 0 and np.all(state.setpoints_kpa == 0)
    assert pump.session == P.NO_SESSION
    assert _code(_request(pump, 0, P.SetPressure([1.0, 1.0, 1.0]))) == P.ErrorCode.NO_SESSION
    assert _code(_request(pump, 1, P.Arm())) == P.ErrorCode.NO_SESSION
    assert _code(_request(pump, 2, P.GetState())) == P.ErrorCode.NO_SESSION
    _request(pump, 3, P.Hello(nonce=9))
    assert _code(_request(pump, 4, P.SetPressure([1.0, 1.0, 1.0]))) == P.ErrorCode.NOT_ARMED
    assert not pump.armed


def test_hello_reply_reports_session_limits_and_echoes_nonce():
    pump, _ = _pump(_pump_params(slew_kpa_s=123.456, watchdog_s=0.15))
    reply = _request(pump, 0, P.Hello(nonce=0xCAFEF00D))
    assert isinstance(reply, P.HelloReply)
    assert reply.session == pump.session != P.NO_SESSION and reply.nonce == 0xCAFEF00D
    assert reply.u_max_kpa == U_MAX and reply.slew_kpa_s == 123.456 and reply.watchdog_s == 0.15
    assert (reply.version, reply.kind, reply.n_chambers, reply.boot_id) == (3, 1, 3, pump.boot_id)


def test_second_hello_refused_busy_and_changes_nothing():
    pump, clock = _armed_pump()
    owner = pump.session
    _request(pump, 2, P.SetPressure([10.0, 20.0, 30.0]))
    # another host: HELLO refused; requests with no or a guessed session refused
    assert _code(_request(pump, 100, P.Hello(nonce=2))) == P.ErrorCode.BUSY
    # (VENT is honoured from anyone: tests/unit/test_session_threats.py)
    for seq, message in enumerate([P.SetPressure([50.0] * 3), P.Arm(), P.Heartbeat(), P.Bye()], 101):
        for session in (P.NO_SESSION, (owner + 1) & 0xFFFF or 1, owner):  # the owner's id, unsigned
            assert _code(_request(pump, seq, message, session, key=None)) == P.ErrorCode.NO_SESSION
    assert pump.session == owner and pump.armed
    np.testing.assert_array_equal(pump.snapshot().setpoints_kpa, [10.0, 20.0, 30.0])
    # the stray HEARTBEATs did not feed the watchdog: the owner's silence still trips it
    for seq in range(200, 205):
        clock.t += 0.05
        _request(pump, seq, P.Heartbeat(), session=P.NO_SESSION)
        pump.tick(0.05)
    assert pump.fault == P.FaultCode.WATCHDOG and not pump.armed and pump.session == P.NO_SESSION


def test_hello_retry_with_same_nonce_gets_the_same_session():
    pump, _ = _pump()
    first = _request(pump, 0, P.Hello(nonce=77))
    again = _request(pump, 0, P.Hello(nonce=77))  # the reply was lost, the host resends
    assert again == first and pump.session == first.session
    kinds = [e.kind for e in pump.events()]
    assert kinds.count("hello") == 1 and kinds.count("duplicate") == 1


def test_owner_re_hello_opens_a_new_session():
    pump, _ = _armed_pump()
    old = pump.session
    reply = _request(pump, 5, P.Hello(nonce=3), session=old)
    assert isinstance(reply, P.HelloReply) and reply.session != old and pump.session == reply.session
    assert _code(_request(pump, 6, P.Heartbeat(), session=old)) == P.ErrorCode.NO_SESSION


def test_quiet_session_closed_then_another_host_may_hello():
    pump, clock = _pump()
    _request(pump, 0, P.Hello(nonce=1))
    clock.t += 0.21
    pump.check_watchdog()  # the watchdog thread's call
    assert pump.session == P.NO_SESSION and pump.fault == P.FaultCode.NONE  # disarmed: closed, no fault
    assert isinstance(_request(pump, 1, P.Hello(nonce=2)), P.HelloReply)


def test_bye_vents_and_releases_the_session():
    pump, clock = _armed_pump(params=_pump_params(sensor_noise_kpa=0.0))
    _pressurise(pump, clock, [20.0, 0.0, 0.0], 0.1, seq0=2)
    assert pump.true_pressure()[0] == pytest.approx(20.0)
    assert isinstance(_request(pump, 100, P.Bye()), P.Ack)
    assert not pump.armed and pump.session == P.NO_SESSION and np.all(pump.true_pressure() == 0)
    assert isinstance(_request(pump, 101, P.Hello(nonce=5)), P.HelloReply)  # at once, no watchdog wait


def test_boot_id_random_not_seeded_and_changes_on_reboot():
    a, _ = _pump(_pump_params(seed=5))
    b, _ = _pump(_pump_params(seed=5))
    assert a.boot_id != b.boot_id and 0 not in (a.boot_id, b.boot_id)  # the OS random source, not the seed
    old = a.boot_id
    a.reboot()
    assert a.boot_id != old and not a.armed and a.session == P.NO_SESSION


# one wire unit (1 Pa) above u_max is refused; u_max + 1e-9 rounds to u_max on the wire
@pytest.mark.parametrize("u", [[-0.001, 0, 0], [0, U_MAX + 0.001, 0], [math.nan, 0, 0], [math.inf, 0, 0], [1.0, 2.0]])
def test_setpoint_refusal(u):
    pump, _ = _armed_pump()
    _request(pump, 2, P.SetPressure([10.0, 10.0, 10.0]))
    reply = _request(pump, 3, P.SetPressure(u))
    assert _code(reply) in (P.ErrorCode.OUT_OF_RANGE, P.ErrorCode.BAD_PAYLOAD)
    np.testing.assert_array_equal(pump.snapshot().setpoints_kpa, [10.0, 10.0, 10.0])
    assert pump.armed
    assert pump.events()[-1].kind == "refused"


def test_duplicate_request_applied_once_and_same_reply():
    pump, _ = _armed_pump()
    frame = P.make_frame(pump.address, 7, P.SetPressure([10.0, 20.0, 30.0]), pump.session, _OWNERS[pump][1])
    first = pump.handle(frame)
    second = pump.handle(frame)
    assert first == second and isinstance(first.message(), P.Ack)
    kinds = [e.kind for e in pump.events()]
    assert kinds.count("setpoint") == 1 and kinds.count("duplicate") == 1
    assert pump.history().command_kpa.shape == (1, 3)


def test_same_or_lower_seq_with_other_content_is_refused_stale():
    pump, _ = _armed_pump()
    _request(pump, 7, P.SetPressure([10.0, 20.0, 30.0]))
    assert _code(_request(pump, 7, P.SetPressure([1.0, 2.0, 3.0]))) == P.ErrorCode.STALE
    assert _code(_request(pump, 6, P.SetPressure([1.0, 2.0, 3.0]))) == P.ErrorCode.STALE
    np.testing.assert_array_equal(pump.snapshot().setpoints_kpa, [10.0, 20.0, 30.0])


def test_setpoints_are_absolute_retransmission_cannot_double_inflate():
    pump, clock = _armed_pump(params=_pump_params(sensor_noise_kpa=0.0))
    for seq in (2, 3, 4):  # the same setpoint resent under new sequence numbers
        _request(pump, seq, P.SetPressure([50.0, 50.0, 50.0]))
        for _ in range(100):
            clock.t += 0.01
            pump.tick(0.01)
            _request(pump, 1000 + seq * 200 + _, P.Heartbeat())
    np.testing.assert_allclose(pump.true_pressure(), [50.0] * 3)


def test_piston_speed_limit_and_measured_pressure():
    params = _pump_params(max_piston_rate_mm3_s=100.0, sensor_noise_kpa=0.0)
    pump, clock = _armed_pump(params=params)
    _request(pump, 2, P.SetPressure([50.0, 0.0, 10.0]))  # targets 100, 0, 20 mm^3
    clock.t += 0.1
    pump.tick(0.1)  # at most 10 mm^3 per chamber (the slew allows 25 kPa = 50 mm^3)
    np.testing.assert_allclose(pump.snapshot().volumes_mm3, [10.0, 0.0, 10.0])
    np.testing.assert_allclose(pump.snapshot().measured_kpa, [5.0, 0.0, 5.0])


def test_slew_limit_ramps_a_step_on_the_device():
    # pistons fast enough not to matter: the pressure follows the slew-limited target
    params = _pump_params(slew_kpa_s=250.0, max_piston_rate_mm3_s=1e6, sensor_noise_kpa=0.0)
    pump, clock = _armed_pump(params=params)
    _request(pump, 2, P.SetPressure([U_MAX, 0.0, 40.0]))  # 0 -> u_max in one frame: accepted, ramped
    seen = []
    for i in range(50):
        clock.t += 0.01
        pump.tick(0.01)
        _request(pump, 10 + i, P.Heartbeat())
        seen.append(pump.true_pressure().copy())
    seen = np.array(seen)
    # by hand: 250 kPa/s x 0.01 s = 2.5 kPa per tick; chamber 2 reaches 40 kPa after 16 ticks
    np.testing.assert_allclose(seen[:4, 0], [2.5, 5.0, 7.5, 10.0])
    np.testing.assert_allclose(seen[15:, 2], 40.0)
    np.testing.assert_allclose(seen[14, 2], 37.5)
    assert seen[39, 0] == pytest.approx(U_MAX) and seen[38, 0] == pytest.approx(97.5)
    assert np.max(np.abs(np.diff(seen, axis=0))) <= 2.5 + 1e-9
    # down as well; a vent is immediate
    _request(pump, 100, P.SetPressure([0.0, 0.0, 40.0]))
    clock.t += 0.01
    pump.tick(0.01)
    assert pump.true_pressure()[0] == pytest.approx(97.5)
    _request(pump, 101, P.Vent())
    assert np.all(pump.true_pressure() == 0)


def test_watchdog_vents_latches_and_only_reset_fault_clears():
    pump, clock = _armed_pump()
    expired = pump.session
    _request(pump, 2, P.SetPressure([10.0, 10.0, 10.0]))
    clock.t += 0.19
    pump.tick(0.19)
    assert pump.armed
    _request(pump, 3, P.Heartbeat())
    clock.t += 0.15
    pump.tick(0.15)
    assert pump.armed
    _request(pump, 4, P.GetState())  # does not count as a heartbeat
    clock.t += 0.06
    pump.tick(0.06)
    state = pump.snapshot()
    assert not state.armed and state.fault == P.FaultCode.WATCHDOG
    assert np.all(state.setpoints_kpa == 0) and np.all(pump.true_pressure() == 0)
    assert pump.session == P.NO_SESSION  # the watchdog closed the quiet session
    assert _code(_request(pump, 5, P.SetPressure([1.0, 1.0, 1.0]), session=expired)) == P.ErrorCode.NO_SESSION
    assert _code(_request(pump, 50, P.Heartbeat(), session=expired)) == P.ErrorCode.NO_SESSION
    # its host may still learn why (STATE, signed with the old key) until a new session opens
    state = _send(pump, 51, P.GetState(), session=expired)
    assert state.message().fault == P.FaultCode.WATCHDOG and P.verify(state, _OWNERS[pump][1])
    assert _code(_request(pump, 51, P.GetState(), session=expired)) == P.ErrorCode.STALE
    assert _code(_request(pump, 52, P.GetState(), session=expired, key=None)) == P.ErrorCode.NO_SESSION
    assert isinstance(_request(pump, 52, P.Vent(), session=expired), P.Ack)
    old_key = _OWNERS[pump][1]
    _request(pump, 60, P.Hello(nonce=6))
    assert _code(_request(pump, 53, P.GetState(), session=expired, key=old_key)) == P.ErrorCode.NO_SESSION
    # a new session does not clear the latch, nor does ARM; RESET_FAULT must name the fault
    assert _code(_request(pump, 61, P.Arm())) == P.ErrorCode.FAULT_LATCHED
    assert _code(_request(pump, 62, P.ResetFault(int(P.FaultCode.SENSOR)))) == P.ErrorCode.FAULT_MISMATCH
    assert pump.fault == P.FaultCode.WATCHDOG
    assert isinstance(_request(pump, 63, P.ResetFault(int(P.FaultCode.WATCHDOG))), P.Ack)
    assert pump.fault == P.FaultCode.NONE and not pump.armed  # reset does not arm
    assert isinstance(_request(pump, 64, P.Arm()), P.Ack)
    assert pump.armed
    assert [e.kind for e in pump.events()].count("reset") == 1
    assert _code(_request(pump, 65, P.ResetFault(int(P.FaultCode.WATCHDOG)))) == P.ErrorCode.FAULT_MISMATCH


def test_watchdog_checked_before_a_late_request():
    pump, clock = _armed_pump()
    clock.t += 0.5  # no tick in between (e.g. a stalled loop)
    reply = _request(pump, 2, P.SetPressure([5.0, 5.0, 5.0]))
    assert _code(reply) == P.ErrorCode.NO_SESSION and pump.fault == P.FaultCode.WATCHDOG


class StiffPlant(LinearPlant):
    """Chambers stiffer than the pump's P-V model believes: pressure overshoots."""

    def pressure_from_volume(self, v):
        return 2.0 * super().pressure_from_volume(v)


class BrokenSensorPlant(LinearPlant):
    def pressure_from_volume(self, v):
        p = super().pressure_from_volume(v)
        return np.where(v > 10.0, np.nan, p)


def test_overpressure_trip_vents_and_latches():
    pump, clock = _armed_pump(plant=StiffPlant(), params=_pump_params(sensor_noise_kpa=0.0))
    _request(pump, 2, P.SetPressure([90.0, 0.0, 0.0]))
    for i in range(50):
        clock.t += 0.01
        pump.tick(0.01)
        _request(pump, 3 + i, P.Heartbeat())
    assert pump.fault == P.FaultCode.OVERPRESSURE and not pump.armed
    # vented at the first tick above the trip: at most one piston step (5 mm^3 = 5 kPa) over
    assert pump.trip_kpa < pump.history().pressure_kpa.max() <= pump.trip_kpa + 5.0
    assert np.all(pump.true_pressure() == 0)


def test_non_finite_sensor_trips():
    pump, clock = _armed_pump(plant=BrokenSensorPlant())
    _request(pump, 2, P.SetPressure([20.0, 0.0, 0.0]))
    for _ in range(20):
        clock.t += 0.01
        pump.tick(0.01)
    assert pump.fault == P.FaultCode.SENSOR and not pump.armed
    alarms = [e for e in pump.events() if e.kind == "alarm"]
    assert len(alarms) == 1  # latched once, not re-raised every tick


def _pressurise(pump, clock, u, seconds, seq0=10, dt=0.002):
    _request(pump, seq0, P.SetPressure(u))
    for i in range(round(seconds / dt)):
        clock.t += dt
        pump.tick(dt)
        if i % 25 == 0:
            _request(pump, seq0 + 1 + i, P.Heartbeat())


def test_pv_check_latches_a_sensor_failed_low():
    pump, clock = _armed_pump(params=_pump_params(pv_tolerance_kpa=5.0, sensor_noise_kpa=0.05))
    _pressurise(pump, clock, [30.0, 10.0, 0.0], 0.3)  # 30 kPa: 60 mm^3 at 500 mm^3/s = 0.12 s
    assert pump.armed and pump.fault == P.FaultCode.NONE  # noise (0.05 kPa) never trips it
    np.testing.assert_allclose(pump.true_pressure(), [30.0, 10.0, 0.0])
    t_fail = clock.t
    pump.fail_sensor(0, 0.0)  # the sensor of chamber 0 fails low; the piston still holds 60 mm^3
    for _ in range(20):
        clock.t += 0.002
        pump.tick(0.002)
    assert pump.fault == P.FaultCode.SENSOR_PV and not pump.armed and np.all(pump.true_pressure() == 0)
    alarm = next(e for e in pump.events() if e.kind == "alarm")
    assert "SENSOR_PV" in alarm.detail
    # latched after PV_PERSIST_S (10 ms) of mismatch, i.e. within 10 ms + one tick of the failure
    assert PV_PERSIST_S - 1e-9 <= alarm.t - t_fail <= PV_PERSIST_S + 0.002 + 1e-9


def test_pv_check_ignores_a_glitch_shorter_than_its_persistence():
    pump, clock = _armed_pump(params=_pump_params(sensor_noise_kpa=0.0))
    _pressurise(pump, clock, [30.0, 0.0, 0.0], 0.2)
    pump.fail_sensor(0, 0.0)
    for _ in range(4):  # 8 ms < 10 ms
        clock.t += 0.002
        pump.tick(0.002)
    pump.fail_sensor(0, None)
    for _ in range(20):
        clock.t += 0.002
        pump.tick(0.002)
    assert pump.fault == P.FaultCode.NONE and pump.armed


def test_pv_check_blind_below_its_tolerance():
    """The documented limit: a sensor failed low at a pressure below pv_tolerance_kpa goes unseen."""
    pump, clock = _armed_pump(params=_pump_params(pv_tolerance_kpa=5.0, sensor_noise_kpa=0.0))
    _pressurise(pump, clock, [4.0, 0.0, 0.0], 0.1)
    pump.fail_sensor(0, 0.0)
    _pressurise(pump, clock, [4.0, 0.0, 0.0], 0.1, seq0=500)
    assert pump.fault == P.FaultCode.NONE


def test_exception_while_handling_vents_latches_internal_and_answers():
    pump, clock = _armed_pump(params=_pump_params(sensor_noise_kpa=0.0))
    _pressurise(pump, clock, [15.0, 0.0, 0.0], 0.1)

    def broken_snapshot():
        raise ZeroDivisionError("firmware bug")

    pump.snapshot = broken_snapshot  # type: ignore[method-assign]
    reply = _request(pump, 100, P.GetState())
    assert _code(reply) == P.ErrorCode.INTERNAL
    assert pump.fault == P.FaultCode.INTERNAL and not pump.armed and np.all(pump.true_pressure() == 0)
    assert "ZeroDivisionError" in next(e for e in pump.events() if e.kind == "alarm").detail


def test_fail_vents_a_pressurised_pump():
    pump, clock = _armed_pump(params=_pump_params(sensor_noise_kpa=0.0))
    _pressurise(pump, clock, [15.0, 15.0, 0.0], 0.1)
    assert pump.true_pressure()[0] == pytest.approx(15.0)
    pump.fail("RuntimeError in tick: model blew up")
    assert pump.fault == P.FaultCode.INTERNAL and not pump.armed and np.all(pump.true_pressure() == 0)


def test_vent_request_disarms_without_fault():
    pump, _ = _armed_pump()
    _request(pump, 2, P.SetPressure([10.0, 10.0, 10.0]))
    assert isinstance(_request(pump, 3, P.Vent()), P.Ack)
    assert not pump.armed and pump.fault == P.FaultCode.NONE
    assert isinstance(_request(pump, 4, P.Arm()), P.Ack)  # no fault: re-arm in the same session


def test_unknown_message_and_replies_ignored():
    pump, _ = _pump()
    _request(pump, 0, P.Hello(nonce=1))
    assert _code(_request(pump, 1, P.GetPose())) == P.ErrorCode.UNKNOWN_MESSAGE
    assert pump.handle(P.make_frame(pump.address, 2, P.Ack(1, 1), pump.session)) is None


def test_hello_version_mismatch_refused():
    pump, _ = _pump()
    assert _code(_request(pump, 1, P.Hello(version=1))) == P.ErrorCode.VERSION_MISMATCH
    assert pump.session == P.NO_SESSION


def test_tracker_noise_statistics():
    plant = LinearPlant()
    p = np.array([30.0, 0.0, 10.0])
    tracker = TrackerDevice(plant, lambda: p, _tracker_params(seed=3), clock=FakeClock())
    true_pos, true_axis = plant.tip_pose(p)
    poses = [tracker.measure() for _ in range(4000)]
    pos_err = np.array([q.position_mm - true_pos for q in poses])
    ang = np.degrees([math.acos(min(1.0, float(q.axis @ true_axis))) for q in poses])
    assert math.sqrt(np.mean(np.sum(pos_err**2, axis=1))) == pytest.approx(0.5, rel=0.05)
    assert math.sqrt(np.mean(ang**2)) == pytest.approx(0.3, rel=0.05)
    assert abs(np.mean(pos_err)) < 0.02
    assert _code(_request(tracker, 1, P.GetPose())) == P.ErrorCode.NO_SESSION
    hello = _request(tracker, 2, P.Hello(nonce=4))
    assert hello.kind == P.DeviceKind.TRACKER and hello.session == tracker.session
    reply = _request(tracker, 3, P.GetPose())
    assert isinstance(reply, P.Pose) and reply.t_s == reply.timestamp_s == 100.0


def test_tracker_session_busy_and_timeout():
    clock = FakeClock()
    tracker = TrackerDevice(LinearPlant(), lambda: np.zeros(3), _tracker_params(session_timeout_s=1.0), clock=clock)
    _request(tracker, 0, P.Hello(nonce=1))
    clock.t += 0.9
    assert isinstance(_request(tracker, 1, P.GetPose()), P.Pose)  # a pose read keeps it alive
    clock.t += 0.9
    assert _code(_request(tracker, 2, P.Hello(nonce=2))) == P.ErrorCode.BUSY
    clock.t += 1.01
    tracker.tick(0.002)
    assert tracker.session == P.NO_SESSION
    assert isinstance(_request(tracker, 3, P.Hello(nonce=2)), P.HelloReply)


# ------------------------------------------------------------------------ clients


class ScriptedLink:
    """In-memory link: ``respond(frame)`` returns the bytes the 'device' sends back."""

    def __init__(self, respond):
        self.respond = respond
        self.timeout = 0.001
        self.sent: list[P.Frame] = []
        self.flushes = 0
        self._rx = bytearray()
        self._parser = P.FrameParser()

    @property
    def in_waiting(self):
        return len(self._rx)

    def write(self, data):
        for frame in self._parser.feed(data):
            self.sent.append(frame)
            self._rx += self.respond(frame)
        return len(data)

    def read(self, size=1):
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def reset_input_buffer(self):
        self.flushes += 1
        self._rx.clear()

    def close(self):
        pass


def _device_responder(device):
    def respond(frame):
        reply = device.handle(frame)
        return P.encode_frame(reply) if reply is not None else b""

    return respond


def test_client_host_side_limit_checked_before_sending():
    pump, _ = _pump()
    link = ScriptedLink(_device_responder(pump))
    client = PumpClient(link, u_max_kpa=80.0)
    client.hello()
    client.arm()
    n_sent = len(link.sent)
    for bad in ([81.0, 0, 0], [-1.0, 0, 0], [math.nan, 0, 0], [1.0, 2.0]):
        with pytest.raises(ValueError):
            client.set_pressure(bad)
    assert len(link.sent) == n_sent
    client.set_pressure([80.0, 0.0, 0.0])
    assert client.u_max_kpa == 80.0 and client.slew_kpa_s == pump.params.slew_kpa_s
    assert client.watchdog_s == pump.params.watchdog_s
    assert {f.session for f in link.sent[1:]} == {client.session} and link.sent[0].session == P.NO_SESSION
    assert link.flushes == 0  # never flushes a shared line's input


def test_client_discards_wrong_seq_wrong_address_and_wrong_session():
    pump, _ = _pump()

    def respond(frame):
        reply = pump.handle(frame)
        stale = replace(reply, seq=(reply.seq - 1) & 0xFFFF)
        other = replace(reply, addr=0x09)
        foreign = replace(reply, session=(reply.session + 1) & 0xFFFF)  # another host's reply
        return b"".join(P.encode_frame(f) for f in (stale, other, foreign, reply))

    link = ScriptedLink(respond)
    client = PumpClient(link)
    client.hello()
    assert client.state().boot_id == pump.boot_id
    assert client.stats.discarded >= 6


def test_client_retries_then_link_error_and_tries_to_vent():
    link = ScriptedLink(lambda frame: b"")
    client = PumpClient(link, retries=2, timeout_s=0.005)
    client.info = P.HelloReply(3, 1, 3, 9, 5, 0, U_MAX, 250.0, 0.2)
    client.boot_id, client._host.session, client._host.key = 5, 9, bytes(16)
    with pytest.raises(LinkError):
        client.set_pressure([1.0, 2.0, 3.0])
    ids = [f.msg_id for f in link.sent]
    assert ids == [P.MsgId.SET_PRESSURE] * 3 + [P.MsgId.VENT] * 3
    assert len({f.seq for f in link.sent[:3]}) == 1  # a retry resends the same seq
    assert {f.session for f in link.sent} == {9}


def test_client_detects_device_reset():
    pump, _ = _pump()
    link = ScriptedLink(_device_responder(pump))
    client = PumpClient(link)
    client.hello()
    client.arm()
    pump.reboot()
    with pytest.raises(DeviceResetError):
        client.heartbeat()
    client.hello()  # an explicit new session
    with pytest.raises(DeviceRefusedError):  # rebooted device is disarmed
        client.set_pressure([1.0, 1.0, 1.0])


def test_second_client_gets_device_busy_and_sends_nothing_more():
    pump, _ = _pump()
    first = PumpClient(ScriptedLink(_device_responder(pump)))
    first.hello()
    first.arm()
    first.set_pressure([12.0, 0.0, 0.0])
    link = ScriptedLink(_device_responder(pump))
    second = PumpClient(link)
    with pytest.raises(DeviceBusyError, match="busy") as info:
        second.hello()
    assert isinstance(info.value, SoftnavError) and "\n" not in str(info.value)
    second.vent()  # a host without a session must not touch the device
    assert [f.msg_id for f in link.sent] == [P.MsgId.HELLO]
    assert pump.armed and pump.snapshot().setpoints_kpa.tolist() == [12.0, 0.0, 0.0]
    first.heartbeat()


def test_client_reset_fault_by_name_or_code():
    pump, clock = _pump()
    client = PumpClient(ScriptedLink(_device_responder(pump)))
    client.hello()
    client.arm()
    clock.t += 0.3
    pump.tick(0.002)  # watchdog: WATCHDOG latched, session closed
    client.hello()
    with pytest.raises(DeviceRefusedError) as info:
        client.arm()
    assert info.value.code == P.ErrorCode.FAULT_LATCHED
    with pytest.raises(DeviceRefusedError) as info:
        client.reset_fault("sensor_pv")
    assert info.value.code == P.ErrorCode.FAULT_MISMATCH
    with pytest.raises(ValueError):
        client.reset_fault(0)
    client.reset_fault("WATCHDOG")
    client.arm()
    assert pump.armed
    pump.fail("test")
    client.hello()
    client.reset_fault(P.FaultCode.INTERNAL)
    client.close()
    assert pump.session == P.NO_SESSION and client.session == P.NO_SESSION


def test_client_rejects_wrong_device_kind():
    def tracker_at_pump_address():
        return TrackerDevice(LinearPlant(), lambda: np.zeros(3), _tracker_params(), address=P.PUMP_ADDRESS)

    client = PumpClient(ScriptedLink(_device_responder(tracker_at_pump_address())))
    with pytest.raises(Exception, match=r"TRACKER|expected PUMP"):
        client.hello()
    tracker_client = TrackerClient(ScriptedLink(_device_responder(tracker_at_pump_address())), address=P.PUMP_ADDRESS)
    assert tracker_client.hello().kind == P.DeviceKind.TRACKER
    pose = tracker_client.pose()
    assert pose.position_mm.shape == (3,) and math.isfinite(pose.t_s)


def test_loop_url_carries_a_frame():
    frame = P.make_frame(P.PUMP_ADDRESS, 1, P.SetPressure([1.0, 2.0, 3.0]), session=7)
    with open_link("loop://", timeout=0.01) as link:
        link.write(P.encode_frame(frame))
        data = link.read(len(P.encode_frame(frame)))
    assert P.FrameParser().feed(data) == [frame]


# ------------------------------------------------------------------ safety under python -O

_OPTIMISED_PUMP = """
import numpy as np
from dataclasses import replace
from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.params import pump_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant
assert False, "asserts run: this is not python -O"
pump = PumpDevice(3, 100.0, LinearPlant(), pump_params(Config.model_construct()), clock=lambda: 0.0)
host = P.HostSession(P.PUMP_ADDRESS)
host.open(pump.handle(host.hello()).message())
pump.handle(host.request(P.Arm()))
for u in ([100.5, 0.0, 0.0], [-1.0, 0.0, 0.0], [float("nan"), 0.0, 0.0]):
    frame = host.request(P.SetPressure(np.array(u)))
    reply = pump.handle(frame).message()
    print(type(reply).__name__, P.ErrorCode(reply.code).name, pump.snapshot().setpoints_kpa.tolist())
"""


def test_pump_refuses_out_of_range_setpoints_under_python_O():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-O", "-c", _OPTIMISED_PUMP], capture_output=True, text=True, check=True, timeout=120
    ).stdout.splitlines()
    assert out == ["Error OUT_OF_RANGE [0.0, 0.0, 0.0]"] * 3


def test_safe_command_checks_without_assert():
    import subprocess
    import sys

    from softnav.control.safety import check_command, safe_command
    from softnav.errors import SafetyError, SoftnavError

    assert safe_command(np.array([-5.0, 30.0, 120.0]), U_MAX).tolist() == [0.0, 30.0, U_MAX]
    assert safe_command(np.array([np.nan, 1.0, 2.0]), U_MAX, fallback=np.array([1.0, 2.0, 3.0])).tolist() == [
        1.0,
        2.0,
        3.0,
    ]
    for bad in ([np.nan, 1.0, 2.0], [np.inf, 0.0, 0.0]):
        with pytest.raises(SafetyError, match="not finite"):
            safe_command(np.array(bad), U_MAX)
    with pytest.raises(SafetyError, match="u_max_kpa"):
        safe_command(np.zeros(3), float("nan"))
    with pytest.raises(SafetyError, match="outside"):
        check_command(np.array([0.0, U_MAX + 1e-9, 0.0]), U_MAX)
    assert issubclass(SafetyError, SoftnavError)
    code = (
        "import numpy as np; from softnav.control.safety import safe_command\n"
        "assert False, 'not python -O'\n"
        "try:\n    safe_command(np.zeros(3), -1.0)\nexcept Exception as e:\n    print(type(e).__name__)"
    )
    out = subprocess.run(
        [sys.executable, "-O", "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout.strip()
    assert out == "SafetyError"
