"""The plant's input side as compiled kernels on arrays: the valve command delay
line, valve faults, supply steps and the plant's clock (paper §4.3: the valves
follow their commands after a fixed delay; the RK4 splits exactly there).

:class:`plant.plant.LucyPlant` (and the walking plant built on it) keeps its
inputs in the arrays below, and :func:`advance` is its ``advance_to``: one
compiled call integrates with RK4 on the 50 us grid up to an instant, applying
every delayed valve command and supply step exactly at its time on the way (a
step ends there); the plant's state at an instant inside a step is the step's
continuous extension, the step itself taken whole (:func:`_integrate`). The
robot core (:mod:`hil_tests.core`) runs the joint units' ISRs and this plant in
one compiled span with the same kernels, so both paths run one implementation.

Arrays (``int64`` unless said):

* ``joints`` (joints x :data:`J_WIDTH`): per joint the last port commanded
  (before the delay), the port in effect (after it), the lines in effect (after
  the valve faults), the stuck-open and stuck-closed masks, the individual valve
  toggles so far, and the number of commands queued;
* ``queue`` (joints x capacity x 2): each joint's queued ``(t_effective_ns,
  port)``, in time order (a command for an instant already queued goes after
  the ones queued for it: the order they were given);
* ``supply_t`` / ``supply_gauge`` (``float64``): the queued supply steps'
  instants (ns) and gauge pressures (Pa), in time order;
* ``clock``: the plant's time (ns), the RK4 steps computed, the supply steps
  queued, the valve delay (ns), the first instant an input changes (ns; kept by
  the kernels here and the plant's ``set_supply_pressure``: the plant's Python
  fast path reads it), the start of the RK4 step the plant's time lies in and
  that step's end (:func:`_integrate`); ``fclock`` (``float64``): the supply gauge
  pressure in force and the atmosphere (Pa).

Only one joint's columns change when its command takes effect, so the joints'
queues are independent: their order among each other at one instant does not
matter. The valves' counts feed the RK4 through its packed vector
(:data:`plant.integrator.IN_N_IN`, ``IN_N_OUT``, ``IN_SUPPLY``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from lucy_hil.argpack import borrowed
from plant.integrator import (
    IN_N_IN,
    IN_N_OUT,
    IN_STEP,
    IN_SUPPLY,
    PK_KA,
    PK_STAGES,
    PK_XB,
    PK_XG,
    PK_XV,
    dense_output,
    rk4_advance_packed,
)
from plant.walking_integrator import (
    WP_KA,
    WP_STAGES,
    WP_XB,
    WP_XG,
    WP_XV,
    note_fall,
    walking_rk4,
    walking_rk4_packed,
)

#: The 12-bit valve port of one joint unit (regmap layout: 6 lines per muscle).
PORT_MASK = 0xFFF
VALVE_GROUP_BITS = 6
INLET_BITS = 0b000011
OUTLET_BITS = 0b111100

# Columns of ``joints``.
J_COMMANDED, J_PORT, J_EFFECTIVE, J_OPEN, J_CLOSED, J_SWITCHES, J_QUEUED = range(7)
J_WIDTH = 7
# Entries of a queued command.
Q_T, Q_PORT = 0, 1
# Fields of ``clock`` and ``fclock``.
CK_T_NS, CK_STEPS, CK_SUPPLY_N, CK_DELAY_NS, CK_NEXT_DUE_NS, CK_STEP_NS, CK_AHEAD_NS = range(7)
CK_WIDTH = 7
#: ``clock[CK_NEXT_DUE_NS]`` with nothing queued.
NOTHING_DUE_NS = np.iinfo(np.int64).max
FK_SUPPLY_GAUGE_PA, FK_ATM_PA = range(2)
FK_WIDTH = 2

#: Which compiled RK4 :func:`advance` runs (the plant class's ``_rk4_kind``).
KIND_LUCY, KIND_WALKING = 0, 1

#: The compiled RK4 (``x, t_ns, t_end_ns, packed, packed_c -> steps``) of each kind.
RK4_OF_KIND = {KIND_LUCY: rk4_advance_packed, KIND_WALKING: walking_rk4_packed}

#: Queued commands per joint a new plant has room for (grown on demand).
QUEUE_CAPACITY = 8


@nb.njit(cache=True)
def _bits(v: int) -> int:
    n = 0
    while v:
        v &= v - 1
        n += 1
    return n


@nb.njit(cache=True)
def apply_port(joints: np.ndarray, packed: np.ndarray, j: int, port: int) -> None:
    """Joint ``j``'s valves follow ``port`` now: the faults' masks applied, the
    toggles counted, the open inlets and outlets of both muscles into the RK4's
    inputs."""
    effective = (port | joints[j, J_OPEN]) & ~joints[j, J_CLOSED]
    joints[j, J_SWITCHES] += _bits(effective ^ joints[j, J_EFFECTIVE])
    joints[j, J_EFFECTIVE] = effective
    joints[j, J_PORT] = port
    g1 = effective & 0x3F
    g2 = (effective >> VALVE_GROUP_BITS) & 0x3F
    packed[IN_N_IN + 2 * j] = _bits(g1 & INLET_BITS)
    packed[IN_N_OUT + 2 * j] = _bits(g1 & OUTLET_BITS)
    packed[IN_N_IN + 2 * j + 1] = _bits(g2 & INLET_BITS)
    packed[IN_N_OUT + 2 * j + 1] = _bits(g2 & OUTLET_BITS)


@nb.njit(cache=True)
def command(joints: np.ndarray, queue: np.ndarray, clock: np.ndarray, t_ns: int, j: int,
            port: int) -> bool:
    """Joint ``j`` commands ``port`` at ``t_ns``: queued to take effect one valve
    delay later (nothing when it is the port last commanded). False, with nothing
    changed, when the joint's queue is full (the caller grows it and repeats)."""
    port &= PORT_MASK
    if port == joints[j, J_COMMANDED]:
        return True
    n = joints[j, J_QUEUED]
    if n == queue.shape[1]:
        return False
    joints[j, J_COMMANDED] = port
    t_eff = t_ns + clock[CK_DELAY_NS]
    i = n
    while i > 0 and queue[j, i - 1, Q_T] > t_eff:
        queue[j, i, Q_T] = queue[j, i - 1, Q_T]
        queue[j, i, Q_PORT] = queue[j, i - 1, Q_PORT]
        i -= 1
    queue[j, i, Q_T] = t_eff
    queue[j, i, Q_PORT] = port
    joints[j, J_QUEUED] = n + 1
    if t_eff < clock[CK_NEXT_DUE_NS]:
        clock[CK_NEXT_DUE_NS] = t_eff
    return True


