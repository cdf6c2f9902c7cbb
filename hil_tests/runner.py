"""Run a scenario end to end: testbench, faults, recording, summary, log, plots.

:func:`run_scenario` is what ``lucy-hil run`` and the scenario tests call. It
builds the :class:`~hil_tests.testbench.Testbench` from a validated
:class:`~hil_tests.scenario.Scenario`, schedules its faults, records every
signal once per host period (:class:`~hil_tests.recorder.Recorder`), and, when
given an output folder, writes ``summary.json``, the MCAP run log and the
paper's figures there. Everything that enters the recording and the log comes
from the virtual clock, so the same scenario and seed give the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bus import regmap
from hil_tests.recorder import FAULT_EVENT, Recorder
from hil_tests.runlog import write_candump, write_run_log
from hil_tests.scenario import Scenario
from hil_tests.summary import build_summary, write_summary
from hil_tests.testbench import PERIOD_NS, CanWiring, Testbench, spec_from_scenario
from host_pc.errors import GaitInfeasibleError

#: The CAN trace of a run over ``can://`` (candump log format, virtual time).
CANDUMP_NAME = "bus.candump"
#: Progress is reported every this much virtual time.
PROGRESS_CHUNK_NS = 10_000_000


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


class Probe:
    """Records one row per host period from the host, the units and the plant."""

    def __init__(self, bench: Testbench, recorder: Recorder) -> None:
        self.bench = bench
        self.recorder = recorder
        plant = bench.plant
        self._B = plant.mechanics.rel_matrix
        self._off = plant.mechanics.rel_offset
        self._single = bench.spec.configuration == "single_support"
        self._units = bench.units
        self._status = np.zeros(regmap.N_UNITS, np.int64)
        self._safe = np.zeros(regmap.N_UNITS, bool)
        self._p_des = np.zeros(12)
        self._p_meas = np.zeros(12)
        self._last_safe = [False] * regmap.N_UNITS
        self._unit_names = [*plant.mechanics.joint_names, "sensor"]

    def __call__(self, bench: Testbench, t_ns: int) -> None:
        if t_ns < 0:
            return  # start-up hold: recording starts at the release
        plant = bench.plant
        host = bench.host
        mech = plant.mechanics
        k = t_ns // PERIOD_NS
        q_des, w_des, wd_des = host.trajectory.sample(k)
        dx, tau = plant.derivatives()
        q, w = plant.x[0:6], plant.x[6:12]
        zmp = mech.ground_reaction_fast(q, w, dx[6:12])[2] if self._single else np.nan
        # perfect-tracking reference: the true model's torques for the desired motion
        tau_ff = mech.joint_torques(mech.inverse_dynamics(q_des, w_des, wd_des))
        zmp_des = mech.zmp_x(q_des, w_des, wd_des) if self._single else np.nan
        for i, unit in enumerate(self._units):
            dp = unit.dpram
            self._p_des[2 * i] = regmap.to_int16(dp.peek(regmap.TM_P1_DES_MBAR))
            self._p_des[2 * i + 1] = regmap.to_int16(dp.peek(regmap.TM_P2_DES_MBAR))
            self._p_meas[2 * i] = regmap.to_int16(dp.peek(regmap.TM_P1_MBAR))
            self._p_meas[2 * i + 1] = regmap.to_int16(dp.peek(regmap.TM_P2_MBAR))
            self._status[i] = unit.status
        self._status[6] = bench.sensor.status
        for u in range(regmap.N_UNITS):
            safe = bool(self._status[u] & regmap.ST_SAFE)
            self._safe[u] = safe
            if safe != self._last_safe[u]:
                self.recorder.event(t_ns, "safe_state_entry" if safe else "safe_state_exit",
                                    self._unit_names[u])
                self._last_safe[u] = safe
        n_in, n_out = plant.valve_counts_open()
        obs = host.observer
        q_meas = obs.angle if obs.initialised else np.full(6, np.nan)
        stats = bench.last_cycle_stats
        tau_cmd = np.array(stats.tau_nm) if stats is not None else np.full(6, np.nan)
        self.recorder.record(
            t_ns, q_des_rad=self._B @ q_des + self._off, qd_des_rad_s=self._B @ w_des,
            q_meas_rad=q_meas, tau_ff_nm=tau_ff, tau_cmd_nm=tau_cmd, zmp_des_x_m=zmp_des,
            p_des_pa=self._p_des * regmap.PA_PER_MBAR,
            p_meas_pa=self._p_meas * regmap.PA_PER_MBAR,
            unit_status=self._status, safe=self._safe,
            q_rad=self._B @ q + self._off, qd_rad_s=self._B @ w, tau_nm=tau,
            p_pa=plant.x[12:24], valves=n_in - n_out, zmp_x_m=zmp,
            body_angle_rad=plant.sensor_body_angle(), air_drawn_kg=plant.air_drawn_kg,
            air_drawn_joint_kg=plant.air_drawn_joints_kg())


def build_bench(scenario: Scenario) -> Testbench:
    """The testbench of a scenario (a gait it cannot plan is a ScenarioError)."""
    try:
        bench = Testbench(spec_from_scenario(scenario))
    except GaitInfeasibleError as exc:
        raise scenario.gait_error(exc) from None
    if scenario.duration_ns is None:
        scenario.check_timing(bench.duration_ns)
    for fault in scenario.timed_faults():
        bench.apply(fault)
    return bench


def link_figures(bench: Testbench) -> dict[str, int | float]:
    """The summary's link statistics, the same keys on every link: the host side's
    counters plus the robot gateway's (CRC and decode errors, sequence gaps, frames
    dropped), the medium's (units lost or corrupted by a fault; ``emu://`` adds the
    USB counters) and the parallel bus's."""
    st = bench.link.stats
    gw = bench.gateway.stats
    return {
        "frames_sent": st.frames_sent, "frames_received": st.frames_received,
        "crc_errors": st.crc_errors + gw.crc_errors,
        "decode_errors": st.decode_errors + gw.decode_errors,
        "sequence_gaps": st.sequence_gaps + gw.sequence_gaps,
        "stale_periods": int(sum(bench.host.stats.stale_counts)),
        "deadline_misses": bench.host_missed,
        "periods_without_telemetry": bench.host.stats.periods_without_telemetry,
        "wire_frames_sent": st.wire_frames_sent,
        "wire_frames_received": st.wire_frames_received,
        "lost_units": bench.wiring.lost_units,
        "corrupted_packets": bench.corrupted_packets,
        "bus_errors": bench.bus.stats.bus_errors,
        "robot_dropped_frames": gw.dropped,
        **bench.wiring.figures(),
    }


