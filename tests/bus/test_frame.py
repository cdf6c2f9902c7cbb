"""The core frame: golden bytes, layout, every check on receive, round trips."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus import frame, golden, mutate, params, regmap
from bus.errors import CrcError, LengthError, MessageTypeError, UnitError, VersionError
from bus.messages import (
    JOINT_TM_NAMES,
    REPLY_TYPES,
    REQUEST_TYPES,
    SENSOR_TM_NAMES,
    SPECS,
    JointTelemetry,
    MsgType,
    SensorTelemetry,
    setpoints,
)


@pytest.mark.parametrize("name", sorted(golden.CORE))
def test_golden_core_frames(name: str) -> None:
    msg, seq = golden.MESSAGES[name]
    want = bytes.fromhex(golden.CORE[name])
    assert frame.encode(msg, seq) == want
    assert frame.decode(want) == (seq, msg)


def test_setpoints_layout_by_hand() -> None:
    """Byte by byte against the table of docs/protocol.md."""
    b = bytes.fromhex(golden.CORE["SETPOINTS"])
    assert b[0] == params.PROTOCOL_VERSION and b[1] == MsgType.SETPOINTS
    assert int.from_bytes(b[2:4], "little") == golden.SETPOINTS_SEQ
    assert b[4:6] == b"\0\0" and b[6] == 7 and b[7] == 0
    block0 = b[8:18]
    assert block0[0] == 0 and block0[1] == 0
    assert int.from_bytes(block0[2:4], "little") == regmap.SPF_ENABLE | regmap.SPF_PI_ENABLE
    assert int.from_bytes(block0[4:6], "little", signed=True) == -250
    assert int.from_bytes(block0[6:8], "little", signed=True) == 2000
    assert int.from_bytes(block0[8:10], "little", signed=True) == -300
    sensor = b[68:72]  # unit 6, status 0, its flags only
    assert sensor == bytes((6, 0)) + regmap.SPF_RESET_FAULTS.to_bytes(2, "little")
    assert len(b) == frame.FRAME_BYTES[MsgType.SETPOINTS] == 74
    assert b[-2:] == frame.crc16(b[:-2]).to_bytes(2, "big")


def test_frame_sizes_fit_one_packet() -> None:
    assert frame.FRAME_BYTES == {MsgType.SETPOINTS: 74, MsgType.CONFIG: 118,
                                 MsgType.IDENT_REQUEST: 10, MsgType.TELEMETRY: 212,
                                 MsgType.IDENTITY: 94}
    assert frame.LARGEST_FRAME_BYTES < params.HS_BULK_PACKET


def test_field_names_follow_the_register_map() -> None:
    def short(name: str) -> str:
        return name.split("_", 1)[1].lower()

    assert JointTelemetry._fields == tuple(short(n) for n in JOINT_TM_NAMES)
    assert SensorTelemetry._fields == tuple(short(n) for n in SENSOR_TM_NAMES)
    for spec in SPECS.values():
        for cls, names in zip(spec.unit_cls, spec.names, strict=True):
            if names:
                assert cls._fields == tuple(short(n) for n in names)  # type: ignore[attr-defined]


TM = bytes.fromhex(golden.CORE["TELEMETRY"])


@pytest.mark.parametrize(("bad", "error"), [
    (TM[:9], LengthError),
    (TM[:-1], CrcError),
    (TM + bytes(400), LengthError),
    (mutate.reseal_core(TM[:-2] + TM[8:38]), LengthError),
    (mutate.reseal_core(b"\x31" + TM[1:]), VersionError),
    (mutate.reseal_core(TM[:1] + b"\x05" + TM[2:]), MessageTypeError),
    (mutate.reseal_core(TM[:6] + b"\x08" + TM[7:]), LengthError),
    (mutate.reseal_core(TM[:8] + b"\x07" + TM[9:]), UnitError),
    (mutate.reseal_core(TM[:38] + b"\x00" + TM[39:]), UnitError),
])
def test_decode_rejects(bad: bytes, error: type[Exception]) -> None:
    with pytest.raises(error):
        frame.decode(bad)


def _reference_verdict(data: bytes, accept: frozenset[int]) -> type[Exception] | None:
    """The receive checks as the module doc lists them, in its order, written from it
    (an independent reference for the compiled checks): the error type, or None."""
    n = len(data)
    if n < frame.MIN_FRAME_BYTES or n > frame.MAX_FRAME_BYTES:
        return LengthError
    if frame.crc16(data[:-2]) != int.from_bytes(data[-2:], "big"):
        return CrcError
    if data[0] >> 4 != params.PROTOCOL_MAJOR:
        return VersionError
    if data[1] not in {int(t) for t in MsgType} or data[1] not in accept:
        return MessageTypeError
    spec = SPECS[MsgType(data[1])]
    if n != frame.FRAME_BYTES[spec.mtype] or data[6] != len(spec.units):
        return LengthError
    for unit, (head, _, _) in zip(spec.units, spec.image_slices, strict=True):
        if data[8 + 2 * (head - 2)] != unit:
            return UnitError
    return None


@pytest.mark.parametrize("accept", [frozenset(REPLY_TYPES), frozenset(REQUEST_TYPES)])
def test_the_compiled_checks_follow_the_documented_order(accept: frozenset[int]) -> None:
    """Random damage to every golden frame (half resealed, so the later checks are
    reached): the verdict of decode and decode_image is the reference's; a frame
    both accept decodes to the same sequence number and image."""
    import random

    rng = random.Random(3)
    base = [bytes.fromhex(h) for h in golden.CORE.values()]
    verdicts = set()
    for i in range(4000):
        unit = rng.choice(base)
        bad = mutate.mutate(unit, rng) if i % 2 else mutate.mutate_resealed(unit, rng)
        want = _reference_verdict(bad, accept)
        verdicts.add(want)
        for decoder in (frame.decode, frame.decode_image):
            if want is None:
                seq = decoder(bad, accept)[0]
                assert type(seq) is int and seq == int.from_bytes(bad[2:4], "little")
            else:
                with pytest.raises(want):
                    decoder(bad, accept)
    assert len(verdicts) >= 6  # the damage reached most of the checks


def test_minor_version_is_accepted() -> None:
    msg = frame.decode(mutate.reseal_core(b"\x27" + TM[1:]))[1]
    assert msg == golden.TELEMETRY


def test_direction_is_checked() -> None:
    sp = bytes.fromhex(golden.CORE["SETPOINTS"])
    with pytest.raises(MessageTypeError, match="not received"):
        frame.decode(sp, REPLY_TYPES)
    assert frame.decode(sp, REQUEST_TYPES)[1] == golden.SETPOINTS


def test_encode_refuses_values_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        frame.encode(setpoints([(0, 40000, 0, 0)] * 6), 1)
    with pytest.raises(ValueError):
        frame.encode(setpoints([(0, 1, 0, 0)] * 6)._replace(units=()), 1)


def test_raw_image_path_gives_the_same_bytes() -> None:
    """The gateway packs raw DPRAM words; the host packs typed values: same bytes."""
    for name, (msg, seq) in golden.MESSAGES.items():
        spec = SPECS[MsgType[name]]
        assert frame.encode_image(spec.mtype, seq, spec.image(msg)) == \
            bytes.fromhex(golden.CORE[name])


_i16 = st.integers(-0x8000, 0x7FFF)
_u16 = st.integers(0, 0xFFFF)


@given(units=st.lists(st.tuples(_u16, _i16, _i16, _i16), min_size=6, max_size=6),
       seq=_u16)
def test_round_trip_setpoints(units: list[tuple[int, int, int, int]], seq: int) -> None:
    msg = setpoints(units)
    assert frame.decode(frame.encode(msg, seq)) == (seq, msg)


@given(words=st.lists(_u16, min_size=SPECS[MsgType.TELEMETRY].image_len,
                      max_size=SPECS[MsgType.TELEMETRY].image_len), seq=_u16)
def test_round_trip_telemetry_images(words: list[int], seq: int) -> None:
    spec = SPECS[MsgType.TELEMETRY]
    image = [w & 0xFF if i == 1 else w for i, w in enumerate(words)]
    for unit, (s, _, _) in zip(spec.units, spec.image_slices, strict=True):
        image[s] = unit | (image[s] & 0xFF) << 8  # block head: unit | status << 8
    got_seq, msg = frame.decode(frame.encode_image(spec.mtype, seq, tuple(image)))
    assert got_seq == seq and spec.image(msg) == tuple(image)


@given(words=st.lists(_u16, min_size=SPECS[MsgType.TELEMETRY].image_len,
                      max_size=SPECS[MsgType.TELEMETRY].image_len), seq=_u16,
       flags=st.integers(0, 0x1FF))
def test_the_compiled_encoder_gives_the_struct_encoders_bytes(words: list[int], seq: int,
                                                              flags: int) -> None:
    """A uint16 image (the compiled encoder) and the same words as a tuple (struct):
    the same frame, or the same refusal when the flags do not fit their byte."""
    import struct

    import numpy as np

    image = [words[0], flags, *words[2:]]
    if flags > 0xFF:
        with pytest.raises(struct.error):
            frame.encode_image(MsgType.TELEMETRY, seq, tuple(image))
        with pytest.raises(struct.error):
            frame.encode_image(MsgType.TELEMETRY, seq, np.array(image, np.uint16))
        return
    assert frame.encode_image(MsgType.TELEMETRY, seq, np.array(image, np.uint16)) == \
        frame.encode_image(MsgType.TELEMETRY, seq, tuple(image))
