"""Host side of the link (protocol version 3): sessions, request/reply with retries,
reset detection, safe failure.

``hello()`` opens a session (a fresh secret from the OS random source; the session key
from it and the device's nonce, :class:`~softnav.plant.protocol.HostSession`); every
later request carries the session id and its MAC, and a reply counts only if it carries
the request's address, session id and sequence number, the expected message id (or
ERROR) and a valid tag under the session key (or, unsigned, an ERROR or the ACK of a
VENT: the device's answers outside a session, which can only stop this host); anything
else on the line (another host's traffic, late replies, forgeries) is discarded. A
HELLO refused because another host holds the device raises :class:`DeviceBusyError`
(a :class:`~softnav.errors.SoftnavError`: one line, exit code 2). Each request gets a
new sequence number; a retry resends the identical frame, so a device that did receive
the first copy answers the duplicate from its reply cache without applying it twice.
The clients never flush the port's input (on a shared line that would discard another
host's replies): stale bytes are parsed and dropped by the matching rule.

The clients are not thread-safe: one control loop owns them. They send no
heartbeats on their own; the control loop must, so that the pump's watchdog
vents when the loop itself stalls.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import serial

from . import protocol as P
from .link import DeviceBusyError, DeviceError, Link

__all__ = [
    "ClientStats",
    "DeviceBusyError",
    "DeviceError",
    "DeviceRefusedError",
    "DeviceResetError",
    "LinkError",
    "PumpClient",
    "TrackerClient",
]

log = logging.getLogger(__name__)


class LinkError(DeviceError):
    """No valid reply after all retries (the pump client has tried to vent)."""


class DeviceResetError(DeviceError):
    """The device's boot id changed: it rebooted; call ``hello()`` again deliberately."""


class DeviceRefusedError(DeviceError):
    """The device answered ERROR; the request had no effect."""

    def __init__(self, code: int, msg_id: int) -> None:
        self.code = code
        self.msg_id = msg_id
        try:
            name = P.ErrorCode(code).name
        except ValueError:
            name = f"code {code}"
        super().__init__(f"device refused message 0x{msg_id:02X}: {name}")


@dataclass
class ClientStats:
    """Counters of one client."""

    requests: int = 0
    attempts: int = 0
    timeouts: int = 0
    discarded: int = 0
    link_errors: int = 0


