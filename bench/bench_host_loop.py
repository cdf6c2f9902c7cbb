"""Benchmark: the host cycle paced by the wall clock at 2 kHz for 10 s.

Runs the full host stack of one period (telemetry -> alpha-beta observer ->
computed torque, eq. 3 -> delta-p, eq. 7 -> setpoints) inside
:class:`host_pc.realtime.RealTimeLoop` and prints the loop's figures:
deadline misses, skipped periods, wake-up latency (p50/p99/p99.9/max, like
cyclictest) and compute time, plus what the process was allowed (CPU
affinity, SCHED_FIFO).

What it runs against is printed first. By default that is an in-process
*mirror*: the telemetry of period k holds the joint angles of the setpoints
of period k-1 (a robot that tracks perfectly, with a fresh ISR tick each
period); it measures the host's own cost, not a link's. ``--link URL`` runs
over a ``bus`` link instead (``serial://``, ``can://``): that needs the
emulated robot served in another process at the other end (``lucy-hil
serve``); ``bench/bench_served_loop.py`` starts one and runs the full host
start-up and loop against it.

Usage: ``.venv/bin/python bench/bench_host_loop.py [--duration 10] [--cpu N]
[--priority 80] [--spin-us 60] [--link URL] [--json PATH]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from host_pc.cycle import HostConfig, HostController, JointSetpoint, JointTelemetry, Telemetry
from host_pc.gait import PM_SUSPENDED_PA, SUSPENDED_GAIT
from host_pc.realtime import SPIN_NS, RealTimeLoop
from host_pc.state import rad_to_counts
from host_pc.trajectory import GaitPlanner
from plant.params import PlantParams


class Mirror:
    """In-process stand-in for the robot: echoes the last theta_des as the angle."""

    def __init__(self, controller: HostController) -> None:
        self.controller = controller
        q0 = controller.trajectory.sample(0)[0]
        self.counts = rad_to_counts(controller.mechanics.joint_angles(q0)).tolist()
        self.tick = 0

    def __call__(self, period: int) -> None:
        self.tick += 1
        tm = Telemetry(tuple(JointTelemetry(c, 0, 0, 0, self.tick) for c in self.counts))
        setpoints: list[JointSetpoint] = self.controller.step(tm, period)[0]
        self.counts = [s.theta_des_counts for s in setpoints]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    cpus = sorted(os.sched_getaffinity(0))
    ap.add_argument("--cpu", type=int, default=cpus[-1], help=f"CPU to pin to (default {cpus[-1]})")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority, 0 = none")
    ap.add_argument("--spin-us", type=int, default=SPIN_NS // 1000,
                    help=f"spin before each deadline, us (default {SPIN_NS // 1000})")
    ap.add_argument("--link", default=None, help="bus link URL instead of the in-process mirror")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    estimated = PlantParams.default().with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)
    t0 = time.perf_counter()
    cycles = math.ceil(args.duration / (2 * SUSPENDED_GAIT.step_time_s)) + 1
    gait = GaitPlanner(estimated).suspended(SUSPENDED_GAIT, cycles=cycles)
    plan_s = time.perf_counter() - t0
    controller = HostController(gait, estimated, HostConfig(pm_pa=PM_SUSPENDED_PA))

    link = None
    work: Callable[[int], object]
    if args.link:
        from bus.link import open_link
        from host_pc.link_io import LinkCycle

        link = open_link(args.link)
        work = LinkCycle(controller, link)
        against = f"bus link {args.link} (the robot must be served at its other end)"
    else:
        work = Mirror(controller)
        against = ("in-process mirror robot (telemetry = last setpoint's theta_des, fresh "
                   "every period); no link, no robot process (bench_served_loop.py has one)")
    print(f"runs against: {against}")
    print(f"trajectory: suspended gait (§6), {cycles} cycles at "
          f"{SUSPENDED_GAIT.speed_m_per_s * 3.6:.1f} km/h, planned in {plan_s:.2f} s; "
          f"host model with the §4.3 errors; pm {PM_SUSPENDED_PA / 1e5:.1f} bar")

    loop = RealTimeLoop(period_ns=controller.config.period_ns, spin_ns=args.spin_us * 1000,
                        cpu=args.cpu, rt_priority=args.priority or None)
    try:
        report = loop.run(work, int(args.duration * 1e9))
    finally:
        if link is not None:
            link.close()
    print(report.summary())
    st = controller.stats
    print(f"host cycle: {st.cycles} periods, saturations per joint {st.saturation_counts}, "
          f"stale per joint {st.stale_counts}, link errors {st.link_errors}")
    if args.json:
        figures = {
            "runs_against": against, "period_ns": report.period_ns,
            "periods_run": report.periods_run, "deadline_misses": report.deadline_misses,
            "periods_skipped": report.periods_skipped,
            "latency_us": {p: report.latency_percentile_us(v) for p, v in
                           (("p50", 50), ("p99", 99), ("p99.9", 99.9), ("max", 100))},
            "compute_us": {p: report.compute_percentile_us(v) for p, v in
                           (("p50", 50), ("p99", 99), ("max", 100))},
            "affinity": report.setup.affinity, "scheduler": report.setup.scheduler,
        }
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
