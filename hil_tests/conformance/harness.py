"""The robot side the conformance suite talks to, for any link URL.

:func:`make_robot` opens the host link a URL names and gives it a robot:

Emulated robots are the link registry's in-process pairs
(:func:`bus.scheme.pair_link`) with :class:`bus.fake_dpram.FakeRobot` units
behind the robot end:

* ``emu://...``: the FX2 gateway on the emulated USB channel;
* ``serial://pty?...``: a pseudo-terminal pair, a serial gateway on the master;
* ``can://virtual/CHANNEL?...`` (or any ``can://`` URL with ``robot="emulated"``):
  a CAN gateway on a second bus of the same channel.

They run on a virtual clock the test's own thread moves (one 125 us microframe
per step; no threads anywhere), so a run is repeatable: on ``emu://`` the fake
units' ISRs run every 500 us at a 250 us phase, behind a serial or CAN gateway
(which answers in the step a request arrives) after every step, so that two
exchanges in a row see fresh telemetry; a real CAN interface paired in process (``--robot emulated``
on ``can://socketcan/...``) runs on the wall clock, as its frames move in the
kernel's time. Anything else (``robot="external"``): whatever answers at the
URL (``lucy-hil serve`` in another process, or Lucy herself); only black-box
tests run. ``inside`` is True when the suite can look behind the link (gateway
counters, DPRAM words, fake units).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from bus import regmap
from bus.can_framing import CanFraming
from bus.cobs_framing import CobsFraming
from bus.endpoint import Endpoint, Framing
from bus.fake_dpram import FakeRobot
from bus.frame import CoreFraming
from bus.link import Link, check_url, open_link, parse_url
from bus.link_can import CanLink
from bus.load import LoadReport
from bus.messages import Frame, Message
from bus.scheme import LinkPair, pair_link
from lucy_hil.errors import LinkError

ROBOT_MODES = ("auto", "emulated", "external")
#: The paired robots' virtual microframe and the fake units' ISR period and phase, ns.
MICROFRAME_NS = 125_000
ISR_PERIOD_NS = 500_000
ISR_PHASE_NS = 250_000


class Robot:
    """A host link and (when emulated) the robot behind it."""

    inside = False
    #: What the suite waits for a reply (wall seconds; virtual on an emulated robot).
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


class PairedRobot(Robot):
    """An in-process pair of the URL's scheme with fake units behind its robot end
    (module docstring), pumped by the test's thread."""

    inside = True

    def __init__(self, url: str, virtual: bool = True) -> None:
        self.t_ns = 0
        self.virtual = virtual
        self._isr_phased = parse_url(url).scheme == "emu"
        self.pair: LinkPair = pair_link(url, (lambda: self.t_ns) if virtual else None,
                                        deterministic=virtual)
        super().__init__(self.pair.link)
        self.fake = FakeRobot()
        self.pair.link.attach_driver(self.step)

    @property
    def gateway_endpoint(self) -> Endpoint:
        return self.pair.gateway.endpoint

    def step(self) -> None:
        """One microframe: the robot end's turn, the fake units' ISRs at their phase."""
        assert self.fake is not None
        if self.virtual:
            self.t_ns += MICROFRAME_NS
            self.pair.poll(self.t_ns, self.fake.bus)
            if not self._isr_phased or self.t_ns % ISR_PERIOD_NS == ISR_PHASE_NS:
                self.fake.isr_all(self.t_ns)
        else:
            self.pair.poll(time.monotonic_ns(), self.fake.bus)
            self.fake.isr_all()

    def pump(self) -> None:
        for _ in range(ISR_PERIOD_NS // MICROFRAME_NS):
            self.step()

    def settle(self, periods: int = 3) -> None:
        for _ in range(periods):
            self.pump()
            if not self.virtual:
                time.sleep(0.002)
                self.pump()

    def inject_to_host(self, unit: Any) -> None:
        self.pair.gateway.send_unit(unit)

    def close(self) -> None:
        self.pair.close()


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
        return PairedRobot
    if u.scheme == "serial" and u.target == "pty":
        if mode == "external":
            raise LinkError("serial://pty makes its own pty pair: the robot is emulated")
        return PairedRobot
    if mode == "emulated" or (mode == "auto" and u.scheme == "can"
                              and u.target.startswith("virtual/")):
        if u.scheme != "can":
            raise LinkError(f"{url}: an emulated robot on {u.scheme}:// needs "
                            f"serial://pty or can://...")
        if u.target.startswith("virtual/"):
            return PairedRobot
        return lambda url: PairedRobot(url, virtual=False)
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
    if u.scheme in ("serial", "tcp"):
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


