"""The host stack in real time against whatever answers on a link.

``lucy-hil run SCENARIO --link URL`` with a URL the in-process bench cannot
serve itself (:func:`needs_external_robot`: a serial device or pyserial URL
other than ``serial://pty`` and ``loop://``, a CAN interface other than
``virtual``) comes here: ``lucy-hil serve`` in another process, or the real
robot, is on the other end.

1. ``link.identify()``: every unit answers with the right kind, index and
   word-map version, else a :class:`LinkError` saying what is missing (no
   answer at all, units absent, version mismatch); the CLI exits 2.
2. :func:`host_pc.startup.start_up`: CONFIG with the homing offsets of the
   stand's pose (:func:`hil_tests.testbench.startup_config`), then setpoints
   holding that pose and clearing the units' resets every period until every
   unit runs (else a :class:`LinkError` naming the units and why); period 0
   follows one period later. The first setpoints without the reset flag are
   the trajectory's: ``serve``'s stand lets go when they arrive.
3. :class:`host_pc.realtime.RealTimeLoop` paces :class:`host_pc.link_io.LinkCycle`
   at 2 kHz of wall time; each period's telemetry, torques and observer state
   are kept (a few microseconds) and turned into the recording afterwards, so
   the loop does nothing the host would not.

The summary has the emulated run's keys. What the host cannot observe is
null (docs/summary.md, "Over a link"): the air used (:data:`NULL_OVER_LINK`), per
joint ``torque_nm`` (muscle torque), its air, ``valve_switches``,
``max_inlets_open``, ``max_outlets_open`` (:data:`NULL_PER_JOINT_OVER_LINK`).
Measured values stand in for the plant's true ones: joint angles are the
encoders' (``q_rad`` := ``q_meas_rad``), pressures the units' ADC readings,
``zmp_x_m`` the sensor unit's centre of pressure and ``body_angle_deg`` its body
angle. A criterion on a null value is not
judged (``passed`` null, ``reason`` says why) and does not fail the run.
``link.deadline_misses`` is the loop's overrun count; ``realtime`` holds the
wake-up latency (p50/p99/max, histogram) and compute time.
"""

from __future__ import annotations

import copy
import gc
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import messages, regmap
from bus.link import Link, open_link, parse_url
from hil_tests.recorder import FAULT_EVENT, Recorder
from hil_tests.robot import PERIOD_NS
from hil_tests.runlog import write_run_log
from hil_tests.scenario import HostMiss, Scenario
from hil_tests.summary import build_summary, write_summary
from hil_tests.testbench import (
    build_host,
    duration_ns_of,
    spec_from_scenario,
    startup_config,
)
from host_pc.cycle import HostController, telemetry_from_angles
from host_pc.link_io import LinkCycle, setpoints_message
from host_pc.realtime import LoopReport, RealTimeLoop, histogram_dict
from host_pc.startup import start_up
from lucy_hil.errors import LinkError, WallTimeoutError
from plant.mechanics import Mechanics

#: How long the host waits for the robot's identity, s.
IDENTIFY_TIMEOUT_S = 0.5
#: Summary keys null over a link (per joint under ``joints.<joint>.``).
NULL_OVER_LINK = ("air_used_kg", "air_used_per_step_kg")
NULL_PER_JOINT_OVER_LINK = ("torque_nm", "air_used_kg", "air_used_per_step_kg", "valve_switches",
                            "max_inlets_open", "max_outlets_open")


def needs_external_robot(url: str) -> bool:
    """Whether ``url`` names a link the in-process bench cannot answer itself."""
    u = parse_url(url)
    if u.scheme == "serial":
        return u.target != "pty" and not u.target.startswith("loop://")
    if u.scheme == "can":
        return u.target.partition("/")[0] != "virtual"
    return False


@dataclass
class HostRunResult:
    """What a host run against a link produced."""

    summary: dict[str, Any]
    arrays: dict[str, np.ndarray]
    loop: LoopReport
    identity: messages.Identity
    files: list[Path] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.summary["passed"])


