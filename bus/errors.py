"""What a decoder reports about a bad frame: one class per counter.

Every decoder raises (or hands back) a subclass of
:class:`lucy_hil.errors.ProtocolError`; its :attr:`stat` names the counter of
:class:`bus.stats.LinkStats` that a link or gateway increments when it drops the
frame. Any other exception out of a decoder is a bug (the fuzz script counts
them as "unexpected").
"""

from __future__ import annotations

import warnings
from typing import ClassVar

from lucy_hil.errors import FramingError, ProtocolError


class BusProtocolError(ProtocolError):
    """A frame broke a rule of docs/protocol.md; :attr:`stat` is its counter."""

    stat: ClassVar[str] = "protocol_errors"


class CrcError(FramingError, BusProtocolError):
    """The frame's CRC does not match its bytes."""

    stat = "crc_errors"


class LengthError(FramingError, BusProtocolError):
    """The frame is truncated, oversized, or its length disagrees with its type."""

    stat = "length_errors"


class DelimitError(FramingError, BusProtocolError):
    """Bytes that do not form a frame (bad COBS, an unterminated USB transfer)."""

    stat = "framing_errors"


class VersionError(BusProtocolError):
    """The frame's protocol major version is not ours."""

    stat = "version_errors"


class MessageTypeError(BusProtocolError):
    """An unknown message type, or one this side never receives."""

    stat = "type_errors"


class UnitError(BusProtocolError):
    """A unit block names a unit that does not exist or is out of place."""

    stat = "unit_errors"


class IncompleteError(BusProtocolError):
    """A multi-frame (CAN) message was superseded before all its frames arrived."""

    stat = "incomplete"


class BusLoadWarning(UserWarning):
    """A link's schedule loads its medium above the warning threshold (70 %)."""


def warn_load(message: str) -> None:
    """Issue a :class:`BusLoadWarning` pointing at the caller of ``open_link``."""
    warnings.warn(message, BusLoadWarning, stacklevel=4)
