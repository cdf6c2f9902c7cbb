"""The CAN framing: which CAN frame carries which words, for classic CAN and CAN FD.

A message's word image (:class:`bus.messages.MessageSpec`) is spread over CAN
frames by a layout table; every frame starts with an end-to-end header and
carries whole little-endian words:

* **classic** (8-byte frames): ``[CRC-8/AUTOSAR][seq (low 8 bits)]`` then up to
  three words; one unit's block per frame group, IDs ``base + 8 * unit + part``
  (an ID map per unit and message).
* **FD** (up to 64 bytes, bit-rate switch): ``[CRC-16/CCITT-FALSE, big-endian]
  [seq, uint16 LE]`` then the words of one or more whole unit blocks; fewer,
  larger frames, because each CAN FD frame costs ~34 bit times at the nominal
  rate whatever it carries (14 frames of one unit each would take 476 us of a
  500 us period at 1 Mbit/s before any data).

The E2E CRC covers the 11-bit identifier (2 bytes, big-endian) and every data
byte after the CRC field, padding included. Frames of one message share the
sequence number; the receiver delivers a message when all its frames with one
sequence number are in, and counts it ``incomplete`` when a newer one starts
first. Replies carry a gateway word ``flags | version << 8`` (and ``ack``);
requests carry no version on CAN: the ID ranges belong to protocol major 1.
Frames with identifiers outside the active layout are other traffic, counted
as ``foreign_frames``. ``bus/lucy.dbc`` is generated from these tables
(:func:`dbc_string`).
"""

from __future__ import annotations

import struct
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from bus import params, regmap
from bus.crc import crc8, crc16
from bus.endpoint import Decoder, DecodeResult, Framing, ImageResult
from bus.errors import (
    BusProtocolError,
    CrcError,
    DelimitError,
    IncompleteError,
    LengthError,
    MessageTypeError,
    VersionError,
)
from bus.load import LoadReport, max_rate
from bus.messages import SPECS, Message, MsgType, spec_of

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
CLASSIC_HEADER = 2  # crc8, seq8
FD_HEADER = 4  # crc16, seq16
CLASSIC_WORDS = (8 - CLASSIC_HEADER) // 2
GW_UNIT = 7  # the gateway word pair's slot in the classic ID map


class ForeignFrame(BusProtocolError):
    """A frame that is not part of this layout (another node's traffic)."""

    stat = "foreign_frames"


@dataclass(frozen=True)
class CanFrameDef:
    """One CAN frame of a layout: ``words`` are indices into the message image."""

    name: str
    can_id: int
    mtype: MsgType
    index: int
    words: tuple[int, ...]
    signed: tuple[bool, ...]
    fd: bool
    length: int

    @property
    def header(self) -> int:
        return FD_HEADER if self.fd else CLASSIC_HEADER


def _fd_len(n: int) -> int:
    for k in FD_LENGTHS:
        if k >= n:
            return k
    raise ValueError(f"{n} bytes do not fit a CAN FD frame")


def _image_signed(mtype: MsgType) -> list[bool]:
    spec = SPECS[mtype]
    out = [False, False]
    for sg in spec.signed:
        out += [False, *sg]
    return out


def _unit_words(mtype: MsgType, unit_pos: int) -> list[int]:
    """Image indices a unit contributes: its status word (replies) and its words."""
    s, a, b = SPECS[mtype].image_slices[unit_pos]
    return ([s] if SPECS[mtype].reply else []) + list(range(a, b))


_BASES_CLASSIC = {MsgType.SETPOINTS: 0x100, MsgType.CONFIG: 0x140,
                  MsgType.IDENT_REQUEST: 0x1C0, MsgType.TELEMETRY: 0x200,
                  MsgType.IDENTITY: 0x280}
_BASES_FD = {MsgType.SETPOINTS: 0x400, MsgType.CONFIG: 0x410, MsgType.IDENT_REQUEST: 0x420,
             MsgType.TELEMETRY: 0x480, MsgType.IDENTITY: 0x490}
#: FD grouping: which unit positions share a frame (a trailing None: the gateway words).
_FD_GROUPS: dict[MsgType, tuple[tuple[int | None, ...], ...]] = {
    MsgType.SETPOINTS: ((0, 1, 2, 3, 4, 5, 6),),
    MsgType.CONFIG: ((0, 1, 2), (3, 4, 5)),
    MsgType.IDENT_REQUEST: ((),),
    MsgType.TELEMETRY: ((0, 1), (2, 3), (4, 5), (6, None)),
    MsgType.IDENTITY: ((0, 1, 2, 3), (4, 5, 6, None)),
}


