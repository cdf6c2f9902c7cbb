"""The medium between a link's host end and its robot end: faults, counters, trace.

A :class:`Medium` sits at the robot's connector (where ``lucy-hil serve`` sees
the bytes of a host in another process, and where the in-process pairs put it
too, so both apply a fault the same way): every unit the robot reads (direction
``"out"``: host -> robot) and every unit it writes (``"in"``) passes its
:attr:`Medium.fault` hook, a :data:`MediumFault`, which may alter it or lose it
(counted in :attr:`Medium.lost_units`). A unit is a USB packet on ``emu://``
(in the FX2 channel's microframe), the bytes of one read or write on a byte
stream, a ``can.Message`` on CAN. A unit the robot writes that its port could
not send (a host that stopped reading: the port drops it whole rather than
block) is counted in :attr:`Medium.dropped_units`. A CAN medium keeps a :attr:`Medium.trace` of
every frame the robot received or sent, after the fault, stamped with the
medium's clock (a sniffer at the robot's connector), and hands each to its
:attr:`Medium.taps` as it passes (python-can listeners, the in-process pair's
repeater onto the user's virtual channel).

:func:`lose_all` and :func:`corrupter` are the hooks the link faults use.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bus.ports import BytePort, FramePort, wait_fds_of
from lucy_hil.errors import LinkError, ParameterError

#: ``(direction, unit, t_ns) -> unit | None``: a fault on a link's medium. ``direction``
#: is ``"out"`` (host -> robot) or ``"in"``; None loses the unit.
MediumFault = Callable[[str, Any, int], Any]
#: ``(t_ns, unit, direction) -> None``: called with every unit a traced medium passes.
MediumTap = Callable[[int, Any, str], None]
#: One entry of :attr:`Medium.trace`: ``(t_ns, unit, direction)``.
TraceEntry = tuple[int, Any, str]
Clock = Callable[[], int]


def flip_bit(unit: Any, bit: int) -> Any:
    """``unit`` with one bit of its payload flipped (bytes or a ``can.Message``'s data)."""
    if isinstance(unit, bytes | bytearray | memoryview):
        data = bytearray(unit)
        data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    import can

    data = bytearray(unit.data)
    data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=unit.arbitration_id, data=data,
                       is_extended_id=unit.is_extended_id, is_fd=unit.is_fd,
                       bitrate_switch=unit.bitrate_switch, check=False)


def unit_length(unit: Any) -> int:
    """Payload bytes of a unit (bytes, or a ``can.Message``)."""
    return len(unit) if isinstance(unit, bytes | bytearray | memoryview) else len(unit.data)


def lose_all(direction: str, unit: Any, t_ns: int) -> None:
    """A :data:`MediumFault` that loses every unit (link loss)."""
    return None


