"""The walking plant's floor contact against physics: the contact law's properties,
statics of a standing robot, the energy balance, the RK4 step against the contact's
dynamics, stick, slip, rocking and falling."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant.ground import contact_force
from plant.params import GroundParams, IntegratorParams, PlantParams
from plant.walking import WalkingPlant
from plant.walking_integrator import WX_SHEAR
from tests.plant import walking_cases as wc

G = GroundParams()
POSE = wc.standing_pose()


def _params(**ground: float) -> PlantParams:
    return dataclasses.replace(PlantParams.default(), ground=GroundParams(**ground))


# --- the contact law (plant.ground) ------------------------------------------------------------
def test_contact_law_is_unilateral_bounded_by_coulomb_and_dissipative() -> None:
    rng = np.random.default_rng(21)
    k, c, mu, kt, ct = (G.stiffness_n_per_m, G.dissipation_s_per_m, G.friction_coefficient,
                        G.tangential_stiffness_n_per_m, G.tangential_damping_n_s_per_m)
    for _ in range(20_000):
        depth = rng.uniform(-2e-3, 5e-3)
        rate, slip, shear = rng.normal(0, 0.5), rng.normal(0, 0.05), rng.normal(0, 1e-3)
        fn, ft, dz, p_diss = contact_force(depth, rate, slip, shear, k, c, mu, kt, ct)
        assert fn >= 0.0 and (depth > 0 or fn == 0.0)  # pushes only, only when touching
        assert abs(ft) <= mu * fn * (1 + 1e-12)
        assert p_diss >= -1e-9 * (1 + abs(fn * rate) + abs(ft * slip))
        stick = kt * shear + ct * slip
        if abs(stick) > mu * fn:  # sliding: exactly Coulomb, against the stick force
            assert ft == pytest.approx(-math.copysign(mu * fn, stick), rel=1e-12)


def test_contact_law_is_continuous_at_stick_slip() -> None:
    k, c, mu, kt, ct = (G.stiffness_n_per_m, G.dissipation_s_per_m, G.friction_coefficient,
                        G.tangential_stiffness_n_per_m, G.tangential_damping_n_s_per_m)
    depth, shear = 1e-3, 2e-4
    fn = k * depth
    slip_edge = (mu * fn - kt * shear) / ct  # |k_t z + c_t v| = mu F_n
    for eps in (1e-9, 1e-7):
        below = contact_force(depth, 0.0, slip_edge - eps, shear, k, c, mu, kt, ct)
        above = contact_force(depth, 0.0, slip_edge + eps, shear, k, c, mu, kt, ct)
        assert abs(below[1] - above[1]) < 1.01 * ct * eps + 1e-9  # c_t dv, no jump
        assert abs(below[2] - above[2]) < 2 * eps + 1e-12


# --- statics -----------------------------------------------------------------------------------
def test_feet_together_split_heel_and_toe_by_the_lever_rule() -> None:
    """Feet flat side by side: the supports are two lines (heels, toes), so statics alone
    fixes the split: heels carry W (x_toe - x_G) / (x_toe - x_heel)."""
    plant = WalkingPlant()
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
    forces, points = plant.foot_forces(), plant.contact_points_m()
    x_g = plant.mechanics.centre_of_mass(plant.q)[0]
    x_heel, x_toe = points[0, 0], points[1, 0]
    heels = forces[0, 1] + forces[2, 1]
    assert heels == pytest.approx(weight * (x_toe - x_g) / (x_toe - x_heel), rel=1e-6)
    assert forces[:, 1].sum() == pytest.approx(weight, rel=1e-12)
    assert forces[0, 1] == pytest.approx(forces[2, 1], rel=1e-9)  # left = right
    fx, fy, cop, _ = plant.sensor_pins()
    assert cop == pytest.approx(x_g, abs=1e-9) and abs(fx) < 1e-9 * weight


def test_feet_apart_split_follows_statics_of_the_compliant_supports() -> None:
    """Four supports at four x: statics leaves two unknowns, the supports' compliance fixes
    them. A rigid body sinking by d0 and tilting by e on springs k: F_i = k (d0 + e (x_i - x_G));
    sum F = W and sum F (x_i - x_G) = 0 give d0 and e (linear), hence each force."""
    plant = WalkingPlant()
    plant.put_on_stand(wc.feet_apart_pose(math.radians(10.0)), np.full(12, 2e5), np.zeros(6))
    points, forces = plant.contact_points_m(), plant.foot_forces()
    assert np.all(forces[:, 1] > 0)
    x = points[:, 0] - plant.mechanics.centre_of_mass(plant.q)[0]
    weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
    k = plant.params.ground.stiffness_n_per_m
    d0, e = np.linalg.solve([[4 * k, k * x.sum()], [k * x.sum(), k * (x * x).sum()]],
                            [weight, 0.0])
    expected = k * (d0 + e * x)
    assert np.allclose(forces[:, 1], expected, rtol=1e-5)
    assert np.ptp(expected) > 0.1 * weight  # far from an even split (the body leans 10 deg)


def test_muscles_at_the_static_torques_hold_the_split() -> None:
    """The joint torques that hold the pose against the braced stand's contact forces
    (virtual work) balance the whole robot (residual ~0); set as muscle pressures (eq. 7) and
    let go, the robot stays: the feet keep their forces and the hip stays put for 1 s."""
    for pose in (POSE, wc.feet_apart_pose()):
        plant = WalkingPlant()
        plant.put_on_stand(pose, np.full(12, 2e5), np.zeros(6))
        forces0 = plant.foot_forces()
        tau, residual = plant.mechanics.static_joint_torques(plant.q, forces0)
        assert residual < 1e-9
        assert np.abs(tau).max() > 1.0  # not a trivial balance
        pressures = wc.statics_pressures(plant, pose)
        assert np.all((pressures > 0) & (pressures < plant.params.muscle.max_gauge_pa))
        plant.put_on_stand(pose, pressures, np.zeros(6))
        hip0 = np.array(plant.base_pose())
        plant.release()
        plant.advance_to(1_000_000_000)
        weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
        assert np.abs(plant.foot_forces() - forces0).max() < 1e-3 * weight
        assert np.abs(np.array(plant.base_pose()) - hip0).max() < 1e-5
        assert plant.fallen is None


# --- energy ------------------------------------------------------------------------------------
def _in_flight(muscles_attached: bool) -> WalkingPlant:
    plant = WalkingPlant(muscles_attached=muscles_attached)
    plant.place(np.radians([10, 30, -20, 5, 40, -10]), np.linspace(1e5, 3e5, 12),
                np.array([3.0, -2.0, 4.0, -5.0, 2.0, 1.0]), clearance_m=20.0,
                base_velocity=(1.0, 3.0, 2.0))
    return plant


@pytest.mark.parametrize("muscles_attached", [False, True])
def test_energy_is_conserved_without_contact(muscles_attached: bool) -> None:
    """In flight (no contact), gravity on: kinetic + potential (+ the closed chambers'
    P V/(n-1) + P_atm V) constant to 1e-9 of the energy over 1 s of tumbling."""
    plant = _in_flight(muscles_attached)

    def energy() -> float:
        return plant.mechanical_energy_j() + (plant.pneumatic_energy_j() if muscles_attached
                                              else 0.0)

    e0 = energy()
    worst = 0.0
    for k in range(1, 21):
        plant.advance_to(k * 50_000_000)
        worst = max(worst, abs(energy() - e0))
    assert np.abs(plant.w).max() > 2.0 and plant.foot_forces().max() == 0.0
    assert worst < 1e-9 * abs(e0), worst


@pytest.mark.parametrize("case", ["drop", "push"])
def test_energy_is_only_lost_in_contact(case: str) -> None:
    """Closed muscles, on the floor: mechanical + pneumatic + the contacts' elastic energy +
    what the floor dissipated - the push's work stays the initial energy (to 1e-6 of the
    robot's weight times 1 m), and the dissipated energy never decreases."""
    plant = WalkingPlant()
    pressures = wc.statics_pressures(plant, POSE)
    if case == "drop":
        plant.place(POSE, pressures, clearance_m=wc.DROP_M)
    else:
        plant.put_on_stand(POSE, pressures, np.zeros(6))
        plant.release()
        plant.apply_force(40.0)

    def parts() -> tuple[float, float]:
        stored = (plant.mechanical_energy_j() + plant.pneumatic_energy_j()
                  + plant.elastic_energy_j())
        return stored + plant.dissipated_energy_j - plant.external_work_j, stored

    e0, _ = parts()
    scale = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2 * 1.0
    worst, dissipated = 0.0, [0.0]
    for k in range(1, 201):
        plant.advance_to(k * 2_000_000)
        worst = max(worst, abs(parts()[0] - e0))
        dissipated.append(plant.dissipated_energy_j)
    assert np.all(np.diff(dissipated) >= -1e-12)
    if case == "drop":
        assert dissipated[-1] > 0.5  # the floor really took energy
    else:
        assert plant.external_work_j > 0.5  # the push really did work
    assert worst < 1e-6 * scale, worst


