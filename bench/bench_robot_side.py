"""Benchmark: the robot side alone (what ``lucy-hil serve`` computes), driven by
recorded host frames.

1. One in-process paper run (:class:`hil_tests.testbench.Testbench` on
   ``emu://``) records every unit the host's link end writes (the FX2 OUT
   transfers, framed with their CRC) with its virtual time, and the plant's
   final state.
2. The robot side is rebuilt without a host: an
   :class:`hil_tests.robot.EmulatedRobot` (plant, six joint units, the sensor
   unit, the parallel bus) behind the ``emu://`` pair's FX2 gateway (its turns
   at the microframes with work, as the bench's), on its own
   scheduler; the recorded transfers are submitted to the USB channel at their
   times, the replies taken and dropped each host period, and the plant brought
   to each host period's instant as the bench's recording does (the same RK4
   steps). Only this replay is timed.

The replay must reproduce the in-process run's robot: the plant's state and
every unit's state at the end are compared bit for bit (printed; a mismatch
is an error, exit status 1). Each round replays three times, alternately: with the
robot core (the units and the plant in one compiled span, what serve runs)
and with an event per ISR (``compiled_core=False``), and with every FX2 IN
microframe a turn (``lazy_turns`` off), for the ratios.

    .venv/bin/python bench/bench_robot_side.py [--repeat N]

``--perf-control FIFO``: only replays (``--repeat`` of them, built first), with
``enable`` written to FIFO before them and ``disable`` after: Linux ``perf``'s
control FIFO, so a profile holds the replays alone (not the recording, the replays'
construction or the other variants)::

    mkfifo /tmp/ctl /tmp/ack
    perf record -F 4000 -D -1 --control fifo:/tmp/ctl,/tmp/ack -o /tmp/perf.data \
        .venv/bin/python bench/bench_robot_side.py --repeat 16 --perf-control /tmp/ctl
    perf report -i /tmp/perf.data --no-children --sort dso --stdio

(compiled code shows as ``[JIT]``, the interpreter as ``libpython``).

Last line: ``robot-side real-time factor: X`` (simulated s, start-up
included, per wall s; the median of the replays); the line before gives the
same on the process's CPU time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bus.gateway import SparseTurns
from bus.scheme import pair_link
from hil_tests.robot import EmulatedRobot
from hil_tests.scheduler import PRIO_HOST, Scheduler
from hil_tests.spec import PERIOD_NS, PREROLL_NS, BenchSpec, plan_trajectory
from hil_tests.testbench import Testbench

sys.path.insert(0, str(Path(__file__).parent))
from bench_closed_loop import (  # noqa: E402
    Meter,
    instrumented,
    kernel_time_s,
    print_breakdown,
    print_kernel_floor,
    print_python_calls,
    python_calls,
)

#: ``(t_ns, transfer)`` of every unit the host wrote, in order.
HostFrames = list[tuple[int, bytes]]


def record_host_frames(spec: BenchSpec) -> tuple[HostFrames, Testbench]:
    """Run ``spec`` in process; every unit the host's link end wrote, and the bench."""
    tb = Testbench(spec, record=False)
    frames: HostFrames = []
    write = tb.link._write_unit
    sched = tb.sched

    def recorded(unit: bytes) -> None:
        frames.append((sched.now_ns, bytes(unit)))
        write(unit)

    tb.link._write_unit = recorded
    tb.run()
    return frames, tb


