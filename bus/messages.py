"""The protocol's logical messages, the same on every link.

Five message types (docs/protocol.md, "Messages"). Requests go host -> robot,
replies robot -> host; the robot answers every request with one reply:

=================  =====  ==============================================
type               code   content
=================  =====  ==============================================
``SETPOINTS``      0x01   per joint unit: the SP_* block (flags, theta_des,
                          pm, dp); for the sensor unit SP_FLAGS only (it takes
                          SPF_RESET_FAULTS from there); reply ``TELEMETRY``
``CONFIG``         0x02   per joint unit: the CFG_* block; reply ``TELEMETRY``
``IDENT_REQUEST``  0x03   empty; reply ``IDENTITY``
``TELEMETRY``      0x81   per unit: a block status and the TM_* words (the SN_*
                          words for the sensor unit)
``IDENTITY``       0x83   per unit: a block status and the ID_* words
=================  =====  ==============================================

Each type carries a fixed set of units (all six joint units, or all seven
units), so every message of a type has the same size. The register lists
below select which DPRAM words (from :mod:`bus.regmap`, their one home) each
message carries; their signedness comes from ``regmap.JOINT_REGISTERS``.

Values are plain ints as the chip holds them: signed registers as int16,
the others as uint16. The classes are ``NamedTuple`` so that building and
unpacking them costs little at 2 kHz.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from bus import regmap
from bus.errors import UnitError


class MsgType(IntEnum):
    """Message type codes; bit 7 set marks a reply (robot -> host)."""

    SETPOINTS = 0x01
    CONFIG = 0x02
    IDENT_REQUEST = 0x03
    TELEMETRY = 0x81
    IDENTITY = 0x83


REPLY_BIT = 0x80

# --- Block status (reply blocks) and gateway flags (reply header) --------------------
BS_PRESENT = 1 << 0  #: the unit's address decodes (no bus error on its window)
BS_FRESH = 1 << 1  #: the block was written by the unit since the previous read
BS_TORN = 1 << 2  #: the seqlock never held; the words are the last good copy
BS_BUS_ERROR = 1 << 3  #: a bus error on this unit during the transaction
BS_WRITTEN = 1 << 4  #: this request's block was written to the unit's DPRAM

GW_RX_ERROR = 1 << 0  #: the gateway dropped a bad frame since its previous reply
GW_SEQ_GAP = 1 << 1  #: requests were missing since the previous reply
GW_BUS_ERROR = 1 << 2  #: a parallel-bus error in this transaction

# --- Which DPRAM words each message carries ------------------------------------------
JOINT_UNITS = tuple(range(regmap.N_JOINT_UNITS))
ALL_UNITS = tuple(range(regmap.N_UNITS))

SP_NAMES = ("SP_FLAGS", "SP_THETA_DES", "SP_PM_MBAR", "SP_DP_MBAR")
SENSOR_SP_NAMES = ("SP_FLAGS",)
CFG_NAMES = ("CFG_KP_Q", "CFG_KI_Q", "CFG_BB_CLOSE_MBAR", "CFG_BB_ONE_MBAR",
             "CFG_BB_ALL_MBAR", "CFG_SAFE_TIMEOUT_PERIODS", "CFG_ENC_OFFSET",
             "CFG_P_MAX_MBAR")
JOINT_TM_NAMES = ("TM_ANGLE", "TM_P1_CODE", "TM_P2_CODE", "TM_P1_MBAR", "TM_P2_MBAR",
                  "TM_P1_DES_MBAR", "TM_P2_DES_MBAR", "TM_VALVES", "TM_STATUS",
                  "TM_ISR_CYCLES", "TM_STALE_COUNT", "TM_OVERRUN_COUNT", "TM_SEQ_ECHO",
                  "TM_TICK")
#: The sensor unit has no valves and no setpoints: its SN_* words and the four
#: TM_* words that still mean something for it.
#: Protocol 2.0 appends each foot's vertical force (word map 1.1) at the end of the block.
SENSOR_TM_NAMES = ("SN_FY", "SN_FX", "SN_COP_X", "SN_BODY_ANGLE", "TM_STATUS",
                   "TM_ISR_CYCLES", "TM_OVERRUN_COUNT", "TM_TICK", "SN_FY_LEFT", "SN_FY_RIGHT")
ID_NAMES = ("ID_MAGIC", "ID_KIND", "ID_UNIT", "ID_REGMAP_VERSION", "ID_FW_VERSION")

_SIGNED = {r.name: r.signed for r in regmap.JOINT_REGISTERS + regmap.SENSOR_REGISTERS}


def _offsets(names: Sequence[str]) -> tuple[int, ...]:
    return tuple(int(getattr(regmap, n)) for n in names)


def _signed(names: Sequence[str]) -> tuple[bool, ...]:
    return tuple(_SIGNED[n] for n in names)


SP_REGS = _offsets(SP_NAMES)
CFG_REGS = _offsets(CFG_NAMES)
JOINT_TM_REGS = _offsets(JOINT_TM_NAMES)
SENSOR_TM_REGS = _offsets(SENSOR_TM_NAMES)
ID_REGS = _offsets(ID_NAMES)


# --- Per-unit blocks -------------------------------------------------------------------
class JointSetpoint(NamedTuple):
    """SP_* block of one joint unit: flags (SPF_*), counts, gauge mbar, mbar (eq. 7)."""

    flags: int = 0
    theta_des: int = 0
    pm_mbar: int = 0
    dp_mbar: int = 0


class SensorSetpoint(NamedTuple):
    """The sensor unit's setpoint block: SP_FLAGS only (SPF_RESET_FAULTS clears
    its ST_RESET; its other setpoint words mean nothing)."""

    flags: int = 0


class JointConfig(NamedTuple):
    """CFG_* block of one joint unit (scaling in :mod:`bus.regmap`)."""

    kp_q: int = 0
    ki_q: int = 0
    bb_close_mbar: int = 20
    bb_one_mbar: int = 25
    bb_all_mbar: int = 60
    safe_timeout_periods: int = 20
    enc_offset: int = 0
    p_max_mbar: int = 3500


class JointTelemetry(NamedTuple):
    """TM_* words of one joint unit, in register order."""

    angle: int = 0
    p1_code: int = 0
    p2_code: int = 0
    p1_mbar: int = 0
    p2_mbar: int = 0
    p1_des_mbar: int = 0
    p2_des_mbar: int = 0
    valves: int = 0
    status: int = 0
    isr_cycles: int = 0
    stale_count: int = 0
    overrun_count: int = 0
    seq_echo: int = 0
    tick: int = 0


class SensorTelemetry(NamedTuple):
    """The sensor unit's telemetry: 0.1 N, 0.1 N, 0.1 mm, 1e-4 rad, then TM_* words,
    then (protocol 2.0) each foot's vertical force, 0.1 N."""

    fy: int = 0
    fx: int = 0
    cop_x: int = 0
    body_angle: int = 0
    status: int = 0
    isr_cycles: int = 0
    overrun_count: int = 0
    tick: int = 0
    fy_left: int = 0
    fy_right: int = 0


