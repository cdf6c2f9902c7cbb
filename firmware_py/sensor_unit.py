"""Lucy's seventh controller: ground force, centre of pressure, body angle.

Same CPU16, same 2 kHz periodic interrupt and cycle budget, same DPRAM
class as the joint units (bus index 6, ``bus.regmap.SENSOR_UNIT_INDEX``). Each
ISR samples its four channels (:class:`SensorPins`), quantises them to the
register LSBs of :mod:`bus.regmap` (0.1 N, 0.1 mm, 1e-4 rad, int16 with
saturation, seeded Gaussian noise) and writes its telemetry block with the
same seqlock as a joint unit: ``TM_SEQ_BEGIN``, ``SN_FY``, ``SN_FX``,
``SN_COP_X``, ``SN_BODY_ANGLE``, zeros up to ``TM_VALVES``, ``TM_STATUS``,
``TM_ISR_CYCLES``, ``TM_STALE_COUNT`` (0), ``TM_OVERRUN_COUNT``,
``TM_SEQ_ECHO`` (0), ``TM_TICK``, ``TM_SEQ``.

Below ``cop_min_fy_n`` of vertical force the centre of pressure is undefined
(the foot is unloaded): ``SN_COP_X`` reads 0 and ST_COP_INVALID is set.

As on a joint unit, ST_RESET stays set after a reset until the host writes a
fresh setpoint block (seqlock ``SP_SEQ_BEGIN``, ``SP_FLAGS``, ``SP_SEQ``; the
other setpoint words are ignored) with SPF_RESET_FAULTS into this window.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numba as nb
import numpy as np

from bus import regmap
from firmware_py.cpu import CpuClock, UnitStats, cycles_to_ns, isr_done, wait_cycles
from firmware_py.dpram import (
    DPRAM,
    SEQ_FRESH,
    UNIT,
    read_seqlocked_into,
    write_block,
    write_identity,
)
from firmware_py.faults import SensorFaults
from firmware_py.fixed import INT16_MAX, INT16_MIN, sat_u16_jit
from firmware_py.params import SensorUnitParams
from lucy_hil.errors import ParameterError

_N_CHANNELS = 4
_TM_WORDS = regmap.TM_SEQ - regmap.TM_SEQ_BEGIN + 1
_NOISE_BLOCK = 4096

# Word indices inside the telemetry block, and regmap numbers for the kernel.
_TM_BASE = regmap.TM_SEQ_BEGIN
_I_FY, _I_FX = regmap.SN_FY - _TM_BASE, regmap.SN_FX - _TM_BASE
_I_COP, _I_ANGLE = regmap.SN_COP_X - _TM_BASE, regmap.SN_BODY_ANGLE - _TM_BASE
_I_STATUS, _I_CYCLES = regmap.TM_STATUS - _TM_BASE, regmap.TM_ISR_CYCLES - _TM_BASE
_I_OVERRUNS, _I_TICK = regmap.TM_OVERRUN_COUNT - _TM_BASE, regmap.TM_TICK - _TM_BASE
_SP_SEQ, _SP_SEQ_BEGIN, _SP_FLAGS = regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS
_SPF_RESET_FAULTS, _ST_RESET = regmap.SPF_RESET_FAULTS, regmap.ST_RESET
_ST_COP_INVALID, _ST_OVERRUN = regmap.ST_COP_INVALID, regmap.ST_OVERRUN

# The unit's state, ``SensorUnit._s`` (int64): firmware RAM, then constants.
(S_TICK, S_TM_SEQ, S_OVERRUN_COUNT, S_LAST_CYCLES, S_LAST_OVERRUN, S_STATUS, S_LATCHED,
 S_LAST_SP_SEQ, K_CY_ENTRY, K_CY_READ, K_CY_SEQ_CHECK, K_CY_BODY, K_CY_TM, K_RD_NS,
 K_WR_NS) = range(15)
_N_FIRMWARE_RAM = K_CY_ENTRY


@dataclass(slots=True)
class SensorPins:
    """What the sensor unit measures at the sample instant: the ground reaction
    force on the stance foot (N; ``fy_n`` vertical, up positive), the centre of
    pressure's x from the ankle (m; ``nan`` when undefined) and the absolute
    upper-body angle (rad)."""

    fx_n: float = 0.0
    fy_n: float = 0.0
    cop_x_m: float = 0.0
    body_angle_rad: float = 0.0


@nb.njit(cache=True)
def _isr_kernel(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, t_ns: int,
                fy: int, fx: int, cop: int, angle: int, cop_invalid: bool,
                extra_cycles: int) -> None:
    """The firmware's part of one ISR on the channel values as quantised."""
    # Reset acknowledgement from the host (the setpoint block's flags only).
    cyc = s[K_CY_ENTRY] + extra_cycles
    flags = np.empty(1, dtype=np.int64)
    outcome, seq, busy, n_read = read_seqlocked_into(
        mem, _SP_SEQ, _SP_SEQ_BEGIN, _SP_FLAGS, 1, s[S_LAST_SP_SEQ],
        t_ns + cycles_to_ns(clk, cyc), s[K_RD_NS], flags)
    cyc += n_read * s[K_CY_READ] + s[K_CY_SEQ_CHECK] + wait_cycles(clk, busy)
    if outcome == SEQ_FRESH:
        s[S_LAST_SP_SEQ] = seq
        if flags[0] & _SPF_RESET_FAULTS:
            s[S_LATCHED] &= ~_ST_RESET
    status = s[S_LATCHED]
    if cop_invalid:
        cop = 0
        status |= _ST_COP_INVALID
    if s[S_LAST_OVERRUN]:
        status |= _ST_OVERRUN
    s[S_STATUS] = status
    cyc += s[K_CY_BODY]
    tm_seq = (s[S_TM_SEQ] + 1) & 0xFFFF
    s[S_TM_SEQ] = tm_seq
    s[S_TICK] = (s[S_TICK] + 1) & 0xFFFF
    tm = np.zeros(_TM_WORDS, dtype=np.int64)
    tm[0] = tm_seq
    tm[_TM_WORDS - 1] = tm_seq
    tm[_I_FY] = fy & 0xFFFF
    tm[_I_FX] = fx & 0xFFFF
    tm[_I_COP] = cop & 0xFFFF
    tm[_I_ANGLE] = angle & 0xFFFF
    tm[_I_STATUS] = status
    tm[_I_CYCLES] = sat_u16_jit(s[S_LAST_CYCLES])
    tm[_I_OVERRUNS] = s[S_OVERRUN_COUNT]
    tm[_I_TICK] = s[S_TICK]
    busy = write_block(mem, UNIT, _TM_BASE, tm, t_ns + cycles_to_ns(clk, cyc), s[K_WR_NS])
    cyc += s[K_CY_TM] + wait_cycles(clk, busy)
    if isr_done(clk, t_ns, cyc):
        s[S_OVERRUN_COUNT] = sat_u16_jit(s[S_OVERRUN_COUNT] + 1)
        s[S_LAST_OVERRUN] = 1
    else:
        s[S_LAST_OVERRUN] = 0
    s[S_LAST_CYCLES] = cyc