class _TapLink:
    """The link as :class:`LinkCycle` sees it; keeps the newest frame it read.

    ``first``: the start-up's last reply, handed out at period 0 when nothing newer
    arrived (the observer starts from it rather than from the plan).
    """

    def __init__(self, link: Link, first: Any = None) -> None:
        self.link = link
        self.last: Any = None
        self._first = first
        #: Sequence number of the first request sent through it (period 0's).
        self.first_seq: int | None = None
        self._stand_tick: int | None = None

    @property
    def stats(self) -> Any:
        return self.link.stats

    def recv_latest(self) -> Any:
        frames = self.link.recv_all()
        for f in frames:  # period 0's reply may come with a newer one: note its sample
            if (self.first_seq is not None and isinstance(f.msg, messages.Telemetry)
                    and f.msg.ack == self.first_seq):
                self._stand_tick = f.msg.sensor.tick
        self.last = frames[-1] if frames else None
        if self._first is not None:
            if self.last is None:
                self.last = self._first
            self._first = None
        return self.last

    def send(self, msg: Any) -> int:
        seq = self.link.send(msg)
        if self.first_seq is None:
            self.first_seq = seq
        return seq

    def on_stand(self, msg: Any) -> bool:
        """Whether a reply was measured while the stand held the robot: it answers a
        request from before period 1 (``serve`` lets go when period 0's setpoints
        arrive, after their reply's telemetry was read), or it carries the same sensor
        sample as period 0's reply (a lagging robot served later requests at the same
        instant, before any sensor interrupt)."""
        if self.first_seq is None or not isinstance(msg, messages.Telemetry):
            return True
        d = (msg.ack - self.first_seq) % (1 << 16)
        return d == 0 or d >= 1 << 15 or msg.sensor.tick == self._stand_tick


def identify(link: Link, timeout_s: float = IDENTIFY_TIMEOUT_S) -> messages.Identity:
    """``link.identify()``, with "nothing answers" said plainly (:class:`LinkError`)."""
    try:
        return link.identify(timeout_s)
    except WallTimeoutError:
        raise LinkError(f"{link.url}: no robot answers (no IDENTITY reply within "
                        f"{timeout_s * 1e3:g} ms): start `lucy-hil serve --link ...` on the "
                        f"other end, or check the cable, baud rate and power") from None


def run_host_over_link(scenario: Scenario, out_dir: str | Path | None = None, *,
                       url: str | None = None, cpu: int | None = None,
                       rt_priority: int | None = None,
                       stop_after_s: float | None = None,
                       on_start: Callable[[], None] | None = None) -> HostRunResult:
    """Run the scenario's host in real time over ``url`` (default: the scenario's link).

    ``stop_after_s``: end the loop early (wall time), as a host that dies would.
    ``on_start`` is called when the real-time loop is about to start.
    """
    spec = spec_from_scenario(scenario)
    url = url or spec.link_url
    _estimated, _trajectory, host = build_host(spec)
    duration_ns = duration_ns_of(spec, host.trajectory)
    if stop_after_s is not None:
        duration_ns = min(duration_ns, int(stop_after_s * 1e9))
    skip: set[int] = set()
    faults: list[tuple[int, str]] = []
    for fault in scenario.timed_faults():
        if isinstance(fault, HostMiss):
            k0 = fault.at_ns // PERIOD_NS
            skip.update(range(k0, k0 + fault.periods))
            faults.append((fault.at_ns, f"host misses {fault.periods} periods"))
    rows: list[Row] = []
    # The garbage collector is paused from before the start-up on (the loop would pause
    # it only after a full collection, which can outlast the units' 10 ms safe timeout
    # between the start-up setpoints and period 0).
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        ident, report, link_stats = _host_session(url, spec, host, duration_ns, skip, rows,
                                                  cpu, rt_priority, on_start)
    finally:
        if gc_was_enabled:
            gc.enable()
    missed = sum(1 for k, _msg, tau, _a, _s in rows if tau is None and k in skip)
    arrays, recorder = _recording(scenario, spec, host, rows)
    for t_ev, text in faults:
        recorder.event(t_ev, FAULT_EVENT, "host", text=text)
    files: list[Path] = []
    sha = ""
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        log = out / "run.mcap"
        sha = write_run_log(log, arrays, scenario.joint_names, events=recorder.events,
                            groups=("host", "units"),
                            metadata={"scenario": scenario.name, "seed": str(scenario.seed),
                                      "side": "host (real time over a link)", "link": url})
        files.append(log)
    summary = _summary(scenario, spec, host, arrays, recorder, rows, report, link_stats, url,
                       sha, missed, duration_ns)
    if out_dir is not None:
        write_summary(Path(out_dir) / "summary.json", summary)
        files.append(Path(out_dir) / "summary.json")
    return HostRunResult(summary, arrays, report, ident, files)