class UnitIdentity(NamedTuple):
    """ID_* block of one unit."""

    magic: int = 0
    kind: int = 0
    unit: int = 0
    regmap_version: int = 0
    fw_version: int = 0


# --- Messages ----------------------------------------------------------------------------
class Setpoints(NamedTuple):
    """Request: the setpoint block of each of the six joint units, and the
    sensor unit's flags."""

    units: tuple[JointSetpoint, ...]
    sensor: SensorSetpoint = SensorSetpoint()


class Config(NamedTuple):
    """Request: the configuration block of each of the six joint units."""

    units: tuple[JointConfig, ...]


class IdentRequest(NamedTuple):
    """Request: ask every unit for its identity block."""


class Telemetry(NamedTuple):
    """Reply to SETPOINTS and CONFIG.

    ``ack``: sequence of the request answered; ``flags``: GW_* bits;
    ``status``: BS_* bits per unit 0..6; ``joints``: units 0..5; ``sensor``: unit 6.
    """

    ack: int
    flags: int
    status: tuple[int, ...]
    joints: tuple[JointTelemetry, ...]
    sensor: SensorTelemetry


class Identity(NamedTuple):
    """Reply to IDENT_REQUEST: ``status`` and ``units`` per unit 0..6."""

    ack: int
    flags: int
    status: tuple[int, ...]
    units: tuple[UnitIdentity, ...]


