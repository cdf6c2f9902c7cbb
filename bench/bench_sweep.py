"""Sweep engines: a 16-case sweep on 1 and on K local workers, and the Dask path's overhead.

    ./dev python bench/bench_sweep.py [--workers K] [--repeat R] [--cases N] [--no-dask]

Each repetition runs the same N-case sweep (the paper scenario with pm "auto",
host model's mass and inertia errors in a Latin hypercube of +-15 %) into fresh folders on 1 local
worker and on K, timed from the call to the last results file (worker start-up,
results.csv and the report included) and, apart, the cases alone (pool start-up
and the cases), and checks that both give byte-identical results.csv. Then, unless
--no-dask, the same sweep on a Dask LocalCluster of K workers (cluster start-up
timed apart), and the per-case overhead of each engine alone: N x 10 no-op cases
that return a summary-sized payload. The last line is
``sweep speed-up on K workers: X`` (the median over the repetitions).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from hil_tests.scenario import SCENARIO_DIR
from hil_tests.sweep import (
    CASE_JSON,
    CASES_DIR,
    ENGINES,
    RESULTS_CSV,
    SweepPlan,
    plan_sweep,
    run_sweep,
)

PAYLOAD_BYTES = 20_000  #: about one summary.json


def _plan(n: int) -> SweepPlan:
    # pm "auto": at the paper's 2 bar the planner refuses the cases whose model asks
    # the stance knee for more than its band gives (docs/sweeps.md, the worked study)
    return plan_sweep(SCENARIO_DIR / "paper_auto_pm.toml",
                      ["model_errors.mass=-0.15:0.15", "model_errors.inertia=-0.15:0.15"],
                      samples=n, seed=2005)


def _timed(plan: SweepPlan, out: Path, engine: str,
           workers: int) -> tuple[float, float, float, float, bytes]:
    """(whole sweep s, engine start-up s, running the cases s, the workers' CPU s per
    case, results.csv)."""
    t = time.perf_counter()
    result = run_sweep(plan, out, engine, workers=workers,
                       address="local" if engine == "dask" else None)
    wall = time.perf_counter() - t
    if result.invalid:
        raise SystemExit(f"{len(result.invalid)} cases invalid: {result.invalid[0].error}")
    cpu = statistics.mean(json.loads((out / CASES_DIR / c.id / CASE_JSON).read_text())
                          ["cpu_time_s"] for c in plan.cases)
    return wall, result.engine_start_s, result.run_s, cpu, (out / RESULTS_CSV).read_bytes()


def _echo(n: int) -> bytes:
    return bytes(n)


def _overhead(engine: str, workers: int, n: int) -> tuple[float, float]:
    """(start-up s, per no-op case s) of ``engine`` alone."""
    t0 = time.perf_counter()
    if engine == "dask":
        import logging

        import distributed

        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                           processes=True, host="127.0.0.1",
                                           dashboard_address=None, silence_logs=logging.ERROR)
        client = distributed.Client(cluster)
        client.gather(client.map(_echo, [PAYLOAD_BYTES] * workers, pure=False))  # warm
        t1 = time.perf_counter()
        for f in distributed.as_completed(client.map(_echo, [PAYLOAD_BYTES] * n, pure=False)):
            f.result()
        t2 = time.perf_counter()
        client.close()
        cluster.close()
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver"))
        list(pool.map(_echo, [PAYLOAD_BYTES] * workers))  # warm
        t1 = time.perf_counter()
        for f in as_completed([pool.submit(_echo, PAYLOAD_BYTES) for _ in range(n)]):
            f.result()
        t2 = time.perf_counter()
        pool.shutdown()
    return t1 - t0, (t2 - t1) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2, metavar="K")
    parser.add_argument("--repeat", type=int, default=3, metavar="R")
    parser.add_argument("--cases", type=int, default=16, metavar="N")
    parser.add_argument("--no-dask", action="store_true")
    args = parser.parse_args()
    k = args.workers
    plan = _plan(args.cases)
    print(f"{args.cases}-case sweep of {plan.name} ({', '.join(plan.keys)}), engines "
          f"{', '.join(ENGINES)}; {args.repeat} repetitions")
    ratios, case_ratios = [], []
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        for r in range(args.repeat):
            load = os.getloadavg()[0]
            w1, s1, c1, cpu1, csv1 = _timed(plan, Path(tmp) / f"one-{r}", "local", 1)
            wk, sk, ck, cpuk, csvk = _timed(plan, Path(tmp) / f"k-{r}", "local", k)
            assert csv1 == csvk, "results.csv differs between 1 and K workers"
            ratios.append(w1 / wk)
            case_ratios.append((s1 + c1) / (sk + ck))
            print(f"  run {r + 1}: 1 worker {w1:.1f} s ({c1 / args.cases:.2f} s/case), "
                  f"{k} workers {wk:.1f} s: x{w1 / wk:.2f} (the cases alone: {s1 + c1:.1f} s "
                  f"vs {sk + ck:.1f} s, x{case_ratios[-1]:.2f}; the rest, results and report: "
                  f"{w1 - s1 - c1:.1f} s); CPU per case {cpu1:.2f} s on 1, {cpuk:.2f} s on "
                  f"{k}; load average before {load:.1f}; results.csv identical")
        if not args.no_dask:
            wd, start_d, _, _, csvd = _timed(plan, Path(tmp) / "dask", "dask", k)
            same = "identical to" if csvd == csv1 else "DIFFERENT from"
            print(f"  Dask LocalCluster, {k} workers: {wd:.1f} s of which {start_d:.1f} s "
                  f"starting the cluster; results.csv {same} the local pool's")
            n = 10 * args.cases
            for engine in ("local", "dask"):
                start, per = _overhead(engine, k, n)
                print(f"  {engine} engine alone: start-up {start:.2f} s, {1e3 * per:.2f} ms per "
                      f"no-op case ({n} cases, {PAYLOAD_BYTES // 1000} kB back each)")
    print(f"speed-ups of the whole sweep: {', '.join(f'{x:.2f}' for x in ratios)}; of the "
          f"cases alone (pool start-up included): {', '.join(f'{x:.2f}' for x in case_ratios)}")
    print(f"sweep speed-up on {k} workers: {statistics.median(ratios):.2f}")


if __name__ == "__main__":
    main()
