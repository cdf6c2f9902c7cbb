"""``can://INTERFACE/CHANNEL?fd=1``: the CAN layouts of :mod:`bus.can_framing`
over python-can.

INTERFACE is a python-can interface name (``socketcan``, ``virtual``, ``pcan``,
``kvaser``...) and CHANNEL its channel (``can0``, ``vcan0``, any name for
``virtual``). Parameters: ``fd`` (0: classic CAN, 1: CAN FD with bit-rate
switch), ``bitrate`` (arbitration/classic, default 1 Mbit/s), ``data_bitrate``
(FD data phase, default 5 Mbit/s), ``rate_hz``. The link computes the bus load
of its schedule first (worst-case bit stuffing) and refuses above 100 %,
saying the highest rate the bus carries; above 70 % it warns. For interfaces
whose bit rates the operating system sets (socketcan) or that have none
(virtual), ``bitrate`` and ``data_bitrate`` only state the bus being emulated.

Its :data:`SCHEME` (the link registry, :mod:`bus.scheme`) also owns the robot
end ``lucy-hil serve`` answers on (a :class:`bus.gateway.CanGateway` on its own
bus of that interface and channel) and the in-process pairing (a second bus of
the same ``virtual`` channel: they see each other's frames, not their own).
Both keep a trace of every frame the robot received or sent, in the medium's
time (:attr:`bus.medium.Medium.trace`), for a candump log.
"""

from __future__ import annotations

from typing import Any

import can
from can.interfaces import virtual as can_virtual

from bus import can_framing, params
from bus.gateway import CanGateway
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport
from bus.medium import Clock, Medium, MediumFramePort
from bus.scheme import LinkPair, LinkScheme, RobotEnd, no_options
from lucy_hil.errors import LinkError

#: Interfaces whose bit rates are not set through python-can.
_RATES_ELSEWHERE = frozenset({"socketcan", "virtual", "socketcand", "udp_multicast"})


def valid_interfaces() -> list[str]:
    return sorted(can.interfaces.VALID_INTERFACES)


class CanLink(Link):
    """Host end of ``can://``; :attr:`bus` is the python-can bus."""

    scheme = "can"
    URL_PARAMS = {
        **RATE_PARAM,
        "fd": "1 for CAN FD with bit-rate switch, 0 for classic CAN (default 0)",
        "bitrate": f"arbitration (classic) bit rate (default {params.CAN_DEFAULT_BITRATE})",
        "data_bitrate": f"CAN FD data-phase bit rate (default "
                        f"{params.CAN_DEFAULT_DATA_BITRATE}; only with fd=1)",
    }
    TARGET_HELP = "INTERFACE/CHANNEL, e.g. socketcan/can0, virtual/lucy"

    def __init__(self, url: str, bus: Any, fd: bool, bitrate: int, data_bitrate: int,
                 rate_hz: int = params.RATE_HZ) -> None:
        super().__init__(url, can_framing.CanFraming(fd), rate_hz)
        self.bus = bus
        self.fd = fd
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate

    @classmethod
    def parse(cls, u: LinkUrl) -> tuple[str, str, bool, int, int, int]:
        """``(interface, channel, fd, bitrate, data_bitrate, rate_hz)`` of a URL."""
        interface, _, channel = u.target.partition("/")
        if not interface or not channel:
            raise LinkError(f"{u.url!r}: can:// needs {cls.TARGET_HELP}")
        if interface not in can.interfaces.VALID_INTERFACES:
            raise LinkError(f"{u.url!r}: unknown python-can interface {interface!r}; valid: "
                            + ", ".join(valid_interfaces()))
        p = UrlParams(u, cls.URL_PARAMS)
        fd = p.flag("fd", False)
        bitrate = p.int("bitrate", params.CAN_DEFAULT_BITRATE, 10_000, 1_000_000)
        if "data_bitrate" in u.params and not fd:
            raise LinkError(f"{u.url!r}: data_bitrate needs fd=1")
        data_bitrate = p.int("data_bitrate", params.CAN_DEFAULT_DATA_BITRATE, bitrate,
                             16_000_000)
        return interface, channel, fd, bitrate, data_bitrate, rate_param(p)

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        _, _, fd, bitrate, data_bitrate, rate = cls.parse(u)
        report = can_framing.load_report(fd, bitrate, data_bitrate, rate)
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> CanLink:
        cls.check(u)
        interface, channel, fd, bitrate, data_bitrate, rate = cls.parse(u)
        bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, u.url)
        return cls(u.url, bus, fd, bitrate, data_bitrate, rate)

    def load(self) -> LoadReport:
        return can_framing.load_report(self.fd, self.bitrate, self.data_bitrate, self.rate_hz)

    def _write_unit(self, unit: can.Message) -> None:
        try:
            self.bus.send(unit)
        except can.CanError as exc:
            raise LinkError(f"{self.url}: send failed: {exc}") from None

    def _read_unit(self, timeout_ns: int) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_ns / 1e9)
        except can.CanError as exc:
            raise LinkError(f"{self.url}: receive failed: {exc}") from None

    def _close(self) -> None:
        self.bus.shutdown()


