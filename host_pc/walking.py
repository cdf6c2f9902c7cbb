"""Walking on the ground: footsteps, the ZMP reference, preview control, the whole-body plan.

Our generator for the gait the paper leaves as future work (issue 15;
docs/control.md, "Walking on the ground" has the equations). From the
objective locomotion parameters (:class:`host_pc.gait.GaitParameters`: step
length, step height, foot lift, speed, double-support fraction, hip height) and
a number of steps:

* **Footsteps and timing.** The robot starts standing, feet side by side at
  x = 0 (``start`` s of double support, the left foot taking the load), then
  ``n_steps`` steps alternate right, left, ...: the first lands one step length
  ahead, every further one a step length ahead of the stance foot (the swing
  ankle travels two), the last brings the swing foot beside the stance foot.
  Each step is a single-support phase ``T_ss = (1 - f_ds) T_step`` and a
  double-support phase ``T_ds = f_ds T_step`` (the paper's timing, §5); the last
  double support lasts ``end`` s and shares the weight equally again.
* **Load share and ZMP reference.** In double support the foot that touched
  down takes the load with the smooth share ``alpha(u) = 3u^2 - 2u^3``
  (u: the phase's fraction), the other ``1 - alpha``; the ZMP reference is
  the share-weighted mean of the two ankles' ground points (plus
  :data:`host_pc.gait.ZMP_OFFSET_M`), in single support the stance ankle's:
  with each foot's centre of pressure at the same offset from its ankle, the
  share and the ZMP agree (the controller's load distribution,
  :mod:`host_pc.walking_control`).
* **Centre of mass by preview control** (Kajita et al. 2003, the cart-table
  model Lucy's later generator used): ``p = x - (z_c / g) x''`` with the jerk as
  input on a 5 ms grid, an integral-action LQ servo and 1.6 s of preview of the
  reference; the cart's jerk is piecewise constant, so x is an exact C2
  piecewise cubic.
* **Whole body.** The hip moves with the cart (height constant, upper body
  upright), the swing ankle along a quintic (x) and a septic through the foot
  lift (y), both feet flat; two-link inverse kinematics (:mod:`host_pc.kinematics`)
  gives the exact link angles, rates and accelerations. The cart is not the
  robot: the multibody ZMP of that motion (eq. 2 on the host's model,
  :meth:`plant.mechanics.Mechanics.ground_reaction`) is compared with the
  reference and the error fed back through the same preview controller as a
  correction of the hip (Kajita's second stage), :data:`PREVIEW_PASSES` times.

Coordinates handed to the host (:class:`GroundTrajectory`, configuration
``"ground"``): the single-support coordinates of :mod:`plant.mechanics` with the
*left* foot as the stance foot, ``q = [left shank, left thigh, upper body,
right thigh, right shank, right foot]`` (absolute angles, eq. 9; the left foot
flat), so that ``B q`` are the joint angles in the physical unit order
``left_ankle, left_knee, left_hip, right_hip, right_knee, right_ankle``. The
same angles with the right foot standing are ``[right shank, right thigh, upper
body, left thigh, left shank, left foot]`` (:func:`root_coordinates`): the
single-support model's stance..swing order is the unit order reversed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from host_pc.errors import GaitInfeasibleError
from host_pc.gait import (
    GROUND_END_S,
    GROUND_START_S,
    GROUND_STEPS,
    PREVIEW_DT_S,
    PREVIEW_HORIZON_S,
    PREVIEW_PASSES,
    PREVIEW_R,
    ZMP_OFFSET_M,
    GaitParameters,
)
from host_pc.kinematics import Motion2, leg_ik
from host_pc.polynomial import Condition, quintic, septic
from host_pc.trajectory import GaitPlanner, PmChoice, PmRequest, TorqueDemand
from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics
from plant.params import BodyParams, LinkParams, PlantParams

FloatArray = NDArray[np.float64]

LEFT, RIGHT = 0, 1
FOOT_NAMES = ("left", "right")
#: Phase codes of the plan's periods.
PHASE_SINGLE, PHASE_DOUBLE = 0, 1
#: The physical joint names (unit order) of the ground configuration.
GROUND_JOINT_NAMES = ("left_ankle", "left_knee", "left_hip", "right_hip", "right_knee",
                      "right_ankle")
#: Unit order -> the single-support model's order when the right foot stands (and back).
REVERSED = np.arange(5, -1, -1)


def root_coordinates(q_left: FloatArray) -> FloatArray:
    """The single-support coordinates with the right foot standing, from the ground
    configuration's (left-rooted) ones: ``[q4, q3, q2, q1, q0, left foot]`` with the left
    foot flat. Works on (..., 6) arrays (rates and accelerations alike: the left foot's
    angle is 0 in the plan, so its rate and acceleration are too)."""
    q = np.asarray(q_left, float)
    out = q[..., [4, 3, 2, 1, 0, 5]].copy()
    out[..., 5] = 0.0
    return out


def mirrored_body(body: BodyParams) -> BodyParams:
    """The body with the legs' links exchanged, for the single-support model rooted on the
    right foot (the walking plant's left leg is Table 1 links 1-2, the right 4-5). Table 1
    measures a stance link's centre of gravity from its lower joint (J1, J2) and a swing
    link's from its upper one (J4, J5): a link changing role changes its end."""
    L = body.links

    def flipped(link: LinkParams) -> LinkParams:
        return replace(link, com_m=link.length_m - link.com_m)

    return replace(body, links=(flipped(L[4]), flipped(L[3]), L[2], flipped(L[1]),
                                flipped(L[0]), L[5]))


def root_mechanics(params: PlantParams) -> tuple[Mechanics, Mechanics]:
    """The single-support model rooted on the left foot and on the right foot."""
    right = replace(params, body=mirrored_body(params.body))
    return Mechanics(params, "single_support"), Mechanics(right, "single_support")


def _smoothstep(u: Any) -> Any:
    return u * u * (3.0 - 2.0 * u)


def smooth_share(u: FloatArray) -> FloatArray:
    """``3u^2 - 2u^3`` on [0, 1] (0 before, 1 after): a C1 load share."""
    return np.asarray(_smoothstep(np.clip(np.asarray(u, float), 0.0, 1.0)), np.float64)


def share_at(u: float) -> float:
    """:func:`smooth_share` of one number (the controller's per-period path)."""
    return float(_smoothstep(min(max(u, 0.0), 1.0)))


# --- preview control (Kajita 2003) ---------------------------------------------------------
@dataclass(frozen=True)
class PreviewController:
    """The cart-table model's preview servo: state ``[x, x', x'']``, jerk input every
    ``dt_s``, output ``p = x - (z_c/g) x''``; gains from the discrete Riccati equation
    of the integral-augmented system (Katayama), preview gains over ``horizon_s``."""

    z_c_m: float
    g_mps2: float
    dt_s: float = PREVIEW_DT_S
    horizon_s: float = PREVIEW_HORIZON_S
    r: float = PREVIEW_R

    def __post_init__(self) -> None:
        dt = self.dt_s
        A = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        B = np.array([[dt ** 3 / 6], [dt * dt / 2], [dt]])
        C = np.array([[1.0, 0.0, -self.z_c_m / self.g_mps2]])
        At = np.block([[np.eye(1), C @ A], [np.zeros((3, 1)), A]])
        Bt = np.vstack([C @ B, B])
        It = np.array([[1.0], [0.0], [0.0], [0.0]])
        Q = It @ It.T
        P = scipy.linalg.solve_discrete_are(At, Bt, Q, np.array([[self.r]]))
        S = float(self.r + (Bt.T @ P @ Bt)[0, 0])
        K = (Bt.T @ P @ At) / S
        n = int(round(self.horizon_s / dt))
        Ac = At - Bt @ K
        X = -Ac.T @ P @ It
        gd = np.empty(n)
        gd[0] = -K[0, 0]
        for j in range(1, n):
            gd[j] = float((Bt.T @ X)[0, 0]) / S
            X = Ac.T @ X
        object.__setattr__(self, "_A", A)
        object.__setattr__(self, "_B", B[:, 0])
        object.__setattr__(self, "_C", C[0])
        object.__setattr__(self, "_ki", float(K[0, 0]))
        object.__setattr__(self, "_kx", K[0, 1:].copy())
        object.__setattr__(self, "_gd", gd)

    def run(self, p_ref: FloatArray, x0: float = 0.0) -> tuple[FloatArray, FloatArray]:
        """The cart's states ``(n, 3)`` at the grid instants and the jerks ``(n,)`` held
        over each interval, tracking ``p_ref`` (sampled on the grid; held past its end
        for the preview), from rest at ``x0``."""
        p_ref = np.asarray(p_ref, float)
        n = len(p_ref)
        gd = self._gd  # type: ignore[attr-defined]
        N = len(gd)
        padded = np.concatenate([p_ref, np.full(N, p_ref[-1])])
        x = np.array([x0, 0.0, 0.0])
        states = np.empty((n, 3))
        jerks = np.empty(n)
        err_sum = 0.0
        A, B, C = self._A, self._B, self._C  # type: ignore[attr-defined]
        ki, kx = self._ki, self._kx  # type: ignore[attr-defined]
        for k in range(n):
            states[k] = x
            err_sum += float(C @ x) - p_ref[k]
            u = -ki * err_sum - float(kx @ x) - float(gd @ padded[k + 1:k + 1 + N])
            jerks[k] = u
            x = A @ x + B * u
        return states, jerks


def _cubic_eval(states: FloatArray, jerks: FloatArray, dt_s: float, t_s: FloatArray,
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, velocity, acceleration of a piecewise-constant-jerk motion at ``t_s``."""
    k = np.clip(np.floor(t_s / dt_s + 1e-9).astype(int), 0, len(jerks) - 1)
    tau = t_s - k * dt_s
    x, v, a = states[k, 0], states[k, 1], states[k, 2]
    j = jerks[k]
    return (x + v * tau + a * tau * tau / 2 + j * tau ** 3 / 6, v + a * tau + j * tau * tau / 2,
            a + j * tau)


# --- the footstep plan ------------------------------------------------------------------------
@dataclass(frozen=True)
class Step:
    """One step: the swing foot, its footholds (world x of the ankle, m), its
    single-support and double-support intervals (s)."""

    index: int  #: 1-based
    swing: int  #: LEFT or RIGHT
    stance_x_m: float
    x_from_m: float
    x_to_m: float
    t_lift_s: float
    t_touch_s: float
    t_end_s: float  #: end of the double support that follows (the next lift-off)

    @property
    def stance(self) -> int:
        return 1 - self.swing

    @property
    def length_m(self) -> float:
        """How far this step puts the new foot ahead of the stance foot, m."""
        return self.x_to_m - self.stance_x_m


def footstep_plan(gait: GaitParameters, n_steps: int, start_s: float, end_s: float,
                  ) -> list[Step]:
    """The steps of a walk from standing to standing (module doc)."""
    if n_steps < 2:
        raise ParameterError(f"a walk needs at least 2 steps, got {n_steps}")
    s = gait.step_length_m
    T_ss, T_ds = gait.single_support_time_s, gait.double_support_time_s
    steps = []
    feet = [0.0, 0.0]
    t = start_s
    for i in range(1, n_steps + 1):
        swing = RIGHT if i % 2 else LEFT
        stance_x = feet[1 - swing]
        to = stance_x if i == n_steps else stance_x + s
        t_touch = t + T_ss
        t_end = t_touch + (end_s if i == n_steps else T_ds)
        steps.append(Step(i, swing, stance_x, feet[swing], to, t, t_touch, t_end))
        feet[swing] = to
        t = t_end
    return steps


def walk_duration_s(gait: GaitParameters, n_steps: int = GROUND_STEPS,
                    start_s: float = GROUND_START_S, end_s: float = GROUND_END_S) -> float:
    """How long a walk of ``n_steps`` lasts, from standing to standing (s)."""
    return footstep_plan(gait, n_steps, start_s, end_s)[-1].t_end_s


# --- the plan -------------------------------------------------------------------------------------
@dataclass
class GroundPlan:
    """Everything the walking controller and the bench read of a planned walk, on the
    host period grid (row k at ``t = k * period``); angles in the ground configuration's
    coordinates (module doc) with rates and accelerations."""

    gait: GaitParameters
    steps: list[Step]
    period_s: float
    t_s: FloatArray
    q: FloatArray  #: (n, 6) left-rooted absolute angles
    w: FloatArray
    wdot: FloatArray
    #: The stance (root) foot of each row: the foot that last touched down (LEFT at the start).
    root: NDArray[np.int64]
    #: Load share of the non-root foot (0 in single support).
    other_share: FloatArray
    phase: NDArray[np.int64]
    #: World x of each ankle's ground point, (n, 2), m.
    ankle_x_m: FloatArray
    zmp_ref_m: FloatArray  #: world x
    zmp_plan_m: FloatArray  #: world x: the multibody ZMP of the planned motion (host's model)
    hip_x_m: FloatArray
    hip_y_m: float
    com_height_m: float
    #: Each joint's pm as checked or chosen (unit order).
    pm: PmChoice | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def root_states(self, k: int, root: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Row k's (q, w, w_dot) in the single-support coordinates rooted on ``root``."""
        if root == LEFT:
            return self.q[k], self.w[k], self.wdot[k]
        return (root_coordinates(self.q[k]), root_coordinates(self.w[k]),
                root_coordinates(self.wdot[k]))


class GroundPlanner:
    """Plans walks on the ground on the host's model (module doc)."""

    def __init__(self, params: PlantParams, planner: GaitPlanner | None = None) -> None:
        self.params = params
        self.planner = planner or GaitPlanner(params)
        self.mechanics = root_mechanics(params)
        body = params.body
        self._lengths = (body.links[0].length_m, body.links[1].length_m,  # left shank, thigh
                         body.links[4].length_m, body.links[3].length_m)  # right shank, thigh
        self._ankle_h = body.ankle_height_m

    # --- kinematics ---------------------------------------------------------------------------
    def _angles(self, hip: Motion2, feet: tuple[Motion2, Motion2],
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
        l_lo, l_up = leg_ik(hip - feet[LEFT], self._lengths[0], self._lengths[1])
        r_lo, r_up = leg_ik(hip - feet[RIGHT], self._lengths[2], self._lengths[3])
        zero = np.zeros_like(np.asarray(hip.x, float))
        order = (l_lo, l_up, None, r_up, r_lo, None)
        q = np.stack([m.angle if m else zero for m in order], axis=-1)
        w = np.stack([m.rate if m else zero for m in order], axis=-1)
        a = np.stack([m.accel if m else zero for m in order], axis=-1)
        return q, w, a

    def _feet(self, steps: list[Step], t: FloatArray, gait: GaitParameters,
              ) -> tuple[Motion2, Motion2]:
        """Both ankles' motions (world), the swing foot along its polynomials."""
        out = []
        for foot in (LEFT, RIGHT):
            x = np.zeros_like(t)
            xd, xdd = np.zeros_like(t), np.zeros_like(t)
            y = np.full_like(t, self._ankle_h)
            yd, ydd = np.zeros_like(t), np.zeros_like(t)
            for st in steps:
                if st.swing != foot:
                    continue
                x[t >= st.t_touch_s] = st.x_to_m  # steps in time order: the last one wins
                inside = (t >= st.t_lift_s) & (t < st.t_touch_s)
                if not inside.any():
                    continue
                px = quintic(st.t_lift_s, st.t_touch_s, (st.x_from_m, 0.0, 0.0),
                             (st.x_to_m, 0.0, 0.0))
                T = st.t_touch_s - st.t_lift_s
                py = septic(st.t_lift_s, st.t_touch_s, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                            [Condition(st.t_lift_s + T / 2, 0, gait.foot_lift_m),
                             Condition(st.t_lift_s + T / 2, 1, 0.0)])
                ti = t[inside]
                x[inside], xd[inside], xdd[inside] = px(ti), px(ti, 1), px(ti, 2)
                y[inside] = self._ankle_h + py(ti)
                yd[inside], ydd[inside] = py(ti, 1), py(ti, 2)
            out.append(Motion2(x, y, xd, yd, xdd, ydd))
        return out[0], out[1]

    def _schedule(self, steps: list[Step], t: FloatArray, start_s: float,
                  ) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int64]]:
        """(root, other foot's share, phase) at ``t``."""
        root = np.full(t.shape, LEFT, np.int64)
        share = np.zeros_like(t)
        phase = np.full(t.shape, PHASE_SINGLE, np.int64)
        first = t < start_s
        share[first] = 0.5 * (1.0 - smooth_share(t[first] / start_s))
        phase[first] = PHASE_DOUBLE
        last = steps[-1]
        for st in steps:
            after = t >= st.t_touch_s
            root[after] = st.swing
            ds = (t >= st.t_touch_s) & (t < st.t_end_s)
            u = (t[ds] - st.t_touch_s) / (st.t_end_s - st.t_touch_s)
            share[ds] = (0.5 + 0.5 * (1.0 - smooth_share(u)) if st is last
                         else 1.0 - smooth_share(u))
            phase[ds] = PHASE_DOUBLE
        end = t >= last.t_end_s
        share[end] = 0.5
        phase[end] = PHASE_DOUBLE
        return root, share, phase

    def _multibody_zmp(self, q: FloatArray, w: FloatArray, a: FloatArray,
                       root: NDArray[np.int64], ankle_x: FloatArray) -> FloatArray:
        out = np.empty(len(q))
        for k in range(len(q)):
            r = int(root[k])
            mech = self.mechanics[r]
            if r == LEFT:
                qk, wk, ak = q[k], w[k], a[k]
            else:
                qk, wk, ak = root_coordinates(q[k]), root_coordinates(w[k]), root_coordinates(a[k])
            out[k] = mech.ground_reaction_fast(qk, wk, ak)[2] + ankle_x[k, r]
        return out

    # --- the plan --------------------------------------------------------------------------------
    def plan(self, gait: GaitParameters, n_steps: int = GROUND_STEPS,
             pm_pa: PmRequest = 2.0e5, period_ns: int = 500_000,
             start_s: float = GROUND_START_S, end_s: float = GROUND_END_S) -> GroundPlan:
        """Plan a walk of ``n_steps`` steps (module doc); check its joint ranges and
        torques (:meth:`check`); raise :class:`GaitInfeasibleError` naming the cause."""
        if gait.step_height_m != 0.0:
            raise GaitInfeasibleError(
                f"walking on the ground is on flat ground: step_height_m must be 0, "
                f"got {gait.step_height_m}", joint="none", parameter="step_height_m")
        steps = footstep_plan(gait, n_steps, start_s, end_s)
        duration = steps[-1].t_end_s
        body = self.params.body
        g = body.gravity_mps2
        hip_y = gait.hip_height_m + self._ankle_h
        # the cart's height: the standing pose's centre of mass
        period_s = period_ns * 1e-9
        dt = PREVIEW_DT_S
        n_grid = int(math.floor(duration / dt + 1e-9)) + 1
        tg = np.arange(n_grid, dtype=np.float64) * dt
        feet_g = self._feet(steps, tg, gait)
        root_g, share_g, _ = self._schedule(steps, tg, start_s)
        ankle_g = np.stack([feet_g[LEFT].x, feet_g[RIGHT].x], axis=-1)
        other_g = 1 - root_g
        zmp_ref_g = (ankle_g[np.arange(n_grid), root_g] * (1.0 - share_g)
                     + ankle_g[np.arange(n_grid), other_g] * share_g) + ZMP_OFFSET_M
        zero = np.zeros(1)
        hip0 = Motion2(zero, np.full(1, hip_y), zero, zero, zero, zero)
        q0 = self._angles(hip0, (Motion2(zero, np.full(1, self._ankle_h), zero, zero, zero, zero),
                                 Motion2(zero, np.full(1, self._ankle_h), zero, zero, zero,
                                         zero)))[0][0]
        if not np.isfinite(q0).all():
            raise GaitInfeasibleError(
                f"the legs cannot reach the hip standing (feet side by side, the hip "
                f"{gait.hip_height_m} m above the ankles: they would have to stretch beyond "
                f"straight); lower hip_height_m (requested {gait.hip_height_m})",
                joint="left_knee", parameter="hip_height_m")
        com0 = self._com(q0)
        z_c = com0[1] + self._ankle_h  # above the floor
        preview = PreviewController(z_c, g)
        states, jerks = preview.run(zmp_ref_g, x0=0.0)
        # the hip's offset from the centre of mass standing (the cart starts at rest
        # there): where the standing pose's multibody ZMP is the reference's
        states[:, 0] += self._standing_hip_offset(hip_y, float(zmp_ref_g[0]))
        for _ in range(PREVIEW_PASSES):
            hx, hxd, hxdd = states[:, 0], states[:, 1], states[:, 2]
            hip = Motion2(hx, np.full(n_grid, hip_y), hxd, np.zeros(n_grid), hxdd,
                          np.zeros(n_grid))
            q, w, a = self._angles(hip, feet_g)
            zmp = self._multibody_zmp(q, w, a, root_g, ankle_g)
            corr, corr_j = preview.run(zmp_ref_g - zmp, x0=0.0)
            states = states + corr
            jerks = jerks + corr_j
        # the host period grid: exact cubic pieces of the cart, exact IK derivatives
        n = int(math.floor(duration / period_s + 1e-9)) + 1
        t = np.arange(n, dtype=np.float64) * period_s
        hx, hxd, hxdd = _cubic_eval(states, jerks, dt, t)
        hip = Motion2(hx, np.full(n, hip_y), hxd, np.zeros(n), hxdd, np.zeros(n))
        feet = self._feet(steps, t, gait)
        q, w, a = self._angles(hip, feet)
        if not np.isfinite(q).all():
            k = int(np.argmax(~np.isfinite(q).all(axis=1)))
            raise GaitInfeasibleError(
                f"a leg cannot reach the hip at t = {t[k]:.3f} s (it would have to stretch "
                f"beyond straight); lower hip_height_m (requested {gait.hip_height_m}) or "
                f"reduce step_length_m (requested {gait.step_length_m})",
                joint="left_knee", parameter="hip_height_m")
        root, share, phase = self._schedule(steps, t, start_s)
        ankle = np.stack([feet[LEFT].x, feet[RIGHT].x], axis=-1)
        rows = np.arange(n)
        zmp_ref = (ankle[rows, root] * (1.0 - share) + ankle[rows, 1 - root] * share
                   + ZMP_OFFSET_M)
        zmp_plan = self._multibody_zmp(q, w, a, root, ankle)
        plan = GroundPlan(gait, steps, period_s, t, q, w, a, root, share, phase, ankle,
                          zmp_ref, zmp_plan, hx, hip_y, z_c)
        plan.pm = self.check(plan, pm_pa)
        return plan

    def _standing_hip_offset(self, hip_y: float, zmp_m: float) -> float:
        """The hip x (feet side by side at x = 0, at rest) whose ZMP is at ``zmp_m``."""
        zero, h = np.zeros(1), np.full(1, self._ankle_h)
        foot = Motion2(zero, h, zero, zero, zero, zero)
        x = 0.0
        for _ in range(20):
            hip = Motion2(np.full(1, x), np.full(1, hip_y), zero, zero, zero, zero)
            q = self._angles(hip, (foot, foot))[0][0]
            z = self.mechanics[LEFT].ground_reaction_fast(q, np.zeros(6), np.zeros(6))[2]
            if abs(z - zmp_m) < 1e-12:
                break
            x -= (z - zmp_m) * self.params.body.links[2].mass_kg / sum(
                link.mass_kg for link in self.params.body.links)
        return x

    def _com(self, q_left: FloatArray) -> FloatArray:
        """Centre of mass of the pose (x, y) relative to the left ankle, left foot flat."""
        mech = self.mechanics[LEFT]
        pos = mech.com_positions(q_left)
        m = mech.masses_kg
        total = m.sum() + mech.stance_foot_mass_kg
        x = (m * pos[:, 0]).sum() + mech.stance_foot_mass_kg * mech.stance_foot_com[0]
        y = (m * pos[:, 1]).sum() + mech.stance_foot_mass_kg * mech.stance_foot_com[1]
        return np.array([x / total, y / total])

    # --- torques ----------------------------------------------------------------------------
    def joint_torques(self, plan: GroundPlan, k: int) -> FloatArray:
        """Perfect-tracking joint torques of row k in unit order (N m): inverse dynamics on
        the model rooted on the stance foot, the other foot's share of the total ground
        force applied at its ankle's ground point offset as the stance foot's
        (:func:`double_support_torques`)."""
        r = int(plan.root[k])
        q, w, a = plan.root_states(k, r)
        tau = double_support_torques(self.mechanics[r], q, w, a, float(plan.other_share[k]),
                                     float(plan.ankle_x_m[k, 1 - r] - plan.ankle_x_m[k, r]))
        return tau if r == LEFT else tau[REVERSED]

    def demand(self, plan: GroundPlan, rows: NDArray[np.int64], phase: str) -> TorqueDemand:
        """The :class:`TorqueDemand` of the plan's ``rows`` (unit order), for the pm checks."""
        tau = np.array([self.joint_torques(plan, int(k)) for k in rows])
        mech = self.mechanics[LEFT]
        theta = plan.q[rows] @ mech.rel_matrix.T
        joints = self.planner._joints
        step = 1e-6

        def tfs(offset: float) -> FloatArray:
            return np.array([[joints[j].torque_functions(float(theta[i, j]) + offset)
                              for j in range(6)] for i in range(len(rows))])

        tf = tfs(0.0)
        dtf = (tfs(step) - tfs(-step)) / (2 * step)
        return GroundDemand("ground", phase, plan.t_s[rows], theta, tau, tf[..., 0], tf[..., 1],
                            dtf[..., 0], dtf[..., 1])

    def phases(self, plan: GroundPlan) -> list[tuple[str, NDArray[np.int64]]]:
        """The plan's phases as (name, rows), 1 in 10 rows (every 5 ms)."""
        out = []
        rows = np.arange(0, len(plan.t_s), 10)
        out.append(("start (double support)", rows[plan.t_s[rows] < plan.steps[0].t_lift_s]))
        for st in plan.steps:
            ss = rows[(plan.t_s[rows] >= st.t_lift_s) & (plan.t_s[rows] < st.t_touch_s)]
            ds = rows[(plan.t_s[rows] >= st.t_touch_s) & (plan.t_s[rows] <= st.t_end_s)]
            out.append((f"single support {st.index}", ss))
            out.append((f"double support {st.index}", ds))
        return [(name, r) for name, r in out if len(r)]

    def check(self, plan: GroundPlan, pm_pa: PmRequest) -> PmChoice:
        """Joint ranges and every phase's torques against the muscles' bands at pm
        (:meth:`GaitPlanner.resolve_pm` per phase, issue 14's API); the pm chosen for
        ``"auto"`` or None entries is the one every phase's window holds."""
        planner = self.planner
        limits = planner._limits()
        theta = plan.q @ self.mechanics[LEFT].rel_matrix.T
        for j, name in enumerate(GROUND_JOINT_NAMES):
            lo, hi = limits[j]
            bad = np.flatnonzero((theta[:, j] < lo - 1e-9) | (theta[:, j] > hi + 1e-9))
            if len(bad):
                k = int(bad[np.argmax(np.maximum(lo - theta[bad, j], theta[bad, j] - hi))])
                raise GaitInfeasibleError(
                    f"{name} reaches {math.degrees(theta[k, j]):.1f} deg at t = "
                    f"{plan.t_s[k]:.3f} s, outside its range {math.degrees(lo):.0f}.."
                    f"{math.degrees(hi):.0f} deg; change hip_height_m (requested "
                    f"{plan.gait.hip_height_m}) or step_length_m (requested "
                    f"{plan.gait.step_length_m})", joint=name, parameter="hip_height_m")
        demands = [self.demand(plan, rows, name) for name, rows in self.phases(plan)]
        lows, highs = zip(*(planner.pm_windows(d) for d in demands), strict=True)
        low = np.max(lows, axis=0)
        high = np.min(highs, axis=0)
        choice = None
        for d in demands:  # a refusal names its phase
            choice = planner.resolve_pm(d, pm_pa, plan.gait)
        assert choice is not None
        requested = [None if a else p for a, p in zip(choice.auto, choice.pm_pa, strict=True)]
        if any(r is None for r in requested):
            whole = GroundDemand("ground", "walking", *(np.concatenate(
                [getattr(d, f) for d in demands]) for f in (
                "t_s", "theta_rad", "tau_nm", "t1_nm_per_pa", "t2_nm_per_pa",
                "dt1_nm_per_pa_rad", "dt2_nm_per_pa_rad")))
            choice = planner.resolve_pm(whole, requested, plan.gait)
        return PmChoice(choice.pm_pa, tuple(float(x) for x in low),
                        tuple(float(x) for x in high), choice.tracking_pa, choice.auto,
                        choice.margin)


@dataclass(frozen=True)
class GroundDemand(TorqueDemand):
    """A :class:`TorqueDemand` of the ground configuration (physical joint names)."""

    @property
    def joint_names(self) -> tuple[str, ...]:
        return GROUND_JOINT_NAMES


def double_support_torques(mech: Mechanics, q: FloatArray, w: FloatArray, wdot: FloatArray,
                           other_share: float, other_ankle_x_m: float,
                           stance_cop_m: float | None = None) -> FloatArray:
    """Joint torques (the model's stance..swing order, N m) that produce the motion
    ``(q, w, wdot)`` with the other foot on the ground carrying ``other_share`` of the
    total ground force (docs/control.md, "Double support").

    The total ground force F and its centre of pressure x_z follow from the motion
    (Newton-Euler on the whole robot, :meth:`Mechanics.ground_reaction`). The other
    foot carries ``s F`` at ``other_ankle_x + e``, the stance foot the rest at ``e``
    (its ankle at 0), with the common offset ``e = x_z - s other_ankle_x`` from each
    ankle (so the two centres of pressure add up to x_z). That force enters as the
    generalized force J_P^T (s F) at the other foot's sole point P, and
    ``tau = B^-T (D wdot + C w + G - J_P^T s F)`` (eqs. 2, 10). With s = 0 it is the
    single-support inverse dynamics.
    """
    Q = mech.inverse_dynamics(q, w, wdot)
    if other_share != 0.0:
        fx, fy, x_z = mech.ground_reaction_fast(q, w, wdot)
        e = x_z - other_share * other_ankle_x_m if stance_cop_m is None else stance_cop_m
        Q = Q - other_share * sole_generalized_force(mech, q, fx, fy, e)
    return mech.joint_torques(Q)


def sole_generalized_force(mech: Mechanics, q: FloatArray, fx_n: float, fy_n: float,
                           forward_m: float) -> FloatArray:
    """Generalized forces (eq. 10) of a force (fx, fy) on the swing foot's sole at
    ``forward_m`` ahead of its ankle (the sole ``ankle_height`` below it): ``J_P^T F``
    with ``P = J6 + (forward - i h) e^{-i q6}`` (plant/mechanics.py's complex points)."""
    K = mech.K_joint[5].copy()
    K[5] += forward_m - 1j * mech.body.ankle_height_m
    dP = -1j * K * np.exp(-1j * np.asarray(q, float))
    return np.asarray(fx_n * dP.real + fy_n * dP.imag, np.float64)
