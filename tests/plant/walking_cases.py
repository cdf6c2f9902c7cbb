"""Shared set-ups of the walking plant's tests: standing pressures, the closed muscles as
springs, the MuJoCo twin with a comparable contact, and runs of both on one time grid.

Run as a script (``./dev python -m tests.plant.walking_cases [--plot PNG]``) it prints the
validation figures of docs/model.md ("Walking plant") and draws its comparison figure.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.integrate import solve_ivp

from host_pc.delta_p import DeltaPUnit
from plant.floating import B7
from plant.params import PlantParams
from plant.walking import STANDING_POSE_DEG, WalkingPlant
from plant.walking_integrator import WX_BASE, WX_SHEAR
from tests.plant import mujoco_model

PM_PA = 2.0e5
#: The reference impact speed of the MuJoCo contact's damping: a 3 cm drop.
DROP_M = 0.03
V_IMPACT_M_S = math.sqrt(2 * 9.81 * DROP_M)


def standing_pose() -> np.ndarray:
    return np.radians(STANDING_POSE_DEG)


def interleave(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    out = np.empty(12)
    out[0::2], out[1::2] = p1, p2
    return out


def statics_pressures(plant: WalkingPlant, pose: np.ndarray, pm_pa: float = PM_PA,
                      ) -> np.ndarray:
    """Gauge pressures (12) whose torques hold ``pose`` standing on the floor: the braced
    stand's contact forces, the static joint torques they imply (virtual work,
    ``FloatingMechanics.static_joint_torques``), the delta-p unit of eq. 7 at ``pm_pa``.
    Leaves ``plant`` braced on the floor in ``pose``."""
    plant.put_on_stand(pose, np.full(12, pm_pa), np.zeros(6))
    tau, _ = plant.mechanics.static_joint_torques(plant.q, plant.foot_forces())
    out = DeltaPUnit(plant.joints, pm_pa, plant.params.muscle.max_gauge_pa).compute(pose, tau)
    return interleave(out.p1_des_pa, out.p2_des_pa)


def closed_muscle_torques(plant: WalkingPlant) -> Callable[[np.ndarray], np.ndarray]:
    """Joint torques (unit order) of the twelve muscles closed at the plant's current state:
    each chamber polytropic, P V^n = P0 V0^n (eq. 12 without flow), tau = p1 t1 - p2 t2
    (eq. 4) - the muscles as springs of the joint angles, for an engine without them."""
    pn = plant.params.pneumatics
    p0_abs = pn.atmosphere_pa + plant.gauge_pressures_pa()
    v0 = plant.muscle_volumes_m3()
    n = pn.polytropic_n
    joints = plant.joints

    def torques(theta: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        for k, joint in enumerate(joints):
            v1, v2 = joint.volumes_m3(float(theta[k]))
            t1, t2 = joint.torque_functions(float(theta[k]))
            p1 = p0_abs[2 * k] * (v0[2 * k] / v1) ** n - pn.atmosphere_pa
            p2 = p0_abs[2 * k + 1] * (v0[2 * k + 1] / v2) ** n - pn.atmosphere_pa
            out[k] = p1 * t1 - p2 * t2
        return out

    return torques


def hunt_crossley_restitution(dissipation_times_speed: float) -> float:
    """Coefficient of restitution of the linear Hunt-Crossley law F = k d (1 + c dd/dt) for
    an impact at speed v, which depends on c v only (a mass on the law, scipy)."""
    def f(_t: float, y: np.ndarray) -> list[float]:
        d, v = y
        force = max(0.0, d * (1.0 + dissipation_times_speed * v)) if d > 0 else 0.0
        return [v, -force]

    def out(_t: float, y: np.ndarray) -> float:
        return float(y[0])

    out.terminal = True  # type: ignore[attr-defined]
    out.direction = -1  # type: ignore[attr-defined]
    sol = solve_ivp(f, (0.0, 100.0), [1e-12, 1.0], events=out, rtol=1e-10, atol=1e-14,
                    max_step=1e-2)
    return float(-sol.y[1, -1])


@dataclass(frozen=True)
class MujocoContact:
    """MuJoCo's soft contact chosen to match ours (mass-normalised, per contact point)."""

    stiffness_per_s2: float
    damping_per_s: float
    restitution: float


