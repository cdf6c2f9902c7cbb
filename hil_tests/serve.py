"""``lucy-hil serve``: the emulated robot behind a real link, paced by the wall clock.

The robot (:class:`hil_tests.robot.EmulatedRobot`: plant, seven units,
parallel bus) runs on its own scheduler whose virtual time follows the wall
clock: the loop runs every robot event (unit ISRs, the gateway's turn every
125 us) up to the wall time elapsed, then sleeps (or, under 150 us, spins)
until the next one. When a batch of events takes longer than real time the
virtual clock falls behind; :class:`ServeReport` records by how much (the
*lag*: wall time minus the virtual time of the event about to run).

Where the robot answers (``--link``):

=====================================  ==================================================
``serial://pty[?baud=N]``              a new pseudo-terminal pair (raw 8N1); the host
                                       opens the slave device printed at start-up
``serial:///dev/ttyX?baud=N``          that serial device (pyserial)
``tcp://:PORT``                        a TCP listener for pyserial's ``socket://`` URLs
                                       (host: ``serial://socket://127.0.0.1:PORT``), on
                                       127.0.0.1 unless ``bind`` names another address;
                                       one host connection at a time; PORT 0 picks one
``can://INTERFACE/CHANNEL?fd=1&...``   that python-can bus (``virtual`` reaches hosts in
                                       this process only)
=====================================  ==================================================

The stand releases the robot when the first setpoints that enable all six
joint units without asking for a reset reach them: the host's start-up
(:mod:`host_pc.startup`) sends SPF_RESET_FAULTS until every unit runs, so
these are its period 0, the trajectory's start (``hil_tests.host_run``).
When every joint unit has been in its safe state for :data:`RESTAND_AFTER_NS`
after a release (the host stopped or died), the robot is put back on its
stand (:meth:`EmulatedRobot.restand`: initial pose, units power-cycled), so
the next host starts it as the first one did. The scenario's robot-side
faults are scheduled relative to the first release; link faults
(``link_loss``, ``usb_corrupt``) act on the units the robot's port reads and
writes; ``host_miss`` is the host's (``lucy-hil run --link`` applies it).

The robot's end of the link comes from the link registry
(:func:`bus.scheme.open_robot_end`): its gateway, and the medium at the robot's
connector where link faults act. The scenario's faults schedule themselves
(:mod:`hil_tests.faults`) on the served robot, which is their
:class:`~hil_tests.faults.FaultTarget` (robot and medium; no host).

Logs (``out_dir``): ``run.mcap`` with the units' and the plant's signals (no
``/host`` channel) stamped in virtual ns since serve started; ``bus.log`` (candump) for
CAN; ``serve.json`` with :meth:`ServeReport.as_dict`. Each is written atomically
when serving stops (:mod:`hil_tests.runlog`): a Ctrl-C leaves complete files or
none. The rows are kept in memory until then (about 100 MB per minute served;
docs/testbench.md, "Serving the emulated robot").
"""

from __future__ import annotations

import gc
import json
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import regmap
from bus.medium import Medium
from bus.parallel_bus import ParallelBus
from bus.scheme import open_robot_end, pair_link, parse_url, robot_forms
from hil_tests.faults import RobotFaultTarget
from hil_tests.recording import NAN_HOST, RunRecording, UnitSignals
from hil_tests.results import CANDUMP_NAME, fault_events
from hil_tests.robot import PERIOD_NS, EmulatedRobot
from hil_tests.runlog import atomic_output, write_candump, write_run_log
from hil_tests.scenario import Scenario
from hil_tests.scene import RobotScene
from hil_tests.scheduler import PRIO_FAULT, PRIO_HOST, PRIO_PROBE, Scheduler
from hil_tests.spec import (
    BenchSpec,
    model_configuration,
    plan_trajectory,
    spec_from_scenario,
    startup_config,
)
from host_pc.delta_p import DeltaPUnit
from host_pc.realtime import apply_realtime, histogram_dict, latency_histogram
from host_pc.startup import stand_setpoints
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.mechanics import Mechanics

