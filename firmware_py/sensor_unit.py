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

import numpy as np

from bus import regmap
from firmware_py.cpu import CpuClock, UnitStats
from firmware_py.dpram import DPRAM, SEQ_FRESH, read_seqlocked, write_identity
from firmware_py.faults import SensorFaults
from firmware_py.fixed import INT16_MAX, INT16_MIN, sat_u16
from firmware_py.params import SensorUnitParams

_N_CHANNELS = 4
_TM_WORDS = regmap.TM_SEQ - regmap.TM_SEQ_BEGIN + 1
_NOISE_BLOCK = 4096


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


class SensorUnit:
    """The sensor unit. Call :meth:`isr` at :meth:`next_isr_ns`."""

    def __init__(self, params: SensorUnitParams, rng: np.random.Generator, *,
                 dpram: DPRAM | None = None, first_isr_ns: int = 0) -> None:
        self.params = params
        self.unit = regmap.SENSOR_UNIT_INDEX
        self.dpram = dpram if dpram is not None else DPRAM(params.dpram)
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
        self._cy_body = c.isr_entry + _N_CHANNELS * c.sensor_channel + c.supervisor \
            + c.telemetry_pack
        self._c = c
        self._rd_ns = self.clock.ns(c.dpram_read)
        self._cy_tm = _TM_WORDS * c.dpram_write + c.isr_exit
        self._wr_ns = self.clock.ns(c.dpram_write)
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
        return self._status

    def stats(self) -> UnitStats:
        """CPU load and overruns so far (the joint-only fields are 0)."""
        return UnitStats.of(self.clock, resets=self._resets)

    def _init_firmware(self, t_ns: int, boot_ns: int | None) -> None:
        first = t_ns if boot_ns is None else t_ns + boot_ns
        self._resets += 1
        self.clock.restart(first)
        self._tick = 0
        self._tm_seq = 0
        self._overrun_count = 0
        self._last_cycles = 0
        self._last_overrun = False
        self._status = regmap.ST_RESET
        self._latched = regmap.ST_RESET
        self._last_sp_seq = self.dpram.peek(regmap.SP_SEQ)
        write_identity(self.dpram, [regmap.MAGIC_VALUE, regmap.KIND_SENSOR, self.unit,
                                    regmap.REGMAP_VERSION, self.params.fw_version & 0xFFFF],
                       t_ns, boot_ns, self._wr_ns)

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
        # Reset acknowledgement from the host (the setpoint block's flags only).
        c = self._c
        clock = self.clock
        cyc = c.isr_entry + self.faults.extra_isr_cycles
        outcome, seq, words, busy, n_read = read_seqlocked(
            self.dpram, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, 1,
            self._last_sp_seq, t_ns + clock.ns(cyc), self._rd_ns)
        cyc += n_read * c.dpram_read + c.seq_check + clock.cycles_for_ns(busy)
        if outcome == SEQ_FRESH:
            self._last_sp_seq = seq
            if words[0] & regmap.SPF_RESET_FAULTS:
                self._latched &= ~regmap.ST_RESET
        status = self._latched
        stuck = self.faults.stuck_words
        if stuck:
            fy = stuck.get(regmap.SN_FY, fy)
            fx = stuck.get(regmap.SN_FX, fx)
            cop = stuck.get(regmap.SN_COP_X, cop)
            ang = stuck.get(regmap.SN_BODY_ANGLE, ang)
        if abs(fy) * regmap.N_PER_FORCE_LSB < self.params.cop_min_fy_n \
                or not math.isfinite(pins.cop_x_m):
            cop = 0
            status |= regmap.ST_COP_INVALID
        if self._last_overrun:
            status |= regmap.ST_OVERRUN
        self._status = status
        cyc += self._cy_body - c.isr_entry
        tm_seq = (self._tm_seq + 1) & 0xFFFF
        self._tm_seq = tm_seq
        self._tick = (self._tick + 1) & 0xFFFF
        tm = [0] * _TM_WORDS
        base = regmap.TM_SEQ_BEGIN
        tm[0] = tm[-1] = tm_seq
        tm[regmap.SN_FY - base] = fy & 0xFFFF
        tm[regmap.SN_FX - base] = fx & 0xFFFF
        tm[regmap.SN_COP_X - base] = cop & 0xFFFF
        tm[regmap.SN_BODY_ANGLE - base] = ang & 0xFFFF
        tm[regmap.TM_STATUS - base] = status
        tm[regmap.TM_ISR_CYCLES - base] = sat_u16(self._last_cycles)
        tm[regmap.TM_OVERRUN_COUNT - base] = self._overrun_count
        tm[regmap.TM_TICK - base] = self._tick
        busy = self.dpram.unit_write_block(base, tm, t_ns + clock.ns(cyc), self._wr_ns)
        cyc += self._cy_tm + clock.cycles_for_ns(busy)
        if clock.isr_done(t_ns, cyc):
            self._overrun_count = sat_u16(self._overrun_count + 1)
            self._last_overrun = True
        else:
            self._last_overrun = False
        self._last_cycles = cyc