Message = Setpoints | Config | IdentRequest | Telemetry | Identity
Reply = Telemetry | Identity


class Frame(NamedTuple):
    """A message as received: its sender's sequence number and when it arrived
    (virtual ns on ``emu://``, ``time.monotonic_ns()`` on real links)."""

    seq: int
    msg: Message
    t_ns: int


class ImageFrame(NamedTuple):
    """A message as received, as its word image (:class:`MessageSpec`): a uint16
    ``numpy`` array, signed registers in two's complement. What the fast paths
    (``Link.recv_latest_image``) hand on instead of building message objects."""

    seq: int
    mtype: int
    image: Any
    t_ns: int


# --- The table every codec is driven by ------------------------------------------------------
@dataclass(frozen=True)
class MessageSpec:
    """Shape of one message type: its units, and per unit the registers carried.

    The *image* of a message is the flat tuple of uint16 words
    ``(ack, flags, head_0, words_0..., head_1, words_1..., ...)`` where a unit's
    block head is ``unit | status << 8`` — byte for byte the ``unit, status``
    pair that starts a block in the core frame; requests have ``ack = flags =
    status = 0``. Framings move images; :meth:`image` and :meth:`build_image`
    convert between images and messages.
    """

    mtype: MsgType
    cls: type
    units: tuple[int, ...]
    regs: tuple[tuple[int, ...], ...]
    names: tuple[tuple[str, ...], ...]
    unit_cls: tuple[type, ...]

    @property
    def reply(self) -> bool:
        return bool(self.mtype & REPLY_BIT)

    @property
    def signed(self) -> tuple[tuple[bool, ...], ...]:
        return tuple(_signed(n) for n in self.names)

    @cached_property
    def image_len(self) -> int:
        return 2 + sum(1 + len(r) for r in self.regs)

    @cached_property
    def image_slices(self) -> tuple[tuple[int, int, int], ...]:
        """Per unit: image index of its status word, and the slice of its words."""
        out = []
        pos = 2
        for regs in self.regs:
            out.append((pos, pos + 1, pos + 1 + len(regs)))
            pos += 1 + len(regs)
        return tuple(out)

    def check_units(self, image: Sequence[int]) -> None:
        """Raise :class:`bus.errors.UnitError` when a block head of ``image`` names
        another unit than its place's."""
        for unit, (s, _, _) in zip(self.units, self.image_slices, strict=True):
            if image[s] & 0xFF != unit:
                raise UnitError(f"{self.mtype.name}: block of unit {unit} names unit "
                                f"{image[s] & 0xFF}")

    def build_image(self, image: Sequence[int]) -> Message:
        """The message from an image of typed values (signed where the register is);
        raises :class:`bus.errors.UnitError` when a block head names another unit."""
        self.check_units(image)
        sl = self.image_slices
        return self._builder(image[0], image[1], tuple(image[s] >> 8 for s, _, _ in sl),
                             [image[a:b] for _, a, b in sl])

    @cached_property
    def _signed_words(self) -> NDArray[np.bool_]:
        """Per image word: whether it holds a signed register (ack, flags and block heads
        do not)."""
        mask = np.zeros(self.image_len, np.bool_)
        for (_, a, b), signed in zip(self.image_slices, self.signed, strict=True):
            mask[a:b] = signed
        return mask

    def message_of_words(self, words: NDArray[np.uint16]) -> Message:
        """The message of a received word image (:class:`ImageFrame`'s uint16 words,
        signed registers in two's complement): :meth:`build_image` of its typed values."""
        raw = np.asarray(words, np.uint16)
        typed = raw.astype(np.int64)
        mask = self._signed_words
        typed[mask] = raw[mask].view(np.int16)
        return self.build_image(typed.tolist())

    def image(self, msg: Any) -> tuple[int, ...]:
        """The uint16 word image of ``msg`` (a message of this type)."""
        if not isinstance(msg, self.cls):
            raise TypeError(f"expected {self.cls.__name__}, got {type(msg).__name__}")
        m: Any = msg
        out: list[int] = []
        if self.reply:
            out += (m.ack & 0xFFFF, m.flags & 0xFFFF)
            statuses: Sequence[int] = m.status
        else:
            out += (0, 0)
            statuses = (0,) * len(self.units)
        blocks = self._blocks(msg)
        if len(blocks) != len(self.units) or len(statuses) != len(self.units):
            raise ValueError(f"{self.mtype.name} carries exactly {len(self.units)} unit blocks")
        for unit, status, block in zip(self.units, statuses, blocks, strict=True):
            out.append(unit | (status & 0xFF) << 8)
            out += [v & 0xFFFF for v in block]
        return tuple(out)

    @cached_property
    def blank_image(self) -> tuple[int, ...]:
        """An image with every block head naming its unit and all else 0."""
        out = [0] * self.image_len
        for unit, (s, _, _) in zip(self.units, self.image_slices, strict=True):
            out[s] = unit
        return tuple(out)

    def _blocks(self, msg: Any) -> Sequence[Sequence[int]]:
        if self.mtype == MsgType.TELEMETRY:
            return (*msg.joints, msg.sensor)
        if self.mtype == MsgType.SETPOINTS:
            return (*msg.units, msg.sensor)
        if self.mtype == MsgType.IDENT_REQUEST:
            return ()
        return msg.units  # type: ignore[no-any-return]

    def build(self, ack: int, flags: int, status: tuple[int, ...],
              blocks: Sequence[Sequence[int]]) -> Message:
        """The message from typed (signed where the register is) per-unit values."""
        return self._builder(ack, flags, status, blocks)

    @property
    def _builder(self) -> Callable[[int, int, tuple[int, ...], Sequence[Sequence[int]]],
                                   Message]:
        return _BUILDERS[self.mtype]


