"""``serial://PATH?baudrate=N``: COBS frames over a pyserial port.

PATH is a device (``/dev/ttyUSB0``, ``/dev/pts/3``, ``COM3``) or any pyserial
URL (``loop://``, ``socket://host:port``, ``rfc2217://host:port``), opened
with ``serial.serial_for_url``. The link's own parameters: ``baudrate``
(pyserial's name; ``baud`` is the same, default
:data:`bus.params.SERIAL_DEFAULT_BAUD`) and ``rate_hz``. Every other parameter
is pyserial's and is handed to it:

* port settings, ``serial.Serial``'s keyword arguments: ``parity`` (N, E, O, M,
  S), ``stopbits`` (1, 1.5, 2), ``xonxoff``, ``rtscts``, ``dsrdtr``,
  ``exclusive``, ``inter_byte_timeout``, ``bytesize`` (8 only: COBS frames are
  bytes);
* the options of the pyserial URL handler PATH names (:data:`PYSERIAL_URL_OPTIONS`:
  ``socket://HOST:PORT`` and ``loop://`` take ``logging``, ``rfc2217://`` also
  ``ign_set_control``, ``poll_modem``, ``timeout``; ``spy://`` ``file``,
  ``color``, ``raw``, ``all``; ...), put back into that URL's own query:
  ``serial://socket://127.0.0.1:5555?logging=debug`` opens
  ``socket://127.0.0.1:5555?logging=debug``.

A name neither the link nor pyserial takes is refused naming both lists;
``timeout`` and ``write_timeout`` are the link's (it never blocks on a read).
Before opening, the link checks, without opening anything, the settings
(pyserial validates them on a port it does not open) and that the baud
carries the schedule at the settings' bits per byte
(:func:`bus.cobs_framing.load_report`), refusing with the highest rate it
can carry when it does not.

Its :data:`SCHEME` (the link registry, :mod:`bus.scheme`) also owns the robot
end ``lucy-hil serve`` answers on (``serial://pty``: a new pty pair whose slave
device the host opens; ``serial:///dev/ttyX``: a device) and the in-process
pairing (``serial://pty``: a pty pair made here, both ends read exactly what
the other wrote before, :class:`bus.medium.SettledPort`).
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import socket
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlencode

import serial

from bus import cobs_framing, params
from bus.gateway import SerialGateway
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport
from bus.medium import Clock, Medium, MediumBytePort, SettledPort
from bus.ports import BytePort, fileno_of, open_pty
from bus.scheme import LinkPair, LinkScheme, RobotEnd, no_options
from lucy_hil.errors import LinkError

#: Most bytes one direct read of a pyserial port's descriptor takes (a TELEMETRY reply is
#: some 220).
RAW_READ_BYTES = 1 << 16


def _flag(name: str, raw: str) -> bool:
    if raw.lower() in ("1", "true", "yes", "on"):
        return True
    if raw.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{name} must be 0 or 1, got {raw!r}")


def _number(name: str, raw: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {raw!r}") from None
    return int(value) if value.is_integer() else value


#: pyserial's port settings a URL may hand on (``serial.Serial`` keyword arguments),
#: each with how its text becomes the value pyserial takes (pyserial checks the value).
PYSERIAL_SETTINGS: dict[str, Callable[[str, str], Any]] = {
    "bytesize": _number, "parity": lambda name, raw: raw.upper(), "stopbits": _number,
    "xonxoff": _flag, "rtscts": _flag, "dsrdtr": _flag, "exclusive": _flag,
    "inter_byte_timeout": _number,
}
#: Options of pyserial's URL handlers (pyserial 3.5, ``serial/urlhandler/protocol_*.py``
#: and ``serial/rfc2217.py``), handed on in the handler URL's own query.
PYSERIAL_URL_OPTIONS: dict[str, tuple[str, ...]] = {
    "loop": ("logging",), "socket": ("logging",),
    "rfc2217": ("logging", "ign_set_control", "poll_modem", "timeout"),
    "spy": ("file", "color", "raw", "all"), "hwgrep": ("n", "skip_busy"), "alt": ("class",),
}
#: pyserial settings the link sets itself, and why a URL may not.
_LINK_OWNS = {"timeout": "the link reads without blocking (timeout 0)",
              "write_timeout": "the link gives up a write after 0.5 s (a port nobody reads)"}
_WRITE_TIMEOUT_S = 0.5


@dataclass(frozen=True)
class SerialSettings:
    """What a ``serial://`` URL asks for: the port pyserial opens (``port``: the
    device, or the pyserial URL with its handler's options), its baud and the other
    pyserial settings, the schedule rate, and the bits each byte takes on the wire."""

    port: str
    baudrate: int
    rate_hz: int
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def bits_per_byte(self) -> float:
        """Start bit, 8 data bits, the parity bit if any, the stop bits."""
        parity = self.settings.get("parity", serial.PARITY_NONE) != serial.PARITY_NONE
        return 1 + 8 + int(parity) + float(self.settings.get("stopbits", 1))

    def load(self) -> LoadReport:
        return cobs_framing.load_report(self.baudrate, self.rate_hz, self.bits_per_byte)

    def query(self) -> str:
        """The URL query that asks for the same (baudrate, settings, rate)."""
        out: dict[str, Any] = {"baudrate": self.baudrate, **self.settings}
        if self.rate_hz != params.RATE_HZ:
            out["rate_hz"] = self.rate_hz
        return urlencode({k: int(v) if isinstance(v, bool) else v for k, v in out.items()})

    def open(self, url: str, port: str | None = None) -> serial.SerialBase:
        """Open the port (or ``port`` instead, with the same settings), never blocking on
        reads (:class:`LinkError` naming ``url`` when it cannot open).

        A device is opened for this process alone (pyserial's ``exclusive``, unless the
        URL says ``exclusive=0``: an advisory lock every lucy-hil process takes; a tool
        that ignores locks can still open it): a second host on the same line would
        take half the replies."""
        target = self.port if port is None else port
        device = "://" not in target
        settings = {"exclusive": True, **self.settings} if device else self.settings
        try:
            return serial.serial_for_url(target, baudrate=self.baudrate, timeout=0,
                                         write_timeout=_WRITE_TIMEOUT_S, **settings)
        except (serial.SerialException, ValueError, OSError) as exc:
            if device and "exclusively lock" in str(exc):
                raise LinkError(f"{url!r}: another process has {target} open (a host already "
                                f"running on it?); one host per line") from None
            raise LinkError(f"{url!r}: cannot open {target!r}: {exc}") from None


def _handler(target: str) -> str:
    """The pyserial URL scheme of a target (``socket``), '' for a device."""
    scheme, sep, _ = target.partition("://")
    return scheme.lower() if sep else ""


class SerialLink(Link):
    """Host end of ``serial://``."""

    scheme = "serial"
    URL_PARAMS = {**RATE_PARAM,
                  "baudrate": f"bit rate (default {params.SERIAL_DEFAULT_BAUD}); "
                              f"alias baud"}
    ALIASES = {"baud": "baudrate"}
    TARGET_HELP = ("a device path (/dev/ttyUSB0, COM3) or a pyserial URL (loop://, "
                   "socket://HOST:PORT, rfc2217://HOST:PORT)")
    #: Added to a "link lost" message.
    LOST_HINT = " (the robot's end went away: lucy-hil serve stopped, or the device is gone)"

    def __init__(self, url: str, port: BytePort, baud: int,
                 rate_hz: int = params.RATE_HZ, bits_per_byte: float = 10.0) -> None:
        super().__init__(url, cobs_framing.CobsFraming(), rate_hz)
        self.port: Any = port
        self.baud = baud
        self.bits_per_byte = bits_per_byte
        self._timeout_s: float | None = getattr(port, "timeout", 0.0)
        self._fd = fileno_of(port)
        #: pyserial's own POSIX port: its non-blocking descriptor read and written
        #: directly (pyserial's read and write cost ~10 us each in Python per call, and
        #: the host makes three a period); any other port (a medium's fault wrapper, a
        #: pyserial URL) goes through its methods.
        self._raw_fd = self._fd if (type(port).__module__ == "serial.serialposix"
                                    and self._fd is not None
                                    and not os.get_blocking(self._fd)) else None
        #: The raw descriptor is a TCP socket's (pyserial's ``socket://``, the host end
        #: of ``tcp://``): a read that finds nothing says so at once (no line
        #: discipline to wait on) and end-of-file is the robot gone.
        self._raw_socket = False
        sock = _tcp_socket_of(port)
        if sock is not None:
            # pyserial leaves Nagle on: a request written while the previous one's
            # acknowledgement was still out (late with its reply, or delayed: Linux
            # delays one up to 40 ms) waited for it in the kernel. docs/testbench.md,
            # "The TCP endpoint against the pty", has the runs before and after.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if not sock.getblocking():
                self._raw_fd = sock.fileno()
                self._raw_socket = True
        # pyserial's socket:// says 1 when anything is waiting, not how much: read a chunk
        self._read_at_least = 1 << 16 if type(port).__module__.endswith("protocol_socket") \
            else 0

    @classmethod
    def settings(cls, u: LinkUrl) -> SerialSettings:
        """What the URL asks for, checked without opening anything (:class:`LinkError`
        naming the parameter and what is valid)."""
        if not u.target:
            raise LinkError(f"{u.url!r}: serial:// needs {cls.TARGET_HELP}")
        _check_url_target(u)
        owned = sorted(set(u.params) & set(_LINK_OWNS))
        handler = _handler(u.target)
        url_options = PYSERIAL_URL_OPTIONS.get(handler, ())
        for name in owned:
            if name not in url_options:
                raise LinkError(f"{u.url!r}: {name} is the link's own: {_LINK_OWNS[name]}")
        library = "pyserial" + (f" (its {handler}:// URL: {', '.join(url_options)})"
                                if url_options else "")
        p = UrlParams(u, cls.URL_PARAMS, passthrough=[*PYSERIAL_SETTINGS, *url_options],
                      library=library, aliases=cls.ALIASES)
        baud = p.int("baudrate", params.SERIAL_DEFAULT_BAUD, 50, 100_000_000)
        handler_query = {k: v for k, v in p.extra.items() if k in url_options}
        try:
            values = {k: PYSERIAL_SETTINGS[k](k, v) for k, v in p.extra.items()
                      if k not in url_options}
        except ValueError as exc:
            raise LinkError(f"{u.url!r}: {exc}") from None
        if values.get("bytesize", 8) != 8:
            raise LinkError(f"{u.url!r}: bytesize must be 8: COBS frames are 8-bit bytes")
        port = u.target
        if handler_query:
            port += ("&" if "?" in port else "?") + urlencode(handler_query)
        out = SerialSettings(port, baud, rate_param(p), values)
        if u.target != "pty":
            try:  # pyserial checks the values on a port it does not open
                serial.serial_for_url(port, do_not_open=True, baudrate=baud, **values)
            except (serial.SerialException, ValueError) as exc:
                raise LinkError(f"{u.url!r}: pyserial refuses the settings: {exc}") from None
        return out

    @classmethod
    def parse(cls, u: LinkUrl) -> tuple[int, int]:
        """``(baudrate, rate_hz)`` of a URL (:class:`LinkError` when wrong)."""
        s = cls.settings(u)
        return s.baudrate, s.rate_hz

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        report = cls.settings(u).load()
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> SerialLink:
        s = cls.settings(u)
        s.load().check(u.url)
        return cls(u.url, s.open(u.url), s.baudrate, s.rate_hz, s.bits_per_byte)

    def load(self) -> LoadReport:
        return cobs_framing.load_report(self.baud, self.rate_hz, self.bits_per_byte)

    def _start_session(self) -> None:
        """Before a session's first request: on the wall clock, discard the input
        (replies meant for an earlier host; twice, :data:`bus.params.SESSION_SETTLE_NS`
        apart, so the end of a reply the robot had queued goes too), forget any
        partial frame, and send a leading delimiter, which ends whatever frame a
        client that died mid-write left open in the robot's decoder (the robot
        takes the empty frame for idle fill)."""
        if self._clock is None:
            reset = getattr(self.port, "reset_input_buffer", None)
            if reset is not None:
                try:
                    reset()
                    time.sleep(params.SESSION_SETTLE_NS / 1e9)
                    reset()
                except (serial.SerialException, OSError) as exc:
                    raise LinkError(f"{self.url}: link lost: {exc}") from None
        self.endpoint.reset_decoder()
        self._write_unit(cobs_framing.DELIMITER)
        self.stats.bytes_sent += len(cobs_framing.DELIMITER)

    def _write_unit(self, unit: bytes) -> None:
        raw = self._raw_fd
        if raw is not None:
            try:
                n = os.write(raw, unit)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None
            if n == len(unit):
                return
            unit = unit[n:]  # the rest as pyserial writes it: waiting, with its timeout
        try:
            self.port.write(unit)
        except serial.SerialTimeoutException:
            raise LinkError(f"{self.url}: write timed out: nobody reads the port") from None
        except serial.SerialException as exc:
            raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None

    def _read_raw(self, fd: int, ready: bool = False) -> bytes | None:
        """What the descriptor holds now (None: nothing), as pyserial's read gives it: a
        port in raw mode reads 0 bytes when nothing waits; after ``select`` said it is
        ``ready``, 0 bytes is a device gone (pyserial's "device reports readiness to
        read but returned no data")."""
        try:
            data = os.read(fd, RAW_READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None
        if data:
            return data
        if self._raw_socket:
            raise LinkError(f"{self.url}: link lost: the connection was closed"
                            f"{self.LOST_HINT}")
        if ready:
            raise LinkError(f"{self.url}: link lost: the device was ready to read but "
                            f"returned no data (disconnected){self.LOST_HINT}")
        return None

    def _waiting(self, fd: int) -> bool:
        """Whether the descriptor's line discipline holds bytes (``FIONREAD``): a look
        that never waits. A read (or ``select``) of a tty whose line discipline is empty
        first waits for the kernel worker that moves in what the other side wrote; on the
        busy 2-core VM a host period's read waited 1.7-2.6 ms there for that worker to
        get a CPU (``perf trace --duration``), the period's deadline with it. What the
        worker has not moved yet is read at the next look."""
        try:
            buf = fcntl.ioctl(fd, termios.FIONREAD, _INT_BYTES)
        except OSError as exc:
            if exc.errno == errno.EIO:  # the other side of a pty closed
                raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None
            return True  # no count here (not a tty): the read says
        return buf != _INT_BYTES

    def _read_unit(self, timeout_ns: int) -> bytes | None:
        raw = self._raw_fd
        if raw is not None:
            if timeout_ns <= 0:  # the loop's look: never a wait
                if self._raw_socket:  # nothing waiting reads EAGAIN; 0 bytes is the end
                    return self._read_raw(raw)
                return self._read_raw(raw) if self._waiting(raw) else None
            data = self._read_raw(raw)
            if data is not None:
                return data
            ready, _, _ = select.select([raw], [], [], timeout_ns / 1e9)
            return self._read_raw(raw, True) if ready else None
        port = self.port
        chunk = self._read_at_least
        try:
            n = port.in_waiting
            if n:
                return bytes(port.read(max(n, chunk)))
            if timeout_ns <= 0:
                return None
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], timeout_ns / 1e9)
                n = port.in_waiting if ready else 0
                return bytes(port.read(max(n, chunk))) if n else None
            t = timeout_ns / 1e9
            if self._timeout_s != t:
                port.timeout = t
                self._timeout_s = t
            data = port.read(1)
            if not data:
                return None
            n = port.in_waiting
            return bytes(data) + (bytes(port.read(max(n, chunk))) if n else b"")
        except serial.SerialException as exc:
            raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None

    def _close(self) -> None:
        self.port.close()


