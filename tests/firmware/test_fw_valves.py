"""Valve port bits and the interlock: no inlet and outlet of one muscle open
together, for any input (the port function, and the whole ISR)."""

from __future__ import annotations

import numpy as np
import pytest
from fw_helpers import Host, gauge_pa, quiet_params
from hypothesis import given
from hypothesis import strategies as st

from bus import regmap
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.valves import (
    ACTIONS,
    ALL_IN,
    ALL_OUT,
    CLOSED,
    ONE_IN,
    ONE_OUT,
    interlock,
    port_value,
    violates_interlock,
)


@pytest.mark.parametrize("a1, a2, port", [
    (CLOSED, CLOSED, 0),
    (ONE_IN, CLOSED, 0b000000_000001),
    (ALL_IN, CLOSED, 0b000000_000011),
    (ONE_OUT, CLOSED, 0b000000_000100),
    (ALL_OUT, CLOSED, 0b000000_111100),
    (CLOSED, ONE_IN, 0b000001_000000),
    (CLOSED, ALL_IN, 0b000011_000000),
    (CLOSED, ONE_OUT, 0b000100_000000),
    (CLOSED, ALL_OUT, 0b111100_000000),
    (ALL_IN, ALL_OUT, 0b111100_000011),
])
def test_port_bit_layout(a1: int, a2: int, port: int) -> None:
    assert port_value(a1, a2) == port
    assert regmap.muscle_valve_bits(port, 0) == port & 0x3F
    assert regmap.muscle_valve_bits(port, 1) == port >> 6


def test_actions_open_the_paper_numbers_of_valves() -> None:
    # 2 inlets and 4 outlets per muscle (paper §3.4); "one" is a single valve.
    counts = {a: bin(port_value(a, CLOSED)).count("1") for a in ACTIONS}
    assert counts == {ALL_OUT: 4, ONE_OUT: 1, CLOSED: 0, ONE_IN: 1, ALL_IN: 2}


def test_interlock_closes_a_conflicting_muscle_only() -> None:
    conflict_m1 = 0b000000_000101  # inlet and outlet of muscle 1
    assert interlock(conflict_m1) == 0
    assert interlock(conflict_m1 | 0b000011_000000) == 0b000011_000000
    assert interlock(0b111111_000000) == 0
    assert interlock(0xF000 | 0b000001) == 0b000001  # lines beyond the twelve dropped


@given(st.integers(0, 0xFFFF))
def test_interlock_property_on_any_port_value(port: int) -> None:
    out = interlock(port)
    assert not violates_interlock(out)
    assert out & ~port == 0  # it only ever closes valves
    if not violates_interlock(port):
        assert out == port & 0xFFF


words = st.integers(0, 0xFFFF)
mbar_words = st.one_of(words, st.integers(0, 3500),
                       st.integers(-200, 200).map(lambda x: x & 0xFFFF))
pressures_pa = st.one_of(st.floats(-1e5, 1.2e6), st.floats(101_325.0, 101_325.0 + 3.6e5))


@given(
    cfg=st.tuples(words, words, words, words, words, words, words, words),
    setpoints=st.lists(st.tuples(words, words, mbar_words, mbar_words), min_size=1, max_size=8),
    pins=st.lists(st.tuples(st.floats(-4.0, 4.0), pressures_pa, pressures_pa),
                  min_size=1, max_size=8),
    near=st.lists(st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0)),
                  min_size=1, max_size=8),
    stale=st.lists(st.booleans(), min_size=1, max_size=8),
)
def test_interlock_property_over_the_whole_isr(cfg: tuple[int, ...],
                                               setpoints: list[tuple[int, ...]],
                                               pins: list[tuple[float, float, float]],
                                               stale: list[bool],
                                               near: list[tuple[float, float]]) -> None:
    """Any configuration words, any setpoint words, any pin values, any
    stale pattern: the valve port never opens an inlet and an outlet of the
    same muscle. Every other period the pressures sit within +/-100 mbar of
    the last desired pressures, so that every bang-bang level is reached."""
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    host.config(0, kp_q8=cfg[0], ki_q12=cfg[1], close=cfg[2], one=cfg[3], all_=cfg[4],
                timeout=cfg[5], enc_offset=cfg[6], p_max=cfg[7])
    p = JointPins()
    for k in range(24):
        t = unit.next_isr_ns()
        if not stale[k % len(stale)]:
            flags, th, pm, dp = setpoints[k % len(setpoints)]
            host.setpoint(t - 10_000, flags=flags, theta_des=th, pm_mbar=pm, dp_mbar=dp)
        p.angle_rad, p.p1_abs_pa, p.p2_abs_pa = pins[k % len(pins)]
        if k % 2:
            d1, d2 = near[k % len(near)]
            p.p1_abs_pa = gauge_pa(unit.dpram.peek(regmap.TM_P1_DES_MBAR) + d1)
            p.p2_abs_pa = gauge_pa(unit.dpram.peek(regmap.TM_P2_DES_MBAR) + d2)
        valves, _ = unit.isr(t, p)
        assert not violates_interlock(unit.port)
        assert valves == unit.port  # no stuck-valve fault injected
        assert unit.dpram.peek(regmap.TM_VALVES) == unit.port