# --- the RK4 step against the contact ----------------------------------------------------------
@pytest.mark.slow
def test_rk4_step_resolves_the_contact() -> None:
    """Linearised along impacts at 1 m/s and on the toes with the full weight, every decaying
    mode of the mechanism with its contacts has h|lambda| <= 2 at h = 50 us (RK4's real-axis
    limit is 2.785: |R(h lambda)| <= 1) and every oscillating one is resolved by >= 20 steps per
    period (h omega <= 0.31: RK4's phase error is (h omega)^5 / 120 per step, 2e-5 of a
    period over a period; its amplitude error smaller still)."""
    h = PlantParams.default().integrator.step_ns * 1e-9
    for name, plant, duration_ns in wc.contact_cases():
        worst_decay, worst_omega, in_contact = 0.0, 0.0, False
        for t in range(1_000_000, duration_ns + 1, 1_000_000):
            plant.advance_to(t)
            in_contact |= plant.foot_forces()[:, 1].max() > 0
            z = h * np.linalg.eigvals(wc.jacobian(plant))
            decaying = z[z.real <= 0]
            assert np.all(wc.rk4_amplification(decaying) <= 1.0 + 1e-9), name
            worst_decay = max(worst_decay, np.abs(decaying).max())
            worst_omega = max(worst_omega, np.abs(z.imag).max())
        assert in_contact, name
        assert worst_decay <= 2.0, (name, worst_decay)
        assert worst_omega <= 2 * math.pi / 20, (name, worst_omega)


