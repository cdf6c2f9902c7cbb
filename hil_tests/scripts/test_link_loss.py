"""Cut the link at 0.2 s: the units must reach their safe state and recover."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from hil_tests.testbench import Testbench
from lucy_hil.errors import SimTimeoutError

UNIT = "stance_hip"  # unit 3 counting from 1


def test_safe_state_within_12_ms_and_recovery_within_5_ms(bench: Callable[..., Testbench],
                                                           ) -> None:
    tb = bench("paper_single_support")
    tb.run_until_s(0.2)
    cut_s = tb.t_ns * 1e-9
    tb.link_loss(at_s=tb.t_s, duration_s=0.050)
    safe_s = tb.wait_for(lambda b: b.in_safe_state(UNIT), timeout_s=0.012)
    assert 0.009 <= safe_s - cut_s <= 0.012  # the 10 ms timeout, give or take an ISR
    # the link is back after 50 ms: every unit must leave its safe state within 5 ms
    tb.run_for_s(0.050 - (safe_s - cut_s))
    back_s = tb.wait_for(lambda b: not any(b.in_safe_state(j) for j in range(6)),
                         timeout_s=0.005)
    assert back_s - cut_s <= 0.055
    with pytest.raises(SimTimeoutError):
        tb.wait_for(lambda b: b.in_safe_state(UNIT), timeout_s=0.02)  # and it stays out
