"""Host-side links, addressed by URL.

=============================================  ==========================================
URL                                            link
=============================================  ==========================================
``emu://`` (default), ``emu://fx2``            the in-process emulated robot behind an
                                               emulated FX2 (:mod:`bus.link_emu`)
``serial://PATH?baudrate=N``                   COBS frames on a pyserial port; PATH may be
                                               any pyserial URL (``serial://loop://``)
``can://INTERFACE/CHANNEL?fd=1``               python-can, classic or FD CAN
``tcp://HOST:PORT``                            COBS frames over TCP (``lucy-hil serve
                                               --link tcp://:PORT`` listens)
=============================================  ==========================================

Every link takes ``rate_hz`` (the schedule it must carry, default 2000): a
link refuses to open when its medium cannot carry that rate, saying the
highest it can. An unknown scheme or parameter is a :class:`LinkError`
listing the valid ones; nothing is silently ignored.

:class:`Link` owns numbering, decoding, CRC and sequence checks, statistics and
timeouts (through :class:`bus.endpoint.Endpoint`); a subclass only moves
units (``_write_unit``, ``_read_unit``). A bad frame from the robot is counted
and dropped, never raised. Back-ends are imported lazily from the link registry
(:data:`bus.scheme.SCHEMES`, where each scheme also owns its robot end and its
in-process pairing), so a missing optional library breaks only its own link.

A link runs on the wall clock, or on a virtual one (:meth:`Link.use_clock`: an
in-process pair on the testbench's clock, where it never waits on the wall
clock and a timeout is a :class:`lucy_hil.errors.SimTimeoutError`).
"""

from __future__ import annotations

import threading
import time
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from types import TracebackType
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from bus import params, regmap
from bus.endpoint import Endpoint, Framing
from bus.load import LoadReport
from bus.messages import (
    BS_PRESENT,
    REPLY_BIT,
    REPLY_OF,
    Frame,
    Identity,
    IdentRequest,
    ImageFrame,
    Message,
    MsgType,
    spec_of,
)
from bus.scheme import LinkUrl, check_url, link_scheme, parse_url
from bus.stats import LinkStats
from lucy_hil.errors import LinkError, LucyHilError, SimTimeoutError, WallTimeoutError

__all__ = ["DEFAULT_URL", "RATE_PARAM", "Link", "LinkUrl", "UrlParams", "check_url",
           "identity_problems", "link_class", "no_leaks", "open_link", "open_links",
           "parse_url", "rate_param"]

DEFAULT_URL = "emu://"

_OPEN: weakref.WeakSet[Link] = weakref.WeakSet()


class UrlParams:
    """Typed access to a URL's parameters; unknown names are refused up front.

    ``allowed``: the parameters this project owns (name -> help). ``passthrough``:
    names a library takes (pyserial's, python-can's), handed on untouched in
    :attr:`extra`; ``library`` names it in messages. ``aliases``: other spellings of
    an owned name (``baud`` for ``baudrate``). A name neither list knows is a
    :class:`LinkError` naming both lists.
    """

    def __init__(self, u: LinkUrl, allowed: Mapping[str, str], *,
                 passthrough: Iterable[str] = (), library: str = "",
                 aliases: Mapping[str, str] | None = None) -> None:
        self.u = u
        values = dict(u.params)
        for alias, name in (aliases or {}).items():
            if alias in values:
                if name in values:
                    raise LinkError(f"{u.url!r}: {alias} and {name} are the same parameter; "
                                    f"give one")
                values[name] = values.pop(alias)
        #: The parameters, aliases replaced by the names they stand for.
        self.values: dict[str, str] = values
        theirs = sorted(set(passthrough) - set(allowed))
        unknown = sorted(set(values) - set(allowed) - set(theirs))
        if unknown:
            own = "; ".join(f"{k} ({h})" for k, h in allowed.items())
            message = (f"{u.url!r}: unknown parameter{'s' if len(unknown) > 1 else ''} "
                       f"{', '.join(unknown)}; valid for {u.scheme}://: {own}")
            if library:
                message += (f"; passed to {library}: {', '.join(theirs)}" if theirs
                            else f"; {library} takes none here")
            raise LinkError(message)
        #: The pass-through parameters (raw strings), for the library.
        self.extra: dict[str, str] = {k: v for k, v in values.items() if k in theirs}

    def int(self, name: str, default: int, lo: int, hi: int) -> int:
        raw = self.values.get(name)
        if raw is None:
            return default
        try:
            value = int(raw)
        except ValueError:
            raise LinkError(f"{self.u.url!r}: {name} must be an integer, got {raw!r}") from None
        if not lo <= value <= hi:
            raise LinkError(f"{self.u.url!r}: {name} must be {lo}..{hi}, got {value}")
        return value

    def flag(self, name: str, default: bool) -> bool:
        raw = self.values.get(name)
        if raw is None:
            return default
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off"):
            return False
        raise LinkError(f"{self.u.url!r}: {name} must be 0 or 1, got {raw!r}")


