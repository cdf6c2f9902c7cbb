"""Lucy's seventh controller: ground force, centre of pressure, body angle, each foot's force.

Same CPU16, same 2 kHz periodic interrupt and cycle budget, same DPRAM
class as the joint units (bus index 6, ``bus.regmap.SENSOR_UNIT_INDEX``). Each
ISR samples its four channels (:class:`SensorPins`), quantises them to the
register LSBs of :mod:`bus.regmap` (0.1 N, 0.1 mm, 1e-4 rad, int16 with
saturation, seeded Gaussian noise) and writes its telemetry block with the
same seqlock as a joint unit: ``TM_SEQ_BEGIN``, ``SN_FY``, ``SN_FX``,
``SN_COP_X``, ``SN_BODY_ANGLE``, ``SN_FY_LEFT``, ``SN_FY_RIGHT`` (word map 1.1:
each foot's vertical ground force), zeros up to ``TM_VALVES``, ``TM_STATUS``,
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
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

from bus import regmap
from bus.dpram import DPRAM, UNIT, write_block
from firmware_py.cpu import CpuClock, UnitStats, cycles_to_ns, isr_done, wait_cycles
from firmware_py.dpram import SEQ_FRESH, read_seqlocked_into, write_identity
from firmware_py.faults import SensorFaults
from firmware_py.fixed import INT16_MAX, INT16_MIN, sat_u16_jit
from firmware_py.params import SEQLOCK_READ_RETRIES, SensorUnitParams
from lucy_hil.errors import ParameterError

_N_CHANNELS = 6
_TM_WORDS = regmap.TM_SEQ - regmap.TM_SEQ_BEGIN + 1
_NOISE_BLOCK = 4096
#: Register of each channel, in sampling order (the noise stream's order too).
_CHANNEL_REGS = (regmap.SN_FY, regmap.SN_FX, regmap.SN_COP_X, regmap.SN_BODY_ANGLE,
                 regmap.SN_FY_LEFT, regmap.SN_FY_RIGHT)
_N_PER_FORCE_LSB, _M_PER_COP_LSB = regmap.N_PER_FORCE_LSB, regmap.M_PER_COP_LSB
_RAD_PER_BODY_ANGLE_LSB = regmap.RAD_PER_BODY_ANGLE_LSB

# Word indices inside the telemetry block, and regmap numbers for the kernel.
_TM_BASE = regmap.TM_SEQ_BEGIN
_I_FY, _I_FX = regmap.SN_FY - _TM_BASE, regmap.SN_FX - _TM_BASE
_I_COP, _I_ANGLE = regmap.SN_COP_X - _TM_BASE, regmap.SN_BODY_ANGLE - _TM_BASE
_I_FEET = regmap.SN_FY_LEFT - _TM_BASE  # SN_FY_LEFT, SN_FY_RIGHT
assert regmap.SN_FY_RIGHT == regmap.SN_FY_LEFT + 1
_I_STATUS, _I_CYCLES = regmap.TM_STATUS - _TM_BASE, regmap.TM_ISR_CYCLES - _TM_BASE
_I_OVERRUNS, _I_TICK = regmap.TM_OVERRUN_COUNT - _TM_BASE, regmap.TM_TICK - _TM_BASE
_SP_SEQ, _SP_SEQ_BEGIN, _SP_FLAGS = regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS
_SPF_RESET_FAULTS, _ST_RESET = regmap.SPF_RESET_FAULTS, regmap.ST_RESET
_ST_COP_INVALID, _ST_OVERRUN = regmap.ST_COP_INVALID, regmap.ST_OVERRUN

# The unit's state, ``SensorUnit._s`` (int64): firmware RAM, then constants.
(S_TICK, S_TM_SEQ, S_OVERRUN_COUNT, S_LAST_CYCLES, S_LAST_OVERRUN, S_STATUS, S_LATCHED,
 S_LAST_SP_SEQ, K_CY_ENTRY, K_CY_READ, K_CY_SEQ_CHECK, K_CY_BODY, K_CY_TM, K_RD_NS,
 K_WR_NS, K_SEQ_RETRIES) = range(16)
_N_FIRMWARE_RAM = K_CY_ENTRY

# The unit's hardware side, ``SensorUnit._io`` (int64): its place in the noise
# buffer and the end of the draws there, the draws per ISR, the stuck channels
# (bit c: channel c) and their codes, the extra ISR cycles (the faults').
IO_NOISE_IX, IO_NOISE_END, IO_DRAWS, IO_STUCK_MASK, IO_EXTRA_CYCLES, IO_STUCK = range(6)
IO_WIDTH = IO_STUCK + _N_CHANNELS
# Its float constants, ``SensorUnit._k``: each channel's noise sigma (LSB), then
# the least |Fy| (N) for a valid centre of pressure.
KF_SIGMA = 0
KF_COP_MIN_FY = KF_SIGMA + _N_CHANNELS
KF_WIDTH = KF_COP_MIN_FY + 1


@dataclass(slots=True)
class SensorPins:
    """What the sensor unit measures at the sample instant: the ground reaction
    force on the stance foot (N; ``fy_n`` vertical, up positive), the centre of
    pressure's x from the ankle (m; ``nan`` when undefined), the absolute
    upper-body angle (rad), and the vertical ground force on each foot (N; word map 1.1)."""

    fx_n: float = 0.0
    fy_n: float = 0.0
    cop_x_m: float = 0.0
    body_angle_rad: float = 0.0
    fy_left_n: float = 0.0
    fy_right_n: float = 0.0


def quantise(x_lsb: float) -> int:
    """A channel value in register LSBs (noise included), rounded to the nearest
    LSB (halves up) and saturated to int16; NaN (no reading) gives 0."""
    if x_lsb >= INT16_MAX:
        return INT16_MAX
    if x_lsb <= INT16_MIN:
        return INT16_MIN
    if x_lsb == x_lsb:
        return math.floor(x_lsb + 0.5)
    return 0


#: :func:`quantise` compiled (numba) from the same source, for the compiled ISR.
quantise_jit = nb.njit(cache=True)(quantise)


@nb.njit(cache=True)
def _sample_kernel(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, t_ns: int, fx_n: float,
                   fy_n: float, cop_x_m: float, body_angle_rad: float, fy_left_n: float,
                   fy_right_n: float, sigma_lsb: np.ndarray,
                   noise: np.ndarray, noise_ix: int, stuck_mask: int, stuck: np.ndarray,
                   cop_min_fy_n: float, extra_cycles: int) -> None:
    """The channels' quantisation, then the firmware's part (:func:`_isr_kernel`).

    Channel c (order Fy, Fx, CoP, body angle, left Fy, right Fy) in LSBs plus ``noise[i] *
    sigma_lsb[c]`` (the next draw of the stream, only for a channel with
    noise), :func:`quantise`; where bit c of ``stuck_mask`` is set, ``stuck[c]``
    replaces it (a stuck channel)."""
    x = np.empty(_N_CHANNELS)
    x[0] = fy_n / _N_PER_FORCE_LSB
    x[1] = fx_n / _N_PER_FORCE_LSB
    x[2] = cop_x_m / _M_PER_COP_LSB
    x[3] = body_angle_rad / _RAD_PER_BODY_ANGLE_LSB
    x[4] = fy_left_n / _N_PER_FORCE_LSB
    x[5] = fy_right_n / _N_PER_FORCE_LSB
    q = np.empty(_N_CHANNELS, dtype=np.int64)
    for c in range(_N_CHANNELS):
        v = x[c]
        if sigma_lsb[c] != 0.0:
            v += noise[noise_ix] * sigma_lsb[c]
            noise_ix += 1
        q[c] = stuck[c] if stuck_mask >> c & 1 else quantise_jit(v)
    fy = q[0]
    cop_invalid = abs(fy) * _N_PER_FORCE_LSB < cop_min_fy_n or not math.isfinite(cop_x_m)
    _isr_kernel(s, mem, clk, t_ns, fy, q[1], q[2], q[3], q[4:], cop_invalid, extra_cycles)


@nb.njit(cache=True)
def _isr_kernel(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, t_ns: int,
                fy: int, fx: int, cop: int, angle: int, feet: np.ndarray, cop_invalid: bool,
                extra_cycles: int) -> None:
    """The firmware's part of one ISR on the channel values as quantised."""
    # Reset acknowledgement from the host (the setpoint block's flags only).
    cyc = s[K_CY_ENTRY] + extra_cycles
    flags = np.empty(1, dtype=np.int64)
    outcome, seq, busy, n_read = read_seqlocked_into(
        mem, _SP_SEQ, _SP_SEQ_BEGIN, _SP_FLAGS, 1, s[S_LAST_SP_SEQ],
        t_ns + cycles_to_ns(clk, cyc), s[K_RD_NS], flags, s[K_SEQ_RETRIES])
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
    for i in range(2):
        tm[_I_FEET + i] = feet[i] & 0xFFFF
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


