"""Benchmark: the real-time factor of the full emulated stack, and where the time goes.

Runs the paper's single-support scenario (host, FX2 framing with CRC, parallel
bus, six joint units and the sensor unit, the plant) on the virtual clock:

* ``--repeat`` plain runs: the real-time factor (simulated s / wall s), range
  and median; alternately with them as many runs with the gateway's turn at every
  microframe (``every_microframe=True``, the reference of the sparse turns), for
  the ratio, on CPU time;
* one **instrumented** run for the breakdown: each component's entry points
  are wrapped by a timer (``time.perf_counter``; no profiler), each counting
  its *own* time (a nested entry point's time goes to the nested component),
  reported as wall ms per simulated second. The timers' own cost is measured
  (an empty timed call) and reported on its own line, so the components and
  the rest add up to the instrumented run's wall time.

    .venv/bin/python bench/bench_closed_loop.py [--scenario FILE] [--repeat N]

``--perf-control FIFO``: only plain runs (``--repeat`` of them, built first) between
``enable`` and ``disable`` written to FIFO, Linux ``perf``'s control FIFO
(``bench_robot_side.py``'s module doc has the commands).

Last line: ``closed-loop real-time factor: X`` (the median of the plain runs,
simulated s after the release per wall s; a run's wall time includes computing
its recording's deferred signals, :func:`run`). The lines before give the same on
the process's CPU time, which a shared machine's other load disturbs less.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hil_tests.spec import PERIOD_NS
from hil_tests.testbench import BenchSpec, Testbench


def build(scenario: str | None, record: bool = True,
          every_microframe: bool = False) -> Testbench:
    if scenario is None:
        return Testbench(BenchSpec(), record=record, every_microframe=every_microframe)
    from hil_tests.scenario import load_scenario
    from hil_tests.spec import spec_from_scenario

    sc = load_scenario(scenario)
    return Testbench(spec_from_scenario(sc), scenario=sc, record=record,
                     every_microframe=every_microframe)


HOST = "host: controller (observer, eq. 3, delta-p)"
LINK = "link framing: host end + FX2 USB/8051 (CRC)"
GATEWAY = "gateway + parallel bus word cycles (DPRAM)"
CORE = "robot core: joint-unit ISRs + plant (spans)"
UNITS = "joint-unit ISRs (6 units; per-event path)"
SENSOR = "sensor-unit ISR"
PLANT = "plant: RK4, valve delay line (advance_to)"
PINS = "plant pins, valve commands, sensor values"
RECORD = "recording (signals, rows)"
KERNELS = "compiled kernels (numba calls, dispatch included)"
#: The breakdown's order.
ORDER = (HOST, LINK, GATEWAY, CORE, UNITS, SENSOR, PLANT, PINS, RECORD)
#: The packages whose modules' compiled kernels :func:`instrumented` times.
PACKAGES = ("bus", "firmware_py", "hil_tests", "host_pc", "lucy_hil", "plant")


def _entry_points() -> list[tuple[Any, str, str]]:
    """``(class, method, component)`` of every entry point the breakdown times
    (those a class does not have are skipped: another plant, host or link)."""
    from bus import fx2, gateway, link
    from firmware_py import joint_unit, sensor_unit
    from hil_tests import core, recorder, recording
    from host_pc import cycle, walking_control
    from plant import plant, walking

    out: list[tuple[Any, str, str]] = []
    for host_cls in (cycle.HostController, walking_control.WalkingController):
        out += [(host_cls, m, HOST) for m in ("step_image", "step", "pending_config")]
    out += [(link.Link, m, LINK) for m in ("send", "send_image", "recv_latest",
                                            "recv_latest_image", "recv")]
    out += [(fx2.Fx2Gateway, "microframe", LINK), (fx2.Fx2Gateway, "_process", LINK),
            (gateway.RobotGateway, "poll", LINK),
            (gateway.GatewayCore, "handle", GATEWAY), (gateway.GatewayCore, "serve", GATEWAY),
            (gateway.GatewayCore, "serve_image", GATEWAY),
            (core.RobotCore, "_run", CORE), (joint_unit.JointUnit, "isr", UNITS),
            (sensor_unit.SensorUnit, "isr", SENSOR)]
    for plant_cls in (plant.LucyPlant, walking.WalkingPlant):
        cls: Any = plant_cls
        out += [(cls, "advance_to", PLANT)]
        out += [(cls, m, PINS) for m in ("joint_pins", "sensor_pins", "command_valves",
                                         "foot_forces", "sensor_values")]
        out += [(cls, "signals", RECORD)]
    out += [(recording.RunRecording, "row", RECORD), (recording.HostSignals, "__call__", RECORD),
            (recording.HostSignals, "measured", RECORD),
            (recording.UnitSignals, "__call__", RECORD), (recorder.Recorder, "flush", RECORD)]
    return out


def run(tb: Testbench) -> float:
    """Run the bench and compute its recording's deferred signals (what reading the
    rows does, :meth:`hil_tests.recorder.Recorder.flush`); that wall time added to
    ``tb.wall_s``, the total returned, s."""
    tb.run()
    t0 = time.perf_counter()
    if tb.recording is not None:
        tb.recording.recorder.flush()
    return tb.wall_s + time.perf_counter() - t0


class Meter:
    """Own (exclusive) wall time and calls per component, on ``clock`` (s)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock
        self.own: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[float] = [0.0]  # per open timed call: its children's time

    def wrap(self, label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        clock = self.clock
        stack = self._stack
        own = self.own
        calls = self.calls
        own.setdefault(label, 0.0)
        calls.setdefault(label, 0)

        def timed(*args: Any, **kwargs: Any) -> Any:
            stack.append(0.0)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - t0
                children = stack.pop()
                own[label] += dt - children
                stack[-1] += dt
                calls[label] += 1

        return timed


def _kernels() -> list[tuple[Any, str]]:
    """``(module, name)`` of every compiled kernel (a numba dispatcher) a module of
    :data:`PACKAGES` binds at its top level: those Python calls (a kernel calling
    another inside compiled code is not a Python call and is not seen)."""
    import sys

    from numba.core.registry import CPUDispatcher

    return [(mod, name) for mod_name, mod in list(sys.modules.items())
            if mod is not None and mod_name.split(".")[0] in PACKAGES
            for name, obj in list(vars(mod).items()) if isinstance(obj, CPUDispatcher)]


@contextmanager
def instrumented(meter: Meter, kernels: bool = False) -> Iterator[None]:
    """Every entry point of :func:`_entry_points` timed by ``meter`` (the classes
    patched for the duration; benches built inside bind the timed methods).
    ``kernels``: instead, every compiled kernel called from Python (:func:`_kernels`,
    under :data:`KERNELS`; the modules patched)."""
    saved: list[tuple[Any, str, Any]] = []
    for owner, name, label in (((mod, name, KERNELS) for mod, name in _kernels()) if kernels
                               else _entry_points()):
        fn = owner.__dict__.get(name)
        if fn is None:
            continue
        saved.append((owner, name, fn))
        setattr(owner, name, meter.wrap(label, fn))
    try:
        yield
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


def kernel_time_s(run: Callable[[], Any]) -> tuple[float, int]:
    """``run()`` with every compiled kernel called from Python timed
    (:func:`instrumented` ``kernels=True``): their own wall time (their dispatch
    included; the timer's own share of each timed call, measured on an empty function,
    taken off), s, and the calls. Wall time: the thread's CPU clock is a system call
    on a VM, whose cost and disturbance (a microsecond, caches and predictors) would
    swamp a kernel's."""
    meter = Meter()
    with instrumented(meter, kernels=True):
        run()
    calls = meter.calls.get(KERNELS, 0)
    return max(0.0, meter.own.get(KERNELS, 0.0) - calls * timer_window_s()), calls


def timer_window_s(clock: Callable[[], float] = time.perf_counter, n: int = 200_000) -> float:
    """The part of a timed call's cost that falls inside its own timing on ``clock``
    (an empty function's own time per call), s."""
    meter = Meter(clock)
    timed = meter.wrap("x", lambda: None)
    for _ in range(n):
        timed()
    return meter.own["x"] / n


def print_kernel_floor(own_s: float, calls: int, sim_s: float, periods: int) -> None:
    """:func:`kernel_time_s`' figures: the compiled kernels' share with their dispatch
    (numba's typing, unboxing and boxing of each call's arguments and results)."""
    print(f"compiled kernels with their dispatch, each Python call to one timed (in a run "
          f"of their own; the timing disturbs what follows it: an upper bound): "
          f"{own_s / sim_s * 1e3:.1f} ms per simulated s, {calls / periods:.1f} calls per "
          f"host period")


def python_calls(run: Callable[[], Any]) -> tuple[int, int, dict[str, int]]:
    """``run()`` under :func:`sys.setprofile`: the Python function calls it made, the
    calls of built-in (C) functions, and the Python calls per top-level package (or
    file, outside the project). A count, not a time: the same on every machine for
    the same code and versions, the Python glue's size."""
    import sys
    from collections import Counter

    per: Counter[str] = Counter()
    c_calls = 0

    def profile(frame: Any, event: str, _arg: Any) -> None:
        nonlocal c_calls
        if event == "call":
            per[frame.f_code.co_filename] += 1
        elif event == "c_call":
            c_calls += 1

    sys.setprofile(profile)
    try:
        run()
    finally:
        sys.setprofile(None)
    root = str(Path(__file__).resolve().parents[1]) + "/"
    grouped: Counter[str] = Counter()
    for filename, n in per.items():
        if filename.startswith(root) and "/.venv/" not in filename:
            grouped[filename[len(root):].split("/")[0]] += n
        else:
            grouped["numpy" if "/numpy/" in filename else "numba" if "/numba/" in filename
                    else "other (standard library, ...)"] += n
    return sum(per.values()), c_calls, dict(grouped)


def print_python_calls(calls: tuple[int, int, dict[str, int]], periods: int) -> None:
    """:func:`python_calls`' figures per host period."""
    total, c_calls, per = calls
    print(f"Python function calls per host period: {total / periods:.1f} (and "
          f"{c_calls / periods:.1f} calls of built-in functions); by package: " + ", ".join(
              f"{name} {n / periods:.1f}" for name, n in sorted(per.items(),
                                                                key=lambda kv: -kv[1])))


def timer_cost_s(n: int = 200_000) -> float:
    """Wall time one timed call adds (a timed empty function against a plain one), s."""
    meter = Meter()

    def empty() -> None:
        return None

    timed = meter.wrap("x", empty)
    t0 = time.perf_counter()
    for _ in range(n):
        empty()
    plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(n):
        timed()
    return max(0.0, (time.perf_counter() - t0 - plain) / n)


def print_breakdown(meter: Meter, wall: float, sim_s: float, title: str) -> None:
    """Each component's own time (share of ``wall``, ms per simulated s, calls per
    simulated s), the timers' cost and the rest."""
    overhead = sum(meter.calls.values()) * timer_cost_s()
    print(f"{title}, own time of each component:")
    print(f"{'component':46s} {'share':>6s} {'ms per sim s':>12s} {'calls per sim s':>16s}")
    accounted = 0.0
    for label in ORDER:
        own = meter.own.get(label, 0.0)
        calls = meter.calls.get(label, 0)
        if calls == 0:
            continue  # not this run's (the paper's host or plant, or the walking ones)
        accounted += own
        print(f"{label:46s} {own / wall:6.1%} {own / sim_s * 1e3:12.1f} {calls / sim_s:16.0f}")
    print(f"{'timers (measured cost of a timed call)':46s} {overhead / wall:6.1%} "
          f"{overhead / sim_s * 1e3:12.1f}")
    rest = wall - accounted - overhead
    print(f"{'scheduler, wiring, probes (the rest)':46s} {rest / wall:6.1%} "
          f"{rest / sim_s * 1e3:12.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=None, help="scenario TOML (default: paper §5)")
    parser.add_argument("--repeat", type=int, default=3, help="plain runs (default 3)")
    parser.add_argument("--perf-control", metavar="FIFO", default=None,
                        help="only plain runs, between 'enable' and 'disable' written to FIFO "
                        "(perf record --control)")
    args = parser.parse_args()

    run(build(args.scenario))  # warm-up: compiled kernels loaded, caches filled
    if args.perf_control is not None:
        benches = [build(args.scenario) for _ in range(max(1, args.repeat))]
        with open(args.perf_control, "w") as ctl:
            ctl.write("enable\n")
            ctl.flush()
            wall = sum(run(tb) for tb in benches)
            ctl.write("disable\n")
        print(f"{len(benches)} runs in the window: real-time factor "
              f"{sum(tb.duration_ns for tb in benches) * 1e-9 / wall:.2f}")
        return
    factors, cpu_factors, every = [], [], []
    for _ in range(max(1, args.repeat)):
        tb = build(args.scenario)
        c0 = time.process_time()
        wall = run(tb)
        cpu = time.process_time() - c0
        factors.append(tb.duration_ns * 1e-9 / wall)
        cpu_factors.append(tb.duration_ns * 1e-9 / cpu)
        # alternately: the gateway's turn at every microframe, the idle ones too
        ref = build(args.scenario, every_microframe=True)
        c0 = time.process_time()
        run(ref)
        every.append(ref.duration_ns * 1e-9 / (time.process_time() - c0))
    sim_s = tb.duration_ns * 1e-9
    events = tb.sched.events_run
    steps = getattr(tb.plant, "steps", 0)
    bare = []
    for _ in range(max(1, args.repeat)):
        tb = build(args.scenario, record=False)
        c0 = time.process_time()
        tb.run()
        bare.append(sim_s / (time.process_time() - c0))

    meter = Meter()
    with instrumented(meter):
        tb = build(args.scenario)
        wall = run(tb)
    counted = build(args.scenario)
    calls = python_calls(lambda: run(counted))
    timed = build(args.scenario)
    kernels = kernel_time_s(lambda: run(timed))
    name = tb.scenario.name if tb.scenario is not None else "paper single support"
    print(f"{name}: {sim_s:.3f} s simulated, {events} scheduler events "
          f"({events / sim_s:.0f} per simulated s), {steps / sim_s:.0f} RK4 steps per "
          f"simulated s")
    print_breakdown(meter, wall, sim_s, f"breakdown from an instrumented run "
                    f"({wall:.2f} s wall, real-time factor {sim_s / wall:.2f} with "
                    f"the timers)")
    print_python_calls(calls, counted.duration_ns // PERIOD_NS)
    print_kernel_floor(*kernels, sim_s, counted.duration_ns // PERIOD_NS)
    lo, hi = min(factors), max(factors)
    print(f"plain runs: {len(factors)}, real-time factor {lo:.2f}..{hi:.2f} "
          f"(each {', '.join(f'{f:.2f}' for f in factors)})")
    print(f"on CPU time (this process's, the machine's other load left out): "
          f"{min(cpu_factors):.2f}..{max(cpu_factors):.2f}, median "
          f"{statistics.median(cpu_factors):.2f}")
    print(f"a turn at every microframe (every_microframe=True), alternately, on CPU time: "
          f"{min(every):.2f}..{max(every):.2f}, median {statistics.median(every):.2f}")
    print(f"without the recording (record=False), on CPU time: {min(bare):.2f}..{max(bare):.2f}"
          f", median {statistics.median(bare):.2f}")
    print(f"closed-loop real-time factor: {statistics.median(factors):.2f}")


if __name__ == "__main__":
    main()
