"""Byte and frame ports: what a link end or a gateway reads and writes.

:class:`BytePort` is the few pyserial methods a serial gateway and the
in-process pairs use (``in_waiting``, ``read``, ``write``, ``close``): a
``serial.Serial`` is one, and so are :class:`FdPort` (a raw descriptor, the
master side of a pty), :class:`TcpServerPort` (a listening socket serving one
host at a time) and the medium's wrappers (:mod:`bus.medium`). mypy checks
each against the protocol. :class:`FramePort` is python-can's ``send`` /
``recv`` / ``shutdown`` for CAN: a ``can.BusABC`` is one.

:func:`open_pty` is the one place a pseudo-terminal pair is made.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import socket
import struct
import termios
import time
import tty
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from bus import params
from lucy_hil.errors import LinkError

if TYPE_CHECKING:
    import can


@runtime_checkable
class BytePort(Protocol):
    """A byte stream read and written without blocking (pyserial's subset)."""

    @property
    def in_waiting(self) -> int:
        """Bytes ready to read now."""

    def read(self, n: int) -> bytes:
        """Up to ``n`` bytes ready now (``b""`` when none)."""

    def write(self, data: bytes, /) -> int | None:
        """Send ``data``; returns the bytes taken (pyserial may return None)."""

    def close(self) -> None:
        """Release the port."""


@runtime_checkable
class FramePort(Protocol):
    """A CAN bus (python-can's ``BusABC`` subset)."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put one frame on the bus."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, waiting at most ``timeout`` s (None when none came)."""

    def shutdown(self) -> None:
        """Release the bus."""


class _WholeWrites:
    """Writes that never block and never cut a frame: what the kernel does not take
    at once waits (:attr:`_rest`, the end of one write at most) and is sent before
    anything else; a write that finds such a rest still waiting is dropped whole and
    counted (:attr:`dropped_writes`, :attr:`dropped_bytes`). A serial gateway writes
    one reply per call, so a reader that stops reading loses whole replies, each
    counted, and one that reads on gets every reply it is sent intact."""

    dropped_writes: int
    dropped_bytes: int
    _rest: bytes

    def _send_now(self, data: bytes | memoryview) -> int:  # pragma: no cover - overridden
        """Bytes of ``data`` the kernel took without waiting (0 when none)."""
        raise NotImplementedError

    @property
    def rest_pending(self) -> bool:
        """Whether the end of a write waits for the kernel to take it (wait until the
        descriptor is writable, then :meth:`flush_rest`)."""
        return bool(self._rest)

    def flush_rest(self) -> bool:
        """Send what is left of the previous write; True when nothing is left."""
        rest = self._rest
        if rest:
            self._rest = rest[self._send_now(rest):]
        return not self._rest

    def write(self, data: bytes, /) -> int:
        if not self.flush_rest():
            self.dropped_writes += 1
            self.dropped_bytes += len(data)
            return 0
        n = self._send_now(data)
        if n == 0 and data:
            self.dropped_writes += 1
            self.dropped_bytes += len(data)
            return 0
        if n < len(data):
            self._rest = bytes(data[n:])
        return len(data)


class FdPort(_WholeWrites):
    """A non-blocking file descriptor as a :class:`BytePort` (the master side of a pty).

    Writes never block: a reply the other side does not drain is dropped whole and
    counted (:class:`_WholeWrites`). The descriptor is closed by :meth:`close` only
    when ``owns`` is true.
    """

    def __init__(self, fd: int, owns: bool = True) -> None:
        self.fd = fd
        self.owns = owns
        self.dropped_writes = 0
        self.dropped_bytes = 0
        self._rest = b""
        os.set_blocking(fd, False)

    @property
    def in_waiting(self) -> int:
        if self._rest:
            self.flush_rest()
        buf = fcntl.ioctl(self.fd, termios.FIONREAD, b"\0\0\0\0")
        return int(struct.unpack("i", buf)[0])

    def read(self, n: int) -> bytes:
        try:
            return os.read(self.fd, n)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO: the other side of a pty closed
            if exc.errno == errno.EIO:
                return b""
            raise

    def _send_now(self, data: bytes | memoryview) -> int:
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:  # EIO: nobody holds the other side of the pty
            if exc.errno == errno.EIO:
                return 0
            raise

    def fileno(self) -> int:
        return self.fd

    def close(self) -> None:
        if self.owns and self.fd >= 0:
            os.close(self.fd)
        self.fd = -1


class PtyPair:
    """A pseudo-terminal pair (:func:`open_pty`): :attr:`master` as an :class:`FdPort`,
    the slave's device path :attr:`path`, and (``keep_slave``) the slave's
    descriptor held open so the pty survives a host that comes and goes."""

    def __init__(self, master: FdPort, path: str, slave_fd: int | None) -> None:
        self.master = master
        self.path = path
        self._slave_fd = slave_fd

    def close(self) -> None:
        self.master.close()
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None


def open_pty(url: str, keep_slave: bool = False) -> PtyPair:
    """A new pty pair, the slave raw (8 bits, no echo, no line editing) before anyone
    opens it; :class:`LinkError` naming ``url`` when the system has none to give."""
    try:
        master, slave = os.openpty()
    except OSError as exc:
        raise LinkError(f"{url!r}: cannot open a pty pair: {exc.strerror}") from None
    try:
        tty.setraw(slave)
        path = os.ttyname(slave)
    except OSError as exc:
        os.close(master)
        os.close(slave)
        raise LinkError(f"{url!r}: cannot set up a pty pair: {exc.strerror}") from None
    if not keep_slave:
        os.close(slave)
    return PtyPair(FdPort(master), path, slave if keep_slave else None)


#: Most bytes a :class:`TcpServerPort` takes in ahead of its gateway's reads (and reads
#: at once).
TCP_HELD_BYTES = 1 << 16


class TcpServerPort(_WholeWrites):
    """A listening TCP socket as a :class:`BytePort` for a serial gateway: it serves
    one host connection at a time (``tcp://HOST:PORT``, pyserial ``socket://``).

    Nothing here blocks: the listener and the connection are non-blocking, an idle
    poll leaves the host connected, and a reply the host does not drain is dropped
    whole and counted (:class:`_WholeWrites`). While a host is connected and has
    sent something within :data:`bus.params.TCP_HOST_SILENT_NS`, another one is
    accepted (within :data:`bus.params.TCP_ACCEPT_EVERY_NS`) and closed at once (it
    reads end-of-file; :attr:`refused` counts them) rather than left waiting in the
    backlog; a host silent for longer is taken for gone (a half-open connection whose
    machine vanished) and the newcomer replaces it. While none is connected nothing
    arrives and replies are dropped. :meth:`fileno` is the descriptor to wait on: the
    connection's, else the listener's (a new host)."""

    def __init__(self, bind: str, port: int) -> None:
        # an IPv6 address (``::1``, ``::``) listens on IPv6; a name or IPv4 address on IPv4
        family = socket.AF_INET6 if ":" in bind else socket.AF_INET
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((bind, port))
            self.listener.listen(4)
        except OSError:
            self.listener.close()
            raise
        self.listener.setblocking(False)
        self.address: tuple[str, int] = self.listener.getsockname()[:2]
        self.conn: socket.socket | None = None
        self.connections = 0
        #: Hosts that connected while another was served (closed at once).
        self.refused = 0
        self._heard_ns = 0  # wall clock of the newest bytes from the host
        self._looked_ns = 0  # wall clock of the last look for a newcomer
        # whether the connection holds bytes (or its end): a look that finds nothing
        # costs 1.1 us, a recv that finds nothing 2.3 us (an exception)
        self._readable = select.poll()
        self.dropped_writes = 0
        self.dropped_bytes = 0
        self._rest = b""
        self._buf = bytearray()

    def _accept(self) -> None:
        if self.conn is not None:  # a host served: look for a newcomer now and then
            now = time.monotonic_ns()
            if now - self._looked_ns < params.TCP_ACCEPT_EVERY_NS:
                return
            self._looked_ns = now
        while True:
            try:
                conn, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNABORTED: the host gave up before we took it
                continue
            if self.conn is not None:
                if time.monotonic_ns() - self._heard_ns < params.TCP_HOST_SILENT_NS:
                    conn.close()  # one host at a time: the second reads end-of-file
                    self.refused += 1
                    continue
                self._drop()  # the host went silent long ago: the newcomer takes over
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._readable.register(conn, select.POLLIN)
            self.conn = conn
            self.connections += 1
            self._heard_ns = time.monotonic_ns()
            self._rest = b""  # the end of a reply meant for the previous host
            self._buf.clear()  # and what it sent but nobody read: not the newcomer's

    def _drop(self) -> None:
        if self.conn is not None:
            self._readable.unregister(self.conn)
            self.conn.close()
            self.conn = None
        self._rest = b""

    @property
    def in_waiting(self) -> int:
        self._accept()
        conn = self.conn
        if conn is not None:
            if self._rest:
                self.flush_rest()
            # what the gateway has not read yet bounds what is taken in (a flood waits in
            # the kernel and slows its sender: TCP's flow control)
            if len(self._buf) < TCP_HELD_BYTES and self._readable.poll(0):
                try:
                    data = conn.recv(TCP_HELD_BYTES)
                    if data:
                        self._buf += data
                        self._heard_ns = time.monotonic_ns()
                    else:
                        self._drop()  # the host hung up
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:  # reset by the host
                    self._drop()
        return len(self._buf)

    def read(self, n: int) -> bytes:
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def write(self, data: bytes, /) -> int:
        if self.conn is None:
            return 0
        return super().write(data)

    def _send_now(self, data: bytes | memoryview) -> int:
        conn = self.conn
        if conn is None:
            return 0
        try:
            return conn.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop()
            return 0

    def fileno(self) -> int:
        conn = self.conn
        return conn.fileno() if conn is not None else self.listener.fileno()

    def wait_fds(self) -> list[int]:
        """Every descriptor to wait on: the connection's and the listener's, so a
        second host is answered (refused, or taken in for a silent one) while the
        first is quiet, not left in the backlog until the first sends."""
        conn = self.conn
        listener = self.listener.fileno()
        return [conn.fileno(), listener] if conn is not None else [listener]

    def close(self) -> None:
        self._drop()
        self.listener.close()


def wait_fds_of(port: Any) -> list[int]:
    """The descriptors to ``select`` on for ``port`` (its ``wait_fds()`` if it has
    more than one, else :func:`fileno_of`'s), empty when it has none."""
    more = getattr(port, "wait_fds", None)
    if more is not None:
        return list(more())
    fd = fileno_of(port)
    return [] if fd is None else [fd]


def fileno_of(port: Any) -> int | None:
    """The descriptor to ``select`` on for ``port``, or None (loop://, sockets of
    pyserial URLs and wrappers without one)."""
    try:
        fd = port.fileno()
    except Exception:  # loop://, socket:// and friends have no usable descriptor
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None