def corrupter(seed: int, fraction: float, counted: Callable[[], None]) -> MediumFault:
    """A :data:`MediumFault` flipping one bit in a ``fraction`` of the units (seeded by
    ``seed``); ``counted()`` is called per corrupted unit."""
    if not 0.0 <= fraction <= 1.0:
        raise ParameterError(f"fraction must be within 0..1, got {fraction}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0DE]))

    def hook(direction: str, unit: Any, t: int) -> Any:
        n = unit_length(unit)
        if not n or rng.random() >= fraction:
            return unit
        bit = int(rng.integers(0, 8 * n))
        counted()
        return flip_bit(unit, bit)
    return hook


class Medium:
    """Faults and counters of one link's medium (module docstring), on ``clock``.

    ``kind`` names the medium ("usb", "serial", "tcp", "can"), ``unit_name`` what
    one unit is called in fault events ("USB packets", ...).
    """

    def __init__(self, clock: Clock, kind: str, unit_name: str, traced: bool = False) -> None:
        self.clock = clock
        self.kind = kind
        self.unit_name = unit_name
        self.fault: MediumFault | None = None
        self.lost_units = 0
        self.corrupted_units = 0
        #: Units the robot wrote that its port dropped (the peer did not drain it).
        self.dropped_units = 0
        #: ``(t_ns, unit, direction)`` of every unit received ("out") or sent ("in") at
        #: the robot (when traced).
        self.trace: list[TraceEntry] | None = [] if traced else None
        #: Called with every traced unit as it passes (a traced medium only).
        self.taps: list[MediumTap] = []
        #: The interface name a trace log gives these units (CAN: candump's).
        self.trace_name = ""

    def count_corrupted(self) -> None:
        """The ``counted`` callback of :func:`corrupter`."""
        self.corrupted_units += 1

    def pass_unit(self, direction: str, unit: Any) -> Any:
        """``unit`` as the medium delivers it (the fault's say), or None when lost."""
        hook = self.fault
        if hook is not None:
            unit = hook(direction, unit, self.clock())
            if unit is None:
                self.lost_units += 1
                return None
        if self.trace is not None:
            t = self.clock()
            self.trace.append((t, unit, direction))
            for tap in self.taps:
                tap(t, unit, direction)
        return unit

    def figures(self) -> dict[str, int]:
        """This medium's counters for the summary's ``link`` table."""
        return {"lost_units": self.lost_units, "corrupted_packets": self.corrupted_units}


class MediumBytePort:
    """A robot's :class:`BytePort` behind a :class:`Medium`: what it reads passes the
    fault as ``"out"``, what it writes as ``"in"``."""

    def __init__(self, port: BytePort, medium: Medium) -> None:
        self.port = port
        self.medium = medium

    @property
    def in_waiting(self) -> int:
        return int(self.port.in_waiting)

    def read(self, n: int) -> bytes:
        data = self.port.read(n)
        if not data:
            return b""
        out = self.medium.pass_unit("out", data)
        return bytes(out) if out else b""

    def write(self, data: bytes, /) -> int:
        out = self.medium.pass_unit("in", data)
        if not out:
            return 0
        n = self.port.write(out)
        if n == 0:  # the port dropped it (None: pyserial took it)
            self.medium.dropped_units += 1
            return 0
        return len(out) if n is None else n

    def fileno(self) -> int:
        return int(self.port.fileno())  # type: ignore[attr-defined]

    @property
    def connections(self) -> int | None:
        """The port's host connections so far (a TCP server's; None for a line)."""
        return getattr(self.port, "connections", None)

    def wait_fds(self) -> list[int]:
        return wait_fds_of(self.port)

    @property
    def rest_pending(self) -> bool:
        """The port holds the end of a unit it could not send whole yet."""
        return bool(getattr(self.port, "rest_pending", False))

    def flush_rest(self) -> bool:
        """Send what the port holds of an earlier unit; True when nothing is left."""
        flush = getattr(self.port, "flush_rest", None)
        return True if flush is None else bool(flush())

    def close(self) -> None:
        if self.rest_pending:  # a unit cut short on the line: the peer never gets it whole
            self.medium.dropped_units += 1
        self.port.close()


class MediumFramePort:
    """A robot's CAN bus (:class:`FramePort`) behind a :class:`Medium`: every frame
    received passes the fault as ``"out"``, every frame sent as ``"in"``; receiving
    never blocks."""

    def __init__(self, bus: FramePort, medium: Medium) -> None:
        self.bus = bus
        self.medium = medium

    def send(self, msg: Any, timeout: float | None = None) -> None:
        out = self.medium.pass_unit("in", msg)
        if out is not None:
            import can

            try:
                self.bus.send(out, timeout=0)
            except can.CanError:  # the transmit queue is full: nobody takes the frames
                self.medium.dropped_units += 1

    def recv(self, timeout: float | None = None) -> Any:
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return None
            out = self.medium.pass_unit("out", msg)
            if out is not None:
                return out

    def shutdown(self) -> None:
        self.bus.shutdown()


#: Longest wall time an in-process pty end waits for bytes its peer wrote (kernel latency).
PTY_SETTLE_S = 1.0


class SettledPort:
    """One end of an in-process pty pair as a :class:`BytePort` that reads exactly
    what its peer wrote before.

    The kernel moves pty bytes asynchronously (a flush work item), so a reader
    polled right after the writer might see none, or part, of what was written;
    that would make an in-process run depend on the wall clock. Each end counts
    what it wrote and what it read, and :attr:`in_waiting` first waits (wall clock,
    at most :data:`PTY_SETTLE_S`) until every byte its peer has written is
    readable: a poll sees exactly what was sent before it in virtual time.
    """

    def __init__(self, port: BytePort, what: str) -> None:
        self.port = port
        self.what = what
        self.written = 0
        self.consumed = 0
        self.peer: SettledPort | None = None

    @staticmethod
    def pair(a: BytePort, b: BytePort, what: str) -> tuple[SettledPort, SettledPort]:
        """Two ends that know each other."""
        ea, eb = SettledPort(a, what), SettledPort(b, what)
        ea.peer, eb.peer = eb, ea
        return ea, eb

    @property
    def timeout(self) -> float | None:
        return getattr(self.port, "timeout", 0.0)

    def fileno(self) -> int:
        return int(self.port.fileno())  # type: ignore[attr-defined]

    def write(self, data: bytes, /) -> int:
        n = self.port.write(data) or 0
        flush = getattr(self.port, "flush_rest", None)  # bus.ports.FdPort: a rest queued
        if flush is not None and not flush():
            deadline = time.monotonic() + PTY_SETTLE_S
            while not flush():  # the peer reads only when this side returns: wait here
                if time.monotonic() > deadline:
                    raise LinkError(f"{self.what}: the pty took no bytes for "
                                    f"{PTY_SETTLE_S:g} s")
                time.sleep(20e-6)
        self.written += n
        return len(data)

    @property
    def in_waiting(self) -> int:
        assert self.peer is not None
        expected = self.peer.written - self.consumed
        n = int(self.port.in_waiting)
        if n < expected:
            deadline = time.monotonic() + PTY_SETTLE_S
            while n < expected:
                if time.monotonic() > deadline:
                    raise LinkError(f"{self.what}: {expected - n} of {expected} bytes "
                                    f"written to the pty did not arrive within "
                                    f"{PTY_SETTLE_S:g} s")
                time.sleep(20e-6)
                n = int(self.port.in_waiting)
        return n

    def read(self, n: int) -> bytes:
        data = bytes(self.port.read(n))
        self.consumed += len(data)
        return data

    def close(self) -> None:
        self.port.close()
