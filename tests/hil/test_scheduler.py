"""The virtual clock: ordering, periodic events, virtual-time timeouts."""

from __future__ import annotations

import pytest

from hil_tests.scheduler import (
    PRIO_BUS,
    PRIO_FAULT,
    PRIO_HOST,
    PRIO_PROBE,
    PRIO_UNIT_ISR,
    Scheduler,
)
from lucy_hil.errors import ParameterError, SimTimeoutError


def test_events_run_by_time_then_priority_then_insertion() -> None:
    s = Scheduler()
    log: list[str] = []
    s.at(100, lambda t: log.append("host@100"), PRIO_HOST)
    s.at(100, lambda t: log.append("isr@100 a"), PRIO_UNIT_ISR)
    s.at(100, lambda t: log.append("isr@100 b"), PRIO_UNIT_ISR)
    s.at(50, lambda t: log.append("host@50"), PRIO_HOST)
    s.run_until(1000)
    assert log == ["host@50", "isr@100 a", "isr@100 b", "host@100"]
    assert s.now_ns == 1000


def test_periodic_events_with_a_drifting_crystal_stay_integer() -> None:
    s = Scheduler()
    times: list[int] = []
    ppm = 100
    # a unit whose crystal runs 100 ppm fast: period 500 us * (1 - 1e-4), exact in ns
    s.every(0, lambda t: t + 500_000 - 500_000 * ppm // 1_000_000, times.append)
    s.run_until(1_000_000_000)
    assert len(times) == 2001  # 0 .. 1 s: one extra tick from the drift
    assert all(isinstance(t, int) for t in times)
    assert times[1] - times[0] == 499_950


def test_past_events_and_float_times_are_rejected() -> None:
    s = Scheduler()
    s.run_until(10)
    with pytest.raises(ParameterError):
        s.at(5, lambda t: None)
    with pytest.raises(ParameterError):
        s.at(20.0, lambda t: None)  # type: ignore[arg-type]


def test_cancel_and_virtual_time_timeout() -> None:
    s = Scheduler()
    hits: list[int] = []
    h = s.at(100, hits.append)
    h.cancel()
    s.run_until(200)
    assert hits == []
    flag = {"on": False}
    s.at(3_000_000, lambda t: flag.update(on=True))
    seen = s.run_until_true(lambda: flag["on"], timeout_ns=10_000_000, check_every_ns=100_000)
    assert 3_000_000 <= seen < 3_100_000
    with pytest.raises(SimTimeoutError, match="virtual time"):
        s.run_until_true(lambda: False, timeout_ns=1_000_000)


def test_push_orders_like_at_and_checks_the_past() -> None:
    s = Scheduler()
    order: list[str] = []
    s.at(100, lambda t: order.append("at-a"), PRIO_UNIT_ISR)
    s.push(100, lambda t: order.append("push-b"), PRIO_UNIT_ISR)
    s.at(100, lambda t: order.append("at-c"), PRIO_UNIT_ISR)
    s.push(100, lambda t: order.append("push-fault"), PRIO_FAULT)
    s.run_until(100)
    assert order == ["push-fault", "at-a", "push-b", "at-c"]
    assert s.events_run == 4
    with pytest.raises(ParameterError):
        s.push(99, lambda t: None, PRIO_UNIT_ISR)


def test_every_needs_an_integer_period() -> None:
    with pytest.raises(ParameterError):
        Scheduler().every(0, 1.5e3, lambda t: None)  # type: ignore[arg-type]


def test_horizon_is_the_next_pending_event_past_cancelled_ones() -> None:
    s = Scheduler()
    assert s.horizon() == (None, 0)
    first = s.at(100, lambda t: None, 20)
    s.at(100, lambda t: None, 40)
    assert s.horizon() == (100, 20)
    first.cancel()
    assert s.horizon() == (100, 40)  # the cancelled head is skipped
    seen = []
    s.at(50, lambda t: seen.append(s.run_end_ns), 0)
    s.run_until(70)
    assert seen == [70] and s.run_end_ns == 70  # the run in progress's end


def test_still_to_run_names_what_runs_at_this_instant() -> None:
    s = Scheduler()
    assert s.still_to_run(PRIO_FAULT)  # before the first run every event is to come
    seen: list[tuple[bool, bool]] = []
    s.at(100, lambda t: seen.append((s.still_to_run(PRIO_BUS), s.still_to_run(PRIO_UNIT_ISR))),
         PRIO_UNIT_ISR)
    s.at(100, lambda t: seen.append((s.still_to_run(PRIO_BUS), s.still_to_run(PRIO_HOST))),
         PRIO_BUS)
    s.run_until(100)
    assert seen == [(True, False), (False, True)]  # the same priority counts as run
    assert not s.still_to_run(PRIO_PROBE)  # between two runs every event has run
