"""The link registry: one entry per URL scheme, owning all three ends of a link.

A link is addressed by URL (``emu://``, ``serial://...``, ``can://...``,
``tcp://...``). Each scheme is one module with one :class:`LinkScheme`
object, named in :data:`SCHEMES` (python-can's ``BACKENDS`` idea: imported on
first use, so a missing optional library breaks only its own link). A scheme
owns

* its **host end**: a :class:`bus.link.Link` subclass (``open_link(url)``);
* its **robot end**: the gateway that serves a real link (``lucy-hil serve``):
  :func:`open_robot_end` -> :class:`RobotEnd`;
* its **in-process pairing**: host end, robot end and the medium between them on
  one clock (the testbench, the conformance suite): :func:`pair_link` ->
  :class:`LinkPair`.

Adding a link (UDP, EtherCAT...) is one module with its ``Link`` subclass, its
gateway and a ``SCHEME = LinkScheme(...)`` line, plus one line here
(docs/architecture.md, "Adding a link").
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qsl

from lucy_hil.errors import LinkError

if TYPE_CHECKING:
    from bus.gateway import Gateway as RobotGateway
    from bus.link import Link
    from bus.load import LoadReport
    from bus.medium import Medium
    from bus.parallel_bus import ParallelBus

#: scheme -> (module, attribute) of its :class:`LinkScheme`; imported on first use.
SCHEMES: dict[str, tuple[str, str]] = {
    "emu": ("bus.link_emu", "SCHEME"),
    "serial": ("bus.link_serial", "SCHEME"),
    "can": ("bus.link_can", "SCHEME"),
    "tcp": ("bus.link_tcp", "SCHEME"),
}

Clock = Callable[[], int]


@dataclass
class RobotEnd:
    """The robot's end of a link: the gateway serving what arrives (it drives the
    parallel bus), the medium it answers through, and what to tell a user.

    :meth:`poll` is the gateway's turn (every 125 us); :meth:`close` releases the
    port or bus.
    """

    kind: str  #: "usb", "serial", "tcp" or "can"
    description: str  #: what it is, for start-up lines
    host_url: str  #: the URL a host opens to reach it
    gateway: RobotGateway
    medium: Medium
    notes: list[str] = field(default_factory=list)
    _close: Callable[[], None] = lambda: None

    def poll(self, t_ns: int, bus: ParallelBus) -> int:
        """Serve every request that has arrived; returns how many."""
        return self.gateway.poll(t_ns, bus)

    def close(self) -> None:
        close, self._close = self._close, lambda: None
        close()


@dataclass
class LinkPair:
    """An in-process link: the host's :attr:`link` and the :attr:`robot` end, with the
    medium between them, on one clock (the pairing's)."""

    link: Link
    robot: RobotEnd
    #: Extra counters of the medium (``emu://``: the USB side's) for the summary.
    extra_figures: Callable[[], dict[str, int]] = dict

    @property
    def medium(self) -> Medium:
        return self.robot.medium

    @property
    def gateway(self) -> RobotGateway:
        return self.robot.gateway

    @property
    def kind(self) -> str:
        return self.robot.kind

    def poll(self, t_ns: int, bus: ParallelBus) -> int:
        """The robot end's turn at ``t_ns``."""
        return self.robot.poll(t_ns, bus)

    def figures(self) -> dict[str, int]:
        """The medium's counters (lost and corrupted units, and the scheme's own)."""
        return {**self.medium.figures(), **self.extra_figures()}

    def close(self) -> None:
        self.link.close()
        self.robot.close()


@dataclass(frozen=True)
class LinkScheme:
    """One URL scheme's ends (module docstring). ``robot`` and ``pair`` are None when
    the scheme has no such end (their callers then say what to use instead)."""

    name: str
    #: The host end's class (``from_url``, ``check``, ``URL_PARAMS``, ``TARGET_HELP``).
    host: type[Link]
    #: The URL forms, for messages and docs.
    forms: str
    #: ``(url, clock, options) -> RobotEnd``: serve a real link.
    robot: Callable[[LinkUrl, Clock, dict[str, Any]], RobotEnd] | None = None
    #: ``(url, clock | None, deterministic) -> LinkPair``: the in-process pairing;
    #: clock None: the wall clock (a real interface: frames move in the kernel's time).
    pair: Callable[[LinkUrl, Clock | None, bool], LinkPair] | None = None

    def check(self, u: LinkUrl) -> LoadReport:
        """Validate a URL of this scheme without opening anything."""
        return self.host.check(u)


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: ``scheme://target?params``."""

    url: str
    scheme: str
    target: str
    params: Mapping[str, str]


def parse_url(url: str) -> LinkUrl:
    """Split a link URL; raises :class:`LinkError` naming the valid schemes."""
    scheme, sep, rest = url.partition("://")
    valid = ", ".join(f"{s}://" for s in SCHEMES)
    if not sep or scheme not in SCHEMES:
        raise LinkError(f"{url!r}: unknown link scheme {scheme + '://' if sep else ''!r}; "
                        f"valid schemes: {valid}")
    target, _, query = rest.partition("?")
    # a name without "=" is a flag with an empty value, as pyserial's URL options take it
    pairs = parse_qsl(query, keep_blank_values=True)
    if any(not k for k, _ in pairs) or any(not part for part in query.split("&")[:-1]):
        raise LinkError(f"{url!r}: malformed query {query!r}")
    out: dict[str, str] = {}
    for k, v in pairs:
        if k in out:
            raise LinkError(f"{url!r}: parameter {k!r} given twice")
        out[k] = v
    return LinkUrl(url, scheme, target, out)


def check_url(url: str) -> LoadReport:
    """Validate a link URL and its bus load without opening it (:class:`LinkError`
    if it is wrong or the medium cannot carry the schedule)."""
    u = parse_url(url)
    return link_scheme(u.scheme).check(u)


def link_scheme(name: str) -> LinkScheme:
    """The :class:`LinkScheme` of ``name`` (imported on demand; :class:`LinkError` when
    unknown or its library is missing)."""
    try:
        module, attr = SCHEMES[name]
    except KeyError:
        raise LinkError(f"unknown link scheme {name!r}; valid: "
                        + ", ".join(f"{s}://" for s in SCHEMES)) from None
    try:
        scheme: LinkScheme = getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        raise LinkError(f"{name}:// needs a library that is not installed: {exc}") from None
    return scheme


def robot_forms() -> str:
    """Every URL form a robot end answers on (for messages)."""
    return ", ".join(s.forms for s in map(link_scheme, SCHEMES) if s.robot is not None)


def open_robot_end(url: str, clock: Clock, **options: Any) -> RobotEnd:
    """The robot's end of a real link at ``url`` (``lucy-hil serve``), its medium on
    ``clock``. ``options``: scheme-specific (``bind`` for ``tcp://``); one a scheme
    does not take is refused."""
    u = parse_url(url)
    scheme = link_scheme(u.scheme)
    if scheme.robot is None:
        raise LinkError(f"{url!r}: {u.scheme}:// has no robot end to serve; serve answers on "
                        f"{robot_forms()}")
    return scheme.robot(u, clock, dict(options))


def pair_link(url: str, clock: Clock | None, deterministic: bool = True) -> LinkPair:
    """Host end, robot end and the medium of ``url`` in this process, on ``clock``
    (None: the wall clock). ``deterministic``: refuse media whose timing is the
    kernel's (a real CAN interface), which would make a run depend on the wall clock."""
    u = parse_url(url)
    scheme = link_scheme(u.scheme)
    if scheme.pair is None:
        raise LinkError(f"{url!r}: {u.scheme}:// cannot be paired in one process; use "
                        f"emu://, serial://pty or can://virtual/CHANNEL")
    check_url(url)
    return scheme.pair(u, clock, deterministic)


def no_options(u: LinkUrl, options: dict[str, Any]) -> None:
    """Refuse robot-end options a scheme does not take (:class:`LinkError`)."""
    if options:
        name = next(iter(options))
        raise LinkError(f"--{name} applies to tcp:// only, not {u.url!r}")
