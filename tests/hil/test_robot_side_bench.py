"""The benches' machinery: the robot side replayed from recorded host frames is the
in-process robot bit for bit (bench/bench_robot_side.py), and the breakdown's timers
count each component's own time (bench/bench_closed_loop.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from hil_tests.spec import BenchSpec

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_replayed_host_frames_reproduce_the_robot() -> None:
    rs = _load("bench_robot_side")
    spec = BenchSpec(duration_s=0.03)
    frames, tb = rs.record_host_frames(spec)
    assert len(frames) > 60  # CONFIG, the hold, one SETPOINTS per period
    t_end = tb.sched.now_ns
    replay = rs.Replay(spec, frames, t_end)
    replay.run()
    assert rs.same_robot(tb.robot, replay.robot) == []
    assert replay.replies > 50
    per_event = rs.Replay(spec, frames, t_end, compiled_core=False)  # the bench's ratio
    per_event.run()
    assert per_event.robot.core is None and replay.robot.core is not None
    assert rs.same_robot(tb.robot, per_event.robot) == []
    # the replay depends on the frames: one SETPOINTS lost and the robot differs
    cut = rs.Replay(spec, frames[:40] + frames[41:], t_end)
    cut.run()
    assert rs.same_robot(tb.robot, cut.robot) != []


def test_breakdown_counts_own_time() -> None:
    cl = _load("bench_closed_loop")
    now = [0.0]
    meter = cl.Meter(clock=lambda: now[0])

    def inner() -> None:
        now[0] += 2.0

    timed_inner = meter.wrap("inner", inner)

    def outer() -> None:
        now[0] += 1.0
        timed_inner()
        now[0] += 0.5

    meter.wrap("outer", outer)()
    timed_inner()
    assert meter.calls == {"inner": 2, "outer": 1}
    assert meter.own == {"inner": 4.0, "outer": 1.5}  # the nested call's time is not outer's


def test_instrumented_restores_the_classes() -> None:
    cl = _load("bench_closed_loop")
    from firmware_py.joint_unit import JointUnit

    isr = JointUnit.__dict__["isr"]
    meter = cl.Meter()
    with cl.instrumented(meter):
        assert JointUnit.__dict__["isr"] is not isr
    assert JointUnit.__dict__["isr"] is isr


def test_the_pty_floor_times_each_exchange_with_an_echo_of_the_reply_size() -> None:
    """bench_served_loop.py --rtt's floor: two bare processes on a pty, each exchange a
    SETPOINTS-sized request answered by a TELEMETRY-sized reply."""
    sl = _load("bench_served_loop")
    rtt = sl._pty_floor_ns(25)
    assert rtt.shape == (25,) and (rtt > 0).all()
    assert rtt.min() >= 1_000  # a pty round trip through two processes takes > 1 us
    line = sl._percentiles_us(rtt)
    assert line.startswith("p50 ") and ", max " in line


def test_a_failed_served_run_names_the_criteria_it_failed() -> None:
    sl = _load("bench_served_loop")
    crit = [{"name": "zmp", "passed": True}, {"name": "tracking", "passed": False},
            {"name": "no_safe_state", "passed": False}, {"name": "tracking", "passed": False}]
    assert sl._failed({"criteria": crit}) == "  failed: no_safe_state, tracking"
    assert sl._failed({"criteria": crit[:1]}) == ""


def test_a_served_run_shows_its_first_periods_against_the_rest() -> None:
    sl = _load("bench_served_loop")
    work_ns = [250_000, 180_000, 90_000, 60_000, 50_000, 45_000, 40_000, 30_000, 38_000]
    assert sl._first_periods(work_ns) == (
        "host work in its first periods run (us): 250, 180, 90, 60, 50, 45; "
        "median of the rest 38")
    assert sl._first_periods(work_ns[:3]).endswith("250, 180, 90; median of the rest -")


def test_a_served_run_counts_the_host_periods_skipped_early() -> None:
    """The gaps between the rows' times in the first 50 ms after the release, in periods;
    start-up rows (negative times) and later gaps left out."""
    sl = _load("bench_served_loop")
    from hil_tests.spec import PERIOD_NS as p

    t = [-p, 0, p, 4 * p, 5 * p, 7 * p, sl.EARLY_NS, sl.EARLY_NS + 5 * p]
    assert sl._early_skips(t) == 2 + 1 + (sl.EARLY_NS - 7 * p) // p - 1
    assert sl._early_skips([0, p, 2 * p]) == 0 and sl._early_skips([0]) == 0


def test_the_stand_stalls_bench_runs_with_and_without_the_log_writer() -> None:
    """bench_stand_stalls.py: serve's robot on its stand with its log writer encoding
    every row, and without it; the last line as documented."""
    import re
    import subprocess

    for extra, rows in (((), "log: 601 rows written by the writer"), (("--no-log",), None)):
        out = subprocess.run([sys.executable, str(BENCH / "bench_stand_stalls.py"),
                              "--periods", "600", *extra], capture_output=True, text=True,
                             check=True, timeout=600).stdout.splitlines()
        assert re.fullmatch(r"periods over 2 ms: \d+ of 599; longest [\d.]+ ms; p50 [\d.]+ us; "
                            r"p99 [\d.]+ us", out[-1]), out
        assert (rows in out) if rows else not any(line.startswith("log:") for line in out)


def test_python_calls_counts_the_calls_by_package() -> None:
    """The Python glue's size: each Python function call once, by its package; the
    built-in calls apart."""
    cl = _load("bench_closed_loop")
    from bus.stats import LinkStats
    from host_pc.link_io import link_error_count  # a project function (package host_pc)

    stats = LinkStats()

    def two_project_calls() -> None:
        link_error_count(stats)
        link_error_count(stats)
        len("x")

    total, c_calls, per = cl.python_calls(two_project_calls)
    assert per.get("host_pc", 0) == 2
    assert per.get("tests", 0) == 1  # the function run itself, this file's package
    assert total == sum(per.values())
    assert c_calls >= 1  # len
    again = cl.python_calls(two_project_calls)
    assert again == (total, c_calls, per)  # a count: the same every time


def test_kernels_are_timed_and_restored() -> None:
    """``instrumented(kernels=True)`` wraps every compiled kernel a project module binds
    (what is called from Python), counts them, and puts them back."""
    cl = _load("bench_closed_loop")
    from hil_tests import core

    span = core.span
    meter = cl.Meter()
    with cl.instrumented(meter, kernels=True):
        assert core.span is not span
        from hil_tests.testbench import Testbench
        Testbench(BenchSpec(duration_s=0.01), record=False).run()
    assert core.span is span
    assert meter.calls[cl.KERNELS] > 20  # spans, framing, the gateway, the host cycle


def test_the_perf_window_holds_the_replays_alone(tmp_path: Path) -> None:
    """``--perf-control FIFO``: 'enable' before the replays and 'disable' after them, as
    perf's control FIFO takes them (a file stands in for the FIFO here)."""
    rs = _load("bench_robot_side")
    spec = BenchSpec(duration_s=0.03)
    frames, tb = rs.record_host_frames(spec)
    ctl = tmp_path / "ctl"
    rs.perf_window(spec, frames, tb.sched.now_ns, 2, str(ctl))
    assert ctl.read_text() == "enable\ndisable\n"