def _tcp_socket_of(port: Any) -> socket.socket | None:
    """The TCP socket under pyserial's ``socket://`` port, None for any other port
    (a device, a fault wrapper, ``loop://``)."""
    if not type(port).__module__.endswith("protocol_socket"):
        return None
    sock = getattr(port, "_socket", None)  # pyserial 3.x keeps its socket here
    if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_STREAM:
        return None
    return sock


#: ``FIONREAD``'s argument and its answer when nothing waits (an int of zero bytes).
_INT_BYTES = b"\0\0\0\0"

#: pyserial URL schemes whose target is HOST:PORT.
_HOST_PORT_URLS = ("socket://", "rfc2217://")


def _check_url_target(u: LinkUrl) -> None:
    """A pyserial URL's HOST:PORT checked here (pyserial's own message for a bad
    port names its logging options)."""
    for prefix in _HOST_PORT_URLS:
        if u.target.startswith(prefix):
            host, sep, port = u.target[len(prefix):].partition("/")[0].rpartition(":")
            if not sep or not host:
                raise LinkError(f"{u.url!r}: {prefix} needs HOST:PORT")
            if not port.isdigit() or not 1 <= int(port) <= 65535:
                raise LinkError(f"{u.url!r}: PORT must be 1..65535, got {port!r}")


