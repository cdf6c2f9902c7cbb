"""The CAN layouts: golden frames, E2E checks, reassembly, bus load, the DBC."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from bus import can_framing as cf
from bus import golden, mutate
from bus.endpoint import Endpoint
from bus.messages import REPLY_TYPES, SPECS, MsgType
from bus.params import PROTOCOL_VERSION

DBC = Path(__file__).resolve().parents[2] / "bus" / "lucy.dbc"


def _db() -> Any:
    return cantools.database.load_file(str(DBC))


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_golden_can_frames(fd: bool) -> None:
    framing = cf.CanFraming(fd)
    table = golden.CAN_FD if fd else golden.CAN_CLASSIC
    for name, frames in table.items():
        msg, seq = golden.MESSAGES[name]
        got = [(m.arbitration_id, bytes(m.data).hex()) for m in framing.encode(msg, seq)]
        assert got == list(frames)


def test_layout_shapes() -> None:
    for d in cf.CLASSIC_LAYOUT:
        assert d.length <= 8 and not d.fd
    for d in cf.FD_LAYOUT:
        assert d.length in cf.FD_LENGTHS and d.fd
    per_period = [d for d in cf.FD_LAYOUT if d.mtype in (MsgType.SETPOINTS, MsgType.TELEMETRY)]
    assert [d.length for d in per_period] == [64, 64, 64, 64, 32]
    classic = [d for d in cf.CLASSIC_LAYOUT if d.mtype in (MsgType.SETPOINTS,
                                                            MsgType.TELEMETRY)]
    assert len(classic) == 13 + 35  # SETPOINTS: 2 per joint unit + 1 for the sensor flags
    # classic: an ID map per unit and message
    assert cf.CLASSIC_LAYOUT[0].can_id == 0x100 and cf.CLASSIC_LAYOUT[2].can_id == 0x108


def test_e2e_crc_covers_the_identifier() -> None:
    framing = cf.CanFraming(False)
    sp = framing.encode(golden.SETPOINTS, 7)
    moved = mutate.clone(sp[0], arbitration_id=sp[2].arbitration_id)  # same length, other unit
    ep = Endpoint(framing, "robot")
    assert ep.feed(moved, 0) == [] and ep.stats.crc_errors == 1


def test_an_interrupted_message_is_incomplete_and_the_next_one_decodes() -> None:
    framing = cf.CanFraming(False)
    ep = Endpoint(framing, "host")
    first = framing.encode(golden.TELEMETRY, 1)
    second = framing.encode(golden.TELEMETRY, 2)
    for m in first[:10]:
        assert ep.feed(m, 0) == []
    frames = [f for m in second for f in ep.feed(m, 0)]
    assert [f.msg for f in frames] == [golden.TELEMETRY]
    assert ep.stats.incomplete == 1


def test_bus_load_figures() -> None:
    assert cf.classic_frame_bits(8) == 135 and cf.classic_frame_bits(0) == 55
    assert cf.fd_frame_bits(64) == (34, 678) and cf.fd_frame_bits(8) == (34, 113)
    classic = cf.load_report(False, 1_000_000, 1_000_000, 2000)
    assert classic.max_rate_hz == 162 and classic.load > 12
    fd5 = cf.load_report(True, 1_000_000, 5_000_000, 2000)
    assert fd5.max_rate_hz == 1275
    fd10 = cf.load_report(True, 1_000_000, 10_000_000, 2000)
    assert 0.9 < fd10.load < 1.0


def test_checked_in_dbc_is_the_generated_one() -> None:
    assert DBC.read_bytes().decode() == cf.dbc_string(), "regenerate with: python -m bus.docgen"


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_cantools_decodes_every_frame_with_the_dbc(fd: bool) -> None:
    db = _db()
    framing = cf.CanFraming(fd)
    for name, (msg, seq) in golden.MESSAGES.items():
        spec = SPECS[MsgType[name]]
        image = list(spec.image(msg))
        if spec.reply:
            image[1] = (image[1] & 0xFF) | PROTOCOL_VERSION << 8  # the gateway word: the version
        for m, d in zip(framing.encode(msg, seq), [f for f in framing.frames
                                                   if f.mtype == spec.mtype], strict=True):
            dbc_msg = db.get_message_by_frame_id(m.arbitration_id)
            assert dbc_msg.is_fd == fd and dbc_msg.length == len(m.data)
            sig = db.decode_message(m.arbitration_id, bytes(m.data), scaling=False)
            assert sig["E2E_SEQ"] == seq & (0xFFFF if fd else 0xFF)
            crc = int.from_bytes(bytes(m.data)[:2], "big") if fd else m.data[0]
            assert sig["E2E_CRC"] == crc
            for w, signed in zip(d.words, d.signed, strict=True):
                name, _, _ = cf._signal_meta(d.mtype, w)
                value = image[w]
                if name.endswith("_BLOCK"):  # block head: unit | status << 8
                    assert sig[name[:-6] + "_UNIT"] == value & 0xFF
                    assert sig[name[:-6] + "_BLOCK_STATUS"] == value >> 8
                elif name == "GW_FLAGS_VERSION":
                    assert (sig["GW_FLAGS"], sig["GW_VERSION"]) == (value & 0xFF, value >> 8)
                else:
                    assert sig[name] == (value - 0x10000 if signed and value & 0x8000
                                         else value), name


def test_dbc_scales_to_physical_units() -> None:
    db = _db()
    m = cf.CanFraming(True).encode(golden.TELEMETRY, 1)[3]
    phys = db.decode_message(m.arbitration_id, bytes(m.data))
    assert phys["U6_SN_FY"] == pytest.approx(294.0)  # 2940 x 0.1 N
    assert phys["U6_SN_BODY_ANGLE"] == pytest.approx(-0.0087)
    m0 = cf.CanFraming(True).encode(golden.TELEMETRY, 1)[0]
    assert db.decode_message(m0.arbitration_id, bytes(m0.data))["U0_TM_ANGLE"] == \
        pytest.approx(-251 * 0.045)


def test_host_decoder_only_takes_replies() -> None:
    framing = cf.CanFraming(True)
    dec = framing.decoder(REPLY_TYPES)
    out = dec.feed(framing.encode(golden.SETPOINTS, 1)[0])
    assert len(out) == 1 and out[0].stat == "type_errors"  # type: ignore[union-attr]
    out = dec.feed(can.Message(arbitration_id=0x100, data=b"", is_error_frame=True))
    assert out[0].stat == "foreign_frames"  # type: ignore[union-attr]