def _frame(name: str, can_id: int, mtype: MsgType, index: int, words: Sequence[int],
           fd: bool) -> CanFrameDef:
    sig = _image_signed(mtype)
    header = FD_HEADER if fd else CLASSIC_HEADER
    n = header + 2 * len(words)
    length = _fd_len(n) if fd else n
    if not fd and length > 8:
        raise AssertionError(name)
    return CanFrameDef(name, can_id, mtype, index, tuple(words), tuple(sig[w] for w in words),
                       fd, length)


def _build_classic() -> tuple[CanFrameDef, ...]:
    frames: list[CanFrameDef] = []
    for mtype, base in _BASES_CLASSIC.items():
        spec = SPECS[mtype]
        index = 0
        if not spec.units:
            frames.append(_frame(f"{mtype.name}", base, mtype, 0, (), False))
            continue
        for pos, unit in enumerate(spec.units):
            words = _unit_words(mtype, pos)
            for part in range(0, len(words), CLASSIC_WORDS):
                frames.append(_frame(f"{mtype.name}_U{unit}_{part // CLASSIC_WORDS}",
                                     base + 8 * unit + part // CLASSIC_WORDS, mtype, index,
                                     words[part:part + CLASSIC_WORDS], False))
                index += 1
        if spec.reply:
            frames.append(_frame(f"{mtype.name}_GW", base + 8 * GW_UNIT, mtype, index, (0, 1),
                                 False))
    return tuple(frames)


def _build_fd() -> tuple[CanFrameDef, ...]:
    frames: list[CanFrameDef] = []
    for mtype, base in _BASES_FD.items():
        for index, group in enumerate(_FD_GROUPS[mtype]):
            words: list[int] = []
            for pos in group:
                words += [0, 1] if pos is None else _unit_words(mtype, pos)
            units = [SPECS[mtype].units[p] for p in group if p is not None]
            suffix = ("_U" + "".join(str(u) for u in units)) if units else ""
            if None in group:
                suffix += "_GW"
            frames.append(_frame(f"FD_{mtype.name}{suffix}", base + index, mtype, index, words,
                                 True))
    return tuple(frames)


CLASSIC_LAYOUT = _build_classic()
FD_LAYOUT = _build_fd()


def layout(fd: bool) -> tuple[CanFrameDef, ...]:
    return FD_LAYOUT if fd else CLASSIC_LAYOUT


def _check_ids(frames: Sequence[CanFrameDef]) -> None:
    ids = [f.can_id for f in frames]
    if len(set(ids)) != len(ids) or max(ids) > 0x7FF:
        raise AssertionError("CAN identifiers must be unique 11-bit values")


def _check_layout(frames: Sequence[CanFrameDef]) -> None:
    _check_ids(frames)
    for mtype, spec in SPECS.items():
        carried = sorted(w for f in frames if f.mtype == mtype for w in f.words)
        expect = sorted(w for pos in range(len(spec.units)) for w in _unit_words(mtype, pos))
        if spec.reply:
            expect = sorted([0, 1, *expect])
        if carried != expect:
            raise AssertionError(f"{mtype.name}: layout does not carry every word once")


_check_layout(CLASSIC_LAYOUT)
_check_layout(FD_LAYOUT)
_check_ids(CLASSIC_LAYOUT + FD_LAYOUT)


class _Compiled:
    __slots__ = ("d", "raw", "typed", "pad")

    def __init__(self, d: CanFrameDef) -> None:
        self.d = d
        self.raw = struct.Struct("<" + "H" * len(d.words))
        self.typed = struct.Struct("<" + "".join("h" if s else "H" for s in d.signed))
        self.pad = bytes(d.length - d.header - 2 * len(d.words))