@nb.njit(cache=True)
def sensor_step(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, io: np.ndarray,
                k: np.ndarray, noise: np.ndarray, t_ns: int, fx_n: float, fy_n: float,
                cop_x_m: float, body_angle_rad: float, fy_left_n: float,
                fy_right_n: float) -> None:
    """One ISR of the unit whose arrays these are (:meth:`SensorUnit.isr`): the next
    draws of its noise buffer (the caller refills it first when they run past its
    end), its faults as :meth:`SensorUnit.sync_faults` left them in ``io``."""
    ix = io[IO_NOISE_IX]
    io[IO_NOISE_IX] = ix + io[IO_DRAWS]
    _sample_kernel(s, mem, clk, t_ns, fx_n, fy_n, cop_x_m, body_angle_rad, fy_left_n,
                   fy_right_n, k[KF_SIGMA:KF_SIGMA + _N_CHANNELS], noise, ix,
                   io[IO_STUCK_MASK], io[IO_STUCK:IO_STUCK + _N_CHANNELS], k[KF_COP_MIN_FY],
                   io[IO_EXTRA_CYCLES])


class SensorUnit:
    """The sensor unit. Call :meth:`isr` at :meth:`next_isr_ns`.

    Each ISR is one compiled call (:func:`_sample_kernel`): the channels'
    quantisation (noise, rounding, saturation) with the unit's noise stream,
    then the firmware's part (:func:`_isr_kernel`) on the unit's state array,
    its DPRAM's and its clock's, like a joint unit's. Only the noise stream's
    blocks are drawn here, in Python.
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
        n = params.noise
        # Noise sigma of each channel in register LSBs (Fy, Fx, CoP, body angle, then
        # the feet's Fy: the same force sensors' noise).
        force = n.force_sigma_n / regmap.N_PER_FORCE_LSB
        sigma_lsb = np.array([force, force, n.cop_sigma_m / regmap.M_PER_COP_LSB,
                                    n.body_angle_sigma_rad / regmap.RAD_PER_BODY_ANGLE_LSB,
                                    force, force])
        # The noise stream: standard normal draws in blocks of _NOISE_BLOCK, one per
        # noisy channel and ISR, in channel order, in a buffer that holds a block and
        # what is left of the last one: _noise[_io[IO_NOISE_IX]] is the next draw.
        self._noise = np.zeros(_NOISE_BLOCK + _N_CHANNELS)
        self._io = np.zeros(IO_WIDTH, dtype=np.int64)
        self._io[IO_DRAWS] = np.count_nonzero(sigma_lsb)
        self._k = np.zeros(KF_WIDTH)
        self._k[KF_SIGMA:KF_SIGMA + _N_CHANNELS] = sigma_lsb
        self._k[KF_COP_MIN_FY] = params.cop_min_fy_n
        c = params.cost
        s = np.zeros(K_SEQ_RETRIES + 1, dtype=np.int64)
        s[K_SEQ_RETRIES] = SEQLOCK_READ_RETRIES
        s[K_CY_ENTRY] = c.isr_entry
        s[K_CY_READ] = c.dpram_read
        s[K_CY_SEQ_CHECK] = c.seq_check
        s[K_CY_BODY] = _N_CHANNELS * c.sensor_channel + c.supervisor + c.telemetry_pack
        s[K_CY_TM] = _TM_WORDS * c.dpram_write + c.isr_exit
        s[K_RD_NS] = self.clock.ns(c.dpram_read)
        s[K_WR_NS] = self.clock.ns(c.dpram_write)
        self._s = s
        self._resets = -1
        #: Called (no arguments) when a reset restarts the unit's clock.
        self.on_restart: Callable[[], None] | None = None
        self._init_firmware(first_isr_ns, boot_ns=None)

    def next_isr_ns(self) -> int:
        """Virtual time of the next periodic interrupt's service."""
        return self.clock.next_isr_ns

    def reset(self, t_ns: int) -> None:
        """Hardware reset at ``t_ns`` (the DPRAM keeps its contents); the first ISR
        follows ``CpuParams.boot_ns`` later."""
        self._init_firmware(t_ns, boot_ns=self.params.cpu.boot_ns)
        if self.on_restart is not None:
            self.on_restart()

    @property
    def status(self) -> int:
        return int(self._s[S_STATUS])

    def status_word_at(self) -> tuple[np.ndarray, int]:
        """Where :attr:`status` lives: ``(array, index)``, the unit's state array (int64,
        kept in place for the unit's life) and the word's index in it (a recorder reads
        it in compiled code: ``hil_tests.recording.UnitSignals``)."""
        return self._s, S_STATUS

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

    def isr(self, t_ns: int, pins: SensorPins) -> None:
        """Sample ``pins`` and publish them; one ISR starting at ``t_ns``."""
        if self.needs_noise:
            self.draw_noise()
        self.sync_faults()
        sensor_step(self._s, self.dpram.mem, self.clock.state, self._io, self._k, self._noise,
                    t_ns, pins.fx_n, pins.fy_n, pins.cop_x_m, pins.body_angle_rad,
                    pins.fy_left_n, pins.fy_right_n)

    # --- the arrays -------------------------------------------------------------------
    @property
    def needs_noise(self) -> bool:
        """Whether the next ISR's draws run past the noise buffer (:meth:`draw_noise`)."""
        io = self._io
        return bool(io[IO_NOISE_IX] + io[IO_DRAWS] > io[IO_NOISE_END])

    def draw_noise(self) -> None:
        """The stream goes on in the next block: what is left of the buffer moves to
        its front, the next ``_NOISE_BLOCK`` draws of the generator follow it."""
        io, noise = self._io, self._noise
        rest = int(io[IO_NOISE_END] - io[IO_NOISE_IX])
        noise[:rest] = noise[io[IO_NOISE_IX]:io[IO_NOISE_END]].copy()
        self._rng.standard_normal(out=noise[rest:rest + _NOISE_BLOCK])
        io[IO_NOISE_IX] = 0
        io[IO_NOISE_END] = rest + _NOISE_BLOCK

    def sync_faults(self) -> None:
        """The faults (:attr:`faults`) into the hardware side the compiled ISR reads."""
        io = self._io
        stuck_words = self.faults.stuck_words
        mask = 0
        if stuck_words:
            for c, reg in enumerate(_CHANNEL_REGS):
                if reg in stuck_words:
                    io[IO_STUCK + c] = stuck_words[reg]
                    mask |= 1 << c
        io[IO_STUCK_MASK] = mask
        io[IO_EXTRA_CYCLES] = self.faults.extra_isr_cycles

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
        """The unit's state, DPRAM, clock, hardware side, float constants and noise
        buffer (the first arguments of :func:`sensor_step`)."""
        return self._s, self.dpram.mem, self.clock.state, self._io, self._k, self._noise
