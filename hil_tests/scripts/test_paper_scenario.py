"""The paper's §5 single-support phase, as a script instead of a TOML file."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hil_tests.testbench import Testbench


def test_single_support_phase_keeps_the_zmp_near_the_ankle(bench: Callable[..., Testbench],
                                                           ) -> None:
    tb = bench("paper_single_support")
    zmp: list[float] = []
    worst_knee_deg = 0.0
    while tb.t_ns < tb.duration_ns:
        tb.run_for_s(0.005)
        fx, fy, cop, body = tb.plant.sensor_pins()
        zmp.append(cop)
        worst_knee_deg = max(worst_knee_deg, abs(tb.tracking_error_deg("stance_knee")))
        assert fy > 0, f"the stance foot would lift at {tb.t_ns / 1e6:.1f} ms"
    assert max(abs(z) for z in zmp) < 0.03  # paper: within 3 cm
    assert worst_knee_deg < 2.0
    knee = tb.joint_index("stance_knee")
    p = tb.plant.signals()["p_pa"][2 * knee: 2 * knee + 2] / 1e5
    assert np.isclose(p.sum(), 4.0, atol=0.2)  # p1 + p2 ~ 2 pm = 4 bar (Figs. 10-11)
    assert p.max() <= 3.6  # the 3.5 bar clamp, plus the bang-bang band
