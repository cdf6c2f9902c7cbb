"""Benchmark: this tree against another commit, both running at the same time, one per core.

On a shared VM the same code runs up to 1.6x slower in one minute than in the
next, so two benchmarks run one after the other compare minutes, not code.
This runs a workload in this tree and in another (a commit, checked out in a
temporary ``git worktree``, or a folder) **at the same time**, each in its own
process: both see the same minute, and on a 2-core machine each has a core.
Several rounds; per round each side's runs, then the ratio of the best and of
the medians (the other tree's time over this tree's: above 1, this tree is
faster).

    .venv/bin/python bench/bench_same_time.py --against COMMIT [--workload robot_side]
        [--rounds 3] [--runs 6]

Workloads (CPU time of each run, in its own process):

* ``robot_side``: ``bench_robot_side.py``'s replay of recorded host frames (the
  robot side alone), ms per replay;
* ``closed_loop``: the paper scenario's whole stack with the recording
  (``bench_closed_loop.py``'s plain run), ms per run;
* ``walk_ground``: the same for ``hil_tests/scenarios/walk_ground.toml``;
* ``plant``: ``bench_plant.py``'s timed plant calls (1 s of single support, every
  muscle switching), ms per run;
* ``rk4``: the plant's RK4 alone, 20 000 steps (1 s) from its initial state with
  the valves closed, in one compiled call, ms per run.

Each tree is warmed first (its kernels compiled or loaded from its own caches; a
fresh worktree compiles, a minute or two). Last line: ``same-time ratio (other /
this), best runs: A..B; medians: C..D`` over the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Each workload: Python run in a tree's folder, printing a JSON list of CPU ms per run
#: (argv[1]: the number of runs; its first run, a warm-up, left out).
WORKLOADS = {
    "robot_side": """
import json, sys, time
sys.path.insert(0, "bench")
import bench_robot_side as b
from hil_tests.spec import BenchSpec
spec = BenchSpec()
frames, tb = b.record_host_frames(spec)
t_end = tb.sched.now_ns
out = []
for i in range(int(sys.argv[1]) + 1):
    cpu = b.Replay(spec, frames, t_end).run()[1]
    if i:
        out.append(cpu * 1e3)
print(json.dumps(out))
""",
    "closed_loop": """
import json, sys, time
from hil_tests.scenario import load_scenario
from hil_tests.spec import spec_from_scenario
from hil_tests.testbench import Testbench
sc = load_scenario("{scenario}")
out = []
for i in range(int(sys.argv[1]) + 1):
    tb = Testbench(spec_from_scenario(sc), scenario=sc, record=True)
    c0 = time.process_time()
    tb.run()
    tb.recording.recorder.flush()
    if i:
        out.append((time.process_time() - c0) * 1e3)
print(json.dumps(out))
""",
    "plant": """
import json, sys, time
sys.path.insert(0, "bench")
import bench_plant as b
out = []
for i in range(int(sys.argv[1]) + 1):
    cpu = b.run_plant(1.0)[2]
    if i:
        out.append(cpu * 1e3)
print(json.dumps(out))
""",
    "rk4": """
import json, sys, time
from plant.integrator import rk4_advance_packed
from plant.plant import LucyPlant
p = LucyPlant()
out = []
for i in range(int(sys.argv[1]) + 1):
    x = p.x.copy()
    c0 = time.process_time()
    rk4_advance_packed(x, 0, 20_000 * p._step_ns, p._packed, p._packed_c)
    if i:
        out.append((time.process_time() - c0) * 1e3)
print(json.dumps(out))
""",
}


def workload_source(name: str) -> str:
    if name == "walk_ground":
        return WORKLOADS["closed_loop"].replace("{scenario}", "walk_ground")
    return WORKLOADS[name].replace("{scenario}", "paper_single_support")


def _start(tree: Path, source: str, runs: int) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.Popen([sys.executable, "-c", source, str(runs)], cwd=tree, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen[str], tree: Path) -> list[float]:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"the workload failed in {tree}:\n{err[-2000:]}")
    return [float(v) for v in json.loads(out.strip().splitlines()[-1])]


def same_time(trees: tuple[Path, Path], source: str, runs: int) -> tuple[list[float], ...]:
    """Start the workload in both trees together; each side's CPU ms per run."""
    procs = [_start(t, source, runs) for t in trees]
    return tuple(_finish(p, t) for p, t in zip(procs, trees, strict=True))


def _worktree(commit: str, into: Path) -> Path:
    tree = into / "other"
    res = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree),
                          commit], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"cannot check out {commit!r}: {res.stderr.strip()}")
    return tree


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--against", required=True,
                        help="the other tree: a commit (checked out in a temporary git "
                             "worktree) or a folder holding one")
    parser.add_argument("--workload", choices=(*WORKLOADS, "walk_ground"),
                        default="robot_side")
    parser.add_argument("--rounds", type=int, default=3, help="rounds (default 3)")
    parser.add_argument("--runs", type=int, default=6, help="runs per side per round")
    args = parser.parse_args()
    if args.rounds < 1 or args.runs < 1:
        parser.error("--rounds and --runs must be at least 1")
    source = workload_source(args.workload)
    with tempfile.TemporaryDirectory(prefix="lucy-same-time-") as tmp:
        other = Path(args.against)
        made = not other.is_dir()
        if made:
            other = _worktree(args.against, Path(tmp))
        try:
            trees = (ROOT, other.resolve())
            print(f"this tree: {trees[0]}; the other: {trees[1]} ({args.against}); "
                  f"workload {args.workload}, CPU ms per run", flush=True)
            same_time(trees, source, 1)  # warm-up: each tree's kernels compiled or loaded
            best, medians = [], []
            for r in range(1, args.rounds + 1):
                mine, theirs = same_time(trees, source, args.runs)
                best.append(min(theirs) / min(mine))
                medians.append(statistics.median(theirs) / statistics.median(mine))
                print(f"round {r}: this {', '.join(f'{v:.1f}' for v in mine)} | other "
                      f"{', '.join(f'{v:.1f}' for v in theirs)} | other / this: best "
                      f"{best[-1]:.3f}, medians {medians[-1]:.3f}", flush=True)
        finally:
            if made:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(other)], capture_output=True)
    print(f"same-time ratio (other / this), best runs: {min(best):.3f}..{max(best):.3f}; "
          f"medians: {min(medians):.3f}..{max(medians):.3f}")


if __name__ == "__main__":
    main()
