"""Benchmark: how long serve's periods take on the stand while its log writer works.

Builds the robot ``lucy-hil serve`` serves (:class:`hil_tests.serve.ServedRobot`, the
paper scenario, on its stand, no host) with its streamed run log
(:class:`hil_tests.logstream.LogStream`, not held: the writer encodes every block as
it comes, as it does between hosts), runs ``--periods`` host periods of its events as
fast as it can (no wall clock: each period's work back to back) and times each
period. ``--no-log`` runs the same without the log writer. On a machine where a
process kept busy on one core stalls the others, the writer's encoding shows as
periods of milliseconds in *this* process, although the writer runs in another one,
in the idle class: what made serve hold its log while a host is served
(docs/testbench.md, "Serving the emulated robot").

    .venv/bin/python bench/bench_stand_stalls.py [--periods 4000] [--no-log]

The line before the last gives the periods whose row completes a block of the log
(every 500th: its signals computed, the next buffer made, the block queued).
Last line: ``periods over 2 ms: K of N; longest X ms; p50 Y us; p99 Z us``.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil_tests.logstream import LogStream  # noqa: E402
from hil_tests.pytest_plugin import SCENARIOS  # noqa: E402
from hil_tests.robot import PERIOD_NS  # noqa: E402
from hil_tests.scenario import load_scenario  # noqa: E402
from hil_tests.serve import RECORDER_BLOCK_ROWS, ServedRobot  # noqa: E402

#: A period longer than this is a stall (the units' safe timeout is 10 ms).
STALL_NS = 2_000_000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--periods", type=int, default=4000, metavar="N",
                    help="host periods to run (default 4000: 2 s of robot time)")
    ap.add_argument("--no-log", action="store_true", help="without the log writer")
    args = ap.parse_args()
    if args.periods < 2:
        ap.error("--periods must be at least 2")
    scenario = load_scenario(SCENARIOS / "paper_single_support.toml")
    robot = ServedRobot(scenario, "serial://pty")
    out = Path(tempfile.mkdtemp(prefix="lucy-stand-stalls-"))
    try:
        if not args.no_log:
            robot._log = LogStream(out / "run.mcap", scenario.joint_names,
                                   groups=("units", "plant"), metadata={},
                                   scene=(robot.spec.plant.body, robot.spec.configuration),
                                   hold_bytes=0)
            robot._log.wait_ready()
        gc.collect()
        gc.freeze()  # as serve does before it serves
        took = []
        for k in range(1, args.periods + 1):
            t0 = time.perf_counter_ns()
            robot.sched.run_until(k * PERIOD_NS)
            took.append(time.perf_counter_ns() - t0)
        # the periods whose row completes a block of the log (its signals computed, the
        # next buffer made, the block queued for the writer), the first period's one-off
        # work left out
        block_ends = sorted(took[k - 1] for k in range(RECORDER_BLOCK_ROWS, len(took) + 1,
                                                       RECORDER_BLOCK_ROWS))
        took = took[1:]
        if robot._log is not None:  # the rest of the rows, as serve hands them at its end
            for buf, ts in robot.recording.recorder.take_full(partial=True):
                robot._log.rows(buf, ts)
            written = robot._log.close()
            print(f"log: {written['rows']} rows written by the writer")
    finally:
        robot.port.close()
    stalls = sorted((t for t in took if t > STALL_NS), reverse=True)
    ordered = sorted(took)
    n = len(ordered)
    print(f"log writer: {'none' if args.no_log else 'encoding as the rows come'}; "
          f"stalls (ms): {', '.join(f'{t / 1e6:.1f}' for t in stalls[:12]) or 'none'}")
    if block_ends:
        print(f"periods that complete a block of {RECORDER_BLOCK_ROWS} rows: "
              f"{len(block_ends)}, p50 {block_ends[len(block_ends) // 2] / 1e3:.0f} us, "
              f"longest {block_ends[-1] / 1e3:.0f} us")
    print(f"periods over {STALL_NS / 1e6:g} ms: {len(stalls)} of {n}; longest "
          f"{ordered[-1] / 1e6:.1f} ms; p50 {ordered[n // 2] / 1e3:.1f} us; p99 "
          f"{ordered[n * 99 // 100] / 1e3:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
