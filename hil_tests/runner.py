"""Run a scenario end to end: testbench, faults, recording, summary, log, plots.

:func:`run_scenario` is what ``lucy-hil run`` and the scenario tests call. It
builds the :class:`~hil_tests.testbench.Testbench` from a validated
:class:`~hil_tests.scenario.Scenario` (:func:`build_bench`: its faults
scheduled), runs it, and :func:`bench_result` turns what the bench recorded
(:class:`~hil_tests.recording.RunRecording`) into the summary and, given an
output folder, writes ``summary.json``, the MCAP run log and the paper's figures
there (``Testbench.save`` is the same for scripts). Everything that enters the
recording and the log comes from the virtual clock, so the same scenario and
seed give the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hil_tests.results import (
    CANDUMP_NAME,
    RunResult,
    bench_result,
    host_link_figures,
    link_figures,
    unit_figures,
)
from hil_tests.scenario import Scenario
from hil_tests.spec import spec_from_scenario
from hil_tests.testbench import Testbench
from host_pc.errors import GaitInfeasibleError

__all__ = ["CANDUMP_NAME", "PROGRESS_CHUNK_NS", "RunResult", "bench_result", "build_bench",
           "host_link_figures", "link_figures", "run_scenario", "unit_figures"]

#: Progress is reported every this much virtual time.
PROGRESS_CHUNK_NS = 10_000_000


def build_bench(scenario: Scenario, controller: str | None = None, *,
                compiled_core: bool = True, every_microframe: bool = False) -> Testbench:
    """The testbench of a scenario, its faults scheduled (a gait it cannot plan is a
    ScenarioError); ``controller``: the command line's ``--controller``;
    ``compiled_core`` and ``every_microframe``: :class:`hil_tests.testbench.Testbench`'s
    (the references of the faster paths, the same bytes)."""
    try:
        bench = Testbench(spec_from_scenario(scenario, controller), scenario=scenario,
                          compiled_core=compiled_core, every_microframe=every_microframe)
    except GaitInfeasibleError as exc:
        raise scenario.gait_error(exc) from None
    if scenario.duration_ns is None:
        scenario.check_timing(bench.duration_ns)
    for fault in scenario.timed_faults():
        bench.apply(fault)
    return bench


def run_scenario(scenario: Scenario, out_dir: str | Path | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 plots: bool = True, controller: str | None = None,
                 setup: Callable[[Testbench], None] | None = None) -> RunResult:
    """Run ``scenario``; write summary, log and plots to ``out_dir`` when given.

    ``progress(t_ns, end_ns)`` is called every 10 ms of virtual time; ``controller``
    names the host's controller factory instead of the scenario's (host_pc.port);
    ``setup(bench)`` is called before the run starts (the command line attaches its
    python-can listeners and the live view there).
    """
    bench = build_bench(scenario, controller)
    try:
        if setup is not None:
            setup(bench)
        end = bench.duration_ns
        t = 0
        while t < end:
            t = min(t + PROGRESS_CHUNK_NS, end)
            bench.run_until(t)
            if progress is not None:
                progress(t, end)
    finally:
        bench.close()  # the link's medium; every figure stays readable
    return bench_result(bench, out_dir, plots)