def open_serial_port(url: str, target: str, baud: int) -> serial.SerialBase:
    """A pyserial port on ``target`` (a device or a pyserial URL), raw 8N1 at ``baud``,
    never blocking on reads (:class:`LinkError` naming ``url`` when it cannot open)."""
    return SerialSettings(target, baud, params.RATE_HZ).open(url)


def _robot(u: LinkUrl, clock: Clock, options: dict[str, Any]) -> RobotEnd:
    """``serve``'s end: a new pty pair (``serial://pty``) or a device."""
    no_options(u, options)
    SerialLink.check(u)  # settings and bus load
    s = SerialLink.settings(u)
    medium = Medium(clock, "serial", "serial frames")
    if u.target == "pty":
        pty = open_pty(u.url, keep_slave=True)  # the slave stays open for hosts to come and go
        host_url = f"serial://{pty.path}" + (f"?{s.query()}" if u.params else "")
        return RobotEnd("serial", f"pty {pty.path} (raw 8N1)", host_url,
                        SerialGateway(MediumBytePort(pty.master, medium)), medium,
                        _close=pty.close)
    if "://" in u.target:
        raise LinkError(f"{u.url!r}: serve answers on a device (serial:///dev/ttyX), a pty "
                        f"(serial://pty) or a TCP port (tcp://:PORT), not on the pyserial "
                        f"URL {u.target!r}")
    port = s.open(u.url)
    return RobotEnd("serial", f"serial device {u.target} at {s.baudrate} baud",
                    f"serial://{u.target}?{s.query()}",
                    SerialGateway(MediumBytePort(port, medium)), medium, _close=port.close)


