"""Byte links: a real serial port, a pty and ``loop://`` behind one interface.

The host opens any of them with :func:`open_link` (pyserial's ``serial_for_url``:
``/dev/ttyUSB0``, ``/dev/pts/7``, ``loop://``, ``socket://host:port``, ...). The
simulated device side of a pty is the master file descriptor, wrapped by
:class:`FdLink` so that it reads and writes like a pyserial port. Both are
context managers.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import select
import struct
import termios
import time
import tty
from typing import Protocol, runtime_checkable

import serial

from softnav.errors import SoftnavError

__all__ = [
    "DEFAULT_BAUDRATE",
    "TIOCGEXCL",
    "DeviceBusyError",
    "DeviceError",
    "ExclusiveSerial",
    "FdLink",
    "Link",
    "PtyPair",
    "open_link",
]

log = logging.getLogger(__name__)


class DeviceError(Exception):
    """Base of the errors a device client raises."""


class DeviceBusyError(DeviceError, SoftnavError):
    """HELLO refused (ERROR BUSY): another host holds a live session on the device.

    Nothing was changed on the device; this host has no session, sends nothing more
    (``vent()`` without a session is a no-op) and should exit (the CLI: one line, exit 2).
    """


DEFAULT_BAUDRATE = 115_200

#: Linux ioctl that reads a tty's exclusive-mode flag (not in the termios module)
TIOCGEXCL = 0x80045440


class ExclusiveSerial(serial.Serial):
    """A serial port (or pty slave) in the kernel's exclusive mode while open (``TIOCEXCL``).

    pyserial's ``exclusive=True`` takes an advisory ``flock`` that a program ignoring it
    never sees; with ``TIOCEXCL`` every later ``open()`` of the tty by another program
    fails with ``EBUSY`` (a process with ``CAP_SYS_ADMIN``, e.g. root, is still let in,
    and descriptors opened before stay valid). Cleared on close (``TIOCNXCL``), so the next
    host can open the port. Where the OS has no ``TIOCEXCL`` (or the path is no tty),
    the ``flock`` alone remains.
    """

    def open(self) -> None:
        """Open the port (pyserial's ``flock`` included), then set ``TIOCEXCL`` where the OS has it."""
        super().open()
        excl = getattr(termios, "TIOCEXCL", None)
        if excl is not None and self.fd is not None:
            try:
                fcntl.ioctl(self.fd, excl)
            except OSError as exc:  # not a tty: the flock alone
                log.debug("TIOCEXCL not set on %s: %s", self.port, exc)

    def close(self) -> None:
        """Clear ``TIOCEXCL`` (``TIOCNXCL``), then close the port."""
        nxcl = getattr(termios, "TIOCNXCL", None)
        if self.is_open and self.fd is not None and nxcl is not None:
            with contextlib.suppress(OSError):  # not a tty, or gone (a pulled USB adapter)
                fcntl.ioctl(self.fd, nxcl)
        super().close()


@runtime_checkable
class Link(Protocol):
    """The part of pyserial's ``SerialBase`` the clients and the server use.

    ``read(size)`` returns after ``size`` bytes or ``timeout`` seconds, whichever
    comes first (so ``read(max(1, link.in_waiting))`` waits for at least one byte).
    """

    timeout: float | None

    @property
    def in_waiting(self) -> int:
        """Number of received bytes ready to read without waiting."""
        ...

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes: fewer only when ``timeout`` seconds pass first."""
        ...

    def write(self, data: bytes) -> int | None:
        """Send ``data``; returns the number of bytes written, or None where the link does not count."""
        ...

    def reset_input_buffer(self) -> None:
        """Discard every received byte not read yet."""
        ...

    def close(self) -> None:
        """Release the port; the link is not used after."""
        ...


def open_link(
    url: str,
    baudrate: int = DEFAULT_BAUDRATE,
    timeout: float = 0.005,
    write_timeout: float | None = 0.1,
    exclusive: bool = True,
) -> serial.SerialBase:
    """Open a serial port, a pty slave or a pyserial URL such as ``loop://``.

    A device path (not a ``scheme://`` URL) is opened with an exclusive lock (``flock``,
    taken before anything on the port is touched) and put in the kernel's exclusive mode
    (``TIOCEXCL``, :class:`ExclusiveSerial`): a second host process that opens the same
    port gets :class:`~softnav.plant.clients.DeviceBusyError` at once and never reads the
    line, so it cannot take bytes of the first host's replies; a program that ignores the
    flock gets ``EBUSY`` from ``open()`` unless it is privileged. A program that still
    reaches the line is kept out by the protocol's session keys (docs/protocol.md, the
    threat model).

    Parameters
    ----------
    url : str
        Device path or pyserial URL.
    baudrate : int
        Ignored by ptys and ``loop://``.
    timeout : float
        Read timeout in seconds (a short poll interval; clients keep their own deadlines).
    write_timeout : float or None
        A write that cannot complete in this time raises ``serial.SerialTimeoutException``.
    exclusive : bool
        Lock a device path (default). False: share it (tests of a stray second host).

    Returns
    -------
    link : serial.SerialBase
        An open port; use it as a context manager to close it.

    Raises
    ------
    DeviceBusyError
        Another process holds the port's lock.
    """
    lock = exclusive if "://" not in url else None
    kw = dict(baudrate=baudrate, timeout=timeout, write_timeout=write_timeout, exclusive=lock)
    try:
        link = ExclusiveSerial(url, **kw) if lock else serial.serial_for_url(url, **kw)
    except serial.SerialException as exc:
        if lock and exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EBUSY):
            raise DeviceBusyError(
                f"device busy: port {url} is locked by another host process; nothing was sent to the device"
            ) from None
        raise
    log.debug("opened link %s%s", url, " (locked)" if lock else "")
    return link


class FdLink:
    """A raw file descriptor (e.g. a pty master) with pyserial's read semantics.

    Writes never block: bytes that do not fit in the kernel buffer are dropped
    (and counted), as a UART transmitter with nobody listening would lose them.

    Parameters
    ----------
    fd : int
        Open descriptor; set to non-blocking here.
    timeout : float or None
        Read timeout in seconds (None: block until ``size`` bytes).
    own : bool
        Close ``fd`` in :meth:`close`.
    """

    def __init__(self, fd: int, timeout: float | None = 0.005, own: bool = False) -> None:
        self.fd = fd
        self.timeout = timeout
        self.own = own
        self.dropped_bytes = 0
        os.set_blocking(fd, False)

    @property
    def in_waiting(self) -> int:
        """Bytes ready to read on ``fd`` (``FIONREAD``)."""
        buf = fcntl.ioctl(self.fd, termios.FIONREAD, b"\0\0\0\0")
        return struct.unpack("i", buf)[0]

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes, returning early only on timeout."""
        out = bytearray()
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        while len(out) < size:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.fd], [], [], wait)
            if ready:
                out += self._read_some(size - len(out))
            elif deadline is not None:
                break
        return bytes(out)

    def _read_some(self, size: int) -> bytes:
        try:
            return os.read(self.fd, size)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # pty: no slave open at the moment
                time.sleep(0.001)
                return b""
            raise

    def write(self, data: bytes) -> int:
        """Write what fits now; return the number of bytes written."""
        view = memoryview(data)
        written = 0
        while written < len(view):
            try:
                written += os.write(self.fd, view[written:])
            except (BlockingIOError, InterruptedError):
                break
        if written < len(view):
            self.dropped_bytes += len(view) - written
            log.debug("dropped %d bytes: output buffer full", len(view) - written)
        return written

    def reset_input_buffer(self) -> None:
        """Read and discard what ``fd`` holds now."""
        while self._read_some(4096):
            pass

    def close(self) -> None:
        """Close ``fd`` if the link owns it (``own``); idempotent."""
        if self.own and self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> "FdLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PtyPair:
    """A pseudo-terminal in raw mode: the device side keeps the master, a host opens the slave.

    The slave descriptor stays open for the pair's lifetime, so the master reads
    nothing (instead of failing) while no host has the slave open.

    Attributes
    ----------
    master, slave : int
        File descriptors.
    slave_path : str
        ``/dev/pts/N``, for :func:`open_link` or any serial terminal.
    """

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.slave_path = os.ttyname(self.slave)
        log.debug("pty pair %s", self.slave_path)

    def master_link(self, timeout: float | None = 0.005) -> FdLink:
        """An FdLink on the master (closed by the pair, not by the link)."""
        return FdLink(self.master, timeout=timeout, own=False)

    def close(self) -> None:
        """Close both descriptors; idempotent."""
        for name in ("master", "slave"):
            fd = getattr(self, name)
            if fd >= 0:
                os.close(fd)
                setattr(self, name, -1)

    def __enter__(self) -> "PtyPair":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