def _host_session(url: str, spec: Any, host: Any, duration_ns: int, skip: set[int],
                  rows: list[Row], cpu: int | None,
                  rt_priority: int | None, on_start: Callable[[], None] | None,
                  ) -> tuple[messages.Identity, LoopReport, Any]:
    """Identify, start up, run the loop; the link is closed when it returns."""
    with open_link(url) as link:
        ident = identify(link)
        q0 = host.trajectory.sample(0)[0]
        cfg = startup_config(spec, host.mechanics.joint_angles(q0))
        _warm_up(host)
        started = start_up(link, host, cfg)
        tap = _TapLink(link, started.reply)
        cycle = LinkCycle(host, tap)  # type: ignore[arg-type]
        observer = host.observer

        def observed() -> np.ndarray | None:
            """The host's joint angles this period (None before it heard the robot)."""
            return observer.angle.copy() if observer.initialised else None

        def work(k: int) -> None:
            if k in skip:
                rows.append((k, None, None, observed(), False))
                return
            stats = cycle(k)  # re-homing configuration included
            msg = tap.last.msg if tap.last is not None else None
            rows.append((k, msg, stats.tau_nm, observed(), tap.on_stand(msg)))

        loop = RealTimeLoop(PERIOD_NS, cpu=cpu, rt_priority=rt_priority, pause_gc=False)
        if on_start is not None:
            on_start()
        report = loop.run(work, duration_ns)
        return ident, report, link.stats


#: (period, telemetry, torques, joint angles, telemetry measured while the stand held the
#: robot: the start-up's replies and the reply to period 0's request)
Row = tuple[int, Any, Any, "np.ndarray | None", bool]


def _warm_up(host: HostController) -> None:
    """Run a copy of the controller through its first periods on made-up telemetry
    (the stand's angles, as from a running robot) and throw it away: every first call
    (lazy set-up, numba kernels loaded from their cache) happens here, not in the
    real-time loop (a 3 ms first period made it skip six). The link's framing is
    warmed by the identify and start-up exchanges.
    """
    trial = copy.deepcopy(host)
    angles0 = trial.mechanics.joint_angles(trial.trajectory.sample(0)[0])
    trial.step(None, 0)
    for k in range(1, 4):
        setpoints, _stats = trial.step(telemetry_from_angles(angles0, seq=k), k)
        setpoints_message(setpoints)
    trial.pending_config()


def _recording(scenario: Scenario, spec: Any, host: Any,
               rows: list[Row]) -> tuple[dict[str, Any], Recorder]:
    """The recorder's arrays from the kept periods (after the loop: not real time)."""
    rec = Recorder(scenario.joint_names, capacity=max(1, len(rows)))
    true = Mechanics(spec.plant, spec.configuration)
    B, off = true.rel_matrix, true.rel_offset
    single = spec.configuration == "single_support"
    nan6, nan12 = np.full(6, np.nan), np.full(12, np.nan)
    status = np.zeros(regmap.N_UNITS, np.int64)
    p_des, p_meas = nan12.copy(), nan12.copy()
    zmp = body = np.nan
    for k, msg, tau_cmd, angle, on_stand in rows:
        q_des, w_des, wd_des = host.trajectory.sample(k)
        tau_ff = true.joint_torques(true.inverse_dynamics(q_des, w_des, wd_des))
        if isinstance(msg, messages.Telemetry):
            for i, j in enumerate(msg.joints):
                p_des[2 * i], p_des[2 * i + 1] = j.p1_des_mbar, j.p2_des_mbar
                p_meas[2 * i], p_meas[2 * i + 1] = j.p1_mbar, j.p2_mbar
                status[i] = j.status & 0xFFFF
            s = msg.sensor
            status[regmap.SENSOR_UNIT_INDEX] = s.status & 0xFFFF
            body = regmap.to_int16(s.body_angle) * 1e-4
            # on the stand, the stand carries part of the weight: no ZMP
            zmp = (np.nan if s.status & regmap.ST_COP_INVALID or on_stand
                   else regmap.to_int16(s.cop_x) * 1e-4)
        q_meas = angle if angle is not None else nan6
        rec.record(
            k * PERIOD_NS, q_des_rad=B @ q_des + off, qd_des_rad_s=B @ w_des,
            q_meas_rad=q_meas, tau_ff_nm=tau_ff,
            tau_cmd_nm=np.asarray(tau_cmd) if tau_cmd is not None else nan6,
            zmp_des_x_m=true.zmp_x(q_des, w_des, wd_des) if single else np.nan,
            p_des_pa=p_des * regmap.PA_PER_MBAR, p_meas_pa=p_meas * regmap.PA_PER_MBAR,
            unit_status=status, safe=(status & regmap.ST_SAFE) != 0,
            # measured values stand in for the plant's (module docstring)
            q_rad=q_meas, qd_rad_s=nan6, tau_nm=nan6, p_pa=p_meas * regmap.PA_PER_MBAR,
            valves=np.zeros(12), zmp_x_m=zmp if single else np.nan, body_angle_rad=body,
            air_drawn_kg=np.nan)
    return rec.as_arrays(), rec