def _build_setpoints(ack: int, flags: int, status: tuple[int, ...],
                     blocks: Sequence[Sequence[int]]) -> Message:
    mk = JointSetpoint._make
    return Setpoints((mk(blocks[0]), mk(blocks[1]), mk(blocks[2]), mk(blocks[3]), mk(blocks[4]),
                      mk(blocks[5])), SensorSetpoint._make(blocks[6]))


def _build_config(ack: int, flags: int, status: tuple[int, ...],
                  blocks: Sequence[Sequence[int]]) -> Message:
    mk = JointConfig._make
    return Config(tuple(mk(b) for b in blocks))


def _build_ident_request(ack: int, flags: int, status: tuple[int, ...],
                         blocks: Sequence[Sequence[int]]) -> Message:
    return IdentRequest()


def _build_telemetry(ack: int, flags: int, status: tuple[int, ...],
                     blocks: Sequence[Sequence[int]]) -> Message:
    mk = JointTelemetry._make
    return Telemetry(ack, flags, status, (mk(blocks[0]), mk(blocks[1]), mk(blocks[2]),
                                          mk(blocks[3]), mk(blocks[4]), mk(blocks[5])),
                     SensorTelemetry._make(blocks[6]))


def _build_identity(ack: int, flags: int, status: tuple[int, ...],
                    blocks: Sequence[Sequence[int]]) -> Message:
    mk = UnitIdentity._make
    return Identity(ack, flags, status, tuple(mk(b) for b in blocks))


