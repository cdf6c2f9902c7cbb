"""Trajectory generator (§3.1): timing, ZMP, body rotation, ranges, continuity, errors."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from host_pc.errors import GaitInfeasibleError
from host_pc.gait import (
    PM_AUTO_STEP_PA,
    PM_SIMULATION_PA,
    PM_SUSPENDED_PA,
    SUSPENDED_GAIT,
    SUSPENDED_SPEED_M_PER_S,
    GaitParameters,
)
from host_pc.trajectory import (
    PAYLOAD_PARAMETER,
    PM_PARAMETER,
    GaitPlanner,
    SingleSupportPlan,
    SuspendedGait,
    TabulatedTrajectory,
    with_payload_kg,
    zmp_course,
)
from host_pc.trajectory import payload_kg as payload_kg_of
from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics
from plant.params import PlantParams

NOMINAL = PlantParams.default()
#: The host's model with the §4.3 errors.
ESTIMATED = NOMINAL.with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)
T_2KHZ = 0.0005


@pytest.fixture(scope="module")
def plan() -> SingleSupportPlan:
    """The §5 request, planned with the host's estimated model."""
    return GaitPlanner(ESTIMATED).single_support(GaitParameters())


@pytest.fixture(scope="module")
def suspended() -> SuspendedGait:
    return GaitPlanner(ESTIMATED).suspended()


def _limits_deg(params: PlantParams) -> np.ndarray:
    return np.degrees([[g.theta_min_rad, g.theta_max_rad] for g in params.joint_geometries()])


def test_single_support_time_for_the_paper_parameters() -> None:
    g = GaitParameters(step_length_m=0.15, step_height_m=0.0, foot_lift_m=0.02,
                       speed_m_per_s=0.2)
    # T_step = 0.15 / 0.2 = 0.75 s; (1 - 0.225) * 0.75 = 0.58125 s ("about 0.58 s", §5).
    assert g.step_time_s == pytest.approx(0.75)
    assert g.single_support_time_s == pytest.approx(0.58125)
    assert abs(g.single_support_time_s - 0.58) < 0.005


def test_zmp_stays_at_the_ankle_under_perfect_tracking(plan: SingleSupportPlan) -> None:
    t = np.arange(0.0, plan.duration_s + 1e-12, T_2KHZ)
    zmp = zmp_course(Mechanics(NOMINAL), plan, t)  # the true robot, exact accelerations
    assert np.max(np.abs(zmp)) < 0.03  # paper §5: within 3 cm
    assert np.max(np.abs(zmp)) < 0.005  # what the generator achieves despite 5-10 % errors
    # Under its own model the body's natural motion puts the ZMP on the ankle.
    own = zmp_course(Mechanics(ESTIMATED), plan, t)
    assert np.max(np.abs(own)) < 5e-4


def test_upper_body_rotation_is_small(plan: SingleSupportPlan) -> None:
    t = np.arange(0.0, plan.duration_s + 1e-12, T_2KHZ)
    q, w, _ = plan.states(t)
    assert q[0, 2] == 0.0  # starts upright
    assert np.max(np.abs(np.degrees(q[:, 2]))) < 1.0
    assert np.max(np.abs(w[:, 2])) < 0.2
    assert plan.report.iterations <= 6  # the boundary-condition iteration converges fast


def test_joint_ranges_are_respected(plan: SingleSupportPlan) -> None:
    t = np.arange(0.0, plan.duration_s + 1e-12, T_2KHZ)
    mech = Mechanics(NOMINAL)
    joints = np.degrees(np.array([mech.joint_angles(x) for x in plan.states(t)[0]]))
    lim = _limits_deg(NOMINAL)
    assert np.all(joints >= lim[:, 0]) and np.all(joints <= lim[:, 1])


