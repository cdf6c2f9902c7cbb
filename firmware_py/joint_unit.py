"""One emulated MC68HC916Y3 joint unit: the 2 kHz ISR, cycle-timed.

The unit sees only its pins (:class:`JointPins`: the joint angle for the
encoder, the two muscles' absolute pressures for the ADC) and its DPRAM
(:mod:`bus.regmap` word map). The testbench calls :meth:`JointUnit.isr` at
:meth:`JointUnit.next_isr_ns` and applies the returned valve lines from the
returned time on.

The hardware at the ISR's start (no cycles): the converters sample both
pressures (seeded noise, the transfer of :func:`firmware_py.adc.code_of`), the
TPU counts the encoder flanks since the last ISR (:mod:`firmware_py.qdec`);
fault injection (stuck codes, glitches) acts here.

ISR sequence (each step charges the cycles of :class:`~firmware_py.params.CostTable`):

1. entry; start the QSPI queue: both pressures are sampled now, the codes are
   in receive RAM ``AdcParams.latency_ns`` later;
2. read the TPU decoder count, extend it to 32 bits, check the step's
   plausibility (ST_ENCODER_FAULT);
3. DPRAM: configuration sequence word; a new, consistent block is validated
   and applied (else ST_CONFIG_BAD);
4. DPRAM: setpoint sequence word; a new, consistent block becomes the
   setpoint in force (fresh); otherwise the last one holds (paper §3) and
   the period counts as stale;
5. wait for the QSPI (busy-poll: the wait is charged), read both codes,
   calibrate to gauge mbar, count samples at a rail (ST_SENSOR_FAULT_n);
6. supervisor: reset request, fault latching, the safe state;
7. control when running: PI (eq. 8), desired pressures (eqs. 5-6) clamped,
   bang-bang per muscle (§3.4), interlock; otherwise all valves closed;
8. write the valve port (its time is ISR start + cycles so far);
9. write the telemetry block (seqlock) and return.

Safe state: ``safe_timeout_periods`` consecutive stale periods (default 20 =
10 ms) or a latched sensor/encoder fault set ST_SAFE (latched): all valves
closed. Only a fresh setpoint carrying SPF_RESET_FAULTS clears ST_SAFE and
the latched fault bits (a persisting fault re-latches in the same ISR).
After a reset ST_RESET is set and the unit does not control until the same
reset request (its encoder count restarted, so the host must re-home).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

from bus import regmap
from bus.dpram import DPRAM, UNIT, write_block
from firmware_py.adc import NOISE_BLOCK, calibration_table, code_of_jit
from firmware_py.control import bang_bang_jit, desired_pressures_jit, pi_step_jit
from firmware_py.cpu import CpuClock, UnitStats, cycles_to_ns, isr_done, wait_cycles
from firmware_py.dpram import (
    SEQ_FRESH,
    SEQ_SAME,
    SEQ_TORN,
    read_seqlocked_into,
    write_identity,
)
from firmware_py.faults import (
    F_EXTRA_CYCLES,
    F_GLITCH,
    F_OPEN_MASK,
    F_STUCK_1,
    F_STUCK_2,
    NOT_STUCK,
    JointFaults,
)
from firmware_py.fixed import sat16_jit, sat_u16_jit
from firmware_py.params import SEQLOCK_READ_RETRIES, JointUnitParams
from firmware_py.qdec import counts_per_rad, disc_position_jit, extend_jit
from firmware_py.valves import SAFE_PORT_OF_ACTIONS
from lucy_hil.errors import ParameterError

# The block layouts this ISR relies on (address order = seqlock write order).
_SP_DATA = (regmap.SP_FLAGS, regmap.SP_THETA_DES, regmap.SP_PM_MBAR, regmap.SP_DP_MBAR)
_CFG_DATA = (regmap.CFG_KP_Q, regmap.CFG_KI_Q, regmap.CFG_BB_CLOSE_MBAR, regmap.CFG_BB_ONE_MBAR,
             regmap.CFG_BB_ALL_MBAR, regmap.CFG_SAFE_TIMEOUT_PERIODS, regmap.CFG_ENC_OFFSET,
             regmap.CFG_P_MAX_MBAR)
_TM_ORDER = (regmap.TM_SEQ_BEGIN, regmap.TM_ANGLE, regmap.TM_P1_CODE, regmap.TM_P2_CODE,
             regmap.TM_P1_MBAR, regmap.TM_P2_MBAR, regmap.TM_P1_DES_MBAR, regmap.TM_P2_DES_MBAR,
             regmap.TM_VALVES, regmap.TM_STATUS, regmap.TM_ISR_CYCLES, regmap.TM_STALE_COUNT,
             regmap.TM_OVERRUN_COUNT, regmap.TM_SEQ_ECHO, regmap.TM_TICK, regmap.TM_SEQ)
for _block in (_SP_DATA, _CFG_DATA, _TM_ORDER):
    if tuple(range(_block[0], _block[0] + len(_block))) != _block:
        raise ImportError("bus.regmap block layout changed: firmware_py.joint_unit needs update")
_N_SP = len(_SP_DATA)
_N_CFG = len(_CFG_DATA)
_N_TM = len(_TM_ORDER)

#: Latched bits that force the safe state.
_FAULTS_FORCING_SAFE = regmap.ST_SENSOR_FAULT_1 | regmap.ST_SENSOR_FAULT_2 | regmap.ST_ENCODER_FAULT
#: Latched bits a reset request clears.
_CLEARED_BY_RESET = (regmap.ST_SAFE | _FAULTS_FORCING_SAFE | regmap.ST_CONFIG_BAD
                     | regmap.ST_RESET)
#: Bits that stop the control.
_BLOCKING = regmap.ST_SAFE | regmap.ST_RESET

# regmap numbers the compiled ISR uses (plain ints: compile-time constants).
_CFG_SEQ, _CFG_SEQ_BEGIN, _CFG_FIRST = regmap.CFG_SEQ, regmap.CFG_SEQ_BEGIN, _CFG_DATA[0]
_SP_SEQ, _SP_SEQ_BEGIN, _SP_FIRST = regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, _SP_DATA[0]
_TM_FIRST = _TM_ORDER[0]
_ST_SAFE, _ST_STALE = regmap.ST_SAFE, regmap.ST_STALE
_ST_ENABLED, _ST_OVERRUN = regmap.ST_ENABLED, regmap.ST_OVERRUN
_ST_CONFIG_BAD, _ST_ENCODER_FAULT = regmap.ST_CONFIG_BAD, regmap.ST_ENCODER_FAULT
_ST_SENSOR_FAULT_1, _ST_SENSOR_FAULT_2 = regmap.ST_SENSOR_FAULT_1, regmap.ST_SENSOR_FAULT_2
_ST_PRESSURE_CLAMPED = regmap.ST_PRESSURE_CLAMPED
_SPF_ENABLE, _SPF_PI_ENABLE = regmap.SPF_ENABLE, regmap.SPF_PI_ENABLE
_SPF_RESET_FAULTS = regmap.SPF_RESET_FAULTS
_PORT_OF_ACTIONS = np.array(SAFE_PORT_OF_ACTIONS, dtype=np.int64)

# bus.regmap's sign extension, compiled from its source for the ISR kernel.
_to_int16 = nb.njit(cache=True)(regmap.to_int16)

# The unit's state: one int64 array, ``JointUnit._s``. First the firmware's RAM
# (cleared by a reset), then the emulator's statistics (kept), then the TPU
# decoder's registers (hardware, cleared by a reset), the converters' place in
# their noise block (-1: no noise), the valve lines as driven and when they last
# changed, then constants from the parameters, then the ADC calibration table
# (gauge mbar of each code).
(S_POS, S_LAST_COUNT, S_KP, S_KI, S_BB_CLOSE, S_BB_ONE, S_BB_ALL, S_TIMEOUT, S_ENC_OFFSET,
 S_P_MAX, S_LAST_CFG_SEQ, S_LAST_SP_SEQ, S_SP_FLAGS, S_SP_THETA, S_SP_PM, S_SP_DP, S_STALE,
 S_LATCHED, S_STATUS, S_RAIL1, S_RAIL2, S_INTEG, S_ACT1, S_ACT2, S_PORT, S_TICK, S_TM_SEQ,
 S_OVERRUN_COUNT, S_LAST_CYCLES, S_LAST_OVERRUN,
 S_STALE_TOTAL, S_TORN, S_SAFE_ENTRIES,
 H_TPU_COUNT, H_TPU_EDGE, H_TPU_VALID, H_NOISE_IX, H_VALVE_PINS, H_PORT_T_NS,
 K_MAX_CODE, K_RAIL_N, K_ENC_MAX_STEP, K_I_LIMIT_Q12, K_P_MAX_LIMIT, K_ADC_LATENCY_CYCLES,
 K_RD_NS, K_WR_NS, K_CY_ENTRY, K_CY_QDEC, K_CY_SEQ_SAME, K_CY_CFG_READ, K_CY_SP_READ,
 K_CY_CONFIG_APPLY, K_CY_SETPOINT_UNPACK, K_CY_ADC, K_CY_SUPERVISOR, K_CY_PI,
 K_CY_PRESSURE_BB, K_CY_PORT, K_CY_PACK, K_CY_TM_EXIT, K_SEQ_RETRIES,
 K_CAL) = range(63)
_N_FIRMWARE_RAM = S_STALE_TOTAL

# The hardware's float constants, ``JointUnit._hw``: decoder counts per rad and
# phase (qdec.disc_position), converter codes per Pa and offset (adc.code_of).
HW_CPR, HW_PHASE, HW_ADC_K, HW_ADC_B = range(4)
if NOISE_BLOCK % 2:
    raise ImportError("the joint unit draws its noise in pairs: NOISE_BLOCK must be even")


@dataclass(slots=True)
class JointPins:
    """What the chip's pins see at the ISR's sample instant (the testbench
    updates one instance in place): the joint angle driving the encoder
    disc (rad), and the two muscles' ABSOLUTE pressures at the sensors (Pa)."""

    angle_rad: float = 0.0
    p1_abs_pa: float = 101_325.0
    p2_abs_pa: float = 101_325.0


