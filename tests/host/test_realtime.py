"""The wall-clock loop: pacing bookkeeping on a simulated clock, and a short real run."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

from host_pc.realtime import (
    CPU_DMA_LATENCY_PATH,
    HISTOGRAM_MAX_US,
    STOP,
    TIMER_SLACK_NS,
    RealTimeLoop,
    hold_cpu_wake_latency,
    set_timer_slack,
)
from lucy_hil.errors import ParameterError

#: On the wall clock: run alone, after the parallel part of `./dev test` (pyproject).
pytestmark = pytest.mark.realtime


class FakeClock:
    """Time moves only when the loop sleeps or its work runs (plus 1 ns per read)."""

    def __init__(self) -> None:
        self.now = 1_000_000

    def clock(self) -> int:
        self.now += 1
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += int(seconds * 1e9) + 30_000  # the kernel wakes 30 us late


def test_deadline_misses_and_skipped_periods_are_counted() -> None:
    fake = FakeClock()
    seen: list[int] = []

    def work(k: int) -> None:
        seen.append(k)
        fake.now += 1_200_000 if k == 3 else 100_000  # period 3 overruns by > 2 periods

    loop = RealTimeLoop(period_ns=500_000, spin_ns=100_000, pause_gc=False,
                        clock_ns=fake.clock, sleep_s=fake.sleep)
    report = loop.run(work, 20 * 500_000)
    assert report.deadline_misses == 1
    assert report.periods_skipped == 2
    assert seen == [0, 1, 2, 3, 6, *range(7, 20)]  # the index stays on wall time
    assert report.periods_run == len(seen)
    # Sleep-then-spin: the 30 us late wake-up lands inside the spin window.
    assert report.latency_ns.max() < 1_000
    assert int(report.histogram.sum()) == report.periods_run
    assert len(report.histogram) == HISTOGRAM_MAX_US + 1


def test_work_returning_stop_ends_the_loop_after_its_period() -> None:
    """A host whose link went away ends its loop there; the report covers what ran."""
    fake = FakeClock()
    seen: list[int] = []

    def work(k: int) -> object:
        seen.append(k)
        fake.now += 1_200_000 if k == 3 else 100_000  # a miss before the stop
        return STOP if k == 8 else None

    loop = RealTimeLoop(period_ns=500_000, spin_ns=100_000, pause_gc=False,
                        clock_ns=fake.clock, sleep_s=fake.sleep)
    report = loop.run(work, 20 * 500_000)
    assert seen == [0, 1, 2, 3, 6, 7, 8]
    assert report.periods_run == 7 == len(report.compute_ns) == len(report.latency_ns)
    assert report.deadline_misses == 1 and report.periods_skipped == 2
    assert int(report.histogram.sum()) == 7


def test_short_real_run_reports_its_setup() -> None:
    loop = RealTimeLoop(period_ns=500_000, cpu=0, rt_priority=10)
    report = loop.run(lambda k: None, 50_000_000)  # 100 periods
    assert report.periods_run + report.periods_skipped == 100
    for text in (report.setup.affinity, report.setup.scheduler):
        assert text.startswith(("pinned", "SCHED_FIFO", "not permitted"))
    assert report.setup.cpu_latency.startswith(("CPU wake-up latency held at 0 us",
                                                "CPU wake-up latency not held ("))
    assert report.setup.cpu_latency in report.summary()
    assert "p99" in report.summary()
    quiet = RealTimeLoop(period_ns=500_000, hold_cpu_latency=False).run(lambda k: None,
                                                                       5_000_000)
    assert quiet.setup.cpu_latency == "not requested"


def test_the_wake_latency_request_is_written_held_and_released(tmp_path: Path) -> None:
    text, release = hold_cpu_wake_latency(path=str(tmp_path / "absent"))
    assert text == ("CPU wake-up latency not held (FileNotFoundError: No such file or "
                    f"directory: {tmp_path / 'absent'})")
    release()  # nothing held: a no-op
    dev = tmp_path / "dev"  # a file stands in for the device: the value as written
    dev.write_bytes(b"")
    text, release = hold_cpu_wake_latency(7, str(dev))
    assert text == "CPU wake-up latency held at 7 us (PM QoS)"
    assert struct.unpack("i", dev.read_bytes()) == (7,)
    release()


def _kernel_cpu_latency_us() -> int:
    with open(CPU_DMA_LATENCY_PATH, "rb") as f:
        return int(struct.unpack("i", f.read(4))[0])


@pytest.mark.skipif(not os.access(CPU_DMA_LATENCY_PATH, os.R_OK | os.W_OK),
                    reason=f"{CPU_DMA_LATENCY_PATH} is absent or not writable here (not "
                    "root): the loops then say 'not held'")
def test_the_kernel_keeps_the_latency_while_the_descriptor_is_open() -> None:
    before = _kernel_cpu_latency_us()
    text, release = hold_cpu_wake_latency(0)
    try:
        assert text.startswith("CPU wake-up latency held at 0 us")
        assert _kernel_cpu_latency_us() == 0
    finally:
        release()
    assert _kernel_cpu_latency_us() == before  # released (another holder may keep 0)


@pytest.mark.parametrize(("period_ns", "spin_ns", "rt_priority"), [
    (0, 0, None), (500_000, -1, None), (500_000, 600_000, None), (500_000, 100_000, 0)])
def test_bad_settings_are_parameter_errors(period_ns: int, spin_ns: int,
                                           rt_priority: int | None) -> None:
    with pytest.raises(ParameterError):
        RealTimeLoop(period_ns=period_ns, spin_ns=spin_ns, rt_priority=rt_priority)


def test_impossible_real_time_requests_are_refused_up_front() -> None:
    import os

    from host_pc.realtime import check_realtime_request

    with pytest.raises(ParameterError, match="1..99"):
        check_realtime_request(None, 0)
    with pytest.raises(ParameterError, match="may run on CPUs"):
        check_realtime_request(max(os.sched_getaffinity(0)) + 1, None)
    check_realtime_request(min(os.sched_getaffinity(0)), 50)  # possible: no error


def test_the_timer_slack_is_set_without_a_child_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fork before the loop leaves every page of the host copy-on-write, each to fault
    at its first write in the loop's first periods (ctypes.util.find_library runs ldconfig
    in a child): the slack is set through the process's own symbols."""
    import subprocess

    def no_child(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("a child process was started to set the timer slack")

    monkeypatch.setattr(subprocess.Popen, "__init__", no_child)
    monkeypatch.setattr(os, "fork", no_child)
    slack = Path("/proc/self/timerslack_ns")
    before = int(slack.read_text()) if slack.exists() else None
    sentence, restore = set_timer_slack(TIMER_SLACK_NS)
    assert sentence.startswith(f"timer slack {TIMER_SLACK_NS / 1e3:g} us"), sentence
    if before is not None:
        assert int(slack.read_text()) == TIMER_SLACK_NS
        restore()
        assert int(slack.read_text()) == before
    else:
        restore()
