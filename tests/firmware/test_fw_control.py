"""Fixed-point local control: bang-bang truth table with hysteresis, PI vs a
float reference (within 1 LSB), anti-windup, desired-pressure clamp."""

from __future__ import annotations

import numpy as np
import pytest
from fw_float_reference import pi_float, pressures_float
from fw_helpers import RUN, Host, gauge_pa, quiet_params, tm
from fw_helpers import step as isr_step
from hypothesis import given
from hypothesis import strategies as st

from bus import regmap
from firmware_py.control import bang_bang, desired_pressures, pi_step
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import with_overrides
from firmware_py.valves import ALL_IN, ALL_OUT, CLOSED, ONE_IN, ONE_OUT

LEVELS = (20, 25, 60)
int16s = st.integers(-32768, 32767)


# --- bang-bang ---------------------------------------------------------------------
@pytest.mark.parametrize("err, last, expected", [
    # |e| <= 20 closes, whatever the last action
    (0, CLOSED, CLOSED), (20, ONE_IN, CLOSED), (-20, ALL_OUT, CLOSED), (5, ALL_IN, CLOSED),
    # 25 < |e| <= 60: one valve in the direction of the error
    (26, CLOSED, ONE_IN), (60, CLOSED, ONE_IN), (-26, CLOSED, ONE_OUT), (-60, ALL_OUT, ONE_OUT),
    (40, ALL_IN, ONE_IN), (-40, ONE_IN, ONE_OUT),
    # |e| > 60: both inlets / all four outlets
    (61, CLOSED, ALL_IN), (-61, CLOSED, ALL_OUT), (32767, ONE_OUT, ALL_IN),
    (-32768, CLOSED, ALL_OUT),
    # 20 < |e| <= 25: hysteresis, the last action holds if it acts the same way
    (21, CLOSED, CLOSED), (25, CLOSED, CLOSED), (25, ONE_IN, ONE_IN), (21, ALL_IN, ALL_IN),
    (-22, ONE_OUT, ONE_OUT), (-25, ALL_OUT, ALL_OUT),
    # ... and never holds a valve open against the error
    (22, ONE_OUT, CLOSED), (-22, ONE_IN, CLOSED), (23, ALL_OUT, CLOSED),
])
def test_bang_bang_truth_table(err: int, last: int, expected: int) -> None:
    assert bang_bang(err, last, *LEVELS) == expected


def test_bang_bang_hysteresis_sequence() -> None:
    # Error rising from 0 to 70 and back: opening at >25 and >60, closing at <=20.
    errors = [0, 10, 22, 25, 26, 40, 61, 70, 55, 30, 24, 21, 20, 15, 23, 30]
    expected = [CLOSED, CLOSED, CLOSED, CLOSED, ONE_IN, ONE_IN, ALL_IN, ALL_IN, ONE_IN, ONE_IN,
                ONE_IN, ONE_IN, CLOSED, CLOSED, CLOSED, ONE_IN]
    last = CLOSED
    got = []
    for e in errors:
        last = bang_bang(e, last, *LEVELS)
        got.append(last)
    assert got == expected
    # Mirror image for a negative error.
    last = CLOSED
    assert [last := bang_bang(-e, last, *LEVELS) for e in errors] == [-a for a in expected]


def test_bang_bang_levels_are_configurable() -> None:
    # The lab site's 15/20/60 reading of the same scheme.
    assert bang_bang(18, CLOSED, 15, 20, 60) == CLOSED
    assert bang_bang(21, CLOSED, 15, 20, 60) == ONE_IN
    assert bang_bang(18, ONE_IN, 15, 20, 60) == ONE_IN
    assert bang_bang(15, ONE_IN, 15, 20, 60) == CLOSED


@given(int16s, st.sampled_from([ALL_OUT, ONE_OUT, CLOSED, ONE_IN, ALL_IN]))
def test_bang_bang_never_acts_against_the_error(err: int, last: int) -> None:
    a = bang_bang(err, last, *LEVELS)
    assert a * err >= 0
    assert (a == CLOSED) == (abs(err) <= 20 or (abs(err) <= 25 and last * err <= 0))


# --- PI, eq. 8 ----------------------------------------------------------------------------
@given(int16s, st.integers(-(500 << 12), 500 << 12), int16s, int16s)
def test_pi_single_step_within_one_lsb_of_float(err: int, integ: int, kp: int, ki: int) -> None:
    dp, integ_new = pi_step(err, integ, kp, ki, 500 << 12)
    [(dp_ref, integ_ref)] = pi_float([err], kp, ki, 500.0, integ / 4096.0)
    assert abs(dp - dp_ref) <= 1.0
    assert -0.5 < dp - dp_ref <= 0.5  # in fact: rounded half up to the nearest mbar
    assert integ_new / 4096.0 == pytest.approx(integ_ref, abs=1e-9)  # exact in Q12


