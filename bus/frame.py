"""The core frame: the bytes of one message on FX2 USB and (COBS-wrapped) serial.

Layout, little-endian (docs/protocol.md, "Core frame")::

    off  size  field
    0    1     version   major << 4 | minor (0x10)
    1    1     type      MsgType
    2    2     seq       sender's sequence number, uint16
    4    2     ack       reply: seq of the request answered; request: 0
    6    1     n_blocks  number of unit blocks
    7    1     flags     reply: GW_* bits; request: 0
    8    ...   blocks    per unit: unit (1), status (1), its words (2 each)
    end  2     crc       CRC-16/CCITT-FALSE of all bytes before it, big-endian

Little-endian because the FX2's 16-bit FIFO (WORDWIDE) puts a buffer's first
byte on FD[7:0]: each word lands on the parallel bus as the unit reads it, and
the host PC is little-endian too. Every block and every word starts at an even
offset. The CRC goes MSB first so that the CRC over a whole good frame is 0.

Checks on receive, in this order (each has its own counter): at least 10 and at
most 512 bytes; CRC; version major; type known and one this side receives; the
exact length of that type; ``n_blocks``; each block's unit in place.
Bytes 0-1 (version, type) and the CRC trailer keep their place in every future
major version, so a version error is always reported as one.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Collection, Sequence
from operator import itemgetter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bus import params
from bus.crc import crc16
from bus.endpoint import Decoder, DecodeResult, Framing, ImageResult
from bus.errors import (
    BusProtocolError,
    CrcError,
    LengthError,
    MessageTypeError,
    UnitError,
    VersionError,
)
from bus.messages import SPECS, Message, MessageSpec, MsgType, spec_of

HEADER = struct.Struct("<BBHHBB")
HEADER_BYTES = HEADER.size
CRC_BYTES = 2
MIN_FRAME_BYTES = HEADER_BYTES + CRC_BYTES
#: No frame is longer than one high-speed bulk packet.
MAX_FRAME_BYTES = params.HS_BULK_PACKET
_KNOWN_TYPES = frozenset(int(t) for t in MsgType)


def _getter(keys: tuple[object, ...]) -> Callable[[Sequence[int]], tuple[Any, ...]]:
    if not keys:
        return lambda v: ()
    if len(keys) == 1:
        get = itemgetter(keys[0])
        return lambda v: (get(v),)
    return itemgetter(*keys)


class _Layout:
    """Precompiled structs of one message type."""

    __slots__ = ("spec", "raw", "typed", "size", "slices", "status_idx", "uid_idx", "n",
                 "get_uids", "get_status", "get_blocks", "get_uid_bytes", "image_words",
                 "heads")

    def __init__(self, spec: MessageSpec) -> None:
        self.spec = spec
        raw = HEADER.format
        typed = HEADER.format
        # raw: a block head is one word, unit | status << 8 (the image's form)
        slices: list[tuple[int, int]] = []
        status_idx: list[int] = []
        uid_idx: list[int] = []
        pos = 6  # values before the first block: the six header fields
        for regs, signed in zip(spec.regs, spec.signed, strict=True):
            raw += "H" + "H" * len(regs)
            typed += "BB" + "".join("h" if s else "H" for s in signed)
            uid_idx.append(pos)
            status_idx.append(pos + 1)
            slices.append((pos + 2, pos + 2 + len(regs)))
            pos += 2 + len(regs)
        self.raw = struct.Struct(raw)
        self.typed = struct.Struct(typed)
        self.size = self.raw.size + CRC_BYTES
        self.slices = tuple(slices)
        self.status_idx = tuple(status_idx)
        self.uid_idx = tuple(uid_idx)
        self.n = len(spec.units)
        # C-level gathering of the unpacked fields (tuple-valued even for one item)
        self.get_uids = _getter(self.uid_idx)
        self.get_status = _getter(self.status_idx)
        self.get_blocks = _getter(tuple(slice(a, b) for a, b in self.slices))
        # the unit byte of each block head, read straight from the frame's bytes
        self.get_uid_bytes = _getter(tuple(HEADER_BYTES + 2 * (s - 2)
                                           for s, _, _ in spec.image_slices))
        self.image_words = spec.image_len
        self.heads = np.array([s for s, _, _ in spec.image_slices], np.intp)  # image indices
        if self.size > MAX_FRAME_BYTES:
            raise AssertionError(f"{spec.mtype.name} frame of {self.size} B exceeds one packet")


LAYOUTS: dict[int, _Layout] = {int(t): _Layout(s) for t, s in SPECS.items()}
#: Size in bytes of each message type's frame.
FRAME_BYTES: dict[MsgType, int] = {t: LAYOUTS[int(t)].size for t in MsgType}
LARGEST_FRAME_BYTES = max(FRAME_BYTES.values())


def encode_image(mtype: MsgType, seq: int, image: Sequence[int] | NDArray[np.uint16]) -> bytes:
    """The frame of a message given as its word image (see :class:`MessageSpec`).

    ``image`` may be a ``numpy`` uint16 array: its words after ``ack, flags`` are
    then copied as they are (little-endian, the layout's ``raw`` format after the
    header), without a Python int per word.
    """
    lay = LAYOUTS[int(mtype)]
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint16 or image.shape != (lay.image_words,):
            raise ValueError(f"{MsgType(mtype).name}: a word image is {lay.image_words} uint16 "
                             f"words, got {image.dtype} {image.shape}")
        body = HEADER.pack(params.PROTOCOL_VERSION, int(mtype), seq & 0xFFFF, int(image[0]),
                           lay.n, int(image[1])) + image[2:].astype("<u2", copy=False).tobytes()
    else:
        body = lay.raw.pack(params.PROTOCOL_VERSION, int(mtype), seq & 0xFFFF, image[0], lay.n,
                            image[1], *image[2:])
    return body + crc16(body).to_bytes(2, "big")


def encode(msg: Message, seq: int) -> bytes:
    """The frame of ``msg`` with sequence number ``seq``.

    Raises ``ValueError`` when a value does not fit its register (int16 for a
    signed one, uint16 otherwise) or a block has the wrong number of words.
    """
    spec = spec_of(msg)
    lay = LAYOUTS[int(spec.mtype)]
    if spec.reply:
        ack, flags, status = msg.ack, msg.flags, msg.status  # type: ignore[union-attr]
    else:
        ack, flags, status = 0, 0, (0,) * lay.n
    values: list[int] = [params.PROTOCOL_VERSION, int(spec.mtype), seq & 0xFFFF, ack, lay.n,
                         flags]
    for unit, st, block in zip(spec.units, status, spec._blocks(msg), strict=True):
        values.append(unit)
        values.append(st)
        values += block
    try:
        body = lay.typed.pack(*values)
    except struct.error as exc:
        raise ValueError(f"{spec.mtype.name}: a value does not fit its field ({exc})") from None
    return body + crc16(body).to_bytes(2, "big")


def _check(data: bytes, accept: Collection[int]) -> _Layout:
    """The checks of a received frame up to its block count (see the module doc), in
    their order; returns the frame type's layout."""
    n = len(data)
    if n < MIN_FRAME_BYTES:
        raise LengthError(f"truncated frame: {n} bytes, at least {MIN_FRAME_BYTES}")
    if n > MAX_FRAME_BYTES:
        raise LengthError(f"oversized frame: {n} bytes, at most {MAX_FRAME_BYTES}")
    if crc16(data):
        raise CrcError(f"CRC-16 mismatch in a {n}-byte frame")
    version = data[0]
    if version >> 4 != params.PROTOCOL_MAJOR:
        raise VersionError(f"protocol version {version >> 4}.{version & 15}, this side "
                           f"speaks {params.PROTOCOL_MAJOR}.x")
    mtype = data[1]
    if mtype not in _KNOWN_TYPES:
        raise MessageTypeError(f"unknown message type 0x{mtype:02X}")
    if mtype not in accept:
        raise MessageTypeError(f"{MsgType(mtype).name} is not received on this side")
    lay = LAYOUTS[mtype]
    if n != lay.size:
        raise LengthError(f"{MsgType(mtype).name} frame is {lay.size} bytes, got {n}")
    if data[6] != lay.n:
        raise LengthError(f"{MsgType(mtype).name} carries {lay.n} blocks, header says {data[6]}")
    return lay


