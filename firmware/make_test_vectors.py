"""Write the protocol v3 test vectors: ``firmware/test_vectors.txt`` and the table in docs/protocol.md.

Each vector is one frame built with the Python codec (softnav/plant/protocol.py) from the
physical values in its description. ``tests/firmware/test_c_codec.py`` checks every vector
three ways: against bytes assembled by hand from the spec's tables (struct layout, the
fixed-point rule, a bit-by-bit CRC), against the C codec, and that this script's output is
what the files hold.

    python firmware/make_test_vectors.py          # rewrite both files
    python firmware/make_test_vectors.py --check  # exit 1 if either is out of date
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from softnav.plant import protocol as P

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "firmware" / "test_vectors.txt"
DOC = ROOT / "docs" / "protocol.md"
BEGIN, END = "<!-- test vectors: begin (firmware/make_test_vectors.py) -->", "<!-- test vectors: end -->"

BOOT = 0xDEADBEEF
S = 0xBEEF  # the session the HELLO_REPLY opened
ST = 0x0102  # the tracker's session
HOST_KEY = bytes(range(16))  # the host's secret in the HELLO: 00 01 .. 0f
NONCE = 0x0123456789ABCDEF  # the device's nonce in the HELLO_REPLY
PUMP, TRACKER = P.PUMP_ADDRESS, P.TRACKER_ADDRESS
K = P.session_key(HOST_KEY, NONCE, S, BOOT, PUMP)  # the pump session's key
KT = P.session_key(HOST_KEY, NONCE, ST, BOOT, TRACKER)  # the tracker session's key


def vectors() -> list[tuple[str, str, P.Frame]]:
    """(name, description, frame) of every vector."""
    return [
        (
            "hello",
            "HELLO to the pump, outside a session (0, tag zeros), seq 1: version 3, nonce 0x12345678, "
            "host key 00 01 .. 0f",
            P.make_frame(PUMP, 1, P.Hello(3, 0x12345678, HOST_KEY), 0),
        ),
        (
            "hello_reply",
            "HELLO_REPLY (session field 0, echoed): v3, pump, 3 chambers, session 0xBEEF, boot "
            "0xDEADBEEF, nonce 0x12345678, u_max 55 kPa, slew 250 kPa/s, watchdog 0.2 s, device nonce "
            "0x0123456789ABCDEF; signed with the session key K",
            P.make_frame(PUMP, 1, P.HelloReply(3, 1, 3, S, BOOT, 0x12345678, 55.0, 250.0, 0.2, NONCE), 0, K),
        ),
        (
            "error_busy",
            "ERROR to a second host's HELLO (its session field 0, seq 0x0A0B; unsigned): BUSY, msg 0x01, boot",
            P.make_frame(PUMP, 0x0A0B, P.Error(int(P.ErrorCode.BUSY), int(P.MsgId.HELLO), BOOT), 0),
        ),
        (
            "arm",
            "ARM in session 0xBEEF, seq 2, signed with K (so are the pump frames below)",
            P.make_frame(PUMP, 2, P.Arm(), S, K),
        ),
        (
            "set_pressure",
            "SET_PRESSURE (10, 0, 27.5) kPa, seq 3",
            P.make_frame(PUMP, 3, P.SetPressure([10.0, 0.0, 27.5]), S, K),
        ),
        (
            "ack",
            "ACK of SET_PRESSURE (msg 0x04), boot",
            P.make_frame(PUMP, 3, P.Ack(int(P.MsgId.SET_PRESSURE), BOOT), S, K),
        ),
        ("heartbeat", "HEARTBEAT, seq 4", P.make_frame(PUMP, 4, P.Heartbeat(), S, K)),
        ("get_state", "GET_STATE, seq 5", P.make_frame(PUMP, 5, P.GetState(), S, K)),
        (
            "state",
            "STATE: armed, no fault, measured (9.998, -0.012, 27.5) kPa, setpoints (10, 0, 27.5) kPa, "
            "volumes (20, 0, 55.125) mm^3",
            P.make_frame(
                PUMP, 5, P.State(BOOT, True, 0, [9.998, -0.012, 27.5], [10.0, 0.0, 27.5], [20.0, 0.0, 55.125]), S, K
            ),
        ),
        (
            "state_invalid",
            "STATE after a sensor fault: disarmed, fault SENSOR (2), chamber 0 reading invalid (NaN)",
            P.make_frame(PUMP, 6, P.State(BOOT, False, 2, [math.nan, 0.0, 0.0], [0.0] * 3, [0.0] * 3), S, K),
        ),
        ("reset_fault", "RESET_FAULT naming WATCHDOG (3), seq 7", P.make_frame(PUMP, 7, P.ResetFault(3), S, K)),
        ("vent", "VENT, seq 8", P.make_frame(PUMP, 8, P.Vent(), S, K)),
        ("tare", "TARE (zero the sensors: vented and settled), seq 0x0A", P.make_frame(PUMP, 10, P.Tare(), S, K)),
        (
            "error_not_settled",
            "ERROR to a TARE too soon after a vent: NOT_SETTLED (12), msg 0x0A, boot",
            P.make_frame(PUMP, 10, P.Error(int(P.ErrorCode.NOT_SETTLED), int(P.MsgId.TARE), BOOT), S, K),
        ),
        ("bye", "BYE, seq 9", P.make_frame(PUMP, 9, P.Bye(), S, K)),
        (
            "get_pose",
            "GET_POSE to the tracker in its session 0x0102 (key KT: same host key and device nonce), seq 0x03040506",
            P.make_frame(TRACKER, 0x03040506, P.GetPose(), ST, KT),
        ),
        (
            "pose",
            "POSE: t 12.345678 s, position (1.5, -2.25, 59.999) mm, axis (0, 0.6, 0.8)",
            P.make_frame(TRACKER, 0x03040506, P.Pose([1.5, -2.25, 59.999], [0.0, 0.6, 0.8], 12.345678), ST, KT),
        ),
        (
            "pose_invalid",
            "POSE with no valid reading: every field invalid (NaN)",
            P.make_frame(TRACKER, 0x03040507, P.Pose([math.nan] * 3, [math.nan] * 3, math.nan), ST, KT),
        ),
    ]


def spaced(data: bytes) -> str:
    """Header / payload / tag / CRC, bytes in hex."""
    end = len(data) - P.CRC_SIZE - P.TAG_SIZE
    head, payload, tag, crc = data[: P.HEADER_SIZE], data[P.HEADER_SIZE : end], data[end:-2], data[-P.CRC_SIZE :]
    parts = [head.hex(" "), payload.hex(" ") if payload else "-", tag.hex(" "), crc.hex(" ")]
    return " / ".join(parts)


def vectors_text() -> str:
    """The vector file: one ``name hex-frame`` line per test vector."""
    return "".join(f"{name} {P.encode_frame(frame).hex()}\n" for name, _, frame in vectors())


def doc_block() -> str:
    """The markdown table of the vectors, between the BEGIN and END markers of the protocol doc."""
    rows = [BEGIN, "", "| name | frame | bytes: header / payload / tag / CRC |", "|---|---|---|"]
    for name, description, frame in vectors():
        rows.append(f"| `{name}` | {description} | `{spaced(P.encode_frame(frame))}` |")
    return "\n".join([*rows, "", END])


def _doc_with_block(text: str) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC}: markers {BEGIN!r} ... {END!r} not found")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + doc_block() + tail


def main(argv: list[str]) -> int:
    """Rewrite the vector file and the doc's table; with ``--check``, exit 1 if either is out of date."""
    doc = DOC.read_text()
    want_doc, want_vec = _doc_with_block(doc), vectors_text()
    if "--check" in argv:
        ok = doc == want_doc and VECTORS.exists() and VECTORS.read_text() == want_vec
        print("test vectors up to date" if ok else "test vectors out of date: run firmware/make_test_vectors.py")
        return 0 if ok else 1
    VECTORS.write_text(want_vec)
    DOC.write_text(want_doc)
    print(f"wrote {VECTORS} and the table in {DOC} ({len(vectors())} vectors)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
