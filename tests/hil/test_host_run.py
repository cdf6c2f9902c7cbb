"""The host over a link's own figures (hil_tests/host_run.py)."""

from __future__ import annotations

from hil_tests.host_run import fault_missed_periods


def _rows(periods: list[int]) -> list[tuple[int, None, None, None, bool]]:
    return [(k, None, None, None, False) for k in periods]


def test_a_host_miss_counts_the_periods_the_loop_skipped_inside_it() -> None:
    skip = set(range(10, 20))
    ran = [k for k in range(40) if not 13 <= k < 16]  # a stall: periods 13-15 skipped late
    assert fault_missed_periods(_rows(ran), skip) == 10
    assert fault_missed_periods(_rows(list(range(15))), skip) == 5  # the run ended inside
    assert fault_missed_periods([], skip) == 0
