"""The testbench's one virtual clock: a deterministic discrete-event scheduler.

Time is an integer number of nanoseconds (``t_ns``); no float time accumulates
anywhere. Events are ordered by (time, priority, insertion order), so two runs
of the same scenario and seed execute the same callbacks in the same order.
The continuous plant is advanced by the callbacks themselves (each component
brings the plant up to its own event time before it samples or drives it).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable

from lucy_hil.errors import ParameterError, SimTimeoutError

#: Fixed priorities for events at the same instant (lower runs first).
PRIO_FAULT = 0  # faults change the world before anyone samples it
PRIO_PLANT = 10
PRIO_UNIT_ISR = 20
PRIO_BUS = 30  # FX2 microframes and gateway transfers
PRIO_HOST = 40
PRIO_PROBE = 90  # logging and assertions see the instant after everyone acted
#: :attr:`Scheduler.now_priority` before the first :meth:`Scheduler.run_until` (every
#: event at the clock's instant is still to run) and between two runs (all have run).
PRIO_BEFORE_ALL, PRIO_AFTER_ALL = -1, 1 << 30


# An event is a list [t_ns, priority, seq, callback]: heap order is (t, priority,
# seq) and seq is unique, so the callback is never compared; a cancelled event
# has its callback replaced by None.
_T, _PRIO, _SEQ, _CB = range(4)


class EventHandle:
    """Returned by :meth:`Scheduler.at`; :meth:`cancel` removes the event."""

    __slots__ = ("_event",)

    def __init__(self, event: list) -> None:  # type: ignore[type-arg]
        self._event = event

    @property
    def t_ns(self) -> int:
        return int(self._event[_T])

    def cancel(self) -> None:
        self._event[_CB] = None


class Scheduler:
    """Integer-ns events ordered by (time, priority, insertion)."""

    def __init__(self) -> None:
        self.now_ns = 0
        self._queue: list[list] = []  # type: ignore[type-arg]
        self._seq = 0
        self.events_run = 0
        #: The end of the :meth:`run_until` in progress (or of the last one), ns.
        self.run_end_ns = 0
        #: The priority of the event running (:data:`PRIO_BEFORE_ALL` before the first
        #: run, :data:`PRIO_AFTER_ALL` between runs): whether an event scheduled now at
        #: another priority still runs at this instant (:meth:`still_to_run`).
        self.now_priority = PRIO_BEFORE_ALL

    def at(self, t_ns: int, callback: Callable[[int], None], priority: int = PRIO_PROBE,
           ) -> EventHandle:
        """Run ``callback(t_ns)`` at virtual time ``t_ns`` (not before now)."""
        if not isinstance(t_ns, int):
            raise ParameterError(f"event time must be an integer number of ns, got {t_ns!r}")
        if t_ns < self.now_ns:
            raise ParameterError(f"event at {t_ns} ns lies in the past (now {self.now_ns} ns)")
        event = [t_ns, priority, self._seq, callback]
        self._seq += 1
        heapq.heappush(self._queue, event)
        return EventHandle(event)

    def push(self, t_ns: int, callback: Callable[[int], None], priority: int) -> None:
        """:meth:`at` for the hot path: no handle, ``t_ns`` trusted to be an ``int``.

        For callbacks that re-arm themselves every period (unit ISRs, the
        gateway's turn): same ordering as :meth:`at` (the event takes the next
        insertion number), only the type check and the handle are spared.
        """
        if t_ns < self.now_ns:
            raise ParameterError(f"event at {t_ns} ns lies in the past (now {self.now_ns} ns)")
        seq = self._seq
        self._seq = seq + 1
        heapq.heappush(self._queue, [t_ns, priority, seq, callback])

    def after(self, delay_ns: int, callback: Callable[[int], None],
              priority: int = PRIO_PROBE) -> EventHandle:
        """Run ``callback`` ``delay_ns`` after now."""
        return self.at(self.now_ns + delay_ns, callback, priority)

    def every(self, first_ns: int, period_ns: int | Callable[[int], int],
              callback: Callable[[int], None], priority: int = PRIO_PROBE) -> None:
        """Run ``callback`` at ``first_ns`` and then periodically.

        ``period_ns`` is a fixed period or a function giving the next event time
        from the current one (e.g. a unit's crystal with a ppm error).
        """
        if callable(period_ns):
            next_time = period_ns
            at = self.at

            def tick(t: int) -> None:
                callback(t)
                at(next_time(t), tick, priority)
        else:
            if not isinstance(period_ns, int):
                raise ParameterError(f"event period must be an integer number of ns, "
                                     f"got {period_ns!r}")
            period = period_ns
            push = self.push

            def tick(t: int) -> None:
                callback(t)
                push(t + period, tick, priority)

        self.at(first_ns, tick, priority)

    def run_until(self, t_end_ns: int) -> None:
        """Run every event with time <= ``t_end_ns``; then the clock reads ``t_end_ns``."""
        if t_end_ns < self.now_ns:
            raise ParameterError(f"cannot run back to {t_end_ns} ns (now {self.now_ns} ns)")
        self.run_end_ns = t_end_ns
        queue = self._queue
        pop = heapq.heappop
        n = 0  # events run (added to events_run at the end, also when a callback raises)
        try:
            while queue and queue[0][0] <= t_end_ns:
                t, prio, _seq, callback = pop(queue)
                if callback is None:
                    continue
                self.now_ns = t
                self.now_priority = prio
                callback(t)
                n += 1
        finally:
            self.events_run += n
            self.now_priority = PRIO_AFTER_ALL
        self.now_ns = t_end_ns

    def still_to_run(self, priority: int) -> bool:
        """Whether an event at ``priority`` at the clock's instant has yet to run (one
        scheduled now still runs at this instant): its priority comes after the running
        event's (one at the same priority counts as run). What a component that
        schedules its turns only when they have work asks when work arrives
        (:meth:`hil_tests.robot.EmulatedRobot`'s gateway turns)."""
        return priority > self.now_priority

    def next_event_ns(self) -> int | None:
        """Time of the earliest pending event (None when the queue is empty)."""
        queue = self._queue
        while queue and queue[0][_CB] is None:
            heapq.heappop(queue)  # a cancelled event
        return int(queue[0][_T]) if queue else None

    def horizon(self) -> tuple[int | None, int]:
        """``(time, priority)`` of the earliest pending event (``(None, 0)`` when the
        queue is empty): what an event that runs compiled work ahead may run up to."""
        queue = self._queue
        while queue and queue[0][_CB] is None:
            heapq.heappop(queue)  # a cancelled event
        return (queue[0][_T], queue[0][_PRIO]) if queue else (None, 0)

    def run_for(self, duration_ns: int) -> None:
        """Run for ``duration_ns`` of virtual time."""
        self.run_until(self.now_ns + duration_ns)

    def run_until_true(self, predicate: Callable[[], bool], timeout_ns: int,
                       check_every_ns: int = 500_000) -> int:
        """Run until ``predicate()`` holds (checked every ``check_every_ns``).

        Returns the virtual time at which it first held; raises
        :class:`SimTimeoutError` (a *virtual-time* timeout) after ``timeout_ns``.
        """
        deadline = self.now_ns + timeout_ns
        while True:
            if predicate():
                return self.now_ns
            if self.now_ns >= deadline:
                raise SimTimeoutError(
                    f"condition not met within {timeout_ns / 1e6:.3f} ms of virtual time "
                    f"(now {self.now_ns / 1e6:.3f} ms)")
            self.run_until(min(deadline, self.now_ns + check_every_ns))
