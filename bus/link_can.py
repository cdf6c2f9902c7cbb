"""``can://INTERFACE/CHANNEL?fd=1``: the CAN layouts of :mod:`bus.can_framing`
over python-can.

INTERFACE is a python-can interface name (``socketcan``, ``virtual``, ``pcan``,
``kvaser``...) and CHANNEL its channel (``can0``, ``vcan0``, any name for
``virtual``). The link's own parameters: ``fd`` (0: classic CAN, 1: CAN FD with
bit-rate switch), ``bitrate`` (arbitration/classic, default 1 Mbit/s),
``data_bitrate`` (FD data phase, default 5 Mbit/s) and ``rate_hz``. Every other
parameter is python-can's, handed to ``can.Bus`` as a keyword argument, its text
cast as python-can casts its configuration files' (``can.util.cast_from_string``):
the interface's own options (``can://pcan/PCAN_USBBUS1?f_clock_mhz=80``: the
names the interface's bus class declares or documents), the bit-timing registers
(``f_clock``, ``brp``, ``tseg1``...: python-can builds the ``timing`` from them),
and ``config_context`` (a section of python-can's configuration file) or
``ignore_config=1``. A name neither the link nor that interface takes is refused
naming both lists; ``receive_own_messages`` is the link's (off).

python-can's configuration is honoured as ``can.Bus`` honours it
(``can.util.load_config``: the URL first, then ``can.rc``, the ``CAN_*``
environment variables, then ``~/can.conf``, ``~/.canrc``...): a ``bitrate``,
``data_bitrate`` or ``fd`` the URL does not give comes from there (and the load
check uses it), as do the interface's other options; the URL's interface and
channel always win. Checking a URL opens nothing.

The link computes the bus load of its schedule first (worst-case bit stuffing)
and refuses above 100 %, saying the highest rate the bus carries; above 70 % it
warns. For interfaces whose bit rates the operating system sets (socketcan) or
that have none (virtual), ``bitrate`` and ``data_bitrate`` only state the bus
being emulated.

Its :data:`SCHEME` (the link registry, :mod:`bus.scheme`) also owns the robot
end ``lucy-hil serve`` answers on (a :class:`bus.gateway.CanGateway` on its own
bus of that interface and channel) and the in-process pairing. Both keep a
trace of every frame the robot received or sent, in the medium's time
(:attr:`bus.medium.Medium.trace`), for the candump log, python-can's writers and
listeners (:func:`traced_message`). The in-process pair on ``virtual`` runs
its two buses on a channel of their own and repeats every traced frame onto
the URL's channel, stamped with the virtual time (:class:`SnifferTap`): any
number of the user's buses on that channel receive the bench's traffic, and
what they send never reaches the bench, whose own two buses stay the only
senders it hears: the run stays deterministic.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import itertools
import re
from dataclasses import dataclass, field
from typing import Any

import can

from bus import can_framing, params
from bus.gateway import CanGateway
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport
from bus.medium import Clock, Medium, MediumFramePort
from bus.scheme import LinkPair, LinkScheme, RobotEnd, no_options
from lucy_hil.errors import LinkError

#: Interfaces whose bit rates are not set through python-can.
_RATES_ELSEWHERE = frozenset({"socketcan", "virtual", "socketcand", "udp_multicast"})
#: ``can.Bus``'s own arguments (configuration loading), not the interface's.
_BUS_ARGUMENTS = ("config_context", "ignore_config")
#: Parameters of python-can's bus classes a URL does not give: the target's, the link's
#: own, and objects (python-can builds ``timing`` from the bit-timing registers).
_NOT_FROM_URL = frozenset({"self", "channel", "can_filters", "receive_own_messages",
                           "timing"})
_DOC_PARAM = re.compile(r":param\s+(?:[^:\s]+\s+)*?(\w+)\s*:")
#: Private channels of the in-process pairs on ``virtual`` (names only; no randomness).
_PRIVATE_CHANNELS = itertools.count(1)


def valid_interfaces() -> list[str]:
    return sorted(can.interfaces.VALID_INTERFACES)


def python_can_options(interface: str, url: str = "") -> list[str]:
    """The keyword arguments python-can's ``interface`` takes from a URL: its bus
    class's named and documented parameters (many read ``**kwargs``), the bit-timing
    registers, ``config_context`` and ``ignore_config``. Imports the interface's
    module (a :class:`LinkError` when python-can cannot), opens nothing."""
    module_name, class_name = can.interfaces.BACKENDS[interface]
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except Exception as exc:  # a driver library python-can's module needs
        raise LinkError(f"{url!r}: python-can cannot load its {interface} interface to check "
                        f"the URL's options: {type(exc).__name__}: {exc}") from None
    names = {p.name for p in inspect.signature(cls.__init__).parameters.values()
             if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    names |= set(_DOC_PARAM.findall(inspect.getdoc(cls.__init__) or ""))
    for timing in (can.typechecking.BitTimingDict, can.typechecking.BitTimingFdDict):
        names |= set(timing.__annotations__)
    return sorted((names | set(_BUS_ARGUMENTS)) - _NOT_FROM_URL)


@dataclass(frozen=True)
class CanSettings:
    """What a ``can://`` URL asks for, python-can's configuration applied (module
    docstring): the bus's interface and channel, the link's ``fd``, bit rates and
    schedule rate, and every other keyword argument ``can.Bus`` gets."""

    interface: str
    channel: str
    fd: bool
    bitrate: int
    data_bitrate: int
    rate_hz: int
    options: dict[str, Any] = field(default_factory=dict)

    def load(self) -> LoadReport:
        return can_framing.load_report(self.fd, self.bitrate, self.data_bitrate, self.rate_hz)

    def bus_kwargs(self, channel: str | None = None) -> dict[str, Any]:
        """``can.Bus``'s keyword arguments (on ``channel`` instead, when given); the
        configuration was loaded once, by :meth:`CanLink.settings`."""
        kwargs: dict[str, Any] = {**self.options, "interface": self.interface,
                                  "channel": self.channel if channel is None else channel,
                                  "fd": self.fd, "receive_own_messages": False,
                                  "ignore_config": True}
        if self.interface not in _RATES_ELSEWHERE:
            kwargs["bitrate"] = self.bitrate
            if self.fd:
                kwargs["data_bitrate"] = self.data_bitrate
        return kwargs

    def open(self, url: str, channel: str | None = None, **extra: Any) -> can.BusABC:
        """The python-can bus (:class:`LinkError` naming ``url`` when it cannot open)."""
        kwargs = {**self.bus_kwargs(channel), **extra}
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            raise LinkError(f"{url!r}: cannot open {self.interface}/{kwargs['channel']}: "
                            f"{exc}") from None


def _config_int(config: dict[str, Any], name: str, default: int, lo: int, hi: int,
                url: str) -> int:
    value = config.pop(name, None)
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise LinkError(f"{url!r}: {name} (from python-can's configuration) must be an "
                        f"integer {lo}..{hi}, got {value!r}")
    return value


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
    def settings(cls, u: LinkUrl) -> CanSettings:
        """What the URL asks for, python-can's configuration applied, checked without
        opening anything (:class:`LinkError` naming the parameter and what is valid)."""
        interface, _, channel = u.target.partition("/")
        if not interface or not channel:
            raise LinkError(f"{u.url!r}: can:// needs {cls.TARGET_HELP}")
        if interface not in can.interfaces.VALID_INTERFACES:
            raise LinkError(f"{u.url!r}: unknown python-can interface {interface!r}; valid: "
                            + ", ".join(valid_interfaces()))
        for name in ("interface", "channel"):
            if name in u.params:
                raise LinkError(f"{u.url!r}: the {name} is the URL's target "
                                f"(can://INTERFACE/CHANNEL), not a parameter")
        if "receive_own_messages" in u.params:
            raise LinkError(f"{u.url!r}: receive_own_messages is the link's own: a host must "
                            f"not read back the requests it sends (it is off)")
        foreign = set(u.params) - set(cls.URL_PARAMS)
        p = UrlParams(u, cls.URL_PARAMS,
                      passthrough=python_can_options(interface, u.url) if foreign else (),
                      library=f"python-can's {interface} interface")
        given: dict[str, Any] = {k: can.util.cast_from_string(v) for k, v in p.extra.items()
                                 if k not in _BUS_ARGUMENTS}
        given |= {"interface": interface, "channel": channel}
        if "fd" in u.params:
            given["fd"] = p.flag("fd", False)
        if "bitrate" in u.params:
            given["bitrate"] = p.int("bitrate", 0, 10_000, 1_000_000)
        if "data_bitrate" in u.params:
            if not given.get("fd"):
                raise LinkError(f"{u.url!r}: data_bitrate needs fd=1")
            given["data_bitrate"] = p.int("data_bitrate", 0, given.get(
                "bitrate", params.CAN_DEFAULT_BITRATE), 16_000_000)
        if p.flag("ignore_config", False):
            config = dict(given)
        else:
            try:
                config = dict(can.util.load_config(config=given,
                                                   context=p.extra.get("config_context")))
            except (ValueError, TypeError, can.CanError) as exc:
                raise LinkError(f"{u.url!r}: python-can's configuration: {exc}") from None
        fd = bool(config.pop("fd", False))
        bitrate = _config_int(config, "bitrate", params.CAN_DEFAULT_BITRATE, 10_000,
                              1_000_000, u.url)
        data_bitrate = _config_int(config, "data_bitrate", params.CAN_DEFAULT_DATA_BITRATE,
                                   bitrate, 16_000_000, u.url)
        for name in ("interface", "channel", "receive_own_messages"):
            config.pop(name, None)
        return CanSettings(interface, channel, fd, bitrate, data_bitrate, rate_param(p), config)

    @classmethod
    def parse(cls, u: LinkUrl) -> tuple[str, str, bool, int, int, int]:
        """``(interface, channel, fd, bitrate, data_bitrate, rate_hz)`` of a URL."""
        s = cls.settings(u)
        return s.interface, s.channel, s.fd, s.bitrate, s.data_bitrate, s.rate_hz

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        report = cls.settings(u).load()
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> CanLink:
        s = cls.settings(u)
        s.load().check(u.url)
        return cls(u.url, s.open(u.url), s.fd, s.bitrate, s.data_bitrate, s.rate_hz)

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


def traced_message(t_ns: int, unit: can.Message, direction: str,
                   channel: str = "") -> can.Message:
    """A copy of a traced frame (:attr:`bus.medium.Medium.trace`) as python-can's
    listeners and writers take it: stamped with the medium's time ``t_ns`` (s), seen
    from the robot's connector (``is_rx``: the host sent it, ``direction`` "out"), on
    ``channel``."""
    msg = copy.copy(unit)
    msg.timestamp = t_ns * 1e-9
    msg.is_rx = direction == "out"
    msg.channel = channel or None
    return msg


class SnifferTap:
    """The medium tap (:data:`bus.medium.MediumTap`) of an in-process pair on
    python-can's ``virtual`` interface: every traced frame repeated onto the URL's
    channel, for the user's buses there (module docstring).

    Its own bus on that channel keeps the frames' virtual timestamps
    (``preserve_timestamps``); what others send on the channel reaches only it, and
    is dropped and counted (:attr:`ignored`): the bench never hears it.
    """

    def __init__(self, settings: CanSettings, url: str) -> None:
        self.channel = settings.channel
        self.bus: Any = settings.open(url, preserve_timestamps=True)
        #: Frames others sent on the channel (never delivered to the bench).
        self.ignored = 0

    def __call__(self, t_ns: int, unit: can.Message, direction: str) -> None:
        bus = self.bus
        if not bus.queue.empty():
            while bus.recv(timeout=0) is not None:
                self.ignored += 1
        if len(bus.channel) > 1:  # somebody else listens
            bus.send(traced_message(t_ns, unit, direction, self.channel))

    def close(self) -> None:
        self.bus.shutdown()


def _robot(u: LinkUrl, clock: Clock, options: dict[str, Any]) -> RobotEnd:
    """``serve``'s end: a CanGateway on its own bus of the URL's interface and channel."""
    no_options(u, options)
    CanLink.check(u)
    s = CanLink.settings(u)
    bus = s.open(u.url)
    medium = _can_medium(clock, s.channel)
    notes = (["python-can's virtual bus reaches hosts in this process only"]
             if s.interface == "virtual" else [])
    return RobotEnd("can", f"CAN bus {s.interface}/{s.channel}{' (FD)' if s.fd else ''}",
                    u.url, CanGateway(MediumFramePort(bus, medium), s.fd), medium, notes,
                    _close=bus.shutdown)


def _pair(u: LinkUrl, clock: Clock | None, deterministic: bool) -> LinkPair:
    """The host's CanLink and a CanGateway, each on its own bus (``deterministic``:
    python-can's virtual interface only, the two buses on a channel of their own and a
    :class:`SnifferTap` repeating the traffic onto the URL's channel)."""
    s = CanLink.settings(u)
    channel = s.channel
    if deterministic:
        if s.interface != "virtual":
            raise LinkError(f"{u.url!r}: an in-process pair runs CAN on python-can's "
                            f"virtual interface: can://virtual/CHANNEL[?fd=1&data_bitrate=N]"
                            f"; a {s.interface} bus needs a robot on that bus")
        channel = f"lucy-hil-pair-{next(_PRIVATE_CHANNELS)}:{s.channel}"
    opened: list[Any] = []
    try:
        host_bus = s.open(u.url, channel)
        opened.append(host_bus)
        robot_bus = s.open(u.url, channel)
        opened.append(robot_bus)
        tap = SnifferTap(s, u.url) if deterministic else None
    except BaseException:
        for bus in reversed(opened):
            bus.shutdown()
        raise
    link = CanLink(u.url, host_bus, s.fd, s.bitrate, s.data_bitrate, s.rate_hz)
    if clock is not None:
        link.use_clock(clock)
    medium = _can_medium(clock or link._now_ns, s.channel)
    if tap is not None:
        medium.taps.append(tap)

    def release() -> None:
        robot_bus.shutdown()
        if tap is not None:
            tap.close()
    robot = RobotEnd("can", f"CAN {s.interface}/{s.channel} (in process)", u.url,
                     CanGateway(MediumFramePort(robot_bus, medium), s.fd), medium,
                     _close=release)
    return LinkPair(link, robot)


SCHEME = LinkScheme("can", CanLink, "can://INTERFACE/CHANNEL", robot=_robot, pair=_pair)
