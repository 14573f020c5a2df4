"""The reference C codec (firmware/) against the Python codec and the spec's test vectors.

The C side runs as a small CLI harness (firmware/harness.c, hex on stdin/stdout),
compiled here with the machine's gcc (skipped, with the reason, without it). The fuzz runs
(the libFuzzer harness of the C parser for a bounded 10 s when clang supports
-fsanitize=fuzzer, the sanitizer-built driver, run_fuzzer.sh) are in the slow lane.
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from softnav.plant import protocol as P

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
GCC = shutil.which("gcc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2"]


@pytest.fixture(scope="module")
def harness_exe(tmp_path_factory):
    if GCC is None:
        pytest.skip("gcc not found: the C codec cannot be compiled on this machine")
    d = tmp_path_factory.mktemp("firmware")
    # the library alone, with -Wconversion too (what an MCU toolchain tends to warn about)
    subprocess.run(
        [GCC, *CFLAGS, "-Wconversion", "-c", str(FIRMWARE / "softnav_proto.c"), "-o", str(d / "proto.o")],
        check=True,
        capture_output=True,
    )
    exe = d / "harness"
    subprocess.run(
        [GCC, *CFLAGS, "-o", str(exe), str(FIRMWARE / "harness.c"), str(FIRMWARE / "softnav_proto.c")],
        check=True,
        capture_output=True,
    )
    return exe


class Harness:
    """One running C harness: ``cmd(line)`` returns its output lines for that command."""

    def __init__(self, exe: Path) -> None:
        self.proc = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1 << 16
        )

    def cmd(self, line: str) -> list[str]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        out = []
        while True:
            reply = self.proc.stdout.readline()
            assert reply, "harness died"
            reply = reply.rstrip("\n")
            if reply == ".":
                return out
            out.append(reply)

    def close(self) -> None:
        with contextlib.suppress(AssertionError):
            self.cmd("Q")
        self.proc.wait(10)


@pytest.fixture
def harness(harness_exe):
    h = Harness(harness_exe)
    yield h
    h.close()


def parse_c_output(lines: list[str]) -> list[dict]:
    """F/R lines -> one dict per frame: header, payload, tag, the C MAC under the harness key and
    its verdict, decoded fields (or None), re-encoding."""
    frames: list[dict] = []
    for line in lines:
        parts = line.split()
        if parts[0] == "F":
            addr, session, seq, msg_id = (int(x) for x in parts[1:5])
            payload = b"" if parts[5] == "-" else bytes.fromhex(parts[5])
            tag, mac, ok = bytes.fromhex(parts[6]), bytes.fromhex(parts[7]), parts[8] == "1"
            fields = tuple(int(x) for x in parts[10:]) if parts[9] == "D" else None
            frame = P.Frame(addr, seq, msg_id, payload, session, tag)
            frames.append(dict(frame=frame, mac=mac, ok=ok, fields=fields, again=None))
        elif parts[0] == "R":
            frames[-1]["again"] = bytes.fromhex(parts[1]) if parts[1] != "-" else b""
    return frames


# ------------------------------------------------------------------- test vectors


def _crc_bitwise(data: bytes) -> int:
    """CRC-16/MODBUS bit by bit, as docs/protocol.md writes it (not the codec's table)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def _by_hand(addr: int, session: int, seq: int, msg_id: int, payload: bytes, key: bytes | None = None) -> bytes:
    """A frame from the spec's layout: the MAC is BLAKE2s-64 keyed with ``key`` over bytes 1 .. 9+n."""
    covered = bytes([len(payload), addr]) + struct.pack("<HIB", session, seq, msg_id) + payload
    tag = bytes(8) if key is None else hashlib.blake2s(covered, digest_size=8, key=key).digest()
    body = covered + tag
    return b"\xa5" + body + struct.pack("<H", _crc_bitwise(body))


def _key_by_hand(session: int, addr: int) -> bytes:
    """The session key from the spec: BLAKE2s-128 keyed with the host key over
    "softnav3" | device nonce u64 | session u16 | boot id u32 | addr u8."""
    data = b"softnav3" + struct.pack("<QHIB", NONCE, session, BOOT, addr)
    return hashlib.blake2s(data, digest_size=16, key=HOST_KEY).digest()


BOOT, S, ST = 0xDEADBEEF, 0xBEEF, 0x0102
HOST_KEY, NONCE = bytes(range(16)), 0x0123456789ABCDEF
K, KT = _key_by_hand(S, 1), _key_by_hand(ST, 2)
# every vector's bytes from the spec's tables, the fixed-point values worked out by hand:
# 55 kPa = 55000 Pa, 250 kPa/s = 250000 Pa/s, 0.2 s = 200000 us, 9.998 kPa = 9998 Pa,
# -0.012 kPa = -12 Pa, 55.125 mm^3 = 55125 nL, 12.345678 s = 12345678 us, 59.999 mm = 59999 um,
# 0.6 * 2^30 = 644245094.4 -> 644245094, 0.8 * 2^30 = 858993459.2 -> 858993459
HAND = {
    "hello": (1, 0, 1, 0x01, struct.pack("<BI16s", 3, 0x12345678, HOST_KEY), None),
    "hello_reply": (
        1,
        0,
        1,
        0x81,
        struct.pack("<BBBHIIiIIQ", 3, 1, 3, S, BOOT, 0x12345678, 55000, 250000, 200000, NONCE),
        K,
    ),
    "error_busy": (1, 0, 0x0A0B, 0xFF, struct.pack("<BBI", 8, 1, BOOT), None),
    "arm": (1, S, 2, 0x02, b"", K),
    "set_pressure": (1, S, 3, 0x04, struct.pack("<3i", 10000, 0, 27500), K),
    "ack": (1, S, 3, 0x80, struct.pack("<BI", 4, BOOT), K),
    "heartbeat": (1, S, 4, 0x05, b"", K),
    "get_state": (1, S, 5, 0x06, b"", K),
    "state": (
        1,
        S,
        5,
        0x86,
        struct.pack("<BBBI9i", 3, 1, 0, BOOT, 9998, -12, 27500, 10000, 0, 27500, 20000, 0, 55125),
        K,
    ),
    "state_invalid": (1, S, 6, 0x86, struct.pack("<BBBI9i", 3, 0, 2, BOOT, -(2**31), *[0] * 8), K),
    "reset_fault": (1, S, 7, 0x08, bytes([3]), K),
    "vent": (1, S, 8, 0x03, b"", K),
    "tare": (1, S, 10, 0x0A, b"", K),
    "error_not_settled": (1, S, 10, 0xFF, struct.pack("<BBI", 12, 0x0A, BOOT), K),
    "bye": (1, S, 9, 0x09, b"", K),
    "get_pose": (2, ST, 0x03040506, 0x07, b"", KT),
    "pose": (
        2,
        ST,
        0x03040506,
        0x87,
        struct.pack("<Q6i", 12345678, 1500, -2250, 59999, 0, 644245094, 858993459),
        KT,
    ),
    "pose_invalid": (2, ST, 0x03040507, 0x87, struct.pack("<Q6i", 2**64 - 1, *[-(2**31)] * 6), KT),
}


def _vectors() -> dict[str, bytes]:
    lines = (FIRMWARE / "test_vectors.txt").read_text().split("\n")
    return {name: bytes.fromhex(hexa) for name, hexa in (line.split() for line in lines if line)}


def test_crc_check_value():
    assert _crc_bitwise(b"123456789") == 0x4B37 == P.crc16_modbus(b"123456789")


def test_vectors_equal_the_spec_worked_by_hand():  # the tags by hand too (hashlib's BLAKE2s)
    vectors = _vectors()
    assert set(vectors) == set(HAND)
    for name, parts in HAND.items():
        assert vectors[name] == _by_hand(*parts), name


def test_vectors_file_and_doc_table_are_up_to_date():
    out = subprocess.run(
        [sys.executable, str(FIRMWARE / "make_test_vectors.py"), "--check"], capture_output=True, text=True, cwd=ROOT
    )
    assert out.returncode == 0, out.stdout + out.stderr
    doc = (ROOT / "docs" / "protocol.md").read_text()
    for name, data in _vectors().items():
        assert data[:10].hex(" ") in doc, name


def test_python_decodes_every_vector_to_the_described_values():
    v = _vectors()
    frame = P.decode_frame(v["hello_reply"])
    reply = frame.message()
    assert (reply.session, reply.u_max_kpa, reply.slew_kpa_s, reply.watchdog_s) == (S, 55.0, 250.0, 0.2)
    assert reply.device_nonce == NONCE and P.session_key(HOST_KEY, NONCE, S, BOOT, 1) == K
    assert P.verify(frame, K) and not P.verify(frame, KT)
    state = P.decode_frame(v["state_invalid"]).message()
    assert np.isnan(state.measured_kpa[0]) and state.fault == P.FaultCode.SENSOR
    pose = P.decode_frame(v["pose"]).message()
    assert pose.t_s == 12.345678 and pose.position_mm.tolist() == [1.5, -2.25, 59.999]
    np.testing.assert_allclose(pose.axis, [0.0, 0.6, 0.8], atol=2**-31)
    assert np.all(np.isnan(P.decode_frame(v["pose_invalid"]).message().position_mm))


def test_c_decodes_and_verifies_every_vector(harness):
    for name, data in _vectors().items():
        addr, session, seq, msg_id, payload, key = HAND[name]
        harness.cmd("K " + (key or bytes(16)).hex())
        frames = parse_c_output(harness.cmd("P " + data.hex()))
        assert len(frames) == 1, name
        (got,) = frames
        assert got["frame"] == P.decode_frame(data), name
        assert (got["frame"].addr, got["frame"].session, got["frame"].seq, got["frame"].payload) == (
            addr,
            session,
            seq,
            payload,
        )
        assert got["ok"] == (key is not None), name  # the C MAC verifies exactly the signed vectors
        assert got["fields"] == P.wire_fields(msg_id, payload), name  # the integers of the spec's table
        assert got["again"] == data, name


def test_c_blake2s_rfc7693_and_hashlib(harness):
    # RFC 7693, appendix B: BLAKE2s-256("abc")
    (line,) = harness.cmd("B 32 - 616263")
    assert line == "B 508c5e8c327c14e2e1a72ba34eeb452f37458b209ed63a294d999b4c86675982"
    rng = np.random.default_rng(7693)
    for _ in range(300):  # every key length, digest length and a spread of message lengths (block edges)
        outlen, keylen = int(rng.integers(1, 33)), int(rng.integers(0, 33))
        key, data = rng.bytes(keylen), rng.bytes(int(rng.choice([0, 1, 63, 64, 65, 128, int(rng.integers(0, 300))])))
        (line,) = harness.cmd(f"B {outlen} {key.hex() or '-'} {data.hex() or '-'}")
        assert line == "B " + hashlib.blake2s(data, digest_size=outlen, key=key).hexdigest()


def test_c_session_key_equals_python(harness):
    rng = np.random.default_rng(31)
    for _ in range(200):
        host_key, nonce = rng.bytes(16), int(rng.integers(0, 2**63)) * 2 + int(rng.integers(0, 2))
        session, boot, addr = int(rng.integers(0, 2**16)), int(rng.integers(0, 2**32)), int(rng.integers(0, 256))
        (line,) = harness.cmd(f"H {host_key.hex()} {nonce} {session} {boot} {addr}")
        assert line == "H " + P.session_key(host_key, nonce, session, boot, addr).hex()


# ------------------------------------------------------------- random frames, both ways


def _random_message(rng: np.random.Generator) -> P.Message:
    """A random message in host units, with values spread over and beyond the wire ranges."""
    kind = int(rng.integers(0, 15))
    n = int(rng.integers(1, P.MAX_CHAMBERS + 1))

    def kpa(size):
        x = rng.uniform(-50.0, 300.0, size)
        x[rng.random(size) < 0.02] = np.nan
        return x

    u8, u16, u32 = (
        (lambda: int(rng.integers(0, 256))),
        (lambda: int(rng.integers(0, 2**16))),
        (lambda: int(rng.integers(0, 2**32))),
    )
    return [
        lambda: P.Hello(u8(), u32(), rng.bytes(16)),
        lambda: P.HelloReply(
            u8(), u8(), u8(), u16(), u32(), u32(), *rng.uniform(0, 1000.0, 2), rng.uniform(0, 10), u32() << 32 | u32()
        ),
        P.Arm,
        P.Vent,
        lambda: P.SetPressure(kpa(n)),
        P.Heartbeat,
        P.GetState,
        lambda: P.State(u32(), bool(rng.integers(0, 2)), u8(), kpa(n), kpa(n), rng.uniform(0, 5000.0, n)),
        P.GetPose,
        lambda: P.Pose(rng.uniform(-300, 300, 3), rng.uniform(-1, 1, 3), rng.uniform(0, 1e6)),
        lambda: P.ResetFault(u8()),
        P.Bye,
        P.Tare,
        lambda: P.Ack(u8(), u32()),
        lambda: P.Error(u8(), u8(), u32()),
    ][kind]()


#: random frames each way: 20,000 in the fast lane (each of the 15 message types ~1,300
#: times), 100,000 in the slow lane (the same seeds: the fast lane's frames come first)
N_RANDOM = [20_000, pytest.param(100_000, marks=pytest.mark.slow)]


@pytest.mark.parametrize("n_random", N_RANDOM)
def test_python_to_c_random_frames(harness, n_random):
    rng = np.random.default_rng(20261216)
    key = rng.bytes(16)
    harness.cmd("K " + key.hex())
    frames = [
        P.make_frame(
            int(rng.integers(0, 256)),
            int(rng.integers(0, 2**32)),
            _random_message(rng),
            int(rng.integers(0, 2**16)),
            key if rng.random() < 0.5 else None,  # signed, or a frame outside a session
        )
        for _ in range(n_random)
    ]
    stream = b"".join(P.encode_frame(f) for f in frames)
    got: list[dict] = []
    cuts = np.sort(rng.integers(0, len(stream), n_random // 20))  # random chunking of the stream
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)]):
        if b > a:
            got += parse_c_output(harness.cmd("P " + stream[a:b].hex()))
    assert len(got) == n_random
    for sent, back in zip(frames, got):
        assert back["frame"] == sent
        assert back["mac"] == P.frame_tag(sent, key)  # the C MAC of every frame equals Python's
        assert back["ok"] == (sent.tag != P.NO_TAG)
        assert back["fields"] == P.wire_fields(sent.msg_id, sent.payload)
        assert back["again"] == P.encode_frame(sent)


