"""The serial framing: each core frame COBS-encoded and ended by one 0x00 byte.

COBS (Cheshire & Baker, Consistent Overhead Byte Stuffing) removes every 0x00
from the frame at a cost of at most 1 byte per 254, so 0x00 only ever marks a
frame's end: a receiver that starts mid-stream, or loses bytes, drops at most
the frame it is in and is back in step at the next 0x00. The core frame inside
keeps its own CRC-16 (:mod:`bus.frame`). Empty frames (0x00 0x00) are idle
fill and ignored. A run of more than :data:`MAX_ENCODED` bytes without a 0x00
is discarded up to the next 0x00 and counted once as a length error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from typing import TypeVar

import numpy as np
from cobs import cobs
from numpy.typing import NDArray

from bus import params
from bus.endpoint import Decoder, DecodeResult, Framing, ImageResult
from bus.errors import BusProtocolError, DelimitError, LengthError
from bus.frame import FRAME_BYTES, MAX_FRAME_BYTES, decode, decode_image, encode, encode_image
from bus.load import LoadReport, max_rate
from bus.messages import Message, MsgType

DELIMITER = b"\x00"
_R = TypeVar("_R")


def encoded_len(n: int) -> int:
    """Upper bound of the COBS encoding of ``n`` bytes (without the delimiter)."""
    return n + n // 254 + 1


#: Longest encoded frame a receiver accepts.
MAX_ENCODED = encoded_len(MAX_FRAME_BYTES)


class CobsDecoder(Decoder):
    """Splits a byte stream at 0x00 and decodes each COBS frame."""

    __slots__ = ("accept", "_buf", "_discarding")

    def __init__(self, accept: Collection[int]) -> None:
        self.accept = frozenset(accept)
        self._buf = bytearray()
        self._discarding = False

    def feed(self, unit: bytes) -> list[DecodeResult]:
        return self._feed(unit, decode)

    def feed_images(self, unit: bytes) -> list[ImageResult]:
        return self._feed(unit, decode_image)

    def _feed(self, unit: bytes, core: Callable[[bytes, Collection[int]], _R],
              ) -> list[_R | BusProtocolError]:
        if type(unit) is not bytes and not isinstance(unit, bytearray):
            unit = bytes(unit)  # a memoryview (or any buffer) has no find()
        out: list[_R | BusProtocolError] = []
        buf = self._buf
        start = 0
        while True:
            end = unit.find(0, start)
            if end < 0:
                break
            piece = unit[start:end]
            start = end + 1
            if unit[start:start + 1] == DELIMITER:  # a run of delimiters (idle fill, a
                start = len(unit) - len(unit[start:].lstrip(DELIMITER))  # flood): at once
            if self._discarding:
                self._discarding = False
                buf.clear()
                continue
            if buf:
                buf += piece
                piece = bytes(buf)
                buf.clear()
            if piece:
                out.append(self._one(piece, core))
        rest = unit[start:]
        if rest and not self._discarding:
            buf += rest
            if len(buf) > MAX_ENCODED:
                buf.clear()
                self._discarding = True
                out.append(LengthError(f"no frame delimiter within {MAX_ENCODED} bytes"))
        return out

    def _one(self, encoded: bytes, core: Callable[[bytes, Collection[int]], _R],
             ) -> _R | BusProtocolError:
        if len(encoded) > MAX_ENCODED:
            return LengthError(f"oversized COBS frame: {len(encoded)} bytes")
        try:
            raw = cobs.decode(encoded)
        except cobs.DecodeError as exc:
            return DelimitError(f"bad COBS frame: {exc}")
        try:
            return core(raw, self.accept)
        except BusProtocolError as exc:
            return exc


class CobsFraming(Framing):
    """Core frames, COBS-encoded, 0x00-terminated."""

    name = "serial"

    def encode(self, msg: Message, seq: int) -> list[bytes]:
        return [cobs.encode(encode(msg, seq)) + DELIMITER]

    def encode_image(self, mtype: MsgType, seq: int,
                     image: Sequence[int] | NDArray[np.uint16]) -> list[bytes]:
        return [cobs.encode(encode_image(mtype, seq, image)) + DELIMITER]

    def decoder(self, accept: Collection[int]) -> CobsDecoder:
        return CobsDecoder(accept)


def wire_bytes(mtype: MsgType) -> int:
    """Bytes one frame of ``mtype`` occupies on the wire (COBS + delimiter)."""
    return encoded_len(FRAME_BYTES[mtype]) + 1


def load_report(baud: int, rate_hz: int,
                bits_per_byte: float = params.SERIAL_BITS_PER_BYTE) -> LoadReport:
    """Serial load at ``rate_hz``: the busier direction (robot -> host, telemetry)
    against ``baud`` with ``bits_per_byte`` on the wire (10 for 8N1: start, 8 data,
    stop; a parity bit or a second stop bit add theirs)."""
    out_b = wire_bytes(MsgType.SETPOINTS)
    in_b = wire_bytes(MsgType.TELEMETRY)
    bits = bits_per_byte * max(out_b, in_b)
    cost = bits / baud
    return LoadReport(
        f"serial {baud} baud", rate_hz, cost * rate_hz, max_rate(cost),
        f"{math.ceil(bits * rate_hz)} baud",
        f"{in_b} B of telemetry up and {out_b} B of setpoints down per period, "
        f"{bits_per_byte:g} bits a byte")
