"""The threat model of docs/protocol.md, line by line: what a rogue program on the line can and
cannot do to a pump whose session another host holds. Each test names its line (T1..T10)."""

from __future__ import annotations

import secrets
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.plant import protocol as P
from softnav.plant.clients import PumpClient
from softnav.plant.params import pump_params
from softnav.plant.pump import PumpDevice
from softnav.plant.robot import LinearPlant

U_MAX = 55.0


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


def _owned_pump(**kw):
    """A pump pressurised to (30, 10, 20) kPa by an owner; (pump, clock, owner HostSession, HELLO frame)."""
    clock = Clock()
    params = replace(pump_params(Config.model_construct()), watchdog_s=0.2, sensor_noise_kpa=0.0, **kw)
    pump = PumpDevice(3, U_MAX, LinearPlant(), params, clock=clock)
    owner = P.HostSession(P.PUMP_ADDRESS)
    hello = owner.hello()
    reply = pump.handle(hello)
    assert owner.hello_matches(reply)
    owner.open(reply.message())
    assert isinstance(pump.handle(owner.request(P.Arm())).message(), P.Ack)
    assert isinstance(pump.handle(owner.request(P.SetPressure([30.0, 10.0, 20.0]))).message(), P.Ack)
    for _ in range(50):
        clock.t += 0.002
        pump.tick(0.002)
    return pump, clock, owner, hello


def _state(pump):
    s = pump.snapshot()
    return pump.session, s.armed, s.setpoints_kpa.tolist()


def test_t1_session_credentials_come_from_the_os_not_a_seed():
    """T1: two pumps with the same seed boot with different boot ids, give out different session
    ids and device nonces, and the host's secrets differ per HELLO."""
    a, _, ha, _ = _owned_pump()
    b, _, hb, _ = _owned_pump()
    assert a.params.seed == b.params.seed
    assert a.boot_id != b.boot_id
    assert (a.session, ha.key) != (b.session, hb.key)
    keys = {P.HostSession(1).hello().payload[5:] for _ in range(1000)}
    assert len(keys) == 1000  # 128-bit secrets: no repeat


def test_t2_a_takeover_hello_with_any_session_id_is_busy():
    """T2: HELLO carrying every session id 0..65535 (the open one included), unsigned or with a
    random tag, is refused BUSY; the owner's session, arming and setpoints are unchanged."""
    pump, _, owner, _ = _owned_pump()
    before = _state(pump)
    codes = set()
    for session in range(0x10000):
        hello = P.make_frame(P.PUMP_ADDRESS, session, P.Hello(nonce=session + 1, host_key=bytes(16)), session)
        if session % 2:
            hello = replace(hello, tag=secrets.token_bytes(8))
        reply = pump.handle(hello)
        assert reply.tag == P.NO_TAG
        codes.add(reply.message().code)
    assert codes == {P.ErrorCode.BUSY}
    assert _state(pump) == before
    assert isinstance(pump.handle(owner.request(P.Heartbeat())).message(), P.Ack)  # still the owner's


def test_t3_forged_requests_with_the_open_session_id_change_nothing():
    """T3: SET u_max / ARM / HEARTBEAT / BYE / RESET_FAULT / GET_STATE with the open session id and
    2000 random tags each: ERROR NO_SESSION, unsigned; nothing changes, the watchdog is not fed."""
    pump, clock, _owner, _ = _owned_pump()
    before = _state(pump)
    messages = [P.SetPressure([U_MAX] * 3), P.Arm(), P.Heartbeat(), P.Bye(), P.ResetFault(3), P.GetState()]
    for message in messages:
        for seq in range(2000):
            frame = replace(P.make_frame(1, 2**31 + seq, message, pump.session), tag=secrets.token_bytes(8))
            reply = pump.handle(frame)
            assert reply.message().code == P.ErrorCode.NO_SESSION and reply.tag == P.NO_TAG
    assert _state(pump) == before
    clock.t += 0.25  # the owner silent: the forged HEARTBEATs kept nothing alive
    pump.tick(0.002)
    assert pump.fault == P.FaultCode.WATCHDOG and not pump.armed and np.all(pump.true_pressure() == 0)


