"""The floating base (plant.floating) against MuJoCo, the bolted single-support and the
suspended mechanics of plant.mechanics, and the walking kernel against both."""

from __future__ import annotations

import numpy as np
import pytest

from plant.floating import ANGLE_BLOCKS, B7, N_DOF, FloatingMechanics
from plant.mechanics import Mechanics
from plant.params import BodyParams
from plant.plant import LucyPlant
from plant.walking import WalkingPlant
from plant.walking_integrator import WX_BASE, WX_BASE_RATE
from tests.plant import mujoco_model

MECH = FloatingMechanics()


def _random_states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 7)]),
             rng.uniform(-8.0, 8.0, N_DOF)) for _ in range(n)]


def test_dynamics_agree_with_mujoco() -> None:
    """D, C w and G of the 9-DOF floating robot vs MuJoCo's planar model (slide x, slide z,
    hinge at the hip, relative hinges), 120 random states: <= 1e-9 relative."""
    model = mujoco_model.build_floating()
    worst = {"D": 0.0, "bias": 0.0, "gravity": 0.0}
    for q, v in _random_states(120, 11):
        D_ref, bias_ref, g_ref = mujoco_model.dynamics(model, mujoco_model.T_FLOATING, q, v)
        D, bias, grav = MECH.dynamics(q, v)
        for name, ours, ref in (("D", D, D_ref), ("bias", bias, bias_ref),
                                ("gravity", grav, g_ref)):
            worst[name] = max(worst[name], np.abs(ours - ref).max() / np.abs(ref).max())
    assert max(worst.values()) < 1e-9, worst


def test_kinematics_agree_with_mujoco() -> None:
    import mujoco

    model = mujoco_model.build_floating(stiffness_per_s2=1.0)  # with the contact spheres
    data = mujoco.MjData(model)
    names = ["left_heel", "left_toe", "right_heel", "right_toe"]
    for q, _ in _random_states(30, 12):
        data.qpos[:] = mujoco_model.T_FLOATING @ q
        mujoco.mj_kinematics(model, data)
        for i, name in enumerate(names):
            foot, end = name.split("_")
            gid = model.geom(f"foot_{foot[0]}_{end}").id
            # the sphere's centre sits SPHERE_M above the sole point along the foot's normal
            normal = data.geom_xmat[gid].reshape(3, 3)[:, 2]
            sole = data.geom_xpos[gid] - mujoco_model.SPHERE_M * normal
            assert np.allclose(MECH.contact_points(q)[i], sole[[0, 2]], atol=1e-12)
        bodies = ["upper_body", "shank_l", "thigh_l", "foot_l", "thigh_r", "shank_r", "foot_r"]
        ref = np.array([data.xipos[model.body(b).id][[0, 2]] for b in bodies])
        assert np.allclose(MECH.com_positions(q), ref, atol=1e-12)


def test_mass_matrix_is_positive_definite_and_block_diagonal_in_the_angles() -> None:
    for q, _ in _random_states(200, 13):
        D = MECH.mass_matrix(q)
        assert np.array_equal(D, D.T)
        assert np.linalg.eigvalsh(D).min() > 1e-4
        angles = D[2:, 2:]
        mask = np.zeros((7, 7), bool)
        for s0, n in ANGLE_BLOCKS:
            mask[s0:s0 + n, s0:s0 + n] = True
        assert np.all(angles[~mask] == 0.0)  # exact: the kernel solves block by block


@pytest.mark.parametrize("body_angle", [0.0, 0.3])
def test_pinned_base_is_the_suspended_configuration(body_angle: float) -> None:
    """With the hip and the upper body held, the leg rows are the suspended configuration's
    D, C w, G (§6) for the same body angle: <= 1e-12 relative."""
    mech = FloatingMechanics(BodyParams(suspended_body_angle_rad=body_angle))
    susp = Mechanics(BodyParams(suspended_body_angle_rad=body_angle), "suspended")
    rng = np.random.default_rng(14)
    for _ in range(50):
        legs, rates = rng.uniform(-np.pi, np.pi, 6), rng.uniform(-8, 8, 6)
        q = np.concatenate([rng.uniform(-1, 1, 2), [body_angle], legs])
        v = np.concatenate([[0.0, 0.0, 0.0], rates])
        D, bias, grav = mech.dynamics(q, v)
        for ours, ref in ((D[3:, 3:], susp.mass_matrix(legs)), (bias[3:], susp.bias(legs, rates)),
                          (grav[3:], susp.gravity(legs))):
            assert np.allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        joints = mech.joint_angles(mech.phi_from_q(q))
        assert np.allclose(joints, susp.joint_angles(legs), atol=1e-12)


