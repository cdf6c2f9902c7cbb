"""LucyPlant: the hybrid pneumatic-mechanical model on the virtual clock (paper §4).

The plant holds the 12 mechanical and 24 pneumatic states (plus the supply /
exhaust mass integrals, in total and per muscle, see :mod:`plant.integrator`),
the 72 valves with their command delay line, and the supply pressure. It
advances in integer nanoseconds: :meth:`LucyPlant.advance_to` integrates with
RK4 on the 50 us grid and ends a step early exactly at every instant where a valve's
delayed command takes effect or the supply changes; at an instant inside a step its
state is the step's continuous extension (order 3), the step itself taken whole, so
looking at the plant (a unit's ISR, a probe) changes none of its steps
(:func:`plant.inputs.advance`).

Valve commands use each joint unit's 12-bit port: bits 0-1 the inlets of
muscle 1, bits 2-5 its outlets, bits 6-7 and 8-11 the same for muscle 2
(the wiring of bus/regmap.py; a test checks the two agree).
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.inputs import (
    CK_DELAY_NS,
    CK_NEXT_DUE_NS,
    CK_STEP_NS,
    CK_STEPS,
    CK_SUPPLY_N,
    CK_T_NS,
    CK_WIDTH,
    FK_ATM_PA,
    FK_SUPPLY_GAUGE_PA,
    FK_WIDTH,
    J_CLOSED,
    J_COMMANDED,
    J_OPEN,
    J_PORT,
    J_SWITCHES,
    J_WIDTH,
    KIND_LUCY,
    NOTHING_DUE_NS,
    PORT_MASK,
    QUEUE_CAPACITY,
    QUIET_DONE,
    QUIET_DUE,
    RK4_OF_KIND,
    advance,
    advance_quiet,
    apply_due,
    apply_port,
    command,
)
from plant.integrator import (
    IN_N_IN,
    IN_N_OUT,
    IN_STEP,
    IN_SUPPLY,
    INPUTS_SIZE,
    IX_DRAWN,
    IX_EXHAUST,
    IX_EXHAUSTED,
    IX_M,
    IX_P,
    IX_Q,
    IX_SUPPLY,
    IX_W,
    N_MUSCLES,
    PK_FLAGS,
    PK_TAU,
    STATE_SIZE,
    evaluate,
    evaluate_into,
    pack_model,
)
from plant.joints import GEOMETRY_WIDTH, AntagonisticJoint, geometry_row
from plant.mechanics import Configuration, Mechanics, ground_reaction_kernel
from plant.muscle import muscle_vector, volume_m3
from plant.params import PlantParams
from plant.pneumatics import pneumatic_vector


@dataclass(frozen=True)
class PlantOutputs:
    """What the sensors and a test bench read at one instant (SI units)."""

    t_ns: int
    joint_angles_rad: NDArray[np.float64]
    joint_rates_rad_s: NDArray[np.float64]
    gauge_pressures_pa: NDArray[np.float64]  # 12, muscle 2k+i
    joint_torques_nm: NDArray[np.float64]
    ground_force_n: tuple[float, float]  # (Fx, Fy) on the stance foot
    cop_x_m: float  # centre of pressure = ZMP on flat ground (nan when suspended)
    body_angle_rad: float  # absolute upper-body angle (theta_3)
    air_drawn_kg: float


#: The float constants of the ground reaction and the body angle
#: (:meth:`LucyPlant.ground_arrays`): the suspended body angle, then
#: :func:`plant.mechanics.ground_reaction_kernel`'s gravity, ground height, foot mass
#: and foot x (rad, m/s^2, m, kg, m).
GK_BODY, GK_G, GK_Y0, GK_M_FOOT, GK_X_FOOT = range(5)
_Q0, _Q1, _W0, _W1, _P0 = IX_Q.start, IX_Q.stop, IX_W.start, IX_W.stop, IX_P.start
_D0 = IX_DRAWN.start


@nb.njit(cache=True)
def stance_reaction(x: NDArray[np.float64], dx: NDArray[np.float64],
                    com_map: NDArray[np.float64], masses_inertias: NDArray[np.float64],
                    k: NDArray[np.float64], stance: bool) -> tuple[float, float, float, float]:
    """``(fx, fy, cop_x, body angle)`` of state ``x`` with derivatives ``dx``: the stance
    foot's ground reaction (N, N, m; :func:`plant.mechanics.ground_reaction_kernel`) and
    the upper body's absolute angle (rad) in single support (``stance``), else no force,
    no centre of pressure and the suspended body angle. The arrays are
    :meth:`LucyPlant.ground_arrays`'. The sensor unit's pins (LucyPlant.sensor_values,
    the robot core's span) and the recorded ZMP (:func:`signals_kernel`)."""
    if stance:
        fx, fy, cop = ground_reaction_kernel(
            com_map, masses_inertias[0], masses_inertias[1], x[_Q0:_Q1], x[_W0:_W1],
            dx[_W0:_W1], k[GK_G], k[GK_Y0], k[GK_M_FOOT], k[GK_X_FOOT])
        return fx, fy, cop, x[2]
    return 0.0, 0.0, np.nan, k[GK_BODY]


@nb.njit(cache=True)
def signals_kernel(x: NDArray[np.float64], packed: NDArray[np.float64],
                   packed_c: NDArray[np.complex128], dx: NDArray[np.float64],
                   rel: NDArray[np.float64], rel_off: NDArray[np.float64],
                   com_map: NDArray[np.float64], masses_inertias: NDArray[np.float64],
                   k: NDArray[np.float64], stance: bool, row: NDArray[np.float64],
                   cols: NDArray[np.int64]) -> None:
    """:meth:`LucyPlant.signals` into ``row``: signal ``i`` of
    :data:`plant.port.PLANT_SIGNALS` from column ``cols[i]`` on, its values side by side.
    The same arithmetic, so the same bits: the right-hand side (:func:`evaluate_into`,
    ``dx`` scratch), the relative angles and rates ``rel @ q + rel_off`` and ``rel @ w``
    (every ``rel`` entry -1, 0 or 1, at most two not 0 in a row: any order of the sum
    rounds once), the ZMP and body angle of :func:`stance_reaction`."""
    dx[:] = 0.0
    evaluate_into(x, packed, packed_c, dx)
    c_q, c_qd, c_tau, c_p, c_v, c_zmp, c_body, c_air, c_air_j = (
        cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6], cols[7], cols[8])
    for i in range(rel.shape[0]):
        a = 0.0
        b = 0.0
        for j in range(rel.shape[1]):
            a += rel[i, j] * x[_Q0 + j]
            b += rel[i, j] * x[_W0 + j]
        row[c_q + i] = a + rel_off[i]
        row[c_qd + i] = b
        row[c_tau + i] = packed[PK_TAU + i]
        row[c_air_j + i] = x[_D0 + 2 * i] + x[_D0 + 2 * i + 1]
    for i in range(N_MUSCLES):
        row[c_p + i] = x[_P0 + i]
        row[c_v + i] = packed[IN_N_IN + i] - packed[IN_N_OUT + i]
    _fx, _fy, cop, body = stance_reaction(x, dx, com_map, masses_inertias, k, stance)
    row[c_zmp] = cop
    row[c_body] = body
    row[c_air] = x[IX_SUPPLY]


