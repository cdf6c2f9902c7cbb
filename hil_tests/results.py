"""What a run produced: the summary, the recorded arrays and the files, from a bench.

:func:`bench_result` turns what a :class:`~hil_tests.testbench.Testbench`
recorded into the summary (with its scenario's criteria) and, given a folder,
writes ``summary.json``, the MCAP run log, the CAN trace and the figures
(:meth:`Testbench.save`, :func:`hil_tests.runner.run_scenario`).
:func:`host_link_figures` are the link counters every run has (the host over a
link, :mod:`hil_tests.host_run`, uses them too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bus.stats import LinkStats
from hil_tests.recorder import FAULT_EVENT, Recorder, RunEvent
from hil_tests.runlog import begin_output, end_output, write_candump, write_run_log
from hil_tests.summary import build_summary, write_summary
from lucy_hil.errors import ParameterError

if TYPE_CHECKING:
    from hil_tests.testbench import Testbench

#: The CAN trace of a run over ``can://`` (candump log format, virtual time).
CANDUMP_NAME = "bus.candump"


@dataclass
class RunResult:
    """What a run produced."""

    summary: dict[str, Any]
    arrays: dict[str, np.ndarray]
    bench: Testbench
    recorder: Recorder
    files: list[Path]

    @property
    def passed(self) -> bool:
        return bool(self.summary["passed"])


def host_link_figures(st: LinkStats, host_stats: Any) -> dict[str, int]:
    """The summary's link statistics the host side can count (every run has them)."""
    return {
        "frames_sent": st.frames_sent, "frames_received": st.frames_received,
        "crc_errors": st.crc_errors, "decode_errors": st.decode_errors,
        "sequence_gaps": st.sequence_gaps,
        "stale_periods": int(sum(host_stats.stale_counts)),
        "periods_without_telemetry": host_stats.periods_without_telemetry,
        "wire_frames_sent": st.wire_frames_sent,
        "wire_frames_received": st.wire_frames_received,
    }


def link_figures(bench: Testbench) -> dict[str, int | float]:
    """The summary's link statistics, the same keys on every link: the host side's
    counters (:func:`host_link_figures`) plus the robot gateway's (CRC and decode
    errors, sequence gaps, frames dropped), the medium's (units lost or corrupted by
    a fault; ``emu://`` adds the USB counters) and the parallel bus's."""
    gw = bench.gateway.stats
    out: dict[str, int | float] = {**host_link_figures(bench.link.stats, bench.host.stats)}
    out["crc_errors"] += gw.crc_errors
    out["decode_errors"] += gw.decode_errors
    out["sequence_gaps"] += gw.sequence_gaps
    medium = bench.pair.figures()
    return {
        "frames_sent": out["frames_sent"], "frames_received": out["frames_received"],
        "crc_errors": out["crc_errors"], "decode_errors": out["decode_errors"],
        "sequence_gaps": out["sequence_gaps"], "stale_periods": out["stale_periods"],
        "deadline_misses": bench.host_missed,
        "periods_without_telemetry": out["periods_without_telemetry"],
        "wire_frames_sent": out["wire_frames_sent"],
        "wire_frames_received": out["wire_frames_received"],
        "lost_units": medium.pop("lost_units"),
        "corrupted_packets": medium.pop("corrupted_packets"),
        "bus_errors": bench.bus.stats.bus_errors,
        "robot_dropped_frames": gw.dropped,
        **medium,
    }


def unit_figures(bench: Testbench) -> dict[str, dict[str, int | float]]:
    out: dict[str, dict[str, int | float]] = {}
    names = [*bench.plant.joint_names, "sensor"]
    for name, unit in zip(names, bench.robot.all_units, strict=True):
        s = unit.stats()
        out[name] = {"cpu_load": s.cpu_load_mean, "cpu_load_max": s.cpu_load_max,
                     "overruns": s.overruns, "stale_periods": s.stale_periods,
                     "resets": s.resets - 1, "isr_count": s.isr_count}
    return out


def bench_result(bench: Testbench, out_dir: str | Path | None = None,
                 plots: bool = True) -> RunResult:
    """What ``bench`` recorded, as a :class:`RunResult` (summary with the scenario's
    criteria); with ``out_dir``: summary.json, run.mcap, bus.candump on CAN, figures,
    the folder marked in progress until all are written (:func:`~hil_tests.runlog.begin_output`)."""
    scenario = bench.scenario
    if scenario is None:
        raise ParameterError("this bench was built from a BenchSpec, not a scenario: build it "
                             "with hil_tests.runner.build_bench(scenario) (or the bench "
                             "fixture) to summarise or save it")
    if bench.recording is None:
        raise ParameterError("this bench records nothing (Testbench(..., record=False))")
    recorder = bench.recording.recorder
    events = [*recorder.events, *(RunEvent(t_ev, FAULT_EVENT, "testbench", {"text": text})
                                  for t_ev, text in bench.events
                                  if t_ev >= 0 and text != "release")]
    arrays = recorder.as_arrays()
    end = bench.t_ns
    files: list[Path] = []
    sha = ""
    extra: dict[str, Any] = {"link_url": bench.spec.link_url, "link_kind": bench.pair.kind}
    trace = bench.medium.trace
    if out_dir is not None:
        out = Path(out_dir)
        begin_output(out, f"lucy-hil run {scenario.name} (seed {scenario.seed})")
        log_path = out / "run.mcap"
        sha = write_run_log(log_path, arrays, scenario.joint_names, events=events,
                            metadata={"scenario": scenario.name, "seed": str(scenario.seed)})
        files.append(log_path)
        if trace is not None:
            trace_path = out / CANDUMP_NAME
            extra["candump_sha256"] = write_candump(trace_path, trace,
                                                    bench.medium.trace_name or "can0")
            files.append(trace_path)
    summary = build_summary(
        arrays, scenario, sim_time_ns=end, wall_time_s=bench.wall_s,
        link_stats=link_figures(bench), unit_stats=unit_figures(bench), log_sha256=sha,
        events=events,
        host_stats={"saturations": int(sum(bench.host.stats.saturation_counts)),
                    "compute_ns_max": bench.host.stats.compute_ns_max},
        extra={"planned_single_support_time_s": getattr(bench.trajectory, "duration_s", None),
               **extra},
        body=bench.spec.plant.body)
    if out_dir is not None:
        from hil_tests.plots import plot_run

        out = Path(out_dir)
        write_summary(out / "summary.json", summary)
        files.append(out / "summary.json")
        if plots:
            files += plot_run(arrays, scenario.configuration, out, title=scenario.name)
        end_output(out, files)
    return RunResult(summary, arrays, bench, recorder, files)