#: SP_FLAGS of the trajectory's setpoints, which make the stand let go (module docstring).
_RUN_FLAGS, _RUN_MASK = regmap.SPF_ENABLE, regmap.SPF_ENABLE | regmap.SPF_RESET_FAULTS
#: ... once every joint unit runs (ST_ENABLED, neither reset nor safe).
_UP_MASK = regmap.ST_ENABLED | regmap.ST_RESET | regmap.ST_SAFE
#: All six units safe this long after a release: the robot goes back on its stand.
RESTAND_AFTER_NS = 200_000_000
#: Virtual time the warm-up run covers after its release (every first-call path), ns.
WARM_UP_NS = 20_000_000
#: Below this wait the loop spins on the clock instead of sleeping. With the timer slack
#: at 1 us a sleep ends 40 us late (p50; p99 140 us) on the development VM, which the
#: host does not notice (the gateway's poll grid is 125 us); sleeping instead of spinning
#: leaves the core to the rest of the machine (two-process test runs here without
#: SCHED_FIFO, a small sample: spinning below 150 us, 1 of 3 failed; sleeping, 3 of 3
#: passed).
SPIN_BELOW_NS = 20_000
#: Rows per block of the recorder: a new block is allocated while serving (~0.3 ms).
RECORDER_BLOCK_ROWS = 500


def serve_schemes() -> str:
    """The URL forms serve answers on (from the link registry)."""
    return robot_forms()


# --- the served robot -------------------------------------------------------------------
@dataclass
class SafeEntry:
    """A unit entering its safe state while served."""

    unit: str
    t_ns: int  #: virtual time since serve started
    since_last_request_ns: int | None  #: since the gateway last served a request

    def as_dict(self) -> dict[str, Any]:
        return {"unit": self.unit, "t_s": self.t_ns * 1e-9,
                "since_last_request_ms": None if self.since_last_request_ns is None
                else self.since_last_request_ns / 1e6}


