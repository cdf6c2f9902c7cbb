"""16-bit fixed-point arithmetic as the CPU16 firmware does it.

Values are plain Python ints holding what the chip's registers hold. Every
store to a 16-bit variable goes through :func:`sat16` (saturating, as the
firmware's C helpers do: the CPU16 has no saturating add, so they test the
overflow flag). Products and sums of products are formed in the CPU16 MAC's
36-bit accumulator AM, which cannot overflow for the few int16 x int16 terms
the firmware adds, so Python's unbounded ints give bit-identical results
there. Q formats are listed in :mod:`firmware_py.params`.
"""

from __future__ import annotations

import numba as nb

INT16_MIN = -0x8000
INT16_MAX = 0x7FFF
UINT16_MAX = 0xFFFF


def sat16(x: int) -> int:
    """Saturate ``x`` to int16."""
    if x > INT16_MAX:
        return INT16_MAX
    if x < INT16_MIN:
        return INT16_MIN
    return x


def sat_u16(x: int) -> int:
    """Saturate ``x`` to uint16 (counters that must not wrap)."""
    if x > UINT16_MAX:
        return UINT16_MAX
    if x < 0:
        return 0
    return x


def clamp(x: int, lo: int, hi: int) -> int:
    """``x`` limited to ``lo..hi``."""
    if x > hi:
        return hi
    if x < lo:
        return lo
    return x


def shift_round(x: int, n: int) -> int:
    """``x / 2**n`` rounded half up (add half an LSB, arithmetic shift right)."""
    return (x + (1 << (n - 1))) >> n


# The same functions compiled (numba) from the same source, for the units'
# compiled ISRs (firmware_py.joint_unit, firmware_py.sensor_unit). There the
# values are int64, which holds everything the firmware forms (the MAC's 36 bits
# included), so the results are the Python functions'.
sat16_jit = nb.njit(cache=True)(sat16)
sat_u16_jit = nb.njit(cache=True)(sat_u16)
