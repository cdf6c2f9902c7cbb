"""The host cycle: telemetry in -> setpoints out, once per 500 us period (Fig. 5).

:class:`HostController` is one explicit box with one input and one output
per period, so that any link (the emulation, serial, CAN) or the testbench
can drive it:

* input :class:`Telemetry`: per joint unit the encoder angle (counts), both
  gauge pressures (mbar), the status bits and the telemetry block's
  sequence word (``bus.regmap`` TM_*), plus the link's running count of
  errors it has seen (CRC, framing, timeouts); ``None`` when nothing arrived;
* output: six :class:`JointSetpoint` (SP_* registers: flags, theta_des in
  counts, pm and dp in gauge mbar) and the period's :class:`CycleStats`.

One period: (1) counts -> joint angles, alpha-beta observer for the rates
(:mod:`host_pc.state`), predicting with the acceleration eq. 3 asked for in
the previous period, absolute angles q = B^-1 joint (eq. 9); (2) the
trajectory sample of this period; (3) computed torque (eq. 3) -> joint
torques; (4) delta-p (eq. 7) at the measured joint angles with per-joint
pm; (5) setpoints. Time is the period index: period k samples the
trajectory at ``k * period_ns``. The compute time is measured with an
injectable clock (``time.perf_counter_ns`` by default), so a virtual-time
run can pass a deterministic one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from bus import messages
from bus.regmap import (
    N_JOINT_UNITS,
    PA_PER_MBAR,
    RAD_PER_COUNT,
    SPF_ENABLE,
    SPF_PI_ENABLE,
    SPF_RESET_FAULTS,
    ST_CONFIG_BAD,
    ST_ENCODER_FAULT,
    ST_RESET,
    ST_SAFE,
    ST_SENSOR_FAULT_1,
    ST_SENSOR_FAULT_2,
)
from host_pc.computed_torque import ComputedTorque, Gains
from host_pc.delta_p import DeltaPUnit
from host_pc.gait import PM_SIMULATION_PA
from host_pc.startup import stand_setpoints
from host_pc.state import (
    DEFAULT_OBSERVER_BANDWIDTH_RAD_S,
    AlphaBetaObserver,
    counts_to_rad,
    rad_to_counts,
)
from host_pc.trajectory import TabulatedTrajectory, Trajectory
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.mechanics import Mechanics
from plant.params import PlantParams

if TYPE_CHECKING:
    from host_pc.port import HostContext

FloatArray = NDArray[np.float64]

#: Faults the host never clears by itself: they need a person (or a scenario) to.
LATCHED_FAULTS = ST_SENSOR_FAULT_1 | ST_SENSOR_FAULT_2 | ST_ENCODER_FAULT | ST_CONFIG_BAD


@dataclass(frozen=True)
class JointTelemetry:
    """One joint unit's telemetry block (bus.regmap TM_*), as integers."""

    angle_counts: int
    p1_mbar: int = 0
    p2_mbar: int = 0
    status: int = 0
    seq: int = 0


@dataclass(frozen=True)
class Telemetry:
    """The newest telemetry of the six joint units, in unit order."""

    joints: tuple[JointTelemetry, ...]
    #: Running count of errors the link has seen (CRC, framing, lost frames).
    link_errors: int = 0


@dataclass(frozen=True)
class JointSetpoint:
    """One joint unit's setpoint block (bus.regmap SP_*)."""

    flags: int
    theta_des_counts: int
    pm_mbar: int
    dp_mbar: int


@dataclass(frozen=True)
class CycleStats:
    """What happened in one period."""

    cycle: int
    t_ns: int
    compute_ns: int
    saturated: tuple[bool, ...]
    stale: tuple[bool, ...]
    link_errors_new: int
    #: Joint torques asked of the delta-p unit (eq. 3), N m.
    tau_nm: tuple[float, ...]
    #: Estimated minus desired joint angle, rad.
    tracking_error_rad: tuple[float, ...]


