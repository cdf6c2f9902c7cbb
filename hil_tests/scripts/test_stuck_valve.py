"""An inlet valve of the stance knee's front muscle sticks open at 0.1 s."""

from __future__ import annotations

from collections.abc import Callable

from bus import regmap
from hil_tests.testbench import Testbench


def test_the_bang_bang_fights_a_stuck_inlet(bench: Callable[..., Testbench]) -> None:
    tb = bench("paper_single_support")
    knee = tb.joint_index("stance_knee")
    front = 2 * knee + tb.spec.plant.joint_geometries()[knee].front_muscle  # muscle index
    tb.run_until_s(0.1)
    tb.valve_stuck_open(at_s=tb.t_s, joint="stance_knee", muscle="front", valve="inlet1")
    outlets_seen = 0
    while tb.t_ns < tb.duration_ns:
        tb.run_for_s(0.002)
        valves = tb.plant.signals()["valves"]  # inlets open minus outlets open, per muscle
        outlets_seen += int(valves[front] < 1)  # an outlet fights the stuck inlet
        assert abs(tb.tracking_error_deg("stance_knee")) < 5.0
    assert outlets_seen > 10  # the unit opened outlets against the stuck inlet
    assert tb.unit("stance_knee").valve_pins & 1 << (regmap.VALVES_PER_MUSCLE * (front % 2))