def test_halving_the_step_changes_a_drop_by_little() -> None:
    """The 5 cm drop at 50 us and at 10 us steps: the same impact (peak force within 0.5 %,
    the hip within 10 um over 0.15 s), so 50 us resolves it."""
    runs = []
    for step_ns in (50_000, 10_000):
        params = dataclasses.replace(PlantParams.default(),
                                     integrator=IntegratorParams(step_ns=step_ns))
        plant = WalkingPlant(params)
        plant.place(POSE, wc.statics_pressures(plant, POSE), clearance_m=0.0,
                    base_velocity=(0.0, -1.0, 0.0))
        hips, peak = [], 0.0
        for t in range(100_000, 150_000_001, 100_000):
            plant.advance_to(t)
            hips.append(plant.base_pose()[:2])
            peak = max(peak, plant.sensor_pins()[1])
        runs.append((np.array(hips), peak))
    (h50, p50), (h10, p10) = runs
    assert p50 > 3 * PlantParams.default().body.links[2].mass_kg * 9.81  # a real impact
    assert p50 == pytest.approx(p10, rel=5e-3)
    assert np.abs(h50 - h10).max() < 1e-5


# --- stick, slip, rocking, falling -------------------------------------------------------------
def test_feet_stick_below_the_friction_limit() -> None:
    """A 20 N push on the braced robot (mu W = 270 N): the robot sways on its soles' shear
    springs, but no sole slips - every point's anchor x - z (where its Coulomb slider sits)
    stays where it was, to 1 nm, over 3 s: no creep, unlike a velocity-regularised law."""
    plant = WalkingPlant()
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    plant.apply_force(20.0)

    def anchors() -> np.ndarray:
        return plant.contact_points_m()[:, 0] - plant.x[WX_SHEAR:WX_SHEAR + 4]

    start, moved = anchors(), 0.0
    for t in range(50_000_000, 3_000_000_001, 50_000_000):
        plant.advance_to(t)
        assert np.all(plant.foot_forces()[:, 1] > 0)  # heels and toes all loaded
        moved = max(moved, float(np.abs(plant.contact_points_m()[:, 0] - start).max()))
        assert np.abs(anchors() - start).max() < 1e-9
    assert moved > 2e-5  # the soles did shear (tens of um)
    assert 0.0 < -plant.sensor_pins()[0] < plant.params.ground.friction_coefficient * 340.0