@nb.njit(cache=True)
def apply_due(joints: np.ndarray, queue: np.ndarray, supply_t: np.ndarray,
              supply_gauge: np.ndarray, clock: np.ndarray, fclock: np.ndarray,
              packed: np.ndarray) -> None:
    """Every queued command and supply step due at or before the plant's time, applied."""
    t = clock[CK_T_NS]
    if clock[CK_NEXT_DUE_NS] > t:
        return
    for j in range(joints.shape[0]):
        n = joints[j, J_QUEUED]
        if n == 0 or queue[j, 0, Q_T] > t:
            continue
        i = 0
        while i < n and queue[j, i, Q_T] <= t:
            apply_port(joints, packed, j, queue[j, i, Q_PORT])
            i += 1
        for r in range(n - i):
            queue[j, r, Q_T] = queue[j, r + i, Q_T]
            queue[j, r, Q_PORT] = queue[j, r + i, Q_PORT]
        joints[j, J_QUEUED] = n - i
    n = clock[CK_SUPPLY_N]
    if n and supply_t[0] <= t:
        i = 0
        while i < n and supply_t[i] <= t:
            fclock[FK_SUPPLY_GAUGE_PA] = supply_gauge[i]
            i += 1
        packed[IN_SUPPLY] = fclock[FK_SUPPLY_GAUGE_PA] + fclock[FK_ATM_PA]
        for r in range(n - i):
            supply_t[r] = supply_t[r + i]
            supply_gauge[r] = supply_gauge[r + i]
        clock[CK_SUPPLY_N] = n - i
    clock[CK_NEXT_DUE_NS] = next_due_ns(joints, queue, supply_t, clock)


