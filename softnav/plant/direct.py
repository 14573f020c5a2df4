"""The simulated devices on a fake clock, reached through the real protocol clients.

:class:`DirectLink` is a :class:`~softnav.plant.link.Link` that hands every frame the
host writes straight to the device of its address (``device.handle``, the real
firmware: sessions, arming, setpoint checks, watchdog, faults) and buffers the encoded
reply for the next read. No thread, no pty, no real time: the devices live on a
:class:`FakeClock` that only :meth:`FakeClock.sleep` advances, ticking every device
(and its watchdog) every ``tick_s`` on the way. A run is then as fast as the plant can
be evaluated, and exactly repeatable. Used by ``softnav probe`` with
``probe.realtime: false`` and by the tests.
"""

from __future__ import annotations

from collections.abc import Iterable

from . import protocol as P
from .framing import Device

__all__ = ["DirectLink", "FakeClock"]


class FakeClock:
    """Seconds that pass only in :meth:`sleep`, ticking the devices every ``tick_s``."""

    def __init__(self, tick_s: float = 0.002) -> None:
        if not tick_s > 0:
            raise ValueError(f"tick_s must be > 0, got {tick_s}")
        self.t = 0.0
        self.tick_s = float(tick_s)
        self.devices: list[Device] = []

    def __call__(self) -> float:
        """The current time (s)."""
        return self.t

    def sleep(self, seconds: float) -> None:
        """Advance the clock by ``seconds``, ticking the devices on the way."""
        end = self.t + max(0.0, float(seconds))
        while self.t < end:
            dt = min(self.tick_s, end - self.t)
            self.t = end if dt == end - self.t else self.t + dt  # lands on ``end`` exactly
            for device in self.devices:
                device.check_watchdog()
                device.tick(dt)


class DirectLink:
    """A byte link whose far end is ``devices`` themselves (see the module docstring)."""

    def __init__(self, devices: Iterable[Device]) -> None:
        self.devices = {d.address: d for d in devices}
        bound = P.request_payload_bound(max(d.n_chambers for d in self.devices.values()))
        self._parser = P.FrameParser(max_payload=bound)
        self._out = bytearray()
        self.timeout: float | None = 0.0

    @property
    def in_waiting(self) -> int:
        """Bytes of replies not yet read."""
        return len(self._out)

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes of the devices' replies."""
        data = bytes(self._out[:size])
        del self._out[:size]
        return data

    def write(self, data: bytes) -> int:
        """Hand the frames in ``data`` to their devices and queue the replies."""
        for frame in self._parser.feed(bytes(data)) + self._parser.flush():
            device = self.devices.get(frame.addr)
            reply = device.handle(frame) if device is not None else None
            if reply is not None:
                self._out += P.encode_frame(reply)
        return len(data)

    def reset_input_buffer(self) -> None:
        """Drop the unread replies."""
        self._out.clear()

    def close(self) -> None:
        """Drop the unread replies."""
        self._out.clear()

    def __enter__(self) -> "DirectLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