class CanFraming(Framing):
    """Classic (``fd=False``) or FD CAN frames as python-can messages."""

    name = "can"

    def __init__(self, fd: bool) -> None:
        self.fd = fd
        self.seq_modulus = 1 << 16 if fd else 1 << 8
        self.frames = layout(fd)
        self._by_type: dict[MsgType, list[_Compiled]] = {t: [] for t in MsgType}
        self._by_id: dict[int, _Compiled] = {}
        for d in self.frames:
            c = _Compiled(d)
            self._by_type[d.mtype].append(c)
            self._by_id[d.can_id] = c

    def unit_bytes(self, unit: can.Message) -> int:
        return len(unit.data)

    def encode(self, msg: Message, seq: int) -> list[can.Message]:
        spec = spec_of(msg)
        return self.encode_image(spec.mtype, seq, spec.image(msg))

    def encode_image(self, mtype: MsgType, seq: int,
                     image: Sequence[int] | NDArray[np.uint16]) -> list[can.Message]:
        if isinstance(image, np.ndarray):
            image = image.tolist()
        if SPECS[mtype].reply:
            image = (image[0], (image[1] & 0xFF) | params.PROTOCOL_VERSION << 8, *image[2:])
        out = []
        fd = self.fd
        for c in self._by_type[mtype]:
            d = c.d
            body = (seq & 0xFFFF).to_bytes(2, "little") if fd else bytes((seq & 0xFF,))
            body += c.raw.pack(*[image[w] for w in d.words]) + c.pad
            idb = d.can_id.to_bytes(2, "big")
            head = crc16(idb + body).to_bytes(2, "big") if fd else bytes((crc8(idb + body),))
            out.append(can.Message(arbitration_id=d.can_id, data=head + body,
                                   is_extended_id=False, is_fd=fd, bitrate_switch=fd,
                                   check=False))
        return out

    def decoder(self, accept: Collection[int]) -> CanDecoder:
        return CanDecoder(self, frozenset(accept))


class CanDecoder(Decoder):
    """Checks each CAN frame and reassembles messages."""

    def __init__(self, framing: CanFraming, accept: frozenset[int]) -> None:
        self.f = framing
        self.accept = accept
        # per type: (seq, data bytes of its frames in so far by frame index)
        self._pending: dict[MsgType, tuple[int, dict[int, bytes]]] = {}

    def feed(self, unit: can.Message) -> list[DecodeResult]:
        try:
            return [r if isinstance(r, BusProtocolError) else (r[0], r[2])
                    for r in self._feed(unit, False)]
        except BusProtocolError as exc:
            return [exc]

    def feed_images(self, unit: can.Message) -> list[ImageResult]:
        try:
            return [r if isinstance(r, BusProtocolError)
                    else (r[0], int(r[1]), np.array(r[2], np.uint16))
                    for r in self._feed(unit, True)]
        except BusProtocolError as exc:
            return [exc]

    def _feed(self, m: can.Message, raw: bool,
              ) -> list[tuple[int, MsgType, Any] | BusProtocolError]:
        """Check one CAN frame and file its words; a message it completes comes back
        as ``(seq, type, image)`` when ``raw`` (its uint16 words), else as
        ``(seq, type, message)``."""
        if m.is_error_frame or m.is_remote_frame or m.is_extended_id:
            raise ForeignFrame(f"not a data frame of this layout: 0x{m.arbitration_id:X}")
        c = self.f._by_id.get(m.arbitration_id)
        if c is None:
            raise ForeignFrame(f"identifier 0x{m.arbitration_id:03X} is not in the layout")
        d = c.d
        data = bytes(m.data)
        if bool(m.is_fd) != d.fd:
            raise DelimitError(f"{d.name}: {'FD' if m.is_fd else 'classic'} frame where the "
                               f"layout has {'FD' if d.fd else 'classic'}")
        if len(data) != d.length:
            raise LengthError(f"{d.name}: {len(data)} data bytes, layout has {d.length}")
        idb = d.can_id.to_bytes(2, "big")
        if d.fd:
            if int.from_bytes(data[0:2], "big") != crc16(idb + data[2:]):
                raise CrcError(f"{d.name}: E2E CRC-16 mismatch")
            seq = int.from_bytes(data[2:4], "little")
        else:
            if data[0] != crc8(idb + data[1:]):
                raise CrcError(f"{d.name}: E2E CRC-8 mismatch")
            seq = data[1]
        if d.mtype not in self.accept:
            raise MessageTypeError(f"{d.name}: {d.mtype.name} is not received on this side")
        out: list[tuple[int, MsgType, Any] | BusProtocolError] = []
        frames = self.f._by_type[d.mtype]
        pend = self._pending.get(d.mtype)
        if pend is None or pend[0] != seq:
            if pend is not None:
                out.append(IncompleteError(
                    f"{d.mtype.name} seq {pend[0]}: {len(pend[1])} of {len(frames)} frames"))
            pend = (seq, {})
            self._pending[d.mtype] = pend
        pend[1][d.index] = data
        if len(pend[1]) == len(frames):
            del self._pending[d.mtype]
            spec = SPECS[d.mtype]
            try:
                image = self._assemble(d.mtype, pend[1], frames, raw)
                if raw:
                    spec.check_units(image)
                    out.append((seq, d.mtype, image))
                else:
                    out.append((seq, d.mtype, spec.build_image(image)))
            except BusProtocolError as exc:
                out.append(exc)
        return out

    @staticmethod
    def _assemble(mtype: MsgType, parts: dict[int, bytes], frames: Sequence[_Compiled],
                  raw: bool) -> list[int]:
        """The message's image from its frames' data (uint16 words if ``raw``, else
        signed where the register is), the version checked and the gateway word
        reduced to its flags."""
        spec = SPECS[mtype]
        image = list(spec.blank_image)
        for c in frames:
            d = c.d
            values = (c.raw if raw else c.typed).unpack_from(parts[d.index], d.header)
            for w, v in zip(d.words, values, strict=True):
                image[w] = v
        if spec.reply:
            version = image[1] >> 8
            if version >> 4 != params.PROTOCOL_MAJOR:
                raise VersionError(f"{mtype.name}: protocol version {version >> 4}."
                                   f"{version & 15}, this side speaks "
                                   f"{params.PROTOCOL_MAJOR}.x")
            image[1] &= 0xFF
        return image