def test_inverse_kinematics_puts_hip_and_swing_ankle_on_their_polynomials(
        plan: SingleSupportPlan) -> None:
    mech = Mechanics(NOMINAL)
    t = np.linspace(0.0, plan.duration_s, 23)
    q, _, _ = plan.states(t)
    hip, swing = plan.hip(t), plan.swing_ankle(t)
    g = plan.gait
    for k in range(len(t)):
        pos = mech.joint_positions(q[k])
        np.testing.assert_allclose(pos[2], [hip.x[k], hip.y[k]], atol=1e-12)  # J3
        np.testing.assert_allclose(pos[5], [swing.x[k], swing.y[k]], atol=1e-12)  # J6
    assert q[:, 5] == pytest.approx(0.0)  # swing foot flat
    assert swing.x[0] == pytest.approx(-g.step_length_m) and swing.x[-1] == pytest.approx(
        g.step_length_m)
    assert np.max(swing.y) == pytest.approx(g.foot_lift_m)
    assert np.min(swing.y) >= -1e-15  # never below the ground


def test_rates_and_accelerations_are_exact(plan: SingleSupportPlan) -> None:
    t = np.linspace(0.01, plan.duration_s - 0.01, 17)
    h = 1e-5
    q, w, a = plan.states(t)
    qp, wp, _ = plan.states(t + h)
    qm, wm, _ = plan.states(t - h)
    np.testing.assert_allclose(w, (qp - qm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(a, (wp - wm) / (2 * h), atol=2e-5)


def test_hip_moves_forward_monotonically(plan: SingleSupportPlan) -> None:
    t = np.linspace(0.0, plan.duration_s, 200)
    assert np.all(plan.hip(t).xd > 0)


def test_walking_pattern_is_c2_at_every_phase_boundary() -> None:
    # a step up needs a lower hip than the default for the swing knee to stay bent
    pattern = GaitPlanner(ESTIMATED).walking_pattern(
        GaitParameters(step_height_m=0.03, hip_height_m=0.84), 3)
    for pw in (pattern.hip_x, pattern.hip_y, pattern.body, *pattern.foot_x, *pattern.foot_y):
        jumps = pw.continuity_jumps(2)
        assert np.all(jumps < 1e-8), jumps
    g = pattern.plan.gait
    assert pattern.duration_s == pytest.approx(3 * g.step_time_s)
    # Mean forward speed over the steps is the objective speed.
    dx = float(pattern.hip_x(pattern.duration_s) - pattern.hip_x(0.0))
    assert dx / pattern.duration_s == pytest.approx(g.speed_m_per_s)
    # Each foot rests on its foothold in double support.
    t_ds = g.single_support_time_s + 0.5 * g.double_support_time_s
    assert float(pattern.foot_x[1](t_ds)) == pytest.approx(g.step_length_m)
    assert float(pattern.foot_y[1](t_ds)) == pytest.approx(g.step_height_m)


def test_suspended_gait_two_cycles_both_legs_step(suspended: SuspendedGait) -> None:
    g = suspended.pattern.plan.gait
    assert g.speed_m_per_s == pytest.approx(0.5 / 3.6) == SUSPENDED_SPEED_M_PER_S
    assert suspended.cycles == 2
    assert suspended.duration_s == pytest.approx(4 * g.step_length_m / g.speed_m_per_s)
    t = np.arange(0.0, suspended.duration_s, 0.001)
    q, w, a = suspended.states(t)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(a))
    mech = Mechanics(NOMINAL, "suspended")
    joints = q @ mech.rel_matrix.T + mech.rel_offset
    lim = np.radians(_limits_deg(NOMINAL))
    assert np.all(joints >= lim[:, 0]) and np.all(joints <= lim[:, 1])
    # Smooth: no jump between consecutive 1 ms samples.
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.01
    # Both ankles swing back and forth relative to the hip by the same amount, more
    # than a step length, and each lifts by the foot lift in its swing phases
    # (two per leg in two cycles).
    ankles = np.array([mech.joint_positions(x)[[0, 5]] for x in q[::20]])
    assert np.ptp(ankles[:, 0, 0]) == pytest.approx(np.ptp(ankles[:, 1, 0]), abs=1e-3)
    for leg in (0, 1):
        x, y = ankles[:, leg, 0], ankles[:, leg, 1]
        assert np.ptp(x) > g.step_length_m
        assert np.ptp(y) == pytest.approx(g.foot_lift_m, rel=0.05)
        lifted = y > y.min() + 0.5 * g.foot_lift_m
        assert np.count_nonzero(np.diff(lifted.astype(int)) == 1) + lifted[0] == 2


def test_tabulated_trajectory_samples_every_period(plan: SingleSupportPlan) -> None:
    tab = TabulatedTrajectory(plan, 500_000)
    assert len(tab) == math.floor(plan.duration_s / T_2KHZ) + 1
    q, w, a = plan.states(np.array([100 * T_2KHZ]))
    np.testing.assert_array_equal(tab.sample(100)[0], q[0])
    held = tab.sample(len(tab) + 10)
    np.testing.assert_array_equal(held[0], tab.q[-1])
    assert not held[1].any() and not held[2].any()


@pytest.mark.parametrize(("request_kw", "joint", "parameter"), [
    ({"step_length_m": 0.30}, "swing_knee", "step_length_m"),
    ({"step_length_m": 0.45}, "swing_knee", "step_length_m"),
    ({"foot_lift_m": 0.15}, "swing_knee", "foot_lift_m"),
    ({"hip_height_m": 0.70}, "swing_knee", "hip_height_m"),
    ({"speed_m_per_s": 0.8}, "stance_knee", "speed_m_per_s"),
])
def test_infeasible_requests_name_the_joint_and_the_parameter(
        request_kw: dict[str, float], joint: str, parameter: str) -> None:
    with pytest.raises(GaitInfeasibleError) as info:
        GaitPlanner(ESTIMATED).single_support(GaitParameters(**request_kw))
    err = info.value
    assert isinstance(err, ParameterError)
    assert (err.joint, err.parameter) == (joint, parameter)
    assert joint in str(err) and parameter in str(err)


# --- torques against the bands at pm (eqs. 4-7) -----------------------------------------------
@pytest.mark.parametrize(("pm_pa", "fix"), [(2.5e5, "lower the pm of stance_knee to at most"),
                                            (1.0e5, "raise the pm of stance_knee to at least")])
def test_a_pm_outside_the_joints_window_is_refused_naming_the_pm(pm_pa: float, fix: str) -> None:
    """The §5 gait holds at 2 bar; at 2.5 bar the knee's band has narrowed around its
    centring torque, at 1 bar it is too narrow: both name the knee's pm, with the window."""
    planner = GaitPlanner(ESTIMATED)
    with pytest.raises(GaitInfeasibleError) as info:
        planner.single_support(GaitParameters(), pm_pa)
    err = info.value
    assert (err.joint, err.parameter) == ("stance_knee", PM_PARAMETER)
    assert fix in str(err) and "N m" in str(err) and "t = " in str(err)
    window = re.search(r"holds the gait from ([0-9.]+) to ([0-9.]+) bar", str(err))
    assert window is not None
    low, high = (float(x) * 1e5 for x in window.groups())
    assert not low <= pm_pa <= high
    # inside the window it is accepted
    planner.single_support(GaitParameters(), [2e5, (low + high) / 2, 2e5, 2e5, 2e5, 2e5])


@pytest.mark.parametrize(("payload_kg", "speed", "parameter"), [
    (30.0, 0.2, PAYLOAD_PARAMETER),  # a heavier upper body: the knee is beyond any pm
    (18.0, 0.4, "speed_m_per_s"),  # the §5 body, twice the speed: the knee's dynamics
])
def test_a_torque_no_pm_holds_names_what_caused_it(payload_kg: float, speed: float,
                                                   parameter: str) -> None:
    params = with_payload_kg(ESTIMATED, payload_kg)
    assert payload_kg_of(params) == pytest.approx(payload_kg)
    with pytest.raises(GaitInfeasibleError) as info:
        GaitPlanner(params).single_support(GaitParameters(speed_m_per_s=speed), "auto")
    err = info.value
    assert (err.joint, err.parameter) == ("stance_knee", parameter)
    assert "at any pm" in str(err) and f"reduce {parameter}" in str(err)


def test_auto_pm_is_the_lowest_that_holds_the_band_and_tracks() -> None:
    planner = GaitPlanner(ESTIMATED)
    plan = planner.single_support(GaitParameters(), "auto")
    choice = plan.pm
    assert choice is not None and all(choice.auto)
    t = np.linspace(0.0, plan.duration_s, 301)
    demand = planner.torque_demand(plan, t)
    for j, pm in enumerate(choice.pm_pa):
        assert choice.low_pa[j] <= pm <= choice.high_pa[j]
        assert pm >= min(max(choice.low_pa[j], choice.tracking_pa[j]), choice.high_pa[j]) - 1e-9
        assert pm % PM_AUTO_STEP_PA == pytest.approx(0.0, abs=1e-6)
        # one grid step lower breaks the band or the tracking rule
        below = pm - PM_AUTO_STEP_PA
        assert below < choice.low_pa[j] or below < choice.tracking_pa[j]
    planner.resolve_pm(demand, list(choice.pm_pa), plan.gait)  # the choice itself is accepted
    # the §5 torques need less than the paper's 2 bar at the knee and the hips
    assert max(choice.pm_pa[1:5]) < 2e5
    # a joint given a pm keeps it, the others are chosen
    mixed = planner.resolve_pm(demand, [2e5, None, 2e5, 2e5, None, 2e5], plan.gait)
    assert mixed.pm_pa[0] == 2e5 and mixed.pm_pa[1] == choice.pm_pa[1]
    assert mixed.auto == (False, True, False, False, True, False)


def test_a_phase_is_checked_on_its_own_and_named() -> None:
    """The walking gait's generator checks each phase: the demand carries its name."""
    planner = GaitPlanner(ESTIMATED)
    plan = planner.single_support(GaitParameters())
    t = np.linspace(0.0, plan.duration_s, 101)
    demand = planner.torque_demand(plan, t, phase="single support 3")
    assert demand.tau_nm.shape == demand.t1_nm_per_pa.shape == (101, 6)
    with pytest.raises(GaitInfeasibleError, match=r"\(single support 3\)"):
        planner.resolve_pm(demand, 3.0e5, plan.gait)


def test_the_geometry_carries_both_gaits_and_the_earlier_one_did_not() -> None:
    """The design target (plant.params "gait_band"): the §5 gait at 2 bar and the §6
    hanging gait with the §5 step at 2.5 bar hold; with "fig4_line" neither does."""
    GaitPlanner(ESTIMATED).single_support(GaitParameters(), PM_SIMULATION_PA)
    GaitPlanner(ESTIMATED).suspended(SUSPENDED_GAIT, 1, PM_SUSPENDED_PA)
    assert SUSPENDED_GAIT.step_length_m == GaitParameters().step_length_m == 0.15
    old = ESTIMATED.with_joint_geometry("fig4_line")
    with pytest.raises(GaitInfeasibleError) as info:
        GaitPlanner(old).single_support(GaitParameters(), PM_SIMULATION_PA)
    assert info.value.joint == "stance_knee"
    with pytest.raises(GaitInfeasibleError) as info:
        GaitPlanner(old).suspended(SUSPENDED_GAIT, 1, PM_SUSPENDED_PA)
    assert info.value.joint.endswith(("_hip", "_ankle", "_knee"))


def test_the_stance_knee_torque_is_the_papers() -> None:
    """At the default hip height the §5 stance knee's perfect-tracking torque on the
    true robot lies in the paper's 15-40 N m of extension (Fig. 12)."""
    planner = GaitPlanner(NOMINAL)
    plan = planner.single_support(GaitParameters())
    demand = planner.torque_demand(plan, np.linspace(0.0, plan.duration_s, 301))
    knee = -demand.tau_nm[:, 1]  # extension is negative in our convention
    assert 15.0 <= knee.min() and knee.max() <= 40.0


def test_suspended_gait_beyond_the_muscles_at_its_pm_is_refused() -> None:
    with pytest.raises(GaitInfeasibleError) as info:
        GaitPlanner(ESTIMATED).suspended(SUSPENDED_GAIT, cycles=1, pm_pa=3.2e5)
    assert info.value.parameter == PM_PARAMETER and "lower the pm" in str(info.value)


@pytest.mark.parametrize("bad", [{"speed_m_per_s": 0.0}, {"step_length_m": -0.1},
                                 {"foot_lift_m": float("nan")},
                                 {"double_support_fraction": 1.0}])
def test_invalid_parameters_are_parameter_errors(bad: dict[str, float]) -> None:
    with pytest.raises(ParameterError, match=next(iter(bad))):
        GaitParameters(**bad)