def test_t4_replayed_requests_are_stale_and_feed_no_watchdog():
    """T4: every request of the owner replayed (its exact bytes) after the owner moved on: ERROR
    STALE, no effect; the replayed last request is answered from the cache without feeding the
    watchdog, so replays cannot keep the pump armed."""
    pump, clock, owner, _ = _owned_pump()
    sent = [owner.request(m) for m in (P.SetPressure([50.0, 0.0, 0.0]), P.Heartbeat(), P.SetPressure([5.0] * 3))]
    for frame in sent:
        pump.handle(frame)
    assert pump.snapshot().setpoints_kpa.tolist() == [5.0] * 3
    for frame in sent[:-1]:
        assert pump.handle(frame).message().code == P.ErrorCode.STALE
    assert pump.snapshot().setpoints_kpa.tolist() == [5.0] * 3
    t_last = clock.t
    while pump.armed:  # the last request replayed every 2 ms
        assert isinstance(pump.handle(sent[-1]).message(), P.Ack)  # the duplicate's cached reply
        clock.t += 0.002
        pump.tick(0.002)
    assert clock.t - t_last <= 0.2 + 0.002 + 1e-9  # vented at the watchdog time, replays or not
    assert pump.fault == P.FaultCode.WATCHDOG
    assert pump.handle(sent[-1]).message().code == P.ErrorCode.NO_SESSION
    assert [e.kind for e in pump.events()].count("setpoint") == 3


def test_t5_a_replayed_hello_feeds_no_watchdog_and_gives_no_key():
    """T5: the owner's HELLO replayed every 2 ms with the owner silent: the same HELLO_REPLY (no
    secret in it: the key needs the host's secret, which the device never sends), the watchdog not
    fed: the pump vents at the watchdog time. The reply's tag is the owner's key's, a rogue's
    derivation from the reply's public fields and a guessed host key fails."""
    pump, clock, owner, hello = _owned_pump()
    t_last = clock.t
    while pump.armed:
        reply = pump.handle(hello)
        assert reply.msg_id == P.MsgId.HELLO_REPLY and P.verify(reply, owner.key)  # the cached reply
        clock.t += 0.002
        pump.tick(0.002)
    assert clock.t - t_last <= 0.2 + 0.002 + 1e-9
    assert pump.fault == P.FaultCode.WATCHDOG and np.all(pump.true_pressure() == 0)
    r = reply.message()
    guessed = P.session_key(bytes(16), r.device_nonce, r.session, r.boot_id, P.PUMP_ADDRESS)
    assert not P.verify(reply, guessed)
    # replayed once more, the device being free: a new, vented session whose key needs the secret
    fresh = pump.handle(hello)
    assert fresh.msg_id == P.MsgId.HELLO_REPLY and not P.verify(fresh, owner.key) and not pump.armed


def test_t6_the_owners_re_hello_vents_first_then_a_new_session():
    """T6: the owner's signed re-HELLO vents the pressurised pump, then opens a new session with a
    new key; the old key is refused from then on."""
    pump, _, owner, _ = _owned_pump()
    old_key = owner.key
    reply = pump.handle(owner.hello())
    assert owner.hello_matches(reply)
    owner.open(reply.message())
    assert not pump.armed and np.all(pump.true_pressure() == 0) and pump.fault == P.FaultCode.NONE
    assert owner.key != old_key
    stale = P.make_frame(1, owner.seq + 10, P.Arm(), owner.session, old_key)
    assert pump.handle(stale).message().code == P.ErrorCode.NO_SESSION


def test_t7_vent_from_anyone_vents_and_ends_the_session():
    """T7: an unsigned VENT (any session id) vents the pump and ends the owner's session; ACK,
    unsigned. The owner's next request is refused NO_SESSION and it stops."""
    pump, _, owner, _ = _owned_pump()
    reply = pump.handle(P.make_frame(1, 5, P.Vent(), 0x1234))
    assert isinstance(reply.message(), P.Ack) and reply.tag == P.NO_TAG
    assert not pump.armed and np.all(pump.true_pressure() == 0) and pump.session == P.NO_SESSION
    assert pump.handle(owner.request(P.Heartbeat())).message().code == P.ErrorCode.NO_SESSION


def test_t8_a_malformed_bye_is_bad_payload_and_latches_nothing():
    """T8: a BYE with 1..12 payload bytes, in the session: ERROR BAD_PAYLOAD (not INTERNAL), no
    fault, the session and the pressures kept."""
    pump, _, owner, _ = _owned_pump()
    before = _state(pump)
    for n in range(1, 13):
        frame = P.sign(replace(owner.request(P.Bye()), payload=bytes(n)), owner.key)
        assert pump.handle(frame).message().code == P.ErrorCode.BAD_PAYLOAD
    assert pump.fault == P.FaultCode.NONE and _state(pump) == before


