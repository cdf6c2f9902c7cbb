"""``tcp://HOST:PORT``: the COBS serial framing over a TCP connection.

The host end is a :class:`bus.link_serial.SerialLink` on pyserial's
``socket://HOST:PORT`` (``serial://socket://HOST:PORT`` is the same link);
the robot end (``lucy-hil serve --link tcp://:PORT``) is a
:class:`bus.ports.TcpServerPort` listening on 127.0.0.1 unless the ``bind``
option names another address, serving one host connection at a time; PORT 0
picks a free port. TCP has no baud rate: the bus-load budget is not modelled
(a loopback or Ethernet connection carries the 2 kHz schedule many times over).
There is no in-process pairing (use ``serial://pty``).
"""

from __future__ import annotations

from typing import Any

from bus import cobs_framing, params
from bus.gateway import SerialGateway
from bus.link import RATE_PARAM, LinkUrl, UrlParams, rate_param
from bus.link_serial import SerialLink, open_serial_port
from bus.load import LoadReport
from bus.medium import Clock, Medium, MediumBytePort
from bus.ports import TcpServerPort
from bus.scheme import LinkScheme, RobotEnd
from lucy_hil.errors import LinkError

#: Default listen address of the robot end: loopback only.
DEFAULT_BIND = "127.0.0.1"
_LOOPBACK = ("127.0.0.1", "localhost", "::1")
#: The loopback address a host on this machine reaches a wildcard listener on.
_WILDCARD_REACH = {"0.0.0.0": "127.0.0.1", "::": "::1"}


def _host_port(u: LinkUrl, listening: bool) -> tuple[str, int]:
    """``(HOST, PORT)`` of ``tcp://HOST:PORT``; an IPv6 HOST is written in brackets
    (``tcp://[::1]:5555``) and returned with them."""
    host, sep, port_text = u.target.rpartition(":")
    if not sep or "/" in u.target:
        raise LinkError(f"{u.url!r}: the TCP form is tcp://HOST:PORT (serve: tcp://:PORT)")
    if ":" in host and not (host.startswith("[") and host.endswith("]")):
        raise LinkError(f"{u.url!r}: write an IPv6 address in brackets: "
                        f"tcp://[{host}]:{port_text}")
    try:
        port = int(port_text)
        if not (0 if listening else 1) <= port <= 65535:
            raise ValueError
    except ValueError:
        raise LinkError(f"{u.url!r}: PORT must be {'0' if listening else '1'}..65535"
                        + (" (0: any free port)" if listening else "")) from None
    return host, port


class TcpLink(SerialLink):
    """Host end of ``tcp://HOST:PORT``: COBS frames on a TCP connection."""

    scheme = "tcp"
    URL_PARAMS = {**RATE_PARAM}
    TARGET_HELP = "HOST:PORT (a robot served with `lucy-hil serve --link tcp://:PORT`)"
    LOST_HINT = (" (the robot's end closed the connection: lucy-hil serve stopped, or it "
                 "serves another host: it takes one host at a time)")

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        host, _port = _host_port(u, listening=False)
        if not host:
            raise LinkError(f"{u.url!r}: a host connects to tcp://HOST:PORT (e.g. "
                            f"tcp://127.0.0.1:5555)")
        rate = rate_param(UrlParams(u, cls.URL_PARAMS))
        b = cobs_framing.wire_bytes
        return LoadReport("TCP", rate, 0.0, 10**9, "a TCP connection",
                          f"{b(cobs_framing.MsgType.TELEMETRY)} B up, "
                          f"{b(cobs_framing.MsgType.SETPOINTS)} B down per period; "
                          f"bandwidth not modelled")

    @classmethod
    def from_url(cls, u: LinkUrl) -> TcpLink:
        cls.check(u)
        host, port = _host_port(u, listening=False)
        rate = rate_param(UrlParams(u, cls.URL_PARAMS))
        return cls(u.url, open_serial_port(u.url, f"socket://{host}:{port}",
                                           params.SERIAL_DEFAULT_BAUD),
                   params.SERIAL_DEFAULT_BAUD, rate)

    def load(self) -> LoadReport:
        return self.check(LinkUrl(self.url, "tcp", self.url.partition("://")[2].partition("?")[0],
                                  {}))


def _robot(u: LinkUrl, clock: Clock, options: dict[str, Any]) -> RobotEnd:
    """``serve``'s end: a listener on ``bind`` (default loopback) and PORT."""
    bind = options.pop("bind", None)
    if options:
        raise LinkError(f"tcp:// takes the option bind, not {', '.join(options)}")
    if u.params:
        raise LinkError(f"{u.url!r}: the TCP endpoint takes no parameters (tcp://:PORT)")
    hostpart, port_no = _host_port(u, listening=True)
    if hostpart:
        raise LinkError(f"{u.url!r}: give the listen address with --bind ADDR, not in the URL "
                        f"(tcp://:PORT; default {DEFAULT_BIND}, loopback only)")
    address = bind or DEFAULT_BIND
    try:
        port = TcpServerPort(address, port_no)
    except OSError as exc:
        raise LinkError(f"{u.url!r}: cannot listen on {address}:{port_no}: "
                        f"{exc.strerror or exc}") from None
    host, number = port.address
    scope = ("loopback only; --bind ADDR to listen elsewhere" if bind is None
             else f"--bind {bind}" if address in _LOOPBACK
             else f"--bind {bind}: reachable from other machines")
    medium = Medium(clock, "tcp", "serial frames")
    # what a host on this machine connects to: loopback for a wildcard, IPv6 in brackets
    reach = _WILDCARD_REACH.get(host, host)
    shown = f"[{reach}]" if ":" in reach else reach
    return RobotEnd("tcp", f"TCP {f'[{host}]' if ':' in host else host}:{number} ({scope})",
                    f"tcp://{shown}:{number}",
                    SerialGateway(MediumBytePort(port, medium)), medium, _close=port.close)


SCHEME = LinkScheme("tcp", TcpLink, "tcp://:PORT", robot=_robot)
