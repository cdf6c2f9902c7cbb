"""``serial://PATH?baud=N``: COBS frames over a pyserial port.

PATH is a device (``/dev/ttyUSB0``, ``/dev/pts/3``, ``COM3``) or any pyserial
URL (``loop://``, ``socket://host:port``, ``rfc2217://host:port``), opened
with ``serial.serial_for_url``. Parameters: ``baud`` (default
:data:`bus.params.SERIAL_DEFAULT_BAUD`) and ``rate_hz``. Before opening, the
link checks the baud carries the schedule (:func:`bus.cobs_framing.load_report`)
and refuses, with the highest rate it can carry, when it does not. pyserial
URL options (``loop://?logging=debug``) cannot be passed through: a ``?``
starts this link's parameters.

:class:`FdPort` gives a raw file descriptor (the master side of a pty) the few
pyserial methods a :class:`bus.gateway.SerialGateway` uses.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import struct
import termios

import serial

from bus import cobs_framing, params
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport
from lucy_hil.errors import LinkError


class SerialLink(Link):
    """Host end of ``serial://``."""

    scheme = "serial"
    URL_PARAMS = {**RATE_PARAM,
                  "baud": f"bit rate, 8N1 (default {params.SERIAL_DEFAULT_BAUD})"}
    TARGET_HELP = ("a device path (/dev/ttyUSB0, COM3) or a pyserial URL (loop://, "
                   "socket://HOST:PORT, rfc2217://HOST:PORT)")

    def __init__(self, url: str, port: serial.SerialBase, baud: int,
                 rate_hz: int = params.RATE_HZ) -> None:
        super().__init__(url, cobs_framing.CobsFraming(), rate_hz)
        self.port = port
        self.baud = baud
        self._timeout_s: float | None = port.timeout
        try:
            self._fd: int | None = port.fileno()
        except Exception:  # loop://, socket:// and friends have no usable descriptor
            self._fd = None

    @classmethod
    def _parse(cls, u: LinkUrl) -> tuple[int, int]:
        if not u.target:
            raise LinkError(f"{u.url!r}: serial:// needs {cls.TARGET_HELP}")
        p = UrlParams(u, cls.URL_PARAMS)
        return p.int("baud", params.SERIAL_DEFAULT_BAUD, 50, 100_000_000), rate_param(p)

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        baud, rate = cls._parse(u)
        report = cobs_framing.load_report(baud, rate)
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> SerialLink:
        cls.check(u)
        baud, rate = cls._parse(u)
        try:
            port = serial.serial_for_url(u.target, baudrate=baud, timeout=0, write_timeout=0.5)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkError(f"{u.url!r}: cannot open {u.target!r}: {exc}") from None
        return cls(u.url, port, baud, rate)

    def load(self) -> LoadReport:
        return cobs_framing.load_report(self.baud, self.rate_hz)

    def _write_unit(self, unit: bytes) -> None:
        try:
            self.port.write(unit)
        except serial.SerialTimeoutException:
            raise LinkError(f"{self.url}: write timed out: nobody reads the port") from None
        except serial.SerialException as exc:
            raise LinkError(f"{self.url}: link lost: {exc}") from None

    def _read_unit(self, timeout_ns: int) -> bytes | None:
        port = self.port
        try:
            n = port.in_waiting
            if n:
                return bytes(port.read(n))
            if timeout_ns <= 0:
                return None
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], timeout_ns / 1e9)
                n = port.in_waiting if ready else 0
                return bytes(port.read(n)) if n else None
            t = timeout_ns / 1e9
            if self._timeout_s != t:
                port.timeout = t
                self._timeout_s = t
            data = port.read(1)
            if not data:
                return None
            n = port.in_waiting
            return bytes(data) + (bytes(port.read(n)) if n else b"")
        except serial.SerialException as exc:
            raise LinkError(f"{self.url}: link lost: {exc}") from None

    def _close(self) -> None:
        self.port.close()


class FdPort:
    """A non-blocking file descriptor with pyserial's ``read``/``write``/``in_waiting``.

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

    def write(self, data: bytes) -> int:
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
