"""Delta-p unit (eqs. 4-7): exact inversion of eq. 4, saturation counted per joint."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from host_pc.delta_p import DeltaPUnit
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.params import PlantParams

PARAMS = PlantParams.default()
JOINTS = lucy_joints(PARAMS)  # nominal torque functions
P_MAX = PARAMS.muscle.max_gauge_pa
LIMITS = [(g.theta_min_rad, g.theta_max_rad) for g in PARAMS.joint_geometries()]


@given(st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
       st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
       st.floats(0.5e5, 3.0e5))
def test_inverts_eq4_exactly(pos: list[float], load: list[float], pm: float) -> None:
    unit = DeltaPUnit(JOINTS, pm, P_MAX)
    theta = np.array([lo + x * (hi - lo) for x, (lo, hi) in zip(pos, LIMITS, strict=True)])
    t = np.array([j.torque_functions(th) for j, th in zip(JOINTS, theta, strict=True)])
    # Torques inside what eqs. 5-6 can reach at this pm (both pressures in 0..p_max).
    dp_max = min(pm, P_MAX - pm)
    tau = np.array(load) * dp_max * (t[:, 0] + t[:, 1]) + pm * (t[:, 0] - t[:, 1])
    out = unit.compute(theta, tau)
    assert not out.saturated.any()
    np.testing.assert_allclose(out.p1_des_pa * t[:, 0] - out.p2_des_pa * t[:, 1], tau,
                               rtol=1e-12, atol=1e-9)  # eq. 4
    np.testing.assert_allclose(out.p1_des_pa + out.p2_des_pa, 2 * pm, rtol=1e-12)  # eqs. 5-6
    np.testing.assert_allclose(
        [j.torque_nm(th, p1, p2) for j, th, p1, p2 in
         zip(JOINTS, theta, out.p1_des_pa, out.p2_des_pa, strict=True)], tau, atol=1e-9)
    assert unit.saturation_counts.sum() == 0


def test_saturation_is_clamped_and_counted_per_joint() -> None:
    pm = np.array([2.0, 2.0, 2.0, 2.5, 2.5, 2.5]) * 1e5
    unit = DeltaPUnit(JOINTS, pm, P_MAX)
    theta = np.array([0.0, 0.5, -0.3, -0.3, 0.5, 0.0])
    tau = np.zeros(6)
    tau[1] = 500.0  # far beyond the knee's muscles
    tau[3] = -500.0
    for _ in range(3):
        out = unit.compute(theta, tau)
    assert out.saturated.tolist() == [False, True, False, True, False, False]
    assert unit.saturation_counts.tolist() == [0, 3, 0, 3, 0, 0]
    assert np.all(out.p1_des_pa >= 0) and np.all(out.p1_des_pa <= P_MAX)
    assert np.all(out.p2_des_pa >= 0) and np.all(out.p2_des_pa <= P_MAX)
    assert out.p1_des_pa[1] == pytest.approx(P_MAX)  # 2 bar + 1.5 bar
    assert out.p2_des_pa[1] == pytest.approx(0.5e5)
    assert out.p1_des_pa[3] == pytest.approx(1.5e5)  # 2.5 bar - 1.0 bar
    assert out.p2_des_pa[3] == pytest.approx(P_MAX)
    unit.reset_counts()
    assert unit.saturation_counts.sum() == 0


@pytest.mark.parametrize("pm", [0.0, -1e5, 3.5e5, 4e5])
def test_mean_pressure_outside_the_working_range_is_refused(pm: float) -> None:
    with pytest.raises(ParameterError, match="pm_pa"):
        DeltaPUnit(JOINTS, pm, P_MAX)