def matching_contact(plant: WalkingPlant) -> MujocoContact:
    """MuJoCo's direct solref from our contact law: stiffness k / m_ref with m_ref the mass
    per point when the robot stands on its four points (m / 4); damping for a linear
    spring-damper with our law's restitution at the reference impact (a 3 cm drop):
    zeta = -ln e / sqrt(pi^2 + ln^2 e), damping = 2 zeta sqrt(stiffness)."""
    g = plant.params.ground
    m_ref = plant.mechanics.total_mass_kg / 4
    stiffness = g.stiffness_n_per_m / m_ref
    e = hunt_crossley_restitution(g.dissipation_s_per_m * V_IMPACT_M_S)
    zeta = -math.log(e) / math.sqrt(math.pi ** 2 + math.log(e) ** 2)
    return MujocoContact(stiffness, 2 * zeta * math.sqrt(stiffness), e)


def mujoco_twin(plant: WalkingPlant) -> mujoco.MjModel:
    """The MuJoCo robot with the matching contact, same friction coefficient, RK4, 50 us."""
    c = matching_contact(plant)
    return mujoco_model.build_floating(plant.params.body, stiffness_per_s2=c.stiffness_per_s2,
                                       damping_per_s=c.damping_per_s,
                                       friction=plant.params.ground.friction_coefficient,
                                       timestep_s=plant.params.integrator.step_ns * 1e-9)


@dataclass(frozen=True)
class Run:
    """Samples of a run: time (s), q (9, plant.floating), floor force on the robot (F_x, F_y)."""

    t_s: np.ndarray
    q: np.ndarray
    force_n: np.ndarray


#: A push: (start s, end s, F_x N) at the upper body's centre of gravity.
Push = tuple[float, float, float]


def _pushing(push: Push | None, t_s: float) -> float:
    return push[2] if push is not None and push[0] <= t_s + 1e-12 < push[1] else 0.0


def run_plant(plant: WalkingPlant, duration_s: float, every_s: float,
              push: Push | None = None) -> Run:
    """Run the plant from now, sampling every ``every_s``."""
    t0 = plant.t_ns
    step_ns = int(round(every_s * 1e9))
    n = int(round(duration_s / every_s))
    rows = []
    for i in range(n + 1):
        fx, fy, _, _ = plant.sensor_pins()
        rows.append((i * every_s, plant.q.copy(), (fx, fy)))
        if i < n:
            plant.apply_force(_pushing(push, i * every_s))
            plant.advance_to(t0 + (i + 1) * step_ns)
    t, q, f = zip(*rows, strict=True)
    return Run(np.array(t), np.array(q), np.array(f))


def run_mujoco(model: mujoco.MjModel, q0: np.ndarray, duration_s: float, every_s: float,
               torques: Callable[[np.ndarray], np.ndarray] | None = None,
               push: Push | None = None, lift_m: float = 0.0) -> Run:
    """Run MuJoCo from rest at ``q0`` (raised by ``lift_m``), sampling every ``every_s``;
    ``torques`` of the joint angles act on the joints (held over each step), ``push`` at
    the upper body's centre of gravity."""
    T = mujoco_model.T_FLOATING
    joint_of_qpos = np.zeros((6, 9))
    joint_of_qpos[:, 2:] = B7
    joint_of_qpos = joint_of_qpos @ np.linalg.inv(T)  # joint angles = A qpos
    data = mujoco.MjData(model)
    start = np.asarray(q0, float).copy()
    start[1] += lift_m
    data.qpos[:] = T @ start
    mujoco.mj_forward(model, data)
    body = model.body("upper_body").id
    dt = model.opt.timestep
    per_sample = int(round(every_s / dt))
    rows = []
    for i in range(int(round(duration_s / dt)) + 1):
        if i % per_sample == 0:
            rows.append((i * dt, np.linalg.solve(T, data.qpos), mujoco_model.ground_force(
                model, data)))
        if torques is not None:
            data.qfrc_applied[:] = joint_of_qpos.T @ torques(joint_of_qpos @ data.qpos)
        data.xfrc_applied[body, 0] = _pushing(push, i * dt)
        mujoco.mj_step(model, data)
    t, q, f = zip(*rows, strict=True)
    return Run(np.array(t), np.array(q), np.array(f))