class _Client:
    """Request/reply over a Link with ``retries`` resends of ``timeout_s`` each."""

    kind: P.DeviceKind

    def __init__(
        self, link: Link, address: int, retries: int = 3, timeout_s: float = 0.05, seq_start: int | None = None
    ) -> None:
        if retries < 0 or not timeout_s > 0:
            raise ValueError(f"need retries >= 0 and timeout_s > 0, got {retries}, {timeout_s}")
        self.link = link
        self.address = address
        self.retries = int(retries)
        self.timeout_s = float(timeout_s)
        self.stats = ClientStats()
        self.boot_id: int | None = None
        self.info: P.HelloReply | None = None
        # random first sequence number, HELLO nonce and secret: two hosts' HELLOs differ
        self._host = P.HostSession(address, seq_start)
        self._parser = P.FrameParser()
        link.timeout = min(0.005, self.timeout_s / 5)

    @property
    def session(self) -> int:
        """The open session's id (0: none)."""
        return self._host.session

    # ---- handshake shared by both devices
    def hello(self) -> P.HelloReply:
        """Handshake: open a session; learn the boot id, chamber count and limits.

        In an open session this is the owner's re-HELLO (signed): the pump vents, then
        a new session opens.

        Raises
        ------
        DeviceBusyError
            Another host's session is alive on the device (nothing changed).
        """
        frame = self._host.hello()
        try:
            # _exchange returns only the REPLY_TO type of the request (an ERROR reply raises)
            reply = cast(P.HelloReply, self._send(frame, P.MsgId.HELLO, check_boot=False))
        except DeviceRefusedError as exc:
            if exc.code == P.ErrorCode.BUSY:
                raise DeviceBusyError(
                    f"device 0x{self.address:02X} is busy: another host holds its session; "
                    "nothing was sent to the device (wait for that run to end or stop it)"
                ) from None
            raise
        if reply.session == P.NO_SESSION:
            raise DeviceError(f"HELLO_REPLY with session {reply.session}: not ours")
        if reply.version != P.PROTOCOL_VERSION:
            raise DeviceError(f"device speaks protocol {reply.version}, host {P.PROTOCOL_VERSION}")
        if reply.kind != self.kind:
            raise DeviceError(f"address 0x{self.address:02X} is a {reply.kind}, expected {self.kind.name}")
        if self.boot_id is not None and reply.boot_id != self.boot_id:
            log.warning(
                "device 0x%02X rebooted (boot id %d -> %d); new session", self.address, self.boot_id, reply.boot_id
            )
        self.boot_id = reply.boot_id
        self.info = reply
        self._host.open(reply)
        self._parser = P.FrameParser(P.reply_payload_bound(max(reply.n_chambers, P.MAX_CHAMBERS)))
        return reply

    def heartbeat(self) -> None:
        """Tell the device the host is alive (keeps the session and the pump watchdog alive)."""
        self._exchange(P.Heartbeat())

    def close(self) -> None:
        """End the session (BYE: the pump vents); another host may HELLO at once. No-op without a session."""
        if self.session == P.NO_SESSION:
            return
        try:
            self._exchange(P.Bye())
        finally:
            self._host.close()

    # ---- request/reply
    def _exchange(self, message: P.Message, check_boot: bool = True) -> P.Message:
        return self._send(self._host.request(message), message.MSG_ID, check_boot)

    def _send(self, frame: P.Frame, msg_id: int, check_boot: bool = True) -> P.Message:
        data = P.encode_frame(frame)
        self.stats.requests += 1
        for attempt in range(1 + self.retries):
            reply = self._attempt(data, frame)
            if reply is not None:
                break
            self.stats.timeouts += 1
            log.debug("no reply to 0x%02X seq %d (attempt %d)", msg_id, frame.seq, attempt + 1)
        else:
            self.stats.link_errors += 1
            raise LinkError(
                f"no reply from device 0x{self.address:02X} to message 0x{msg_id:02X} after {1 + self.retries} attempts"
            )
        if check_boot:
            self._check_boot(reply)
        if isinstance(reply, P.Error):
            raise DeviceRefusedError(reply.code, reply.msg_id)
        if isinstance(reply, P.Ack) and reply.msg_id != msg_id:
            raise DeviceError(f"ACK for 0x{reply.msg_id:02X}, sent 0x{msg_id:02X}")
        return reply

    def _attempt(self, data: bytes, request: P.Frame) -> P.Message | None:
        self._parser.reset()
        self.stats.attempts += 1
        try:
            self.link.write(data)
        except (serial.SerialException, OSError) as exc:  # SerialTimeoutException included
            log.debug("write failed: %s", exc)
            return None
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            reply = self._match(self._parser.feed(self._read()), request)
            if reply is not None:
                return reply
        return self._match(self._parser.flush(), request)

    def _read(self) -> bytes:
        try:
            return self.link.read(max(1, self.link.in_waiting))
        except (serial.SerialException, OSError) as exc:
            log.debug("read failed: %s", exc)
            time.sleep(self.link.timeout or 0.001)
            return b""

    def _match(self, frames: list[P.Frame], request: P.Frame) -> P.Message | None:
        for frame in frames:
            if (
                frame.addr != self.address
                or frame.session != request.session
                or frame.seq != request.seq
                or frame.msg_id not in (P.REPLY_TO[request.msg_id], P.MsgId.ERROR)
                or not self._authentic(frame, request)
            ):
                self.stats.discarded += 1
                continue
            try:
                return frame.message()
            except P.ProtocolError as exc:
                self.stats.discarded += 1
                log.debug("undecodable reply discarded: %s", exc)
        return None

    def _authentic(self, frame: P.Frame, request: P.Frame) -> bool:
        """A reply signed with the session key (a HELLO_REPLY: with the key it implies); or the
        device's unsigned answers outside a session, which can only stop this host: an ERROR,
        the ACK of a VENT."""
        if frame.msg_id == P.MsgId.HELLO_REPLY:
            return self._host.hello_matches(frame)
        if P.verify(frame, self._host.key):
            return True
        unsigned_ok = frame.msg_id == P.MsgId.ERROR or request.msg_id == P.MsgId.VENT
        return unsigned_ok and frame.tag == P.NO_TAG

    def _check_boot(self, reply: P.Message) -> None:
        boot_id = getattr(reply, "boot_id", None)
        if boot_id is None:
            return
        if self.boot_id is None:
            return  # no session yet (e.g. a vent before hello): nothing to compare
        if boot_id != self.boot_id:
            raise DeviceResetError(f"device 0x{self.address:02X} rebooted: boot id {self.boot_id} -> {boot_id}")


