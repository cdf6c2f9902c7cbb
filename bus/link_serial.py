"""``serial://PATH?baud=N``: COBS frames over a pyserial port.

PATH is a device (``/dev/ttyUSB0``, ``/dev/pts/3``, ``COM3``) or any pyserial
URL (``loop://``, ``socket://host:port``, ``rfc2217://host:port``), opened
with ``serial.serial_for_url``. Parameters: ``baud`` (default
:data:`bus.params.SERIAL_DEFAULT_BAUD`) and ``rate_hz``. Before opening, the
link checks the baud carries the schedule (:func:`bus.cobs_framing.load_report`)
and refuses, with the highest rate it can carry, when it does not. pyserial
URL options (``loop://?logging=debug``) cannot be passed through: a ``?``
starts this link's parameters.

Its :data:`SCHEME` (the link registry, :mod:`bus.scheme`) also owns the robot
end ``lucy-hil serve`` answers on (``serial://pty``: a new pty pair whose slave
device the host opens; ``serial:///dev/ttyX``: a device) and the in-process
pairing (``serial://pty``: a pty pair made here, both ends read exactly what
the other wrote before, :class:`bus.medium.SettledPort`).
"""

from __future__ import annotations

import select
import time
from typing import Any

import serial

from bus import cobs_framing, params
from bus.gateway import SerialGateway
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport
from bus.medium import Clock, Medium, MediumBytePort, SettledPort
from bus.ports import BytePort, fileno_of, open_pty
from bus.scheme import LinkPair, LinkScheme, RobotEnd, no_options
from lucy_hil.errors import LinkError


class SerialLink(Link):
    """Host end of ``serial://``."""

    scheme = "serial"
    URL_PARAMS = {**RATE_PARAM,
                  "baud": f"bit rate, 8N1 (default {params.SERIAL_DEFAULT_BAUD})"}
    TARGET_HELP = ("a device path (/dev/ttyUSB0, COM3) or a pyserial URL (loop://, "
                   "socket://HOST:PORT, rfc2217://HOST:PORT)")
    #: Added to a "link lost" message.
    LOST_HINT = ""

    def __init__(self, url: str, port: BytePort, baud: int,
                 rate_hz: int = params.RATE_HZ) -> None:
        super().__init__(url, cobs_framing.CobsFraming(), rate_hz)
        self.port: Any = port
        self.baud = baud
        self._timeout_s: float | None = getattr(port, "timeout", 0.0)
        self._fd = fileno_of(port)
        # pyserial's socket:// says 1 when anything is waiting, not how much: read a chunk
        self._read_at_least = 1 << 16 if type(port).__module__.endswith("protocol_socket") \
            else 0

    @classmethod
    def parse(cls, u: LinkUrl) -> tuple[int, int]:
        """``(baud, rate_hz)`` of a URL (:class:`LinkError` when wrong)."""
        if not u.target:
            raise LinkError(f"{u.url!r}: serial:// needs {cls.TARGET_HELP}")
        _check_url_target(u)
        p = UrlParams(u, cls.URL_PARAMS)
        return p.int("baud", params.SERIAL_DEFAULT_BAUD, 50, 100_000_000), rate_param(p)

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        baud, rate = cls.parse(u)
        report = cobs_framing.load_report(baud, rate)
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> SerialLink:
        cls.check(u)
        baud, rate = cls.parse(u)
        return cls(u.url, open_serial_port(u.url, u.target, baud), baud, rate)

    def load(self) -> LoadReport:
        return cobs_framing.load_report(self.baud, self.rate_hz)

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
        try:
            self.port.write(unit)
        except serial.SerialTimeoutException:
            raise LinkError(f"{self.url}: write timed out: nobody reads the port") from None
        except serial.SerialException as exc:
            raise LinkError(f"{self.url}: link lost: {exc}{self.LOST_HINT}") from None

    def _read_unit(self, timeout_ns: int) -> bytes | None:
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
    never blocking on reads (:class:`LinkError` naming ``url`` when it cannot open).

    A device is opened for this process alone (pyserial's ``exclusive``: an
    advisory lock every lucy-hil process takes; a tool that ignores locks can
    still open it): a second host on the same line would take half the replies."""
    device = "://" not in target
    try:
        return serial.serial_for_url(target, baudrate=baud, timeout=0, write_timeout=0.5,
                                     **({"exclusive": True} if device else {}))
    except (serial.SerialException, ValueError, OSError) as exc:
        if device and "exclusively lock" in str(exc):
            raise LinkError(f"{url!r}: another process has {target} open (a host already "
                            f"running on it?); one host per line") from None
        raise LinkError(f"{url!r}: cannot open {target!r}: {exc}") from None


def _robot(u: LinkUrl, clock: Clock, options: dict[str, Any]) -> RobotEnd:
    """``serve``'s end: a new pty pair (``serial://pty``) or a device."""
    no_options(u, options)
    SerialLink.check(u)  # baud and bus load
    baud, _rate = SerialLink.parse(u)
    medium = Medium(clock, "serial", "serial frames")
    if u.target == "pty":
        pty = open_pty(u.url, keep_slave=True)  # the slave stays open for hosts to come and go
        host_url = f"serial://{pty.path}" + (f"?baud={baud}" if "baud" in u.params else "")
        return RobotEnd("serial", f"pty {pty.path} (raw 8N1)", host_url,
                        SerialGateway(MediumBytePort(pty.master, medium)), medium,
                        _close=pty.close)
    if "://" in u.target:
        raise LinkError(f"{u.url!r}: serve answers on a device (serial:///dev/ttyX), a pty "
                        f"(serial://pty) or a TCP port (tcp://:PORT), not on the pyserial "
                        f"URL {u.target!r}")
    port = open_serial_port(u.url, u.target, baud)
    return RobotEnd("serial", f"serial device {u.target} at {baud} baud",
                    f"serial://{u.target}?baud={baud}",
                    SerialGateway(MediumBytePort(port, medium)), medium, _close=port.close)


def _pair(u: LinkUrl, clock: Clock | None, deterministic: bool) -> LinkPair:
    """``serial://pty``: a pty pair made here; the host's SerialLink opens the slave
    device with pyserial (raw 8N1 at ``baud``), a SerialGateway serves the master."""
    if u.target.startswith("loop://"):
        raise LinkError(f"{u.url!r}: loop:// sends the host's bytes back to the host, so no "
                        f"robot can answer; an in-process pair needs serial://pty "
                        f"(a pty pair, the robot's gateway on the other end)")
    if u.target != "pty":
        raise LinkError(f"{u.url!r}: an in-process pair makes its own serial line: use "
                        f"serial://pty[?baud=N]; {u.target!r} needs a robot on that port")
    baud, rate = SerialLink.parse(u)
    pty = open_pty(u.url)
    try:
        host_port = open_serial_port(u.url, pty.path, baud)
    except BaseException:
        pty.close()
        raise
    host_end, robot_end = SettledPort.pair(host_port, pty.master, u.url)
    link = SerialLink(u.url, host_end, baud, rate)
    if clock is not None:
        link.use_clock(clock)
    medium = Medium(clock or link._now_ns, "serial", "serial frames")
    robot = RobotEnd("serial", f"pty pair {pty.path}", u.url,
                     SerialGateway(MediumBytePort(robot_end, medium)), medium,
                     _close=robot_end.close)
    return LinkPair(link, robot)


SCHEME = LinkScheme("serial", SerialLink, "serial://pty, serial:///dev/DEVICE?baud=N",
                    robot=_robot, pair=_pair)
