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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba as nb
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
from host_pc.computed_torque import ComputedTorque, Gains, _bracket, _model_terms
from host_pc.delta_p import DeltaPUnit, _eq7_kernel
from host_pc.gait import PM_SIMULATION_PA
from host_pc.startup import stand_setpoints
from host_pc.state import (
    DEFAULT_OBSERVER_BANDWIDTH_RAD_S,
    AlphaBetaObserver,
    _alpha_beta_kernel,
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
    #: The sensor unit's block (ground forces, body angle; the feet's forces since
    #: protocol 2.0), None when the source has none.
    sensor: messages.SensorTelemetry | None = None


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


# --- The compiled period ------------------------------------------------------------------
# Layout of the controller's integer state (HostController._state), one home for the
# kernel and its wrapper. Per-joint fields are six words from their offset.
_S_CYCLE = 0  # the next period's index
_S_INITIALISED = 1  # the observer has been started
_S_LINK_ERRORS = 2  # the link's error counter at the previous period
_S_START_ON_PLAN = 3  # HostConfig.start_on_trajectory
_S_LAST_SEQ = 8  # per joint: the tick word of its previous block, -1 before the first
_S_RUNNING = _S_LAST_SEQ + N_JOINT_UNITS  # per joint: seen without ST_RESET since start-up
_S_REHOMING = _S_RUNNING + N_JOINT_UNITS  # per joint: reset mid-run, encoder not re-homed
_S_REHOME_RAW = _S_REHOMING + N_JOINT_UNITS  # per joint: its raw angle word since the reset
_S_REHOME_DUE = _S_REHOME_RAW + N_JOINT_UNITS  # per joint: a CONFIG must re-home it
_S_STATUS_SEEN = _S_REHOME_DUE + N_JOINT_UNITS  # per joint: OR of its status words
_S_PM_MBAR = _S_STATUS_SEEN + N_JOINT_UNITS  # per joint: pm in gauge mbar
_S_FLAGS = _S_PM_MBAR + N_JOINT_UNITS  # SP_FLAGS of a period (SPF_ENABLE, SPF_PI_ENABLE)
_S_WIDTH = _S_FLAGS + 1

# Per-period integer outputs (HostController._out_i).
_O_FLAGS = 0  # per joint: SP_FLAGS sent
_O_DP_MBAR = _O_FLAGS + N_JOINT_UNITS  # per joint: dp, mbar
_O_STALE = _O_DP_MBAR + N_JOINT_UNITS  # bit mask of the joints with stale telemetry
_O_SATURATED = _O_STALE + 1  # bit mask of the joints whose dp was clamped
_O_STATUS_NEW = _O_SATURATED + 1  # bit mask of the joints whose status_seen grew
_O_LINK_NEW = _O_STATUS_NEW + 1  # new link errors
_O_FITS = _O_LINK_NEW + 1  # 1 when every setpoint word fits its register
_O_WIDTH = _O_FITS + 1
# Per-period float outputs (HostController._out_f): tau (eq. 3), N m; tracking error, rad.
_F_TAU = 0
_F_ERROR = N_JOINT_UNITS
_F_WIDTH = 2 * N_JOINT_UNITS

# The packed trajectory: per period q_des, w_des, w_dot_des and the desired joint angles.
_T_Q, _T_W, _T_WDOT, _T_THETA = range(4)
# Vectors of the model (HostController._vecs rows).
_V_OFFSET, _V_INERTIA, _V_KP, _V_KD, _V_PM, _V_DP_LO, _V_DP_HI = range(7)
# Scalars (HostController._scal).
_C_G, _C_T, _C_HALF_T2, _C_ALPHA, _C_BETA_OVER_T = range(5)

#: Telemetry words the cycle reads, per joint: (angle, status, tick) - their order
#: in a joint's row of the index table.
_TM_NAMES = ("TM_ANGLE", "TM_STATUS", "TM_TICK")
#: Setpoint words the cycle writes, per joint, in the order of its index table.
_SP_NAMES = ("SP_FLAGS", "SP_THETA_DES", "SP_PM_MBAR", "SP_DP_MBAR")


def _word_index(spec: messages.MessageSpec, names: Sequence[str]) -> NDArray[np.int64]:
    """Image index of each named register of every joint unit's block, (6, len(names))."""
    out = np.empty((N_JOINT_UNITS, len(names)), np.int64)
    for pos in range(N_JOINT_UNITS):
        _s, a, _b = spec.image_slices[pos]
        for j, name in enumerate(names):
            out[pos, j] = a + spec.names[pos].index(name)
    return out


_TM_SPEC = messages.SPECS[messages.MsgType.TELEMETRY]
_SP_SPEC = messages.SPECS[messages.MsgType.SETPOINTS]
_TM_INDEX = _word_index(_TM_SPEC, _TM_NAMES)
_TM_ANGLE_SIGNED = _TM_SPEC.signed[0][_TM_SPEC.names[0].index("TM_ANGLE")]
_SP_INDEX = _word_index(_SP_SPEC, _SP_NAMES)
#: Range of each setpoint word, (6, 4, 2): int16 for a signed register, else uint16.
_SP_RANGE = np.array([[(-0x8000, 0x7FFF) if _SP_SPEC.signed[pos][_SP_SPEC.names[pos].index(n)]
                       else (0, 0xFFFF) for n in _SP_NAMES] for pos in range(N_JOINT_UNITS)],
                     np.int64)
_SP_BLANK = np.array(_SP_SPEC.blank_image, np.uint16)
#: Telemetry handed to :meth:`HostController.step` as objects: three words per joint.
_COMPACT_INDEX = np.arange(3 * N_JOINT_UNITS, dtype=np.int64).reshape(N_JOINT_UNITS, 3)
_NO_WORDS = np.zeros(0, np.uint16)
#: Bit mask -> per-joint tuple of bools.
_MASK_BOOLS = tuple(tuple(bool(m >> i & 1) for i in range(N_JOINT_UNITS))
                    for m in range(1 << N_JOINT_UNITS))


@nb.njit(cache=True)
def _cycle_kernel(k: int, has_tm: bool, tm: np.ndarray, tm_index: np.ndarray,
                  angle_signed: bool, link_errors: int, traj: np.ndarray, counts: np.ndarray,
                  B: np.ndarray, B_inv: np.ndarray, B_inv_T: np.ndarray, vecs: np.ndarray,
                  scal: np.ndarray, M: np.ndarray, Kg: np.ndarray, table: np.ndarray,
                  angle: np.ndarray, rate: np.ndarray, accel: np.ndarray, state: np.ndarray,
                  sat_counts: np.ndarray, sp: np.ndarray, sp_index: np.ndarray,
                  sp_range: np.ndarray, out_i: np.ndarray, out_f: np.ndarray) -> None:
    """One host period (the module doc, steps 1-5), telemetry words in, setpoint words out.

    ``tm`` holds the telemetry words (``tm_index[i]``: where joint i's TM_ANGLE,
    TM_STATUS, TM_TICK are); ``angle``/``rate`` are the observer's estimate and
    ``accel`` the joint acceleration eq. 3 asked for, updated in place; ``state``
    the _S_* words; ``sp`` receives the setpoint words at ``sp_index``; ``out_i``
    and ``out_f`` the _O_* and _F_* outputs. Each equation is its module's kernel
    (:func:`host_pc.state._alpha_beta_kernel`, :func:`host_pc.computed_torque._bracket`
    and ``_model_terms``, :func:`host_pc.delta_p._eq7_kernel`); the 6x6 products are
    BLAS's, as numpy's ``@`` computes them.
    """
    n = N_JOINT_UNITS
    period_s = scal[_C_T]
    half_t2 = scal[_C_HALF_T2]
    alpha = scal[_C_ALPHA]
    beta_over_t = scal[_C_BETA_OVER_T]
    not_fresh = np.zeros(n, np.bool_)
    initialised = state[_S_INITIALISED] != 0
    # (1) skipped periods: prediction only
    if initialised:
        for _ in range(k - state[_S_CYCLE]):
            _alpha_beta_kernel(angle, rate, angle, not_fresh, accel, True, period_s, half_t2,
                               alpha, beta_over_t, angle, rate)
    row = min(k, traj.shape[0] - 1)  # past the end: the held final position
    q_des = traj[row, _T_Q]
    w_des = traj[row, _T_W]
    wdot_des = traj[row, _T_WDOT]
    theta_des = traj[row, _T_THETA]
    # freshness, resets and link errors from the telemetry words
    stale_mask = 0
    reset = np.zeros(n, np.bool_)
    status_new = 0
    link_new = 0
    measured = np.empty(n)
    if not has_tm:
        stale_mask = (1 << n) - 1
    else:
        for i in range(n):
            raw = np.int64(tm[tm_index[i, 0]])
            if angle_signed and raw >= 0x8000:
                raw -= 0x10000
            st = np.int64(tm[tm_index[i, 1]])
            seq = np.int64(tm[tm_index[i, 2]])
            last = state[_S_LAST_SEQ + i]
            is_stale = last >= 0 and seq == last
            state[_S_LAST_SEQ + i] = seq
            if st & ST_RESET:
                if state[_S_RUNNING + i]:
                    # A reset mid-run: the unit's encoder count restarted, so its angle
                    # means nothing until the host re-homes it; predict that joint.
                    state[_S_RUNNING + i] = 0
                    state[_S_REHOME_DUE + i] = 1
                    state[_S_REHOMING + i] = 1
                if state[_S_REHOMING + i]:
                    state[_S_REHOME_RAW + i] = raw
                    is_stale = True
                # A unit reset since the last request waits for SPF_RESET_FAULTS.
                reset[i] = True
            else:
                state[_S_RUNNING + i] = 1
                state[_S_REHOMING + i] = 0
                # So does one that went safe for stale setpoints (link loss, host misses)
                # once its telemetry flows again. A latched sensor/encoder fault is never
                # cleared here.
                reset[i] = (st & ST_SAFE) != 0 and (st & LATCHED_FAULTS) == 0
            if is_stale:
                stale_mask |= 1 << i
            seen = state[_S_STATUS_SEEN + i]
            if st | seen != seen:
                state[_S_STATUS_SEEN + i] = st | seen
                status_new |= 1 << i
            measured[i] = float(raw) * RAD_PER_COUNT
        link_new = link_errors - state[_S_LINK_ERRORS]
        if link_new < 0:  # the link's counter restarted
            link_new = link_errors
        state[_S_LINK_ERRORS] = link_errors
    # (1) the observer
    if has_tm:
        if not initialised:
            rate0 = np.dot(B, w_des) if state[_S_START_ON_PLAN] else np.zeros(n)
            for i in range(n):
                angle[i] = measured[i]
                rate[i] = rate0[i]
            initialised = True
            state[_S_INITIALISED] = 1
        else:
            fresh = np.empty(n, np.bool_)
            for i in range(n):
                fresh[i] = not (stale_mask >> i & 1)
            _alpha_beta_kernel(angle, rate, measured, fresh, accel, True, period_s, half_t2,
                               alpha, beta_over_t, angle, rate)
    elif initialised:
        _alpha_beta_kernel(angle, rate, angle, not_fresh, accel, True, period_s, half_t2,
                           alpha, beta_over_t, angle, rate)
    state[_S_CYCLE] = k + 1
    if initialised:
        rel = np.empty(n)
        for i in range(n):
            rel[i] = angle[i] - vecs[_V_OFFSET, i]
        q = np.dot(B_inv, rel)  # eq. 9 from the joint angles
        w = np.dot(B_inv, rate)
        theta = angle
    else:  # never heard from the robot: pure feed-forward on the plan
        q = q_des.copy()
        w = w_des.copy()
        theta = theta_des
    # (3) computed torque (eq. 3) -> joint torques tau = B^-T Q
    reference = np.empty(n)
    _bracket(q, w, q_des, w_des, wdot_des, vecs[_V_KD], vecs[_V_KP], reference)
    D = np.empty((n, n))
    bias = np.empty(n)
    grav = np.empty(n)
    _model_terms(M, vecs[_V_INERTIA], Kg, scal[_C_G], q, w, D, bias, grav)
    forces = np.dot(D, reference)
    for i in range(n):
        forces[i] = forces[i] + bias[i] + grav[i]
    tau = np.dot(B_inv_T, forces)
    # The observer's next prediction uses the acceleration eq. 3 asks for.
    acc_next = np.dot(B, reference)
    for i in range(n):
        accel[i] = acc_next[i]
    # (4) delta-p (eq. 7) at the estimated joint angles
    dp_out = np.empty((3, n))
    saturated = np.empty(n, np.bool_)
    _eq7_kernel(theta, tau, table, vecs[_V_PM], vecs[_V_DP_LO], vecs[_V_DP_HI], dp_out,
                saturated, sat_counts)
    # (5) setpoints
    sat_mask = 0
    fits = True
    for i in range(n):
        flags = state[_S_FLAGS] | (SPF_RESET_FAULTS if reset[i] else 0)
        dp = int(np.rint(dp_out[0, i] / PA_PER_MBAR))
        if math.isnan(dp_out[0, i]):
            fits = False
        out_i[_O_FLAGS + i] = flags
        out_i[_O_DP_MBAR + i] = dp
        words = (flags, counts[row, i], state[_S_PM_MBAR + i], dp)
        for j in range(4):
            v = words[j]
            if v < sp_range[i, j, 0] or v > sp_range[i, j, 1]:
                fits = False
            sp[sp_index[i, j]] = v & 0xFFFF
        if saturated[i]:
            sat_mask |= 1 << i
        out_f[_F_TAU + i] = tau[i]
        out_f[_F_ERROR + i] = theta[i] - theta_des[i]
    out_i[_O_STALE] = stale_mask
    out_i[_O_SATURATED] = sat_mask
    out_i[_O_STATUS_NEW] = status_new
    out_i[_O_LINK_NEW] = link_new
    out_i[_O_FITS] = 1 if fits else 0


class HostController:
    """Trajectory -> computed torque (eq. 3) -> delta-p (eq. 7) -> setpoints, per period.

    ``estimated`` is the host's model of the robot (the scenario's errors
    applied, :meth:`PlantParams.with_errors`); the trajectory's configuration
    (single support or suspended) selects the mechanics.

    A period is one compiled call (:func:`_cycle_kernel`): :meth:`step_image`
    takes the TELEMETRY reply's word image and returns the SETPOINTS request's,
    as a link carries them (:meth:`bus.link.Link.recv_latest_image`,
    :meth:`bus.link.Link.send_image`); :meth:`step` is the same period on
    :class:`Telemetry` and :class:`JointSetpoint` objects.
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
        self.cycle = 0
        self.stats = HostStats()
        #: The configuration blocks in force (set by the start-up code); a unit that
        #: reset mid-run gets its block again with a new encoder offset (re-homing).
        self.unit_configs: list[messages.JointConfig] | None = None
        self._state = np.zeros(_S_WIDTH, np.int64)
        st = self._state
        st[_S_LAST_SEQ:_S_LAST_SEQ + N_JOINT_UNITS] = -1
        st[_S_START_ON_PLAN] = cfg.start_on_trajectory
        st[_S_FLAGS] = SPF_ENABLE | (SPF_PI_ENABLE if cfg.pi_enable else 0)
        self._accel_joint = np.zeros(N_JOINT_UNITS)
        self._out_i = np.zeros(_O_WIDTH, np.int64)
        self._out_f = np.zeros(_F_WIDTH)
        self._words = np.zeros(3 * N_JOINT_UNITS, np.uint16)
        self._theta_row = 0  # the trajectory row of the newest period
        self._packed_from: tuple[object, ...] = ()
        self._pack()

    def _pack(self) -> None:
        """The kernel's tables from the controller's parts (again when one is replaced)."""
        mech, ct, dpu, traj = self.mechanics, self.computed_torque, self.delta_p, self.trajectory
        if dpu._table is None or dpu.joints is not dpu._table_joints:
            raise ParameterError("the host cycle needs antagonistic joints "
                                 "(plant.joints.AntagonisticJoint) in its delta-p unit")
        B = mech.rel_matrix
        self._B = np.ascontiguousarray(B)
        self._B_inv = np.linalg.inv(B)
        self._B_inv_T = mech._B_inv_T  # as the mechanics holds it (its layout: its BLAS call)
        offset = mech.rel_offset
        n = len(traj)
        # Desired joint angles of every period, once (joint = B q + offset).
        theta_des = traj.q @ B.T + offset
        q_hold, w_hold, wdot_hold = traj.sample(n)
        packed = np.empty((n + 1, 4, N_JOINT_UNITS))
        packed[:n, _T_Q], packed[:n, _T_W], packed[:n, _T_WDOT] = traj.q, traj.w, traj.wdot
        packed[:n, _T_THETA] = theta_des
        packed[n] = (q_hold, w_hold, wdot_hold, q_hold @ B.T + offset)
        self._traj = packed
        counts = rad_to_counts(theta_des)
        self._counts = np.concatenate([counts, counts[-1:]])
        self._vecs = np.array([offset, mech.inertias_kgm2, ct._kp, ct._kd, dpu.pm_pa,
                               dpu._dp_lo, dpu._dp_hi], float)
        obs = self.observer
        T = obs.period_s
        self._scal = np.array([float(mech.gravity_mps2), T, 0.5 * T * T, obs.alpha,
                               obs.beta / T])
        self._M = np.ascontiguousarray(mech.M, np.complex128)
        self._Kg = np.ascontiguousarray(mech.Kg, np.complex128)
        self._state[_S_PM_MBAR:_S_PM_MBAR + N_JOINT_UNITS] = [
            int(round(p / PA_PER_MBAR)) for p in dpu.pm_pa]
        self._packed_from = (mech, ct, dpu, traj, obs)

    def _run(self, has_tm: bool, tm: NDArray[np.uint16], tm_index: NDArray[np.int64],
             angle_signed: bool, link_errors: int, cycle: int | None, t_start: int,
             sp: NDArray[np.uint16]) -> CycleStats:
        """One period through the kernel, then the statistics; returns the period's."""
        k = self.cycle if cycle is None else cycle
        if k < self.cycle:
            raise ParameterError(f"period {k} is before the next one, {self.cycle}")
        pf = self._packed_from
        if (self.mechanics is not pf[0] or self.computed_torque is not pf[1]
                or self.delta_p is not pf[2] or self.trajectory is not pf[3]
                or self.observer is not pf[4]):
            self._pack()
        obs = self.observer
        st = self._state
        table = self.delta_p._table
        assert table is not None  # packed with the model (_pack)
        st[_S_CYCLE] = self.cycle
        st[_S_INITIALISED] = obs.initialised
        out_i, out_f = self._out_i, self._out_f
        _cycle_kernel(k, has_tm, tm, tm_index, angle_signed, link_errors, self._traj,
                      self._counts, self._B, self._B_inv, self._B_inv_T, self._vecs,
                      self._scal, self._M, self._Kg, table, obs.angle, obs.rate,
                      self._accel_joint, st, self.delta_p.saturation_counts, sp, _SP_INDEX,
                      _SP_RANGE, out_i, out_f)
        obs.initialised = bool(st[_S_INITIALISED])
        self.cycle = k + 1
        self._theta_row = min(k, len(self._traj) - 1)
        compute_ns = self._clock_ns() - t_start
        s = self.stats
        s.cycles += 1
        s.compute_ns_total += compute_ns
        if compute_ns > s.compute_ns_max:
            s.compute_ns_max = compute_ns
        stale_mask, sat_mask, status_new, link_new = out_i[_O_STALE:_O_LINK_NEW + 1].tolist()
        if not has_tm:
            s.periods_without_telemetry += 1
        s.link_errors += link_new
        if stale_mask:
            for i in range(N_JOINT_UNITS):
                s.stale_counts[i] += stale_mask >> i & 1
        if sat_mask:
            for i in range(N_JOINT_UNITS):
                s.saturation_counts[i] += sat_mask >> i & 1
        if status_new:
            seen = st[_S_STATUS_SEEN:_S_STATUS_SEEN + N_JOINT_UNITS].tolist()
            for i in range(N_JOINT_UNITS):
                s.status_seen[i] |= seen[i]
        f = out_f.tolist()
        return CycleStats(
            cycle=k, t_ns=k * self.config.period_ns, compute_ns=compute_ns,
            saturated=_MASK_BOOLS[sat_mask], stale=_MASK_BOOLS[stale_mask],
            link_errors_new=link_new, tau_nm=tuple(f[_F_TAU:_F_TAU + N_JOINT_UNITS]),
            tracking_error_rad=tuple(f[_F_ERROR:_F_ERROR + N_JOINT_UNITS]))

    def step(self, telemetry: Telemetry | None, cycle: int | None = None,
             ) -> tuple[list[JointSetpoint], CycleStats]:
        """Run one period on the newest telemetry (``None``: nothing arrived).

        ``cycle`` is the period index when the caller keeps wall time (a
        real-time loop that skipped periods after an overrun): the trajectory
        is sampled there and the observer predicts across the skipped periods.
        By default the period after the previous one. The telemetry's values are
        taken as the 16-bit words they travel as.
        """
        t_start = self._clock_ns()
        words = self._words
        if telemetry is None:
            link_errors = 0
        else:
            if len(telemetry.joints) != N_JOINT_UNITS:
                raise ParameterError(
                    f"telemetry has {len(telemetry.joints)} joints, expected {N_JOINT_UNITS}")
            words[:] = [v & 0xFFFF for j in telemetry.joints
                        for v in (j.angle_counts, j.status, j.seq)]
            link_errors = telemetry.link_errors
        sp = _SP_BLANK.copy()
        stats = self._run(telemetry is not None, words, _COMPACT_INDEX, True, link_errors,
                          cycle, t_start, sp)
        out = self._out_i
        flags = out[_O_FLAGS:_O_FLAGS + N_JOINT_UNITS].tolist()
        dp = out[_O_DP_MBAR:_O_DP_MBAR + N_JOINT_UNITS].tolist()
        counts = self._counts[self._theta_row].tolist()
        pm = self._state[_S_PM_MBAR:_S_PM_MBAR + N_JOINT_UNITS].tolist()
        return [JointSetpoint(flags[i], counts[i], pm[i], dp[i])
                for i in range(N_JOINT_UNITS)], stats

    def step_image(self, telemetry: NDArray[np.uint16] | None, cycle: int | None = None,
                   link_errors: int = 0) -> tuple[NDArray[np.uint16], CycleStats]:
        """:meth:`step` on word images: the TELEMETRY reply's (``None``: nothing
        arrived) in, the SETPOINTS request's out (a new uint16 array; the sensor
        unit's flags 0), for :meth:`bus.link.Link.send_image`. ``link_errors``:
        the link's running error count. Raises ``ValueError`` when a setpoint does
        not fit its register (as encoding the message would)."""
        t_start = self._clock_ns()
        if telemetry is None:
            tm, has_tm = _NO_WORDS, False
        else:
            if (not isinstance(telemetry, np.ndarray) or telemetry.dtype != np.uint16
                    or telemetry.shape != (_TM_SPEC.image_len,)):
                raise ParameterError(f"a TELEMETRY image is {_TM_SPEC.image_len} uint16 words")
            tm, has_tm = telemetry, True
        sp = _SP_BLANK.copy()
        stats = self._run(has_tm, tm, _TM_INDEX, _TM_ANGLE_SIGNED, link_errors, cycle, t_start,
                          sp)
        if not self._out_i[_O_FITS]:
            raise ValueError("SETPOINTS: a value does not fit its field")
        return sp, stats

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
        st = self._state
        due = st[_S_REHOME_DUE:_S_REHOME_DUE + N_JOINT_UNITS]
        if not due.any() or self.unit_configs is None:
            return None
        theta_now = self._traj[self._theta_row, _T_THETA]
        for i in np.flatnonzero(due).tolist():
            if not st[_S_REHOMING + i]:
                continue
            raw = int(st[_S_REHOME_RAW + i])
            offset = raw - int(round(float(theta_now[i]) / RAD_PER_COUNT))
            # the offset register restarts at 0 (its reset value, bus.regmap)
            self.unit_configs[i] = self.unit_configs[i]._replace(enc_offset=offset)
        due[:] = 0
        return messages.Config(tuple(self.unit_configs))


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
