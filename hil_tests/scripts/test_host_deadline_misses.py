"""The host misses periods: the units hold the last setpoint (DPRAM), then go safe."""

from __future__ import annotations

from collections.abc import Callable

from bus import regmap
from hil_tests.testbench import Testbench


def test_ten_missed_periods_are_held_not_fatal(bench: Callable[..., Testbench]) -> None:
    tb = bench("paper_single_support")
    tb.run_until_s(0.1)
    tb.host_miss(at_s=tb.t_s, periods=10)
    tb.run_for_s(0.004)
    unit = tb.unit("stance_knee")
    assert unit.status & regmap.ST_STALE  # holding the last setpoint
    assert unit.stats().stale_now >= 6
    tb.run_for_s(0.01)
    assert not any(tb.in_safe_state(j) for j in range(6))  # 5 ms < the 10 ms timeout
    assert abs(tb.tracking_error_deg("stance_knee")) < 2.0
    assert tb.host_missed == 10


def test_a_hundred_missed_periods_reach_the_safe_state(bench: Callable[..., Testbench]) -> None:
    tb = bench("paper_single_support")
    tb.run_until_s(0.1)
    tb.host_miss(at_s=tb.t_s, periods=100)
    t_safe = tb.wait_for(lambda b: b.in_safe_state("stance_knee"), timeout_s=0.012)
    assert 0.109 <= t_safe <= 0.1115
