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

import numba as nb
import numpy as np
from numpy.typing import NDArray

from bus import params
from bus.crc import CRC16_TABLE, crc16, crc16_kernel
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

    __slots__ = ("spec", "raw", "typed", "size", "slices", "status_idx", "n", "get_status",
                 "get_blocks", "image_words")

    def __init__(self, spec: MessageSpec) -> None:
        self.spec = spec
        raw = HEADER.format
        typed = HEADER.format
        # raw: a block head is one word, unit | status << 8 (the image's form)
        slices: list[tuple[int, int]] = []
        status_idx: list[int] = []
        pos = 6  # values before the first block: the six header fields
        for regs, signed in zip(spec.regs, spec.signed, strict=True):
            raw += "H" + "H" * len(regs)
            typed += "BB" + "".join("h" if s else "H" for s in signed)
            status_idx.append(pos + 1)
            slices.append((pos + 2, pos + 2 + len(regs)))
            pos += 2 + len(regs)
        self.raw = struct.Struct(raw)
        self.typed = struct.Struct(typed)
        self.size = self.raw.size + CRC_BYTES
        self.slices = tuple(slices)
        self.status_idx = tuple(status_idx)
        self.n = len(spec.units)
        # C-level gathering of the unpacked fields (tuple-valued even for one item)
        self.get_status = _getter(self.status_idx)
        self.get_blocks = _getter(tuple(slice(a, b) for a, b in self.slices))
        self.image_words = spec.image_len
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
        out = _encode_kernel(int(mtype), seq & 0xFFFF, lay.n, image)
        if len(out):
            return out.tobytes()
        body = HEADER.pack(params.PROTOCOL_VERSION, int(mtype), seq & 0xFFFF, int(image[0]),
                           lay.n, int(image[1]))  # raises: the flags do not fit their byte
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


# --- the compiled codec ------------------------------------------------------------------
# The receive checks (module doc, in their order) and the image of a frame in one compiled
# call (_frame_kernel), and the frame of a uint16 image (_encode_kernel); the tables per
# type byte below are the layouts' (_type_tables).

# _frame_kernel's result: OK, or which check failed.
_OK, _E_SHORT, _E_LONG, _E_CRC, _E_VERSION, _E_TYPE, _E_DIRECTION, _E_LENGTH, _E_BLOCKS, \
    _E_UNIT = range(10)