@given(st.lists(st.integers(-2000, 2000), min_size=1, max_size=60),
       st.integers(-4096, 4096), st.integers(-2048, 2048), st.integers(0, 2000))
def test_pi_sequence_within_one_lsb_of_float(errors: list[int], kp: int, ki: int,
                                             limit: int) -> None:
    integ = 0
    ref = pi_float(errors, kp, ki, float(limit))
    for e, (dp_ref, integ_ref) in zip(errors, ref, strict=True):
        dp, integ = pi_step(e, integ, kp, ki, limit << 12)
        assert abs(dp - dp_ref) <= 1.0
        assert abs(integ / 4096.0 - integ_ref) < 1e-9  # the integrator never drifts


def test_pi_anti_windup_clamps_the_integrator() -> None:
    integ = 0
    for _ in range(10_000):  # a long constant error
        dp, integ = pi_step(100, integ, 0, 2048, 500 << 12)  # Ki*dt = 0.5 mbar/count
    assert integ == 500 << 12 and dp == 500
    # The error reverses: the integrator unwinds at once, from the clamp.
    dp, integ = pi_step(-100, integ, 0, 2048, 500 << 12)
    assert dp == 450


def test_pi_output_saturates_to_int16() -> None:
    assert pi_step(32767, 0, 32767, 0, 0)[0] == 32767
    assert pi_step(-32768, 0, 32767, 0, 0)[0] == -32768


# --- eqs. 5-6 ----------------------------------------------------------------------------
@given(int16s, int16s, int16s, st.integers(1, 3500))
def test_desired_pressures_match_float_and_stay_in_range(pm: int, dp: int, dp_pi: int,
                                                        p_max: int) -> None:
    p1, p2, clamped = desired_pressures(pm, dp, dp_pi, p_max)
    r1, r2 = pressures_float(pm, dp, dp_pi, p_max)
    assert (p1, p2) == (r1, r2)
    assert 0 <= p1 <= p_max and 0 <= p2 <= p_max
    assert clamped == (p1 != pm + dp + dp_pi or p2 != pm - dp - dp_pi)


def test_full_chain_pi_and_pressures_within_one_lsb() -> None:
    # pm = 2 bar, dp from the host, PI correction: p1 + p2 = 2 pm when unclamped.
    dp_pi, _ = pi_step(-37, 0, -512, -41, 500 << 12)
    p1, p2, clamped = desired_pressures(2000, 300, dp_pi, 3500)
    [(ref_pi, _)] = pi_float([-37], -512, -41, 500.0)
    r1, r2 = pressures_float(2000, 300, ref_pi, 3500)
    assert not clamped and p1 + p2 == 4000
    assert abs(p1 - r1) <= 1 and abs(p2 - r2) <= 1


@given(st.integers(-4096, 4096), st.integers(-1024, 1024),
       st.lists(st.tuples(st.integers(-300, 300), st.integers(-300, 300),
                          st.integers(0, 3500), st.integers(-2000, 2000)),
                min_size=1, max_size=30))
def test_isr_desired_pressures_match_the_float_reference(
        kp: int, ki: int, steps: list[tuple[int, int, int, int]]) -> None:
    """Through the whole ISR: angle from the encoder, setpoints from the DPRAM,
    gains from the configuration block; p1_des and p2_des in the telemetry stay
    within 1 mbar of eqs. 5-6 and 8 computed in floats."""
    # Random angles jump: no encoder plausibility fault here.
    params = with_overrides(quiet_params(), {"encoder": {"max_step_counts": 1000}})
    unit = JointUnit(params, 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins(0.0, gauge_pa(1000.0), gauge_pa(1000.0))
    host.config(unit.next_isr_ns() - 50_000, kp_q8=kp, ki_q12=ki)
    isr_step(unit, pins)  # takes the configuration; the encoder counts from angle 0
    limit = unit.params.control.pi_i_limit_mbar
    integ = 0.0
    for angle, theta_des, pm, dp in steps:
        pins.angle_rad = angle * regmap.RAD_PER_COUNT
        host.setpoint(unit.next_isr_ns() - 20_000, flags=RUN | regmap.SPF_PI_ENABLE,
                      theta_des=theta_des, pm_mbar=pm, dp_mbar=dp)
        isr_step(unit, pins)
        assert unit.status & regmap.ST_ENABLED
        e = tm(unit, regmap.TM_ANGLE, signed=True) - theta_des
        assert e == angle - theta_des
        [(dp_pi, integ)] = pi_float([e], kp, ki, float(limit), integ)
        r1, r2 = pressures_float(pm, dp, dp_pi, 3500.0)
        assert abs(tm(unit, regmap.TM_P1_DES_MBAR) - r1) <= 1.0
        assert abs(tm(unit, regmap.TM_P2_DES_MBAR) - r2) <= 1.0
