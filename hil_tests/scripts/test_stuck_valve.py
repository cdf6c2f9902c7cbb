"""An inlet valve of the stance knee's front muscle sticks open at 0.1 s."""

from __future__ import annotations

from collections.abc import Callable

from bus import regmap
from hil_tests.testbench import Testbench


def test_the_bang_bang_fights_a_stuck_inlet(bench: Callable[..., Testbench]) -> None:
    tb = bench("paper_single_support")
    knee = tb.joint_index("stance_knee")
    front = tb.spec.plant.joint_geometries()[knee].front_muscle
    inlet1 = 1 << (regmap.VALVES_PER_MUSCLE * front)
    tb.run_until_s(0.1)
    tb.valve_stuck_open(tb.t_ns, knee, inlet1)
    outlets_seen = 0
    while tb.t_ns < tb.duration_ns:
        tb.run_for_s(0.002)
        _, n_out = tb.plant.valve_counts_open()
        outlets_seen += int(n_out[2 * knee + front] > 0)
        assert abs(tb.tracking_error_deg("stance_knee")) < 5.0
    assert outlets_seen > 10  # the unit opened outlets against the stuck inlet
    assert tb.plant.valve_counts_open()[0][2 * knee + front] >= 1  # still stuck
