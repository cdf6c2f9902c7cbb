"""The wall-clock real-time loop: one callable paced at 2 kHz, with its statistics.

Pacing is a hybrid wait on ``time.monotonic_ns``: sleep until ``spin_ns``
before the period's deadline (the kernel's wake-up is late by tens of
microseconds, timer slack included), then spin on the clock until the
deadline itself. Per period the loop records the wake-up latency (actual
start minus deadline, like cyclictest) and the work's compute time.

A period whose work ends after the next deadline is a *deadline miss*
(an overrun); the loop then skips the periods whose deadlines have already
passed and resumes on the schedule (counted as skipped periods), so the
period index handed to the work always matches wall time. On the robot the
joint units keep the last setpoint through a skipped period (paper §3, the
DPRAM).

Before the loop it tries, when asked, to pin the process to one CPU
(``os.sched_setaffinity``) and to raise it to ``SCHED_FIFO``
(``os.sched_setscheduler``); each either succeeds or is reported with the
reason it was not permitted, and both are restored afterwards. The Python
garbage collector is paused during the loop (collected once before).
"""

from __future__ import annotations

import gc
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError

#: Latency histogram range (1 us bins, one overflow bin), us.
HISTOGRAM_MAX_US = 1000


#: How long before each deadline the loop stops sleeping and spins on the clock, ns.
#: It covers the kernel's usual wake-up delay: with the timer slack at 1 us a 300 us
#: sleep ended 23 us late (p50; p90 29 us, p99 110 us) on the 2-core development VM, so
#: a wake-up later than this (about 1 % of periods there) starts that period late by the
#: difference (the latency the loop reports). Every microsecond spun is CPU the process
#: holds: 200 us spun 40 % of a core, which on two cores competed with serve and its log
#: writer; against `lucy-hil serve` the paper run's telemetry was fresher with 60 us
#: (bench/bench_served_loop.py --repeat 12, alternating, 2026-12-24: 94.5-94.6 % fresh
#: vs 92.7-93.6 % with 200 us; with one busy process 93.4-95.5 % vs 87.7-93.6 %; fewer
#: deadline misses and skipped periods; as many runs passed).
SPIN_NS = 60_000

#: What a loop's work returns to end the loop after its period (:meth:`RealTimeLoop.run`).
STOP = object()

#: ``prctl(PR_SET_TIMERSLACK, ...)``: how late the kernel may wake a sleeping thread.
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
#: Timer slack asked for by the real-time loops, ns (Linux's default is 50 us).
TIMER_SLACK_NS = 1_000


def set_timer_slack(slack_ns: int = TIMER_SLACK_NS) -> tuple[str, Callable[[], None]]:
    """Set this thread's timer slack (Linux ``prctl``) so that sleeps end within about
    ``slack_ns`` of their deadline instead of up to 50 us late; returns a sentence
    saying what happened and a function restoring the old value (a no-op elsewhere)."""
    try:
        import ctypes

        # the process's own symbols (libc's among them): ctypes.util.find_library would run
        # ldconfig in a child process, and the fork leaves every page of this one
        # copy-on-write, each to fault at its first write in the loop's first periods
        libc = ctypes.CDLL(None, use_errno=True)
        old = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if old < 0 or libc.prctl(PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_TIMERSLACK) failed")
    except (OSError, AttributeError, TypeError) as exc:
        return f"timer slack unchanged ({type(exc).__name__}: {exc})", lambda: None

    def restore() -> None:
        libc.prctl(PR_SET_TIMERSLACK, old, 0, 0, 0)

    return f"timer slack {slack_ns / 1e3:g} us (was {old / 1e3:g} us)", restore


#: The kernel's CPU wake-up latency limit (PM QoS): while a descriptor holding a value is
#: open, no CPU enters an idle state slower to leave than that many us.
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"
#: What the real-time loops hold it at, us: 0 keeps idle CPUs polling instead of halting,
#: as cyclictest does by default. On the development VM (the haltpoll idle driver) a
#: halted vCPU takes tens of us to wake: a request -> reply exchange between two
#: processes on a pty took 85-90 us (p50; p99 206-227 us) halting and 32-34 us (p99
#: 48-58 us) polling (bench/bench_served_loop.py --rtt's floor, 2026-12-24). A polling CPU
#: takes no time from any process (the idle loop yields at once); it does keep the
#: core (or the VM's vCPU) busy, drawing power, while the loop runs.
CPU_WAKE_LATENCY_US = 0


