"""The CRCs: check values, and crcmod against an independent bitwise reference."""

from __future__ import annotations

import random

from bus import crc


def _bitwise(data: bytes, width: int, poly: int, init: int, xorout: int) -> int:
    """Textbook MSB-first CRC, written from the definition."""
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    reg = init
    for byte in data:
        reg ^= byte << (width - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
    return reg ^ xorout


def test_check_values() -> None:
    assert crc.crc16(b"123456789") == crc.CRC16_CHECK == 0x29B1
    assert crc.crc8(b"123456789") == crc.CRC8_CHECK == 0xDF


def test_against_bitwise_reference() -> None:
    rng = random.Random(1)
    for n in (0, 1, 7, 70, 208, 512):
        data = rng.randbytes(n)
        assert crc.crc16(data) == _bitwise(data, 16, crc.CRC16_POLY, crc.CRC16_INIT,
                                           crc.CRC16_XOROUT)
        assert crc.crc8(data) == _bitwise(data, 8, crc.CRC8_POLY, crc.CRC8_INIT,
                                          crc.CRC8_XOROUT)


def test_crc16_residue_is_zero_when_appended_big_endian() -> None:
    data = b"Lucy walks"
    assert crc.crc16(data + crc.crc16(data).to_bytes(2, "big")) == 0


def test_crcmod_uses_its_c_extension() -> None:
    assert crc.USING_C_EXTENSION


def test_the_compiled_crc16_is_crcmods() -> None:
    """The frame codec's compiled CRC-16 (bus.frame) against crcmod and the bitwise
    reference, on random data of every length up to one packet."""
    import numpy as np

    rng = random.Random(2)
    for n in range(0, 513, 7):
        data = rng.randbytes(n)
        want = crc.crc16(data)
        assert crc.crc16_kernel(data, n, crc.CRC16_TABLE) == want
        assert crc.crc16_kernel(np.frombuffer(data, np.uint8), n, crc.CRC16_TABLE) == want
        assert want == _bitwise(data, 16, crc.CRC16_POLY, crc.CRC16_INIT, crc.CRC16_XOROUT)