def _type_tables() -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_],
                            NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Per type byte (0..255): the frame's size (0: no such type), its block count,
    whether it is a reply, its image's words; per block the head's byte offset in the
    frame and the unit it must name."""
    size = np.zeros(256, np.int64)
    blocks = np.zeros(256, np.int64)
    reply = np.zeros(256, np.bool_)
    words = np.zeros(256, np.int64)
    width = max(lay.n for lay in LAYOUTS.values())
    head_at = np.zeros((256, width), np.int64)
    unit = np.zeros((256, width), np.int64)
    for t, lay in LAYOUTS.items():
        size[t], blocks[t], reply[t], words[t] = lay.size, lay.n, lay.spec.reply, lay.image_words
        for i, (h, _, _) in enumerate(lay.spec.image_slices):
            head_at[t, i] = HEADER_BYTES + 2 * (h - 2)
            unit[t, i] = lay.spec.units[i]
    return size, blocks, reply, words, head_at, unit


_T_SIZE, _T_BLOCKS, _T_REPLY, _T_WORDS, _T_HEAD_AT, _T_UNIT = _type_tables()
_MAJOR = params.PROTOCOL_MAJOR
_VERSION = params.PROTOCOL_VERSION


@nb.njit(cache=True)
def _frame_kernel(buf: bytes, accept: NDArray[np.bool_]) -> tuple[int, np.int64,
                                                                  NDArray[np.uint16]]:
    """The receive checks of frame ``buf`` in their order: ``(_OK, seq, image)`` (the
    word image :func:`decode_image` returns) or ``(_E_*, detail, empty)``, the detail
    the failing block's index for ``_E_UNIT``. ``accept[t]``: type ``t`` is received
    here; the tables are :func:`_type_tables`' and crcmod's, compiled in as constants
    (two arguments: a compiled call costs per argument, and this runs twice a period;
    a change of the layouts recompiles it, :mod:`lucy_hil.kernel_cache`)."""
    size, blocks, reply, words = _T_SIZE, _T_BLOCKS, _T_REPLY, _T_WORDS
    head_at, unit, table, major = _T_HEAD_AT, _T_UNIT, CRC16_TABLE, _MAJOR
    n = len(buf)
    if n < HEADER_BYTES + CRC_BYTES:
        return _E_SHORT, np.int64(0), np.zeros(0, np.uint16)
    if n > MAX_FRAME_BYTES:
        return _E_LONG, np.int64(0), np.zeros(0, np.uint16)
    if crc16_kernel(buf, n, table) != 0:
        return _E_CRC, np.int64(0), np.zeros(0, np.uint16)
    if buf[0] >> 4 != major:
        return _E_VERSION, np.int64(0), np.zeros(0, np.uint16)
    t = buf[1]
    if size[t] == 0:
        return _E_TYPE, np.int64(0), np.zeros(0, np.uint16)
    if not accept[t]:
        return _E_DIRECTION, np.int64(0), np.zeros(0, np.uint16)
    if n != size[t]:
        return _E_LENGTH, np.int64(0), np.zeros(0, np.uint16)
    if buf[6] != blocks[t]:
        return _E_BLOCKS, np.int64(0), np.zeros(0, np.uint16)
    for i in range(blocks[t]):
        if buf[head_at[t, i]] != unit[t, i]:
            return _E_UNIT, np.int64(i), np.zeros(0, np.uint16)
    # the frame's words from ``ack`` on are the image, but for the word holding
    # n_blocks (low byte) and flags (high byte): the image holds flags alone there
    w = words[t]
    image = np.empty(w, np.uint16)
    for i in range(w):
        image[i] = np.int64(buf[4 + 2 * i]) | np.int64(buf[5 + 2 * i]) << 8
    if reply[t]:
        image[1] = buf[7]
    else:  # a request's ack, flags and block statuses are 0 whatever the frame held
        image[0] = 0
        image[1] = 0
        for i in range(blocks[t]):
            image[(head_at[t, i] - HEADER_BYTES) // 2 + 2] &= 0xFF
    return _OK, np.int64(buf[2]) | np.int64(buf[3]) << 8, image


@nb.njit(cache=True)
def _encode_kernel(mtype: int, seq: int, n_blocks: int,
                   image: NDArray[np.uint16]) -> NDArray[np.uint8]:
    """The frame of a uint16 word image (:func:`encode_image`'s array form): the header,
    the words after ``ack, flags`` little-endian, the CRC big-endian; empty when the
    flags do not fit their byte (the caller raises). The protocol version and the CRC
    table are compiled in (as :func:`_frame_kernel`'s tables)."""
    version, table = _VERSION, CRC16_TABLE
    if image[1] > 0xFF:
        return np.zeros(0, np.uint8)
    w = image.shape[0]
    n = HEADER_BYTES + 2 * (w - 2)
    out = np.empty(n + CRC_BYTES, np.uint8)
    out[0] = version
    out[1] = mtype
    out[2] = seq & 0xFF
    out[3] = (seq >> 8) & 0xFF
    out[4] = image[0] & 0xFF
    out[5] = image[0] >> 8
    out[6] = n_blocks
    out[7] = image[1]
    for i in range(2, w):
        out[HEADER_BYTES + 2 * (i - 2)] = image[i] & 0xFF
        out[HEADER_BYTES + 2 * (i - 2) + 1] = image[i] >> 8
    crc = crc16_kernel(out, n, table)
    out[n] = crc >> 8
    out[n + 1] = crc & 0xFF
    return out


_MASKS: dict[frozenset[int], NDArray[np.bool_]] = {}


def _accept_mask(accept: Collection[int]) -> NDArray[np.bool_]:
    """``accept`` as a mask over the type byte (kept per frozen set)."""
    key = accept if isinstance(accept, frozenset) else frozenset(accept)
    mask = _MASKS.get(key)
    if mask is None:
        mask = np.zeros(256, np.bool_)
        mask[[t for t in key if 0 <= t < 256]] = True
        _MASKS[key] = mask
    return mask


def _checked(data: bytes, accept: Collection[int]) -> tuple[int, NDArray[np.uint16]]:
    """The receive checks of a frame (module doc), in their order, one compiled call:
    ``(seq, image)`` (:func:`decode_image`'s), or the BusProtocolError naming the first
    check that failed."""
    code, raw, image = _frame_kernel(bytes(data), _accept_mask(accept))
    detail = int(raw)  # the sequence number, or the block a unit error names
    if code == _OK:
        return detail, image
    raise _protocol_error(code, detail, data)


def _protocol_error(code: int, detail: int, data: bytes) -> BusProtocolError:
    """The error naming the check ``_frame_kernel`` found failing (``code``, ``detail``)
    in frame ``data``."""
    n = len(data)
    if code == _E_SHORT:
        return LengthError(f"truncated frame: {n} bytes, at least {MIN_FRAME_BYTES}")
    if code == _E_LONG:
        return LengthError(f"oversized frame: {n} bytes, at most {MAX_FRAME_BYTES}")
    if code == _E_CRC:
        return CrcError(f"CRC-16 mismatch in a {n}-byte frame")
    version, mtype = data[0], data[1]
    if code == _E_VERSION:
        return VersionError(f"protocol version {version >> 4}.{version & 15}, this side "
                            f"speaks {params.PROTOCOL_MAJOR}.x")
    if code == _E_TYPE:
        return MessageTypeError(f"unknown message type 0x{mtype:02X}")
    name = MsgType(mtype).name
    if code == _E_DIRECTION:
        return MessageTypeError(f"{name} is not received on this side")
    lay = LAYOUTS[mtype]
    if code == _E_LENGTH:
        return LengthError(f"{name} frame is {lay.size} bytes, got {n}")
    if code == _E_BLOCKS:
        return LengthError(f"{name} carries {lay.n} blocks, header says {data[6]}")
    return UnitError(f"{name} block {detail} names unit "
                     f"{data[int(_T_HEAD_AT[mtype, detail])]}, expected unit "
                     f"{lay.spec.units[detail]}")


def decode(data: bytes, accept: Collection[int] = _KNOWN_TYPES) -> tuple[int, Message]:
    """Check a frame and return ``(seq, message)``.

    Raises a :class:`bus.errors.BusProtocolError` subclass naming what is wrong;
    ``accept`` is the set of types this side receives (others: type error).
    """
    _checked(data, accept)
    lay = LAYOUTS[data[1]]
    v = lay.typed.unpack_from(data)
    return v[2], lay.spec.build(v[3], v[5], lay.get_status(v), lay.get_blocks(v))


def decode_image(data: bytes, accept: Collection[int] = _KNOWN_TYPES,
                 ) -> tuple[int, int, NDArray[np.uint16]]:
    """Check a frame as :func:`decode` does; return ``(seq, type, image)`` with the
    message's word image (:class:`bus.messages.MessageSpec`) as a new uint16 array,
    every word as it travels (signed registers in two's complement). As for the
    message, a request's ack, flags and block statuses are 0 whatever the frame held.
    One compiled call (:func:`_frame_kernel`)."""
    seq, image = _checked(data, accept)
    return seq, data[1], image


class CoreDecoder(Decoder):
    """Decodes one core frame per unit (an FX2 transfer)."""

    __slots__ = ("accept", "_mask")

    def __init__(self, accept: Collection[int]) -> None:
        self.accept = frozenset(accept)
        self._mask = _accept_mask(self.accept)

    def feed(self, unit: bytes) -> list[DecodeResult]:
        try:
            return [decode(unit, self.accept)]
        except BusProtocolError as exc:
            return [exc]

    def feed_images(self, unit: bytes) -> list[ImageResult]:
        # decode_image's checks, one kernel call with the mask kept (twice a period)
        data = bytes(unit)
        code, raw, image = _frame_kernel(data, self._mask)
        if code == _OK:
            return [(int(raw), data[1], image)]
        return [_protocol_error(code, int(raw), data)]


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