# --- Bus load (worst-case bit stuffing, 11-bit identifiers) ------------------------------------
def classic_frame_bits(n_bytes: int) -> int:
    """Bits of a classic base-format data frame with worst-case stuffing, including
    the 3-bit intermission: 47 + 8n + floor((34 + 8n - 1) / 4)."""
    return 47 + 8 * n_bytes + (33 + 8 * n_bytes) // 4


def fd_frame_bits(n_bytes: int) -> tuple[int, int]:
    """``(nominal-rate bits, data-rate bits)`` of a CAN FD base frame with BRS,
    worst-case dynamic stuffing (ISO 11898-1:2015 fixed stuff bits in the CRC
    field), intermission included."""
    nominal = 17 + (17 - 1) // 4 + 13  # SOF..BRS + its stuffing; CRC delim..IFS
    crc = 17 if n_bytes <= 16 else 21
    fixed = 6 if crc == 17 else 7
    dyn = 5 + 8 * n_bytes  # ESI, DLC, data
    return nominal, dyn + dyn // 4 + 4 + crc + fixed


def frame_time_s(n_bytes: int, fd: bool, bitrate: int, data_bitrate: int) -> float:
    if fd:
        nom, dat = fd_frame_bits(n_bytes)
        return nom / bitrate + dat / data_bitrate
    return classic_frame_bits(n_bytes) / bitrate


def period_time_s(fd: bool, bitrate: int, data_bitrate: int) -> float:
    """Bus time of one period's schedule (SETPOINTS + TELEMETRY frames), s."""
    return sum(frame_time_s(d.length, fd, bitrate, data_bitrate) for d in layout(fd)
               if d.mtype in (MsgType.SETPOINTS, MsgType.TELEMETRY))


def load_report(fd: bool, bitrate: int, data_bitrate: int, rate_hz: int) -> LoadReport:
    """The CAN bus load of the 2 kHz-style schedule at ``rate_hz``."""
    cost = period_time_s(fd, bitrate, data_bitrate)
    frames = [d for d in layout(fd) if d.mtype in (MsgType.SETPOINTS, MsgType.TELEMETRY)]
    if fd:
        medium = f"CAN FD {bitrate / 1e6:g}/{data_bitrate / 1e6:g} Mbit/s"
        nominal = sum(fd_frame_bits(d.length)[0] for d in frames)
        data_bits = sum(fd_frame_bits(d.length)[1] for d in frames)
        spare = 1.0 / rate_hz - nominal / bitrate
        need = (f"a data phase of at least {data_bits / spare / 1e6:.2f} Mbit/s"
                if spare > 0 else f"more than {nominal} nominal bit times per period allow")
    else:
        medium = f"classic CAN {bitrate / 1e6:g} Mbit/s"
        bits = sum(classic_frame_bits(d.length) for d in frames)
        need = f"{bits * rate_hz / 1e6:.2f} Mbit/s (classic CAN tops out at 1 Mbit/s)"
    detail = (f"{len(frames)} frames, {cost * 1e6:.1f} us per period, worst-case stuffing")
    return LoadReport(medium, rate_hz, cost * rate_hz, max_rate(cost), need, detail)