def hold_cpu_wake_latency(us: int = CPU_WAKE_LATENCY_US,
                          path: str = CPU_DMA_LATENCY_PATH) -> tuple[str, Callable[[], None]]:
    """Ask the kernel (PM QoS, ``path``) to keep every CPU's wake-up latency within
    ``us`` microseconds until the returned function releases it; also returns a sentence
    saying what happened (not permitted: why, and nothing held)."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as exc:
        return (f"CPU wake-up latency not held ({type(exc).__name__}: {exc.strerror}: "
                f"{path})"), lambda: None
    try:
        os.write(fd, struct.pack("i", int(us)))
    except OSError as exc:
        os.close(fd)
        return (f"CPU wake-up latency not held ({type(exc).__name__}: {exc.strerror}: "
                f"{path})"), lambda: None
    return f"CPU wake-up latency held at {us} us (PM QoS)", lambda: os.close(fd)


def check_realtime_request(cpu: int | None, rt_priority: int | None) -> None:
    """A :class:`ParameterError` for a CPU this process may not run on or a SCHED_FIFO
    priority outside 1..99 (what :func:`apply_realtime` would otherwise report as
    "not permitted")."""
    if rt_priority is not None and not 1 <= rt_priority <= 99:
        raise ParameterError(f"real-time priority must be 1..99, got {rt_priority}")
    if cpu is not None:
        allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if allowed and cpu not in allowed:
            raise ParameterError(f"CPU {cpu}: this process may run on CPUs {allowed}")


def latency_histogram(latency_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """Counts per 1 us bin of ``latency_ns`` (negative values in bin 0); the last
    bin, :data:`HISTOGRAM_MAX_US`, holds everything from 1 ms on."""
    bins = np.clip(np.asarray(latency_ns, np.int64) // 1000, 0, HISTOGRAM_MAX_US)
    return np.bincount(bins, minlength=HISTOGRAM_MAX_US + 1)


def histogram_dict(hist: NDArray[np.int64]) -> dict[str, int]:
    """The non-empty bins of a :func:`latency_histogram`, ``{"<us>": count}``."""
    return {str(i): int(c) for i, c in enumerate(hist) if c}


@dataclass(frozen=True)
class RealTimeSetup:
    """What the loop could apply to the process (a sentence each)."""

    affinity: str
    scheduler: str
    gc: str
    timer_slack: str = "not requested"
    cpu_latency: str = "not requested"


@dataclass
class LoopReport:
    """Figures of one run (times in ns unless the name says otherwise)."""

    period_ns: int
    periods_run: int
    deadline_misses: int
    periods_skipped: int
    latency_ns: NDArray[np.int64]
    compute_ns: NDArray[np.int64]
    setup: RealTimeSetup
    wall_ns: int
    #: Counts per 1 us latency bin, the last bin holds everything beyond.
    histogram: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def latency_percentile_us(self, percent: float) -> float:
        return float(np.percentile(self.latency_ns, percent)) / 1e3 if len(self.latency_ns) else 0.0

    def compute_percentile_us(self, percent: float) -> float:
        return float(np.percentile(self.compute_ns, percent)) / 1e3 if len(self.compute_ns) else 0.0

    def summary(self) -> str:
        """A few cyclictest-like lines."""
        lat = self.latency_ns
        comp = self.compute_ns
        return "\n".join([
            f"period {self.period_ns / 1e3:.0f} us, {self.periods_run} periods run in "
            f"{self.wall_ns / 1e9:.2f} s, deadline misses {self.deadline_misses}, "
            f"skipped periods {self.periods_skipped}",
            f"wake-up latency us: min {lat.min() / 1e3:.1f}  p50 "
            f"{self.latency_percentile_us(50):.1f}  p99 {self.latency_percentile_us(99):.1f}  "
            f"p99.9 {self.latency_percentile_us(99.9):.1f}  max {lat.max() / 1e3:.1f}",
            f"compute us: p50 {self.compute_percentile_us(50):.1f}  p99 "
            f"{self.compute_percentile_us(99):.1f}  max {comp.max() / 1e3:.1f}",
            f"affinity: {self.setup.affinity}; scheduler: {self.setup.scheduler}; "
            f"gc: {self.setup.gc}; {self.setup.timer_slack}; {self.setup.cpu_latency}",
        ]) if len(lat) else "no periods run"


class RealTimeLoop:
    """Runs ``work(period_index)`` every ``period_ns`` of wall-clock time.

    ``cpu``: pin to this CPU (None: leave the affinity alone).
    ``rt_priority``: SCHED_FIFO priority 1..99 (None: leave the policy alone).
    ``hold_cpu_latency``: hold the CPUs' wake-up latency at
    :data:`CPU_WAKE_LATENCY_US` while the loop runs, when permitted
    (:func:`hold_cpu_wake_latency`). ``clock_ns`` and ``sleep_s`` are injectable so the
    bookkeeping can be tested on a simulated clock.
    """

    def __init__(self, period_ns: int = 500_000, spin_ns: int = SPIN_NS, cpu: int | None = None,
                 rt_priority: int | None = None, pause_gc: bool = True,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_s: Callable[[float], None] = time.sleep,
                 hold_cpu_latency: bool = True) -> None:
        if period_ns <= 0:
            raise ParameterError(f"RealTimeLoop.period_ns must be > 0, got {period_ns}")
        if not 0 <= spin_ns <= period_ns:
            raise ParameterError(f"RealTimeLoop.spin_ns must be in 0..period_ns, got {spin_ns}")
        check_realtime_request(cpu, rt_priority)
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self.cpu = cpu
        self.rt_priority = rt_priority
        self.pause_gc = pause_gc
        self.hold_cpu_latency = hold_cpu_latency
        self._clock = clock_ns
        self._sleep = sleep_s

    def run(self, work: Callable[[int], object], duration_ns: int) -> LoopReport:
        """Run for ``duration_ns`` of wall time (``duration_ns // period_ns`` periods),
        or until ``work`` returns :data:`STOP` (the report covers the periods run, that
        one included)."""
        n = int(duration_ns // self.period_ns)
        if n <= 0:
            raise ParameterError(f"duration_ns {duration_ns} is shorter than one period")
        setup, restore = apply_realtime(self.cpu, self.rt_priority, self.pause_gc,
                                        self.hold_cpu_latency)
        lat = np.zeros(n, np.int64)
        comp = np.zeros(n, np.int64)
        clock, sleep, period, spin = self._clock, self._sleep, self.period_ns, self.spin_ns
        misses = skipped = ran = 0
        try:
            t_begin = clock()
            start = t_begin + period
            k = 0
            while k < n:
                deadline = start + k * period
                remaining = deadline - spin - clock()
                if remaining > 0:
                    sleep(remaining * 1e-9)
                now = clock()
                while now < deadline:
                    now = clock()
                stop = work(k) is STOP
                end = clock()
                lat[ran] = now - deadline
                comp[ran] = end - now
                ran += 1
                if stop:
                    break
                if end > deadline + period:
                    misses += 1
                    k_next = (end - start) // period + 1
                    skipped += min(k_next, n) - (k + 1)
                    k = k_next
                else:
                    k += 1
            wall = clock() - t_begin
        finally:
            restore()
        lat, comp = lat[:ran], comp[:ran]
        return LoopReport(period, ran, misses, skipped, lat, comp, setup, wall,
                          latency_histogram(lat))


def apply_realtime(cpu: int | None = None, rt_priority: int | None = None,
                   pause_gc: bool = False, hold_cpu_latency: bool = False,
                   ) -> tuple[RealTimeSetup, Callable[[], None]]:
    """Pin to ``cpu``, raise to SCHED_FIFO ``rt_priority``, pause the collector, hold the
    CPUs' wake-up latency (:func:`hold_cpu_wake_latency`) and set the timer slack, each
    when asked and permitted (else said why); returns what was applied and a function
    undoing it. For any wall-clock loop (the host's, ``serve``'s).
    A request that can never be met raises (:func:`check_realtime_request`).
    """
    check_realtime_request(cpu, rt_priority)
    undo: list[Callable[[], None]] = []
    affinity = "not requested"
    if cpu is not None:
        try:
            old = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            undo.append(lambda: os.sched_setaffinity(0, old))
            affinity = f"pinned to CPU {cpu}"
        except (OSError, AttributeError, ValueError) as exc:
            affinity = f"not permitted ({type(exc).__name__}: {exc})"
    scheduler = "not requested (SCHED_OTHER)"
    if rt_priority is not None:
        try:
            old_policy = os.sched_getscheduler(0)
            old_param = os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
            scheduler = f"SCHED_FIFO priority {rt_priority}"
        except (OSError, AttributeError) as exc:
            scheduler = (f"SCHED_FIFO not permitted ({type(exc).__name__}: {exc}); "
                         "running SCHED_OTHER")
    gc_text = "running"
    if pause_gc:
        gc.collect()
        was_enabled = gc.isenabled()
        gc.disable()
        if was_enabled:
            undo.append(gc.enable)
        gc_text = "paused during the loop"

    slack, undo_slack = set_timer_slack()
    undo.append(undo_slack)
    cpu_latency = "not requested"
    if hold_cpu_latency:
        cpu_latency, release = hold_cpu_wake_latency()
        undo.append(release)

    def restore() -> None:
        for fn in reversed(undo):
            try:
                fn()
            except OSError:
                pass

    return RealTimeSetup(affinity, scheduler, gc_text, slack, cpu_latency), restore