class Replay:
    """The robot side of ``spec`` behind the ``emu://`` FX2 gateway, fed ``frames``."""

    def __init__(self, spec: BenchSpec, frames: HostFrames, t_end_ns: int,
                 compiled_core: bool = True, lazy_in: bool = True) -> None:
        self.sched = sched = Scheduler()
        self.t_end_ns = t_end_ns
        self.pair = pair_link("emu://", lambda: sched.now_ns)
        channel: Any = self.pair.link.channel  # type: ignore[attr-defined]
        gateway = self.pair.gateway
        assert isinstance(gateway, SparseTurns)  # emu://'s FX2
        self.robot = EmulatedRobot(spec, sched, plan_trajectory(spec).sample(0),
                                   self.pair.poll, t_release_ns=PREROLL_NS,
                                   compiled_core=compiled_core, sparse=gateway)
        if not lazy_in:  # every FX2 IN microframe a turn (bus.fx2.Fx2Gateway.lazy_turns)
            gateway.lazy_turns(None)
        self.replies = 0
        def submit(unit: bytes) -> Callable[[int], None]:
            return lambda _t: channel.host_submit(unit)

        for t, unit in frames:
            sched.at(t, submit(unit), PRIO_HOST)
        plant = self.robot.plant
        take = channel.host_take

        def period(t: int) -> None:  # the host's turn: its replies taken, the plant probed
            while take() is not None:
                self.replies += 1
            plant.advance_to(t)

        sched.every(PREROLL_NS, PERIOD_NS, period, PRIO_HOST)

    def run(self) -> tuple[float, float]:
        """Run to the end; the wall and CPU time it took, s."""
        t0, c0 = time.perf_counter(), time.process_time()
        self.sched.run_until(self.t_end_ns)
        self.robot.plant.advance_to(self.t_end_ns)
        return time.perf_counter() - t0, time.process_time() - c0


def same_robot(a: EmulatedRobot, b: EmulatedRobot) -> list[str]:
    """What differs between two robots' states (empty: bit-identical)."""
    out = []
    if not np.array_equal(a.plant.x, b.plant.x):  # type: ignore[attr-defined]
        out.append("plant state")
    for k, (ua, ub) in enumerate(zip(a.all_units, b.all_units, strict=True)):
        if not np.array_equal(ua._s, ub._s) or not np.array_equal(ua.dpram.mem, ub.dpram.mem):
            out.append(f"unit {k}")
    return out


def rk4_floor_s(plant: Any, steps: int) -> float:
    """CPU time ``steps`` of the plant's compiled RK4 take on their own, from its
    state now, in one call on its 50 us grid (no Python, no splits), s: the floor
    the plant's arithmetic sets (the LucyPlant's internals; None for another)."""
    x = plant.x.copy()
    t = plant.t_ns - plant.t_ns % plant._step_ns
    args = (plant._packed.copy(), plant._packed_c)  # the step, supply and valves inside
    plant._rk4(x.copy(), t, t + plant._step_ns, *args)  # compiled and loaded
    c0 = time.process_time()
    done = plant._rk4(x, t, t + steps * plant._step_ns, *args)
    return (time.process_time() - c0) * steps / done


