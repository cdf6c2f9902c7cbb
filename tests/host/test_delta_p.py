"""Delta-p unit (eqs. 4-7): exact inversion of eq. 4, saturation counted per joint; the band
of torques at pm, the pm window and the stiffness rule beside it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from host_pc.delta_p import DeltaPUnit, dp_limits, pm_for_tracking, pm_window, torque_band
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


# --- what a joint can do at pm: the band, the pm window, the stiffness rule -----------------
@given(st.floats(0.0, 1.0), st.floats(0.05e5, 3.45e5), st.integers(0, 5))
def test_band_ends_are_the_clamped_pressures_of_the_unit(pos: float, pm: float, j: int) -> None:
    """torque_band's ends are eq. 4 at the pressures DeltaPUnit clamps to (eqs. 5-7)."""
    lo_t, hi_t = LIMITS[j]
    theta = lo_t + pos * (hi_t - lo_t)
    t1, t2 = JOINTS[j].torque_functions(theta)
    lo, hi = torque_band(t1, t2, pm, P_MAX)
    dp_lo, dp_hi = dp_limits(pm, P_MAX)
    for dp, end in ((dp_lo, lo), (dp_hi, hi)):
        p1, p2 = pm + float(dp), pm - float(dp)
        assert -1e-9 <= p1 <= P_MAX + 1e-9 and -1e-9 <= p2 <= P_MAX + 1e-9
        assert JOINTS[j].torque_nm(theta, p1, p2) == pytest.approx(float(end), abs=1e-9)
    # the unit reaches the ends unsaturated and clamps just beyond them
    pms = np.full(6, pm)
    th = np.array([lo + 0.5 * (hi - lo) for lo, hi in LIMITS])
    th[j] = theta
    for end, beyond in ((lo, -1.0), (hi, +1.0)):
        tau = np.zeros(6)
        tau[j] = float(end)
        assert not DeltaPUnit(JOINTS, pms, P_MAX).compute(th, tau).saturated[j]
        tau[j] = float(end) + beyond
        assert DeltaPUnit(JOINTS, pms, P_MAX).compute(th, tau).saturated[j]


def test_band_is_widest_at_half_the_working_pressure() -> None:
    t1, t2 = JOINTS[1].torque_functions(0.6)
    pms = np.linspace(0.25e5, 3.25e5, 13)  # holds p_max / 2 = 1.75 bar
    widths = [np.subtract(*torque_band(t1, t2, pm, P_MAX)[::-1]) for pm in pms]
    assert pms[int(np.argmax(widths))] == P_MAX / 2
    assert np.all(np.diff(widths[:7]) > 0) and np.all(np.diff(widths[6:]) < 0)
    lo, hi = torque_band(t1, t2, P_MAX / 2, P_MAX)  # one muscle at p_max, the other empty
    assert (lo, hi) == pytest.approx((-P_MAX * t2, P_MAX * t1))


@given(st.floats(-60.0, 60.0), st.floats(0.0, 8.0), st.floats(0.0, 1.0), st.integers(0, 5))
def test_pm_window_is_where_the_band_holds_the_interval(tau: float, half: float, pos: float,
                                                        j: int) -> None:
    lo_t, hi_t = LIMITS[j]
    t1, t2 = JOINTS[j].torque_functions(lo_t + pos * (hi_t - lo_t))
    low, high = (float(x) for x in pm_window(t1, t2, tau - half, tau + half, P_MAX))

    def holds(pm: float) -> bool:
        lo, hi = torque_band(t1, t2, pm, P_MAX)
        return bool(lo <= tau - half + 1e-9 and tau + half <= hi + 1e-9)

    widest = holds(P_MAX / 2)
    assert (low <= high) == widest
    for pm in np.linspace(1e3, P_MAX - 1e3, 71):
        assert holds(pm) == (low - 1e-6 <= pm <= high + 1e-6)


def test_pm_for_tracking_is_the_dead_band_bound() -> None:
    """At the returned pm, a pressure error dp in each muscle moves the joint (static,
    against the pair's stiffness at p1 = p2 = pm) by exactly the tolerance."""
    joint, theta, h = JOINTS[1], 0.6, 1e-6
    t1, t2 = joint.torque_functions(theta)
    (a1, a2), (b1, b2) = joint.torque_functions(theta + h), joint.torque_functions(theta - h)
    dt1, dt2 = (a1 - b1) / (2 * h), (a2 - b2) / (2 * h)
    dp, tol = 2.5e3, np.radians(1.0)
    pm = float(pm_for_tracking(t1, t2, dt1, dt2, dp, tol))
    stiffness = -(joint.torque_nm(theta + h, pm, pm) - joint.torque_nm(theta - h, pm, pm)) / (2 * h)
    torque_error = joint.torque_nm(theta, pm + dp, pm - dp) - joint.torque_nm(theta, pm, pm)
    assert stiffness > 0 and torque_error / stiffness == pytest.approx(tol, rel=1e-6)
    assert pm_for_tracking(t1, t2, 0.0, 0.0, dp, tol) == np.inf  # no stiffness, no pm


class _AnyJoint:
    """A joint of another type (the unit's per-joint loop, not its compiled kernel)."""

    def __init__(self, joint: object) -> None:
        self.joint = joint

    def torque_functions(self, theta_rad: float) -> tuple[float, float]:
        return self.joint.torque_functions(theta_rad)  # type: ignore[attr-defined, no-any-return]


@pytest.mark.parametrize("path", ["kernel", "loop"])
def test_a_joint_without_torque_authority_saturates_instead_of_stopping(path: str) -> None:
    """At an angle where neither muscle can pull (t1 + t2 = 0: here the hip at 180 deg, as
    a glitching encoder or a robot other than the plan's reports) eq. 7 divides by zero:
    the unit saturates toward the torque asked (and counts it), holds pm when nothing is
    asked, and never raises (a host over a link once stopped with ZeroDivisionError)."""
    theta = np.array([0.0, 0.5, math.pi, -0.3, 0.5, 0.0])
    assert sum(JOINTS[2].torque_functions(math.pi)) == 0.0  # the case, not a near one
    joints = JOINTS if path == "kernel" else [_AnyJoint(j) for j in JOINTS]
    pm = 2.0e5
    unit = DeltaPUnit(joints, pm, P_MAX)  # type: ignore[arg-type]
    dp_lo, dp_hi = dp_limits(pm, P_MAX)
    for tau_hip, want, sat in ((5.0, dp_hi, True), (-5.0, dp_lo, True), (0.0, 0.0, False)):
        out = unit.compute(theta, np.array([0.0, 0.0, tau_hip, 0.0, 0.0, 0.0]))
        assert out.dp_pa[2] == want and bool(out.saturated[2]) is sat
        assert np.isfinite(out.p1_des_pa).all() and np.isfinite(out.p2_des_pa).all()
    assert unit.saturation_counts.tolist() == [0, 0, 2, 0, 0, 0]
