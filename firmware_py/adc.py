"""Pressure measurement: CPC100 absolute sensor -> amplifier -> 12-bit serial ADC.

Hardware side (:class:`PressureAdc`): the code of one conversion is

    code = clamp(floor(codes_per_pa * (p_abs_pa + noise_pa) + offset_codes), 0, 4095)

with ``codes_per_pa = span_v * gain / full_scale_pa / vref_v * 4096`` (the
CPC100's 0-100 psi absolute range over the code with the default amplifier),
seeded Gaussian noise referred to the input (sigma 667 Pa: 3 sigma is the
paper's 20 mbar accuracy) and saturation at both rails. Noise is drawn from the
unit's own ``numpy.random.Generator`` in blocks, in a fixed order, so the same
seed gives the same codes.

Firmware side (:func:`calibration_table`): the gauge pressure in mbar of each
code, as the firmware's Q2.14 calibration computes it, precomputed for all
4096 codes (the chip would do one EMUL and a shift: the cost table charges
that; the table only spares the emulator the arithmetic).
"""

from __future__ import annotations

from collections.abc import Iterator

import numba as nb
import numpy as np

from firmware_py.fixed import sat16
from firmware_py.params import AdcParams, PressureCalibration

#: Noise samples drawn from the generator at a time (``standard_normal(NOISE_BLOCK)``).
NOISE_BLOCK = 4096


def code_of(p_abs_pa: float, codes_per_pa: float, offset_codes: float, max_code: int) -> int:
    """The converter's transfer: the code of ``p_abs_pa`` (absolute Pa, noise included),
    floor and saturated to ``0..max_code``; NaN (an open input) reads the bottom rail."""
    x = codes_per_pa * p_abs_pa + offset_codes
    if x >= max_code:
        return max_code
    if x > 0.0:
        return int(x)
    return 0


#: :func:`code_of` compiled (numba) from the same source, for the compiled joint-unit ISR.
code_of_jit = nb.njit(cache=True)(code_of)


class PressureAdc:
    """The converters of a unit's pressure channels (one noise stream)."""

    __slots__ = ("params", "max_code", "_k", "_b", "_sigma", "_rng", "_noise")

    def __init__(self, params: AdcParams, rng: np.random.Generator) -> None:
        self.params = params
        self.max_code = params.max_code
        self._k = params.codes_per_pa
        self._b = params.offset_codes
        self._sigma = params.noise_sigma_pa
        self._rng = rng
        self._noise: Iterator[float] = iter(())

    def convert(self, p_abs_pa: float) -> int:
        """One conversion of ``p_abs_pa`` (absolute, Pa), noise included."""
        if self._sigma:
            try:
                p_abs_pa += next(self._noise)
            except StopIteration:
                block = self._rng.standard_normal(NOISE_BLOCK) * self._sigma
                self._noise = iter(block.tolist())
                p_abs_pa += next(self._noise)
        return code_of(p_abs_pa, self._k, self._b, self.max_code)

    @property
    def lsb_pa(self) -> float:
        """Pressure step of one code, Pa."""
        return 1.0 / self._k


def code_to_mbar(code: int, cal: PressureCalibration) -> int:
    """Gauge mbar of ``code`` in the firmware's fixed point (see
    :class:`~firmware_py.params.PressureCalibration`), saturated to int16."""
    p_abs_mbar = ((2 * (code - cal.offset_code) + 1) * cal.scale_q14 + (1 << 14)) >> 15
    return sat16(p_abs_mbar - cal.atm_mbar)


def calibration_table(cal: PressureCalibration, max_code: int) -> tuple[int, ...]:
    """:func:`code_to_mbar` for every code 0..``max_code``."""
    return tuple(code_to_mbar(c, cal) for c in range(max_code + 1))