#: Parameter every link takes.
RATE_PARAM = {"rate_hz": f"schedule rate in Hz the link must carry (default {params.RATE_HZ})"}


def rate_param(p: UrlParams) -> int:
    return p.int("rate_hz", params.RATE_HZ, 1, 100_000)


class Link(ABC):
    """The host's end of a link to the robot.

    ``send(msg)`` numbers and sends a request; ``recv(timeout_s)`` returns the
    next accepted reply as a :class:`bus.messages.Frame` or None;
    ``exchange(msg, timeout_s)`` sends and waits for the reply that answers it.
    Counters are in :attr:`stats`. Use as a context manager or call
    :meth:`close`.
    """

    scheme: ClassVar[str]
    #: URL parameter name -> help, checked by :func:`open_link`.
    URL_PARAMS: ClassVar[dict[str, str]] = {}
    #: What the URL's target names (for error messages and docs).
    TARGET_HELP: ClassVar[str] = ""

    def __init__(self, url: str, framing: Framing, rate_hz: int = params.RATE_HZ) -> None:
        self.url = url
        self.rate_hz = rate_hz
        self.endpoint = Endpoint(framing, "host")
        self._ready: deque[Frame] = deque()
        self._closed = False
        #: The virtual clock (:meth:`use_clock`), None on the wall clock.
        self._clock: Callable[[], int] | None = None
        _OPEN.add(self)

    @classmethod
    @abstractmethod
    def from_url(cls, u: LinkUrl) -> Link:
        """Open the link a parsed URL names (after :meth:`check`)."""

    @classmethod
    @abstractmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        """Validate a parsed URL without opening anything: its target and
        parameters, and the load of its schedule (refused above 100 %)."""

    # --- what a back-end provides --------------------------------------------------------
    @abstractmethod
    def _write_unit(self, unit: Any) -> None:
        """Put one unit (a transfer, a byte string, a CAN frame) on the medium."""

    @abstractmethod
    def _read_unit(self, timeout_ns: int) -> Any | None:
        """One received unit, waiting at most ``timeout_ns``; None if none came."""

    def _close(self) -> None:  # noqa: B027 - a medium with nothing to release keeps it
        """Release the medium."""

    def _start_session(self) -> None:  # noqa: B027 - a medium with sessions of its own
        """Prepare the medium before a session's first request (:meth:`identify`);
        a byte stream discards stale input and ends any frame left open."""

    def _now_ns(self) -> int:
        """The clock timeouts are measured on (the wall clock, or :meth:`use_clock`'s)."""
        clock = self._clock
        return time.monotonic_ns() if clock is None else clock()

    def _timeout(self, what: str) -> LucyHilError:
        if self._clock is not None:
            return SimTimeoutError(what + " (virtual time)")
        return WallTimeoutError(what)

    def _unit_t_ns(self) -> int:
        """Arrival time stamped on frames from the unit just read."""
        return self._now_ns()

    @property
    def _can_wait(self) -> bool:
        """False when waiting cannot make anything arrive (a virtual clock without a
        driver: nobody moves time)."""
        return self._clock is None or self._driver is not None

    #: Called while ``recv`` waits (see :meth:`attach_driver`).
    _driver: Callable[[], Any] | None = None
    #: Longest single wait on the medium between two driver calls, ns.
    DRIVER_SLICE_NS = 1_000_000

    def attach_driver(self, step: Callable[[], Any] | None) -> None:
        """Run ``step()`` whenever ``recv`` or ``exchange`` wait, so that a robot
        served by the same thread (a gateway polled in-process) can answer.
        ``None`` detaches it. On a virtual clock the driver must move that clock."""
        self._driver = step

    def use_clock(self, clock: Callable[[], int]) -> None:
        """Run on the virtual clock ``clock`` (integer ns): frames are stamped and
        timeouts measured on it, the medium is never waited on in wall time (a
        receive looks once), and a timeout is a :class:`SimTimeoutError`."""
        self._clock = clock

    # --- public -------------------------------------------------------------------------------
    @property
    def stats(self) -> LinkStats:
        return self.endpoint.stats

    @property
    def closed(self) -> bool:
        return self._closed

    def load(self) -> LoadReport | None:
        """This link's bus-load budget at its ``rate_hz`` (None when not modelled)."""
        return None

    def send(self, msg: Message) -> int:
        """Send a request; returns its sequence number."""
        self._check_open()
        spec = spec_of(msg)
        if spec.reply:
            raise TypeError(f"the host sends requests, not {spec.mtype.name}")
        seq, units = self.endpoint.encode(msg)
        for unit in units:
            self._write_unit(unit)
        return seq

    def send_image(self, mtype: MsgType, image: Sequence[int] | NDArray[np.uint16]) -> int:
        """Send a request given as its word image (:class:`bus.messages.MessageSpec`;
        e.g. a uint16 array a controller filled); returns its sequence number. The
        fast form of :meth:`send`: the same units, without a message object."""
        self._check_open()
        if mtype & REPLY_BIT:
            raise TypeError(f"the host sends requests, not {MsgType(mtype).name}")
        seq, units = self.endpoint.encode_image(mtype, image)
        for unit in units:
            self._write_unit(unit)
        return seq

    def send_raw(self, unit: Any) -> None:
        """Put an arbitrary unit on the medium (fault injection, conformance tests);
        it is counted as a wire frame, not as a frame."""
        self._check_open()
        self.stats.wire_frames_sent += 1
        self.stats.bytes_sent += self.endpoint.framing.unit_bytes(unit)
        self._write_unit(unit)

    def recv(self, timeout_s: float = 0.0) -> Frame | None:
        """The next accepted reply, waiting at most ``timeout_s``; None if none."""
        self._check_open()
        if self._ready:
            return self._ready.popleft()
        deadline = self._now_ns() + int(timeout_s * 1e9)
        while True:
            remaining = deadline - self._now_ns()
            wait = 0 if self._clock is not None else remaining
            if self._driver is not None and remaining > 0:
                unit = self._read_unit(min(wait, self.DRIVER_SLICE_NS))
                if unit is None:
                    self._driver()
                    continue
            else:
                unit = self._read_unit(max(wait, 0))
            if unit is None:
                if remaining <= 0 or not self._can_wait:
                    if timeout_s > 0:
                        self.stats.timeouts += 1
                    return None
                continue
            self._ready.extend(self.endpoint.feed(unit, self._unit_t_ns()))
            if self._ready:
                return self._ready.popleft()
            if remaining <= 0 and timeout_s > 0:  # bytes keep coming, none a reply: the
                self.stats.timeouts += 1  # deadline holds all the same (a flooding peer)
                return None

    def recv_all(self) -> list[Frame]:
        """Every reply already received, without waiting."""
        out: list[Frame] = []
        while (f := self.recv(0.0)) is not None:
            out.append(f)
        return out

    def recv_latest(self) -> Frame | None:
        """The newest reply already received (older ones are discarded)."""
        frames = self.recv_all()
        return frames[-1] if frames else None

    def recv_all_images(self) -> list[ImageFrame]:
        """:meth:`recv_all` as word images: every reply already received, without
        waiting (each counted and checked as by :meth:`recv`), its words in a uint16
        array and no message objects built."""
        self._check_open()
        out: list[ImageFrame] = []
        for frame in self._ready:  # decoded by an earlier recv() and not taken
            spec = spec_of(frame.msg)
            out.append(ImageFrame(frame.seq, int(spec.mtype),
                                  np.array(spec.image(frame.msg), np.uint16), frame.t_ns))
        self._ready.clear()
        feed = self.endpoint.feed_images
        while (unit := self._read_unit(0)) is not None:
            out += feed(unit, self._unit_t_ns())
        return out

    def recv_latest_image(self) -> ImageFrame | None:
        """:meth:`recv_latest` as a word image: the newest reply already received
        (older ones are discarded; :meth:`recv_all_images`)."""
        frames = self.recv_all_images()
        return frames[-1] if frames else None

    def exchange(self, msg: Message, timeout_s: float = 0.05) -> Frame:
        """Send ``msg`` and return the reply that answers it; older replies are
        skipped. Raises :class:`WallTimeoutError` (``emu://``:
        :class:`SimTimeoutError`, virtual time) when none comes in ``timeout_s``."""
        seq = self.send(msg)
        want = REPLY_OF[spec_of(msg).mtype]
        modulus = self.endpoint.framing.seq_modulus
        deadline = self._now_ns() + int(timeout_s * 1e9)
        while True:
            remaining = deadline - self._now_ns()
            frame = self.recv(max(remaining, 0) / 1e9) if remaining > 0 else None
            if frame is None:
                raise self._timeout(f"{self.url}: no reply to {spec_of(msg).mtype.name} "
                                    f"seq {seq} within {timeout_s * 1e3:g} ms")
            if spec_of(frame.msg).mtype == want and \
                    (frame.msg.ack - seq) % modulus == 0:  # type: ignore[union-attr]
                return frame

    #: IDENT_REQUESTs the newest :meth:`identify` sent (1: answered at the first).
    identify_attempts = 0

    def identify(self, timeout_s: float = 0.5) -> Identity:
        """Start a session: ask every unit for its identity (the IDENT_REQUEST re-syncs
        the robot's sequence tracking, docs/protocol.md §7). Up to
        :data:`bus.params.IDENTIFY_ATTEMPTS` requests, ``timeout_s`` each; the
        timeout of the last one is raised. Raises :class:`LinkError` saying what is
        missing or mismatched."""
        for attempt in range(1, params.IDENTIFY_ATTEMPTS + 1):
            self.identify_attempts = attempt
            self._start_session()
            try:
                frame = self.exchange(IdentRequest(), timeout_s)
                break
            except (WallTimeoutError, SimTimeoutError):
                if attempt == params.IDENTIFY_ATTEMPTS:
                    raise
        assert isinstance(frame.msg, Identity)
        problems = identity_problems(frame.msg)
        if problems:
            raise LinkError(f"{self.url}: the robot does not conform: " + "; ".join(problems))
        return frame.msg

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        self._close()

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError(f"{self.url}: link is closed")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}{' closed' if self._closed else ''}>"


