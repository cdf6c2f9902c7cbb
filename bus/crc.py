"""The CRCs of the wire protocol, built with crcmod (its C extension when present).

Named in the Rocksoft/Williams model (poly, init, reflect in/out, xor-out), with
the standard check value over ``b"123456789"``:

* :func:`crc16` — **CRC-16/CCITT-FALSE** (also CRC-16/IBM-3740): poly 0x1021,
  init 0xFFFF, not reflected, xor-out 0x0000, check 0x29B1. Protects every FX2
  and serial frame; sent big-endian (MSB first) after the covered bytes, so the
  CRC over frame + CRC is 0 — the check the FX2 firmware runs. Hamming distance
  4 up to 32 751 bits: any 3 bit errors in our largest frame (208 B) are caught,
  all odd-weight errors (the polynomial has the factor x + 1) and all bursts up
  to 16 bits.
* :func:`crc8` — **CRC-8/AUTOSAR** (AUTOSAR E2E CRC8H2F): poly 0x2F, init 0xFF,
  not reflected, xor-out 0xFF, check 0xDF. End-to-end CRC of each classic CAN
  frame (8 bytes), HD 4 up to 119 bits.

CAN FD frames use :func:`crc16` as their end-to-end CRC (AUTOSAR E2E profile 5
uses the same polynomial); the CAN controller's own CRC-15/17/21 protects the
wire in addition.

crcmod's ``initCrc`` argument is the register's initial value XOR the xor-out
(crcmod's convention), hence the values below.
"""

from __future__ import annotations

from collections.abc import Callable

import crcmod
import numba as nb
import numpy as np
from numpy.typing import NDArray

try:  # crcmod picks its C extension itself when it is built; say whether it did
    import crcmod._crcfunext  # noqa: F401

    _HAVE_EXT = True
except ImportError:  # pragma: no cover - depends on the installation
    _HAVE_EXT = False

#: CRC-16/CCITT-FALSE.
CRC16_POLY = 0x1021
CRC16_INIT = 0xFFFF
CRC16_XOROUT = 0x0000
CRC16_REFLECT = False
CRC16_CHECK = 0x29B1

#: CRC-8/AUTOSAR.
CRC8_POLY = 0x2F
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
CRC8_REFLECT = False
CRC8_CHECK = 0xDF

#: True when crcmod runs its C extension (the fast path the bench relies on).
USING_C_EXTENSION: bool = _HAVE_EXT

crc16: Callable[[bytes], int] = crcmod.mkCrcFun(
    0x10000 | CRC16_POLY, initCrc=CRC16_INIT ^ CRC16_XOROUT, rev=CRC16_REFLECT,
    xorOut=CRC16_XOROUT)
"""CRC-16/CCITT-FALSE of a bytes-like object."""

#: CRC-16/CCITT-FALSE's byte table (crcmod's), for :func:`crc16_kernel`.
CRC16_TABLE: NDArray[np.int64] = np.array(crcmod.Crc(
    0x10000 | CRC16_POLY, initCrc=CRC16_INIT ^ CRC16_XOROUT, rev=CRC16_REFLECT,
    xorOut=CRC16_XOROUT).table, np.int64)


@nb.njit(cache=True)
def crc16_kernel(buf: NDArray[np.uint8] | bytes, n: int, table: NDArray[np.int64]) -> int:
    """:func:`crc16` of ``buf[:n]`` in compiled code (the frame codec's, bus.frame),
    ``table`` :data:`CRC16_TABLE` (MSB first: CRC-16/CCITT-FALSE is not reflected)."""
    crc = CRC16_INIT
    for i in range(n):
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ buf[i]) & 0xFF]
    return crc ^ CRC16_XOROUT


crc8: Callable[[bytes], int] = crcmod.mkCrcFun(
    0x100 | CRC8_POLY, initCrc=CRC8_INIT ^ CRC8_XOROUT, rev=CRC8_REFLECT, xorOut=CRC8_XOROUT)
"""CRC-8/AUTOSAR of a bytes-like object."""