_BUILDERS = {
    MsgType.SETPOINTS: _build_setpoints,
    MsgType.CONFIG: _build_config,
    MsgType.IDENT_REQUEST: _build_ident_request,
    MsgType.TELEMETRY: _build_telemetry,
    MsgType.IDENTITY: _build_identity,
}


def _spec(mtype: MsgType, cls: type, units: tuple[int, ...],
          names_of: Callable[[int], tuple[str, ...]], unit_cls_of: Callable[[int], type],
          ) -> MessageSpec:
    names = tuple(names_of(u) for u in units)
    return MessageSpec(mtype, cls, units, tuple(_offsets(n) for n in names), names,
                       tuple(unit_cls_of(u) for u in units))


def _sp_names(u: int) -> tuple[str, ...]:
    return SENSOR_SP_NAMES if u == regmap.SENSOR_UNIT_INDEX else SP_NAMES


def _sp_cls(u: int) -> type:
    return SensorSetpoint if u == regmap.SENSOR_UNIT_INDEX else JointSetpoint


def _tm_names(u: int) -> tuple[str, ...]:
    return SENSOR_TM_NAMES if u == regmap.SENSOR_UNIT_INDEX else JOINT_TM_NAMES


def _tm_cls(u: int) -> type:
    return SensorTelemetry if u == regmap.SENSOR_UNIT_INDEX else JointTelemetry


SPECS: dict[MsgType, MessageSpec] = {
    MsgType.SETPOINTS: _spec(MsgType.SETPOINTS, Setpoints, ALL_UNITS, _sp_names, _sp_cls),
    MsgType.CONFIG: _spec(MsgType.CONFIG, Config, JOINT_UNITS,
                          lambda u: CFG_NAMES, lambda u: JointConfig),
    MsgType.IDENT_REQUEST: _spec(MsgType.IDENT_REQUEST, IdentRequest, (),
                                 lambda u: (), lambda u: tuple),
    MsgType.TELEMETRY: _spec(MsgType.TELEMETRY, Telemetry, ALL_UNITS, _tm_names, _tm_cls),
    MsgType.IDENTITY: _spec(MsgType.IDENTITY, Identity, ALL_UNITS,
                            lambda u: ID_NAMES, lambda u: UnitIdentity),
}
SPEC_OF_CLASS: dict[type, MessageSpec] = {s.cls: s for s in SPECS.values()}
REQUEST_TYPES = frozenset(t for t in MsgType if not t & REPLY_BIT)
REPLY_TYPES = frozenset(t for t in MsgType if t & REPLY_BIT)
#: The reply type of each request type.
REPLY_OF = {MsgType.SETPOINTS: MsgType.TELEMETRY, MsgType.CONFIG: MsgType.TELEMETRY,
            MsgType.IDENT_REQUEST: MsgType.IDENTITY}


def spec_of(msg: Message) -> MessageSpec:
    """The :class:`MessageSpec` of a message object."""
    try:
        return SPEC_OF_CLASS[type(msg)]
    except KeyError:
        raise TypeError(f"not a protocol message: {type(msg).__name__}") from None


def setpoints(units: Sequence[JointSetpoint | tuple[int, int, int, int]],
              sensor_flags: int = 0) -> Setpoints:
    """A SETPOINTS message from six per-unit setpoints (tuples are accepted) and
    the sensor unit's flags."""
    if len(units) != regmap.N_JOINT_UNITS:
        raise ValueError(f"SETPOINTS carries {regmap.N_JOINT_UNITS} joint units, "
                         f"got {len(units)}")
    return Setpoints(tuple(JointSetpoint._make(u) for u in units), SensorSetpoint(sensor_flags))
