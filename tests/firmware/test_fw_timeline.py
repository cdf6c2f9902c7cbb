"""The unit on the virtual clock: hold-last, stale count, the safe state at
10 ms and its recovery, torn setpoint blocks, overruns, the port time, crystal
drift, contention inside the ISR, reset, seeded runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fw_helpers import RUN, WORD_NS, Host, gauge_pa, quiet_params, step, tm
from hypothesis import given
from hypothesis import strategies as st

from bus import regmap
from firmware_py.dpram import UNIT
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import CostTable, JointUnitParams, with_overrides
from firmware_py.valves import ALL_IN, CLOSED, port_value

PERIOD = 500_000


def controlled_unit(params: JointUnitParams | None = None) -> tuple[JointUnit, Host, JointPins]:
    """A unit running: muscle 1 wants 2500 mbar and has 2400 (both inlets open),
    muscle 2 wants 1500 and has it (closed)."""
    unit = JointUnit(params or quiet_params(), 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins(0.0, gauge_pa(2400.0), gauge_pa(1500.0))
    for _ in range(5):
        host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000, dp_mbar=500)
        step(unit, pins)
    assert unit.status & regmap.ST_ENABLED
    assert unit.port == port_value(ALL_IN, CLOSED)
    return unit, host, pins


def test_hold_last_stale_count_and_safe_state_at_10_ms() -> None:
    unit, host, pins = controlled_unit()
    t_last_fresh = unit.clock.tick_ns(4)
    seq = host.sp_seq
    for k in range(1, 20):  # the host stops: 19 stale periods keep the last setpoint
        t, valves, _ = step(unit, pins)
        assert tm(unit, regmap.TM_STALE_COUNT) == k
        assert unit.status & regmap.ST_STALE
        assert not unit.status & regmap.ST_SAFE
        assert valves == port_value(ALL_IN, CLOSED)  # hold-last (paper §3)
        assert tm(unit, regmap.TM_SEQ_ECHO) == seq
        assert tm(unit, regmap.TM_P1_DES_MBAR) == 2500
    t, valves, _ = step(unit, pins)  # the 20th stale period
    assert t - t_last_fresh == 10_000_000  # 10 ms
    assert unit.status & regmap.ST_SAFE and not unit.status & regmap.ST_ENABLED
    assert valves == 0 and tm(unit, regmap.TM_VALVES) == 0
    assert unit.stats().safe_entries == 1 and unit.stats().stale_now == 20


def test_safe_state_leaves_only_with_fresh_setpoint_and_reset_flag() -> None:
    unit, host, pins = controlled_unit()
    for _ in range(25):
        step(unit, pins)
    assert unit.status & regmap.ST_SAFE
    # Fresh setpoints without SPF_RESET_FAULTS: still safe (latched), no longer stale.
    for _ in range(3):
        host.setpoint(unit.next_isr_ns() - 20_000, flags=regmap.SPF_ENABLE,
                      pm_mbar=2000, dp_mbar=500)
        _, valves, _ = step(unit, pins)
        assert unit.status & regmap.ST_SAFE and valves == 0
        assert tm(unit, regmap.TM_STALE_COUNT) == 0 and not unit.status & regmap.ST_STALE
    # The reset flag on a stale (repeated) block does nothing either.
    _, valves, _ = step(unit, pins)
    assert unit.status & regmap.ST_SAFE
    # Fresh + reset: control resumes in the same ISR.
    host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN, pm_mbar=2000, dp_mbar=500)
    _, valves, _ = step(unit, pins)
    assert not unit.status & regmap.ST_SAFE and unit.status & regmap.ST_ENABLED
    assert valves == port_value(ALL_IN, CLOSED)


def test_safe_timeout_is_configurable() -> None:
    unit, host, pins = controlled_unit()
    host.config(unit.next_isr_ns() - 50_000, timeout=4)
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000, dp_mbar=500)
    step(unit, pins)
    assert unit.config.safe_timeout_periods == 4
    for _ in range(3):
        step(unit, pins)
    assert not unit.status & regmap.ST_SAFE
    step(unit, pins)
    assert unit.status & regmap.ST_SAFE


def test_power_on_without_host_reaches_safe_state_with_reset_bit() -> None:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    pins = JointPins()
    for _ in range(20):
        step(unit, pins)
        assert unit.status & regmap.ST_RESET
    assert unit.status & regmap.ST_SAFE and unit.port == 0


def test_enable_without_reset_after_power_on_does_not_control() -> None:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins(0.0, gauge_pa(1000.0), gauge_pa(1000.0))
    host.setpoint(unit.next_isr_ns() - 20_000, flags=regmap.SPF_ENABLE, pm_mbar=2000)
    step(unit, pins)
    assert unit.port == 0 and unit.status & regmap.ST_RESET
    host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN, pm_mbar=2000)
    step(unit, pins)
    assert unit.status & regmap.ST_ENABLED and unit.port == port_value(ALL_IN, ALL_IN)


# --- the seqlock on the setpoint block ---------------------------------------------------
OLD = (2000, 500, 111)  # pm, dp, theta_des of the block in force
NEW = (1500, -300, -222)
SP_WRITES = [regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, regmap.SP_THETA_DES, regmap.SP_PM_MBAR,
             regmap.SP_DP_MBAR, regmap.SP_SEQ]


def _new_block_words(seq: int) -> dict[int, int]:
    pm, dp, th = NEW
    return {regmap.SP_SEQ_BEGIN: seq, regmap.SP_FLAGS: RUN, regmap.SP_THETA_DES: th & 0xFFFF,
            regmap.SP_PM_MBAR: pm & 0xFFFF, regmap.SP_DP_MBAR: dp & 0xFFFF, regmap.SP_SEQ: seq}


def _in_force(unit: JointUnit) -> tuple[int, int, int]:
    sp = unit.setpoint
    return sp.pm_mbar, sp.dp_mbar, sp.theta_des_counts


def _unit_with_old_block() -> tuple[JointUnit, Host, JointPins]:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins()
    pm, dp, th = OLD
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=pm, dp_mbar=dp, theta_des=th)
    step(unit, pins)
    assert _in_force(unit) == OLD
    return unit, host, pins


@pytest.mark.parametrize("n_written", range(len(SP_WRITES)))
def test_writer_mid_update_is_never_accepted(n_written: int) -> None:
    unit, host, pins = _unit_with_old_block()
    seq = host.sp_seq + 1
    words = _new_block_words(seq)
    t = unit.next_isr_ns() - 20_000
    for off in SP_WRITES[:n_written]:  # the writer stopped part-way
        unit.dpram.host_write(off, words[off], t)
        t += WORD_NS
    step(unit, pins)
    assert _in_force(unit) == OLD
    assert unit.status & regmap.ST_STALE
    for off in SP_WRITES[n_written:]:  # ... and finishes
        unit.dpram.host_write(off, words[off], unit.next_isr_ns() - 10_000)
    step(unit, pins)
    assert _in_force(unit) == NEW and not unit.status & regmap.ST_STALE


@given(st.lists(st.sampled_from(SP_WRITES[1:5]), max_size=6),
       st.one_of(st.none(), st.integers(0, 0xFFFF)), st.booleans())
def test_torn_blocks_from_any_write_pattern_are_refused(data_writes: list[int],
                                                        end_seq: int | None,
                                                        begin_first: bool) -> None:
    """A writer that skips SEQ_BEGIN, rewrites data words in any order, or ends
    with a SEQ of some other update (``end_seq``; None: the right one): the
    unit takes the block only when SEQ_BEGIN and SEQ carry the same new
    sequence, and then exactly the words as written over the previous ones."""
    unit, host, pins = _unit_with_old_block()
    seq = host.sp_seq + 1
    words = _new_block_words(seq)
    before = {off: unit.dpram.peek(off) for off in SP_WRITES}
    t = unit.next_isr_ns() - 50_000
    d = unit.dpram
    if begin_first:
        d.host_write(regmap.SP_SEQ_BEGIN, seq, t)
    for i, off in enumerate(data_writes):
        d.host_write(off, words[off], t + (i + 1) * WORD_NS)
    last = seq if end_seq is None else end_seq
    d.host_write(regmap.SP_SEQ, last, t + 20 * WORD_NS)
    step(unit, pins)
    begin = seq if begin_first else before[regmap.SP_SEQ_BEGIN]
    if begin == last and last != before[regmap.SP_SEQ]:
        merged = {**before, **{off: words[off] for off in data_writes}}
        expected = tuple(regmap.to_int16(merged[off]) for off in
                         (regmap.SP_PM_MBAR, regmap.SP_DP_MBAR, regmap.SP_THETA_DES))
        assert _in_force(unit) == expected
        assert unit.setpoint.seq == last
    else:
        assert _in_force(unit) == OLD
        assert unit.setpoint.seq == before[regmap.SP_SEQ]


@given(st.integers(-30_000, 30_000), st.integers(1, 3_000))
def test_block_written_across_the_isr_reads_is_old_or_new_never_mixed(offset_ns: int,
                                                                      word_ns: int) -> None:
    """The gateway's block write straddles the ISR's reads in virtual time (its
    event processed first): the unit reads each word as of its read instant,
    and the seqlock refuses any mix."""
    unit, host, pins = _unit_with_old_block()
    seq = host.sp_seq + 1
    words = _new_block_words(seq)
    t0 = unit.next_isr_ns()
    for i, off in enumerate(SP_WRITES):
        unit.dpram.host_write(off, words[off], t0 + offset_ns + i * word_ns)
    step(unit, pins)
    assert _in_force(unit) in (OLD, NEW)
    step(unit, pins)  # by the next period the block is whole in any case
    assert _in_force(unit) == NEW


# --- cycles, overruns, port time ----------------------------------------------------------
def test_default_load_has_no_overrun() -> None:
    unit, host, pins = controlled_unit()
    s = unit.stats()
    assert s.overruns == 0 and 0.05 < s.cpu_load_max < 0.5
    assert tm(unit, regmap.TM_ISR_CYCLES) > 0


def test_inflated_cost_table_overruns() -> None:
    params = dataclasses.replace(quiet_params(), cost=CostTable().scaled(12.0))
    unit = JointUnit(params, 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins(0.0, gauge_pa(1000.0), gauge_pa(1000.0))
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000)
    t0, _, _ = step(unit, pins)
    s = unit.stats()
    assert s.cycles_last > 8390 and s.overruns == 1
    assert unit.next_isr_ns() == t0 + unit.clock.ns(s.cycles_last)  # the next tick is late
    assert unit.next_isr_ns() > t0 + PERIOD
    step(unit, pins)
    # Telemetry is written inside the ISR: it reports the previous ISR's overrun.
    assert unit.status & regmap.ST_OVERRUN
    assert tm(unit, regmap.TM_OVERRUN_COUNT) == 1 and unit.stats().overruns == 2
    assert tm(unit, regmap.TM_ISR_CYCLES) == min(s.cycles_last, 0xFFFF)


def test_overrun_beyond_a_whole_period_loses_ticks() -> None:
    unit, host, pins = controlled_unit()
    unit.faults.extra_isr_cycles = 2 * 8390 + 100  # a hog: more than two periods
    t0, _, _ = step(unit, pins)
    assert unit.stats().missed_ticks == 1  # ticks k+1 pending, k+2 lost
    assert unit.next_isr_ns() > t0 + 2 * PERIOD


def test_port_time_is_isr_start_plus_cycles_charged() -> None:
    slow = with_overrides(quiet_params(), {"cost": {"pi_step": CostTable().pi_step + 1000}})
    results = []
    for params in (quiet_params(), slow):
        unit, host, pins = controlled_unit(params)
        host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN | regmap.SPF_PI_ENABLE,
                      pm_mbar=2000, dp_mbar=500)
        t0, _, t_port = step(unit, pins)
        assert t0 < t_port < t0 + unit.clock.ns(unit.stats().cycles_last)
        assert unit.port_t_ns == t_port
        results.append((t0, t_port, unit))
    (t_a, port_a, unit), (t_b, port_b, _) = results
    assert t_a == t_b
    # 1000 more cycles charged before the port write move it by 1000 cycles (59.6 us).
    assert abs((port_b - port_a) - unit.clock.ns(1000)) <= 1
    assert unit.clock.ns(1000) == 59_594


@pytest.mark.parametrize("ppm", [0.0, 100.0, -37.5])
def test_crystal_error_drifts_exactly(ppm: float) -> None:
    params = with_overrides(quiet_params(), {"cpu": {"crystal_ppm": ppm}})
    unit = JointUnit(params, 0, np.random.default_rng(0), first_isr_ns=123_456)
    pins = JointPins()
    n = 4000  # two seconds
    for _ in range(n):
        step(unit, pins)
    ppb = round(ppm * 1000)
    assert unit.next_isr_ns() == 123_456 + n * PERIOD * 10**9 // (10**9 + ppb)
    if ppm == 100.0:  # a fast crystal: 2 s of ticks come 200 us early
        assert unit.next_isr_ns() - (123_456 + n * PERIOD) == pytest.approx(-199_980, abs=1)


def test_host_access_during_the_isr_read_costs_busy_cycles() -> None:
    # Without ADC latency, so that the BUSY wait is not hidden in the QSPI wait.
    params = with_overrides(quiet_params(), {"adc": {"conversion_ns": 0, "qspi_bit_ns": 0}})
    unit, host, pins = controlled_unit(params)
    base = controlled_unit(params)[0]
    c = CostTable()
    # The unit reads SP_SEQ this many cycles after the ISR starts.
    cyc = c.isr_entry + c.qspi_start + c.qdec_read + c.enc_check + c.dpram_read + c.seq_check
    t_next = unit.next_isr_ns()
    t_read = t_next + unit.clock.ns(cyc)
    unit.dpram.host_read(regmap.SP_SEQ, t_read - 10)  # the gateway polls the same word
    step(unit, pins)
    step(base, pins)
    busy = unit.dpram.busy_ns[UNIT]
    assert busy == unit.dpram.cycle_ns - 10 and unit.dpram.waits[UNIT] == 1
    assert unit.stats().cycles_last == base.stats().cycles_last + unit.clock.cycles_for_ns(busy)


# --- faults, reset, configuration --------------------------------------------------------------
def test_stuck_open_valve_shows_on_the_pins_not_in_the_port() -> None:
    unit, host, pins = controlled_unit()
    unit.faults.valve_stuck_open_mask = 1 << 8  # an outlet of muscle 2
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000, dp_mbar=500)
    _, valves, _ = step(unit, pins)
    assert valves == port_value(ALL_IN, CLOSED) | (1 << 8)
    assert unit.port == tm(unit, regmap.TM_VALVES) == port_value(ALL_IN, CLOSED)


def test_reset_mid_run() -> None:
    unit, host, pins = controlled_unit()
    pins.angle_rad = 50 * regmap.RAD_PER_COUNT
    step(unit, pins)
    t_reset = unit.next_isr_ns() - 100_000
    unit.reset(t_reset)
    assert unit.valve_pins == 0 and unit.port_t_ns == t_reset  # the port lines drop at once
    assert unit.next_isr_ns() == t_reset + JointUnitParams().cpu.boot_ns
    assert unit.dpram.peek(regmap.ID_MAGIC) == regmap.MAGIC_VALUE
    # The block in the DPRAM predates the reset: not fresh. New ones without the
    # reset flag do not start the control.
    step(unit, pins)
    assert unit.status & regmap.ST_RESET and unit.status & regmap.ST_STALE and unit.port == 0
    assert unit.position_counts == 0  # the TPU count restarted where the joint is
    host.setpoint(unit.next_isr_ns() - 20_000, flags=regmap.SPF_ENABLE, pm_mbar=2000, dp_mbar=500)
    step(unit, pins)
    assert unit.port == 0
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000, dp_mbar=500)
    step(unit, pins)
    assert not unit.status & regmap.ST_RESET and unit.port == port_value(ALL_IN, CLOSED)
    assert unit.stats().resets == 1


def test_config_block_applied_or_rejected() -> None:
    unit, host, pins = controlled_unit()
    pins.p1_abs_pa = gauge_pa(2500.0 - 23.0)  # e = 23 mbar: closed at 20/25/60 from closed
    host.config(unit.next_isr_ns() - 50_000, close=15, one=20, all_=60)
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=2000, dp_mbar=500)
    step(unit, pins)
    assert unit.config.bb_one_mbar == 20 and unit.port == port_value(1, CLOSED)
    host.config(unit.next_isr_ns() - 50_000, close=30, one=20, all_=60)  # close > one
    step(unit, pins)
    assert unit.status & regmap.ST_CONFIG_BAD and unit.config.bb_close_mbar == 15
    host.config(unit.next_isr_ns() - 50_000, close=20, one=25, all_=60, p_max=4000)  # > 3.5 bar
    step(unit, pins)
    assert unit.status & regmap.ST_CONFIG_BAD
    host.config(unit.next_isr_ns() - 50_000)
    step(unit, pins)
    assert not unit.status & regmap.ST_CONFIG_BAD and unit.config.bb_close_mbar == 20


def test_pi_in_the_isr_and_the_pressure_clamp() -> None:
    unit, host, pins = controlled_unit()
    host.config(unit.next_isr_ns() - 50_000, kp_q8=-512, ki_q12=0)  # -2 mbar/count
    pins.angle_rad = 30 * regmap.RAD_PER_COUNT
    host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN | regmap.SPF_PI_ENABLE,
                  theta_des=10, pm_mbar=2000, dp_mbar=500)
    step(unit, pins)
    e = tm(unit, regmap.TM_ANGLE, signed=True) - 10
    assert e == 20
    assert tm(unit, regmap.TM_P1_DES_MBAR) == 2000 + 500 - 2 * e
    assert tm(unit, regmap.TM_P2_DES_MBAR) == 2000 - 500 + 2 * e
    assert not unit.status & regmap.ST_PRESSURE_CLAMPED
    host.setpoint(unit.next_isr_ns() - 20_000, pm_mbar=3000, dp_mbar=800)
    step(unit, pins)
    assert tm(unit, regmap.TM_P1_DES_MBAR) == 3500 and tm(unit, regmap.TM_P2_DES_MBAR) == 2200
    assert unit.status & regmap.ST_PRESSURE_CLAMPED


def test_telemetry_block_is_consistent_and_torn_mid_write() -> None:
    unit, host, pins = controlled_unit()
    t0, _, t_port = step(unit, pins)
    d = unit.dpram
    assert d.peek(regmap.TM_SEQ_BEGIN) == d.peek(regmap.TM_SEQ) == tm(unit, regmap.TM_TICK)
    # A host read timestamped inside the next ISR's telemetry write sees a torn block.
    t1, _, t_port = step(unit, pins)
    t_mid = t_port + 5_000  # after TM_SEQ_BEGIN is written, before TM_SEQ
    seq_end, _ = d.host_read(regmap.TM_SEQ, t_mid)
    seq_begin, _ = d.host_read(regmap.TM_SEQ_BEGIN, t_mid + 1)
    assert seq_begin == (seq_end + 1) & 0xFFFF


# --- determinism --------------------------------------------------------------------------------
def _run(seed: int, n: int = 300) -> list[list[int]]:
    unit = JointUnit(JointUnitParams(), 0, np.random.default_rng(seed))  # noise on
    host = Host(unit.dpram)
    pins = JointPins(0.01, gauge_pa(2000.0), gauge_pa(1800.0))
    out = []
    for k in range(n):
        host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN | regmap.SPF_PI_ENABLE,
                      pm_mbar=2000, dp_mbar=100 + k % 50)
        step(unit, pins)
        out.append([unit.dpram.peek(o) for o in range(regmap.TM_SEQ_BEGIN, regmap.TM_SEQ + 1)])
    return out


def test_seeded_noise_gives_identical_runs() -> None:
    a, b, c = _run(7), _run(7), _run(8)
    assert a == b
    assert a != c
    assert len({row[2] for row in a}) > 5  # the noise is really there
