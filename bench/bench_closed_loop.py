"""Benchmark: the real-time factor of the full emulated stack, and where the time goes.

Runs the paper's single-support scenario (host, FX2 framing with CRC, parallel
bus, six joint units and the sensor unit, the plant) on the virtual clock,
twice: once plain (the real-time factor), once under cProfile for the
breakdown by component (cumulative time of each component's entry point; the
profiler slows everything, so read the shares, not the absolute figures).

    .venv/bin/python bench/bench_closed_loop.py [--scenario FILE]

Last line: ``closed-loop real-time factor: X``.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

from hil_tests.testbench import BenchSpec, Testbench


def build(scenario: str | None) -> Testbench:
    if scenario is None:
        return Testbench(BenchSpec())
    from hil_tests.scenario import load_scenario
    from hil_tests.spec import spec_from_scenario

    sc = load_scenario(scenario)
    return Testbench(spec_from_scenario(sc), scenario=sc)


#: (label, module file suffix, function name) of the entry points the breakdown reports.
COMPONENTS = (
    ("plant: RK4, valves (LucyPlant.advance_to)", "plant/plant.py", "advance_to"),
    ("plant sensor values (ground force, ZMP)", "plant/plant.py", "sensor_values"),
    ("joint-unit ISRs (6 units)", "firmware_py/joint_unit.py", "isr"),
    ("sensor-unit ISR", "firmware_py/sensor_unit.py", "isr"),
    ("FX2 microframes, gateway, parallel bus", "bus/fx2.py", "microframe"),
    ("host cycle: computed torque, delta-p", "host_pc/cycle.py", "step"),
    ("walking host: roles, touch-down, eq. 3, delta-p", "host_pc/walking_control.py", "control"),
    ("walking plant: sensor pins, feet forces", "plant/walking.py", "sensor_pins"),
    ("walking plant: the feet's forces", "plant/walking.py", "foot_forces"),
    ("host link send: framing, CRC", "bus/link.py", "send"),
    ("host link receive: CRC, decode", "bus/link.py", "recv_latest"),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=None, help="scenario TOML (default: paper §5)")
    args = parser.parse_args()

    tb = build(args.scenario)
    tb.run()
    sim_s = tb.duration_ns * 1e-9
    rtf = sim_s / tb.wall_s

    tb = build(args.scenario)
    profile = cProfile.Profile()
    profile.enable()
    tb.run()
    profile.disable()
    wall = tb.wall_s
    stats = pstats.Stats(profile).stats  # type: ignore[attr-defined]
    name = tb.scenario.name if tb.scenario is not None else "paper single support"
    print(f"{name}: {sim_s:.3f} s simulated, {tb.sched.events_run} events; "
          f"breakdown from a profiled run ({wall:.2f} s wall with the profiler)")
    print(f"{'component':48s} {'share':>6s}  wall per simulated s")
    accounted = 0.0
    for label, path, func in COMPONENTS:
        cum = sum(v[3] for (file, _line, name), v in stats.items()
                  if file.endswith(path) and name == func)
        accounted += cum
        if cum == 0.0:
            continue  # not this run's (the paper's host or plant, or the walking ones)
        print(f"{label:48s} {cum / wall:6.1%}  {cum / sim_s * 1e3:7.1f} ms")
    rest = wall - accounted
    print(f"{'scheduler, wiring, probes, recording':48s} {rest / wall:6.1%}  "
          f"{rest / sim_s * 1e3:7.1f} ms")
    print(f"closed-loop real-time factor: {rtf:.2f}")


if __name__ == "__main__":
    main()
