"""Benchmark: host periods per wall-clock second (the host cycle alone, not paced).

Builds the testbench's default host (single support, the §5 gait, the §4.3
model errors, pm = 2 bar) and steps :meth:`host_pc.cycle.HostController.step`
as fast as it goes on telemetry prepared beforehand: the planned joint angles
quantised to counts, with a fresh tick every period, plus a slow offset so
the computed torque's feedback and the observer's correction work. Every
period of the tabulated trajectory runs once per repeat (a new controller
each repeat); the best repeat is reported, with the real-time factor at
2 kHz and the mean time of one period.

    .venv/bin/python bench/bench_host_cycle.py [--repeats N] [--periods N]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bus.regmap import N_JOINT_UNITS
from host_pc.cycle import HostConfig, HostController, JointTelemetry, Telemetry
from host_pc.gait import PM_SIMULATION_PA, GaitParameters
from host_pc.state import rad_to_counts
from host_pc.trajectory import GaitPlanner
from plant.params import PlantParams

_PERIOD_NS = 500_000


def _telemetry(host: HostController, n: int) -> list[Telemetry]:
    """Period k's telemetry: the plan's joint angles plus a 0.3 deg, 5 Hz wobble."""
    out = []
    for k in range(n):
        q = host.trajectory.sample(k)[0]
        wobble = 0.005 * math.sin(2 * math.pi * 5.0 * k * _PERIOD_NS * 1e-9)
        counts = rad_to_counts(host.mechanics.joint_angles(q) + wobble).tolist()
        out.append(Telemetry(tuple(JointTelemetry(c, 2000, 2000, 0, (k + 1) & 0xFFFF)
                                   for c in counts)))
    return out


def run(planner_params: PlantParams, periods: int | None) -> tuple[int, float]:
    """One repeat: returns (periods stepped, wall seconds inside step())."""
    plan = GaitPlanner(planner_params).single_support(GaitParameters())
    host = HostController(plan, planner_params, HostConfig(pm_pa=PM_SIMULATION_PA))
    n = periods if periods is not None else len(host.trajectory)
    telemetry = _telemetry(host, n)
    assert len(telemetry[0].joints) == N_JOINT_UNITS
    step = host.step
    perf = time.perf_counter
    start = perf()
    for k in range(n):
        step(telemetry[k], k)
    return n, perf() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--periods", type=int, default=None,
                    help="periods per repeat (default: the whole trajectory)")
    args = ap.parse_args()
    estimated = PlantParams.default().with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)
    run(estimated, 50)  # warm-up: numba kernels loaded, caches filled
    best: tuple[int, float] | None = None
    for _ in range(args.repeats):
        result = run(estimated, args.periods)
        if best is None or result[1] / result[0] < best[1] / best[0]:
            best = result
    assert best is not None
    n, wall = best
    rate = n / wall
    print(f"host periods: {n} in {wall:.4f} s wall (step() only), best of {args.repeats}")
    print(f"host periods per wall second: {rate:,.0f}  ({1e6 / rate:.1f} us per period)")
    print(f"host-only real-time factor at 2 kHz: {rate / 2000:.1f}x")


if __name__ == "__main__":
    main()