@nb.njit(cache=True)
def next_due_ns(joints: np.ndarray, queue: np.ndarray, supply_t: np.ndarray,
                clock: np.ndarray) -> int:
    """The first instant a queued input changes (:data:`NOTHING_DUE_NS`: none)."""
    t_next = NOTHING_DUE_NS
    for j in range(joints.shape[0]):
        if joints[j, J_QUEUED] and queue[j, 0, Q_T] < t_next:
            t_next = queue[j, 0, Q_T]
    if clock[CK_SUPPLY_N] and supply_t[0] < t_next:
        t_next = supply_t[0]
    return t_next


@nb.njit(cache=True)
def _dense_offsets(kind: int) -> tuple[int, int, int, int, int]:
    """Where the plant's packed vector (``kind``'s) keeps the continuous extension: the
    step's start, end, the state last written, its stages, the stages of any last step."""
    if kind == KIND_WALKING:
        return WP_XG, WP_XB, WP_XV, WP_KA, WP_STAGES
    return PK_XG, PK_XB, PK_XV, PK_KA, PK_STAGES


@nb.njit(cache=True)
def _rk4(kind: int, x: np.ndarray, t_ns: int, t_end_ns: int, packed: np.ndarray,
         packed_c: np.ndarray, ahead: bool) -> int:
    """The plant's RK4 (``kind``) from ``t_ns`` to ``t_end_ns``; ``ahead``: a step taken
    before the plant reaches its end (the walking plant's fall check waits for it)."""
    if kind == KIND_WALKING:
        return walking_rk4(x, t_ns, t_end_ns, packed, packed_c, not ahead)  # type: ignore[no-any-return]
    return rk4_advance_packed(x, t_ns, t_end_ns, packed, packed_c)  # type: ignore[no-any-return]


