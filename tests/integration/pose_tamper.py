"""A man in the middle of the host's link that rewrites the tracker's POSE replies.

    host clients --(PoseTamper: a Link)--> the real link (pty, serial, DirectLink) --> devices

Protocol v3 signs every frame with the session key (docs/protocol.md). The key is
``session_key(host_key, device_nonce, session, boot_id, addr)``; the host's secret travels
in its HELLO and the rest in the HELLO_REPLY, so a program that sees the handshake can
derive it (the threat model's passive listener), which is what this relay does: it reads
the tracker's HELLO and HELLO_REPLY, and re-signs every POSE it rewrites. The host's MAC
check then passes and only its own tracker checks (softnav.control.monitor) stand between
the forged readings and the pump.

``fault(pose, t) -> Pose | None`` sees each POSE with ``t`` = its tracker time since the
first POSE; it returns the replacement, or None to pass it on.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from softnav.plant import protocol as P


class PoseTamper:
    """A :class:`softnav.plant.link.Link` around ``inner`` that rewrites POSE replies by ``fault``."""

    def __init__(self, inner, fault: Callable, addr: int = P.TRACKER_ADDRESS) -> None:
        self.inner, self.fault, self.addr = inner, fault, addr
        self._up = P.FrameParser()  # host -> device
        self._down = P.FrameParser()  # device -> host
        self._out = bytearray()
        self._host_key: bytes | None = None
        self._key: bytes | None = None
        self._t0: float | None = None
        self.rewritten = 0
        self.onset_s: float | None = None  # tracker time of the first rewritten reading

    @property
    def timeout(self):
        return self.inner.timeout

    @timeout.setter
    def timeout(self, value) -> None:
        self.inner.timeout = value

    @property
    def in_waiting(self) -> int:
        return len(self._out) + self.inner.in_waiting

    def write(self, data: bytes):
        for frame in self._up.feed(bytes(data)):
            if frame.addr == self.addr and frame.msg_id == P.MsgId.HELLO:
                self._host_key = P.Hello.unpack(frame.payload).host_key
        return self.inner.write(data)

    def read(self, size: int = 1) -> bytes:
        if not self._out:
            for frame in self._down.feed(self.inner.read(max(1, self.inner.in_waiting))):
                self._out += P.encode_frame(self._relay(frame))
        data = bytes(self._out[:size])
        del self._out[:size]
        return data

    def _relay(self, frame: P.Frame) -> P.Frame:
        if frame.addr != self.addr:
            return frame
        if frame.msg_id == P.MsgId.HELLO_REPLY and self._host_key is not None:
            r = P.HelloReply.unpack(frame.payload)
            self._key = P.session_key(self._host_key, r.device_nonce, r.session, r.boot_id, self.addr)
            return frame
        if frame.msg_id != P.MsgId.POSE or self._key is None or not P.verify(frame, self._key):
            return frame
        pose = P.Pose.unpack(frame.payload)
        if self._t0 is None:
            self._t0 = pose.t_s
        forged = self.fault(pose, pose.t_s - self._t0)
        if forged is None:
            return frame
        if self.onset_s is None:
            self.onset_s = pose.t_s
        self.rewritten += 1
        return P.sign(P.Frame(frame.addr, frame.seq, frame.msg_id, forged.pack(), frame.session), self._key)

    def reset_input_buffer(self) -> None:
        self._out.clear()
        self.inner.reset_input_buffer()

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> "PoseTamper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def frozen(onset_s: float):
    """From ``onset_s`` on, the last reading before it again, with a running clock."""
    held: list = []

    def fault(pose, t):
        if t < onset_s:
            held[:] = [pose]
            return None
        return P.Pose(held[0].position_mm, held[0].axis, pose.t_s)

    return fault


def clock_jump(onset_s: float, jump_s: float = 10.0, offset_mm=(60.0, 0.0, 0.0)):
    """From ``onset_s`` on, the clock ``jump_s`` ahead and the position ``offset_mm`` off."""

    def fault(pose, t):
        if t < onset_s:
            return None
        return P.Pose(pose.position_mm + np.asarray(offset_mm), pose.axis, pose.t_s + jump_s)

    return fault


def drift(onset_s: float, rate_mm_s: float = 10.0, direction=(1.0, 0.0, 0.0)):
    """From ``onset_s`` on, the position drifting at ``rate_mm_s`` along ``direction``."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)

    def fault(pose, t):
        if t < onset_s:
            return None
        return P.Pose(pose.position_mm + rate_mm_s * (t - onset_s) * d, pose.axis, pose.t_s)

    return fault
