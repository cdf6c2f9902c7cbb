"""The robot core: the six joint units' ISRs and the plant in one compiled span.

Between two events the scheduler's Python has to see (the gateway's turn, the
host, a fault, a probe), the units only talk to the plant: each joint unit's ISR
brings the plant to its instant (RK4, the valve delay line), samples its pins
(encoder angle, two absolute pressures), runs the firmware and hands its port to
the valve delay line; the sensor unit's samples the ground reaction and the body
angle. :func:`span` does all of that for every ISR up to the next Python-visible
event in one compiled call, with the same kernels the per-event path calls
(:func:`firmware_py.joint_unit.isr_step`, :func:`firmware_py.sensor_unit.sensor_step`,
:func:`plant.inputs.advance`, :func:`plant.inputs.command`, the plant's right-hand
side and :func:`plant.mechanics.ground_reaction_kernel`), so both paths give the
same bytes (``tests/hil/test_core.py`` runs both).

:class:`RobotCore` is one self-re-arming scheduler event at the earliest unit's
next ISR (priority :data:`~hil_tests.scheduler.PRIO_UNIT_ISR`). When it runs it
looks at the scheduler's next event: the ISRs before it run (at its instant too
when that event's priority comes after the ISRs', as the scheduler orders them),
or, with nothing queued before the end of the scheduler's run, every ISR up to
that end. Faults and scripts act at events, so they fall between spans: a fault
at an instant splits the span exactly there. A unit's reset re-arms the event
(:attr:`firmware_py.joint_unit.JointUnit.on_restart`).

The span stops early, and Python does what compiled code does not, when a unit
needs its next noise block (drawn from its generator, as the per-event path
does), when a joint's valve queue is full (grown), and when the plant's time
lies past an ISR's instant (an error, as :meth:`plant.plant.LucyPlant.advance_to`
raises it).

Only a :class:`plant.plant.LucyPlant` (or a plant built on it, the walking plant)
that keeps its pins, valves and time as LucyPlant does can join the span
(:func:`supports`); any other plant behind the port runs the per-event path. The
sensor unit joins it where its pins are LucyPlant's own (:func:`sensor_supported`:
single support and the suspended robot; the walking plant's feet keep it an event).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeGuard

import numba as nb
import numpy as np
from numba.experimental import structref

from firmware_py.adc import NOISE_BLOCK
from firmware_py.cpu import C_NEXT_ISR
from firmware_py.joint_unit import H_NOISE_IX, JointUnit, isr_step
from firmware_py.sensor_unit import IO_DRAWS, IO_NOISE_END, IO_NOISE_IX, SensorUnit, sensor_step
from hil_tests.scheduler import PRIO_UNIT_ISR, EventHandle, Scheduler
from lucy_hil.argpack import ArgPackType, borrowed, define
from lucy_hil.errors import ParameterError
from plant.inputs import CK_T_NS, FK_ATM_PA, J_QUEUED, KIND_LUCY, advance, command
from plant.integrator import IX_P, STATE_SIZE, evaluate_into
from plant.mechanics import Mechanics
from plant.plant import LucyPlant, stance_reaction

__all__ = ["RobotCore", "SpanArgs", "sensor_supported", "span", "supports"]

# What span returns; its ``out`` array: [the next ISR's time, the unit concerned].
SPAN_DONE, SPAN_NOISE, SPAN_QUEUE_FULL, SPAN_BEHIND = range(4)
O_NEXT_NS, O_UNIT = range(2)
_NEVER_NS = np.iinfo(np.int64).max
#: The first muscle pressure in the plant's state (LucyPlant.joint_pins).
_P0 = IX_P.start

#: The methods a plant must keep as LucyPlant's to join the span.
_PLANT_METHODS = ("advance_to", "command_valves", "joint_pins", "joint_angle_rad")
#: ... and for the sensor unit to join it too (its pins).
_SENSOR_METHODS = ("sensor_pins", "sensor_values", "derivatives", "sensor_body_angle")
# The sensor unit's pins in the span (``sensor_mode``): not in the span, the stance
# foot's ground reaction (single support), a suspended robot (no ground force).
SENSOR_OFF, SENSOR_STANCE, SENSOR_SUSPENDED = -1, 0, 1


#: :func:`span`'s arguments after ``inclusive``, the fields of its :class:`SpanArgs`.
SPAN_FIELDS = ("s", "mem", "clk", "hw", "noise", "faults", "pinmap", "kind", "x", "packed",
               "packed_c", "joints", "queue", "supply_t", "supply_gauge", "clock", "fclock",
               "sensor_mode", "sensor_s", "sensor_mem", "sensor_clk", "sensor_io",
               "sensor_k", "sensor_noise", "com_map", "masses_inertias", "sensor_pins_k",
               "dx", "out")


@structref.register
class _SpanArgsType(ArgPackType):
    pass


class SpanArgs(structref.StructRefProxy):
    """:func:`span`'s arrays (:data:`SPAN_FIELDS`) as one argument
    (:mod:`lucy_hil.argpack`: the span runs some 4 000 times a simulated second)."""

    def __new__(cls, *values: Any) -> SpanArgs:
        return _new_span_args(*values)  # type: ignore[no-any-return]


define(SpanArgs, _SpanArgsType, SPAN_FIELDS)


@nb.njit(cache=True)
def _new_span_args(*values: Any) -> Any:
    """A :class:`SpanArgs`, compiled once and cached (lucy_hil.argpack)."""
    return SpanArgs(*values)


@nb.njit(cache=True)
def span(t_limit_ns: int, inclusive: bool, a: Any) -> int:
    """Every joint unit's ISR, and the sensor unit's, before ``t_limit_ns`` (at it too
    when ``inclusive``), in time order, each as the per-event path runs it
    (:class:`RobotCore`): the plant advanced to the ISR's instant, the pins sampled,
    the unit's compiled ISR, a joint unit's port to the valve delay line. ``a``: a
    :class:`SpanArgs` of the arrays below.

    Joint unit ``k``'s arrays are row ``k`` of ``s``, ``mem``, ``clk``, ``hw``,
    ``noise``, ``faults`` (:meth:`JointUnit.arrays`); its encoder angle is
    ``pinmap[k, -1] + sum_j pinmap[k, j] x[j]`` over the non-zero ``pinmap[k, j]``, in
    order of ``j`` (the plant's ``joint_angle_rad``); its pressures are muscles
    ``2k``, ``2k+1`` plus the atmosphere. The plant's arrays are
    :func:`plant.inputs.advance`'s. The sensor unit's are ``sensor_*``
    (:meth:`SensorUnit.arrays`; ``sensor_mode`` :data:`SENSOR_OFF`: not in the span);
    its pins are LucyPlant's ``sensor_values`` (the right-hand side into ``dx``, the
    ground reaction and body angle of :func:`plant.plant.stance_reaction` with
    ``com_map``, ``masses_inertias`` and ``sensor_pins_k``: LucyPlant.ground_arrays'),
    the feet's the stance foot's. Returns ``SPAN_*``; ``out`` (:data:`O_NEXT_NS`,
    :data:`O_UNIT`: the sensor unit is ``len(s)``)."""
    # the pack's arrays borrowed (lucy_hil.argpack): the views and calls per ISR below
    # count no references
    s, mem, clk = borrowed(a.s), borrowed(a.mem), borrowed(a.clk)
    hw, noise, faults = borrowed(a.hw), borrowed(a.noise), borrowed(a.faults)
    pinmap, x = borrowed(a.pinmap), borrowed(a.x)
    packed, packed_c = borrowed(a.packed), borrowed(a.packed_c)
    joints, queue = borrowed(a.joints), borrowed(a.queue)
    supply_t, supply_gauge = borrowed(a.supply_t), borrowed(a.supply_gauge)
    clock, fclock = borrowed(a.clock), borrowed(a.fclock)
    sensor_s, sensor_mem = borrowed(a.sensor_s), borrowed(a.sensor_mem)
    sensor_clk, sensor_io = borrowed(a.sensor_clk), borrowed(a.sensor_io)
    sensor_k, sensor_noise = borrowed(a.sensor_k), borrowed(a.sensor_noise)
    com_map, masses_inertias = borrowed(a.com_map), borrowed(a.masses_inertias)
    sensor_pins_k, dx, out = borrowed(a.sensor_pins_k), borrowed(a.dx), borrowed(a.out)
    kind, sensor_mode = a.kind, a.sensor_mode
    n_units = s.shape[0]
    n_map = pinmap.shape[1] - 1
    atm = fclock[FK_ATM_PA]
    while True:
        k = -1
        t = _NEVER_NS
        for u in range(n_units):
            if clk[u, C_NEXT_ISR] < t:
                t = clk[u, C_NEXT_ISR]
                k = u
        if sensor_mode != SENSOR_OFF and sensor_clk[C_NEXT_ISR] < t:
            t = sensor_clk[C_NEXT_ISR]
            k = n_units
        if k < 0 or t > t_limit_ns or (t == t_limit_ns and not inclusive):
            out[O_NEXT_NS] = t
            return SPAN_DONE
        out[O_UNIT] = k
        if k == n_units:  # the sensor unit
            if sensor_io[IO_NOISE_IX] + sensor_io[IO_DRAWS] > sensor_io[IO_NOISE_END]:
                return SPAN_NOISE
            if not advance(kind, x, packed, packed_c, joints, queue, supply_t, supply_gauge,
                           clock, fclock, t):
                return SPAN_BEHIND
            evaluate_into(x, packed, packed_c, dx)  # sensor_values' derivatives()
            fx, fy, cop, body = stance_reaction(x, dx, com_map, masses_inertias,
                                                sensor_pins_k, sensor_mode == SENSOR_STANCE)
            sensor_step(sensor_s, sensor_mem, sensor_clk, sensor_io, sensor_k, sensor_noise, t,
                        fx, fy, cop, body, fy, 0.0)
            continue
        if s[k, H_NOISE_IX] == NOISE_BLOCK:
            return SPAN_NOISE
        if joints[k, J_QUEUED] == queue.shape[1]:
            return SPAN_QUEUE_FULL
        if not advance(kind, x, packed, packed_c, joints, queue, supply_t, supply_gauge,
                       clock, fclock, t):
            return SPAN_BEHIND
        angle = 0.0
        for j in range(n_map):
            b = pinmap[k, j]
            if b != 0.0:
                angle += b * x[j]
        angle = pinmap[k, n_map] + angle
        port, t_port = isr_step(s[k], mem[k], clk[k], hw[k], noise[k], faults[k], t, angle,
                                x[_P0 + 2 * k] + atm, x[_P0 + 2 * k + 1] + atm)
        t_plant = clock[CK_T_NS]
        command(joints, queue, clock, t_port if t_port > t_plant else t_plant, k, port)


def supports(plant: object, units: Sequence[JointUnit]) -> TypeGuard[LucyPlant]:
    """Whether ``plant`` and ``units`` can run in one span: a LucyPlant (or a plant
    built on it) that keeps LucyPlant's pins, valves and time, one unit per joint
    in joint order, all units' arrays of one shape."""
    if not isinstance(plant, LucyPlant):
        return False
    cls = type(plant)
    if any(getattr(cls, name) is not getattr(LucyPlant, name) for name in _PLANT_METHODS):
        return False
    if [u.unit for u in units] != list(range(len(plant.joint_names))):
        return False
    shapes = {tuple(a.shape for a in u.arrays()) for u in units}
    return len(shapes) == 1


def sensor_supported(plant: LucyPlant) -> bool:
    """Whether the sensor unit's pins can be sampled in the span too: LucyPlant's own
    (its right-hand side and Mechanics' ground reaction; the stance foot's feet)."""
    cls = type(plant)
    return (plant._rk4_kind == KIND_LUCY and getattr(plant, "foot_forces", None) is None
            and all(getattr(cls, n) is getattr(LucyPlant, n) for n in _SENSOR_METHODS)
            and type(plant.mechanics).ground_reaction_fast is Mechanics.ground_reaction_fast)


class RobotCore:
    """``units`` (and ``sensor``, when its pins allow: :func:`sensor_supported`) and
    ``plant`` on ``sched`` as one compiled span (module doc).

    The joint units' arrays move into rows of the core's (:meth:`JointUnit.adopt`):
    build the core before anything else holds them (the parallel bus).
    """

    # span's arguments after ``inclusive``, and the plant's arrays they were built from
    _args: SpanArgs
    _args_inputs: tuple[Any, ...]
    _args_x: np.ndarray
    _args_packed: np.ndarray

    def __init__(self, units: Sequence[JointUnit], plant: LucyPlant, sched: Scheduler,
                 sensor: SensorUnit | None = None) -> None:
        if not supports(plant, units):
            raise ParameterError("this plant or these units cannot run in the compiled core "
                                 "(hil_tests.core.supports)")
        self.units = list(units)
        self.plant = plant
        self.sched = sched
        rows = [u.arrays() for u in self.units]
        self._rows = tuple(np.stack([r[i] for r in rows]) for i in range(6))
        self._clk = self._rows[2]  # the units' clocks (firmware_py.cpu.C_*), a row each
        for k, u in enumerate(self.units):
            u.adopt(*(a[k] for a in self._rows))
            u.on_restart = self._rearm
        width = 1 + max((j for row in plant._rel_rows for j, _ in row), default=-1)
        self._pinmap = np.zeros((len(self.units), width + 1))
        for k, row in enumerate(plant._rel_rows):
            for j, b in row:
                self._pinmap[k, j] = b
            self._pinmap[k, width] = plant._rel_off[k]
        #: The sensor unit when it runs in the span (else it stays an event).
        self.sensor = sensor if sensor is not None and sensor_supported(plant) else None
        self._sensor_args = self._sensor_arrays(plant, self.sensor)
        self._out = np.zeros(2, dtype=np.int64)
        self._bind_args()
        #: Spans run (statistics).
        self.spans = 0
        self._handle: EventHandle | None = None
        if self.sensor is not None:
            self.sensor.on_restart = self._rearm
        self._rearm()

    @staticmethod
    def _sensor_arrays(plant: LucyPlant, sensor: SensorUnit | None) -> tuple[Any, ...]:
        """:func:`span`'s ``sensor_mode`` .. ``dx`` arguments (without the sensor unit:
        arrays of the right types, unused)."""
        if sensor is None:
            i1, f1 = np.zeros(1, np.int64), np.zeros(1)
            return (SENSOR_OFF, i1, np.zeros((1, 1), np.int64), i1, i1, f1, f1,
                    np.zeros((1, 1), np.complex128), np.zeros((2, 1)), np.zeros(5), f1)
        stance, com_map, masses_inertias, k = plant.ground_arrays()
        mode = SENSOR_STANCE if stance else SENSOR_SUSPENDED
        return (mode, *sensor.arrays(), com_map, masses_inertias, k, np.zeros(STATE_SIZE))

    def _bind_args(self) -> SpanArgs:
        """:func:`span`'s arguments after ``inclusive`` (built again when the plant
        rebinds an array: its input arrays when a queue grows)."""
        plant = self.plant
        self._args_inputs = plant._inputs
        self._args_x = plant.x
        self._args_packed = plant._packed
        self._args = SpanArgs(*self._rows, self._pinmap, plant._rk4_kind, plant.x,
                              plant._packed, plant._packed_c, *plant._inputs,
                              *self._sensor_args, self._out)
        return self._args

    def _rearm(self) -> None:
        """The event at the earliest unit's next ISR (replacing the one pending)."""
        if self._handle is not None:
            self._handle.cancel()
        t = int(self._clk[:, C_NEXT_ISR].min())
        if self.sensor is not None:
            t = min(t, self.sensor.clock.next_isr_ns)
        t = max(t, self.sched.now_ns)  # a reset's first ISR is never before now
        self._handle = self.sched.at(t, self._run, PRIO_UNIT_ISR)

    def _run(self, t_ns: int) -> None:
        """The event: every ISR before the scheduler's next event, then re-armed."""
        self._handle = None
        limit, prio = self.sched.horizon()
        end = self.sched.run_end_ns
        if limit is None or limit > end:
            limit, inclusive = end, True
        else:
            inclusive = prio >= PRIO_UNIT_ISR
        plant, out, sensor = self.plant, self._out, self.sensor
        if sensor is not None:
            sensor.sync_faults()
        while True:
            args = (self._args if plant._inputs is self._args_inputs and plant.x is self._args_x
                    and plant._packed is self._args_packed else self._bind_args())
            status = span(limit, inclusive, args)
            self.spans += 1
            if status == SPAN_DONE:
                break
            k = int(out[O_UNIT])
            unit: JointUnit | SensorUnit = self.units[k] if k < len(self.units) else sensor  # type: ignore[assignment]
            if status == SPAN_NOISE:
                unit.draw_noise()
            elif status == SPAN_QUEUE_FULL:
                plant._grow_queue()
            else:
                raise ParameterError(f"cannot go back in time: unit {unit.unit}'s ISR at "
                                     f"{unit.next_isr_ns()} ns < plant time {plant.t_ns} ns")
        t_next = int(out[O_NEXT_NS])
        if t_next != _NEVER_NS:
            self._handle = self.sched.at(t_next, self._run, PRIO_UNIT_ISR)