def test_t9_bit_flips_past_the_crc_fail_the_mac():
    """T9: an owner frame with any single bit of header or payload flipped (CRC recomputed, as a
    rogue would) does not verify."""
    _pump, _, owner, _ = _owned_pump()
    frame = owner.request(P.SetPressure([1.0, 2.0, 3.0]))
    data = P.encode_frame(frame)
    for i in range(1, len(data) - P.TAG_SIZE - P.CRC_SIZE):
        for bit in range(8):
            damaged = bytearray(data[:-2])
            damaged[i] ^= 1 << bit
            body = bytes(damaged)
            frames = P.FrameParser().feed(body + P.crc16_modbus(body[1:]).to_bytes(2, "little"))
            if frames and frames[0].addr == P.PUMP_ADDRESS:
                assert not P.verify(frames[0], owner.key)


def test_t10_host_says_vented_only_after_an_acknowledged_vent():
    """T10: the client's report is "pump vented" only after an ACK to VENT (or BYE); with the
    device silent it is "vent not confirmed: the device watchdog vents within 0.2 s"."""
    from test_protocol import ScriptedLink, _device_responder

    pump, _, _, _ = _owned_pump()
    pump.reboot()
    client = PumpClient(ScriptedLink(_device_responder(pump)), retries=0, timeout_s=0.005)
    client.hello()
    client.arm()
    assert client.vent_report() == "vent not confirmed: the device watchdog vents within 0.2 s"
    client.vent()
    assert client.vent_report() == "pump vented"
    client.arm()
    client.set_pressure([1.0, 1.0, 1.0])
    assert client.vent_report().startswith("vent not confirmed")
    client.link.respond = lambda frame: b""  # the device goes silent
    with pytest.raises(Exception, match="no reply"):
        client.vent()
    assert client.vent_report() == "vent not confirmed: the device watchdog vents within 0.2 s"


def test_t11_a_tare_from_a_non_owner_is_refused():
    """T11: TARE from outside the owner's session (unsigned, any session id, forged tags) and a
    replay of the owner's TARE: ERROR NO_SESSION / STALE; the sensors' zero never moves."""
    pump, clock, owner, _ = _owned_pump(sensor_offset_kpa=(0.4, -0.3, 0.2), sensor_tolerance_kpa=1.5)
    assert isinstance(pump.handle(owner.request(P.Vent())).message(), P.Ack)
    for k in range(200):  # vented and settled: the owner's TARE would be taken now
        clock.t += 0.002
        pump.tick(0.002)
        if k % 25 == 0:
            assert isinstance(pump.handle(owner.request(P.Heartbeat())).message(), P.Ack)
    for session in (P.NO_SESSION, pump.session, 0x1234):
        for tag in (P.NO_TAG, secrets.token_bytes(P.TAG_SIZE)):
            frame = replace(P.make_frame(1, 10**6, P.Tare(), session), tag=tag)
            assert pump.handle(frame).message().code == P.ErrorCode.NO_SESSION
    assert np.all(pump.sensor_zero_kpa == 0.0)
    tare = owner.request(P.Tare())
    assert isinstance(pump.handle(tare).message(), P.Ack)
    zero = pump.sensor_zero_kpa
    np.testing.assert_allclose(zero, [0.4, -0.3, 0.2], atol=1e-3)  # noise-free sensors: the drawn offsets
    assert isinstance(pump.handle(owner.request(P.Heartbeat())).message(), P.Ack)
    assert pump.handle(tare).message().code == P.ErrorCode.STALE  # the replay, after a newer request
    np.testing.assert_array_equal(pump.sensor_zero_kpa, zero)


def test_t12_a_tare_while_armed_is_refused():
    """T12: the owner's own TARE while the pump is armed and pressurised: ERROR NOT_SETTLED; the
    pressures, the setpoints and the zero unchanged (a tare under pressure would zero the
    chambers' pressure out of every reading)."""
    pump, _, owner, _ = _owned_pump()
    before = _state(pump), pump.true_pressure().tolist()
    assert pump.handle(owner.request(P.Tare())).message().code == P.ErrorCode.NOT_SETTLED
    assert (_state(pump), pump.true_pressure().tolist()) == before
    assert np.all(pump.sensor_zero_kpa == 0.0) and pump.fault == P.FaultCode.NONE