@dataclass
class HostStats:
    """Running totals over all periods so far."""

    cycles: int = 0
    saturation_counts: list[int] = field(default_factory=lambda: [0] * N_JOINT_UNITS)
    stale_counts: list[int] = field(default_factory=lambda: [0] * N_JOINT_UNITS)
    periods_without_telemetry: int = 0
    link_errors: int = 0
    compute_ns_total: int = 0
    compute_ns_max: int = 0
    #: OR of every status word seen, per joint (faults show up here).
    status_seen: list[int] = field(default_factory=lambda: [0] * N_JOINT_UNITS)


@dataclass(frozen=True)
class HostConfig:
    """The host cycle's settings (a scenario overrides them)."""

    period_ns: int = 500_000
    #: Mean pressure pm per joint (eqs. 5-6), Pa gauge: one value or six.
    pm_pa: float | tuple[float, ...] = PM_SIMULATION_PA
    gains: Gains = field(default_factory=Gains)
    observer_bandwidth_rad_s: float = DEFAULT_OBSERVER_BANDWIDTH_RAD_S
    #: Ask the units to add their local PI correction (eq. 8).
    pi_enable: bool = True
    #: The robot starts on the trajectory: the observer starts at its rates.
    start_on_trajectory: bool = True

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ParameterError(f"HostConfig.period_ns must be > 0, got {self.period_ns}")
        pm = np.atleast_1d(np.asarray(self.pm_pa, float))
        if pm.shape not in ((1,), (N_JOINT_UNITS,)):
            raise ParameterError(
                f"HostConfig.pm_pa takes one value or {N_JOINT_UNITS}, got {self.pm_pa!r}")