class LucyPlant:
    """Lucy's hybrid model: mechanics (eq. 11) + 12 muscle chambers (eqs. 12-16)."""

    #: Which compiled RK4 :meth:`advance_to` runs (:data:`plant.inputs.RK4_OF_KIND`); a
    #: plant built on the same valves and chambers with another mechanism
    #: (:mod:`plant.walking`) names its own.
    _rk4_kind = KIND_LUCY

    @property
    def _rk4(self) -> Any:
        """The compiled RK4 of this plant (``x, t_ns, t_end_ns, packed, packed_c``)."""
        return RK4_OF_KIND[self._rk4_kind]

    def __init__(self, params: PlantParams | None = None,
                 configuration: Configuration = "single_support",
                 joint_angles_rad: NDArray[np.float64] | None = None,
                 gauge_pressures_pa: NDArray[np.float64] | float = 2.0e5,
                 muscles_attached: bool = True, frozen: bool = False) -> None:
        self.params = params or PlantParams.default()
        p = self.params
        self.mechanics = Mechanics(p, configuration)
        self.configuration: str = configuration
        self.joint_names: tuple[str, ...] = tuple(self.mechanics.joint_names)
        self.joints = tuple(AntagonisticJoint(g, p.muscle) for g in p.joint_geometries())
        self._geom = np.array([geometry_row(g, p.muscle) for g in p.joint_geometries()])
        assert self._geom.shape == (6, GEOMETRY_WIDTH)
        self._mv = muscle_vector(p.muscle)
        self._pv = pneumatic_vector(p.pneumatics, p.valves)
        flags = np.array([1.0 if muscles_attached else 0.0, 1.0 if frozen else 0.0])
        m = self.mechanics
        self._mech_args = (m.M, m.inertias_kgm2, m.Kg, float(m.gravity_mps2), m.rel_matrix,
                           m.rel_offset, self._geom, self._mv, self._pv)
        # The same inputs packed for the RK4 (plant.integrator.rk4_advance_packed); the
        # flags [muscles attached, mechanism frozen] live in the packed vector.
        self._packed, self._packed_c = pack_model(*self._mech_args, flags,
                                                  int(p.integrator.step_ns))
        self._flags = self._packed[PK_FLAGS:PK_FLAGS + 2]
        self._rel_rows = [tuple((j, float(b)) for j, b in enumerate(row) if b != 0.0)
                          for row in m.rel_matrix]
        self._rel_off = [float(v) for v in m.rel_offset]
        self.x = np.zeros(STATE_SIZE)
        self._init_inputs()
        self.reset(joint_angles_rad, gauge_pressures_pa)

    def _init_inputs(self) -> None:
        """Time, the valves (delay line, faults), the supply and the counters: the
        input side, shared by the plants built on these pneumatics (the arrays of
        :mod:`plant.inputs`, which its compiled kernels advance)."""
        p = self.params
        self._step_ns = int(p.integrator.step_ns)
        self._delay_ns = int(p.valves.delay_ns)
        if self._step_ns <= 0 or self._delay_ns < 0:
            raise ParameterError("integrator step must be > 0 ns and valve delay >= 0 ns")
        # The RK4's inputs lead its packed vector (plant.integrator.IN_*): the grid step,
        # the absolute supply pressure, the inlets and outlets open per muscle (views).
        self._packed[IN_STEP] = float(self._step_ns)
        self._n_in = self._packed[IN_N_IN:IN_N_OUT]
        self._n_out = self._packed[IN_N_OUT:INPUTS_SIZE]
        self._n_in[:] = 0.0
        self._n_out[:] = 0.0
        self._joints = np.zeros((6, J_WIDTH), dtype=np.int64)
        self._queue = np.zeros((6, QUEUE_CAPACITY, 2), dtype=np.int64)
        self._supply_t = np.zeros(QUEUE_CAPACITY, dtype=np.int64)
        self._supply_gauge = np.zeros(QUEUE_CAPACITY)
        self._clock = np.zeros(CK_WIDTH, dtype=np.int64)
        self._clock[CK_DELAY_NS] = self._delay_ns
        self._clock[CK_NEXT_DUE_NS] = NOTHING_DUE_NS
        self._fclock = np.zeros(FK_WIDTH)
        self._fclock[FK_SUPPLY_GAUGE_PA] = float(p.pneumatics.supply_gauge_pa)
        self._fclock[FK_ATM_PA] = self._atm_pa = float(p.pneumatics.atmosphere_pa)
        self._packed[IN_SUPPLY] = self._fclock[FK_SUPPLY_GAUGE_PA] + self._atm_pa  # the RK4's
        self._bind_inputs()

    def _bind_inputs(self) -> None:
        """The input arrays in :func:`plant.inputs.advance`'s argument order (rebound
        when a queue grows): what :meth:`advance_to` and the robot core pass."""
        self._inputs = (self._joints, self._queue, self._supply_t, self._supply_gauge,
                        self._clock, self._fclock)

    @property
    def t_ns(self) -> int:
        """The plant's time, integer ns of the virtual clock."""
        return int(self._clock[CK_T_NS])

    @t_ns.setter
    def t_ns(self, value: int) -> None:
        self._clock[CK_T_NS] = value
        self._rebase()

    def _rebase(self) -> None:
        """The state now starts the next RK4 step (:func:`plant.inputs.advance`): what
        changes the right-hand side between two of its steps (the stand, a valve fault, a
        new state) calls it, so the step the plant's time may lie in is not finished with
        the old one."""
        self._clock[CK_STEP_NS] = self._clock[CK_T_NS]

    @property
    def steps(self) -> int:
        """RK4 steps computed so far (a step an input change ends early counts as one,
        and a step computed again because an input was queued inside it, twice)."""
        return int(self._clock[CK_STEPS])

    @steps.setter
    def steps(self, value: int) -> None:
        self._clock[CK_STEPS] = value

    @property
    def valve_switches(self) -> NDArray[np.int64]:
        """Individual valve toggles per joint so far (after delay and faults; a view)."""
        return self._joints[:, J_SWITCHES]

    def _grow_queue(self) -> None:
        q = self._queue
        self._queue = np.zeros((q.shape[0], 2 * q.shape[1], 2), dtype=np.int64)
        self._queue[:, :q.shape[1]] = q
        self._bind_inputs()

    # --- state ----------------------------------------------------------------------------
    def reset(self, joint_angles_rad: NDArray[np.float64] | None = None,
              gauge_pressures_pa: NDArray[np.float64] | float = 2.0e5,
              joint_rates_rad_s: NDArray[np.float64] | None = None) -> None:
        """Put the robot at rest (or at the given rates) in a pose with given pressures.

        Air masses follow from the perfect gas law (eq. 15) at the supply temperature.
        """
        if joint_angles_rad is None:
            joint_angles_rad = np.array([g.theta_min_rad + g.theta_max_rad for g in
                                         self.params.joint_geometries()]) / 2
        joint = np.asarray(joint_angles_rad, float)
        if joint.shape != (6,):
            raise ParameterError(f"joint angles need shape (6,), got {joint.shape}")
        pressures = np.broadcast_to(np.asarray(gauge_pressures_pa, float), (N_MUSCLES,)).copy()
        pn = self.params.pneumatics
        if np.any(pn.atmosphere_pa + pressures <= 0):
            raise ParameterError("absolute muscle pressure must be > 0")
        q = self.mechanics.absolute_from_joint_angles(joint)
        self._rebase()
        self.x[:] = 0.0
        self.x[IX_Q] = q
        if joint_rates_rad_s is not None:
            self.x[IX_W] = np.linalg.solve(self.mechanics.rel_matrix,
                                           np.asarray(joint_rates_rad_s, float))
        self.x[IX_P] = pressures
        volumes = self.muscle_volumes_m3()
        self.x[IX_M] = (pn.atmosphere_pa + pressures) * volumes / (
            pn.gas_constant_j_per_kg_k * pn.supply_temperature_k)

    def muscle_volumes_m3(self) -> NDArray[np.float64]:
        """The twelve muscle volumes at the current joint angles, m^3."""
        joint = self.mechanics.joint_angles(self.x[IX_Q])
        out = np.empty(N_MUSCLES)
        for k, jt in enumerate(self.joints):
            e1, _, e2, _ = jt.contractions(float(joint[k]))
            out[2 * k] = volume_m3(e1, self._mv)
            out[2 * k + 1] = volume_m3(e2, self._mv)
        return out

    def temperatures_k(self) -> NDArray[np.float64]:
        """Air temperature in each muscle (eq. 15), K."""
        pn = self.params.pneumatics
        return ((pn.atmosphere_pa + self.x[IX_P]) * self.muscle_volumes_m3()
                / (self.x[IX_M] * pn.gas_constant_j_per_kg_k))

    # --- inputs -----------------------------------------------------------------------------
    def command_valves(self, t_ns: int, joint: int, port: int) -> None:
        """Command joint ``joint``'s 12 valves at ``t_ns``; they follow 1 ms later.

        ``t_ns`` must not lie before the plant's current time.
        """
        if not 0 <= joint < 6:
            raise ParameterError(f"joint must be 0..5, got {joint}")
        if t_ns < self._clock.item(CK_T_NS):
            raise ParameterError(
                f"valve command at {t_ns} ns lies before plant time {self.t_ns} ns")
        if port & PORT_MASK == self._joints.item(joint, J_COMMANDED):
            return  # the port last commanded (the kernel's own first check, spared its call)
        while not command(self._joints, self._queue, self._clock, t_ns, joint, port):
            self._grow_queue()

    def set_supply_pressure(self, t_ns: int, gauge_pa: float) -> None:
        """Change the supply pressure (gauge, Pa) at ``t_ns`` (a step)."""
        if t_ns < self.t_ns:
            raise ParameterError(
                f"supply change at {t_ns} ns lies before plant time {self.t_ns} ns")
        n = int(self._clock[CK_SUPPLY_N])
        if n == len(self._supply_t):
            self._supply_t = np.concatenate([self._supply_t, np.zeros(n, dtype=np.int64)])
            self._supply_gauge = np.concatenate([self._supply_gauge, np.zeros(n)])
            self._bind_inputs()
        # After the steps queued for the same instant: the order they were given.
        i = int(np.searchsorted(self._supply_t[:n], t_ns, side="right"))
        self._supply_t[i + 1:n + 1] = self._supply_t[i:n].copy()
        self._supply_gauge[i + 1:n + 1] = self._supply_gauge[i:n].copy()
        self._supply_t[i] = t_ns
        self._supply_gauge[i] = float(gauge_pa)
        self._clock[CK_SUPPLY_N] = n + 1
        self._clock[CK_NEXT_DUE_NS] = min(int(self._clock[CK_NEXT_DUE_NS]), t_ns)

    def set_valve_faults(self, joint: int, stuck_open: int = 0, stuck_closed: int = 0) -> None:
        """Fault injection: port bits of ``joint`` stuck open / closed, from now on."""
        self._rebase()
        self._joints[joint, J_OPEN] = stuck_open & PORT_MASK
        self._joints[joint, J_CLOSED] = stuck_closed & PORT_MASK
        self._apply_port(joint, int(self._joints[joint, J_PORT]))

    def _apply_port(self, joint: int, port: int) -> None:
        apply_port(self._joints, self._packed, joint, port)

    def valve_ports(self) -> list[int]:
        """The ports in effect now (after the delay, before faults), one per joint."""
        return self._joints[:, J_PORT].tolist()  # type: ignore[no-any-return]

    def valve_counts_open(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(inlets open, outlets open) per muscle now, after delay and faults."""
        return self._n_in.astype(np.int64), self._n_out.astype(np.int64)

    # --- time -------------------------------------------------------------------------------
    def advance_to(self, t_end_ns: int) -> None:
        """Integrate to ``t_end_ns`` (integer ns), applying delayed valve commands and
        supply changes exactly at their instants (one compiled call:
        :func:`plant.inputs.advance`)."""
        if type(t_end_ns) is not int:
            t_end_ns = operator.index(t_end_ns)
        # The common case first (no input changes before t_end_ns): one short call.
        quiet = advance_quiet(self._rk4_kind, self.x, self._packed, self._packed_c,
                              self._clock, t_end_ns)
        if quiet == QUIET_DONE:
            return
        if quiet == QUIET_DUE:
            apply_due(*self._inputs, self._packed)
            return
        if not advance(self._rk4_kind, self.x, self._packed, self._packed_c, *self._inputs,
                       t_end_ns):
            raise ParameterError(f"cannot go back in time: {t_end_ns} < {self.t_ns} ns")

    # --- outputs ----------------------------------------------------------------------------
    def derivatives(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(dx/dt, joint torques in N m) at the current state and inputs."""
        return evaluate(self.x, self._packed, self._packed_c)

    @property
    def supply_gauge_pa(self) -> float:
        """Supply pressure in force now, gauge Pa."""
        return float(self._fclock[FK_SUPPLY_GAUGE_PA])

    @property
    def q(self) -> NDArray[np.float64]:
        return self.x[IX_Q].copy()

    @property
    def w(self) -> NDArray[np.float64]:
        return self.x[IX_W].copy()

    def joint_angles_rad(self) -> NDArray[np.float64]:
        return self.mechanics.joint_angles(self.x[IX_Q])

    def joint_angle_rad(self, joint: int) -> float:
        """One joint's angle (rad), cheaply: what one unit's encoder sees at its ISR."""
        x = self.x
        s = 0.0  # the same sum, term by term, as rel_matrix @ q (eq. 9)
        for j, b in self._rel_rows[joint]:
            s += b * x.item(j)
        return self._rel_off[joint] + s

    def joint_rates_rad_s(self) -> NDArray[np.float64]:
        return self.mechanics.joint_rates(self.x[IX_W])

    def gauge_pressures_pa(self) -> NDArray[np.float64]:
        return self.x[IX_P].copy()

    def air_masses_kg(self) -> NDArray[np.float64]:
        return self.x[IX_M].copy()

    @property
    def air_drawn_kg(self) -> float:
        """Air mass drawn from the supply since the start, kg."""
        return float(self.x[IX_SUPPLY])

    @property
    def air_exhausted_kg(self) -> float:
        """Air mass let out to the atmosphere since the start, kg."""
        return float(self.x[IX_EXHAUST])

    def air_drawn_muscles_kg(self) -> NDArray[np.float64]:
        """Air mass each muscle drew from the supply since the start (12, muscle 2k+i), kg.

        Their sum is :attr:`air_drawn_kg` (up to rounding); backflow into the supply
        counts negative.
        """
        return self.x[IX_DRAWN].copy()

    def air_drawn_joints_kg(self) -> NDArray[np.float64]:
        """Air mass each joint's two muscles drew from the supply since the start (6, unit
        order), kg: :meth:`air_drawn_muscles_kg` summed per joint."""
        return self.x[IX_DRAWN].reshape(-1, 2).sum(axis=1)

    def air_exhausted_muscles_kg(self) -> NDArray[np.float64]:
        """Air mass each muscle let out to the atmosphere since the start (12), kg.

        m_k - m_k(0) = drawn_k - exhausted_k (:meth:`air_drawn_muscles_kg`).
        """
        return self.x[IX_EXHAUSTED].copy()

    def outputs(self) -> PlantOutputs:
        """Sensor values and bench figures now (one evaluation of the right-hand side)."""
        dx, tau = self.derivatives()
        q, w, wdot = self.x[IX_Q], self.x[IX_W], dx[IX_W]
        fx, fy, cop = self.mechanics.ground_reaction(q, w, wdot)
        return PlantOutputs(self.t_ns, self.mechanics.joint_angles(q),
                            self.mechanics.joint_rates(w), self.x[IX_P].copy(), tau,
                            (fx, fy), cop, self.sensor_body_angle(), self.air_drawn_kg)

    def sensor_values(self) -> tuple[float, float, float, float]:
        """(Fx, Fy, centre of pressure x, body angle) now: what the sensor unit samples.

        Same figures as :meth:`outputs`, computed with one compiled call.
        """
        dx, _ = self.derivatives()
        q = self.x[IX_Q]
        fx, fy, cop = self.mechanics.ground_reaction_fast(q, self.x[IX_W], dx[IX_W])
        return fx, fy, cop, self.sensor_body_angle()

    def sensor_body_angle(self) -> float:
        """Absolute upper-body angle (theta_3; suspended: the fixed one), rad."""
        if self.configuration == "single_support":
            return float(self.x[2])
        return self.params.body.suspended_body_angle_rad

    # --- the plant port (plant.port.PlantPort) ----------------------------------------------
    def joint_pins(self, joint: int) -> tuple[float, float, float]:
        """Joint unit ``joint``'s pins now: (joint angle rad, muscle 1 and muscle 2
        absolute pressure Pa)."""
        x = self.x
        atm = self._atm_pa
        return (self.joint_angle_rad(joint), x.item(12 + 2 * joint) + atm,
                x.item(13 + 2 * joint) + atm)

    def sensor_pins(self) -> tuple[float, float, float, float]:
        """The sensor unit's pins now (:meth:`sensor_values`)."""
        return self.sensor_values()

    def stand_pose(self, q: NDArray[np.float64], w: NDArray[np.float64],
                   wdot: NDArray[np.float64],
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Joint angles, rates and the joint torques of inverse dynamics (eqs. 2, 11) at a
        state of this configuration (absolute angles, eq. 9)."""
        mech = self.mechanics
        return (mech.joint_angles(q), mech.joint_rates(w),
                mech.joint_torques(mech.inverse_dynamics(q, w, wdot)))

    def put_on_stand(self, joint_angles_rad: NDArray[np.float64],
                     gauge_pressures_pa: NDArray[np.float64],
                     joint_rates_rad_s: NDArray[np.float64]) -> None:
        """Set pose, pressures and rates (:meth:`reset`) and hold the mechanism there."""
        self.reset(joint_angles_rad, gauge_pressures_pa, joint_rates_rad_s)
        self._flags[1] = 1.0  # reset() started the step

    def release(self) -> None:
        """The stand lets go: the mechanism moves from now on."""
        self._rebase()
        self._flags[1] = 0.0

    @property
    def held(self) -> bool:
        """Whether the mechanism is held (frozen: a test stand)."""
        return bool(self._flags[1])

    def signals(self) -> dict[str, Any]:
        """The recorder's plant signals now (:data:`plant.port.PLANT_SIGNALS`)."""
        mech = self.mechanics
        dx, tau = self.derivatives()
        q, w = self.x[IX_Q], self.x[IX_W]
        if self.configuration == "single_support":
            zmp = mech.ground_reaction_fast(q, w, dx[IX_W])[2]
        else:
            zmp = float("nan")
        return {"q_rad": mech.rel_matrix @ q + mech.rel_offset, "qd_rad_s": mech.rel_matrix @ w,
                "tau_nm": tau, "p_pa": self.x[IX_P].copy(),
                "valves": (self._n_in - self._n_out).astype(np.int64),
                "zmp_x_m": zmp, "body_angle_rad": self.sensor_body_angle(),
                "air_drawn_kg": self.air_drawn_kg, "air_drawn_joint_kg": self.air_drawn_joints_kg()}

    def ground_arrays(self) -> tuple[bool, NDArray[np.float64], NDArray[np.float64],
                                     NDArray[np.float64]]:
        """``(stance, com_map, masses_inertias, k)``: :func:`stance_reaction`'s arrays
        (single support or not, Mechanics' ground reaction arguments: the COM map, the
        masses (kg) and inertias (kg m^2) stacked, the constants ``GK_*``)."""
        mech = self.mechanics
        k = np.zeros(5)
        k[GK_BODY] = self.params.body.suspended_body_angle_rad
        com_map, m, inertia, k[GK_G], k[GK_Y0], k[GK_M_FOOT], k[GK_X_FOOT] = (
            mech.ground_reaction_args())
        return (self.configuration == "single_support", np.ascontiguousarray(com_map),
                np.ascontiguousarray(np.stack([m, inertia])), k)

    def signals_into(self, row: NDArray[np.float64], cols: NDArray[np.int64]) -> None:
        """:meth:`signals` written into ``row``: signal ``i`` of
        :data:`plant.port.PLANT_SIGNALS` from column ``cols[i]`` on (int64), its values
        side by side (a recorder row: :class:`plant.port.SignalRows`). One compiled call
        (:func:`signals_kernel`, the same bits); a plant that overrides :meth:`signals`
        has its values written instead."""
        args = self._signal_args
        if args is None:
            from plant.port import PLANT_SIGNALS

            values = self.signals()
            for name, c in zip(PLANT_SIGNALS, cols.tolist(), strict=True):
                v = np.asarray(values[name], np.float64)
                row[c:c + v.size] = v.ravel()
            return
        signals_kernel(self.x, self._packed, self._packed_c, *args, row, cols)  # type: ignore[call-arg]

    @property
    def writes_signal_rows(self) -> bool:
        """Whether :meth:`signals_into` is one compiled call writing exactly
        :data:`plant.port.PLANT_SIGNALS` (not for a plant that overrides :meth:`signals`)."""
        return self._signal_args is not None

    @cached_property
    def _signal_args(self) -> tuple[Any, ...] | None:
        """:func:`signals_kernel`'s arrays after the state (None: not for this plant)."""
        rel = np.ascontiguousarray(self.mechanics.rel_matrix, np.float64)
        exact = bool(np.all(np.isin(rel, (-1.0, 0.0, 1.0))) and
                     np.all(np.count_nonzero(rel, axis=1) <= 2))
        if type(self).signals is not LucyPlant.signals or not exact:
            return None
        stance, com_map, masses_inertias, k = self.ground_arrays()
        return (np.zeros(STATE_SIZE), rel, np.ascontiguousarray(self.mechanics.rel_offset,
                                                                  np.float64),
                com_map, masses_inertias, k, stance)

    def mechanical_energy_j(self) -> float:
        """Kinetic + gravitational potential energy of the moving links, J."""
        q, w = self.x[IX_Q], self.x[IX_W]
        return self.mechanics.kinetic_energy(q, w) + self.mechanics.potential_energy(q)