@dataclass
class ServeReport:
    """What a serve session did (times in ns unless named otherwise)."""

    link: str
    host_url: str
    virtual_ns: int = 0
    wall_ns: int = 0
    batches: int = 0
    lag_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    #: Virtual time of each lag's batch.
    lag_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    requests_served: int = 0
    frames_received: int = 0
    frames_sent: int = 0
    crc_errors: int = 0
    decode_errors: int = 0
    sequence_gaps: int = 0
    lost_units: int = 0
    t_release_ns: int | None = None
    releases_ns: list[int] = field(default_factory=list)
    restands_ns: list[int] = field(default_factory=list)
    safe_entries: list[SafeEntry] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    stopped_by: str = ""

    def lag_us(self, percent: float) -> float:
        return float(np.percentile(self.lag_ns, percent)) / 1e3 if self.lag_ns.size else 0.0

    @property
    def max_lag_us(self) -> float:
        return float(self.lag_ns.max()) / 1e3 if self.lag_ns.size else 0.0

    @property
    def real_time_factor(self) -> float | None:
        """Virtual time over wall time (1.0: kept up; below: fell behind)."""
        return self.virtual_ns / self.wall_ns if self.wall_ns else None

    def sessions(self) -> list[dict[str, Any]]:
        """Per host session (a release to the next restand, or the end): its times and
        the lag while it ran (p50/p99/max, us; batches more than a period late)."""
        out = []
        for t0 in self.releases_ns:
            restand = next((t for t in self.restands_ns if t > t0), None)
            t1 = self.virtual_ns if restand is None else restand
            lag = self.lag_ns[(self.lag_t_ns >= t0) & (self.lag_t_ns < t1)]
            out.append({
                "release_s": t0 * 1e-9, "end_s": t1 * 1e-9,
                "ended_by": "stop" if restand is None else "restand",
                "lag_us": {"p50": float(np.percentile(lag, 50)) / 1e3 if lag.size else 0.0,
                           "p99": float(np.percentile(lag, 99)) / 1e3 if lag.size else 0.0,
                           "max": float(lag.max()) / 1e3 if lag.size else 0.0,
                           "batches_later_than_period": int((lag > PERIOD_NS).sum())}})
        return out

    def as_dict(self) -> dict[str, Any]:
        late = int((self.lag_ns > PERIOD_NS).sum()) if self.lag_ns.size else 0
        return {
            "link": self.link, "host_url": self.host_url, "stopped_by": self.stopped_by,
            "virtual_time_s": self.virtual_ns * 1e-9, "wall_time_s": self.wall_ns * 1e-9,
            "real_time_factor": self.real_time_factor,
            "periods": self.virtual_ns // PERIOD_NS,
            "lag_us": {"p50": self.lag_us(50), "p99": self.lag_us(99), "max": self.max_lag_us,
                       "batches": self.batches, "batches_later_than_period": late,
                       "histogram": histogram_dict(latency_histogram(self.lag_ns))},
            "requests_served": self.requests_served,
            "frames": {"received": self.frames_received, "sent": self.frames_sent,
                       "crc_errors": self.crc_errors, "decode_errors": self.decode_errors,
                       "sequence_gaps": self.sequence_gaps, "lost_units": self.lost_units},
            "release_s": None if self.t_release_ns is None else self.t_release_ns * 1e-9,
            "releases_s": [t * 1e-9 for t in self.releases_ns],
            "restands_s": [t * 1e-9 for t in self.restands_ns],
            "sessions": self.sessions(),
            "safe_state_entries": [e.as_dict() for e in self.safe_entries],
            "faults": self.faults, "notes": self.notes,
        }

    def format(self) -> str:
        d = self.as_dict()
        lines = [
            f"served {d['virtual_time_s']:.3f} s of robot time in {d['wall_time_s']:.3f} s "
            f"of wall time ({d['periods']} periods, real-time factor "
            f"{(self.real_time_factor or 0):.3f}); stopped by {self.stopped_by}",
            f"lag behind real time: p50 {d['lag_us']['p50']:.0f} us, p99 "
            f"{d['lag_us']['p99']:.0f} us, max {d['lag_us']['max']:.0f} us; "
            f"{d['lag_us']['batches_later_than_period']} of {self.batches} batches more than "
            f"one period late",
            f"requests served {self.requests_served}; frames received {self.frames_received}, "
            f"sent {self.frames_sent}; CRC errors {self.crc_errors}, decode errors "
            f"{self.decode_errors}, sequence gaps {self.sequence_gaps}, lost {self.lost_units}",
            "released at " + (", ".join(f"{t:.4f} s" for t in d["releases_s"]) or "-")
            + ("; back on the stand at " + ", ".join(f"{t:.4f} s" for t in d["restands_s"])
               if self.restands_ns else ""),
        ]
        for i, ses in enumerate(d["sessions"], 1):
            lag = ses["lag_us"]
            lines.append(f"host session {i}: {ses['release_s']:.4f}..{ses['end_s']:.4f} s "
                         f"(ended by {ses['ended_by']}), lag p50 {lag['p50']:.0f} us, p99 "
                         f"{lag['p99']:.0f} us, max {lag['max']:.0f} us, "
                         f"{lag['batches_later_than_period']} batches more than a period late")
        if self.safe_entries:
            lines.append("safe-state entries: " + "; ".join(
                f"{e.unit} at {e.t_ns * 1e-9:.4f} s"
                + ("" if e.since_last_request_ns is None
                   else f" ({e.since_last_request_ns / 1e6:.1f} ms after the last request)")
                for e in self.safe_entries))
        else:
            lines.append("safe-state entries: none")
        lines += [f"fault: {f}" for f in self.faults] + [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


class ServedRobot(RobotFaultTarget):
    """An :class:`EmulatedRobot` answering on a real link, paced by the wall clock.

    Build it, print :attr:`port` ``.host_url``, then :meth:`serve`; it closes the
    port and writes its logs when serving stops. It is the scenario faults'
    :class:`~hil_tests.faults.FaultTarget` (robot and medium faults apply; a host
    fault gets a note).
    """

    def __init__(self, scenario: Scenario, url: str, bind: str | None = None) -> None:
        self.scenario = scenario
        self.url = url
        spec = spec_from_scenario(scenario)
        self.spec = spec
        self.sched = Scheduler()
        sched = self.sched
        trajectory = plan_trajectory(spec)
        options = {} if bind is None else {"bind": bind}
        #: The robot's end of the link (registry): gateway, medium, host URL.
        self.port = open_robot_end(url, lambda: sched.now_ns, **options)
        try:
            self.robot = EmulatedRobot(spec, sched, trajectory.sample(0), self._poll)
            self.report = ServeReport(url, self.port.host_url, notes=list(self.port.notes))
            for fault in scenario.timed_faults():
                note = fault.schedule(self)
                if note is not None:
                    self.report.notes.append(note)
        except BaseException:
            self.port.close()
            raise
        warm_up(spec, self.port.kind, url)
        self.recording = RunRecording(scenario.joint_names, capacity=RECORDER_BLOCK_ROWS)
        self._names = [*self.robot.plant.joint_names, "sensor"]
        self._safe = np.zeros(regmap.N_UNITS, bool)
        self._unit_signals = UnitSignals(self.robot.units, self.robot.sensor)
        self._last_request_ns: int | None = None
        self._all_safe_since: int | None = None
        sched.every(0, PERIOD_NS, self._probe, PRIO_PROBE)

    # --- the FaultTarget of hil_tests.faults (seed, adc, at, event: shared) --------------
    @property
    def medium(self) -> Medium:
        return self.port.medium

    def skip_host_periods(self, t_ns: int, periods: int, text: str = "") -> bool:
        return False  # the host is in another process

    # --- events on the robot's clock -------------------------------------------------------
    def _poll(self, t: int, bus: ParallelBus) -> None:
        if self.port.poll(t, bus):
            self._last_request_ns = t
            robot = self.robot
            if robot.t_release_ns is None and all(
                    u.dpram.peek(regmap.SP_FLAGS) & _RUN_MASK == _RUN_FLAGS
                    and u.status & _UP_MASK == regmap.ST_ENABLED for u in robot.units):
                robot.t_release_ns = t
                self.report.releases_ns.append(t)
                self.sched.at(t, robot.release, PRIO_FAULT)

    def _probe(self, t: int) -> None:
        """Once per period: safe-state entries, the stand, one row of the log (the
        units' pressure words read straight from their DPRAM arrays: this runs 2000
        times a second on the wall clock)."""
        robot = self.robot
        robot.plant.advance_to(t)
        units = self._unit_signals()
        safe = units["safe"]
        if (safe != self._safe).any():
            for u in np.flatnonzero(safe & ~self._safe):
                since = None if self._last_request_ns is None else t - self._last_request_ns
                self.report.safe_entries.append(SafeEntry(self._names[u], t, since))
            self._safe = safe
        if robot.released and safe[:regmap.N_JOINT_UNITS].all():
            if self._all_safe_since is None:
                self._all_safe_since = t
            elif t - self._all_safe_since >= RESTAND_AFTER_NS:
                robot.restand(t)
                self.report.restands_ns.append(t)
                self._all_safe_since = None
        else:
            self._all_safe_since = None
        self.recording.row(t, NAN_HOST, units, robot.plant.signals())

    # --- serving -------------------------------------------------------------------------------
    def serve(self, duration_s: float | None = None, stop: threading.Event | None = None,
              out_dir: str | Path | None = None,
              clock_ns: Callable[[], int] = time.monotonic_ns, *, cpu: int | None = None,
              rt_priority: int | None = None) -> ServeReport:
        """Serve until ``stop`` is set, ``duration_s`` of wall time passed, or Ctrl-C;
        then close the port, write the logs and return the report.

        ``cpu``, ``rt_priority``: pin the loop and run it SCHED_FIFO, when permitted
        (:func:`host_pc.realtime.apply_realtime`; what was applied is in the notes).
        """
        if duration_s is not None and duration_s <= 0:
            raise ParameterError(f"duration must be > 0 s, got {duration_s}")
        end_ns = None if duration_s is None else int(duration_s * 1e9)
        sched = self.sched
        lags = array("q")
        lag_at = array("q")  # virtual time of each batch's first event
        report = self.report
        # Long-lived set-up objects leave the collector's generations: a full collection
        # then walks only what serving allocates (milliseconds, not tens).
        gc.collect()
        gc.freeze()
        setup, restore_setup = apply_realtime(cpu, rt_priority)
        report.notes.append(f"affinity: {setup.affinity}; scheduler: {setup.scheduler}; "
                            f"{setup.timer_slack}")
        t0 = clock_ns()
        try:
            while stop is None or not stop.is_set():
                now = clock_ns() - t0
                if end_ns is not None and now >= end_ns:
                    now = end_ns
                nxt = sched.next_event_ns()
                if nxt is not None and nxt <= now:
                    lags.append(now - nxt)
                    lag_at.append(nxt)
                    sched.run_until(now)
                if end_ns is not None and now >= end_ns:
                    break
                nxt = sched.next_event_ns()
                if nxt is None:
                    break
                wait = nxt - (clock_ns() - t0)
                if wait > SPIN_BELOW_NS:
                    time.sleep((wait - SPIN_BELOW_NS // 2) * 1e-9)
            if not report.stopped_by:  # a signal handler may have named itself
                report.stopped_by = ("stop request" if stop is not None and stop.is_set()
                                     else "duration")
        except KeyboardInterrupt:
            report.stopped_by = "Ctrl-C"
        finally:
            report.wall_ns = clock_ns() - t0
            report.virtual_ns = sched.now_ns
            report.lag_ns = np.array(lags, np.int64)
            report.lag_t_ns = np.array(lag_at, np.int64)
            report.batches = len(lags)
            gc.unfreeze()
            restore_setup()
            self._finish(out_dir)
        return report

    def _finish(self, out_dir: str | Path | None) -> None:
        self.port.close()
        r = self.report
        gw = self.port.gateway
        st = gw.stats
        r.requests_served = gw.requests_served
        r.frames_received, r.frames_sent = st.frames_received, st.frames_sent
        r.crc_errors, r.decode_errors = st.crc_errors, st.decode_errors
        r.sequence_gaps, r.lost_units = st.sequence_gaps, self.port.medium.lost_units
        r.releases_ns = [t for t in r.releases_ns if t <= r.virtual_ns]
        r.t_release_ns = r.releases_ns[0] if r.releases_ns else None
        t_rel = r.t_release_ns or 0  # the scenario's faults belong to the first run
        recorder = self.recording.recorder
        for ev in fault_events(self.robot.events, self.scenario.timed_faults(), t_rel):
            r.faults.append(f"{ev.t_ns * 1e-9:.4f} s: {ev.detail['text']}")
            recorder.events.append(ev)
        for t in r.releases_ns:
            recorder.event(t, "release", "stand")
        for t in r.restands_ns:
            recorder.event(t, "restand", "stand")
        if out_dir is None:
            return
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        log = out / "run.mcap"
        write_run_log(log, recorder.as_arrays(), self.scenario.joint_names,
                      events=recorder.events, groups=("units", "plant"),
                      scene=RobotScene(self.spec.plant.body, self.spec.configuration),
                      metadata={"scenario": self.scenario.name, "seed": str(self.scenario.seed),
                                "side": "robot (lucy-hil serve)", "link": self.url})
        r.files.append(log)
        trace = self.port.medium.trace
        if trace is not None:
            path = out / CANDUMP_NAME
            write_candump(path, trace, self.port.medium.trace_name or "can0")
            r.files.append(path)
        stats = out / "serve.json"
        with atomic_output(stats) as f:
            f.write(json.dumps(r.as_dict(), indent=2).encode())
        r.files.append(stats)


def warm_up(spec: BenchSpec, kind: str, url: str) -> None:
    """Run a throwaway robot of ``spec`` in process, behind the same kind of gateway,
    through a host's start-up (CONFIG, the stand's hold setpoints) and
    :data:`WARM_UP_NS` of setpoints after the release.

    Every first call (numba kernels loaded from their cache, lazy imports and
    set-up) then happens here and not while a host is served: a first CONFIG or
    SETPOINTS would otherwise stall the wall-clock loop for tens of ms, long
    enough for the units' 10 ms safe timeout to run out in virtual time.
    """
    if kind == "can":  # the same framing and bit rates on a virtual bus
        from bus.link_can import CanLink

        s = CanLink.settings(parse_url(url))
        pair_url = (f"can://virtual/lucy-hil-warm-up?fd={int(s.fd)}&bitrate={s.bitrate}"
                    f"&rate_hz={s.rate_hz}&ignore_config=1"
                    + (f"&data_bitrate={s.data_bitrate}" if s.fd else ""))
    else:
        pair_url = "serial://pty"  # the serial gateway, as for tcp:// and devices
    sched = Scheduler()
    pair = pair_link(pair_url, lambda: sched.now_ns)
    try:
        trajectory = plan_trajectory(spec)
        robot = EmulatedRobot(spec, sched, trajectory.sample(0), pair.poll)
        estimated = spec.estimated or spec.plant
        delta_p = DeltaPUnit(lucy_joints(estimated), spec.pm_pa, estimated.muscle.max_gauge_pa)
        hold = stand_setpoints(trajectory, Mechanics(
            estimated, model_configuration(spec.configuration)), delta_p)  # type: ignore[arg-type]
        run = hold._replace(units=tuple(u._replace(flags=u.flags & ~regmap.SPF_RESET_FAULTS)
                                        for u in hold.units))
        link = pair.link
        config = startup_config(spec, robot.angles0)

        def host(t: int) -> None:
            link.send(config if t == 0 else hold if t < 4 * PERIOD_NS else run)

        def probe(t: int) -> None:
            robot.plant.advance_to(t)
            robot.plant.signals()
            link.recv_all()
        sched.at(0, host, PRIO_HOST)
        sched.every(2 * PERIOD_NS, PERIOD_NS, host, PRIO_HOST)
        sched.at(4 * PERIOD_NS, robot.release, PRIO_FAULT)
        sched.every(0, PERIOD_NS, probe, PRIO_PROBE)
        sched.run_until(4 * PERIOD_NS + WARM_UP_NS)
    finally:
        pair.close()