# --- statics and the RK4 step ----------------------------------------------------------------
def feet_apart_pose(body_rad: float = 0.0) -> np.ndarray:
    """Joint angles with the feet 0.35 m apart, both flat at one height, the upper body at
    ``body_rad``, every joint inside its range: left thigh -25 deg and shank 10 deg (the
    front leg), right thigh 5 deg and the shank that puts its ankle at the same height."""
    L = PlantParams.default().body.links
    t_l, s_l, t_r = math.radians(-25.0), math.radians(10.0), math.radians(5.0)
    y_ankle = -L[1].length_m * math.cos(t_l) - L[0].length_m * math.cos(s_l)
    s_r = math.acos((-y_ankle - L[3].length_m * math.cos(t_r)) / L[4].length_m)
    # joint angles: ankle = shank - foot, knee = shank - thigh, hip = thigh - body (0)
    return np.array([s_l, s_l - t_l, t_l - body_rad, t_r - body_rad, s_r - t_r, s_r])


MECH_STATES = [*range(0, 12), *range(WX_BASE, WX_SHEAR + 4)]


def jacobian(plant: WalkingPlant) -> np.ndarray:
    """d(dx/dt)/dx of the mechanical and sole states (central differences)."""
    x0 = plant.x.copy()
    J = np.zeros((len(MECH_STATES), len(MECH_STATES)))
    for col, i in enumerate(MECH_STATES):
        h = 1e-7 * max(1.0, abs(x0[i]))
        plant.x[i] = x0[i] + h
        up = plant.derivatives()[0][MECH_STATES]
        plant.x[i] = x0[i] - h
        down = plant.derivatives()[0][MECH_STATES]
        plant.x[i] = x0[i]
        J[:, col] = (up - down) / (2 * h)
    return J


def rk4_amplification(z: np.ndarray) -> np.ndarray:
    return np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24)


def contact_cases() -> list[tuple[str, WalkingPlant, int]]:
    """(name, plant, duration ns): a 5 cm drop (1 m/s) flat on both feet; one heel-first and
    one toe-first landing at 1 m/s; standing on the toes with the full weight."""
    cases = []
    for name, body, vx in (("flat drop", 0.0, 0.0), ("heel first", -0.15, 0.0),
                           ("toe first, sliding", 0.15, 0.3)):
        plant = WalkingPlant()
        plant.place(standing_pose(), 2e5, clearance_m=0.0, body_angle_rad=body,
                    base_velocity=(vx, -1.0, 0.0))
        cases.append((name, plant, 60_000_000))
    plant = WalkingPlant()
    weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
    plant.place(standing_pose(), 2e5, body_angle_rad=0.2,
                clearance_m=-weight / (2 * plant.params.ground.stiffness_n_per_m))
    cases.append(("on the toes", plant, 2_000_000))
    return cases


# --- the three comparisons ---------------------------------------------------------------------
def passive_fall() -> tuple[WalkingPlant, Run, Run]:
    """Muscles detached, released standing: the legs fold and the robot falls."""
    plant = WalkingPlant(muscles_attached=False)
    plant.put_on_stand(standing_pose(), np.full(12, PM_PA), np.zeros(6))
    q0, sink = plant.q, -plant.contact_points_m()[:, 1].min()
    plant.release()
    ours = run_plant(plant, 0.5, 0.005)
    return plant, ours, run_mujoco(mujoco_twin(plant), q0, 0.5, 0.005, lift_m=sink)


#: The joint geometry of the closed-muscle MuJoCo comparisons (drop, push): the set their
#: tolerances were derived on (the springs the closed muscles make differ by set; the
#: comparison is of the mechanics and the contact, which the set does not enter).
COMPARISON_GEOMETRY = "fig4_line"


def _comparison_params() -> PlantParams:
    return PlantParams.default().with_joint_geometry(COMPARISON_GEOMETRY)


def drop() -> tuple[WalkingPlant, Run, Run]:
    """Closed muscles at the standing pressures, dropped from 3 cm onto both feet."""
    plant = WalkingPlant(_comparison_params())
    pose = standing_pose()
    pressures = statics_pressures(plant, pose)
    plant.place(pose, pressures, clearance_m=DROP_M)
    q0, springs = plant.q, closed_muscle_torques(plant)
    ours = run_plant(plant, 0.4, 0.001)
    return plant, ours, run_mujoco(mujoco_twin(plant), q0, 0.4, 0.001, springs)


PUSH: Push = (0.05, 0.25, 40.0)


