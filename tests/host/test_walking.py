"""The walk generator on the ground (host_pc.walking): preview control, the plan, the
double-support load distribution against the floating-base statics, the role mapping."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from host_pc.errors import GaitInfeasibleError
from host_pc.gait import GaitParameters
from host_pc.walking import (
    LEFT,
    PHASE_DOUBLE,
    REVERSED,
    RIGHT,
    GroundPlan,
    GroundPlanner,
    PreviewController,
    double_support_torques,
    root_coordinates,
    root_mechanics,
)
from plant.floating import FloatingMechanics
from plant.params import PlantParams

PARAMS = PlantParams.default()


@pytest.fixture(scope="module")
def plan() -> GroundPlan:
    return GroundPlanner(PARAMS).plan(GaitParameters(), n_steps=4)


def test_preview_control_tracks_a_zmp_step_and_previews_it() -> None:
    """The cart-table servo (Kajita 2003): the cart's ZMP follows a 0.15 m step of its
    reference to within a few mm after it settles, and starts moving before the step
    (preview); the state ends at rest over the new ZMP."""
    pc = PreviewController(z_c_m=0.8, g_mps2=9.81)
    n = 800  # 4 s at 5 ms
    ref = np.where(np.arange(n) * pc.dt_s >= 2.0, 0.15, 0.0)
    states, jerks = pc.run(ref)
    zmp = states[:, 0] - 0.8 / 9.81 * states[:, 2]
    assert np.abs(zmp[:80]).max() < 1e-12  # at rest until the step enters the 1.6 s preview
    assert states[380, 0] > 0.005  # moves ahead of the step at 2.0 s (row 400)
    assert abs(states[-1, 0] - 0.15) < 1e-3 and abs(states[-1, 1]) < 1e-3
    assert np.abs(zmp[450:] - 0.15).max() < 0.01
    # the states are the exact integral of the held jerks (the piecewise cubic)
    dt = pc.dt_s
    x1 = states[:-1, 0] + states[:-1, 1] * dt + states[:-1, 2] * dt**2 / 2 + jerks[:-1] * dt**3 / 6
    assert np.abs(x1 - states[1:, 0]).max() < 1e-12


def test_plan_keeps_the_multibody_zmp_on_its_reference(plan: GroundPlan) -> None:
    """The whole-body ZMP (eq. 2 on the model) of the planned motion follows the
    reference within 3 mm once the start's transient (the cart starting from rest,
    first 0.05 s) is over; the reference lies inside the support polygon."""
    late = plan.t_s > 0.05
    assert np.abs(plan.zmp_plan_m - plan.zmp_ref_m)[late].max() < 3e-3
    assert np.abs(plan.zmp_plan_m - plan.zmp_ref_m).max() < 0.03


def test_plan_rates_and_accelerations_are_the_derivatives(plan: GroundPlan) -> None:
    h = plan.period_s
    dq = (plan.q[2:] - plan.q[:-2]) / (2 * h)
    dw = (plan.w[2:] - plan.w[:-2]) / (2 * h)
    assert np.abs(dq - plan.w[1:-1]).max() < 1e-3
    assert np.abs(dw - plan.wdot[1:-1]).max() < 0.05 * np.abs(plan.wdot).max()
    assert np.abs(plan.q[:, 2]).max() == 0.0  # the upper body upright


def test_footsteps_alternate_and_roles_swap_at_touch_down(plan: GroundPlan) -> None:
    steps = plan.steps
    assert [s.swing for s in steps] == [RIGHT, LEFT, RIGHT, LEFT]
    assert [round(s.length_m, 9) for s in steps] == [0.15, 0.15, 0.15, 0.0]
    for s in steps:
        k = int(round(s.t_touch_s / plan.period_s)) + 1
        assert plan.root[k] == s.swing and plan.phase[k] == PHASE_DOUBLE
        assert plan.other_share[k] > 0.99  # the weight still on the old stance foot
    # each swing foot flat and on the floor at both ends: its ankle back at height
    assert plan.ankle_x_m[-1, LEFT] == pytest.approx(plan.ankle_x_m[-1, RIGHT])


def test_root_coordinates_are_the_unit_order_reversed(plan: GroundPlan) -> None:
    """Right foot standing: the single-support model's stance..swing joints are the
    physical units reversed (left ankle .. right ankle -> right ankle .. left ankle)."""
    left, right = root_mechanics(PARAMS)
    for k in (0, len(plan.t_s) // 3, len(plan.t_s) - 1):
        q = plan.q[k]
        phys = left.joint_angles(q)
        assert np.allclose(right.joint_angles(root_coordinates(q)), phys[REVERSED])
    # the right-rooted model has the legs' links exchanged: its stance shank is link 5
    assert right.masses_kg[0] == PARAMS.body.links[4].mass_kg


@pytest.mark.parametrize("share", [0.0, 0.3, 0.7])
def test_double_support_torques_hold_the_load_share_the_plant_sees(share: float) -> None:
    """At rest in double support the host's torques (the single-support model with the
    other foot carrying ``share`` of the weight at the common centre-of-pressure
    offset) equal the floating base's statics (plant.floating, virtual work) under
    those contact forces: an independent derivation of the same distribution."""
    planner = GroundPlanner(PARAMS)
    walk = planner.plan(GaitParameters(), n_steps=2)
    k = int(round(walk.steps[0].t_touch_s / walk.period_s)) + 40  # feet 0.15 m apart
    mech = root_mechanics(PARAMS)[RIGHT]
    q = root_coordinates(walk.q[k])
    zero = np.zeros(6)
    x_other = float(mech.joint_positions(q)[5, 0])
    tau_host = double_support_torques(mech, q, zero, zero, share, x_other)[REVERSED]
    # the same pose on the floating base, forces split between each foot's heel and toe
    fm = FloatingMechanics(PARAMS)
    weight = fm.total_mass_kg * fm.gravity_mps2
    _, _, x_z = mech.ground_reaction(q, zero, zero)
    e = x_z - share * x_other  # each foot's centre of pressure from its ankle
    body = PARAMS.body
    theta = mech.joint_angles(q)[REVERSED]
    qf = fm.q_from_phi(fm.phi_from_joint_angles(theta), np.array([0.0, 1.0, 0.0]))
    forces = np.zeros((4, 2))
    for foot, load in ((RIGHT, (1 - share) * weight), (LEFT, share * weight)):
        toe = (e + body.foot_heel_m) / (body.foot_heel_m + body.foot_toe_m)
        forces[2 * foot, 1] = load * (1 - toe)
        forces[2 * foot + 1, 1] = load * toe
    tau_plant, residual = fm.static_joint_torques(qf, forces)
    assert residual < 1e-6 * weight
    assert np.allclose(tau_host, tau_plant, atol=1e-6 * weight), (tau_host, tau_plant)


def test_an_infeasible_walk_names_the_parameter() -> None:
    planner = GroundPlanner(PARAMS)
    with pytest.raises(GaitInfeasibleError) as exc:
        planner.plan(replace(GaitParameters(), hip_height_m=0.95), n_steps=2)
    assert exc.value.parameter == "hip_height_m"
    with pytest.raises(GaitInfeasibleError) as exc:
        planner.plan(GaitParameters(), n_steps=2, pm_pa=3.2e5)
    assert exc.value.parameter == "pm_pa" and "support" in str(exc.value)
    with pytest.raises(GaitInfeasibleError) as exc:
        planner.plan(replace(GaitParameters(), step_height_m=0.02), n_steps=2)
    assert exc.value.parameter == "step_height_m"


def test_auto_pm_holds_every_phase() -> None:
    walk = GroundPlanner(PARAMS).plan(GaitParameters(), n_steps=2, pm_pa="auto")
    assert walk.pm is not None and all(walk.pm.auto)
    for p, lo, hi in zip(walk.pm.pm_pa, walk.pm.low_pa, walk.pm.high_pa, strict=True):
        assert lo - 1e-6 <= p <= hi + 1e-6
    assert math.isfinite(sum(walk.pm.pm_pa))


# --- the controller's touch-down and roles (host_pc.walking_control) ------------------------
def _walking_controller() -> object:
    from hil_tests.pytest_plugin import SCENARIOS
    from hil_tests.scenario import load_scenario
    from hil_tests.spec import build_host, spec_from_scenario
    return build_host(spec_from_scenario(load_scenario(SCENARIOS / "walk_ground.toml")))[1]


def _sensor(tick: int, left_n: float, right_n: float) -> object:
    from types import SimpleNamespace

    from bus import regmap

    def word(force_n: float) -> int:
        return int(round(force_n / regmap.N_PER_FORCE_LSB)) & 0xFFFF

    return SimpleNamespace(sensor=SimpleNamespace(tick=tick, fy_left=word(left_n),
                                                  fy_right=word(right_n)))


def test_an_early_touch_down_waits_for_the_plan_and_the_root_for_half_the_weight() -> None:
    """The right foot's force 50 ms before its planned touch-down: detected then (the
    statistic), but the weight transfer starts at the planned instant, on the plan's
    share, and the model's root moves to the right foot only once it carries more than
    half; a step without force follows the clock 20 ms late."""
    from host_pc.walking_control import TOUCHDOWN_LATE_S
    c = _walking_controller()
    plan = c.plan  # type: ignore[attr-defined]
    st = plan.steps[0]
    dt = plan.period_s
    k0 = int(round((st.t_touch_s - 0.05) / dt))
    k_mid = int(round((st.t_touch_s + st.t_end_s) / 2 / dt))
    seen = []
    for k in range(k0 - 10, k_mid + 20):
        t = k * dt
        shares = c._roles(_sensor(k, 300.0, 50.0 if k >= k0 else 0.0), t)  # type: ignore[attr-defined]
        seen.append((t, c._next, c.root, shares[RIGHT]))  # type: ignore[attr-defined]
    assert c.walk.touchdown_s[0] == pytest.approx((k0 + 1) * dt)  # type: ignore[attr-defined]
    for t, nxt, root, right in seen:
        if t < st.t_touch_s:
            assert nxt == 0 and root == LEFT and right == 0.0
        else:
            assert nxt == 1
            row = int(round(t / dt))
            assert right == pytest.approx(1.0 - plan.other_share[row], abs=0.01)
            assert root == (RIGHT if right > 0.5 else LEFT), (t, right)
    assert seen[-1][2] == RIGHT
    # the next step's foot never touches: the clock, TOUCHDOWN_LATE_S after its plan
    nxt = plan.steps[1]
    k = k_mid + 20
    while c._next == 1:  # type: ignore[attr-defined]
        c._roles(_sensor(k, 0.0, 300.0), k * dt)  # type: ignore[attr-defined]
        k += 1
    assert (k - 1) * dt == pytest.approx(nxt.t_touch_s + TOUCHDOWN_LATE_S, abs=dt)
    assert c.walk.by_clock == 1 and c.walk.touchdown_s[1] is None  # type: ignore[attr-defined]
