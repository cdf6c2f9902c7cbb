"""Mechanics (eqs. 2, 9-11) against physics and against MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest

from plant.mechanics import Configuration, Mechanics
from plant.params import PlantParams
from plant.plant import LucyPlant
from tests.plant import mujoco_model

CONFIGS: tuple[Configuration, ...] = ("single_support", "suspended")


def _random_states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-np.pi, np.pi, 6), rng.uniform(-8.0, 8.0, 6)) for _ in range(n)]


@pytest.mark.parametrize("configuration", CONFIGS)
def test_mass_matrix_symmetric_positive_definite(configuration: Configuration) -> None:
    mech = Mechanics(configuration=configuration)
    for q, _ in _random_states(200, 1):
        D = mech.mass_matrix(q)
        assert np.array_equal(D, D.T)
        assert np.linalg.eigvalsh(D).min() > 1e-4


@pytest.mark.parametrize("configuration", CONFIGS)
def test_dynamics_agree_with_mujoco(configuration: Configuration) -> None:
    mech = Mechanics(configuration=configuration)
    model, T = mujoco_model.build(configuration)
    worst = {"D": 0.0, "bias": 0.0, "gravity": 0.0}
    for q, w in _random_states(120, 2):
        D_ref, bias_ref, g_ref = mujoco_model.dynamics(model, T, q, w)
        for name, ours, ref in (("D", mech.mass_matrix(q), D_ref),
                                ("bias", mech.bias(q, w), bias_ref),
                                ("gravity", mech.gravity(q), g_ref)):
            err = np.abs(ours - ref).max() / np.abs(ref).max()
            worst[name] = max(worst[name], err)
    assert max(worst.values()) < 1e-9, worst


@pytest.mark.parametrize("configuration", CONFIGS)
def test_kinematics_agree_with_mujoco(configuration: Configuration) -> None:
    import mujoco

    mech = Mechanics(configuration=configuration)
    model, T = mujoco_model.build(configuration)
    data = mujoco.MjData(model)
    # MuJoCo's bodies are in tree order; map our bodies (coordinate order) to them.
    # suspended: ours are shank_l, thigh_l, foot_l, thigh_r, ...; MuJoCo's thigh_l, shank_l, ...
    order = {"single_support": [1, 2, 3, 4, 5, 6], "suspended": [2, 1, 3, 4, 5, 6]}[configuration]
    for q, _ in _random_states(50, 3):
        data.qpos[:] = T @ q
        mujoco.mj_kinematics(model, data)
        ref = data.xipos[order][:, [0, 2]]
        assert np.allclose(mech.com_positions(q), ref, atol=1e-12)


def test_single_support_joint_positions_follow_the_links() -> None:
    mech = Mechanics()
    L = PlantParams.default().body.links
    q = np.radians([10.0, -5.0, 3.0, -20.0, 4.0, 2.0])
    J = mech.joint_positions(q)
    assert np.allclose(J[0], 0.0)
    assert np.isclose(np.linalg.norm(J[1] - J[0]), L[0].length_m)
    assert np.isclose(np.linalg.norm(J[2] - J[1]), L[1].length_m)
    assert np.allclose(J[2], J[3])
    assert np.isclose(np.linalg.norm(J[4] - J[3]), L[3].length_m)
    assert np.isclose(np.linalg.norm(J[5] - J[4]), L[4].length_m)
    # theta > 0: upper end forward of the lower end
    assert J[1][0] > 0 and J[1][1] > 0
    assert J[4][0] > J[3][0]  # swing thigh at -20 deg: knee ahead of the hip


def test_joint_angle_map_inverts() -> None:
    for configuration in CONFIGS:
        mech = Mechanics(configuration=configuration)
        joint = np.radians([5.0, 30.0, -10.0, -25.0, 40.0, 3.0])
        assert np.allclose(mech.joint_angles(mech.absolute_from_joint_angles(joint)), joint)
        tau = np.array([1.0, -2.0, 3.0, 0.5, -1.0, 2.0])
        assert np.allclose(mech.joint_torques(mech.generalized_forces(tau)), tau)


@pytest.mark.parametrize("configuration", CONFIGS)
def test_passive_chain_conserves_energy(configuration: Configuration) -> None:
    """No muscles, gravity on: total energy drift < 1e-6 relative over 2 s."""
    plant = LucyPlant(configuration=configuration, muscles_attached=False,
                      joint_angles_rad=np.radians([5.0, 30.0, -10.0, -25.0, 40.0, 3.0]))
    mech = plant.mechanics
    e0 = plant.mechanical_energy_j()
    scale = abs(e0) + mech.total_mass_kg * mech.gravity_mps2 * 1.0  # J, robot lifted 1 m
    worst = 0.0
    for k in range(1, 41):
        plant.advance_to(k * 50_000_000)
        worst = max(worst, abs(plant.mechanical_energy_j() - e0) / scale)
    assert np.abs(plant.w).max() > 1.0  # it really moved
    assert worst < 1e-6, worst


def test_zmp_static_pose_is_the_centre_of_gravity() -> None:
    mech = Mechanics()
    q = np.radians([4.0, -3.0, 2.0, -10.0, 5.0, 0.0])
    zero = np.zeros(6)
    m = mech.masses_kg
    x = mech.com_positions(q)[:, 0]
    expected = ((m * x).sum() + mech.stance_foot_mass_kg * mech.stance_foot_com[0]) / (
        m.sum() + mech.stance_foot_mass_kg)
    assert np.isclose(mech.zmp_x(q, zero, zero), expected, rtol=1e-12)


def test_ground_reaction_balances_momentum() -> None:
    """Ground force = rate of change of linear momentum + weight (finite differences)."""
    mech = Mechanics()
    rng = np.random.default_rng(4)
    q, w, wd = rng.normal(0, 0.3, 6), rng.normal(0, 2, 6), rng.normal(0, 5, 6)
    fx, fy, _ = mech.ground_reaction(q, w, wd)
    h = 1e-6
    m = mech.masses_kg

    def momentum(t: float) -> np.ndarray:
        qq, ww = q + w * t + 0.5 * wd * t * t, w + wd * t
        return (m[:, None] * mech.com_velocities(qq, ww)).sum(axis=0)

    dp = (momentum(h) - momentum(-h)) / (2 * h)
    weight = (m.sum() + mech.stance_foot_mass_kg) * mech.gravity_mps2
    assert np.allclose([fx, fy], [dp[0], dp[1] + weight], rtol=1e-6)


def test_estimated_parameters_differ_as_asked() -> None:
    nominal = PlantParams.default()
    est = nominal.with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)
    for a, b in zip(nominal.body.links, est.body.links, strict=True):
        assert np.isclose(b.mass_kg, 1.05 * a.mass_kg)
        assert np.isclose(b.com_m, 1.05 * a.com_m)
        assert np.isclose(b.inertia_kgm2, 1.10 * a.inertia_kgm2)
    q = np.radians([5.0, 0, 0, -10, 5, 0])
    assert not np.allclose(Mechanics(est).mass_matrix(q), Mechanics(nominal).mass_matrix(q))


@pytest.mark.parametrize("configuration", CONFIGS)
def test_integrator_right_hand_side_is_eq_11_with_muscle_torques(
        configuration: Configuration) -> None:
    """The RK4 kernel's accelerations equal D^-1 (B^T tau - C w - G) of Mechanics."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        plant = LucyPlant(configuration=configuration,
                          joint_angles_rad=rng.uniform(-0.3, 0.3, 6) + np.radians(
                              [0, 40, -10, -10, 40, 0]),
                          gauge_pressures_pa=rng.uniform(0, 3.5e5, 12))
        plant.reset(plant.joint_angles_rad(), plant.gauge_pressures_pa(), rng.normal(0, 2, 6))
        dx, tau = plant.derivatives()
        mech = plant.mechanics
        expected = mech.accelerations(plant.q, plant.w, mech.generalized_forces(tau))
        assert np.allclose(dx[6:12], expected, rtol=1e-10, atol=1e-9)
        joints = plant.joint_angles_rad()
        p = plant.gauge_pressures_pa()
        for k, jt in enumerate(plant.joints):
            assert tau[k] == pytest.approx(jt.torque_nm(joints[k], p[2 * k], p[2 * k + 1]),
                                           rel=1e-10, abs=1e-9)


def test_compiled_ground_reaction_equals_the_reference() -> None:
    mech = Mechanics()
    rng = np.random.default_rng(9)
    for _ in range(20):
        q, w, wd = rng.normal(0, 0.4, 6), rng.normal(0, 2, 6), rng.normal(0, 5, 6)
        assert np.allclose(mech.ground_reaction_fast(q, w, wd), mech.ground_reaction(q, w, wd),
                           rtol=1e-12, atol=1e-12)
    plant = LucyPlant(joint_angles_rad=np.radians([3.0, 25.0, -12.0, -18.0, 30.0, 0.0]))
    out = plant.outputs()
    fx, fy, cop, body = plant.sensor_values()
    assert (fx, fy) == pytest.approx(out.ground_force_n) and cop == pytest.approx(out.cop_x_m)
    assert body == out.body_angle_rad