@pytest.mark.parametrize("n_random", N_RANDOM)
def test_c_to_python_random_frames(harness, n_random):
    lines = harness.cmd(f"G 12345 {n_random}")
    assert len(lines) == n_random
    seen = set()
    for line in lines:
        _, hexa, msg_id, *fields = line.split()
        data = bytes.fromhex(hexa)
        frame = P.decode_frame(data)
        assert frame.msg_id == int(msg_id)
        assert P.wire_fields(frame.msg_id, frame.payload) == tuple(int(x) for x in fields)
        message = frame.message()  # decodes in Python, and encodes back to the same bytes
        again = replace(P.make_frame(frame.addr, frame.seq, message, frame.session), tag=frame.tag)
        assert P.encode_frame(again) == data
        seen.add(frame.msg_id)
    assert seen == set(P.MESSAGE_TYPES)


# --------------------------------------------------------- corrupted streams, resync


def _corrupted_stream(rng: np.random.Generator, n_pieces: int) -> bytes:
    pieces = []
    for _ in range(n_pieces):
        frame = P.encode_frame(
            P.make_frame(
                int(rng.integers(0, 4)), int(rng.integers(0, 2**32)), _random_message(rng), int(rng.integers(0, 4))
            )
        )
        how = rng.random()
        if how < 0.5:
            pieces.append(frame)
        elif how < 0.65:
            flipped = bytearray(frame)
            flipped[int(rng.integers(0, len(frame)))] ^= 1 << int(rng.integers(0, 8))
            pieces.append(bytes(flipped))
        elif how < 0.8:
            pieces.append(frame[: int(rng.integers(1, len(frame)))])
        elif how < 0.9:
            pieces.append(rng.bytes(int(rng.integers(0, 40))))
        else:  # start bytes with absurd or plausible lengths
            pieces.append(bytes([0xA5, int(rng.integers(0, 256))]))
    return b"".join(pieces)