# --- DBC -----------------------------------------------------------------------------------
_SCALE = {"counts": (360.0 / regmap.ENCODER_COUNTS_PER_REV, "deg"),
          "0.1 N": (regmap.N_PER_FORCE_LSB, "N"), "0.1 mm": (regmap.M_PER_COP_LSB * 1e3, "mm"),
          "1e-4 rad": (regmap.RAD_PER_BODY_ANGLE_LSB, "rad")}


def _signal_meta(mtype: MsgType, image_index: int) -> tuple[str, float, str]:
    """Signal name, scale and unit of an image word."""
    spec = SPECS[mtype]
    if image_index == 0:
        return "ACK", 1.0, ""
    if image_index == 1:
        return "GW_FLAGS_VERSION", 1.0, ""
    rows = {r.name: r for r in regmap.JOINT_REGISTERS + regmap.SENSOR_REGISTERS}
    for pos, (s, a, b) in enumerate(spec.image_slices):
        unit = spec.units[pos]
        if image_index == s:
            return f"U{unit}_BLOCK", 1.0, ""
        if a <= image_index < b:
            name = spec.names[pos][image_index - a]
            scale, unit_txt = _SCALE.get(rows[name].unit, (1.0, rows[name].unit))
            return f"U{unit}_{name}", scale, unit_txt
    raise AssertionError(image_index)


def dbc_string() -> str:
    """``bus/lucy.dbc``: every frame of both layouts, for cantools and CAN tools."""
    from collections import OrderedDict

    from cantools.database.can import Bus, Database, Node, Signal
    from cantools.database.can import Message as DbcMessage
    from cantools.database.can.formats.dbc.dbc_loader import ATTRIBUTE_DEFINITION_VFRAMEFORMAT
    from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics
    from cantools.database.conversion import BaseConversion

    messages = []
    for d in CLASSIC_LAYOUT + FD_LAYOUT:
        crc_bits = 16 if d.fd else 8
        seq_bits = 16 if d.fd else 8
        # A big-endian DBC signal starts at its most significant bit (bit 7 of byte 0).
        sigs = [Signal("E2E_CRC", 7 if d.fd else 0, crc_bits,
                       "big_endian" if d.fd else "little_endian"),
                Signal("E2E_SEQ", crc_bits, seq_bits)]
        for k, (w, signed) in enumerate(zip(d.words, d.signed, strict=True)):
            name, scale, unit = _signal_meta(d.mtype, w)
            start = 8 * d.header + 16 * k
            if name.endswith("_BLOCK"):  # block head: unit | status << 8
                sigs.append(Signal(name[:-6] + "_UNIT", start, 8))
                sigs.append(Signal(name[:-6] + "_BLOCK_STATUS", start + 8, 8))
                continue
            if name == "GW_FLAGS_VERSION":
                sigs.append(Signal("GW_FLAGS", start, 8))
                sigs.append(Signal("GW_VERSION", start + 8, 8))
                continue
            sigs.append(Signal(name, start, 16, is_signed=signed,
                               conversion=BaseConversion.factory(scale=scale, offset=0),
                               unit=unit or None))
        sender = "GATEWAY" if SPECS[d.mtype].reply else "HOST"
        messages.append(DbcMessage(d.can_id, d.name, d.length, sigs, is_fd=d.fd,
                                   senders=[sender], bus_name="LUCY",
                                   comment=f"{d.mtype.name} frame {d.index}"))
    # cantools writes a message's VFrameFormat only when the database defines the
    # attribute; without it FD frames would read back as classic ones.
    specifics = DbcSpecifics(attribute_definitions=OrderedDict(
        VFrameFormat=ATTRIBUTE_DEFINITION_VFRAMEFORMAT))
    db = Database(messages=messages, nodes=[Node("HOST"), Node("GATEWAY")],
                  buses=[Bus("LUCY", baudrate=params.CAN_DEFAULT_BITRATE,
                             fd_baudrate=params.CAN_DEFAULT_DATA_BITRATE)],
                  dbc_specifics=specifics)
    return db.as_dbc_string()