def test_feet_slide_with_coulomb_friction_beyond_it() -> None:
    """mu = 0.1 and a 100 N push: the robot slides, the floor's force is -mu F_n."""
    plant = WalkingPlant(_params(friction_coefficient=0.1))
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    plant.apply_force(100.0, 0.0, 0.0)
    plant.advance_to(100_000_000)
    for t in (200_000_000, 300_000_000):
        plant.advance_to(t)
        fx, fy, _, _ = plant.sensor_pins()
        assert fx == pytest.approx(-0.1 * fy, rel=1e-6)
    assert plant.base_velocity()[0] > 0.3  # it accelerates: (100 - 34) N / 35 kg


def test_robot_rocks_onto_its_toes() -> None:
    """Pushed forward harder than the weight's moment about the toes, the braced robot lifts
    its heels: the toes carry the weight, the centre of pressure sits at the toe line, it
    tilts forward - and then falls."""
    plant = WalkingPlant()
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
    plant.apply_force(60.0)
    plant.advance_to(200_000_000)
    forces, points = plant.foot_forces(), plant.contact_points_m()
    assert forces[0, 1] == 0.0 and forces[2, 1] == 0.0
    assert forces[[1, 3], 1].sum() == pytest.approx(weight, rel=0.05)
    assert plant.sensor_pins()[2] == pytest.approx(points[1, 0], abs=1e-3)
    assert plant.base_pose()[2] > 0.0
    assert plant.fallen is None
    plant.advance_to(3_000_000_000)
    assert plant.fallen is not None


def test_a_fall_is_detected_with_what_touched_and_when() -> None:
    plant = WalkingPlant(muscles_attached=False)
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    plant.release()
    plant.advance_to(300_000_000)
    assert plant.fallen is None and plant.fall_time_ns is None
    plant.advance_to(1_000_000_000)
    assert plant.fallen is not None and "touched the floor" in plant.fallen
    assert 300_000_000 < plant.fall_time_ns < 1_000_000_000
    first = plant.fallen
    plant.advance_to(1_100_000_000)
    assert plant.fallen == first  # the first cause is kept
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    assert plant.fallen is None  # a new run


def test_tilting_past_the_limit_is_a_fall() -> None:
    plant = WalkingPlant(_params(fall_body_angle_rad=math.radians(10.0)))
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    plant.apply_force(80.0)
    plant.advance_to(2_000_000_000)
    assert plant.fallen is not None and "tilted past the limit of 10 deg" in plant.fallen