def _check_units(lay: _Layout, uids: Sequence[int]) -> None:
    units = lay.spec.units
    if uids != units:
        i = next(i for i, (a, b) in enumerate(zip(uids, units, strict=True)) if a != b)
        raise UnitError(f"{lay.spec.mtype.name} block {i} names unit {uids[i]}, "
                        f"expected unit {units[i]}")


def decode(data: bytes, accept: Collection[int] = _KNOWN_TYPES) -> tuple[int, Message]:
    """Check a frame and return ``(seq, message)``.

    Raises a :class:`bus.errors.BusProtocolError` subclass naming what is wrong;
    ``accept`` is the set of types this side receives (others: type error).
    """
    lay = _check(data, accept)
    v = lay.typed.unpack_from(data)
    _check_units(lay, lay.get_uids(v))
    return v[2], lay.spec.build(v[3], v[5], lay.get_status(v), lay.get_blocks(v))


def decode_image(data: bytes, accept: Collection[int] = _KNOWN_TYPES,
                 ) -> tuple[int, int, NDArray[np.uint16]]:
    """Check a frame as :func:`decode` does; return ``(seq, type, image)`` with the
    message's word image (:class:`bus.messages.MessageSpec`) as a new uint16 array,
    every word as it travels (signed registers in two's complement). As for the
    message, a request's ack, flags and block statuses are 0 whatever the frame held."""
    lay = _check(data, accept)
    _check_units(lay, lay.get_uid_bytes(data))
    # the frame's words from ``ack`` on are the image, but for the word holding
    # n_blocks (low byte) and flags (high byte): the image holds flags alone there
    image = np.frombuffer(data, "<u2", lay.image_words, 4).astype(np.uint16)
    if lay.spec.reply:
        image[1] = data[7]
    else:
        image[:2] = 0
        image[lay.heads] &= 0xFF
    return int.from_bytes(data[2:4], "little"), data[1], image


class CoreDecoder(Decoder):
    """Decodes one core frame per unit (an FX2 transfer)."""

    __slots__ = ("accept",)

    def __init__(self, accept: Collection[int]) -> None:
        self.accept = frozenset(accept)

    def feed(self, unit: bytes) -> list[DecodeResult]:
        try:
            return [decode(unit, self.accept)]
        except BusProtocolError as exc:
            return [exc]

    def feed_images(self, unit: bytes) -> list[ImageResult]:
        try:
            return [decode_image(unit, self.accept)]
        except BusProtocolError as exc:
            return [exc]


class CoreFraming(Framing):
    """Core frames as they are, one per unit: the FX2 USB transfer framing."""

    name = "fx2"

    def encode(self, msg: Message, seq: int) -> list[bytes]:
        return [encode(msg, seq)]

    def encode_image(self, mtype: MsgType, seq: int,
                     image: Sequence[int] | NDArray[np.uint16]) -> list[bytes]:
        return [encode_image(mtype, seq, image)]

    def decoder(self, accept: Collection[int]) -> CoreDecoder:
        return CoreDecoder(accept)