class HostController:
    """Trajectory -> computed torque (eq. 3) -> delta-p (eq. 7) -> setpoints, per period.

    ``estimated`` is the host's model of the robot (the scenario's errors
    applied, :meth:`PlantParams.with_errors`); the trajectory's configuration
    (single support or suspended) selects the mechanics.
    """

    def __init__(self, trajectory: Trajectory | TabulatedTrajectory, estimated: PlantParams,
                 config: HostConfig | None = None,
                 clock_ns: Callable[[], int] = time.perf_counter_ns) -> None:
        self.config = config or HostConfig()
        cfg = self.config
        if isinstance(trajectory, TabulatedTrajectory):
            if trajectory.period_ns != cfg.period_ns:
                raise ParameterError(
                    f"trajectory tabulated every {trajectory.period_ns} ns, "
                    f"host period is {cfg.period_ns} ns")
            self.trajectory = trajectory
        else:
            self.trajectory = TabulatedTrajectory(trajectory, cfg.period_ns)
        self.mechanics = Mechanics(estimated, self.trajectory.configuration)  # type: ignore[arg-type]
        self.computed_torque = ComputedTorque(self.mechanics, cfg.gains)
        self.delta_p = DeltaPUnit(lucy_joints(estimated), cfg.pm_pa, estimated.muscle.max_gauge_pa)
        self.observer = AlphaBetaObserver(N_JOINT_UNITS, cfg.period_ns * 1e-9,
                                          cfg.observer_bandwidth_rad_s)
        self._clock_ns = clock_ns
        self._flags = SPF_ENABLE | (SPF_PI_ENABLE if cfg.pi_enable else 0)
        self._pm_mbar = tuple(int(round(p / PA_PER_MBAR)) for p in self.delta_p.pm_pa)
        self._B = self.mechanics.rel_matrix
        self._B_inv = np.linalg.inv(self._B)
        self._offset = self.mechanics.rel_offset
        # Desired joint angles of every period, once (joint = B q + offset).
        self._theta_des = self.trajectory.q @ self._B.T + self._offset
        self._theta_des_counts = rad_to_counts(self._theta_des).tolist()
        self._theta_hold = self.trajectory.sample(len(self.trajectory))[0] @ self._B.T \
            + self._offset
        self.cycle = 0
        self.stats = HostStats()
        self._last_seq: list[int | None] = [None] * N_JOINT_UNITS
        #: The configuration blocks in force (set by the start-up code); a unit that
        #: reset mid-run gets its block again with a new encoder offset (re-homing).
        self.unit_configs: list[messages.JointConfig] | None = None
        self._rehoming: dict[int, int] = {}  # unit -> raw telemetry angle at its reset
        self._rehome_due: set[int] = set()
        self._running = [False] * N_JOINT_UNITS  # seen without ST_RESET since start-up
        self._theta_now = np.zeros(N_JOINT_UNITS)
        self._last_link_errors = 0
        self._accel_joint = np.zeros(N_JOINT_UNITS)

    def step(self, telemetry: Telemetry | None, cycle: int | None = None,
             ) -> tuple[list[JointSetpoint], CycleStats]:
        """Run one period on the newest telemetry (``None``: nothing arrived).

        ``cycle`` is the period index when the caller keeps wall time (a
        real-time loop that skipped periods after an overrun): the trajectory
        is sampled there and the observer predicts across the skipped periods.
        By default the period after the previous one.
        """
        t_start = self._clock_ns()
        k = self.cycle if cycle is None else cycle
        if k < self.cycle:
            raise ParameterError(f"period {k} is before the next one, {self.cycle}")
        if self.observer.initialised:
            for _ in range(k - self.cycle):  # skipped periods: prediction only
                self.observer.update(self.observer.angle, np.zeros(N_JOINT_UNITS, bool),
                                     self._accel_joint)
        q_des, w_des, wdot_des = self.trajectory.sample(k)
        stale, link_new, reset_req = self._read(telemetry)

        if telemetry is not None:
            measured = counts_to_rad([j.angle_counts for j in telemetry.joints])
            if not self.observer.initialised:
                rate0 = self._B @ w_des if self.config.start_on_trajectory else None
                self.observer.reset(measured, rate0)
            else:
                self.observer.update(measured, ~np.asarray(stale), self._accel_joint)
        elif self.observer.initialised:
            self.observer.update(self.observer.angle, np.zeros(N_JOINT_UNITS, bool),
                                 self._accel_joint)
        if k < len(self._theta_des):
            theta_des, theta_counts = self._theta_des[k], self._theta_des_counts[k]
        else:
            theta_des = self._theta_hold
            theta_counts = self._theta_des_counts[-1]
        self._theta_now = theta_des
        if self.observer.initialised:
            angle, rate = self.observer.angle, self.observer.rate
            q = self._B_inv @ (angle - self._offset)  # eq. 9 from the joint angles
            w = self._B_inv @ rate
        else:  # never heard from the robot: pure feed-forward on the plan
            q, w = q_des, w_des
            angle = theta_des

        ct = self.computed_torque
        reference = ct.reference_acceleration(q, w, q_des, w_des, wdot_des)
        tau = self.mechanics.joint_torques(ct.forces_for(q, w, reference))
        # The observer's next prediction uses the acceleration eq. 3 asks for.
        self._accel_joint = self._B @ reference
        out = self.delta_p.compute(angle, tau)
        dp_mbar = np.rint(out.dp_pa / PA_PER_MBAR).astype(int).tolist()
        flags = self._flags
        setpoints = [JointSetpoint(flags | SPF_RESET_FAULTS if reset else flags, counts, pm, dp)
                     for reset, counts, pm, dp in zip(reset_req, theta_counts, self._pm_mbar,
                                                      dp_mbar, strict=True)]

        compute_ns = self._clock_ns() - t_start
        s = self.stats
        s.cycles += 1
        s.compute_ns_total += compute_ns
        if compute_ns > s.compute_ns_max:
            s.compute_ns_max = compute_ns
        saturated = tuple(out.saturated.tolist())  # Python bools
        for i in range(N_JOINT_UNITS):
            if saturated[i]:
                s.saturation_counts[i] += 1
            if stale[i]:
                s.stale_counts[i] += 1
        stats = CycleStats(
            cycle=k, t_ns=k * self.config.period_ns, compute_ns=compute_ns,
            saturated=saturated, stale=tuple(stale),
            link_errors_new=link_new, tau_nm=tuple(tau.tolist()),
            tracking_error_rad=tuple((angle - theta_des).tolist()))
        self.cycle = k + 1
        return setpoints, stats

    @classmethod
    def from_context(cls, context: HostContext) -> HostController:
        """The controller factory of the host port (:data:`host_pc.port.DEFAULT_CONTROLLER`)."""
        return cls(context.trajectory, context.estimated, context.config)

    def configure(self, config: messages.Config) -> None:
        """The CONFIG the start-up sent: kept for re-homing a unit that resets."""
        self.unit_configs = list(config.units)

    def hold_setpoints(self) -> messages.Setpoints:
        """The start-up's setpoints (:func:`host_pc.startup.stand_setpoints`)."""
        return stand_setpoints(self.trajectory, self.mechanics, self.delta_p)

    def measured_angles_rad(self) -> FloatArray | None:
        """The observer's joint angles (None before the host heard the robot)."""
        return self.observer.angle if self.observer.initialised else None

    def pending_config(self) -> messages.Config | None:
        """A configuration message to send before this period's setpoints, or None.

        After a unit reports ST_RESET mid-run its encoder count restarted from
        zero; the host re-homes it on the joint's desired angle (the joint tracks
        it within its tracking error) by sending the block again with a new
        encoder offset. Needs :attr:`unit_configs` (set at start-up).
        """
        if not self._rehome_due or self.unit_configs is None:
            return None
        for i in sorted(self._rehome_due):
            raw = self._rehoming.get(i)
            if raw is None:
                continue
            offset = raw - int(round(float(self._theta_now[i]) / RAD_PER_COUNT))
            # the offset register restarts at 0 (its reset value, bus.regmap)
            self.unit_configs[i] = self.unit_configs[i]._replace(enc_offset=offset)
        self._rehome_due.clear()
        return messages.Config(tuple(self.unit_configs))

    def _read(self, telemetry: Telemetry | None) -> tuple[list[bool], int, list[bool]]:
        """Stale flags, new link errors and reset requests from the telemetry's words."""
        s = self.stats
        if telemetry is None:
            s.periods_without_telemetry += 1
            return [True] * N_JOINT_UNITS, 0, [False] * N_JOINT_UNITS
        if len(telemetry.joints) != N_JOINT_UNITS:
            raise ParameterError(
                f"telemetry has {len(telemetry.joints)} joints, expected {N_JOINT_UNITS}")
        stale = []
        reset = []
        last_seq = self._last_seq
        running = self._running
        rehoming = self._rehoming
        status_seen = s.status_seen
        for i, joint in enumerate(telemetry.joints):
            seq = joint.seq
            st = joint.status
            last = last_seq[i]
            is_stale = last is not None and seq == last
            last_seq[i] = seq
            if st & ST_RESET:
                if running[i]:
                    # A reset mid-run: the unit's encoder count restarted, so its angle
                    # means nothing until the host re-homes it; predict that joint.
                    running[i] = False
                    self._rehome_due.add(i)
                    rehoming[i] = joint.angle_counts
                if i in rehoming:
                    rehoming[i] = joint.angle_counts
                    is_stale = True
                # A unit reset since the last request waits for SPF_RESET_FAULTS.
                reset.append(True)
            else:
                running[i] = True
                if rehoming:
                    rehoming.pop(i, None)
                # So does one that went safe for stale setpoints (link loss, host misses)
                # once its telemetry flows again. A latched sensor/encoder fault is never
                # cleared here.
                reset.append(bool(st & ST_SAFE) and not st & LATCHED_FAULTS)
            stale.append(is_stale)
            status_seen[i] |= st
        new = telemetry.link_errors - self._last_link_errors
        if new < 0:  # the link's counter restarted
            new = telemetry.link_errors
        self._last_link_errors = telemetry.link_errors
        s.link_errors += new
        return stale, new, reset


def telemetry_from_angles(angle_rad: Sequence[float] | FloatArray, seq: int,
                          p1_mbar: Sequence[int] | None = None,
                          p2_mbar: Sequence[int] | None = None,
                          link_errors: int = 0) -> Telemetry:
    """A :class:`Telemetry` with the given joint angles quantised to encoder counts.

    For tests, benches and loopback sources that stand in for the robot.
    """
    counts = rad_to_counts(np.asarray(angle_rad, float))
    p1 = p1_mbar if p1_mbar is not None else [0] * N_JOINT_UNITS
    p2 = p2_mbar if p2_mbar is not None else [0] * N_JOINT_UNITS
    return Telemetry(tuple(JointTelemetry(int(counts[i]), int(p1[i]), int(p2[i]), 0, seq)
                           for i in range(N_JOINT_UNITS)), link_errors)
