"""The robot core: the six joint units' ISRs and the plant in one compiled span.

Between two events the scheduler's Python has to see (the gateway's turn, the
sensor unit, the host, a fault, a probe), the joint units only talk to the
plant: each ISR brings the plant to its instant (RK4, the valve delay line),
samples its pins (encoder angle, two absolute pressures), runs the firmware and
hands its port to the valve delay line. :func:`span` does all of that for every
ISR up to the next Python-visible event in one compiled call, with the same
kernels the per-event path calls (:func:`firmware_py.joint_unit.isr_step`,
:func:`plant.inputs.advance`, :func:`plant.inputs.command`), so both paths give
the same bytes (``tests/hil/test_core.py`` runs both).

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
(:func:`supports`); any other plant behind the port runs the per-event path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeGuard

import numba as nb
import numpy as np

from firmware_py.adc import NOISE_BLOCK
from firmware_py.cpu import C_NEXT_ISR
from firmware_py.joint_unit import H_NOISE_IX, JointUnit, isr_step
from hil_tests.scheduler import PRIO_UNIT_ISR, EventHandle, Scheduler
from lucy_hil.errors import ParameterError
from plant.inputs import CK_T_NS, FK_ATM_PA, J_QUEUED, advance, command
from plant.integrator import IX_P
from plant.plant import LucyPlant

__all__ = ["RobotCore", "span", "supports"]

# What span returns; its ``out`` array: [the next ISR's time, the unit concerned].
SPAN_DONE, SPAN_NOISE, SPAN_QUEUE_FULL, SPAN_BEHIND = range(4)
O_NEXT_NS, O_UNIT = range(2)
_NEVER_NS = np.iinfo(np.int64).max
#: The first muscle pressure in the plant's state (LucyPlant.joint_pins).
_P0 = IX_P.start

#: The methods a plant must keep as LucyPlant's to join the span.
_PLANT_METHODS = ("advance_to", "command_valves", "joint_pins", "joint_angle_rad")


@nb.njit(cache=True)
def span(t_limit_ns: int, inclusive: bool, s: np.ndarray, mem: np.ndarray, clk: np.ndarray,
         hw: np.ndarray, noise: np.ndarray, faults: np.ndarray, pinmap: np.ndarray, kind: int,
         x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray, joints: np.ndarray,
         queue: np.ndarray, supply_t: np.ndarray, supply_gauge: np.ndarray,
         clock: np.ndarray, fclock: np.ndarray, out: np.ndarray) -> int:
    """Every joint unit's ISR before ``t_limit_ns`` (at it too when ``inclusive``), in
    time order, each as the per-event path runs it (:meth:`RobotCore` doc): the
    plant advanced to the ISR's instant, the pins sampled, :func:`isr_step`, the
    port to the valve delay line.

    Unit ``k``'s arrays are row ``k`` of ``s``, ``mem``, ``clk``, ``hw``, ``noise``,
    ``faults`` (:meth:`JointUnit.arrays`); its encoder angle is ``pinmap[k, -1] +
    sum_j pinmap[k, j] x[j]`` over the non-zero ``pinmap[k, j]``, in order of ``j``
    (the plant's ``joint_angle_rad``); its pressures are muscles ``2k``, ``2k+1``
    plus the atmosphere. The plant's arrays are :func:`plant.inputs.advance`'s.
    Returns ``SPAN_*``; ``out`` (:data:`O_NEXT_NS`, :data:`O_UNIT`)."""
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
        if k < 0 or t > t_limit_ns or (t == t_limit_ns and not inclusive):
            out[O_NEXT_NS] = t
            return SPAN_DONE
        out[O_UNIT] = k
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


class RobotCore:
    """``units`` and ``plant`` on ``sched`` as one compiled span (module doc).

    The units' arrays move into rows of the core's (:meth:`JointUnit.adopt`):
    build the core before anything else holds them (the parallel bus).
    """

    def __init__(self, units: Sequence[JointUnit], plant: LucyPlant, sched: Scheduler) -> None:
        if not supports(plant, units):
            raise ParameterError("this plant or these units cannot run in the compiled core "
                                 "(hil_tests.core.supports)")
        self.units = list(units)
        self.plant = plant
        self.sched = sched
        rows = [u.arrays() for u in self.units]
        self._rows = tuple(np.stack([r[i] for r in rows]) for i in range(6))
        for k, u in enumerate(self.units):
            u.adopt(*(a[k] for a in self._rows))
            u.on_restart = self._rearm
        width = 1 + max((j for row in plant._rel_rows for j, _ in row), default=-1)
        self._pinmap = np.zeros((len(self.units), width + 1))
        for k, row in enumerate(plant._rel_rows):
            for j, b in row:
                self._pinmap[k, j] = b
            self._pinmap[k, width] = plant._rel_off[k]
        self._out = np.zeros(2, dtype=np.int64)
        #: Spans run and joint-unit ISRs they ran (statistics).
        self.spans = 0
        self._handle: EventHandle | None = None
        self._rearm()

    def _rearm(self) -> None:
        """The event at the earliest unit's next ISR (replacing the one pending)."""
        if self._handle is not None:
            self._handle.cancel()
        t = int(self._rows[2][:, C_NEXT_ISR].min())
        t = max(t, self.sched.now_ns)  # a reset's first ISR is never before now
        self._handle = self.sched.at(t, self._run, PRIO_UNIT_ISR)

    def _run(self, t_ns: int) -> None:
        """The event: every ISR before the scheduler's next event, then re-armed."""
        self._handle = None
        limit, inclusive = self.sched.horizon()
        if limit is None:
            inclusive = True
            limit = self.sched.run_end_ns
        elif limit > self.sched.run_end_ns:
            limit, inclusive = self.sched.run_end_ns, True
        else:
            inclusive = inclusive >= PRIO_UNIT_ISR
        plant, out = self.plant, self._out
        s, mem, clk, hw, noise, faults = self._rows
        pinmap, kind = self._pinmap, plant._rk4_kind
        while True:
            status = span(limit, inclusive, s, mem, clk, hw, noise, faults, pinmap, kind,
                          plant.x, plant._packed, plant._packed_c, *plant._inputs, out)
            self.spans += 1
            if status == SPAN_DONE:
                break
            unit = self.units[int(out[O_UNIT])]
            if status == SPAN_NOISE:
                unit.draw_noise()
            elif status == SPAN_QUEUE_FULL:
                plant._grow_queue()
            else:
                raise ParameterError(f"cannot go back in time: joint unit {unit.unit}'s ISR at "
                                     f"{unit.next_isr_ns()} ns < plant time {plant.t_ns} ns")
        t_next = int(out[O_NEXT_NS])
        if t_next != _NEVER_NS:
            self._handle = self.sched.at(t_next, self._run, PRIO_UNIT_ISR)

    def stats(self) -> dict[str, Any]:
        """Spans run so far."""
        return {"spans": self.spans}
