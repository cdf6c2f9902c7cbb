"""docs/protocol.md is the specification: its generated parts match the code, and
its hand-written parts quote the code's constants."""

from __future__ import annotations

import re

from bus import crc, docgen, golden, params, regmap


def test_generated_blocks_and_dbc_are_up_to_date() -> None:
    assert docgen.main(["--check"]) == 0, "run: python -m bus.docgen"


def _doc() -> str:
    return docgen.PROTOCOL_MD.read_text()


def test_every_register_is_in_the_word_map_table() -> None:
    doc = _doc()
    for r in regmap.JOINT_REGISTERS + regmap.SENSOR_REGISTERS:
        row = f"| 0x{r.offset:02X} | `{r.name}` | {r.writer} | {'int16' if r.signed else 'uint16'}"
        assert row in doc, r.name


def test_golden_bytes_are_printed() -> None:
    doc = re.sub(r"\s", "", _doc())
    for _name, hexs in golden.CORE.items():
        spaced = re.sub(r"\s", "", docgen._hexdump(hexs))
        assert spaced in doc
    for frames in list(golden.CAN_CLASSIC.values()) + list(golden.CAN_FD.values()):
        for _i, h in frames:
            assert h in doc


def test_crc_and_version_constants_are_quoted() -> None:
    doc = _doc()
    assert (f"| 0x{crc.CRC16_POLY:04X} | 0x{crc.CRC16_INIT:04X} | no | "
            f"0x{crc.CRC16_XOROUT:04X} | 0x{crc.CRC16_CHECK:04X} |") in doc
    assert (f"| 0x{crc.CRC8_POLY:02X} | 0x{crc.CRC8_INIT:02X} | no | "
            f"0x{crc.CRC8_XOROUT:02X} | 0x{crc.CRC8_CHECK:02X} |") in doc
    assert f"now `0x{params.PROTOCOL_VERSION:02X}`" in doc
    assert f"`ID_REGMAP_VERSION`, now 0x{regmap.REGMAP_VERSION:04X}" in doc