@pytest.mark.parametrize("bound", [P.MAX_PAYLOAD, 64, 24])
def test_c_and_python_parsers_agree_on_corrupted_streams(harness, bound):
    rng = np.random.default_rng(bound)
    for _trial in range(20):
        # ... ending in a frame behind a corrupted length byte (200): only the flush finds it
        tail = b"\xa5\xc8" + P.encode_frame(P.make_frame(1, 3, P.GetState(), 5))
        stream = _corrupted_stream(rng, 300) + tail
        cuts = np.sort(rng.integers(0, len(stream), 60))
        harness.cmd(f"M {bound}")
        py = P.FrameParser(bound)
        c_frames: list[dict] = []
        py_frames: list[P.Frame] = []
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)]):
            if b > a:
                c_frames += parse_c_output(harness.cmd("P " + stream[a:b].hex()))
                py_frames += py.feed(stream[a:b])
        c_frames += parse_c_output(harness.cmd("X"))
        py_frames += py.flush()
        assert [f["frame"] for f in c_frames] == py_frames
        assert sum(f["fields"] is not None for f in c_frames) == sum(_decodes(f) for f in py_frames)
        (stats,) = harness.cmd("S")
        s = py.stats
        assert stats.split()[1:] == [str(x) for x in (s.frames, s.garbage_bytes, s.bad_length, s.bad_crc, s.truncated)]
        assert s.frames > 20 and s.bad_crc > 0 and s.truncated + s.bad_length > 0  # every path exercised
        assert py_frames[-1] == P.make_frame(1, 3, P.GetState(), 5)


