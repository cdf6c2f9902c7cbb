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
joint units without asking for a reset reach them and their reply shows every
joint unit running and a whole sensor block (:func:`hil_tests.stand.stand_lets_go`,
judged on the reply sent: the host judges the same reply): the host's start-up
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

Waiting: between events the loop waits on the port's descriptor (``select``,
up to the next robot event, which it lets wait :data:`GATHER_NS` so that several
run at once), and a request is served the moment it arrives: the robot is run up
to that instant and the gateway takes it there; the 125 us poll then stands aside
(it serves ports without a descriptor, CAN, where the loop waits for the next
event itself). The
end of a reply the kernel took in part goes out when the port is writable. A
batch of events covers at most one period of virtual time, so the lag is
sampled at least once a period even while the loop catches up after a stall;
the lag is kept as a histogram (bounded memory over hours). While the loop is
more than a period behind (catching up after a stall), the 125 us poll serves
what arrived at its virtual instants: the requests the host sent during the
stall reach the units as the loop runs through it, rather than all at once at
its end, after their 10 ms timeout.

Logs (``out_dir``): ``run.mcap`` with the units' and the plant's signals (no
``/host`` channel) stamped in virtual ns since serve started; ``bus.log`` (candump) for
CAN; ``serve.json`` with :meth:`ServeReport.as_dict`. The log and the trace are
streamed while serving (:mod:`hil_tests.logstream`: a helper process writes them;
the serving process holds one block of rows; while a host is served the helper only
keeps what it reads, and encodes it once no request came for
:data:`~hil_tests.logstream.HOST_QUIET_NS`: ``log_hold_bytes``), each file atomic
(:mod:`hil_tests.runlog`): a Ctrl-C leaves complete files, a killed serve a
complete log up to its death (or, if the helper died too, the previous files).
The folder is marked in progress meanwhile (:func:`hil_tests.runlog.begin_output`).
"""

from __future__ import annotations

import gc
import json
import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import regmap
from bus.medium import Medium
from bus.messages import MsgType
from bus.parallel_bus import ParallelBus
from bus.ports import wait_fds_of
from bus.scheme import open_robot_end, pair_link, parse_url, robot_forms
from hil_tests.faults import RobotFaultTarget
from hil_tests.logstream import HOLD_BYTES, HOST_QUIET_NS, LogStream
from hil_tests.recorder import ROW_WIDTH, RunEvent, block_arrays
from hil_tests.recording import NAN_HOST, RunRecording, UnitSignals
from hil_tests.results import CANDUMP_NAME, fault_events
from hil_tests.robot import PERIOD_NS, EmulatedRobot
from hil_tests.runlog import (
    abandon_output,
    add_output_helper,
    atomic_output,
    begin_output,
    end_output,
)
from hil_tests.scenario import Scenario
from hil_tests.scheduler import PRIO_FAULT, PRIO_HOST, PRIO_PROBE, Scheduler
from hil_tests.spec import (
    BenchSpec,
    model_configuration,
    plan_trajectory,
    spec_from_scenario,
    startup_config,
)
from hil_tests.stand import run_request, stand_lets_go
from host_pc.delta_p import DeltaPUnit
from host_pc.realtime import HISTOGRAM_MAX_US, apply_realtime, histogram_dict
from host_pc.startup import stand_setpoints
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.mechanics import Mechanics
from plant.port import signal_rows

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
#: Rows per block of the recorder: each full block goes to the log's writer (0.25 s).
RECORDER_BLOCK_ROWS = 500
#: The longest stretch of virtual time one batch of events covers: the loop reads the
#: clock (and samples the lag) at least this often, even while it catches up.
MAX_BATCH_NS = PERIOD_NS
#: Further behind the wall clock than this, the loop is catching up after a stall (the
#: VM or the machine held it): the gateway's 125 us poll serves the requests that
#: arrived meanwhile at its virtual instants, as the loop runs through them, instead of
#: all of them once it has caught up - which, after a stall of 10 ms, would be after
#: the units had timed out (safe state) although the host never stopped sending.
CATCH_UP_LAG_NS = PERIOD_NS
#: Waiting on the port's descriptor, the loop lets the robot's events gather this long
#: before it runs them (module docstring, "Waiting"): a request runs them first when it
#: arrives anyway, so the host sees the same robot, and the loop wakes a third as often
#: (not at every ISR and 125 us poll): over 20 served paper runs 118 962 batches instead
#: of 328 173, and serve took 17 % of a core instead of 29 % (450 us: 16 %;
#: `bench/bench_served_loop.py --repeat 20`, its `cpu_share`, 2026-12-25).
GATHER_NS = PERIOD_NS // 2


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


#: Upper edges of the lag histogram's bin groups and their widths, ns: 1 us bins to
#: 1 ms (the host's latency histogram), 100 us to 100 ms, 10 ms to 10 s, then one bin.
_LAG_GROUPS = ((1_000_000, 1_000), (100_000_000, 100_000), (10_000_000_000, 10_000_000))


def _lag_edges() -> list[int]:
    edges: list[int] = []
    lo = 0
    for hi, width in _LAG_GROUPS:
        edges += range(lo, hi, width)
        lo = hi
    return [*edges, lo]


#: Lower edge of every lag bin, ns (the last bin holds everything from 10 s on).
LAG_BIN_EDGES_NS = tuple(_lag_edges())


@dataclass
class LagStats:
    """The lag samples of a stretch of serving as a histogram (:data:`LAG_BIN_EDGES_NS`):
    bounded memory however long serve runs; percentiles to the bin (1 us below 1 ms),
    the maximum exact."""

    counts: list[int] = field(default_factory=lambda: [0] * len(LAG_BIN_EDGES_NS))
    n: int = 0
    max_ns: int = 0
    #: Samples more than one period late.
    late: int = 0

    def add(self, lag_ns: int) -> None:
        if lag_ns < 1_000_000:
            b = lag_ns // 1_000 if lag_ns > 0 else 0
        elif lag_ns < 100_000_000:
            b = 1_000 + (lag_ns - 1_000_000) // 100_000
        elif lag_ns < 10_000_000_000:
            b = 1_990 + (lag_ns - 100_000_000) // 10_000_000
        else:
            b = 2_980
        self.counts[b] += 1
        self.n += 1
        if lag_ns > self.max_ns:
            self.max_ns = lag_ns
        if lag_ns > PERIOD_NS:
            self.late += 1

    def percentile_us(self, percent: float) -> float | None:
        """The lower edge of the bin holding the ``percent`` percentile (nearest rank),
        us; None without samples."""
        if not self.n:
            return None
        rank = max(1, math.ceil(percent / 100 * self.n))
        seen = 0
        for b, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return LAG_BIN_EDGES_NS[b] / 1e3
        return LAG_BIN_EDGES_NS[-1] / 1e3  # pragma: no cover - the counts sum to n

    def histogram_us(self) -> dict[str, int]:
        """The 1 us bins to 1 ms and one for the rest (as the host's latency histogram)."""
        fine = np.array(self.counts[:HISTOGRAM_MAX_US] + [sum(self.counts[HISTOGRAM_MAX_US:])])
        return histogram_dict(fine)

    def as_dict(self) -> dict[str, Any]:
        """p50/p99/max in us (null without a sample: never a silent 0), the batches and
        those more than a period late."""
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99),
                "max": self.max_ns / 1e3 if self.n else None, "batches": self.n,
                "batches_later_than_period": self.late}


