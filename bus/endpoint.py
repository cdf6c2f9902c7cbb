"""One side's protocol machinery, shared by host links and robot gateways.

A :class:`Framing` turns messages into the units a medium carries (a USB
transfer, a COBS-delimited byte string, CAN frames) and back; an
:class:`Endpoint` numbers what it sends, feeds what it receives through the
framing's decoder, applies the sequence rules and counts everything in a
:class:`bus.stats.LinkStats`. A bad frame is counted and dropped here: nothing
a peer sends can raise out of :meth:`Endpoint.feed`.

Sequence rules (docs/protocol.md, "Sequence numbers"), with ``d = (seq - newest)
mod M`` for a framing whose sequence field holds ``M`` values:

* ``d == 0``: duplicate, dropped;
* ``1 <= d <= M/2``: accepted; ``d - 1`` frames were lost (``sequence_gaps``);
* ``M - d <= REORDER_WINDOW``: a late (reordered or delayed) frame, dropped,
  however many come in a row: an older setpoint is never applied;
* otherwise (further back than the window): the peer restarted its numbering,
  or more than half the sequence space was lost: accepted, ``resyncs`` counted.

An IDENT_REQUEST or IDENTITY frame (a session starts with one) is always
accepted and restarts the tracking from its number: it is how a sender that
restarted with numbers just behind its old ones re-syncs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Collection, Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from bus import params
from bus.errors import BusProtocolError
from bus.messages import (
    BS_FRESH,
    BS_PRESENT,
    REPLY_BIT,
    REPLY_TYPES,
    REQUEST_TYPES,
    SPECS,
    Frame,
    ImageFrame,
    Message,
    MsgType,
    Telemetry,
    spec_of,
)
from bus.stats import LinkStats

#: Message types that start a session: always accepted, sequence tracking restarts.
_SYNC_TYPES = frozenset((MsgType.IDENT_REQUEST, MsgType.IDENTITY))
#: Image index of each block head of a TELEMETRY reply (its high byte: the block status).
_TELEMETRY_HEADS = tuple(s for s, _, _ in SPECS[MsgType.TELEMETRY].image_slices)

#: What a decoder hands back per frame it found: the frame, or why it was dropped.
DecodeResult = tuple[int, Message] | BusProtocolError
#: The same as a word image: ``(seq, message type, uint16 image)``, or why it was dropped.
ImageResult = tuple[int, int, NDArray[np.uint16]] | BusProtocolError


class Decoder(ABC):
    """Stateful receive side of a framing (it may buffer partial frames)."""

    @abstractmethod
    def feed(self, unit: Any) -> list[DecodeResult]:
        """Take one received unit; return every frame (or error) it completed."""

    def feed_images(self, unit: Any) -> list[ImageResult]:
        """:meth:`feed`, each frame as its word image (no message objects built).

        This default converts :meth:`feed`'s messages; a framing overrides it to
        skip them."""
        out: list[ImageResult] = []
        for result in self.feed(unit):
            if isinstance(result, BusProtocolError):
                out.append(result)
            else:
                spec = spec_of(result[1])
                out.append((result[0], int(spec.mtype),
                            np.array(spec.image(result[1]), np.uint16)))
        return out


class Framing(ABC):
    """How messages travel on one medium."""

    #: Short name used in docs and statistics.
    name: ClassVar[str]
    #: Number of distinct sequence values the framing carries.
    seq_modulus: int = 1 << 16

    @abstractmethod
    def encode(self, msg: Message, seq: int) -> list[Any]:
        """The units that carry ``msg``."""

    @abstractmethod
    def encode_image(self, mtype: MsgType, seq: int,
                     image: Sequence[int] | NDArray[np.uint16]) -> list[Any]:
        """The units that carry a message given as its word image (a sequence of
        ints, or a uint16 array)."""

    @abstractmethod
    def decoder(self, accept: Collection[int]) -> Decoder:
        """A new decoder accepting the message types in ``accept``."""

    def unit_bytes(self, unit: Any) -> int:
        """Bytes a unit puts on the medium (for the byte counters)."""
        return len(unit)


class SeqTracker:
    """Applies the sequence rules to one peer's stream."""

    __slots__ = ("modulus", "window", "newest")

    def __init__(self, modulus: int, window: int = params.REORDER_WINDOW) -> None:
        self.modulus = modulus
        self.window = min(window, modulus // 4)
        self.newest: int | None = None

    def check(self, seq: int, stats: LinkStats, sync: bool = False) -> bool:
        """Whether to accept ``seq``; counts gaps, duplicates, late frames, resyncs.
        ``sync``: the frame starts a session (accepted, tracking restarts)."""
        if self.newest is None or sync:
            if self.newest is not None and seq != (self.newest + 1) % self.modulus:
                stats.resyncs += 1
            self.newest = seq
            return True
        m = self.modulus
        d = (seq - self.newest) % m
        if d == 0:
            stats.duplicates += 1
            return False
        if d <= m // 2:
            stats.sequence_gaps += d - 1
        elif m - d <= self.window:
            stats.late_frames += 1
            return False
        else:
            stats.resyncs += 1
        self.newest = seq
        return True

    def reset(self) -> None:
        self.newest = None


class Endpoint:
    """Numbering, decoding, sequence checks and counters of one side.

    ``role`` is ``"host"`` (sends requests, receives replies) or ``"robot"``.
    """

    def __init__(self, framing: Framing, role: str) -> None:
        if role not in ("host", "robot"):
            raise ValueError(f"role must be 'host' or 'robot', got {role!r}")
        self.framing = framing
        self.role = role
        self.stats = LinkStats()
        self.accept = REPLY_TYPES if role == "host" else REQUEST_TYPES
        self._decoder = framing.decoder(self.accept)
        self._next_seq = params.FIRST_SEQ
        self._rx = SeqTracker(framing.seq_modulus)
        #: Sequence of the newest request sent (host side).
        self.last_request_seq: int | None = None

    # --- send -------------------------------------------------------------------------
    def take_seq(self) -> int:
        seq = self._next_seq
        self._next_seq = (seq + 1) & 0xFFFF
        return seq

    def encode(self, msg: Message) -> tuple[int, list[Any]]:
        """Number ``msg`` and return ``(seq, units)``; counts it as sent."""
        spec = spec_of(msg)
        seq = self.take_seq()
        units = self.framing.encode(msg, seq)
        self._count_sent(spec.mtype, seq, units)
        return seq, units

    def encode_image(self, mtype: MsgType, image: Sequence[int] | NDArray[np.uint16],
                     ) -> tuple[int, list[Any]]:
        """Number a message given as its word image; returns ``(seq, units)``."""
        seq = self.take_seq()
        units = self.framing.encode_image(mtype, seq, image)
        self._count_sent(mtype, seq, units)
        return seq, units

    def _count_sent(self, mtype: MsgType, seq: int, units: list[Any]) -> None:
        st = self.stats
        st.frames_sent += 1
        st.wire_frames_sent += len(units)
        st.bytes_sent += sum(map(self.framing.unit_bytes, units))
        if not mtype & 0x80:
            self.last_request_seq = seq

    # --- receive ----------------------------------------------------------------------
    def feed(self, unit: Any, t_ns: int) -> list[Frame]:
        """Decode one received unit; return the frames accepted, in order."""
        self._count_unit(unit)
        out: list[Frame] = []
        for result in self._decoder.feed(unit):
            if isinstance(result, BusProtocolError):
                self._count_error(result)
                continue
            seq, msg = result
            if self._admit(seq, spec_of(msg).mtype, getattr(msg, "ack", None),
                           msg.status if isinstance(msg, Telemetry) else ()):
                out.append(Frame(seq, msg, t_ns))
        return out

    def feed_images(self, unit: Any, t_ns: int) -> list[ImageFrame]:
        """:meth:`feed` with each accepted frame as its word image (the same checks
        and counters; no message objects built)."""
        self._count_unit(unit)
        out: list[ImageFrame] = []
        for result in self._decoder.feed_images(unit):
            if isinstance(result, BusProtocolError):
                self._count_error(result)
                continue
            seq, mtype, image = result
            ack: int | None = None
            status: Sequence[int] = ()
            if mtype & REPLY_BIT:
                word = image.item
                ack = word(0)
                if mtype == MsgType.TELEMETRY and self.role == "host":
                    status = [word(i) >> 8 for i in _TELEMETRY_HEADS]
            if self._admit(seq, mtype, ack, status):
                out.append(ImageFrame(seq, mtype, image, t_ns))
        return out

    def _count_unit(self, unit: Any) -> None:
        st = self.stats
        st.wire_frames_received += 1
        st.bytes_received += self.framing.unit_bytes(unit)

    def _count_error(self, error: BusProtocolError) -> None:
        st = self.stats
        setattr(st, error.stat, getattr(st, error.stat) + 1)

    def _admit(self, seq: int, mtype: int, ack: int | None, status: Sequence[int]) -> bool:
        """The sequence rules and the reply checks of one decoded frame: whether it
        is accepted. ``status``: the block statuses of a TELEMETRY reply."""
        st = self.stats
        if not self._rx.check(seq, st, mtype in _SYNC_TYPES):
            return False
        st.frames_received += 1
        if self.role == "host":
            self._check_reply(ack, status)
        return True

    def _check_reply(self, ack: int | None, status: Sequence[int]) -> None:
        st = self.stats
        last = self.last_request_seq
        if last is not None and ack is not None and (ack - last) % self.framing.seq_modulus:
            st.stale_replies += 1
        for s in status:
            if s & BS_PRESENT and not s & BS_FRESH:
                st.stale_blocks += 1

    def reset_sequence(self) -> None:
        """Forget the peer's numbering (e.g. after the peer was replaced)."""
        self._rx.reset()

    def reset_decoder(self) -> None:
        """Forget any partial frame received so far (a new session's stream)."""
        self._decoder = self.framing.decoder(self.accept)