class PumpClient(_Client):
    """Host handle of the pump.

    Parameters
    ----------
    link : Link
        Open port (``open_link(...)``).
    retries : int
        Resends after the first attempt (``1 + retries`` attempts in all).
    timeout_s : float
        Wait for a reply per attempt.
    u_max_kpa : float, optional
        Host-side limit; the effective limit is the smaller of it and the device's.
    address : int
    """

    kind = P.DeviceKind.PUMP

    def __init__(
        self,
        link: Link,
        retries: int = 3,
        timeout_s: float = 0.05,
        u_max_kpa: float | None = None,
        address: int = P.PUMP_ADDRESS,
    ) -> None:
        super().__init__(link, address, retries, timeout_s)
        self.host_u_max_kpa = u_max_kpa
        #: the last VENT was acknowledged by the pump and nothing was commanded since
        self.vent_confirmed = False

    @property
    def n_chambers(self) -> int:
        """Number of chambers the pump reported in HELLO (DeviceError before :meth:`hello`)."""
        return self._session().n_chambers

    @property
    def u_max_kpa(self) -> float:
        """The setpoint limit the host enforces before sending."""
        device = self._session().u_max_kpa
        return device if self.host_u_max_kpa is None else min(device, self.host_u_max_kpa)

    @property
    def slew_kpa_s(self) -> float:
        """The device-side slew limit of the setpoints (HELLO_REPLY)."""
        return self._session().slew_kpa_s

    @property
    def watchdog_s(self) -> float:
        """The device watchdog: the session closes (and an armed pump vents) after this long quiet."""
        return self._session().watchdog_s

    def arm(self) -> None:
        """Enable actuation at 0 kPa (refused, FAULT_LATCHED, while a fault is latched: ``reset_fault`` first)."""
        self.vent_confirmed = False
        self._safe(P.Arm())

    def reset_fault(self, fault: int | str) -> None:
        """Clear the latched fault ``fault`` (a FaultCode, its number or its name, e.g. ``"WATCHDOG"``).

        Never automatic: the operator names the fault they saw. The device refuses
        (DeviceRefusedError, FAULT_MISMATCH) if a different fault, or none, is latched.
        Needs a session (``hello()``); ARM afterwards to actuate again.
        """
        code = P.FaultCode[fault.upper()] if isinstance(fault, str) else P.FaultCode(int(fault))
        if code == P.FaultCode.NONE:
            raise ValueError("name the latched fault to reset, not NONE")
        self._safe(P.ResetFault(int(code)))

    def tare(self, sleep: Callable[[float], None] = time.sleep, wait_s: float | None = None) -> bool:
        """Zero the pump's pressure sensors at atmosphere (TARE; docs/protocol.md, section 6).

        The pump takes the zero only disarmed and vented for ``protocol.TARE_SETTLE_S``: while it
        answers NOT_SETTLED, this heartbeats and waits by ``sleep`` (the loop's: a fake clock's in
        fast runs), at most ``wait_s`` (default: the settle time plus the averaging window, twice);
        then, or on any other refusal, DeviceRefusedError. Needs a session, before ``arm()``.
        Returns True when the zero was taken, False from a device without TARE (ERROR
        UNKNOWN_MESSAGE: its sensors stay as they are, logged).
        """
        budget = 2.0 * (P.TARE_SETTLE_S + P.TARE_WINDOW_S) if wait_s is None else wait_s
        step = min(0.05, self.watchdog_s / 4.0)
        waited = 0.0
        while True:
            try:
                self._safe(P.Tare())
                return True
            except DeviceRefusedError as exc:
                if exc.code == P.ErrorCode.UNKNOWN_MESSAGE:
                    log.warning("pump 0x%02X has no TARE: its pressure sensors are not zeroed", self.address)
                    return False
                if exc.code != P.ErrorCode.NOT_SETTLED or waited >= budget:
                    raise
            self.heartbeat()  # the session stays alive while the chambers settle
            sleep(step)
            waited += step

    def vent(self) -> None:
        """Disarm and vent all chambers to 0 kPa (no-op without a session: a host that holds
        none, e.g. after DeviceBusyError, must not touch another host's run)."""
        if self.session == P.NO_SESSION:
            log.info("vent skipped: no session on pump 0x%02X", self.address)
            return
        self._exchange(P.Vent())
        self.vent_confirmed = True

    def close(self) -> None:
        """BYE (the pump vents as the session ends); an acknowledged BYE confirms the vent."""
        had_session = self.session != P.NO_SESSION
        super().close()
        if had_session:
            self.vent_confirmed = True

    def vent_report(self) -> str:
        """What the host may say about the pump after its last vent: ``"pump vented"`` only
        after an acknowledged VENT, else that the device watchdog vents within its time."""
        if self.vent_confirmed:
            return "pump vented"
        within = f" within {self.info.watchdog_s:g} s" if self.info is not None else ""
        return f"vent not confirmed: the device watchdog vents{within}"

    def set_pressure(self, u) -> None:
        """Command absolute chamber pressures.

        Parameters
        ----------
        u : (n,) float
            Setpoints in kPa, each finite and within ``[0, u_max_kpa]``
            (checked here, before anything is sent; ValueError otherwise).
        """
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.n_chambers,):
            raise ValueError(f"u must have shape ({self.n_chambers},), got {u.shape}")
        limit = self.u_max_kpa
        if not (np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= limit)):
            raise ValueError(f"setpoints {u.tolist()} outside [0, {limit}] kPa")
        self.vent_confirmed = False
        self._safe(P.SetPressure(u))

    def heartbeat(self) -> None:
        """Send HEARTBEAT: keeps the session open against the pump's watchdog (``watchdog_s``)."""
        self._safe(P.Heartbeat())

    def state(self) -> P.State:
        """Measured pressures, setpoints, volumes, armed flag, fault code, boot id."""
        return cast(P.State, self._safe(P.GetState()))  # the REPLY_TO type (see hello)

    def _session(self) -> P.HelloReply:
        if self.info is None:
            raise DeviceError("call hello() first")
        return self.info

    def _safe(self, message: P.Message) -> P.Message:
        """Exchange; on a link failure try to vent before re-raising."""
        try:
            return self._exchange(message)
        except LinkError:
            self._try_vent()
            raise

    def _try_vent(self) -> None:
        if self.session == P.NO_SESSION:
            return
        try:
            self.vent()
            log.warning("link failure: pump vented")
        except DeviceError as exc:
            log.error("link failure: vent not confirmed (%s); relying on the device watchdog", exc)


class TrackerClient(_Client):
    """Host handle of the EM tracker (same retry and discard rules as the pump)."""

    kind = P.DeviceKind.TRACKER

    def __init__(self, link: Link, retries: int = 3, timeout_s: float = 0.05, address: int = P.TRACKER_ADDRESS) -> None:
        super().__init__(link, address, retries, timeout_s)

    def pose(self) -> P.Pose:
        """One tip pose reading: ``position_mm`` (3,), ``axis`` (3,), tracker time ``t_s``
        (alias ``timestamp_s``); NaN where the tracker reported no valid value."""
        return cast(P.Pose, self._exchange(P.GetPose()))  # the REPLY_TO type (see hello)