@dataclass
class ServeSession:
    """One host's run: a release to the next restand (or the end). When it ends its lag
    is kept as figures only (:meth:`end`): a session costs bytes, not a histogram, and
    serve hundreds of hosts in an hour."""

    t_release_ns: int
    t_end_ns: int | None = None
    lag: LagStats = field(default_factory=LagStats)
    _lag_figures: dict[str, Any] | None = None

    def end(self, t_ns: int) -> None:
        self.t_end_ns = t_ns
        self._lag_figures = self.lag.as_dict()
        self.lag = LagStats(counts=[])  # nothing more is added to it

    def lag_figures(self) -> dict[str, Any]:
        return self.lag.as_dict() if self._lag_figures is None else self._lag_figures


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f} us"


@dataclass
class ServeReport:
    """What a serve session did (times in ns unless named otherwise)."""

    link: str
    host_url: str
    virtual_ns: int = 0
    wall_ns: int = 0
    #: CPU time the serving loop's thread took over :attr:`wall_ns` (the log's writer is
    #: another process), ns.
    cpu_ns: int = 0
    #: Every batch's lag (wall time minus when its first event was meant to run).
    lag: LagStats = field(default_factory=LagStats)
    host_sessions: list[ServeSession] = field(default_factory=list)
    requests_served: int = 0
    #: Requests served the moment they arrived (the loop woke on the port's descriptor);
    #: the rest by the 125 us poll (a port without a descriptor: CAN; or catching up,
    #: :attr:`requests_caught_up`).
    requests_on_arrival: int = 0
    #: Requests a port with a descriptor had waiting while the loop was more than
    #: :data:`CATCH_UP_LAG_NS` behind: the 125 us poll served them as the loop caught up.
    requests_caught_up: int = 0
    frames_received: int = 0
    frames_sent: int = 0
    #: Units (a reply on serial/TCP, a frame on CAN) the port dropped: the host did not
    #: drain them.
    frames_dropped: int = 0
    crc_errors: int = 0
    decode_errors: int = 0
    sequence_gaps: int = 0
    late_frames: int = 0
    lost_units: int = 0
    #: TCP: hosts that connected while another was served (closed at once).
    refused_connections: int = 0
    #: Rows of the log the writer fell too far behind to take (logstream).
    log_rows_dropped: int = 0
    #: Why the run log is incomplete (its writer stopped early), or None.
    log_failure: str | None = None
    #: The most bytes of rows the log's writer held while a host was served, and the rows
    #: it had to encode meanwhile because its hold was full (logstream, "Holding").
    log_held_max_bytes: int = 0
    log_rows_encoded_while_holding: int = 0
    t_release_ns: int | None = None
    releases_ns: list[int] = field(default_factory=list)
    restands_ns: list[int] = field(default_factory=list)
    safe_entries: list[SafeEntry] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    stopped_by: str = ""

    @property
    def batches(self) -> int:
        return self.lag.n

    def lag_us(self, percent: float) -> float | None:
        return self.lag.percentile_us(percent)

    @property
    def max_lag_us(self) -> float | None:
        return self.lag.max_ns / 1e3 if self.lag.n else None

    @property
    def cpu_share(self) -> float | None:
        """The serving loop's share of one core while it served."""
        return self.cpu_ns / self.wall_ns if self.wall_ns else None

    @property
    def real_time_factor(self) -> float | None:
        """Virtual time over wall time (1.0: kept up; below: fell behind)."""
        return self.virtual_ns / self.wall_ns if self.wall_ns else None

    def sessions(self) -> list[dict[str, Any]]:
        """Per host session (a release to the next restand, or the end): its times and
        the lag while it ran (p50/p99/max, us, null when no batch fell in it; batches
        more than a period late)."""
        return [{"release_s": ses.t_release_ns * 1e-9,
                 "end_s": (self.virtual_ns if ses.t_end_ns is None else ses.t_end_ns) * 1e-9,
                 "ended_by": "stop" if ses.t_end_ns is None else "restand",
                 "lag_us": ses.lag_figures()}
                for ses in self.host_sessions if ses.t_release_ns <= self.virtual_ns]

    def as_dict(self) -> dict[str, Any]:
        return {
            "link": self.link, "host_url": self.host_url, "stopped_by": self.stopped_by,
            "virtual_time_s": self.virtual_ns * 1e-9, "wall_time_s": self.wall_ns * 1e-9,
            "real_time_factor": self.real_time_factor,
            "cpu_share": self.cpu_share,
            "periods": self.virtual_ns // PERIOD_NS,
            "lag_us": {**self.lag.as_dict(), "histogram": self.lag.histogram_us()},
            "requests_served": self.requests_served,
            "requests_on_arrival": self.requests_on_arrival,
            "requests_caught_up": self.requests_caught_up,
            "frames": {"received": self.frames_received, "sent": self.frames_sent,
                       "dropped": self.frames_dropped,
                       "crc_errors": self.crc_errors, "decode_errors": self.decode_errors,
                       "sequence_gaps": self.sequence_gaps, "late_frames": self.late_frames,
                       "lost_units": self.lost_units,
                       "refused_connections": self.refused_connections},
            "log_rows_dropped": self.log_rows_dropped,
            "log_failure": self.log_failure,
            "log_held_max_bytes": self.log_held_max_bytes,
            "log_rows_encoded_while_holding": self.log_rows_encoded_while_holding,
            "release_s": None if self.t_release_ns is None else self.t_release_ns * 1e-9,
            "releases_s": [t * 1e-9 for t in self.releases_ns],
            "restands_s": [t * 1e-9 for t in self.restands_ns],
            "sessions": self.sessions(),
            "safe_state_entries": [e.as_dict() for e in self.safe_entries],
            "faults": self.faults, "notes": self.notes,
        }

    def format(self) -> str:
        d = self.as_dict()
        lag = d["lag_us"]
        lines = [
            f"served {d['virtual_time_s']:.3f} s of robot time in {d['wall_time_s']:.3f} s "
            f"of wall time ({d['periods']} periods, real-time factor "
            f"{(self.real_time_factor or 0):.3f}, {(self.cpu_share or 0):.0%} of a core); "
            f"stopped by {self.stopped_by}",
            f"lag behind real time: p50 {_us(lag['p50'])}, p99 {_us(lag['p99'])}, max "
            f"{_us(lag['max'])}; {lag['batches_later_than_period']} of {self.batches} "
            f"batches more than one period late",
            f"requests served {self.requests_served} ({self.requests_on_arrival} on "
            f"arrival, {self.requests_caught_up} catching up); frames received "
            f"{self.frames_received}, "
            f"sent {self.frames_sent}, dropped (host not reading) {self.frames_dropped}; CRC "
            f"errors {self.crc_errors}, decode errors {self.decode_errors}, sequence gaps "
            f"{self.sequence_gaps}, late {self.late_frames}, lost to a fault {self.lost_units}"
            + (f"; refused connections {self.refused_connections}"
               if self.refused_connections else ""),
            "released at " + (", ".join(f"{t:.4f} s" for t in d["releases_s"]) or "-")
            + ("; back on the stand at " + ", ".join(f"{t:.4f} s" for t in d["restands_s"])
               if self.restands_ns else ""),
        ]
        for i, ses in enumerate(d["sessions"], 1):
            lag = ses["lag_us"]
            lines.append(f"host session {i}: {ses['release_s']:.4f}..{ses['end_s']:.4f} s "
                         f"(ended by {ses['ended_by']}), "
                         + (f"lag p50 {_us(lag['p50'])}, p99 {_us(lag['p99'])}, max "
                            f"{_us(lag['max'])}, {lag['batches_later_than_period']} batches "
                            f"more than a period late" if lag["batches"]
                            else "no lag sample (no batch started in it)"))
        if self.safe_entries:
            lines.append("safe-state entries: " + "; ".join(
                f"{e.unit} at {e.t_ns * 1e-9:.4f} s"
                + ("" if e.since_last_request_ns is None
                   else f" ({e.since_last_request_ns / 1e6:.1f} ms after the last request)")
                for e in self.safe_entries))
        else:
            lines.append("safe-state entries: none")
        if self.log_rows_dropped:
            lines.append(f"log: {self.log_rows_dropped} rows dropped (the writer fell behind)")
        if self.log_rows_encoded_while_holding:
            lines.append(f"log: {self.log_rows_encoded_while_holding} rows encoded while a "
                         f"host was served (the writer's hold was full: --log-hold)")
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
            self.robot = EmulatedRobot(spec, sched, trajectory.sample(0), self._grid_poll)
            self.report = ServeReport(url, self.port.host_url, notes=list(self.port.notes))
            for fault in scenario.timed_faults():
                note = fault.schedule(self)
                if note is not None:
                    self.report.notes.append(note)
        except BaseException:
            self.port.close()
            raise
        warm_up(spec, self.port.kind, url)
        # The units group captured raw each row, computed per block (UnitSignals).
        self._unit_signals = UnitSignals(self.robot.units, self.robot.sensor)
        # The plant group written into each row by the plant itself (LucyPlant's kernel).
        plant = self.robot.plant
        self.recording = RunRecording(scenario.joint_names, capacity=RECORDER_BLOCK_ROWS,
                                      units=self._unit_signals,
                                      plant=signal_rows(plant))
        self._plant_group = self.recording.plant_group(plant)
        # The recording's own kernels (the units' words captured, the plant's row written,
        # a block's signals computed) load now, from a throwaway recording of one row:
        # warm_up's robot records nothing, and after a change of the code they compiled
        # at the first row served (1.5 s on this VM, inside the first host's session).
        warm = RunRecording(scenario.joint_names, capacity=1,
                            units=UnitSignals(self.robot.units, self.robot.sensor),
                            plant=signal_rows(plant))
        warm.row(0, NAN_HOST, {}, warm.plant_group(plant)())
        for buf, ts in warm.recorder.take_full(partial=True):
            block_arrays(buf, ts)
        #: A reply served since the last poll that lets the stand go (:meth:`_judge`).
        self._lets_go = False
        self.port.gateway.core.on_reply = self._judge
        self._names = [*self.robot.plant.joint_names, "sensor"]
        self._safe = np.zeros(regmap.N_UNITS, bool)
        self._last_request_ns: int | None = None
        self._all_safe_since: int | None = None
        #: The lag of the stretch being served (a host session's, or between hosts).
        self._lag_now = LagStats()
        self._log: LogStream | None = None
        #: Told at once what goes wrong while serving (the command line prints it).
        self.on_problem: Callable[[str], None] = lambda text: None
        self._events_sent = 0  # fault events already handed to the log
        self._stand_events: list[RunEvent] = []  # releases and restands not yet handed
        sched.every(0, PERIOD_NS, self._probe, PRIO_PROBE)

    # --- the FaultTarget of hil_tests.faults (seed, adc, at, event: shared) --------------
    @property
    def medium(self) -> Medium:
        return self.port.medium

    def skip_host_periods(self, t_ns: int, periods: int, text: str = "") -> bool:
        return False  # the host is in another process

    # --- events on the robot's clock -------------------------------------------------------
    #: The loop waits on the port's descriptor and serves a request when it arrives; the
    #: 125 us poll then stands aside (it would serve a request the loop has not caught up
    #: with, at a virtual instant before it arrived) - except while the loop catches up
    #: after a stall (:data:`CATCH_UP_LAG_NS`, module docstring "Waiting").
    _on_arrival = False
    #: Whether the loop is more than :data:`CATCH_UP_LAG_NS` behind the wall clock.
    _behind = False

    def _grid_poll(self, t: int, bus: ParallelBus) -> None:
        if not self._on_arrival:
            self._poll(t, bus)
        elif self._behind:
            self.report.requests_caught_up += self._poll(t, bus)

    def _poll(self, t: int, bus: ParallelBus) -> int:
        """The gateway's turn at ``t``: serve what arrived; how many requests."""
        served = self.port.poll(t, bus)
        if served:
            self._last_request_ns = t
            robot = self.robot
            # the stand lets go after a request at run flags whose reply showed every
            # joint unit up and a sound sensor block (module docstring; the host over a
            # link reads the same rule from the same reply: hil_tests.stand)
            lets_go, self._lets_go = self._lets_go, False
            if robot.t_release_ns is None and lets_go:
                robot.t_release_ns = t
                self.report.releases_ns.append(t)
                session = ServeSession(t)
                self.report.host_sessions.append(session)
                self._lag_now = session.lag
                self._stand_events.append(RunEvent(t, "release", "stand"))
                self.sched.at(t, robot.release, PRIO_FAULT)
        return served

    def _judge(self, mtype: int, request: Any, reply: Any) -> None:
        """A request served (``GatewayCore.on_reply``): whether its reply lets the stand
        go (:func:`hil_tests.stand.stand_lets_go`, a SETPOINTS request at run
        flags); :meth:`_poll` lets go after serving it."""
        if (self.robot.t_release_ns is None and mtype == MsgType.SETPOINTS
                and run_request(request) and stand_lets_go(reply)):
            self._lets_go = True

    def _probe(self, t: int) -> None:
        """Once per period: safe-state entries, the stand, one row of the log (the
        units' status and pressure words captured raw from their DPRAM arrays, made
        pressures per block: this runs 2000 times a second on the wall clock), the
        log's writer fed."""
        robot = self.robot
        robot.plant.advance_to(t)
        safe = self._unit_signals.safe()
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
                if self.report.host_sessions:
                    self.report.host_sessions[-1].end(t)
                self._lag_now = LagStats()
                self._stand_events.append(RunEvent(t, "restand", "stand"))
                self._all_safe_since = None
        else:
            self._all_safe_since = None
        self.recording.row(t, NAN_HOST, {}, self._plant_group())
        log = self._log
        blocks = self.recording.recorder.take_full()  # a block every RECORDER_BLOCK_ROWS
        if log is not None:
            for buf, ts in blocks:
                log.rows(buf, ts, self._new_events(), self._new_frames())
            last = self._last_request_ns
            log.hold(last is not None and t - last < HOST_QUIET_NS)
            log.pump()
            if log.failure is not None and self.report.log_failure is None:
                self.report.log_failure = log.failure  # said now, not only at the end
                self.on_problem(f"{log.failure}; serving on without a log from "
                                f"{t * 1e-9:.3f} s (the rows from there are counted as "
                                "dropped)")

    def _new_events(self) -> list[RunEvent]:
        """The releases, restands and faults since the last block (for the log)."""
        out, self._stand_events = self._stand_events, []
        t_rel = self.report.releases_ns[0] if self.report.releases_ns else 0
        # the scenario's faults belong to the first run; fault_events names each one's
        # kind (it pairs the texts with the faults in order, so it reads them all)
        faults = fault_events(self.robot.events, self.scenario.timed_faults(), t_rel)
        out += faults[self._events_sent:]
        self._events_sent = len(faults)
        return sorted(out, key=lambda e: e.t_ns)

    def _new_frames(self) -> list[tuple[Any, ...]]:
        """The CAN frames traced since the last block (the trace is handed out)."""
        trace = self.port.medium.trace
        if not trace:
            return []
        frames = list(trace)
        trace.clear()
        return frames

    # --- serving -------------------------------------------------------------------------------
    def serve(self, duration_s: float | None = None, stop: threading.Event | None = None,
              out_dir: str | Path | None = None,
              clock_ns: Callable[[], int] = time.monotonic_ns, *, cpu: int | None = None,
              rt_priority: int | None = None,
              on_ready: Callable[[], None] | None = None,
              hold_cpu_latency: bool = True,
              log_hold_bytes: int = HOLD_BYTES) -> ServeReport:
        """Serve until ``stop`` is set, ``duration_s`` of wall time passed, or Ctrl-C;
        then close the port, finish the logs and return the report.

        ``cpu``, ``rt_priority``: pin the loop and run it SCHED_FIFO, when permitted
        (:func:`host_pc.realtime.apply_realtime`; what was applied is in the notes).
        ``hold_cpu_latency``: hold the CPUs' wake-up latency at 0 us while serving, when
        permitted (:func:`host_pc.realtime.hold_cpu_wake_latency`).
        ``log_hold_bytes``: how much of the log its writer may keep unencoded while a
        host is served (:meth:`hil_tests.logstream.LogStream.hold`; 0: encode as it comes).
        ``on_ready`` is called when the robot is about to answer (the log's writer
        started, the real-time settings applied): ``lucy-hil serve`` prints the host
        URL there, so a host that connects at once is served at once.
        """
        check_duration(duration_s)
        end_ns = None if duration_s is None else int(duration_s * 1e9)
        report = self.report
        if out_dir is not None:
            out = Path(out_dir)
            report.notes += begin_output(out, f"lucy-hil serve {self.scenario.name} "
                                              f"--link {self.url}")
            trace = self.port.medium.trace
            try:
                self._log = LogStream(
                    out / "run.mcap", self.scenario.joint_names, groups=("units", "plant"),
                    metadata={"scenario": self.scenario.name,
                              "seed": str(self.scenario.seed),
                              "side": "robot (lucy-hil serve)", "link": self.url},
                    candump=None if trace is None else
                    (out / CANDUMP_NAME, self.port.medium.trace_name or "can0"),
                    scene=(self.spec.plant.body, self.spec.configuration),
                    hold_bytes=log_hold_bytes)
                # the writer outlives a killed serve to finish the log: the folder is
                # its too until it is done (hil_tests.runlog.check_output_dir)
                add_output_helper(out, self._log.proc.pid)
                self._log.wait_ready()
            except BaseException:  # nothing served: the port closed, the folder as it was
                self.port.close()
                abandon_output(out)
                raise
        elif self.port.medium.trace is not None:
            self.port.medium.trace = None  # nobody writes it: do not hold it
        # Long-lived set-up objects leave the collector's generations: a full collection
        # then walks only what serving allocates (milliseconds, not tens).
        gc.collect()
        gc.freeze()
        setup, restore_setup = apply_realtime(cpu, rt_priority,
                                              hold_cpu_latency=hold_cpu_latency)
        report.notes.append(f"affinity: {setup.affinity}; scheduler: {setup.scheduler}; "
                            f"{setup.timer_slack}; {setup.cpu_latency}")
        if on_ready is not None:
            on_ready()
        t0 = clock_ns()
        cpu0 = time.thread_time_ns()
        try:
            self._loop(t0, end_ns, stop, clock_ns)
            if not report.stopped_by:  # a signal handler may have named itself
                report.stopped_by = ("stop request" if stop is not None and stop.is_set()
                                     else "duration")
        except KeyboardInterrupt:
            report.stopped_by = "Ctrl-C"
        finally:
            report.wall_ns = clock_ns() - t0
            report.cpu_ns = time.thread_time_ns() - cpu0
            report.virtual_ns = self.sched.now_ns
            gc.unfreeze()
            restore_setup()
            self._finish(out_dir)
        return report

    def _loop(self, t0: int, end_ns: int | None, stop: threading.Event | None,
              clock_ns: Callable[[], int]) -> None:
        """Run the robot on the wall clock (module docstring, "Waiting")."""
        sched = self.sched
        bus = self.robot.bus
        gateway = self.port.gateway
        port: Any = getattr(gateway, "port", None) or getattr(gateway, "can_bus", None)
        self._on_arrival = bool(wait_fds_of(port))
        try:
            while stop is None or not stop.is_set():
                now = clock_ns() - t0
                if end_ns is not None and now >= end_ns:
                    now = end_ns
                nxt = sched.next_event_ns()
                if nxt is not None and self._on_arrival and (end_ns is None or now < end_ns):
                    due = nxt + GATHER_NS  # (at the end: every event up to it, at once)
                    if due <= now:
                        self._batch(now, nxt, due)
                        continue
                    nxt = due
                elif nxt is not None and nxt <= now:
                    self._batch(now, nxt, nxt)
                    continue
                self._behind = False
                if end_ns is not None and now >= end_ns:
                    break
                if nxt is None:
                    break
                wait = nxt - (clock_ns() - t0)
                fds = wait_fds_of(port) if self._on_arrival else []
                if not fds:
                    if wait > SPIN_BELOW_NS:
                        time.sleep((wait - SPIN_BELOW_NS // 2) * 1e-9)
                    continue
                timeout_s = (wait - SPIN_BELOW_NS // 2) * 1e-9 if wait > SPIN_BELOW_NS else 0
                rest = getattr(port, "rest_pending", False)  # a reply's end to send
                readable, writable, _ = select.select(fds, fds[:1] if rest else [], [],
                                                      timeout_s)
                if writable:
                    port.flush_rest()
                if readable:
                    self._serve_arrival(clock_ns() - t0, end_ns, bus)
        finally:
            self._on_arrival = False

    def _batch(self, now: int, nxt: int, due: int) -> None:
        """Run the events from ``nxt`` on, at most one period of them, the wall clock at
        ``now``; the lag sampled: how late the loop is against ``due``, when it meant to
        run them (``nxt``, or :data:`GATHER_NS` later while it waits on the port's
        descriptor). More than :data:`CATCH_UP_LAG_NS` late, the gateway's 125 us poll
        serves what arrived meanwhile."""
        lag = now - due
        self.report.lag.add(lag)
        self._lag_now.add(lag)
        self._behind = lag > CATCH_UP_LAG_NS
        self.sched.run_until(min(now, nxt + MAX_BATCH_NS))

    def _serve_arrival(self, now: int, end_ns: int | None, bus: ParallelBus) -> None:
        """Bytes arrived at wall time ``now``: run the robot up to that instant (the
        events due first), then let the gateway serve them there."""
        sched = self.sched
        if end_ns is not None:
            now = min(now, end_ns)
        while True:
            nxt = sched.next_event_ns()
            if nxt is None or nxt > now:
                break
            self._batch(now, nxt, min(now, nxt + GATHER_NS))
        self._behind = False
        if now > sched.now_ns:
            sched.run_until(now)
        self.report.requests_on_arrival += self._poll(sched.now_ns, bus)

    def _finish(self, out_dir: str | Path | None) -> None:
        self.port.close()
        r = self.report
        gw = self.port.gateway
        st = gw.stats
        medium = self.port.medium
        r.requests_served = gw.requests_served
        r.frames_dropped = medium.dropped_units
        stream = self.port.kind in ("serial", "tcp")  # one unit per reply
        r.frames_received = st.frames_received
        r.frames_sent = st.frames_sent - (medium.dropped_units if stream else 0)
        r.crc_errors, r.decode_errors = st.crc_errors, st.decode_errors
        r.sequence_gaps, r.late_frames = st.sequence_gaps, st.late_frames
        r.lost_units = medium.lost_units
        raw = getattr(getattr(gw, "port", None), "port", None)  # under the medium's wrapper
        r.refused_connections = int(getattr(raw, "refused", 0))
        r.releases_ns = [t for t in r.releases_ns if t <= r.virtual_ns]
        r.t_release_ns = r.releases_ns[0] if r.releases_ns else None
        t_rel = r.t_release_ns or 0  # the scenario's faults belong to the first run
        r.faults = [f"{ev.t_ns * 1e-9:.4f} s: {ev.detail['text']}"
                    for ev in fault_events(self.robot.events, self.scenario.timed_faults(),
                                           t_rel)]
        if out_dir is None:
            return
        out = Path(out_dir)
        log = self._log
        if log is not None:
            for buf, ts in self.recording.recorder.take_full(partial=True):
                log.rows(buf, ts, self._new_events(), self._new_frames())
            rest = self._new_events()  # after the last row
            if rest:
                log.rows(np.zeros((0, ROW_WIDTH)), np.zeros(0, np.int64), rest)
            try:
                written = log.close()
            except ParameterError as exc:  # the writer failed: say so, keep serve.json
                r.notes.append(str(exc))
                r.log_failure = r.log_failure or str(exc)
            else:
                r.files.append(log.log_path)
                r.log_held_max_bytes = int(written.get("held_max_bytes", 0))
                r.log_rows_encoded_while_holding = int(written.get("rows_encoded_while_holding", 0))
                if log.candump_path is not None and "candump_sha256" in written:
                    r.files.append(log.candump_path)
            r.log_rows_dropped = log.rows_dropped
        stats = out / "serve.json"
        with atomic_output(stats) as f:
            f.write(json.dumps(r.as_dict(), indent=2).encode())
        r.files.append(stats)
        end_output(out, r.files)


def check_duration(duration_s: float | None, option: str = "duration") -> None:
    """A serving time must be a finite number of seconds > 0 (ParameterError)."""
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ParameterError(f"{option} must be a finite number of seconds > 0, "
                             f"got {duration_s:g}")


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