def open_can_bus(interface: str, channel: str, fd: bool, bitrate: int, data_bitrate: int,
                 url: str) -> can.BusABC:
    """A python-can bus with only the options that interface understands
    (python-can itself would swallow unknown ones)."""
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, "fd": fd,
                                 "receive_own_messages": False}
    if interface not in _RATES_ELSEWHERE:
        kwargs["bitrate"] = bitrate
        if fd:
            kwargs["data_bitrate"] = data_bitrate
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise LinkError(f"{url!r}: cannot open {interface}/{channel}: {exc}") from None


def candump_interface(channel: str) -> str:
    """The interface name a candump log gives a channel's frames: the channel's own
    when it is one printable word a candump line can hold, else ``can0``."""
    ok = channel and channel.isprintable() and not any(
        c.isspace() or c in "()#" for c in channel)
    return channel if ok else "can0"


def _can_medium(clock: Clock, channel: str) -> Medium:
    medium = Medium(clock, "can", "CAN frames", traced=True)
    medium.trace_name = candump_interface(channel)
    return medium


def _robot(u: LinkUrl, clock: Clock, options: dict[str, Any]) -> RobotEnd:
    """``serve``'s end: a CanGateway on its own bus of the URL's interface and channel."""
    no_options(u, options)
    CanLink.check(u)
    interface, channel, fd, bitrate, data_bitrate, _rate = CanLink.parse(u)
    bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, u.url)
    medium = _can_medium(clock, channel)
    notes = (["python-can's virtual bus reaches hosts in this process only"]
             if interface == "virtual" else [])
    return RobotEnd("can", f"CAN bus {interface}/{channel}{' (FD)' if fd else ''}", u.url,
                    CanGateway(MediumFramePort(bus, medium), fd), medium, notes,
                    _close=bus.shutdown)


def virtual_channel_users(channel: str) -> int:
    """Buses open on a python-can virtual channel in this process."""
    with can_virtual.channels_lock:
        return len(can_virtual.channels.get(channel, ()))


def _pair(u: LinkUrl, clock: Clock | None, deterministic: bool) -> LinkPair:
    """The host's CanLink and a CanGateway, each on its own bus of the URL's channel
    (``deterministic``: python-can's virtual interface only, on a channel of its own)."""
    interface, channel, fd, bitrate, data_bitrate, rate = CanLink.parse(u)
    if deterministic:
        if interface != "virtual":
            raise LinkError(f"{u.url!r}: an in-process pair runs CAN on python-can's "
                            f"virtual interface: can://virtual/CHANNEL[?fd=1&data_bitrate=N]"
                            f"; a {interface} bus needs a robot on that bus")
        in_use = virtual_channel_users(channel)
        if in_use:
            raise LinkError(
                f"{u.url!r}: virtual CAN channel {channel!r} already has {in_use} bus"
                f"{'es' if in_use > 1 else ''} open in this process; an in-process pair "
                f"needs a channel of its own to stay deterministic (close the other bench "
                f"with Testbench.close(), or name another channel)")
    host_bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, u.url)
    try:
        robot_bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, u.url)
    except BaseException:
        host_bus.shutdown()
        raise
    link = CanLink(u.url, host_bus, fd, bitrate, data_bitrate, rate)
    if clock is not None:
        link.use_clock(clock)
    medium = _can_medium(clock or link._now_ns, channel)
    robot = RobotEnd("can", f"CAN {interface}/{channel} (in process)", u.url,
                     CanGateway(MediumFramePort(robot_bus, medium), fd), medium,
                     _close=robot_bus.shutdown)
    return LinkPair(link, robot)


SCHEME = LinkScheme("can", CanLink, "can://INTERFACE/CHANNEL", robot=_robot, pair=_pair)