def _decodes(frame: P.Frame) -> bool:
    try:
        frame.message()
        return True
    except P.ProtocolError:
        return False


# ----------------------------------------------------------------------- libFuzzer


def _clang_fuzzer() -> tuple[str | None, str]:
    clang = shutil.which("clang")
    if clang is None:
        return None, "clang not found: the libFuzzer harness firmware/fuzz_parser.c needs clang -fsanitize=fuzzer"
    return clang, ""


# a fuzz campaign (a sanitizer build and 10^5 generated inputs, ~6 s of CPU): the slow lane,
# with the libFuzzer run below; the fast lane keeps the vectors and the random frames both ways
@pytest.mark.slow
def test_fuzz_driver_with_gcc_sanitizers(tmp_path):
    """fuzz_parser.c's checks on 10^5 generated inputs (valid, damaged, truncated frames, noise),
    built by gcc with AddressSanitizer and UBSan where available: runs where clang is absent."""
    if GCC is None:
        pytest.skip("gcc not found: the fuzz driver cannot be compiled on this machine")
    exe, sources = tmp_path / "fuzz_main", [str(FIRMWARE / "fuzz_parser.c"), str(FIRMWARE / "softnav_proto.c")]
    base = [GCC, *CFLAGS[:-1], "-O1", "-g", "-DSN_FUZZ_MAIN", "-o", str(exe), *sources]
    sanitizers = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
    if subprocess.run(base[:1] + sanitizers + base[1:], capture_output=True).returncode != 0:
        subprocess.run(base, check=True, capture_output=True)  # no sanitizer runtime here: the checks alone
    run = subprocess.run([str(exe), "100000"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "100000 inputs, no failure" in run.stdout, run.stderr[-2000:]


# 10 s of fuzzing plus a sanitizer build: the slow lane (.ci/run also fuzzes 30 s with
# run_fuzzer.sh, whose own test is below)
@pytest.mark.slow
def test_libfuzzer_parser_bounded_run(tmp_path):
    clang, why = _clang_fuzzer()
    if clang is None:
        pytest.skip(why)
    exe = tmp_path / "fuzz_parser"
    build = subprocess.run(
        [
            clang,
            "-std=c99",
            "-g",
            "-O1",
            "-fsanitize=fuzzer,address,undefined",
            "-o",
            str(exe),
            str(FIRMWARE / "fuzz_parser.c"),
            str(FIRMWARE / "softnav_proto.c"),
        ],
        capture_output=True,
        text=True,
    )
    if build.returncode != 0:
        pytest.skip(f"clang cannot build with -fsanitize=fuzzer here: {build.stderr.strip()[:200]}")
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for i, data in enumerate(_vectors().values()):
        (corpus / f"v{i}").write_bytes(bytes([255, 7]) + data)
    # no RSS limit, a 2048 MB one on single allocations: libFuzzer's RSS is the ru_maxrss this
    # pytest worker hands down across fork and exec (firmware/run_fuzzer.sh says why)
    args = ["-max_total_time=10", "-max_len=4096", "-rss_limit_mb=0", "-malloc_limit_mb=2048"]
    run = subprocess.run([str(exe), *args, str(corpus)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]


@pytest.mark.slow  # a sanitizer build and 3 s of fuzzing (~5.5 s of CPU); .ci/run runs the script for 30 s
def test_ci_fuzzer_script_runs_bounded_or_says_why_not(tmp_path):
    """firmware/run_fuzzer.sh (the CI's bounded libFuzzer run): a clean run, or a skip message."""
    run = subprocess.run(
        ["bash", str(FIRMWARE / "run_fuzzer.sh"), "3"], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    clang, _ = _clang_fuzzer()
    if clang is None:
        assert "libFuzzer skipped: clang not found" in run.stdout
    else:
        assert "libFuzzer: 3 s of firmware/fuzz_parser.c, no failure" in run.stdout or "skipped" in run.stdout
    assert not list(tmp_path.glob("crash-*"))