@nb.njit(cache=True)
def _integrate(kind: int, x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
               clock: np.ndarray, t_end_ns: int) -> None:
    """The state ``x`` from the plant's time to ``t_end_ns`` (not before it), with no
    input changing in between (at ``t_end_ns`` one may: then it ends a step).

    The plant's RK4 takes its steps on the 50 us grid and ends one early only where an
    input changes (``clock[CK_NEXT_DUE_NS]``); at an instant inside a step ``x`` is the
    step's continuous extension (:func:`plant.integrator.dense_output`), and the step
    itself is taken whole, so where the plant is looked at (a unit's ISR, a probe)
    changes none of its steps. Inside a step ``clock[CK_STEP_NS]`` is the step's start
    (its state in the packed vector's XG block, :func:`_dense_offsets`) and
    ``clock[CK_AHEAD_NS]`` its end (XB; its stages copied to KA, out of reach of any
    other RK4 call on this vector); on a step's end ``clock[CK_STEP_NS]`` is the plant's
    time. The step starts again from ``x`` (as from a step's end) when ``x`` is not the
    state last written here (someone set it) or when the step's end moved (an input
    queued inside it). The walking plant's fall check runs at each step's end as the
    plant reaches it."""
    t = clock[CK_T_NS]
    if t_end_ns <= t:
        return
    n = x.shape[0]
    packed = borrowed(packed)  # the views below count no references (lucy_hil.argpack)
    o_xg, o_xb, o_xv, o_ka, o_st = _dense_offsets(kind)
    xg = packed[o_xg:o_xg + n]
    xb = packed[o_xb:o_xb + n]
    xv = packed[o_xv:o_xv + n]
    ka = packed[o_ka:o_ka + 4 * n]
    st = packed[o_st:o_st + 4 * n]
    step_ns = int(packed[IN_STEP])
    due = clock[CK_NEXT_DUE_NS]
    t0 = clock[CK_STEP_NS]
    if t0 < t:  # inside a step: its end, unless x was set since the extension wrote it
        for i in range(n):
            if x[i] != xv[i]:
                t0 = t
                break
        if t0 < t:
            t1 = min((t0 // step_ns + 1) * step_ns, due)
            if clock[CK_AHEAD_NS] != t1:
                xb[:] = xg
                clock[CK_STEPS] += _rk4(kind, xb, t0, t1, packed, packed_c, True)
                ka[:] = st
                clock[CK_AHEAD_NS] = t1
            if t_end_ns < t1:
                dense_output(xg, ka, (t1 - t0) * 1e-9, (t_end_ns - t0) / (t1 - t0), x)
                xv[:] = x
                clock[CK_T_NS] = t_end_ns
                return
            x[:] = xb
            t = t1
            if kind == KIND_WALKING:
                note_fall(x, packed, t)
    # on a step's end: whole steps up to the last step end at or before t_end_ns
    t_last = t_end_ns if t_end_ns == due else (t_end_ns // step_ns) * step_ns
    if t_last > t:
        clock[CK_STEPS] += _rk4(kind, x, t, t_last, packed, packed_c, False)
        t = t_last
    clock[CK_STEP_NS] = t
    if t_end_ns > t:  # into the next step: taken whole, x its extension at t_end_ns
        t1 = min((t // step_ns + 1) * step_ns, due)
        xg[:] = x
        xb[:] = x
        clock[CK_STEPS] += _rk4(kind, xb, t, t1, packed, packed_c, True)
        ka[:] = st
        clock[CK_AHEAD_NS] = t1
        dense_output(xg, ka, (t1 - t) * 1e-9, (t_end_ns - t) / (t1 - t), x)
        xv[:] = x
    clock[CK_T_NS] = t_end_ns


@nb.njit(cache=True, inline="always")
def _apply_due(joints: np.ndarray, queue: np.ndarray, supply_t: np.ndarray,
               supply_gauge: np.ndarray, clock: np.ndarray, fclock: np.ndarray,
               packed: np.ndarray) -> None:
    """:func:`apply_due`; an input due inside a step (queued for the plant's time when
    that lies inside one) ends the step there: the state now starts the next."""
    if clock[CK_NEXT_DUE_NS] <= clock[CK_T_NS]:
        clock[CK_STEP_NS] = clock[CK_T_NS]
        apply_due(joints, queue, supply_t, supply_gauge, clock, fclock, packed)


#: What :func:`advance_quiet` did.
QUIET_NOT, QUIET_DONE, QUIET_DUE = range(3)


@nb.njit(cache=True)
def advance_quiet(kind: int, x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
                  clock: np.ndarray, t_end_ns: int) -> int:
    """:func:`advance`'s common case in a call of fewer arguments: when no input
    changes before ``t_end_ns`` (a later instant), the RK4 alone to it
    (:data:`QUIET_DONE`; :data:`QUIET_DUE`: inputs are due at ``t_end_ns``, the caller
    applies them, :func:`apply_due`); :data:`QUIET_NOT`, with nothing done, otherwise
    (the caller runs :func:`advance`). The same steps as :func:`advance`'s."""
    if not clock[CK_T_NS] < t_end_ns <= clock[CK_NEXT_DUE_NS]:
        return QUIET_NOT
    _integrate(kind, x, packed, packed_c, clock, t_end_ns)
    return QUIET_DUE if t_end_ns == clock[CK_NEXT_DUE_NS] else QUIET_DONE


@nb.njit(cache=True)
def advance(kind: int, x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
            joints: np.ndarray, queue: np.ndarray, supply_t: np.ndarray,
            supply_gauge: np.ndarray, clock: np.ndarray, fclock: np.ndarray,
            t_end_ns: int) -> bool:
    """Integrate the state ``x`` to ``t_end_ns`` with the plant's RK4 (``kind``),
    applying every input change exactly at its instant (a step ends there;
    :func:`_integrate`). False, with nothing done, when ``t_end_ns`` lies before the
    plant's time."""
    if t_end_ns < clock[CK_T_NS]:
        return False
    while True:
        _apply_due(joints, queue, supply_t, supply_gauge, clock, fclock, packed)
        t_next = min(t_end_ns, clock[CK_NEXT_DUE_NS])  # kept by command and apply_due
        _integrate(kind, x, packed, packed_c, clock, t_next)
        if t_next >= t_end_ns:
            _apply_due(joints, queue, supply_t, supply_gauge, clock, fclock, packed)
            return True
