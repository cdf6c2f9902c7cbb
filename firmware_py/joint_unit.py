"""One emulated MC68HC916Y3 joint unit: the 2 kHz ISR, cycle-timed.

The unit sees only its pins (:class:`JointPins`: the joint angle for the
encoder, the two muscles' absolute pressures for the ADC) and its DPRAM
(:mod:`bus.regmap` word map). The testbench calls :meth:`JointUnit.isr` at
:meth:`JointUnit.next_isr_ns` and applies the returned valve lines from the
returned time on.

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

from dataclasses import dataclass

import numpy as np

from bus import regmap
from firmware_py.adc import PressureAdc, calibration_table
from firmware_py.control import bang_bang, desired_pressures, pi_step
from firmware_py.cpu import CpuClock, UnitStats
from firmware_py.dpram import DPRAM, SEQ_FRESH, SEQ_SAME, SEQ_TORN, read_seqlocked, write_identity
from firmware_py.faults import JointFaults
from firmware_py.fixed import sat16, sat_u16
from firmware_py.params import JointUnitParams
from firmware_py.qdec import QuadratureDecoder, extend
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
_N_SP = len(_SP_DATA)
_N_CFG = len(_CFG_DATA)
for _block in (_SP_DATA, _CFG_DATA, _TM_ORDER):
    if tuple(range(_block[0], _block[0] + len(_block))) != _block:
        raise ImportError("bus.regmap block layout changed: firmware_py.joint_unit needs update")

#: Latched bits that force the safe state.
_FAULTS_FORCING_SAFE = regmap.ST_SENSOR_FAULT_1 | regmap.ST_SENSOR_FAULT_2 | regmap.ST_ENCODER_FAULT
#: Latched bits a reset request clears.
_CLEARED_BY_RESET = (regmap.ST_SAFE | _FAULTS_FORCING_SAFE | regmap.ST_CONFIG_BAD
                     | regmap.ST_RESET)
#: Bits that stop the control.
_BLOCKING = regmap.ST_SAFE | regmap.ST_RESET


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


class JointUnit:
    """One joint unit. Construct, then call :meth:`isr` at :meth:`next_isr_ns`."""

    __slots__ = (
        "_act1", "_act2", "_adc", "_adc_latency_cycles", "_bb_all", "_bb_close", "_bb_one",
        "_convert", "_cy_adc", "_cy_cfg_read", "_cy_config_apply", "_cy_entry", "_cy_pack",
        "_cy_pi", "_cy_port", "_cy_pressure_bb", "_cy_qdec", "_cy_seq_same",
        "_cy_setpoint_unpack", "_cy_sp_read", "_cy_supervisor", "_cy_tm_exit",
        "_enc_max_step", "_enc_offset", "_i_limit_q12", "_integ", "_ki", "_kp",
        "_last_cfg_seq", "_last_count", "_last_cycles", "_last_overrun", "_last_sp_seq",
        "_latched", "_max_code", "_mbar_of_code", "_nsq", "_overrun_count", "_p_max",
        "_p_max_limit", "_port", "_pos", "_qdec", "_rail1", "_rail2", "_rail_n", "_rd_ns",
        "_resets", "_safe_entries", "_sp_dp", "_sp_flags", "_sp_pm", "_sp_theta", "_stale",
        "_stale_total", "_status", "_tick", "_timeout", "_tm_seq", "_torn", "_track", "_wr_ns",
        "clock", "dpram", "faults", "params", "port_t_ns", "unit", "valve_pins",
    )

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
        self.faults = JointFaults()
        self.clock = CpuClock(params.cpu, first_isr_ns)
        self._adc = PressureAdc(params.adc, rng)
        self._max_code = params.adc.max_code
        self._rail_n = params.adc.rail_fault_samples
        self._mbar_of_code = calibration_table(params.calibration, params.adc.max_code)
        self._qdec = QuadratureDecoder(params.encoder)
        self._enc_max_step = params.encoder.max_step_counts
        self._i_limit_q12 = params.control.pi_i_limit_mbar << 12
        self._p_max_limit = params.control.p_max_limit_mbar
        self._adc_latency_cycles = self.clock.cycles_for_ns(params.adc.latency_ns)
        c = params.cost
        clock = self.clock
        self._nsq = clock.ns_per_cycle_q32
        self._rd_ns = clock.ns(c.dpram_read)
        self._wr_ns = clock.ns(c.dpram_write)
        self._convert = self._adc.convert
        self._track = self._qdec.track
        # Cycle costs of the ISR's straight-line segments (see isr()).
        self._cy_entry = c.isr_entry + c.qspi_start
        self._cy_qdec = c.qdec_read + c.enc_check
        self._cy_seq_same = c.dpram_read + c.seq_check  # SEQ read, nothing new
        self._cy_cfg_read = (_N_CFG + 2) * c.dpram_read + 2 * c.seq_check  # SEQ, data, BEGIN
        self._cy_sp_read = (_N_SP + 2) * c.dpram_read + 2 * c.seq_check
        self._cy_config_apply = c.config_apply
        self._cy_setpoint_unpack = c.setpoint_unpack
        self._cy_adc = 2 * (c.qspi_read + c.adc_scale)
        self._cy_supervisor = c.supervisor
        self._cy_pi = c.pi_step
        self._cy_pressure_bb = c.pressure_des + 2 * c.bang_bang + c.interlock
        self._cy_port = c.port_write
        self._cy_pack = c.telemetry_pack
        self._cy_tm_exit = len(_TM_ORDER) * c.dpram_write + c.isr_exit
        # Emulator statistics (survive resets).
        self._stale_total = 0
        self._torn = 0
        self._safe_entries = 0
        self._resets = -1
        #: The valve lines as driven (firmware port | stuck-open faults) and
        #: the virtual time they last changed.
        self.valve_pins = 0
        self.port_t_ns = first_isr_ns
        self._init_firmware(first_isr_ns, boot_ns=None)

    # --- public interface -----------------------------------------------------------
    def next_isr_ns(self) -> int:
        """Virtual time of the next periodic interrupt's service."""
        return self.clock.next_isr_ns

    def reset(self, t_ns: int) -> None:
        """Hardware reset at ``t_ns``: the port lines drop (valves close), firmware
        RAM and the TPU count clear, the DPRAM keeps its contents; the first ISR
        follows ``CpuParams.boot_ns`` later, with ST_RESET set."""
        self.valve_pins = self.faults.valve_stuck_open_mask
        self.port_t_ns = t_ns
        self._init_firmware(t_ns, boot_ns=self.params.cpu.boot_ns)

    @property
    def port(self) -> int:
        """The firmware's valve port register (what it commanded)."""
        return self._port

    @property
    def config(self) -> JointConfig:
        """The configuration in force."""
        return JointConfig(self._kp, self._ki, self._bb_close, self._bb_one, self._bb_all,
                           self._timeout, self._enc_offset, self._p_max)

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint in force (held while no fresh one arrives)."""
        return Setpoint(self._last_sp_seq, self._sp_flags, self._sp_theta, self._sp_pm,
                        self._sp_dp)

    @property
    def status(self) -> int:
        """The status word of the last telemetry (ST_* bits)."""
        return self._status

    @property
    def position_counts(self) -> int:
        """The firmware's 32-bit extended encoder position (counts since reset)."""
        return self._pos

    def stats(self) -> UnitStats:
        """CPU load, overruns, stale and fault counts so far."""
        return UnitStats.of(self.clock, stale_periods=self._stale_total, stale_now=self._stale,
                            torn_rejects=self._torn, safe_entries=self._safe_entries,
                            resets=self._resets)

    # --- firmware start-up ----------------------------------------------------------
    def _init_firmware(self, t_ns: int, boot_ns: int | None) -> None:
        first = t_ns if boot_ns is None else t_ns + boot_ns
        self._resets += 1
        self.clock.restart(first)
        self._qdec.reset()
        self._pos = 0
        self._last_count = 0
        ctl = self.params.control
        self._kp = ctl.kp_q8
        self._ki = ctl.ki_q12
        self._bb_close = ctl.bb_close_mbar
        self._bb_one = ctl.bb_one_mbar
        self._bb_all = ctl.bb_all_mbar
        self._timeout = ctl.safe_timeout_periods
        self._enc_offset = ctl.enc_offset_counts
        self._p_max = ctl.p_max_mbar
        dp = self.dpram
        # Blocks already in the DPRAM predate this reset: only newer ones count.
        self._last_cfg_seq = dp.peek(regmap.CFG_SEQ)
        self._last_sp_seq = dp.peek(regmap.SP_SEQ)
        self._sp_flags = 0
        self._sp_theta = 0
        self._sp_pm = 0
        self._sp_dp = 0
        self._stale = 0
        self._latched = regmap.ST_RESET
        self._status = regmap.ST_RESET
        self._rail1 = 0
        self._rail2 = 0
        self._integ = 0
        self._act1 = 0
        self._act2 = 0
        self._port = 0
        self._tick = 0
        self._tm_seq = 0
        self._overrun_count = 0
        self._last_cycles = 0
        self._last_overrun = False
        identity = [regmap.MAGIC_VALUE, regmap.KIND_JOINT, self.unit, regmap.REGMAP_VERSION,
                    self.params.fw_version & 0xFFFF]
        write_identity(dp, identity, t_ns, boot_ns, self._wr_ns)

    # --- the periodic interrupt -----------------------------------------------------
    def isr(self, t_ns: int, pins: JointPins) -> tuple[int, int]:
        """Run one ISR starting at ``t_ns`` with ``pins`` as sampled now.

        Returns ``(valve_pins, port_t_ns)``: the 12 valve lines (regmap layout;
        the firmware's port OR'ed with stuck-open faults) and the virtual time
        the port was written.
        """
        # Hot path (12 000 calls per simulated second): constants come from the
        # per-unit fields set in __init__, state lives in locals until stored back.
        nsq = self._nsq  # t = t_ns + (cyc * nsq >> 32)
        dp = self.dpram
        faults = self.faults

        # 1. entry, QSPI start: sample-and-hold of both pressures now.
        cyc = self._cy_entry + faults.extra_isr_cycles
        convert = self._convert
        code1 = convert(pins.p1_abs_pa)
        code2 = convert(pins.p2_abs_pa)
        adc_ready = cyc + self._adc_latency_cycles

        # 2. TPU decoder: poll, extend, plausibility.
        count = self._track(pins.angle_rad)
        if faults.encoder_glitch_counts:
            qdec = self._qdec
            qdec.glitch(faults.encoder_glitch_counts)
            faults.encoder_glitch_counts = 0
            count = qdec.count
        self._pos, step = extend(self._pos, self._last_count, count)
        self._last_count = count
        max_step = self._enc_max_step
        new_faults = regmap.ST_ENCODER_FAULT if step > max_step or step < -max_step else 0
        cyc += self._cy_qdec

        # 3. configuration block (seqlock: SEQ, data, SEQ_BEGIN).
        outcome, seq, words, busy, _ = read_seqlocked(
            dp, regmap.CFG_SEQ, regmap.CFG_SEQ_BEGIN, _CFG_DATA[0], _N_CFG,
            self._last_cfg_seq, t_ns + (cyc * nsq >> 32), self._rd_ns)
        if outcome == SEQ_SAME:
            cyc += self._cy_seq_same
        else:
            cyc += self._cy_cfg_read
        if busy:
            cyc += self.clock.cycles_for_ns(busy)
        if outcome == SEQ_FRESH:
            self._last_cfg_seq = seq
            cyc += self._cy_config_apply
            if self._apply_config(words):
                self._latched &= ~regmap.ST_CONFIG_BAD
            else:
                new_faults |= regmap.ST_CONFIG_BAD

        # 4. setpoint block: fresh, or hold the last one (paper §3).
        outcome, seq, words, busy, _ = read_seqlocked(
            dp, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, _SP_DATA[0], _N_SP,
            self._last_sp_seq, t_ns + (cyc * nsq >> 32), self._rd_ns)
        if outcome == SEQ_SAME:
            cyc += self._cy_seq_same
        else:
            cyc += self._cy_sp_read
        if busy:
            cyc += self.clock.cycles_for_ns(busy)
        fresh = outcome == SEQ_FRESH
        if fresh:
            self._last_sp_seq = seq
            flags, theta, pm, dpm = words
            self._sp_flags = flags
            # int16 words, sign-extended inline (regmap.to_int16 on the hot path).
            self._sp_theta = sp_theta = theta - 0x10000 if theta & 0x8000 else theta
            self._sp_pm = pm - 0x10000 if pm & 0x8000 else pm
            self._sp_dp = dpm - 0x10000 if dpm & 0x8000 else dpm
            cyc += self._cy_setpoint_unpack
            self._stale = stale = 0
        else:
            if outcome == SEQ_TORN:
                self._torn += 1
            flags = self._sp_flags
            sp_theta = self._sp_theta
            stale = self._stale
            if stale < 0xFFFF:
                self._stale = stale = stale + 1
            self._stale_total += 1

        # 5. pressures: wait for the QSPI (busy-poll), read, calibrate, rail check.
        if cyc < adc_ready:
            cyc = adc_ready
        cyc += self._cy_adc
        stuck = faults.adc_stuck_code
        if stuck[0] is not None:
            code1 = stuck[0]
        if stuck[1] is not None:
            code2 = stuck[1]
        max_code = self._max_code
        rail_n = self._rail_n
        if code1 == 0 or code1 == max_code:
            self._rail1 = rail = self._rail1 + 1
            if rail >= rail_n:
                new_faults |= regmap.ST_SENSOR_FAULT_1
        else:
            self._rail1 = 0
        if code2 == 0 or code2 == max_code:
            self._rail2 = rail = self._rail2 + 1
            if rail >= rail_n:
                new_faults |= regmap.ST_SENSOR_FAULT_2
        else:
            self._rail2 = 0
        mbar_of_code = self._mbar_of_code
        p1 = mbar_of_code[code1]
        p2 = mbar_of_code[code2]

        # 6. supervisor: reset request, latching, safe state.
        latched = self._latched
        if fresh and flags & regmap.SPF_RESET_FAULTS:
            latched &= ~_CLEARED_BY_RESET
        latched |= new_faults
        if (stale >= self._timeout or latched & _FAULTS_FORCING_SAFE) \
                and not latched & regmap.ST_SAFE:
            latched |= regmap.ST_SAFE
            self._safe_entries += 1
        self._latched = latched
        cyc += self._cy_supervisor
        angle = sat16(self._pos - self._enc_offset)

        # 7. control: PI (eq. 8), eqs. 5-6, bang-bang (§3.4), interlock.
        status = latched
        if flags & regmap.SPF_ENABLE and not latched & _BLOCKING:
            status |= regmap.ST_ENABLED
            if flags & regmap.SPF_PI_ENABLE:
                dp_pi, self._integ = pi_step(sat16(angle - sp_theta), self._integ,
                                             self._kp, self._ki, self._i_limit_q12)
                cyc += self._cy_pi
            else:
                dp_pi = 0
                self._integ = 0
            p1_des, p2_des, clamped = desired_pressures(self._sp_pm, self._sp_dp, dp_pi,
                                                        self._p_max)
            if clamped:
                status |= regmap.ST_PRESSURE_CLAMPED
            close = self._bb_close
            one = self._bb_one
            all_ = self._bb_all
            self._act1 = a1 = bang_bang(sat16(p1_des - p1), self._act1, close, one, all_)
            self._act2 = a2 = bang_bang(sat16(p2_des - p2), self._act2, close, one, all_)
            port = SAFE_PORT_OF_ACTIONS[5 * a1 + a2 + 12]
            cyc += self._cy_pressure_bb
        else:
            p1_des = p2_des = 0
            self._integ = 0
            self._act1 = self._act2 = 0
            port = 0
        if not fresh:
            status |= regmap.ST_STALE
        if self._last_overrun:
            status |= regmap.ST_OVERRUN
        self._status = status

        # 8. valve port.
        cyc += self._cy_port
        self._port = port
        self.port_t_ns = port_t = t_ns + (cyc * nsq >> 32)
        self.valve_pins = valve_pins = port | faults.valve_stuck_open_mask

        # 9. telemetry (seqlock: SEQ_BEGIN first, data, SEQ last = address order).
        cyc += self._cy_pack
        self._tm_seq = tm_seq = (self._tm_seq + 1) & 0xFFFF
        self._tick = tick = (self._tick + 1) & 0xFFFF
        last_cycles = self._last_cycles
        busy = dp.unit_write_block(regmap.TM_SEQ_BEGIN, [
            tm_seq, angle & 0xFFFF, code1, code2, p1 & 0xFFFF, p2 & 0xFFFF,
            p1_des, p2_des, port, status,
            last_cycles if 0 <= last_cycles <= 0xFFFF else sat_u16(last_cycles),
            stale, self._overrun_count, self._last_sp_seq, tick, tm_seq,
        ], t_ns + (cyc * nsq >> 32), self._wr_ns)
        cyc += self._cy_tm_exit
        if busy:
            cyc += self.clock.cycles_for_ns(busy)

        # Budget.
        if self.clock.isr_done(t_ns, cyc):
            self._overrun_count = sat_u16(self._overrun_count + 1)
            self._last_overrun = True
        else:
            self._last_overrun = False
        self._last_cycles = cyc
        return valve_pins, port_t

    def _apply_config(self, words: list[int]) -> bool:
        """Validate a configuration block's data words; apply it if valid."""
        kp, ki, close, one, all_, timeout, offset, p_max = words
        close, one, all_, p_max = (regmap.to_int16(w) for w in (close, one, all_, p_max))
        if not (0 <= close <= one <= all_ and timeout >= 1
                and 0 < p_max <= self._p_max_limit):
            return False
        self._kp = regmap.to_int16(kp)
        self._ki = regmap.to_int16(ki)
        self._bb_close, self._bb_one, self._bb_all = close, one, all_
        self._timeout = timeout
        self._enc_offset = regmap.to_int16(offset)
        self._p_max = p_max
        return True
