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
import tty
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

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


class FdPort:
    """A non-blocking file descriptor as a :class:`BytePort` (the master side of a pty).

    Writes that the other side does not drain are dropped (``dropped_bytes``)
    rather than block the caller. The descriptor is closed by :meth:`close` only
    when ``owns`` is true.
    """

    def __init__(self, fd: int, owns: bool = True) -> None:
        self.fd = fd
        self.owns = owns
        self.dropped_bytes = 0
        os.set_blocking(fd, False)

    @property
    def in_waiting(self) -> int:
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

    def write(self, data: bytes, /) -> int:
        view = memoryview(data)
        done = 0
        while done < len(view):
            try:
                done += os.write(self.fd, view[done:])
            except BlockingIOError:
                if not select.select([], [self.fd], [], 0.01)[1]:
                    self.dropped_bytes += len(view) - done
                    break
        return done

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


class TcpServerPort:
    """A listening TCP socket as a :class:`BytePort` for a serial gateway: it accepts
    one host at a time (pyserial ``socket://`` URLs); while none is connected
    nothing arrives and replies are dropped."""

    def __init__(self, bind: str, port: int) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((bind, port))
            self.listener.listen(1)
        except OSError:
            self.listener.close()
            raise
        self.listener.setblocking(False)
        self.address: tuple[str, int] = self.listener.getsockname()[:2]
        self.conn: socket.socket | None = None
        self.connections = 0
        self._buf = bytearray()

    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.05)  # sends; receives never block (MSG_DONTWAIT)
        self.conn = conn
        self.connections += 1

    def _drop(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    @property
    def in_waiting(self) -> int:
        if self.conn is None:
            self._accept()
        if self.conn is not None:
            try:
                data = self.conn.recv(65536, socket.MSG_DONTWAIT)
                if data:
                    self._buf += data
                else:
                    self._drop()  # the host hung up
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop()
        return len(self._buf)

    def read(self, n: int) -> bytes:
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def write(self, data: bytes, /) -> int:
        if self.conn is None:
            return 0
        try:
            self.conn.sendall(data)
        except OSError:
            self._drop()
            return 0
        return len(data)

    def close(self) -> None:
        self._drop()
        self.listener.close()


def fileno_of(port: Any) -> int | None:
    """The descriptor to ``select`` on for ``port``, or None (loop://, sockets of
    pyserial URLs and wrappers without one)."""
    try:
        fd = port.fileno()
    except Exception:  # loop://, socket:// and friends have no usable descriptor
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None
