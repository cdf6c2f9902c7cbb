"""The robot side the conformance suite talks to, for any link URL.

:func:`make_robot` opens the host link a URL names and gives it a robot:

* ``emu://...``: the in-process FX2 gateway with :class:`bus.fake_dpram.FakeRobot`
  units, on a virtual clock (125 us microframes, unit ISRs at a 250 us phase).
* ``serial://pty?...``: a pseudo-terminal pair; the host link opens the slave
  device, a :class:`bus.gateway.SerialGateway` with fake units serves the master.
* ``can://virtual/CHANNEL?...`` (or any ``can://`` URL with ``robot="emulated"``):
  a :class:`bus.gateway.CanGateway` with fake units on a second bus of the same
  channel.
* anything else (``robot="external"``): whatever answers at the URL (``lucy-hil
  serve`` in another process, or Lucy herself); only black-box tests run.

Emulated robots are pumped by the test's own thread (no threads anywhere), so a
run is repeatable. ``inside`` is True when the suite can look behind the link
(gateway counters, DPRAM words, fake units).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import can

from bus import regmap
from bus.can_framing import CanFraming
from bus.cobs_framing import CobsFraming
from bus.endpoint import Endpoint, Framing
from bus.fake_dpram import FakeRobot
from bus.frame import CoreFraming
from bus.gateway import CanGateway, RobotGateway, SerialGateway
from bus.link import Link, check_url, open_link, parse_url
from bus.link_can import CanLink, open_can_bus
from bus.link_emu import EmuLink
from bus.link_serial import FdPort
from bus.load import LoadReport
from bus.messages import Frame, Message
from lucy_hil.errors import LinkError

ROBOT_MODES = ("auto", "emulated", "external")


class Robot:
    """A host link and (when emulated) the robot behind it."""

    inside = False
    #: What the suite waits for a reply (wall seconds; virtual on ``emu://``).
    reply_timeout_s = 0.5

    def __init__(self, link: Link) -> None:
        self.link = link
        self.fake: FakeRobot | None = None

    @property
    def gateway_endpoint(self) -> Endpoint | None:
        return None

    def pump(self) -> None:
        """Let an emulated robot serve what it has received."""

    def exchange(self, msg: Message, timeout_s: float | None = None) -> Frame:
        """Send ``msg`` and wait for the reply that answers it."""
        return self.link.exchange(msg, timeout_s or self.reply_timeout_s)

    def settle(self, periods: int = 3) -> None:
        """Give the robot time to serve and the units to run a few ISRs."""
        for _ in range(periods):
            self.pump()

    def inject_to_host(self, unit: Any) -> None:
        """Deliver a raw unit to the host link as if the robot had sent it."""
        raise NotImplementedError("needs an emulated robot")

    def close(self) -> None:
        self.link.close()


class EmuRobot(Robot):
    inside = True
    MICROFRAME_NS = 125_000

    def __init__(self, url: str) -> None:
        link = open_link(url)
        assert isinstance(link, EmuLink)
        super().__init__(link)
        self.emu = link
        self.fake = FakeRobot()
        self.t_ns = 0
        link.attach_driver(self.step)

    @property
    def gateway_endpoint(self) -> Endpoint:
        return self.emu.gateway.endpoint

    def step(self) -> None:
        """One microframe of virtual time; unit ISRs every 500 us at phase 250 us."""
        assert self.fake is not None
        self.t_ns += self.MICROFRAME_NS
        self.emu.gateway.microframe(self.t_ns, self.fake.bus)
        if self.t_ns % 500_000 == 250_000:
            self.fake.isr_all(self.t_ns)

    def pump(self) -> None:
        for _ in range(4):
            self.step()

    def inject_to_host(self, unit: bytes) -> None:
        self.emu.channel.host_in.append((unit, self.t_ns))


class _PumpedRobot(Robot):
    """Serial/CAN robot with a gateway pumped by the test thread (wall clock)."""

    inside = True

    def __init__(self, link: Link, gateway: RobotGateway) -> None:
        super().__init__(link)
        self.gateway = gateway
        self.fake = FakeRobot()
        link.attach_driver(self.pump)

    @property
    def gateway_endpoint(self) -> Endpoint:
        return self.gateway.endpoint

    def pump(self) -> None:
        assert self.fake is not None
        self.gateway.poll(time.monotonic_ns(), self.fake.bus)
        self.fake.isr_all()

    def settle(self, periods: int = 3) -> None:
        for _ in range(periods):
            self.pump()
            time.sleep(0.002)
            self.pump()


class PtyRobot(_PumpedRobot):
    def __init__(self, url: str) -> None:
        u = parse_url(url)
        master, slave = os.openpty()
        path = os.ttyname(slave)
        os.close(slave)
        port = FdPort(master)
        query = url.partition("?")[2]
        try:
            link = open_link(f"serial://{path}" + (f"?{query}" if query else ""))
        except BaseException:
            port.close()
            raise
        assert u.target == "pty"
        super().__init__(link, SerialGateway(port))
        self.port = port

    def inject_to_host(self, unit: bytes) -> None:
        self.port.write(unit)
        time.sleep(0.002)

    def close(self) -> None:
        super().close()
        self.port.close()


class CanRobot(_PumpedRobot):
    def __init__(self, url: str) -> None:
        link = open_link(url)
        assert isinstance(link, CanLink)
        interface, channel, fd, bitrate, data_bitrate, _ = CanLink.parse(parse_url(url))
        try:
            self.robot_bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, url)
        except BaseException:
            link.close()
            raise
        super().__init__(link, CanGateway(self.robot_bus, fd))

    def inject_to_host(self, unit: can.Message) -> None:
        self.robot_bus.send(unit)

    def close(self) -> None:
        super().close()
        self.robot_bus.shutdown()


class ExternalRobot(Robot):
    """Whatever answers at the URL; the suite sees only the host link."""

    def __init__(self, url: str) -> None:
        super().__init__(open_link(url))

    def settle(self, periods: int = 3) -> None:
        time.sleep(periods * 0.0005 + 0.01)


def robot_kind(url: str, mode: str = "auto") -> Callable[[str], Robot]:
    """Which :class:`Robot` a URL gets in ``mode`` (see the module docstring)."""
    if mode not in ROBOT_MODES:
        raise LinkError(f"robot mode must be one of {', '.join(ROBOT_MODES)}, got {mode!r}")
    u = parse_url(url)
    if u.scheme == "emu":
        if mode == "external":
            raise LinkError("emu:// is always the emulated robot")
        return EmuRobot
    if u.scheme == "serial" and u.target == "pty":
        if mode == "external":
            raise LinkError("serial://pty makes its own pty pair: the robot is emulated")
        return PtyRobot
    if mode == "emulated" or (mode == "auto" and u.scheme == "can"
                              and u.target.startswith("virtual/")):
        if u.scheme == "serial":
            raise LinkError(f"{url}: an emulated robot on serial needs serial://pty")
        return CanRobot
    return ExternalRobot


def check_robot_url(url: str, mode: str = "auto") -> LoadReport:
    """Validate a URL for the suite without opening anything: the robot mode, the
    link's parameters and its bus load (:class:`LinkError` when wrong)."""
    robot_kind(url, mode)
    return check_url(url)


def framing_for_url(url: str) -> Framing:
    """The framing the link a URL names would use (validates the URL, opens nothing)."""
    u = parse_url(url)
    if u.scheme == "can":
        return CanFraming(CanLink.parse(u)[2])
    if u.scheme == "serial":
        return CobsFraming()
    return CoreFraming()


def make_robot(url: str, mode: str = "auto") -> Robot:
    """The robot for ``url``, with its session started as the protocol says: by
    an identify exchange (which also resynchronises sequence numbers)."""
    robot = robot_kind(url, mode)(url)
    try:
        robot.link.identify(robot.reply_timeout_s)
    except BaseException:
        robot.close()
        raise
    return robot


def n_units() -> int:
    return regmap.N_UNITS