def _pair(u: LinkUrl, clock: Clock | None, deterministic: bool) -> LinkPair:
    """``serial://pty``: a pty pair made here; the host's SerialLink opens the slave
    device with pyserial (raw, at the URL's baud and settings), a SerialGateway serves the
    master."""
    if u.target.startswith("loop://"):
        raise LinkError(f"{u.url!r}: loop:// sends the host's bytes back to the host, so no "
                        f"robot can answer; an in-process pair needs serial://pty "
                        f"(a pty pair, the robot's gateway on the other end)")
    if u.target != "pty":
        raise LinkError(f"{u.url!r}: an in-process pair makes its own serial line: use "
                        f"serial://pty[?baudrate=N]; {u.target!r} needs a robot on that port")
    s = SerialLink.settings(u)
    pty = open_pty(u.url)
    try:
        host_port = s.open(u.url, pty.path)
    except BaseException:
        pty.close()
        raise
    host_end, robot_end = SettledPort.pair(host_port, pty.master, u.url)
    link = SerialLink(u.url, host_end, s.baudrate, s.rate_hz, s.bits_per_byte)
    if clock is not None:
        link.use_clock(clock)
    medium = Medium(clock or link._now_ns, "serial", "serial frames")
    robot = RobotEnd("serial", f"pty pair {pty.path}", u.url,
                     SerialGateway(MediumBytePort(robot_end, medium)), medium,
                     _close=robot_end.close)
    return LinkPair(link, robot)


SCHEME = LinkScheme("serial", SerialLink,
                    "serial://pty, serial:///dev/DEVICE?baudrate=N",
                    robot=_robot, pair=_pair)
