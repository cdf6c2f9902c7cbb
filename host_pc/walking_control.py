"""The walking controller: computed torque on the ground, single and double support.

A :class:`host_pc.controller.Controller` (the host port) for the ground
configuration (:mod:`host_pc.walking`; docs/control.md, "Walking on the
ground"). Per 500 us period:

1. **State.** The physical joint units' angles (left ankle .. right ankle)
   through the alpha-beta observer (:mod:`host_pc.state`, predicting with the
   acceleration asked for last period); the units stay physical, only the
   model's roles move.
2. **Roles.** The model's stance (root) foot is the trailing foot of a double
   support until the landed foot carries more than half the weight, then the
   landed one (the closing step's never does: its share ends at one half). The
   single-support model of :mod:`plant.mechanics` (stance ankle .. swing
   ankle) is the unit order when the left foot stands and the unit order
   reversed when the right one does (:data:`host_pc.walking.REVERSED`); the
   model rooted on the right foot has the legs' links exchanged.
3. **Touch-down** from the sensor unit's ground force on each foot (SN_FY_LEFT,
   SN_FY_RIGHT, docs/protocol.md): once the swing is in its last
   :data:`TOUCHDOWN_WINDOW` and the swing foot carries more than
   :data:`TOUCHDOWN_FORCE_N` for two periods in a row, the touch-down is
   detected, and the weight transfer starts at the planned touch-down (or at
   the detection if that is later): the foot meets the floor tangentially and
   hovers on it for tens of milliseconds, so the detection's instant is decided
   by round-off and must not time the transfer (docs/control.md, "Touch-down
   from the sensor unit"). Without that force the stance foot keeps the weight
   and the transfer waits for it up to :data:`TOUCHDOWN_LATE_S` past the
   planned instant, then follows the clock (counted in
   :attr:`WalkingController.walk`).
4. **Computed torque** (eq. 3) on the model rooted on the stance foot. In
   single support it is the paper's. In double support the chain is closed
   (six actuators, three degrees of freedom: hip x, y and the upper body):
   feedback acts on the stance leg's and the body's coordinates only (the
   other leg's follow from the closure; their desired angles at the units are
   the measured ones, so the local PI does not fight the floor), and the
   redundancy is resolved by the load share: the other foot carries the
   planned share s of the total ground force the commanded motion needs, at
   its ankle offset as the stance foot's centre of pressure
   (:func:`host_pc.walking.double_support_torques`).
5. **Delta-p** (eqs. 4-7) per physical joint at its pm; setpoints.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bus import messages, regmap
from host_pc.computed_torque import ComputedTorque
from host_pc.controller import Controller
from host_pc.cycle import CycleStats, JointSetpoint, Telemetry
from host_pc.delta_p import DeltaPUnit
from host_pc.port import HostContext
from host_pc.state import AlphaBetaObserver, counts_to_rad, rad_to_counts
from host_pc.trajectory import TabulatedTrajectory
from host_pc.walking import (
    LEFT,
    PHASE_DOUBLE,
    REVERSED,
    GroundPlan,
    Step,
    root_mechanics,
    share_at,
    sole_generalized_force,
)
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints

FloatArray = NDArray[np.float64]

#: Touch-down: the swing foot's vertical ground force above this, N (about a tenth
#: of the weight: well above the sensor's noise and a grazing toe, well below a foot
#: that takes the load).
TOUCHDOWN_FORCE_N = 30.0
#: ... in the last fraction of the swing (earlier force is a scuff, not a touch-down).
TOUCHDOWN_WINDOW = 0.25
#: ... on this many consecutive fresh sensor readings.
TOUCHDOWN_SAMPLES = 2
#: Past the planned touch-down the swap waits this long for the force, then follows the clock.
TOUCHDOWN_LATE_S = 0.02
#: Sensor-unit words of the feet's vertical forces (0.1 N).
N_PER_LSB = regmap.N_PER_FORCE_LSB


@dataclass
class WalkStats:
    """What the controller saw of the walk (summary.json ``walk``)."""

    #: Per step: the detected touch-down (plan time, s; None: by the clock).
    touchdown_s: list[float | None] = field(default_factory=list)
    #: Per step: the planned touch-down (s).
    planned_touchdown_s: list[float] = field(default_factory=list)
    by_clock: int = 0
    #: Periods in double support (closed chain).
    double_support_periods: int = 0

    def figures(self) -> dict[str, int | float]:
        """The host's walk figures for summary.json's ``host`` table."""
        detected = [t for t in self.touchdown_s if t is not None]
        early = [p - t for t, p in zip(self.touchdown_s, self.planned_touchdown_s,
                                       strict=False) if t is not None]
        return {"touchdowns_by_force": len(detected), "touchdowns_by_clock": self.by_clock,
                "touchdown_early_max_s": max(early) if early else 0.0,
                "touchdown_late_max_s": max(0.0, -min(early)) if early else 0.0,
                "double_support_periods": self.double_support_periods}


class WalkingTrajectory(TabulatedTrajectory):
    """The host-port trajectory of a walk (configuration ``"ground"``): the plan's
    left-rooted samples, one per period (the plan is on the period grid already: its rows
    are the table), and the plan itself."""

    def __init__(self, plan: GroundPlan, period_ns: int) -> None:
        if abs(plan.period_s * 1e9 - period_ns) > 1e-3:
            raise ParameterError(f"the walk is planned every {plan.period_s * 1e9:.0f} ns, "
                                 f"the host period is {period_ns} ns")
        self.plan = plan
        self.configuration = "ground"
        self.period_ns = period_ns
        self.duration_s = plan.duration_s
        self.q, self.w, self.wdot = plan.q, plan.w, plan.wdot
        self._hold = (self.q[-1].copy(), np.zeros(6), np.zeros(6))


class WalkingController(Controller):
    """Walking on the ground (module doc); factory :meth:`from_context`."""

    def __init__(self, context: HostContext) -> None:
        traj = context.trajectory
        if not isinstance(traj, WalkingTrajectory):
            raise ParameterError("the walking controller needs a walk on the ground "
                                 "(configuration = \"ground\")")
        self.context = context
        self.trajectory = traj  # type: ignore[assignment]
        self.plan: GroundPlan = traj.plan
        self.config = context.config
        self.root_models = root_mechanics(context.estimated)
        self.mechanics = self.root_models[LEFT]
        self.delta_p = DeltaPUnit(lucy_joints(context.estimated), context.config.pm_pa,
                                  context.estimated.muscle.max_gauge_pa)
        from host_pc.cycle import HostStats
        self.stats = HostStats()
        self.unit_configs: list[messages.JointConfig] | None = None
        self._angles: FloatArray | None = None
        self._last_tick: list[int | None] = [None] * regmap.N_JOINT_UNITS
        gains = context.config.gains
        self._ct = tuple(ComputedTorque(m, gains) for m in self.root_models)
        self._kp = np.full(6, gains.kp_per_s2)
        self._kd = np.full(6, gains.kd_per_s)
        self._kp_closed = self._kp.copy()
        self._kd_closed = self._kd.copy()
        self._kp_closed[3:] = 0.0
        self._kd_closed[3:] = 0.0
        self.observer = AlphaBetaObserver(6, context.config.period_ns * 1e-9,
                                          context.config.observer_bandwidth_rad_s)
        self._accel = np.zeros(6)
        B = self.mechanics.rel_matrix
        self._B = B
        self._B_inv = np.linalg.inv(B)
        self._theta_des = traj.q @ B.T  # physical joint angles of every row
        self._counts = rad_to_counts(self._theta_des)
        geometries = context.estimated.joint_geometries()
        self._theta_lo = np.array([g.theta_min_rad for g in geometries])
        self._theta_hi = np.array([g.theta_max_rad for g in geometries])
        self._period = -1
        self.root = LEFT
        self._next = 0  # the step whose touch-down is awaited
        self._t_touch: float | None = None  # when the last weight transfer started (plan s)
        self._touch_run = 0
        self._detected_s: float | None = None  # the awaited touch-down's detection (plan time)
        self._last_sensor_tick: int | None = None
        self.walk = WalkStats(planned_touchdown_s=[s.t_touch_s for s in self.plan.steps])
        self.last: CycleStats | None = None
        self._flags = regmap.SPF_ENABLE | (regmap.SPF_PI_ENABLE if self.config.pi_enable else 0)
        self._pm_mbar = [int(round(p / regmap.PA_PER_MBAR)) for p in self.delta_p.pm_pa]

    @classmethod
    def from_context(cls, context: HostContext) -> WalkingController:
        return cls(context)

    # --- the port -------------------------------------------------------------------------
    def hold_setpoints(self) -> messages.Setpoints:
        """The stand's pose with the start's load share (eq. 7 at the planned torques)."""
        theta = self._theta_des[0]
        tau = self._torques(0, LEFT, *self.plan.root_states(0, LEFT), feedback=False)[0]
        out = self.delta_p.compute(theta, tau)
        flags = self._flags | regmap.SPF_RESET_FAULTS
        pm = [int(round(p / regmap.PA_PER_MBAR)) for p in self.delta_p.pm_pa]
        return messages.Setpoints(tuple(
            messages.JointSetpoint(flags, int(self._counts[0, i]), pm[i],
                                   int(round(out.dp_pa[i] / regmap.PA_PER_MBAR)))
            for i in range(6)), messages.SensorSetpoint(regmap.SPF_RESET_FAULTS))

    def step(self, telemetry: Telemetry | None, period: int,
             ) -> tuple[Sequence[JointSetpoint], CycleStats | None]:
        setpoints, _ = super().step(telemetry, period)
        return setpoints, self.last

    def measured_angles_rad(self) -> FloatArray | None:
        return self.observer.angle if self.observer.initialised else None

    # --- the law ----------------------------------------------------------------------------
    def _shares(self, t: float) -> tuple[float, float]:
        """(left, right) load shares at plan time ``t`` given the detected touch-downs."""
        plan = self.plan
        steps = plan.steps
        if t < steps[0].t_lift_s:
            other = 0.5 * (1.0 - share_at(t / steps[0].t_lift_s))
            return (1.0 - other, other)
        # the latest step whose touch-down happened (detected or by the clock)
        done = self._next - 1
        if done < 0:
            return (1.0, 0.0)  # first swing: the left foot stands
        st = steps[done]
        t_d = self._t_touch if self._t_touch is not None else st.t_touch_s
        last = done == len(steps) - 1
        if t >= st.t_end_s and not last:
            new = 1.0
        else:
            u = (t - t_d) / max(st.t_end_s - t_d, 1e-3)
            new = share_at(u)
            if last:
                new *= 0.5
        out = [0.0, 0.0]
        out[st.swing] = new
        out[st.stance] = 1.0 - new
        return (out[0], out[1])

    def _touchdown(self, telemetry: Telemetry | None, t: float) -> None:
        """Swap the roles when the awaited step's foot has touched down (module doc)."""
        steps = self.plan.steps
        if self._next >= len(steps):
            return
        st: Step = steps[self._next]
        window_start = st.t_touch_s - TOUCHDOWN_WINDOW * (st.t_touch_s - st.t_lift_s)
        force = _foot_force_n(telemetry, st.swing)
        fresh = telemetry is not None and telemetry.sensor is not None and \
            telemetry.sensor.tick != self._last_sensor_tick
        if telemetry is not None and telemetry.sensor is not None:
            self._last_sensor_tick = telemetry.sensor.tick
        if t >= window_start and force is not None and fresh:
            self._touch_run = self._touch_run + 1 if force > TOUCHDOWN_FORCE_N else 0
        if self._detected_s is None and self._touch_run >= TOUCHDOWN_SAMPLES:
            self._detected_s = t
        detected = self._detected_s is not None
        late = t >= st.t_touch_s + TOUCHDOWN_LATE_S
        if (detected and t >= st.t_touch_s) or late:
            self._t_touch = t
            self._next += 1
            self._touch_run = 0
            self.walk.touchdown_s.append(self._detected_s)
            self._detected_s = None
            if not detected:
                self.walk.by_clock += 1

    def _roles(self, telemetry: Telemetry | None, t: float) -> tuple[float, float]:
        """Touch-down, then the (left, right) load shares at plan time ``t``; the model's
        root moves to the landed foot once it carries more than half (module doc)."""
        self._touchdown(telemetry, t)
        shares = self._shares(t)
        if self._next > 0:
            landed = self.plan.steps[self._next - 1].swing
            if shares[landed] > 0.5:
                self.root = landed
        return shares

    def _torques(self, row: int, root: int, q_des: FloatArray, w_des: FloatArray,
                 wdot_des: FloatArray, q: FloatArray | None = None,
                 w: FloatArray | None = None, other_share: float | None = None,
                 feedback: bool = True) -> tuple[FloatArray, FloatArray, bool]:
        """Joint torques in unit order, the model-order reference acceleration and whether
        the chain is closed, for root ``root`` at plan row ``row``."""
        plan = self.plan
        mech = self.root_models[root]
        if q is None or w is None:
            q, w = q_des, w_des
        if other_share is None:
            share = plan.other_share[row] if plan.root[row] == root else \
                1.0 - plan.other_share[row]
        else:
            share = other_share
        closed = share > 0.0 or plan.phase[row] == PHASE_DOUBLE
        kp, kd = (self._kp_closed, self._kd_closed) if closed else (self._kp, self._kd)
        if feedback:
            ref = wdot_des - kd * (w - w_des) - kp * (q - q_des)
        else:
            ref = np.array(wdot_des, float)
        Q = self._ct[root].forces_for(q, w, ref)
        if share > 0.0:
            fx, fy, x_z = mech.ground_reaction_fast(q, w, ref)
            x_other = float(mech.joint_positions(q)[5, 0])
            e = x_z - share * x_other
            Q = Q - share * sole_generalized_force(mech, q, fx, fy, e)
        tau = mech.joint_torques(Q)
        return (tau if root == LEFT else tau[REVERSED]), ref, closed

    def control(self, telemetry: Telemetry | None, period: int) -> Sequence[JointSetpoint]:
        t0 = time.perf_counter_ns()
        plan = self.plan
        n = len(plan.t_s)
        row = min(period, n - 1)
        t = period * plan.period_s
        obs = self.observer
        fresh = np.zeros(6, np.bool_)
        if obs.initialised:  # periods the caller skipped (a real-time overrun): predicted
            for _ in range(period - self._period - 1):
                obs.update(obs.angle, fresh, self._accel)
        self._period = period
        if telemetry is not None:
            measured = counts_to_rad([j.angle_counts for j in telemetry.joints])
            if not obs.initialised:
                obs.reset(measured, self._B @ plan.w[row])
            else:
                fresh[:] = [not s for s in self._stale(telemetry)]
                obs.update(measured, fresh, self._accel)
        elif obs.initialised:
            obs.update(obs.angle, fresh, self._accel)
        shares = self._roles(telemetry, t)
        root = self.root
        other_share = shares[1 - root]
        q_des, w_des, wdot_des = plan.root_states(row, root)
        if obs.initialised:
            theta, rate = obs.angle, obs.rate
        else:
            theta, rate = self._theta_des[row], self._B @ plan.w[row]
        if root == LEFT:
            theta_m, rate_m = theta, rate
        else:
            theta_m, rate_m = theta[REVERSED], rate[REVERSED]
        q = self._B_inv @ theta_m
        w = self._B_inv @ rate_m
        tau, ref, closed = self._torques(row, root, q_des, w_des, wdot_des, q, w, other_share)
        acc = self._B @ ref
        self._accel = acc if root == LEFT else acc[REVERSED]
        if closed:
            self.walk.double_support_periods += 1
        # eq. 7 at the joint's angle inside its range (a joint pushed beyond it, in a
        # fall, has no torque functions there)
        out = self.delta_p.compute(np.clip(theta, self._theta_lo, self._theta_hi), tau)
        sat = self.stats.saturation_counts
        for i in np.flatnonzero(out.saturated).tolist():
            sat[i] += 1
        reset = self.reset_requested(telemetry)
        counts = self._counts[row].copy()
        if closed:  # the other leg's units hold where they are: the floor closes the chain
            other = [3, 4, 5] if root == LEFT else [2, 1, 0]
            counts[other] = rad_to_counts(theta[other])
        pm, flags = self._pm_mbar, self._flags
        dp = np.rint(out.dp_pa / regmap.PA_PER_MBAR).astype(np.int64).tolist()
        setpoints = [JointSetpoint(flags | (regmap.SPF_RESET_FAULTS if reset[i] else 0),
                                   c, pm[i], dp[i]) for i, c in enumerate(counts.tolist())]
        self.last = CycleStats(period, period * self.config.period_ns,
                               time.perf_counter_ns() - t0, tuple(out.saturated.tolist()),
                               tuple((~fresh).tolist()), 0, tuple(tau.tolist()),
                               tuple((theta - self._theta_des[row]).tolist()))
        return setpoints

    def _stale(self, telemetry: Telemetry) -> list[bool]:
        # Controller.step has already noted the ticks; a block is stale when its tick
        # equals the one before (kept here per joint).
        prev = getattr(self, "_prev_ticks", [None] * 6)
        out = [prev[i] == j.seq for i, j in enumerate(telemetry.joints)]
        self._prev_ticks = [j.seq for j in telemetry.joints]
        return out


def _foot_force_n(telemetry: Telemetry | None, foot: int) -> float | None:
    """The sensor unit's vertical ground force on ``foot`` (N), None without it."""
    if telemetry is None or telemetry.sensor is None:
        return None
    s = telemetry.sensor
    word = s.fy_left if foot == LEFT else s.fy_right
    return regmap.to_int16(word) * N_PER_LSB