def _single_support_state(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A random single-support state and the floating state with the same motion, the left
    foot flat and still at the ankle (Table 1's stance leg is our left leg)."""
    ss = Mechanics()
    q_ss = rng.uniform(-0.6, 0.6, 6) + np.radians([5, -10, 0, -20, -5, 0])
    w_ss = rng.uniform(-3, 3, 6)
    hip = ss.joint_positions(q_ss)[2]
    # d(hip)/dt: the hip is J3 = sum of the stance links' axes
    L = BodyParams().links
    hip_v = (L[0].length_m * w_ss[0] * np.array([np.cos(q_ss[0]), -np.sin(q_ss[0])])
             + L[1].length_m * w_ss[1] * np.array([np.cos(q_ss[1]), -np.sin(q_ss[1])]))
    # ours: [x, y, body, ls, lt, lf, rt, rs, rf]; theirs [shank_st, thigh_st, body, thigh_sw,
    # shank_sw, foot_sw]
    q = np.array([hip[0], hip[1], q_ss[2], q_ss[0], q_ss[1], 0.0, q_ss[3], q_ss[4], q_ss[5]])
    v = np.array([hip_v[0], hip_v[1], w_ss[2], w_ss[0], w_ss[1], 0.0, w_ss[3], w_ss[4],
                  w_ss[5]])
    return q_ss, w_ss, q, v


def test_bolted_stance_foot_is_the_single_support_mechanics() -> None:
    """The floating robot with its left foot held flat at the ankle (three constraints:
    ankle x, y and the foot's angle, Lagrange multipliers) moves as the paper's
    single-support model (eqs. 10-11) under the same joint torques: <= 1e-9 relative."""
    ss = Mechanics()
    rng = np.random.default_rng(15)
    K_ankle = MECH.K_points["left_ankle"]
    worst = 0.0
    for _ in range(40):
        q_ss, w_ss, q, v = _single_support_state(rng)
        tau = rng.uniform(-40, 40, 6)
        a_ss = ss.accelerations(q_ss, w_ss, ss.generalized_forces(tau))
        D, bias, grav = MECH.dynamics(q, v)
        Q = MECH.generalized_forces(tau)
        e = np.exp(-1j * q[2:])
        J = np.zeros((3, N_DOF))
        J[0, 0] = J[1, 1] = 1.0
        d_ankle = -1j * K_ankle * e
        J[0, 2:], J[1, 2:] = d_ankle.real, d_ankle.imag
        J[2, 5] = 1.0  # the left foot's angle
        jdot_v = -(K_ankle * e * v[2:] ** 2).sum()  # d/dt(J) v of the ankle
        kkt = np.block([[D, J.T], [J, np.zeros((3, 3))]])
        rhs = np.concatenate([Q - bias - grav, [-jdot_v.real, -jdot_v.imag, 0.0]])
        a = np.linalg.solve(kkt, rhs)[:N_DOF]
        ours = a[[3, 4, 2, 6, 7, 8]]
        worst = max(worst, np.abs(ours - a_ss).max() / np.abs(a_ss).max())
    assert worst < 1e-9, worst


def test_kernel_accelerations_solve_the_equations_of_motion() -> None:
    """The RK4 kernel's accelerations (block elimination, plant.walking_integrator) equal
    D^-1 (B7^T tau + sum J_i^T F_i + external - C w - G) solved densely by numpy, with the
    kernel's own muscle torques and contact forces, at random states in contact."""
    rng = np.random.default_rng(16)
    plant = WalkingPlant()
    for _ in range(30):
        pose = np.radians([10, 20, -10, -10, 20, 10]) + rng.normal(0, 0.1, 6)
        plant.place(pose, rng.uniform(0.5e5, 3e5, 12), rng.normal(0, 0.2, 6),
                    body_angle_rad=rng.normal(0, 0.2), clearance_m=-rng.uniform(1e-3, 3e-3),
                    base_velocity=tuple(rng.normal(0, 0.1, 3)))
        force = (rng.normal(0, 50), rng.normal(0, 50), rng.uniform(0, 0.45))
        plant.apply_force(*force)
        dx, tau = plant.derivatives()
        q, v = plant.q, plant.w
        forces = plant.foot_forces()
        assert forces[:, 1].max() > 0  # in contact
        Q = MECH.generalized_forces(tau) + np.einsum("ikj,ik->j", MECH.contact_jacobians(q),
                                                     forces)
        fx, fy, h = force
        Q[0] += fx
        Q[1] += fy
        Q[2] += h * (fx * np.cos(q[2]) - fy * np.sin(q[2]))
        a = MECH.accelerations(q, v, Q)
        ours = np.concatenate([dx[WX_BASE_RATE:WX_BASE_RATE + 3], dx[6:12] + dx[WX_BASE_RATE + 2]])
        assert np.allclose(ours, a, rtol=1e-9, atol=1e-9 * np.abs(a).max())
        assert np.allclose(dx[WX_BASE:WX_BASE + 3], v[:3])


def test_braced_robot_moves_as_one_rigid_body() -> None:
    """Held braced, the accelerations are those of the rigid robot: S^T D S b = S^T f with
    S the rigid motions (x, y, and every angle turning together)."""
    rng = np.random.default_rng(17)
    plant = WalkingPlant()
    S = np.zeros((N_DOF, 3))
    S[0, 0] = S[1, 1] = 1.0
    S[2:, 2] = 1.0
    for _ in range(10):
        pose = np.radians([10, 20, -10, -10, 20, 10]) + rng.normal(0, 0.1, 6)
        plant.place(pose, 2e5, hold="braced", body_angle_rad=rng.normal(0, 0.2),
                    clearance_m=-rng.uniform(0, 3e-3), base_velocity=tuple(rng.normal(0, 0.3, 3)))
        dx, tau = plant.derivatives()
        q, v = plant.q, plant.w
        assert np.allclose(v[3:], v[2])  # the legs turn with the upper body
        D, bias, grav = MECH.dynamics(q, v)
        f = (MECH.generalized_forces(tau) - bias - grav
             + np.einsum("ikj,ik->j", MECH.contact_jacobians(q), plant.foot_forces()))
        b = np.linalg.solve(S.T @ D @ S, S.T @ f)
        assert np.allclose(dx[WX_BASE_RATE:WX_BASE_RATE + 3], b, rtol=1e-9, atol=1e-9)
        assert np.all(dx[0:12] == 0.0)


def test_muscles_are_lucy_plants() -> None:
    """The walking kernel's joint torques and chamber derivatives equal LucyPlant's
    (suspended, the same joint angles, rates, pressures, masses and valves): one source."""
    rng = np.random.default_rng(18)
    walking = WalkingPlant()
    lucy = LucyPlant(configuration="suspended")
    for _ in range(20):
        joints = np.radians([0, 40, -10, -10, 40, 0]) + rng.uniform(-0.3, 0.3, 6)
        rates = rng.normal(0, 2, 6)
        pressures = rng.uniform(0, 3.5e5, 12)
        walking.place(joints, pressures, rates, body_angle_rad=rng.normal(0, 0.3),
                      clearance_m=1.0, base_velocity=tuple(rng.normal(0, 1, 3)))
        lucy.reset(joints, pressures, rates)
        ports = rng.integers(0, 4096, 6)
        for plant in (walking, lucy):
            for k, port in enumerate(ports):
                plant._apply_port(k, int(port))
        dx_w, tau_w = walking.derivatives()
        dx_l, tau_l = lucy.derivatives()
        assert np.allclose(tau_w, tau_l, rtol=1e-12, atol=1e-9)
        assert np.allclose(dx_w[12:38], dx_l[12:38], rtol=1e-10, atol=1e-12)
        assert np.allclose(walking.joint_angles_rad(), joints, atol=1e-12)
        assert np.allclose(walking.joint_rates_rad_s(), rates, atol=1e-12)


def test_joint_matrix_is_the_suspended_one() -> None:
    """B7 over the seven absolute angles is the suspended B with the body as a coordinate."""
    susp = Mechanics(configuration="suspended")
    assert np.array_equal(B7[:, 1:], susp.rel_matrix)
    assert np.array_equal(B7.sum(axis=1), np.zeros(6))  # relative angles: rigid turns are free