def unit_figures(bench: Testbench) -> dict[str, dict[str, int | float]]:
    out: dict[str, dict[str, int | float]] = {}
    names = [*bench.plant.mechanics.joint_names, "sensor"]
    for name, unit in zip(names, [*bench.units, bench.sensor], strict=True):
        s = unit.stats()
        out[name] = {"cpu_load": s.cpu_load_mean, "cpu_load_max": s.cpu_load_max,
                     "overruns": s.overruns, "stale_periods": s.stale_periods,
                     "resets": s.resets - 1, "isr_count": s.isr_count}
    return out


def run_scenario(scenario: Scenario, out_dir: str | Path | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 plots: bool = True) -> RunResult:
    """Run ``scenario``; write summary, log and plots to ``out_dir`` when given.

    ``progress(t_ns, end_ns)`` is called every 10 ms of virtual time.
    """
    bench = build_bench(scenario)
    try:
        recorder = Recorder(scenario.joint_names)
        bench.on_period = Probe(bench, recorder)
        end = bench.duration_ns
        t = 0
        while t < end:
            t = min(t + PROGRESS_CHUNK_NS, end)
            bench.run_until(t)
            if progress is not None:
                progress(t, end)
    finally:
        bench.close()  # the link's medium; every figure stays readable
    for t_ev, text in bench.events:
        if t_ev >= 0 and text != "release":
            recorder.event(t_ev, FAULT_EVENT, "testbench", text=text)
    arrays = recorder.as_arrays()
    files: list[Path] = []
    sha = ""
    extra: dict[str, Any] = {"link_url": bench.spec.link_url, "link_kind": bench.wiring.kind}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        log_path = out / "run.mcap"
        sha = write_run_log(log_path, arrays, scenario.joint_names, events=recorder.events,
                            metadata={"scenario": scenario.name, "seed": str(scenario.seed)})
        files.append(log_path)
        if isinstance(bench.wiring, CanWiring):
            trace_path = out / CANDUMP_NAME
            extra["candump_sha256"] = write_candump(trace_path, bench.wiring.trace,
                                                    bench.wiring.candump_interface)
            files.append(trace_path)
    summary = build_summary(
        arrays, scenario, sim_time_ns=end, wall_time_s=bench.wall_s,
        link_stats=link_figures(bench), unit_stats=unit_figures(bench), log_sha256=sha,
        events=recorder.events,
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
            files += plot_run(arrays, scenario.configuration, out, title=scenario.name,
                              pm_pa=scenario.pm_pa, pm_auto=scenario.pm_auto)
    return RunResult(summary, arrays, bench, recorder, files)