@dataclass(frozen=True, slots=True)
class JointConfig:
    """The configuration in force (from the defaults or a ``CFG_*`` block)."""

    kp_q8: int
    ki_q12: int
    bb_close_mbar: int
    bb_one_mbar: int
    bb_all_mbar: int
    safe_timeout_periods: int
    enc_offset_counts: int
    p_max_mbar: int


@dataclass(frozen=True, slots=True)
class Setpoint:
    """The setpoint block in force (the last one accepted)."""

    seq: int
    flags: int
    theta_des_counts: int
    pm_mbar: int
    dp_mbar: int


@nb.njit(cache=True)
def _apply_config(s: np.ndarray, words: np.ndarray) -> bool:
    """Validate a configuration block's data words; apply it if valid."""
    kp, ki, close, one, all_, timeout, offset, p_max = (words[0], words[1], words[2], words[3],
                                                        words[4], words[5], words[6], words[7])
    close = _to_int16(close)
    one = _to_int16(one)
    all_ = _to_int16(all_)
    p_max = _to_int16(p_max)
    if not (0 <= close <= one <= all_ and timeout >= 1 and 0 < p_max <= s[K_P_MAX_LIMIT]):
        return False
    s[S_KP] = _to_int16(kp)
    s[S_KI] = _to_int16(ki)
    s[S_BB_CLOSE] = close
    s[S_BB_ONE] = one
    s[S_BB_ALL] = all_
    s[S_TIMEOUT] = timeout
    s[S_ENC_OFFSET] = _to_int16(offset)
    s[S_P_MAX] = p_max
    return True