class SensorUnit:
    """The sensor unit. Call :meth:`isr` at :meth:`next_isr_ns`.

    The channels' quantisation (noise, rounding, saturation) runs here in
    Python with the unit's noise stream; the firmware's part of the ISR runs
    compiled (:func:`_isr_kernel`) on the unit's state array, its DPRAM's and
    its clock's, like a joint unit's.
    """

    def __init__(self, params: SensorUnitParams, rng: np.random.Generator, *,
                 dpram: DPRAM | None = None, first_isr_ns: int = 0) -> None:
        self.params = params
        self.unit = regmap.SENSOR_UNIT_INDEX
        self.dpram = dpram if dpram is not None else DPRAM(params.dpram)
        if self.dpram.n_words < regmap.UNIT_WINDOW_WORDS:
            raise ParameterError(f"the sensor unit needs a {regmap.UNIT_WINDOW_WORDS}-word DPRAM")
        self.faults = SensorFaults()
        self.clock = CpuClock(params.cpu, first_isr_ns)
        self._rng = rng
        self._noise: Iterator[float] = iter(())
        n = params.noise
        # Noise sigma of each channel in register LSBs (Fy, Fx, CoP, body angle).
        self._sigma_lsb = (n.force_sigma_n / regmap.N_PER_FORCE_LSB,
                           n.force_sigma_n / regmap.N_PER_FORCE_LSB,
                           n.cop_sigma_m / regmap.M_PER_COP_LSB,
                           n.body_angle_sigma_rad / regmap.RAD_PER_BODY_ANGLE_LSB)
        c = params.cost
        s = np.zeros(K_WR_NS + 1, dtype=np.int64)
        s[K_CY_ENTRY] = c.isr_entry
        s[K_CY_READ] = c.dpram_read
        s[K_CY_SEQ_CHECK] = c.seq_check
        s[K_CY_BODY] = _N_CHANNELS * c.sensor_channel + c.supervisor + c.telemetry_pack
        s[K_CY_TM] = _TM_WORDS * c.dpram_write + c.isr_exit
        s[K_RD_NS] = self.clock.ns(c.dpram_read)
        s[K_WR_NS] = self.clock.ns(c.dpram_write)
        self._s = s
        self._cop_min_fy_n = params.cop_min_fy_n
        self._resets = -1
        self._init_firmware(first_isr_ns, boot_ns=None)

    def next_isr_ns(self) -> int:
        """Virtual time of the next periodic interrupt's service."""
        return self.clock.next_isr_ns

    def reset(self, t_ns: int) -> None:
        """Hardware reset at ``t_ns`` (the DPRAM keeps its contents)."""
        self._init_firmware(t_ns, boot_ns=self.params.cpu.boot_ns)

    @property
    def status(self) -> int:
        return int(self._s[S_STATUS])

    def stats(self) -> UnitStats:
        """CPU load and overruns so far (the joint-only fields are 0)."""
        return UnitStats.of(self.clock, resets=self._resets)

    def _init_firmware(self, t_ns: int, boot_ns: int | None) -> None:
        first = t_ns if boot_ns is None else t_ns + boot_ns
        self._resets += 1
        self.clock.restart(first)
        s = self._s
        s[:_N_FIRMWARE_RAM] = 0
        s[S_STATUS] = regmap.ST_RESET
        s[S_LATCHED] = regmap.ST_RESET
        s[S_LAST_SP_SEQ] = self.dpram.peek(regmap.SP_SEQ)
        write_identity(self.dpram, [regmap.MAGIC_VALUE, regmap.KIND_SENSOR, self.unit,
                                    regmap.REGMAP_VERSION, self.params.fw_version & 0xFFFF],
                       t_ns, boot_ns, int(s[K_WR_NS]))

    def _noisy(self, x_lsb: float, sigma_lsb: float) -> int:
        """``x_lsb`` plus noise, rounded to the nearest LSB and saturated."""
        if sigma_lsb:
            try:
                x_lsb += next(self._noise) * sigma_lsb
            except StopIteration:
                self._noise = iter(self._rng.standard_normal(_NOISE_BLOCK).tolist())
                x_lsb += next(self._noise) * sigma_lsb
        if x_lsb >= INT16_MAX:
            return INT16_MAX
        if x_lsb <= INT16_MIN:
            return INT16_MIN
        if x_lsb == x_lsb:
            return math.floor(x_lsb + 0.5)
        return 0  # NaN: no reading

    def isr(self, t_ns: int, pins: SensorPins) -> None:
        """Sample ``pins`` and publish them; one ISR starting at ``t_ns``."""
        s_fy, s_fx, s_cop, s_ang = self._sigma_lsb
        fy = self._noisy(pins.fy_n / regmap.N_PER_FORCE_LSB, s_fy)
        fx = self._noisy(pins.fx_n / regmap.N_PER_FORCE_LSB, s_fx)
        cop = self._noisy(pins.cop_x_m / regmap.M_PER_COP_LSB, s_cop)
        ang = self._noisy(pins.body_angle_rad / regmap.RAD_PER_BODY_ANGLE_LSB, s_ang)
        stuck = self.faults.stuck_words
        if stuck:
            fy = stuck.get(regmap.SN_FY, fy)
            fx = stuck.get(regmap.SN_FX, fx)
            cop = stuck.get(regmap.SN_COP_X, cop)
            ang = stuck.get(regmap.SN_BODY_ANGLE, ang)
        cop_invalid = abs(fy) * regmap.N_PER_FORCE_LSB < self._cop_min_fy_n \
            or not math.isfinite(pins.cop_x_m)
        _isr_kernel(self._s, self.dpram.mem, self.clock.state, t_ns, fy, fx,
                    cop, ang, cop_invalid, self.faults.extra_isr_cycles)
