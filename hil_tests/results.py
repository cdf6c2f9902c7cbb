"""What a run produced: the summary, the recorded arrays and the files, from a bench.

:func:`bench_result` turns what a :class:`~hil_tests.testbench.Testbench`
recorded into the summary (with its scenario's criteria) and, given a folder,
writes ``summary.json``, the MCAP run log, the CAN trace and the figures
(:meth:`Testbench.save`, :func:`hil_tests.runner.run_scenario`).
:func:`host_link_figures` are the link counters every run has (the host over a
link, :mod:`hil_tests.host_run`, uses them too).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bus.stats import LinkStats
from hil_tests.recorder import FAULT_EVENT, Recorder, RunEvent
from hil_tests.runlog import begin_output, end_output, write_candump, write_run_log
from hil_tests.scene import RobotScene
from hil_tests.summary import build_summary, write_summary
from lucy_hil.errors import ParameterError

if TYPE_CHECKING:
    from hil_tests.faults import Fault
    from hil_tests.testbench import Testbench

#: The CAN trace of a run over ``can://``: candump's log format, virtual time, under the
#: suffix python-can gives that format (``can.LogReader``, ``python -m can.logconvert``).
CANDUMP_NAME = "bus.log"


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


def host_figures(host: Any) -> dict[str, int | float]:
    """The summary's ``host`` table: saturations, the longest compute, and a walking
    controller's touch-down figures (:meth:`host_pc.walking_control.WalkStats.figures`)."""
    out: dict[str, int | float] = {"saturations": int(sum(host.stats.saturation_counts)),
                                   "compute_ns_max": host.stats.compute_ns_max}
    walk = getattr(host, "walk", None)
    if walk is not None:
        out.update(walk.figures())
    return out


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


def fault_events(events: Iterable[tuple[int, str]], faults: Sequence[Fault],
                 offset_ns: int = 0) -> list[RunEvent]:
    """A run's fault events (``(t_ns, text)``, as :meth:`EmulatedRobot.event` notes them;
    the release left out) as :class:`RunEvent`: the text is the fault's own, the source
    the kind of the fault that starts at that instant (or ends: a text ending "over"),
    in schedule order; times shifted by ``offset_ns``."""
    starts: dict[int, list[str]] = {}
    ends: dict[int, list[str]] = {}
    for f in faults:
        starts.setdefault(f.at_ns, []).append(f.kind)
        if f.end_ns is not None and f.end_ns != f.at_ns:
            ends.setdefault(f.end_ns, []).append(f.kind)
    out = []
    for t_ns, text in events:
        if text == "release" or t_ns < 0:
            continue
        first, second = (ends, starts) if text.endswith("over") else (starts, ends)
        pool = first.get(t_ns) or second.get(t_ns) or []
        kind = pool.pop(0) if pool else ""
        out.append(RunEvent(t_ns + offset_ns, FAULT_EVENT, kind, {"text": text}))
    return out


def bench_result(bench: Testbench, out_dir: str | Path | None = None,
                 plots: bool = True) -> RunResult:
    """What ``bench`` recorded, as a :class:`RunResult` (summary with the scenario's
    criteria); with ``out_dir``: summary.json, run.mcap, bus.log on CAN, figures, the
    folder marked in progress until all are written (:func:`~hil_tests.runlog.begin_output`)."""
    scenario = bench.scenario
    if scenario is None:
        raise ParameterError("this bench was built from a BenchSpec, not a scenario: build it "
                             "with hil_tests.runner.build_bench(scenario) (or the bench "
                             "fixture) to summarise or save it")
    if bench.recording is None:
        raise ParameterError("this bench records nothing (Testbench(..., record=False))")
    recorder = bench.recording.recorder
    events = [*recorder.events, *fault_events(bench.events, bench.faults)]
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
                            metadata={"scenario": scenario.name, "seed": str(scenario.seed)},
                            scene=RobotScene(bench.spec.plant.body, bench.spec.configuration))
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
        host_stats=host_figures(bench.host),
        extra={"planned_single_support_time_s": getattr(bench.trajectory, "duration_s", None),
               **extra},
        body=bench.spec.plant.body)
    if out_dir is not None:
        from hil_tests.plots import Marks, plot_run

        out = Path(out_dir)
        write_summary(out / "summary.json", summary)
        files.append(out / "summary.json")
        if plots:
            marks = Marks([(e.t_ns * 1e-9, e.source or "fault") for e in events
                           if e.kind == FAULT_EVENT], scenario.criteria)
            files += plot_run(arrays, scenario.configuration, out, title=scenario.name,
                              marks=marks, pm_pa=scenario.pm_pa, pm_auto=scenario.pm_auto)
        end_output(out, files)
    return RunResult(summary, arrays, bench, recorder, files)
