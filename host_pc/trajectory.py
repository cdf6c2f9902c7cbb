"""Trajectory generator (paper §3.1): objective parameters -> joint trajectories.

Our design after the paper's outline (docs/control.md has the derivation):

* **Leg motions are polynomials** in the stance frame (origin at the stance
  ankle J1, X forward, Y up): the hip J3 (x: quintic, y: quintic) and the
  swing ankle J6 (x: quintic from ``-step_length`` to ``+step_length``, y:
  septic through the intermediate foot lift), the swing foot kept flat. Their
  boundary conditions make position, velocity and acceleration continuous
  with the double-support phases (:class:`WalkingPattern`).
* **The upper body is steered by the angular-momentum equation.** With the
  legs prescribed, the only free coordinate is the upper-body angle theta3;
  the moment of all ground-reaction and inertial forces about the ground
  point below the stance ankle is affine in its acceleration, so requiring
  it to vanish at every instant (ZMP exactly below the ankle, i.e. no ankle
  torque beyond what the foot's own weight needs) gives an ODE
  ``theta3_ddot = -M0(t, theta3, theta3_dot) / M1(t, theta3)``: the body's
  *natural* motion. It is integrated with RK4 and stored as a C2 piecewise
  quintic (Hermite) through the nodes.
* **Boundary conditions by fast-converging iterations.** The hip's free
  boundary conditions (its offset over the ankle, the common start/end
  speed, the two end accelerations) and the body's initial rate are chosen
  by Gauss-Newton so that this natural body motion stays near upright and
  ends with the rate it started with: "the hip moves in such a way that the
  upper-body rotation is kept small" (§5). Started from the linear inverted
  pendulum's closed form it converges in two or three iterations.
* Inverse kinematics (:mod:`host_pc.kinematics`) gives the six absolute
  angles q (eq. 9) with exact rates and accelerations; every joint stays in
  its range or :class:`host_pc.errors.GaitInfeasibleError` names the joint
  and the objective parameter to change.
* **Torques against the muscles' bands at pm** (eqs. 4-7): every joint's
  perfect-tracking torque must lie inside the band its two muscles give at
  that joint's mean pressure, with :class:`host_pc.gait.TorqueMargin`
  (:func:`host_pc.delta_p.torque_band`); ``pm = "auto"`` chooses the lowest
  pm that holds it and still tracks (:meth:`GaitPlanner.resolve_pm`, callable
  per phase). A refusal names the joint's pm, the payload or the gait
  parameter that caused it.

All dynamics come from :class:`plant.mechanics.Mechanics` built with the
host's *estimated* parameters: no equation of motion is duplicated here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from host_pc.delta_p import pm_for_tracking, pm_window, torque_band
from host_pc.errors import GaitInfeasibleError
from host_pc.gait import (
    PM_AUTO_STEP_PA,
    PM_AUTO_TRACKING_RAD,
    PM_SIMULATION_PA,
    PM_SUSPENDED_PA,
    SUSPENDED_GAIT,
    GaitParameters,
    TorqueMargin,
)
from host_pc.kinematics import AngleMotion, Motion2, leg_ik
from host_pc.polynomial import Condition, PiecewisePolynomial, Polynomial, quintic, septic
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.mechanics import JOINT_NAMES, Configuration, Mechanics
from plant.params import TABLE1_LINKS, PlantParams

FloatArray = NDArray[np.float64]
States = tuple[FloatArray, FloatArray, FloatArray]

#: Spacing of the RK4 nodes of the upper-body ODE, s.
BODY_NODE_SPACING_S = 0.005
#: Gauss-Newton: scale of the body-angle residual (1 deg) and of the rate mismatch.
_BODY_ANGLE_SCALE_RAD = math.radians(1.0)
_BODY_RATE_SCALE_RAD_S = 0.05
_MAX_ITERATIONS = 12
#: Largest upper-body rotation accepted from the planner, rad.
MAX_BODY_ROTATION_RAD = math.radians(10.0)
#: Angle step of the central differences of the torque functions (stiffness), rad.
_TF_STEP_RAD = 1e-6

#: Objective parameters that may be blamed for an infeasible request, with the
#: step used to probe the violation's sensitivity to each.
_BLAMEABLE: tuple[tuple[str, float], ...] = (
    ("step_length_m", 0.01), ("step_height_m", 0.005), ("foot_lift_m", 0.005),
    ("hip_height_m", 0.005), ("speed_m_per_s", 0.01))
#: The payload (upper-body mass, Table 1 link 3) as a blameable parameter, and its probe, kg.
PAYLOAD_PARAMETER = "upper_body_mass_kg"
_PAYLOAD_STEP_KG = 1.0
#: The mean-pressure parameter a torque refusal may name (with its joint).
PM_PARAMETER = "pm_pa"
#: A pm request: one value for every joint, one per joint in unit order (None:
#: chosen by the planner), or "auto" (every joint chosen), Pa gauge.
PmRequest = float | Sequence[float | None] | str


class Trajectory(Protocol):
    """Desired generalized coordinates of one configuration over time."""

    @property
    def configuration(self) -> str: ...

    @property
    def duration_s(self) -> float: ...

    def states(self, t_s: ArrayLike) -> States:
        """(q, w, w_dot), each of shape ``t_s.shape + (6,)``: rad, rad/s, rad/s^2."""
        ...


@dataclass(frozen=True)
class LegLengths:
    """Link lengths used by the inverse kinematics (Table 1), m."""

    stance_shank_m: float
    stance_thigh_m: float
    swing_thigh_m: float
    swing_shank_m: float

    @classmethod
    def of(cls, params: PlantParams) -> LegLengths:
        links = params.body.links
        return cls(links[0].length_m, links[1].length_m, links[3].length_m, links[4].length_m)


def _motion(px: Callable[..., FloatArray], py: Callable[..., FloatArray], t: FloatArray,
            ) -> Motion2:
    return Motion2(px(t), py(t), px(t, 1), py(t, 1), px(t, 2), py(t, 2))


def _single_support_states(hip: Motion2, swing: Motion2, body: AngleMotion,
                           lengths: LegLengths) -> States:
    """q = [stance shank, stance thigh, body, swing thigh, swing shank, swing foot] (eq. 9)."""
    st_lo, st_up = leg_ik(hip, lengths.stance_shank_m, lengths.stance_thigh_m)
    sw_lo, sw_up = leg_ik(hip - swing, lengths.swing_shank_m, lengths.swing_thigh_m)
    flat = np.zeros_like(np.asarray(hip.x, float))  # the swing foot stays flat
    order = (st_lo, st_up, body, sw_up, sw_lo)
    q = np.stack([m.angle for m in order] + [flat], axis=-1)
    w = np.stack([m.rate for m in order] + [flat], axis=-1)
    a = np.stack([m.accel for m in order] + [flat], axis=-1)
    return q, w, a


@dataclass(frozen=True)
class HipBoundary:
    """The hip's free boundary conditions in single support (x direction).

    The hip goes from ``offset - travel/2`` to ``offset + travel/2`` over the
    stance ankle, starting and ending at ``speed_m_per_s`` (so consecutive
    steps chain at the same speed), with end accelerations ``accel_start``
    and ``accel_end`` (m/s^2).
    """

    offset_m: float
    speed_m_per_s: float
    accel_start_mps2: float
    accel_end_mps2: float


@dataclass(frozen=True)
class PlanReport:
    """How the boundary-condition iteration went."""

    iterations: int
    residual_norm: float
    body_initial_rate_rad_s: float


class SingleSupportPlan:
    """One single-support phase: task polynomials, natural body motion, q(t).

    ``states(t)`` gives the desired absolute angles q, rates w and exact
    accelerations w_dot (single-support coordinates of plant/mechanics.py)
    for ``0 <= t <= duration_s``.
    """

    configuration = "single_support"

    def __init__(self, gait: GaitParameters, lengths: LegLengths, hip: HipBoundary,
                 body: PiecewisePolynomial, report: PlanReport) -> None:
        self.gait = gait
        self.lengths = lengths
        self.hip_boundary = hip
        self.report = report
        self.hip_x, self.hip_y, self.swing_x, self.swing_y = _leg_polynomials(gait, hip)
        self.body = body
        #: Each joint's pm as checked or chosen (set by :meth:`GaitPlanner.single_support`).
        self.pm: PmChoice | None = None

    @property
    def duration_s(self) -> float:
        return self.gait.single_support_time_s

    def hip(self, t_s: ArrayLike) -> Motion2:
        return _motion(self.hip_x, self.hip_y, np.asarray(t_s, float))

    def swing_ankle(self, t_s: ArrayLike) -> Motion2:
        return _motion(self.swing_x, self.swing_y, np.asarray(t_s, float))

    def body_motion(self, t_s: ArrayLike) -> AngleMotion:
        t = np.asarray(t_s, float)
        return AngleMotion(self.body(t), self.body(t, 1), self.body(t, 2))

    def states(self, t_s: ArrayLike) -> States:
        t = np.asarray(t_s, float)
        return _single_support_states(self.hip(t), self.swing_ankle(t), self.body_motion(t),
                                      self.lengths)


def _leg_polynomials(gait: GaitParameters, hip: HipBoundary,
                     ) -> tuple[Polynomial, Polynomial, Polynomial, Polynomial]:
    """Hip x, hip y, swing-ankle x, swing-ankle y polynomials of one phase."""
    T = gait.single_support_time_s
    d = gait.hip_travel_single_support_m
    s, h = gait.step_length_m, gait.step_height_m
    hip_x = quintic(0.0, T, (hip.offset_m - d / 2, hip.speed_m_per_s, hip.accel_start_mps2),
                    (hip.offset_m + d / 2, hip.speed_m_per_s, hip.accel_end_mps2))
    # The hip climbs one step height per step at a constant mean vertical speed.
    vy = h / gait.step_time_s
    hip_y = quintic(0.0, T, (gait.hip_height_m - vy * T / 2, vy, 0.0),
                    (gait.hip_height_m + vy * T / 2, vy, 0.0))
    # The swing ankle leaves the rear foothold (-s, -h) and lands on (+s, +h) at
    # rest (it is on the ground in double support); apex at mid-phase.
    swing_x = quintic(0.0, T, (-s, 0.0, 0.0), (s, 0.0, 0.0))
    apex = abs(h) + gait.foot_lift_m
    swing_y = septic(0.0, T, (-h, 0.0, 0.0), (h, 0.0, 0.0),
                     [Condition(T / 2, 0, apex), Condition(T / 2, 1, 0.0)])
    return hip_x, hip_y, swing_x, swing_y


def _hermite_body(t_nodes: FloatArray, theta: FloatArray, rate: FloatArray,
                  accel: FloatArray) -> PiecewisePolynomial:
    """C2 piecewise quintic through (theta, rate, accel) at every node."""
    segs = [quintic(float(t_nodes[k]), float(t_nodes[k + 1]),
                    (float(theta[k]), float(rate[k]), float(accel[k])),
                    (float(theta[k + 1]), float(rate[k + 1]), float(accel[k + 1])))
            for k in range(len(t_nodes) - 1)]
    return PiecewisePolynomial(segs)


class GaitPlanner:
    """Plans Lucy's gait with the host's model (estimated parameters).

    ``params`` is the host's *estimated* :class:`PlantParams` (e.g.
    ``PlantParams.default().with_errors(...)``); the joint ranges come from
    its joint geometries.
    """

    def __init__(self, params: PlantParams | None = None,
                 margin: TorqueMargin | None = None) -> None:
        self.params = params or PlantParams.default()
        self.margin = margin or TorqueMargin()
        self.mechanics = Mechanics(self.params, "single_support")
        self.lengths = LegLengths.of(self.params)
        self._joints = lucy_joints(self.params)

    # --- single support --------------------------------------------------------------------
    def single_support(self, gait: GaitParameters,
                       pm_pa: PmRequest = PM_SIMULATION_PA) -> SingleSupportPlan:
        """Plan one single-support phase for ``gait`` at mean pressure ``pm_pa``.

        ``pm_pa`` is one pm for every joint, one per joint, or ``"auto"``
        (:meth:`resolve_pm`); the plan's :attr:`~SingleSupportPlan.pm` says what
        was checked or chosen. Raises GaitInfeasibleError (kinematics, body
        rotation, or a torque outside a joint's band at its pm).
        """
        plan = self._single_support_motion(gait)
        t = np.linspace(0.0, plan.duration_s, 301)
        plan.pm = self.resolve_pm(self.torque_demand(plan, t, self.mechanics), pm_pa, gait)
        return plan

    def _single_support_motion(self, gait: GaitParameters) -> SingleSupportPlan:
        """The single-support motion, its kinematics and body rotation checked."""
        hip0 = self._pendulum_guess(gait)
        self._check_kinematics(gait, hip0, "single_support")
        t_nodes = _body_nodes(gait.single_support_time_s)
        p = np.array([hip0.offset_m, hip0.speed_m_per_s, hip0.accel_start_mps2,
                      hip0.accel_end_mps2, 0.0])

        def residual(x: FloatArray) -> FloatArray:
            theta, rate, _ = self._natural_body(gait, _hip_of(x), float(x[4]), t_nodes)
            return np.concatenate([theta / _BODY_ANGLE_SCALE_RAD,
                                   [(rate[-1] - rate[0]) / _BODY_RATE_SCALE_RAD_S]])

        p, iterations, norm = _gauss_newton(residual, p)
        hip = _hip_of(p)
        theta, rate, accel = self._natural_body(gait, hip, float(p[4]), t_nodes)
        if not np.all(np.isfinite(theta)) or np.max(np.abs(theta)) > MAX_BODY_ROTATION_RAD:
            worst = float(np.nanmax(np.abs(theta))) if np.any(np.isfinite(theta)) else math.inf
            raise GaitInfeasibleError(
                f"the upper body would rotate {math.degrees(worst):.1f} deg (limit "
                f"{math.degrees(MAX_BODY_ROTATION_RAD):.0f} deg) to keep the ZMP at the ankle; "
                f"lower speed_m_per_s (requested {gait.speed_m_per_s} m/s)",
                joint="upper_body", parameter="speed_m_per_s")
        body = _hermite_body(t_nodes, theta, rate, accel)
        plan = SingleSupportPlan(gait, self.lengths, hip, body,
                                 PlanReport(iterations, norm, float(p[4])))
        t = np.linspace(0.0, plan.duration_s, 301)
        self._check_ranges(plan.states(t)[0], t, "single_support", gait)
        return plan

    def walking_pattern(self, gait: GaitParameters, n_steps: int) -> WalkingPattern:
        """``n_steps`` steps (single + double support each) in the world frame.

        Kinematics and body rotation are checked; the torques of each phase are
        the caller's to check with :meth:`torque_demand` and :meth:`resolve_pm`
        (the configuration, hence the torques, differ per phase).
        """
        return WalkingPattern(self._single_support_motion(gait), n_steps)

    # --- suspended (§6) --------------------------------------------------------------------
    def suspended(self, gait: GaitParameters | None = None, cycles: int = 2,
                  pm_pa: PmRequest = PM_SUSPENDED_PA) -> SuspendedGait:
        """Both legs stepping in the air (§6), ``cycles`` full cycles (2 steps each).

        ``gait`` defaults to :data:`host_pc.gait.SUSPENDED_GAIT` (0.5 km/h).
        The leg motions are those of the walking pattern for ``gait``, seen
        from the hip, with the upper body held fixed. Every joint's
        perfect-tracking torque must lie inside its band at its pm
        (:meth:`resolve_pm`; ``"auto"`` chooses it), or GaitInfeasibleError.
        """
        if cycles < 1:
            raise GaitInfeasibleError(f"cycles must be >= 1, got {cycles}",
                                      joint="none", parameter="cycles")
        gait = gait or SUSPENDED_GAIT
        pattern = self.walking_pattern(gait, 2 * cycles)
        mech = Mechanics(self.params, "suspended")
        susp = SuspendedGait(pattern, mech)
        t = np.linspace(0.0, susp.duration_s, 100 * 2 * cycles + 1)
        self._check_ranges(susp.states(t)[0], t, "suspended", gait)
        susp.pm = self.resolve_pm(self.torque_demand(susp, t, mech), pm_pa, gait)
        return susp

    # --- torques against the muscles' bands (eqs. 4-7) ----------------------------------------
    def torque_demand(self, trajectory: Trajectory, t_s: ArrayLike,
                      mechanics: Mechanics | None = None, phase: str = "") -> TorqueDemand:
        """What ``trajectory`` asks of each joint at the instants ``t_s`` (s): the
        perfect-tracking joint torques (inverse dynamics of eq. 2 on this planner's
        model, ``mechanics`` of the trajectory's configuration) and the torque
        functions t1, t2 of eq. 4 at the planned angles. ``phase`` names the phase
        in refusals (e.g. ``"double support 2"`` for a walking gait)."""
        mech = mechanics or (self.mechanics if trajectory.configuration == "single_support"
                             else Mechanics(self.params,
                                            cast(Configuration, trajectory.configuration)))
        t = np.atleast_1d(np.asarray(t_s, float))
        q, w, a = trajectory.states(t)
        theta = np.array([mech.joint_angles(q[k]) for k in range(len(t))])
        tau = np.array([mech.joint_torques(mech.inverse_dynamics(q[k], w[k], a[k]))
                        for k in range(len(t))])
        def tfs(offset: float) -> FloatArray:
            return np.array([[joint.torque_functions(float(theta[k, j]) + offset)
                              for j, joint in enumerate(self._joints)] for k in range(len(t))])

        tf = tfs(0.0)
        dtf = (tfs(_TF_STEP_RAD) - tfs(-_TF_STEP_RAD)) / (2 * _TF_STEP_RAD)
        return TorqueDemand(trajectory.configuration, phase, t, theta, tau, tf[..., 0],
                            tf[..., 1], dtf[..., 0], dtf[..., 1])

    def pm_windows(self, demand: TorqueDemand) -> tuple[FloatArray, FloatArray]:
        """(pm_low, pm_high) per joint, Pa: the mean pressures whose band holds every
        sample of ``demand`` with :attr:`margin` (empty, low > high, when none does)."""
        m = self.margin.of(demand.tau_nm, demand.t1_nm_per_pa, demand.t2_nm_per_pa)
        low, high = pm_window(demand.t1_nm_per_pa, demand.t2_nm_per_pa, demand.tau_nm - m,
                              demand.tau_nm + m, self.params.muscle.max_gauge_pa)
        return low.max(axis=0), high.min(axis=0)

    def resolve_pm(self, demand: TorqueDemand, pm_pa: PmRequest,
                   gait: GaitParameters) -> PmChoice:
        """Check (or choose) every joint's pm against ``demand``; the walking gait
        calls this per phase.

        A given pm must hold every required torque inside the joint's band
        (:func:`host_pc.delta_p.torque_band`) with :attr:`margin`. A joint asked
        ``None`` (or every joint, for ``"auto"``) gets the lowest pm that does
        (:func:`host_pc.delta_p.pm_window`) and whose passive stiffness keeps the
        pressure control's dead band (the margin's ``pressure_pa``) from moving it
        more than :data:`host_pc.gait.PM_AUTO_TRACKING_RAD`
        (:func:`host_pc.delta_p.pm_for_tracking`), rounded up to 10 mbar and at
        most the window's top: the least air and the most compliant joint that
        still tracks. Raises GaitInfeasibleError naming the joint,
        the time, the torque, the band and the parameter that helps: that joint's
        pm when another pm would do, else (no pm would) the payload or the gait
        parameter whose change most reduces the excess (``gait`` for probing).
        """
        requested = _pm_request(pm_pa)
        low, high = self.pm_windows(demand)
        tracking = pm_for_tracking(demand.t1_nm_per_pa, demand.t2_nm_per_pa,
                                   demand.dt1_nm_per_pa_rad, demand.dt2_nm_per_pa_rad,
                                   self.margin.pressure_pa, PM_AUTO_TRACKING_RAD).max(axis=0)
        chosen = []
        for j, want in enumerate(requested):
            if not low[j] <= high[j]:
                self._refuse_any_pm(demand, j, gait)
            if want is None:
                chosen.append(_auto_pm(float(low[j]), float(high[j]), float(tracking[j])))
            elif not low[j] - 1e-6 <= want <= high[j] + 1e-6:
                self._refuse_pm(demand, j, want, float(low[j]), float(high[j]))
            else:
                chosen.append(want)
        return PmChoice(tuple(chosen), tuple(float(x) for x in low),
                        tuple(float(x) for x in high), tuple(float(x) for x in tracking),
                        tuple(w is None for w in requested), self.margin)

    def _refuse_pm(self, demand: TorqueDemand, j: int, pm: float, low: float,
                   high: float) -> None:
        """Joint j's pm is outside its window [low, high]: name the pm."""
        p_max = self.params.muscle.max_gauge_pa
        lo, hi = torque_band(demand.t1_nm_per_pa[:, j], demand.t2_nm_per_pa[:, j], pm, p_max)
        k, tau, m = _worst_sample(demand, j, lo, hi, self.margin)
        name = demand.joint_names[j]
        if pm < low:
            fix = f"raise the pm of {name} to at least {low / 1e5:.2f} bar"
        else:
            fix = f"lower the pm of {name} to at most {high / 1e5:.2f} bar"
        raise GaitInfeasibleError(
            f"{name} needs {tau:.1f} N m at t = {demand.t_s[k]:.3f} s{demand.where} "
            f"({math.degrees(demand.theta_rad[k, j]):.1f} deg) with a {m:.1f} N m margin, "
            f"beyond what its muscles give at pm = {pm / 1e5:.2f} bar ({lo[k]:.1f}.."
            f"{hi[k]:.1f} N m); {fix} (its band holds the gait from {low / 1e5:.2f} to "
            f"{high / 1e5:.2f} bar), or let the planner choose it (pm \"auto\")",
            joint=name, parameter=PM_PARAMETER)

    def _refuse_any_pm(self, demand: TorqueDemand, j: int, gait: GaitParameters) -> None:
        """No pm holds joint j's torques: name the payload or the gait parameter."""
        p_max = self.params.muscle.max_gauge_pa
        t1, t2 = demand.t1_nm_per_pa[:, j], demand.t2_nm_per_pa[:, j]
        lo, hi = torque_band(t1, t2, p_max / 2, p_max)  # the widest band
        k, tau, m = _worst_sample(demand, j, lo, hi, self.margin)
        configuration = demand.configuration

        def excess(g: GaitParameters, params: PlantParams) -> float:
            return self._widest_band_excess(g, params, configuration, j)

        parameter, direction = _blame(gait, self.params, excess, _default_gait(configuration),
                                      payload=True)
        if parameter == PAYLOAD_PARAMETER:
            now = payload_kg(self.params)
            requested = f"{now:g} kg; Table 1: {TABLE1_LINKS[2].mass_kg:g} kg"
        else:
            requested = f"{getattr(gait, parameter)}"
        name = demand.joint_names[j]
        raise GaitInfeasibleError(
            f"{name} needs {tau:.1f} N m at t = {demand.t_s[k]:.3f} s{demand.where} "
            f"({math.degrees(demand.theta_rad[k, j]):.1f} deg) with a {m:.1f} N m margin, "
            f"beyond what its muscles give at any pm (at most {lo[k]:.1f}..{hi[k]:.1f} N m, "
            f"one muscle at {p_max / 1e5:.1f} bar and the other empty); {direction} "
            f"{parameter} (requested {requested})", joint=name, parameter=parameter)

    def _widest_band_excess(self, gait: GaitParameters, params: PlantParams,
                            configuration: str, j: int) -> float:
        """How far (N m) joint j's torque with margin leaves the widest band, on the
        pendulum-guess motion with the body upright (cheap; for blame probing)."""
        planner = self if params is self.params else GaitPlanner(params, self.margin)
        plan = _kinematic_plan(gait, planner._pendulum_guess(gait), planner.lengths)
        traj: Trajectory = plan
        if configuration != "single_support":
            traj = SuspendedGait(WalkingPattern(plan, 2), Mechanics(params, "suspended"))
        demand = planner.torque_demand(traj, np.linspace(0.0, traj.duration_s, 61))
        p_max = params.muscle.max_gauge_pa
        tau, t1, t2 = demand.tau_nm[:, j], demand.t1_nm_per_pa[:, j], demand.t2_nm_per_pa[:, j]
        m = self.margin.of(tau, t1, t2)
        lo, hi = torque_band(t1, t2, p_max / 2, p_max)
        return float(np.max(np.maximum(tau + m - hi, lo - (tau - m))))

    # --- pieces ----------------------------------------------------------------------------
    def _pendulum_guess(self, gait: GaitParameters) -> HipBoundary:
        """Linear-inverted-pendulum start: x_G'' = (g/z_G) x_G, symmetric over the ankle.

        The hip is offset so that the centre of gravity (not the hip) is
        centred over the ankle at mid-phase; the pendulum moving from
        -d/2 to +d/2 in T has speed (d/2) w coth(wT/2) and accelerations
        -/+ w^2 d/2 at the ends, w = sqrt(g/z_G).
        """
        T = gait.single_support_time_s
        d = gait.hip_travel_single_support_m
        mid = HipBoundary(0.0, d / T, 0.0, 0.0)
        q, _, _ = _kinematic_plan(gait, mid, self.lengths).states(np.array([T / 2]))
        if np.all(np.isfinite(q)):
            m = self.mechanics.masses_kg
            com = self.mechanics.com_positions(q[0])
            x_g = float((m * com[:, 0]).sum() / m.sum())
            z_g = float((m * com[:, 1]).sum() / m.sum())
            x_hip = float(self.mechanics.joint_positions(q[0])[2, 0])
        else:  # out of reach: any guess will do, the range check reports it
            x_g, z_g, x_hip = 0.0, gait.hip_height_m, 0.0
        omega = math.sqrt(self.mechanics.gravity_mps2 / z_g)
        return HipBoundary(-(x_g - x_hip), d / 2 * omega / math.tanh(omega * T / 2),
                           -omega**2 * d / 2, omega**2 * d / 2)

    def _natural_body(self, gait: GaitParameters, hip: HipBoundary, rate0_rad_s: float,
                      t_nodes: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Integrate the zero-ZMP body ODE (RK4, one step per node interval) from upright."""
        h = float(t_nodes[1] - t_nodes[0])
        n = len(t_nodes) - 1
        t_all = np.linspace(0.0, t_nodes[-1], 2 * n + 1)  # nodes and midpoints
        legs = _kinematic_plan(gait, hip, self.lengths).states(t_all)
        mech = self.mechanics

        def accel(i: int, theta: float, rate: float) -> float:
            return _body_accel(mech, legs[0][i], legs[1][i], legs[2][i], theta, rate)

        theta = np.empty(n + 1)
        rate = np.empty(n + 1)
        acc = np.empty(n + 1)
        th, om = 0.0, rate0_rad_s
        theta[0], rate[0], acc[0] = th, om, accel(0, th, om)
        for k in range(n):
            im, i1 = 2 * k + 1, 2 * k + 2
            k1v, k1a = om, acc[k]
            k2v = om + h / 2 * k1a
            k2a = accel(im, th + h / 2 * k1v, k2v)
            k3v = om + h / 2 * k2a
            k3a = accel(im, th + h / 2 * k2v, k3v)
            k4v = om + h * k3a
            k4a = accel(i1, th + h * k3v, k4v)
            th += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            om += h / 6 * (k1a + 2 * k2a + 2 * k3a + k4a)
            theta[k + 1], rate[k + 1], acc[k + 1] = th, om, accel(i1, th, om)
        return theta, rate, acc

    def _kinematic_violation(self, gait: GaitParameters) -> float:
        """Worst range excess (rad) of the pendulum-guess motion, for blame probing.

        An out-of-reach leg counts by how far (m, per m of shank) its hip lies
        beyond the reach at the knee's smallest flexion, so that the measure
        keeps a slope there too.
        """
        plan = _kinematic_plan(gait, self._pendulum_guess(gait), self.lengths)
        t = np.linspace(0.0, plan.duration_s, 81)
        q = plan.states(t)[0]
        excess, angles = _range_excess(q, self.mechanics, self._limits())
        worst = float(np.max(np.where(np.isfinite(angles), excess, 0.0)))
        knee_min = self.params.knee.theta_min_rad
        L = self.lengths
        for rel, lo, up in ((plan.hip(t), L.stance_shank_m, L.stance_thigh_m),
                            (plan.hip(t) - plan.swing_ankle(t), L.swing_shank_m, L.swing_thigh_m)):
            reach = math.sqrt(lo**2 + up**2 + 2 * lo * up * math.cos(knee_min))
            beyond = float(np.max(np.hypot(rel.x, rel.y))) - reach
            worst = max(worst, knee_min + beyond / lo if beyond > 0 else worst)
        return worst

    def _limits(self) -> FloatArray:
        return np.array([[g.theta_min_rad, g.theta_max_rad]
                         for g in self.params.joint_geometries()])

    def _check_kinematics(self, gait: GaitParameters, hip: HipBoundary, configuration: str,
                          ) -> None:
        plan = _kinematic_plan(gait, hip, self.lengths)
        t = np.linspace(0.0, plan.duration_s, 101)
        self._check_ranges(plan.states(t)[0], t, configuration, gait)

    def _check_ranges(self, q: FloatArray, t: FloatArray, configuration: str,
                      gait: GaitParameters) -> None:
        mech = self.mechanics if configuration == "single_support" else Mechanics(
            self.params, "suspended")
        limits = self._limits()
        excess, angles = _range_excess(q, mech, limits)
        if np.max(excess) <= 1e-9:
            return
        k, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
        name = JOINT_NAMES[configuration][j]
        parameter, direction = _blame(gait, self.params,
                                      lambda g, _: self._kinematic_violation(g),
                                      _default_gait(configuration))
        lo, hi = np.degrees(limits[j])
        if math.isfinite(angles[k, j]):
            reached = f"reaches {math.degrees(angles[k, j]):.1f} deg"
        else:
            reached = "would have to stretch beyond straight (hip out of the leg's reach)"
        raise GaitInfeasibleError(
            f"{name} {reached} at t = {t[k]:.3f} s, outside its range {lo:.0f}..{hi:.0f} deg "
            f"({configuration}); {direction} {parameter} "
            f"(requested {getattr(gait, parameter)})", joint=name, parameter=parameter)


def _hip_of(p: FloatArray) -> HipBoundary:
    return HipBoundary(float(p[0]), float(p[1]), float(p[2]), float(p[3]))


def _body_nodes(duration_s: float) -> FloatArray:
    n = max(8, math.ceil(duration_s / BODY_NODE_SPACING_S))
    return np.linspace(0.0, duration_s, n + 1)


def _kinematic_plan(gait: GaitParameters, hip: HipBoundary, lengths: LegLengths,
                    ) -> SingleSupportPlan:
    """A plan with the body held upright (before the body's motion is known)."""
    T = gait.single_support_time_s
    upright = PiecewisePolynomial([Polynomial(0.0, T, (0.0,))])
    return SingleSupportPlan(gait, lengths, hip, upright, PlanReport(0, math.nan, 0.0))


def _ground_moment(mech: Mechanics, q: FloatArray, w: FloatArray, wdot: FloatArray) -> float:
    """Moment about the ground point below the stance ankle (N m): ZMP times normal force."""
    _, fy, cop = mech.ground_reaction(q, w, wdot)
    return cop * fy


def _body_accel(mech: Mechanics, q: FloatArray, w: FloatArray, wdot: FloatArray,
                theta: float, rate: float) -> float:
    """Upper-body acceleration that puts the ZMP at the ankle (the moment is affine in it)."""
    q = q.copy()
    w = w.copy()
    wdot = wdot.copy()
    q[2], w[2], wdot[2] = theta, rate, 0.0
    m0 = _ground_moment(mech, q, w, wdot)
    wdot[2] = 1.0
    m1 = _ground_moment(mech, q, w, wdot) - m0
    return -m0 / m1


def _gauss_newton(residual: Callable[[FloatArray], FloatArray], p0: FloatArray,
                  ) -> tuple[FloatArray, int, float]:
    """Minimise |residual|^2 by Gauss-Newton with a forward-difference Jacobian."""
    p = p0.astype(float).copy()
    r = residual(p)
    for iteration in range(1, _MAX_ITERATIONS + 1):
        if not np.all(np.isfinite(r)):
            break
        jac = np.empty((len(r), len(p)))
        for j in range(len(p)):
            dp = np.zeros_like(p)
            dp[j] = 1e-6
            jac[:, j] = (residual(p + dp) - r) / 1e-6
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        p_new = p + step
        r_new = residual(p_new)
        # Step halving keeps the iteration monotone far from the solution.
        for _ in range(5):
            if np.all(np.isfinite(r_new)) and r_new @ r_new <= r @ r * (1 + 1e-12):
                break
            step /= 2
            p_new = p + step
            r_new = residual(p_new)
        p, r = p_new, r_new
        if np.max(np.abs(step)) < 1e-8:
            return p, iteration, float(np.linalg.norm(r))
    return p, _MAX_ITERATIONS, float(np.linalg.norm(r))


def _range_excess(q: FloatArray, mech: Mechanics, limits: FloatArray,
                  ) -> tuple[FloatArray, FloatArray]:
    """Per sample and joint, how far (rad) the joint angle lies outside its range.

    A leg whose hip is out of reach (NaN angles) is charged to its knee, by a
    full range (pi): the knee would have to stretch beyond straight.
    """
    B = mech.rel_matrix
    # NaN-safe B q: a joint is NaN only if one of *its* link angles is.
    angles = np.nan_to_num(q) @ B.T + mech.rel_offset
    angles[(np.isnan(q).astype(float) @ (B != 0).T) > 0] = np.nan
    lo, hi = limits[:, 0], limits[:, 1]
    with np.errstate(invalid="ignore"):
        excess = np.maximum(lo - angles, 0.0) + np.maximum(angles - hi, 0.0)
    excess = np.where(np.isfinite(angles), excess, 0.0)
    for knee, leg in ((1, (0, 1, 2)), (4, (3, 4, 5))):  # both configurations' unit order
        out_of_reach = ~np.all(np.isfinite(angles[..., leg]), axis=-1)
        excess[..., knee] = np.where(out_of_reach, math.pi, excess[..., knee])
    return excess, angles


def _default_gait(configuration: str) -> GaitParameters:
    """The feasible defaults a request is compared with (§5, or the §6 hanging gait)."""
    return GaitParameters() if configuration == "single_support" else SUSPENDED_GAIT


def payload_kg(params: PlantParams) -> float:
    """The upper body's mass (Table 1 link 3, "a possible payload") as a scenario gives
    it: ``params``' value without the model's mass error, which scales every link alike."""
    error = params.body.links[0].mass_kg / TABLE1_LINKS[0].mass_kg
    return params.body.links[2].mass_kg / error


def with_payload_kg(params: PlantParams, mass_kg: float) -> PlantParams:
    """``params`` with the upper body at ``mass_kg`` (before the model's mass error)."""
    error = params.body.links[0].mass_kg / TABLE1_LINKS[0].mass_kg
    links = list(params.body.links)
    links[2] = replace(links[2], mass_kg=mass_kg * error)
    return replace(params, body=replace(params.body, links=tuple(links)))


def _blame(gait: GaitParameters, params: PlantParams,
           violation: Callable[[GaitParameters, PlantParams], float],
           default: GaitParameters, payload: bool = False) -> tuple[str, str]:
    """The parameter to change, and which way: the one whose change most reduces
    the violation, looked for first among those the request changed from the
    ``default`` gait and Table 1's payload (the defaults are feasible, so one of
    those made it infeasible). With ``payload``, the upper-body mass is a candidate."""
    base = violation(gait, params)
    candidates: list[tuple[str, bool, Callable[[float], tuple[GaitParameters, PlantParams]]]] = []
    for name, step in _BLAMEABLE:
        def probe(sign: float, name: str = name, step: float = step,
                  ) -> tuple[GaitParameters, PlantParams]:
            return replace(gait, **{name: getattr(gait, name) + sign * step}), params
        candidates.append((name, getattr(gait, name) != getattr(default, name), probe))
    if payload:
        mass = payload_kg(params)

        def probe_payload(sign: float) -> tuple[GaitParameters, PlantParams]:
            if mass + sign * _PAYLOAD_STEP_KG <= 0:
                raise ParameterError("no payload below 0 kg")
            return gait, with_payload_kg(params, mass + sign * _PAYLOAD_STEP_KG)
        changed = abs(mass - TABLE1_LINKS[2].mass_kg) > 1e-9 * TABLE1_LINKS[2].mass_kg
        candidates.append((PAYLOAD_PARAMETER, changed, probe_payload))
    changed_names = [c for c in candidates if c[1]]
    for group in (changed_names, candidates):
        best: tuple[float, str, str] | None = None
        for name, _, make in group:
            for sign in (+1.0, -1.0):
                try:
                    gain = base - violation(*make(sign))
                except ParameterError:  # a probe outside the valid range is skipped
                    continue
                if gain > 0 and (best is None or gain > best[0]):
                    best = (gain, name, "increase" if sign > 0 else "reduce")
        if best is not None:
            return best[1], best[2]
    return (changed_names[0][0] if changed_names else "speed_m_per_s"), "change"


@dataclass(frozen=True)
class TorqueDemand:
    """What a motion asks of each joint: per sample (rows) and joint (columns, unit
    order), the perfect-tracking torque and the torque functions of eq. 4 at the
    planned angle (:meth:`GaitPlanner.torque_demand`)."""

    configuration: str
    phase: str
    t_s: FloatArray  #: (n,) instants, s
    theta_rad: FloatArray  #: (n, 6) joint angles
    tau_nm: FloatArray  #: (n, 6) joint torques, N m
    t1_nm_per_pa: FloatArray  #: (n, 6) eq. 4's t1
    t2_nm_per_pa: FloatArray  #: (n, 6) eq. 4's t2
    dt1_nm_per_pa_rad: FloatArray  #: (n, 6) d t1 / d theta
    dt2_nm_per_pa_rad: FloatArray  #: (n, 6) d t2 / d theta

    @property
    def joint_names(self) -> tuple[str, ...]:
        return JOINT_NAMES[self.configuration]

    @property
    def where(self) -> str:
        """`` (phase)`` for messages, or nothing."""
        return f" ({self.phase})" if self.phase else ""


@dataclass(frozen=True)
class PmChoice:
    """Each joint's mean pressure (unit order, Pa gauge) as checked or chosen, with
    the window of pm that holds the demand with the margin and which were chosen."""

    pm_pa: tuple[float, ...]
    #: The window of pm whose band holds the demand with the margin.
    low_pa: tuple[float, ...]
    high_pa: tuple[float, ...]
    #: The pm whose stiffness keeps the dead band's angle error within tolerance.
    tracking_pa: tuple[float, ...]
    auto: tuple[bool, ...]
    margin: TorqueMargin


def _auto_pm(low_pa: float, high_pa: float, tracking_pa: float) -> float:
    """The ``"auto"`` choice in the window [low, high]: at least ``low`` and, where the
    window allows, ``tracking``; on the 10 mbar grid where it fits."""
    step = PM_AUTO_STEP_PA
    pm = math.ceil(max(low_pa, tracking_pa, step) / step - 1e-9) * step
    if pm > high_pa:
        pm = math.floor(high_pa / step + 1e-9) * step
    return pm if low_pa <= pm <= high_pa else 0.5 * (low_pa + high_pa)


def _pm_request(pm_pa: PmRequest) -> list[float | None]:
    """Six entries, None where the planner chooses."""
    if isinstance(pm_pa, str):
        if pm_pa != "auto":
            raise ParameterError(f"pm must be a number, six numbers or 'auto', got {pm_pa!r}")
        return [None] * 6
    if isinstance(pm_pa, int | float):
        values: list[float | None] = [float(pm_pa)] * 6
    else:
        values = [None if v is None else float(v) for v in pm_pa]
    if len(values) != 6:
        raise ParameterError(f"pm takes one value or 6 (unit order), got {len(values)}")
    for v in values:
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ParameterError(f"pm must be > 0 Pa gauge, got {v}")
    return values


def _worst_sample(demand: TorqueDemand, j: int, lo: FloatArray, hi: FloatArray,
                  margin: TorqueMargin) -> tuple[int, float, float]:
    """(sample, torque, margin) where joint j's torque leaves [lo, hi] the most."""
    tau = demand.tau_nm[:, j]
    m = margin.of(tau, demand.t1_nm_per_pa[:, j], demand.t2_nm_per_pa[:, j])
    k = int(np.argmax(np.maximum(tau + m - hi, lo - (tau - m))))
    return k, float(tau[k]), float(m[k])


class WalkingPattern:
    """Consecutive steps in the world frame, C2 at every phase boundary.

    Step k (k = 0, 1, ...) is single support on foot ``k % 2`` (0 = foot A,
    the left leg in the suspended gait) during ``[k T_step, k T_step + T_ss]``
    and double support until ``(k + 1) T_step``. Its stance foot stands at
    ``x = k * step_length, y = k * step_height``. In double support both
    feet rest; the hip and the upper body follow quintics from the end state
    of one single-support phase to the start state of the next, so hip,
    body and feet are continuous in position, velocity and acceleration.
    """

    def __init__(self, plan: SingleSupportPlan, n_steps: int) -> None:
        if n_steps < 1:
            raise GaitInfeasibleError(f"n_steps must be >= 1, got {n_steps}",
                                      joint="none", parameter="n_steps")
        g = plan.gait
        self.plan = plan
        self.n_steps = n_steps
        T_ss, T_step = g.single_support_time_s, g.step_time_s
        s, h = g.step_length_m, g.step_height_m
        hip_x: list[Polynomial] = []
        hip_y: list[Polynomial] = []
        body: list[Polynomial] = []
        feet_x: list[list[Polynomial]] = [[], []]
        feet_y: list[list[Polynomial]] = [[], []]
        foot_pos = [[0.0, 0.0], [-s, -h]]  # foot A stance first, foot B behind
        for k in range(n_steps):
            t0 = k * T_step
            x0, y0 = k * s, k * h
            stance, swing = k % 2, 1 - k % 2
            hip_x.append(plan.hip_x.shifted(t0).plus_constant(x0))
            hip_y.append(plan.hip_y.shifted(t0).plus_constant(y0))
            body.extend(seg.shifted(t0) for seg in plan.body.segments)
            feet_x[stance].append(Polynomial(t0, t0 + T_ss, (foot_pos[stance][0],)))
            feet_y[stance].append(Polynomial(t0, t0 + T_ss, (foot_pos[stance][1],)))
            feet_x[swing].append(plan.swing_x.shifted(t0).plus_constant(x0))
            feet_y[swing].append(plan.swing_y.shifted(t0).plus_constant(y0))
            foot_pos[swing] = [x0 + s, y0 + h]
            # Double support: from this step's end state to the next step's start.
            t1, t2 = t0 + T_ss, t0 + T_step
            hip_x.append(quintic(t1, t2, _shift(plan.hip_x.state(T_ss), x0),
                                 _shift(plan.hip_x.state(0.0), x0 + s)))
            hip_y.append(quintic(t1, t2, _shift(plan.hip_y.state(T_ss), y0),
                                 _shift(plan.hip_y.state(0.0), y0 + h)))
            body.append(quintic(t1, t2, plan.body.segments[-1].state(T_ss),
                                plan.body.segments[0].state(0.0)))
            for foot in (0, 1):
                feet_x[foot].append(Polynomial(t1, t2, (foot_pos[foot][0],)))
                feet_y[foot].append(Polynomial(t1, t2, (foot_pos[foot][1],)))
        self.hip_x = PiecewisePolynomial(hip_x)
        self.hip_y = PiecewisePolynomial(hip_y)
        self.body = PiecewisePolynomial(body)
        self.foot_x = (PiecewisePolynomial(feet_x[0]), PiecewisePolynomial(feet_x[1]))
        self.foot_y = (PiecewisePolynomial(feet_y[0]), PiecewisePolynomial(feet_y[1]))

    @property
    def duration_s(self) -> float:
        return self.n_steps * self.plan.gait.step_time_s

    def phase_boundaries_s(self) -> list[float]:
        """Start and end times of every single- and double-support phase."""
        g = self.plan.gait
        out = [0.0]
        for k in range(self.n_steps):
            out += [k * g.step_time_s + g.single_support_time_s, (k + 1) * g.step_time_s]
        return out

    def hip(self, t_s: ArrayLike) -> Motion2:
        return _motion(self.hip_x, self.hip_y, np.asarray(t_s, float))

    def foot(self, index: int, t_s: ArrayLike) -> Motion2:
        return _motion(self.foot_x[index], self.foot_y[index], np.asarray(t_s, float))


def _shift(state: tuple[float, float, float], offset: float) -> tuple[float, float, float]:
    return (state[0] + offset, state[1], state[2])


class SuspendedGait:
    """§6: the walking pattern's leg motions seen from the fixed hip, both feet in the air.

    Suspended coordinates of plant/mechanics.py: q = [left shank, left thigh,
    left foot, right thigh, right shank, right foot]; the left leg is foot A
    of the pattern (stance in even steps), the right leg foot B. The feet
    stay parallel to the walking ground, which is taken perpendicular to the
    fixed upper body.
    """

    configuration = "suspended"

    def __init__(self, pattern: WalkingPattern, mechanics: Mechanics) -> None:
        self.pattern = pattern
        self.mechanics = mechanics
        self.lengths = pattern.plan.lengths
        #: Each joint's pm as checked or chosen (set by :meth:`GaitPlanner.suspended`).
        self.pm: PmChoice | None = None

    @property
    def duration_s(self) -> float:
        return self.pattern.duration_s

    @property
    def cycles(self) -> float:
        return self.pattern.n_steps / 2

    def states(self, t_s: ArrayLike) -> States:
        t = np.asarray(t_s, float)
        hip = self.pattern.hip(t)
        left_lo, left_up = leg_ik(hip - self.pattern.foot(0, t), self.lengths.stance_shank_m,
                                  self.lengths.stance_thigh_m)
        right_lo, right_up = leg_ik(hip - self.pattern.foot(1, t), self.lengths.swing_shank_m,
                                    self.lengths.swing_thigh_m)
        # The walking frame turns with the fixed upper body: every absolute angle
        # is offset by the body's angle (feet flat in that frame).
        tb = self.mechanics.body.suspended_body_angle_rad
        zero = np.zeros_like(t)
        order = (left_lo, left_up, None, right_up, right_lo, None)
        q = np.stack([m.angle if m else zero for m in order], axis=-1) + tb
        w = np.stack([m.rate if m else zero for m in order], axis=-1)
        a = np.stack([m.accel if m else zero for m in order], axis=-1)
        return q, w, a


class TabulatedTrajectory:
    """A trajectory sampled once per control period, for the 2 kHz host cycle.

    Row ``k`` holds (q, w, w_dot) at ``t = k * period``; past the end the
    final position is held with zero rate and acceleration.
    """

    def __init__(self, trajectory: Trajectory, period_ns: int) -> None:
        if period_ns <= 0:
            raise GaitInfeasibleError(f"period_ns must be > 0, got {period_ns}",
                                      joint="none", parameter="period_ns")
        self.configuration = trajectory.configuration
        self.period_ns = period_ns
        self.duration_s = trajectory.duration_s
        n = int(math.floor(trajectory.duration_s * 1e9 / period_ns + 1e-9)) + 1
        t = np.arange(n) * (period_ns * 1e-9)
        self.q, self.w, self.wdot = (np.ascontiguousarray(x) for x in trajectory.states(t))
        self._hold = (self.q[-1].copy(), np.zeros(6), np.zeros(6))

    def __len__(self) -> int:
        return len(self.q)

    def sample(self, cycle: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(q, w, w_dot) of control period ``cycle`` (held after the end)."""
        if 0 <= cycle < len(self.q):
            return self.q[cycle], self.w[cycle], self.wdot[cycle]
        if cycle < 0:
            return self.q[0], self.w[0], self.wdot[0]
        return self._hold

    def states(self, t_s: ArrayLike) -> States:
        k = np.rint(np.asarray(t_s, float) * 1e9 / self.period_ns).astype(int)
        k = np.clip(k, 0, len(self.q) - 1)
        return self.q[k], self.w[k], self.wdot[k]


def zmp_course(mechanics: Mechanics, trajectory: Trajectory, t_s: Sequence[float] | FloatArray,
               ) -> FloatArray:
    """ZMP x (m from the ankle) under perfect tracking, from the exact accelerations."""
    q, w, a = trajectory.states(np.asarray(t_s, float))
    return np.array([mechanics.zmp_x(q[i], w[i], a[i]) for i in range(len(q))])