def push() -> tuple[WalkingPlant, Run, Run]:
    """Closed muscles at the standing pressures, standing; 40 N forward on the upper body's
    centre of gravity for 0.2 s; 0.8 s (the robot tips forward onto its toes)."""
    plant = WalkingPlant(_comparison_params())
    pose = standing_pose()
    plant.put_on_stand(pose, statics_pressures(plant, pose), np.zeros(6))
    q0, sink, springs = plant.q, -plant.contact_points_m()[:, 1].min(), closed_muscle_torques(
        plant)
    plant.release()
    ours = run_plant(plant, 0.8, 0.005, PUSH)
    return plant, ours, run_mujoco(mujoco_twin(plant), q0, 0.8, 0.005, springs, PUSH, sink)


def _rk4_figures() -> list[str]:
    h = PlantParams.default().integrator.step_ns * 1e-9
    rows = []
    for name, plant, duration_ns in contact_cases():
        worst_decay = worst_omega = 0.0
        for t in range(1_000_000, duration_ns + 1, 1_000_000):
            plant.advance_to(t)
            z = h * np.linalg.eigvals(jacobian(plant))
            worst_decay = max(worst_decay, float(np.abs(z[z.real <= 0]).max()))
            worst_omega = max(worst_omega, float(np.abs(z.imag).max()))
        rows.append(f"{name}: max h|lambda| (decaying) {worst_decay:.2f}, max h omega "
                    f"{worst_omega:.3f} ({2 * math.pi / max(worst_omega, 1e-12):.0f} steps/period)")
    return rows


def main() -> None:
    """Print the figures of docs/model.md ("Walking plant")."""
    c = matching_contact(WalkingPlant())
    print(f"MuJoCo contact: stiffness {c.stiffness_per_s2:.0f} 1/s^2, damping "
          f"{c.damping_per_s:.1f} 1/s (restitution {c.restitution:.3f} at "
          f"{V_IMPACT_M_S:.2f} m/s)")
    for row in _rk4_figures():
        print("RK4,", row)
    for name, case, window in (("passive fall", passive_fall, None), ("drop", drop, 0.2),
                               ("push", push, 0.8)):
        plant, ours, ref = case()
        t_end = (float(ours.t_s[np.argmax(ours.q[:, 1] < 0.25)]) if window is None
                 else window)
        s = ours.t_s <= t_end + 1e-9
        dq = np.abs(ours.q[s] - ref.q[s])
        line = (f"{name} (to {t_end:.3f} s): hip {dq[:, 0:2].max() * 1e3:.2f} mm, body "
                f"{np.degrees(dq[:, 2]).max():.3f} deg, legs {np.degrees(dq[:, 3:]).max():.3f} deg")
        if window is None:
            t_floor = float(ref.t_s[np.argmax(ref.q[:, 1] < 0.0)])
            line += (f"; hip on the floor {(plant.fall_time_ns or 0) * 1e-9:.4f} s vs MuJoCo "
                     f"{t_floor:.3f} s")
        else:
            impulse = [np.trapezoid(r.force_n[s, 1], r.t_s[s]) for r in (ours, ref)]
            line += (f"; floor impulse {impulse[0]:.2f} vs {impulse[1]:.2f} N s; peak F_y "
                     f"{ours.force_n[:, 1].max():.0f} vs {ref.force_n[:, 1].max():.0f} N")
        print(line)


def plot(path: str) -> None:
    """The three comparisons side by side: hip height, upper-body angle, the floor's F_y."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = (("passive fall (muscles detached)", passive_fall),
             ("drop from 3 cm (muscles closed)", drop), ("push 40 N for 0.2 s", push))
    fig, axes = plt.subplots(3, 3, figsize=(13, 8), sharex="col")
    for col, (title, case) in enumerate(cases):
        _, ours, ref = case()
        for row, (label, ours_y, ref_y) in enumerate((
                ("hip height (m)", ours.q[:, 1], ref.q[:, 1]),
                ("upper body (deg)", np.degrees(ours.q[:, 2]), np.degrees(ref.q[:, 2])),
                ("floor F_y (N)", ours.force_n[:, 1], ref.force_n[:, 1]))):
            ax = axes[row, col]
            ax.plot(ours.t_s, ours_y, label="WalkingPlant")
            ax.plot(ref.t_s, ref_y, "--", label="MuJoCo")
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        axes[0, col].set_title(title)
        axes[2, col].set_xlabel("t (s)")
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    import sys

    if len(sys.argv) == 3 and sys.argv[1] == "--plot":
        plot(sys.argv[2])
    else:
        main()