@nb.njit(cache=True)
def _isr_kernel(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, hw: np.ndarray,
                noise: np.ndarray, noise_ix: int, t_ns: int, angle_rad: float,
                p1_abs_pa: float, p2_abs_pa: float, glitch: int, stuck1: int, stuck2: int,
                extra_cycles: int, stuck_open_mask: int) -> tuple[int, int]:
    """One ISR (module doc) on the unit's state ``s``, its DPRAM's arrays, its
    clock's state and the hardware constants ``hw``, with the pins as sampled
    now: the hardware (converters, TPU, injected faults), then steps 1-9.

    ``noise[noise_ix]``, ``noise[noise_ix + 1]``: the two channels' input noise
    (Pa; ``noise_ix`` < 0: none). ``glitch``: spurious TPU flanks; ``stuck1``,
    ``stuck2``: codes replacing the conversions (or ``NOT_STUCK``).
    Returns ``(valve_pins, port_t_ns)``."""
    # 0. the hardware: QSPI sample-and-hold of both pressures (PressureAdc.convert),
    # the TPU count register (QuadratureDecoder.track, .glitch).
    if noise_ix >= 0:
        p1_abs_pa += noise[noise_ix]
        p2_abs_pa += noise[noise_ix + 1]
    max_code = s[K_MAX_CODE]
    code1 = code_of_jit(p1_abs_pa, hw[HW_ADC_K], hw[HW_ADC_B], max_code)
    code2 = code_of_jit(p2_abs_pa, hw[HW_ADC_K], hw[HW_ADC_B], max_code)
    if not math.isfinite(angle_rad):
        raise ValueError("encoder angle is not finite")
    edge = disc_position_jit(angle_rad, hw[HW_CPR], hw[HW_PHASE])
    count = s[H_TPU_COUNT]
    if s[H_TPU_VALID]:
        count = (count + edge - s[H_TPU_EDGE]) & 0xFFFF
    s[H_TPU_EDGE] = edge
    s[H_TPU_VALID] = 1
    if glitch:
        count = (count + glitch) & 0xFFFF
    s[H_TPU_COUNT] = count
    if stuck1 != NOT_STUCK:
        code1 = stuck1
    if stuck2 != NOT_STUCK:
        code2 = stuck2

    # 1. entry, QSPI start: both pressures were sampled now (the codes).
    cyc = s[K_CY_ENTRY] + extra_cycles
    adc_ready = cyc + s[K_ADC_LATENCY_CYCLES]

    # 2. TPU decoder: extend, plausibility.
    pos, step = extend_jit(s[S_POS], s[S_LAST_COUNT], count)
    s[S_POS] = pos
    s[S_LAST_COUNT] = count
    max_step = s[K_ENC_MAX_STEP]
    new_faults = _ST_ENCODER_FAULT if step > max_step or step < -max_step else 0
    cyc += s[K_CY_QDEC]

    # 3. configuration block (seqlock: SEQ, data, SEQ_BEGIN).
    words = np.empty(_N_CFG, dtype=np.int64)
    outcome, seq, busy, n_read = read_seqlocked_into(
        mem, _CFG_SEQ, _CFG_SEQ_BEGIN, _CFG_FIRST, _N_CFG, s[S_LAST_CFG_SEQ],
        t_ns + cycles_to_ns(clk, cyc), s[K_RD_NS], words, s[K_SEQ_RETRIES])
    cyc += (s[K_CY_SEQ_SAME] if outcome == SEQ_SAME
            else s[K_CY_CFG_READ] * ((n_read + _N_CFG + 1) // (_N_CFG + 2)))
    if busy:
        cyc += wait_cycles(clk, busy)
    if outcome == SEQ_FRESH:
        s[S_LAST_CFG_SEQ] = seq
        cyc += s[K_CY_CONFIG_APPLY]
        if _apply_config(s, words):
            s[S_LATCHED] &= ~_ST_CONFIG_BAD
        else:
            new_faults |= _ST_CONFIG_BAD

    # 4. setpoint block: fresh, or hold the last one (paper §3).
    outcome, seq, busy, n_read = read_seqlocked_into(
        mem, _SP_SEQ, _SP_SEQ_BEGIN, _SP_FIRST, _N_SP, s[S_LAST_SP_SEQ],
        t_ns + cycles_to_ns(clk, cyc), s[K_RD_NS], words, s[K_SEQ_RETRIES])
    cyc += (s[K_CY_SEQ_SAME] if outcome == SEQ_SAME
            else s[K_CY_SP_READ] * ((n_read + _N_SP + 1) // (_N_SP + 2)))
    if busy:
        cyc += wait_cycles(clk, busy)
    fresh = outcome == SEQ_FRESH
    if fresh:
        s[S_LAST_SP_SEQ] = seq
        s[S_SP_FLAGS] = words[0]
        s[S_SP_THETA] = _to_int16(words[1])
        s[S_SP_PM] = _to_int16(words[2])
        s[S_SP_DP] = _to_int16(words[3])
        cyc += s[K_CY_SETPOINT_UNPACK]
        s[S_STALE] = 0
    else:
        if outcome == SEQ_TORN:
            s[S_TORN] += 1
        if s[S_STALE] < 0xFFFF:
            s[S_STALE] += 1
        s[S_STALE_TOTAL] += 1
    stale = s[S_STALE]
    flags = s[S_SP_FLAGS]

    # 5. pressures: wait for the QSPI (busy-poll), read, calibrate, rail check.
    if cyc < adc_ready:
        cyc = adc_ready
    cyc += s[K_CY_ADC]
    if not (0 <= code1 <= max_code and 0 <= code2 <= max_code):
        raise IndexError("ADC code outside 0..max_code")
    s[S_RAIL1] = s[S_RAIL1] + 1 if code1 == 0 or code1 == max_code else 0
    s[S_RAIL2] = s[S_RAIL2] + 1 if code2 == 0 or code2 == max_code else 0
    if s[S_RAIL1] >= s[K_RAIL_N]:
        new_faults |= _ST_SENSOR_FAULT_1
    if s[S_RAIL2] >= s[K_RAIL_N]:
        new_faults |= _ST_SENSOR_FAULT_2
    p1 = s[K_CAL + code1]
    p2 = s[K_CAL + code2]

    # 6. supervisor: reset request, latching, safe state.
    latched = s[S_LATCHED]
    if fresh and flags & _SPF_RESET_FAULTS:
        latched &= ~_CLEARED_BY_RESET
    latched |= new_faults
    if (stale >= s[S_TIMEOUT] or latched & _FAULTS_FORCING_SAFE) and not latched & _ST_SAFE:
        latched |= _ST_SAFE
        s[S_SAFE_ENTRIES] += 1
    s[S_LATCHED] = latched
    cyc += s[K_CY_SUPERVISOR]
    angle = sat16_jit(pos - s[S_ENC_OFFSET])

    # 7. control: PI (eq. 8), eqs. 5-6, bang-bang (§3.4), interlock.
    status = latched
    if flags & _SPF_ENABLE and not latched & _BLOCKING:
        status |= _ST_ENABLED
        if flags & _SPF_PI_ENABLE:
            dp_pi, integ = pi_step_jit(sat16_jit(angle - s[S_SP_THETA]), s[S_INTEG], s[S_KP],
                                       s[S_KI], s[K_I_LIMIT_Q12])
            s[S_INTEG] = integ
            cyc += s[K_CY_PI]
        else:
            dp_pi = 0
            s[S_INTEG] = 0
        p1_des, p2_des, clamped = desired_pressures_jit(s[S_SP_PM], s[S_SP_DP], dp_pi, s[S_P_MAX])
        if clamped:
            status |= _ST_PRESSURE_CLAMPED
        close, one, all_ = s[S_BB_CLOSE], s[S_BB_ONE], s[S_BB_ALL]
        a1 = bang_bang_jit(sat16_jit(p1_des - p1), s[S_ACT1], close, one, all_)
        a2 = bang_bang_jit(sat16_jit(p2_des - p2), s[S_ACT2], close, one, all_)
        s[S_ACT1] = a1
        s[S_ACT2] = a2
        port = _PORT_OF_ACTIONS[5 * (a1 + 2) + (a2 + 2)]  # interlock(port_value(a1, a2))
        cyc += s[K_CY_PRESSURE_BB]
    else:
        p1_des = p2_des = 0
        s[S_INTEG] = 0
        s[S_ACT1] = 0
        s[S_ACT2] = 0
        port = 0
    if not fresh:
        status |= _ST_STALE
    if s[S_LAST_OVERRUN]:
        status |= _ST_OVERRUN
    s[S_STATUS] = status

    # 8. valve port.
    cyc += s[K_CY_PORT]
    s[S_PORT] = port
    port_t = t_ns + cycles_to_ns(clk, cyc)
    valve_pins = port | stuck_open_mask

    # 9. telemetry (seqlock: SEQ_BEGIN first, data, SEQ last = address order).
    cyc += s[K_CY_PACK]
    tm_seq = (s[S_TM_SEQ] + 1) & 0xFFFF
    s[S_TM_SEQ] = tm_seq
    tick = (s[S_TICK] + 1) & 0xFFFF
    s[S_TICK] = tick
    tm = np.empty(_N_TM, dtype=np.int64)
    tm[0] = tm_seq
    tm[1] = angle & 0xFFFF
    tm[2] = code1
    tm[3] = code2
    tm[4] = p1 & 0xFFFF
    tm[5] = p2 & 0xFFFF
    tm[6] = p1_des
    tm[7] = p2_des
    tm[8] = port
    tm[9] = status
    tm[10] = sat_u16_jit(s[S_LAST_CYCLES])
    tm[11] = stale
    tm[12] = s[S_OVERRUN_COUNT]
    tm[13] = s[S_LAST_SP_SEQ]
    tm[14] = tick
    tm[15] = tm_seq
    busy = write_block(mem, UNIT, _TM_FIRST, tm, t_ns + cycles_to_ns(clk, cyc), s[K_WR_NS])
    cyc += s[K_CY_TM_EXIT]
    if busy:
        cyc += wait_cycles(clk, busy)

    # Budget.
    if isr_done(clk, t_ns, cyc):
        s[S_OVERRUN_COUNT] = sat_u16_jit(s[S_OVERRUN_COUNT] + 1)
        s[S_LAST_OVERRUN] = 1
    else:
        s[S_LAST_OVERRUN] = 0
    s[S_LAST_CYCLES] = cyc
    return valve_pins, port_t


@nb.njit(cache=True)
def isr_step(s: np.ndarray, mem: np.ndarray, clk: np.ndarray, hw: np.ndarray,
             noise: np.ndarray, faults: np.ndarray, t_ns: int, angle_rad: float,
             p1_abs_pa: float, p2_abs_pa: float) -> tuple[int, int]:
    """One ISR of the unit whose arrays these are (:meth:`JointUnit.isr`), its
    faults (``firmware_py.faults.F_*``: the one-shot glitch cleared here) and its
    noise block (the caller draws a new one when the unit's place in it,
    ``s[H_NOISE_IX]``, reached its end). The valve lines and their time are kept in
    ``s`` and returned: ``(valve_pins, port_t_ns)``."""
    glitch = faults[F_GLITCH]
    faults[F_GLITCH] = 0
    ix = s[H_NOISE_IX]
    if ix >= 0:
        s[H_NOISE_IX] = ix + 2
    valve_pins, port_t = _isr_kernel(s, mem, clk, hw, noise, ix, t_ns, angle_rad, p1_abs_pa,
                                     p2_abs_pa, glitch, faults[F_STUCK_1], faults[F_STUCK_2],
                                     faults[F_EXTRA_CYCLES], faults[F_OPEN_MASK])
    s[H_VALVE_PINS] = valve_pins
    s[H_PORT_T_NS] = port_t
    return valve_pins, port_t


class JointUnit:
    """One joint unit. Construct, then call :meth:`isr` at :meth:`next_isr_ns`.

    Each ISR is one compiled call (:func:`_isr_kernel`) on the unit's state
    array, its DPRAM's arrays and its clock's state: the hardware (the ADC of
    :class:`firmware_py.adc.PressureAdc`, the TPU of
    :class:`firmware_py.qdec.QuadratureDecoder`, with the same noise stream and
    count register) and the firmware, with arithmetic that is the Python
    functions' of :mod:`firmware_py.adc`, :mod:`firmware_py.control`,
    :mod:`firmware_py.qdec` and :mod:`firmware_py.fixed`, compiled from the same
    source. Only the noise stream's blocks are drawn here, in Python.

    The unit's arrays (state, DPRAM, clock, hardware constants, noise block, faults)
    can move into rows of larger ones (:meth:`adopt`): the robot core
    (:mod:`hil_tests.core`) runs the ISRs of all six units in one compiled call.
    """

    __slots__ = ("_clk", "_faults", "_hw", "_mem", "_noise", "_resets", "_rng", "_s", "_sigma",
                 "clock", "dpram", "on_restart", "params", "unit")

    def __init__(self, params: JointUnitParams, unit: int, rng: np.random.Generator, *,
                 dpram: DPRAM | None = None, first_isr_ns: int = 0) -> None:
        """``unit``: bus index 0..5; ``rng``: this unit's seeded generator (the
        pressure noise); ``dpram``: the RAM shared with the bus (a new one by
        default); ``first_isr_ns``: the unit's phase, the time of its first ISR
        after power-on."""
        if not 0 <= unit < regmap.N_JOINT_UNITS:
            raise ParameterError(f"joint unit index must be 0..{regmap.N_JOINT_UNITS - 1}")
        self.params = params
        self.unit = unit
        self.dpram = dpram if dpram is not None else DPRAM(params.dpram)
        if self.dpram.n_words < regmap.UNIT_WINDOW_WORDS:
            raise ParameterError(f"a joint unit needs a {regmap.UNIT_WINDOW_WORDS}-word DPRAM")
        self._faults = JointFaults()
        self.clock = CpuClock(params.cpu, first_isr_ns)
        adc, enc = params.adc, params.encoder
        self._hw = np.array([counts_per_rad(enc), enc.phase_counts, adc.codes_per_pa,
                             adc.offset_codes], dtype=np.float64)
        # The converters' noise stream (PressureAdc's): blocks of NOISE_BLOCK draws
        # scaled to Pa, two per ISR (channel 1, channel 2); index -1: no noise.
        self._rng = rng
        self._sigma = adc.noise_sigma_pa
        self._noise = np.zeros(NOISE_BLOCK)
        self._mem = self.dpram.mem
        self._clk = self.clock.state
        cal = calibration_table(params.calibration, params.adc.max_code)
        s = np.zeros(K_CAL + len(cal), dtype=np.int64)
        s[K_CAL:] = cal
        clock = self.clock
        c = params.cost
        s[K_MAX_CODE] = params.adc.max_code
        s[K_RAIL_N] = params.adc.rail_fault_samples
        s[K_ENC_MAX_STEP] = params.encoder.max_step_counts
        s[K_I_LIMIT_Q12] = params.control.pi_i_limit_mbar << 12
        s[K_P_MAX_LIMIT] = params.control.p_max_limit_mbar
        s[K_ADC_LATENCY_CYCLES] = clock.cycles_for_ns(params.adc.latency_ns)
        s[K_RD_NS] = clock.ns(c.dpram_read)
        s[K_WR_NS] = clock.ns(c.dpram_write)
        # Cycle costs of the ISR's straight-line segments (see _isr_kernel).
        s[K_CY_ENTRY] = c.isr_entry + c.qspi_start
        s[K_CY_QDEC] = c.qdec_read + c.enc_check
        s[K_CY_SEQ_SAME] = c.dpram_read + c.seq_check  # SEQ read, nothing new
        s[K_CY_CFG_READ] = (_N_CFG + 2) * c.dpram_read + 2 * c.seq_check  # SEQ, data, BEGIN
        s[K_CY_SP_READ] = (_N_SP + 2) * c.dpram_read + 2 * c.seq_check
        s[K_CY_CONFIG_APPLY] = c.config_apply
        s[K_CY_SETPOINT_UNPACK] = c.setpoint_unpack
        s[K_CY_ADC] = 2 * (c.qspi_read + c.adc_scale)
        s[K_CY_SUPERVISOR] = c.supervisor
        s[K_CY_PI] = c.pi_step
        s[K_CY_PRESSURE_BB] = c.pressure_des + 2 * c.bang_bang + c.interlock
        s[K_CY_PORT] = c.port_write
        s[K_CY_PACK] = c.telemetry_pack
        s[K_CY_TM_EXIT] = _N_TM * c.dpram_write + c.isr_exit
        s[K_SEQ_RETRIES] = SEQLOCK_READ_RETRIES
        s[H_NOISE_IX] = NOISE_BLOCK if self._sigma else -1  # the first ISR draws a block
        s[H_PORT_T_NS] = first_isr_ns
        self._s = s
        #: Called (no arguments) when a reset restarts the unit's clock.
        self.on_restart: Callable[[], None] | None = None
        # Emulator statistics (survive resets).
        self._resets = -1
        self._init_firmware(first_isr_ns, boot_ns=None)

    # --- public interface -----------------------------------------------------------
    @property
    def faults(self) -> JointFaults:
        """The unit's hardware faults (set its fields; the compiled ISR reads them)."""
        return self._faults

    @property
    def valve_pins(self) -> int:
        """The valve lines as driven (firmware port | stuck-open faults)."""
        return int(self._s[H_VALVE_PINS])

    @property
    def port_t_ns(self) -> int:
        """The virtual time the valve lines last changed."""
        return int(self._s[H_PORT_T_NS])

    def next_isr_ns(self) -> int:
        """Virtual time of the next periodic interrupt's service."""
        return self.clock.next_isr_ns

    def reset(self, t_ns: int) -> None:
        """Hardware reset at ``t_ns``: the port lines drop (valves close), firmware
        RAM and the TPU count clear, the DPRAM keeps its contents; the first ISR
        follows ``CpuParams.boot_ns`` later, with ST_RESET set."""
        self._s[H_VALVE_PINS] = self.faults.valve_stuck_open_mask
        self._s[H_PORT_T_NS] = t_ns
        self._init_firmware(t_ns, boot_ns=self.params.cpu.boot_ns)
        if self.on_restart is not None:
            self.on_restart()

    @property
    def port(self) -> int:
        """The firmware's valve port register (what it commanded)."""
        return int(self._s[S_PORT])

    @property
    def config(self) -> JointConfig:
        """The configuration in force."""
        s = self._s
        return JointConfig(*(int(s[i]) for i in (S_KP, S_KI, S_BB_CLOSE, S_BB_ONE, S_BB_ALL,
                                                 S_TIMEOUT, S_ENC_OFFSET, S_P_MAX)))

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint in force (held while no fresh one arrives)."""
        s = self._s
        return Setpoint(*(int(s[i]) for i in (S_LAST_SP_SEQ, S_SP_FLAGS, S_SP_THETA, S_SP_PM,
                                              S_SP_DP)))

    @property
    def status(self) -> int:
        """The status word of the last telemetry (ST_* bits)."""
        return int(self._s[S_STATUS])

    def status_word_at(self) -> tuple[np.ndarray, int]:
        """Where :attr:`status` lives: ``(array, index)``, the unit's state array (int64,
        kept in place for the unit's life) and the word's index in it (a recorder reads
        it in compiled code: ``hil_tests.recording.UnitSignals``)."""
        return self._s, S_STATUS

    @property
    def tpu_count(self) -> int:
        """The TPU decoder's 16-bit position-count register (hardware)."""
        return int(self._s[H_TPU_COUNT])

    @property
    def position_counts(self) -> int:
        """The firmware's 32-bit extended encoder position (counts since reset)."""
        return int(self._s[S_POS])

    def stats(self) -> UnitStats:
        """CPU load, overruns, stale and fault counts so far."""
        s = self._s
        return UnitStats.of(self.clock, stale_periods=int(s[S_STALE_TOTAL]),
                            stale_now=int(s[S_STALE]), torn_rejects=int(s[S_TORN]),
                            safe_entries=int(s[S_SAFE_ENTRIES]), resets=self._resets)

    # --- firmware start-up ----------------------------------------------------------
    def _init_firmware(self, t_ns: int, boot_ns: int | None) -> None:
        first = t_ns if boot_ns is None else t_ns + boot_ns
        self._resets += 1
        self.clock.restart(first)
        s = self._s
        s[:_N_FIRMWARE_RAM] = 0
        # TPU reset: the count clears; the next ISR only learns the disc's position.
        s[H_TPU_COUNT] = s[H_TPU_EDGE] = s[H_TPU_VALID] = 0
        ctl = self.params.control
        s[S_KP] = ctl.kp_q8
        s[S_KI] = ctl.ki_q12
        s[S_BB_CLOSE] = ctl.bb_close_mbar
        s[S_BB_ONE] = ctl.bb_one_mbar
        s[S_BB_ALL] = ctl.bb_all_mbar
        s[S_TIMEOUT] = ctl.safe_timeout_periods
        s[S_ENC_OFFSET] = ctl.enc_offset_counts
        s[S_P_MAX] = ctl.p_max_mbar
        dp = self.dpram
        # Blocks already in the DPRAM predate this reset: only newer ones count.
        s[S_LAST_CFG_SEQ] = dp.peek(regmap.CFG_SEQ)
        s[S_LAST_SP_SEQ] = dp.peek(regmap.SP_SEQ)
        s[S_LATCHED] = regmap.ST_RESET
        s[S_STATUS] = regmap.ST_RESET
        identity = [regmap.MAGIC_VALUE, regmap.KIND_JOINT, self.unit, regmap.REGMAP_VERSION,
                    self.params.fw_version & 0xFFFF]
        write_identity(dp, identity, t_ns, boot_ns, int(s[K_WR_NS]))

    # --- the periodic interrupt -----------------------------------------------------
    def isr(self, t_ns: int, pins: JointPins) -> tuple[int, int]:
        """Run one ISR starting at ``t_ns`` with ``pins`` as sampled now.

        Returns ``(valve_pins, port_t_ns)``: the 12 valve lines (regmap layout;
        the firmware's port OR'ed with stuck-open faults) and the virtual time
        the port was written.
        """
        if self._s[H_NOISE_IX] == NOISE_BLOCK:
            self.draw_noise()
        return isr_step(self._s, self._mem, self._clk, self._hw, self._noise,  # type: ignore[no-any-return]
                        self.faults.array, t_ns, pins.angle_rad, pins.p1_abs_pa, pins.p2_abs_pa)

    # --- the arrays -------------------------------------------------------------------
    @property
    def needs_noise(self) -> bool:
        """Whether the next ISR starts a new noise block (:meth:`draw_noise` first)."""
        return bool(self._s[H_NOISE_IX] == NOISE_BLOCK)

    def draw_noise(self) -> None:
        """The converters' next block of noise (``NOISE_BLOCK`` draws scaled to Pa, two
        per ISR: channel 1, channel 2), drawn into the unit's noise array."""
        self._rng.standard_normal(out=self._noise)
        self._noise *= self._sigma
        self._s[H_NOISE_IX] = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
        """The unit's state, DPRAM, clock, hardware constants, noise block and faults
        (the arguments of :func:`isr_step`), as :meth:`adopt` takes them."""
        return self._s, self._mem, self._clk, self._hw, self._noise, self.faults.array

    def adopt(self, s: np.ndarray, mem: np.ndarray, clk: np.ndarray, hw: np.ndarray,
              noise: np.ndarray, faults: np.ndarray) -> None:
        """Move the unit's arrays (:meth:`arrays`) into the given ones, of the same shapes
        (rows of the robot core's): their contents copied, every holder rebound (the
        DPRAM chip, the clock, the faults). Call it before anyone else holds them (the
        parallel bus)."""
        for new, old in zip((s, mem, clk, hw, noise, faults), self.arrays(), strict=True):
            if new.shape != old.shape or new.dtype != old.dtype:
                raise ParameterError(f"adopt: an array of shape {old.shape} ({old.dtype}) "
                                     f"cannot move into {new.shape} ({new.dtype})")
            new[...] = old
        self._s, self._mem, self._clk, self._hw, self._noise = s, mem, clk, hw, noise
        self.dpram.mem = mem
        self.clock.state = clk
        self.faults.array = faults