def identity_problems(ident: Identity) -> list[str]:
    """What is wrong with an IDENTITY reply: absent units, wrong magic, kind, unit
    index or word-map major version."""
    problems = []
    for k, (status, unit) in enumerate(zip(ident.status, ident.units, strict=True)):
        kind = regmap.KIND_SENSOR if k == regmap.SENSOR_UNIT_INDEX else regmap.KIND_JOINT
        if not status & BS_PRESENT:
            problems.append(f"unit {k} does not answer on the parallel bus")
        elif unit.magic != regmap.MAGIC_VALUE:
            problems.append(f"unit {k}: magic 0x{unit.magic:04X}, expected "
                            f"0x{regmap.MAGIC_VALUE:04X}")
        elif unit.kind != kind or unit.unit != k:
            problems.append(f"unit {k} reports kind {unit.kind} unit {unit.unit}, expected "
                            f"kind {kind} unit {k}")
        elif unit.regmap_version >> 8 != regmap.REGMAP_VERSION >> 8:
            problems.append(f"unit {k}: word map {unit.regmap_version >> 8}."
                            f"{unit.regmap_version & 0xFF}, this host uses "
                            f"{regmap.REGMAP_VERSION >> 8}.x")
    return problems


def link_class(scheme: str) -> type[Link]:
    """The :class:`Link` subclass of a scheme (imported on demand)."""
    return link_scheme(scheme).host


def open_link(url: str = DEFAULT_URL) -> Link:
    """Open the link ``url`` names (see the module docstring for the forms)."""
    u = parse_url(url)
    return link_class(u.scheme).from_url(u)


def open_links() -> list[Link]:
    """Links opened and not yet closed (the test fixtures check for leaks)."""
    return [link for link in list(_OPEN) if not link.closed]


@contextmanager
def no_leaks(grace_s: float = 1.0) -> Iterator[None]:
    """Fail (AssertionError) when the block leaves a link open or a thread running
    (threads get ``grace_s`` to finish); leaked links are closed first. The test
    fixtures of ``tests/bus`` and of the conformance suite use it."""
    before_links = set(map(id, open_links()))
    before_threads = set(threading.enumerate())
    yield
    leaked = [lk for lk in open_links() if id(lk) not in before_links]
    for lk in leaked:
        lk.close()
    deadline = time.monotonic() + grace_s
    while True:
        threads = [t for t in threading.enumerate() if t not in before_threads and t.is_alive()]
        if not threads or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not leaked, f"left open: {leaked}"
    assert not threads, f"left running: {threads}"