def perf_window(spec: BenchSpec, frames: HostFrames, t_end: int, n: int, fifo: str) -> None:
    """``n`` replays (built first, one run before as a warm-up) between ``enable`` and
    ``disable`` written to ``fifo``: a profiler's window on the replays alone."""
    Replay(spec, frames, t_end).run()
    replays = [Replay(spec, frames, t_end) for _ in range(n)]
    with open(fifo, "w") as ctl:
        ctl.write("enable\n")
        ctl.flush()
        t0 = time.perf_counter()
        for replay in replays:
            replay.run()
        wall = time.perf_counter() - t0
        ctl.write("disable\n")
    print(f"{n} replays in the window: real-time factor {n * t_end * 1e-9 / wall:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3, help="timed replays (default 3)")
    parser.add_argument("--perf-control", metavar="FIFO", default=None,
                        help="only replays, between 'enable' and 'disable' written to FIFO "
                        "(perf record --control; module doc)")
    args = parser.parse_args()

    spec = BenchSpec()
    frames, tb = record_host_frames(spec)
    t_end = tb.sched.now_ns
    if args.perf_control is not None:
        perf_window(spec, frames, t_end, max(1, args.repeat), args.perf_control)
        return
    sim_s = t_end * 1e-9
    print(f"recorded {len(frames)} host transfers over {sim_s:.3f} s simulated "
          f"(in-process run: {tb.wall_s:.2f} s wall, real-time factor "
          f"{tb.duration_ns * 1e-9 / tb.wall_s:.2f})")
    Replay(spec, frames, t_end).run()  # warm-ups
    Replay(spec, frames, t_end, compiled_core=False).run()
    factors, cpu_factors, per_event, eager_in = [], [], [], []
    variants = {"core": (True, True), "an event per ISR": (False, True),
                "every IN turn run": (True, False)}
    for _ in range(max(1, args.repeat)):
        # alternately: the robot core (units and plant in one compiled span), an event
        # per ISR (the per-event path), and the core with every FX2 IN microframe a turn
        # (for the ratios); all must give the same robot
        for name, (core, lazy) in variants.items():
            replay = Replay(spec, frames, t_end, compiled_core=core, lazy_in=lazy)
            wall, cpu = replay.run()
            differs = same_robot(tb.robot, replay.robot)
            if differs:
                print(f"replay ({name}) differs from the in-process run: {', '.join(differs)}")
                sys.exit(1)
            if name == "core":
                factors.append(sim_s / wall)
                cpu_factors.append(sim_s / cpu)
                events = replay.sched.events_run
            elif name == "an event per ISR":
                per_event.append(sim_s / cpu)
                events_per_isr = replay.sched.events_run
            else:
                eager_in.append(sim_s / cpu)
                events_eager_in = replay.sched.events_run
    print(f"replay: {events} scheduler events ({events_per_isr} with an event per ISR, "
          f"{events_eager_in} with every IN turn run), {replay.replies} replies; plant and "
          f"every unit bit-identical to the in-process run in each")
    print(f"an event per ISR instead of the core (compiled_core=False), alternately, on CPU "
          f"time: {min(per_event):.2f}..{max(per_event):.2f}, median "
          f"{statistics.median(per_event):.2f}")
    gain = statistics.median(cpu_factors) / statistics.median(eager_in)
    print(f"every FX2 IN microframe a turn (lazy_turns off), alternately, on CPU time: "
          f"{min(eager_in):.2f}..{max(eager_in):.2f}, median {statistics.median(eager_in):.2f}"
          f"; the core's median over it {gain:.3f}, best over best "
          f"{max(cpu_factors) / max(eager_in):.3f}")
    replay = Replay(spec, frames, t_end)
    replay.run()
    steps = replay.robot.plant.steps  # type: ignore[attr-defined]
    floor = rk4_floor_s(replay.robot.plant, steps)
    grid = t_end // replay.robot.plant._step_ns  # type: ignore[attr-defined]
    print(f"the plant's RK4 alone, on CPU time: {floor / sim_s * 1e3:.0f} ms per simulated s "
          f"for this run's {steps / sim_s:.0f} steps per s (at most {sim_s / floor:.1f}x real "
          f"time; the steps beyond the grid's end early at a valve change); on the 50 us "
          f"grid alone ({grid / sim_s:.0f} steps per s, no valve change off the grid): "
          f"{floor * grid / steps / sim_s * 1e3:.0f} ms (at most "
          f"{sim_s * steps / (floor * grid):.1f}x)")
    meter = Meter()
    with instrumented(meter):
        replay = Replay(spec, frames, t_end)
        wall, _cpu = replay.run()
    print_breakdown(meter, wall, sim_s, f"breakdown from an instrumented replay ({wall:.2f} s "
                    f"wall, real-time factor {sim_s / wall:.2f} with the timers)")
    periods = (t_end - PREROLL_NS) // PERIOD_NS
    print_python_calls(python_calls(Replay(spec, frames, t_end).run), periods)
    print_kernel_floor(*kernel_time_s(Replay(spec, frames, t_end).run), sim_s, periods)
    print(f"replays: {len(factors)}, real-time factor {min(factors):.2f}..{max(factors):.2f} "
          f"(each {', '.join(f'{f:.2f}' for f in factors)})")
    print(f"on CPU time (this process's, the machine's other load left out): "
          f"{min(cpu_factors):.2f}..{max(cpu_factors):.2f}, median "
          f"{statistics.median(cpu_factors):.2f}")
    print(f"robot-side real-time factor: {statistics.median(factors):.2f}")


if __name__ == "__main__":
    main()