def _summary(scenario: Scenario, spec: Any, host: Any, arrays: dict[str, Any], recorder: Recorder,
             rows: list[Row], report: LoopReport, st: Any,
             url: str, sha: str, missed: int, duration_ns: int) -> dict[str, Any]:
    link = {
        "frames_sent": st.frames_sent, "frames_received": st.frames_received,
        "crc_errors": st.crc_errors, "decode_errors": st.decode_errors,
        "sequence_gaps": st.sequence_gaps,
        "stale_periods": int(sum(host.stats.stale_counts)),
        "deadline_misses": report.deadline_misses,
        "periods_skipped": report.periods_skipped,
        "host_missed_periods": missed,
        "periods_without_telemetry": host.stats.periods_without_telemetry,
        "wire_frames_sent": st.wire_frames_sent,
        "wire_frames_received": st.wire_frames_received, "timeouts": st.timeouts,
    }
    units = _unit_figures(scenario, arrays, rows, spec.unit.cpu.budget_cycles)
    lat_us = report.latency_ns / 1e3
    realtime = {
        "periods_run": report.periods_run, "deadline_misses": report.deadline_misses,
        "periods_skipped": report.periods_skipped,
        "latency_us": {"p50": report.latency_percentile_us(50),
                       "p99": report.latency_percentile_us(99),
                       "max": float(lat_us.max()) if lat_us.size else 0.0},
        "compute_us": {"p50": report.compute_percentile_us(50),
                       "p99": report.compute_percentile_us(99),
                       "max": float(report.compute_ns.max()) / 1e3 if report.compute_ns.size
                       else 0.0},
        "histogram_us": histogram_dict(report.histogram),
        "setup": {"affinity": report.setup.affinity, "scheduler": report.setup.scheduler,
                  "gc": report.setup.gc, "timer_slack": report.setup.timer_slack},
    }
    summary = build_summary(
        arrays, scenario, sim_time_ns=duration_ns, wall_time_s=report.wall_ns / 1e9,
        link_stats=link, unit_stats=units, log_sha256=sha, events=recorder.events,
        host_stats={"saturations": int(sum(host.stats.saturation_counts)),
                    "compute_ns_max": host.stats.compute_ns_max},
        extra={"link_url": url, "link_kind": "external", "side": "host",
               "null_over_link": [*NULL_OVER_LINK,
                                  *(f"joints.*.{k}" for k in NULL_PER_JOINT_OVER_LINK)]},
        body=spec.plant.body, realtime=realtime)
    return _null_unobservable(summary, scenario)


def _unit_figures(scenario: Scenario, arrays: dict[str, Any],
                  rows: list[Row],
                  budget: int) -> dict[str, dict[str, Any]]:
    """Per unit: mean CPU load from TM_ISR_CYCLES, overruns from TM_OVERRUN_COUNT."""
    cycles: list[list[int]] = [[] for _ in range(regmap.N_UNITS)]
    overruns = [0] * regmap.N_UNITS
    for _k, msg, _tau, _a, _s in rows:
        if isinstance(msg, messages.Telemetry):
            blocks: list[Any] = [*msg.joints, msg.sensor]
            for u, j in enumerate(blocks):
                cycles[u].append(j.isr_cycles)
                overruns[u] = max(overruns[u], j.overrun_count)
    names = (*scenario.joint_names, "sensor")
    return {name: {"cpu_load": float(np.mean(cycles[u])) / budget if cycles[u]
                   else float("nan"), "overruns": overruns[u]}
            for u, name in enumerate(names)}


def _null_unobservable(summary: dict[str, Any], scenario: Scenario) -> dict[str, Any]:
    for key in NULL_OVER_LINK:
        summary[key] = None
    for joint in summary["joints"].values():
        for key in NULL_PER_JOINT_OVER_LINK:
            joint[key] = {"min": None, "max": None} if isinstance(joint[key], dict) else None
    from hil_tests.summary import evaluate_criteria

    verdicts = evaluate_criteria(summary, scenario.criteria)
    for v in verdicts:
        if v["value"] is None or (isinstance(v["value"], dict) and None in v["value"].values()):
            v["passed"] = None
            v["reason"] = "not observable from the host over a link"
    summary["criteria"] = verdicts
    summary["passed"] = all(v["passed"] is not False for v in verdicts)
    return summary
