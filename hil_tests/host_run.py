"""The host stack in real time against whatever answers on a link.

``lucy-hil run SCENARIO --link URL`` with a URL the in-process bench cannot
serve itself (:func:`needs_external_robot`: a serial device or pyserial URL
other than ``serial://pty`` and ``loop://``, a CAN interface other than
``virtual``, any ``tcp://HOST:PORT``) comes here: ``lucy-hil serve`` in another process, or the real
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

import gc
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import messages, regmap
from bus.endpoint import Endpoint
from bus.link import Link, open_link, parse_url
from bus.messages import Frame, ImageFrame
from firmware_py.params import AdcParams
from hil_tests.recorder import FAULT_EVENT, Recorder
from hil_tests.recording import HostSignals, RunRecording, TelemetrySignals
from hil_tests.results import host_figures, host_link_figures
from hil_tests.runlog import begin_output, end_output, write_run_log
from hil_tests.scenario import Scenario
from hil_tests.scene import RobotScene
from hil_tests.spec import (
    HOST_LATENCY_NS,
    JOINT_NAMES,
    PERIOD_NS,
    BenchSpec,
    build_host,
    controller_of,
    duration_ns_of,
    spec_from_scenario,
    stand_angles_rad,
    startup_config,
)
from hil_tests.stand import TELEMETRY_SPEC, run_request, stand_lets_go
from hil_tests.summary import build_summary, evaluate_criteria, write_summary
from host_pc.cycle import telemetry_from_angles
from host_pc.link_io import LinkCycle, setpoints_message
from host_pc.port import HostContext, HostPort, make_controller
from host_pc.realtime import STOP, LoopReport, RealTimeLoop, histogram_dict
from host_pc.startup import start_up
from host_pc.state import rad_to_counts
from lucy_hil.errors import LinkError, LinkLostError, WallTimeoutError

#: The run log's event where the link was lost in the middle of a run (LinkLostError).
LINK_LOST_EVENT = "link_lost"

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
    return u.scheme == "tcp"  # lucy-hil serve --link tcp://:PORT listens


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

    Both of :class:`LinkCycle`'s paths: word images (``recv_latest_image`` /
    ``send_image``, the shipped controller: no message objects in the loop) and
    messages (``recv_latest`` / ``send``, a controller without ``step_image``).
    :attr:`last` is the newest :class:`~bus.messages.ImageFrame` or
    :class:`~bus.messages.Frame`; :func:`telemetry_message` makes a message of either
    after the loop.

    ``first``: the start-up's last reply, handed out at period 0 when nothing newer
    arrived (the observer starts from it rather than from the plan).
    """

    def __init__(self, link: Link, first: Any = None) -> None:
        self.link = link
        self.last: Any = None
        self._first = first
        #: ``first`` as the word image :meth:`recv_latest_image` hands out, made here:
        #: built from the message in period 0 it cost that period 10-60 us of Python.
        self._first_frame = first
        self._first_image = _image_frame(first) if isinstance(first, Frame) else None
        #: Sequence number of the first request sent through it (period 0's).
        self.first_seq: int | None = None
        #: Sequence number of the newest request sent through it.
        self.last_seq: int | None = None
        #: Periods whose telemetry answered the newest request before them
        #: (``previous_request``), an older one (``older``), or none came (``none``).
        self.replies = {"previous_request": 0, "older": 0, "none": 0}
        #: The sensor tick of the first reply to a request from period 0 on that left
        #: every joint unit's setpoint at run flags, showing every joint unit running and
        #: a sound sensor block (:func:`stand_lets_go`): serve let the stand go once it
        #: had served that request, so that reply, and any later one carrying its sample,
        #: was measured on it.
        self._release_tick: int | None = None
        #: Per request sequence number: whether it left every joint unit's setpoint at
        #: run flags (``regmap.RUN_SETPOINT_MASK``; a CONFIG leaves the last SETPOINTS').
        self._run_request = np.zeros(1 << 16, np.bool_)
        self._setpoints_run = False

    @property
    def stats(self) -> Any:
        return self.link.stats

    def _took(self, frames: Sequence[Any]) -> Any:
        """Note among ``frames``, until found, the reply that marks the stand's release
        (:meth:`on_stand`; it may come with a newer one); the newest is :attr:`last`."""
        if self._release_tick is None and self.first_seq is not None:
            for f in frames:
                ack, tick = _ack_tick(f)
                if (ack is not None and (ack - self.first_seq) % (1 << 16) < 1 << 15
                        and self._run_request[ack & 0xFFFF] and _lets_go(f)):
                    self._release_tick = tick
                    break
        self.last = frames[-1] if frames else None
        if self._first is not None:
            if self.last is None:
                self.last = self._first
            self._first = None
        return self.last

    def recv_latest(self) -> Any:
        return self._took(self.link.recv_all())

    def recv_latest_image(self) -> Any:
        last = self._took(self.link.recv_all_images())
        if isinstance(last, Frame):  # the start-up's reply, handed out at period 0
            last = self._first_image if last is self._first_frame else _image_frame(last)
            self.last = last
        return last

    def _sent(self, seq: int, run: bool | None = None) -> int:
        """Note request ``seq``; ``run``: whether it is a SETPOINTS with every joint
        unit's flags at run flags (None: a CONFIG, which leaves the last SETPOINTS')."""
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq
        if self._release_tick is None:
            if run is not None:
                self._setpoints_run = run
            self._run_request[seq & 0xFFFF] = self._setpoints_run
        return seq

    def send(self, msg: Any) -> int:
        run = None  # the flags matter only until the release is found
        if self._release_tick is None and isinstance(msg, messages.Setpoints):
            run = all(regmap.run_setpoint(u.flags) for u in msg.units)
        return self._sent(self.link.send(msg), run)

    def send_image(self, mtype: messages.MsgType, image: Any) -> int:
        run = None
        if self._release_tick is None and mtype == messages.MsgType.SETPOINTS:
            run = run_request(image)
        return self._sent(self.link.send_image(mtype, image), run)

    def classify(self, previous_seq: int | None) -> None:
        """Count what this period's telemetry answered (:attr:`replies`);
        ``previous_seq``: the newest request sent before the period began (None at
        period 0: the start-up's, not counted)."""
        frame = self.last
        if previous_seq is None:
            return
        if frame is None:
            self.replies["none"] += 1
        elif _ack_tick(frame)[0] == previous_seq:
            self.replies["previous_request"] += 1
        else:
            self.replies["older"] += 1

    def on_stand(self, frame: Any) -> bool:
        """Whether a reply was measured while the stand held the robot. ``serve`` lets
        go once it has served a request from period 0 on that left every joint unit's
        setpoint at run flags (``regmap.RUN_SETPOINT_MASK``: a request still resetting a
        unit's faults does not count) whose reply shows every joint unit running
        (``regmap.UP_STATUS_MASK``) and the sensor unit's block read whole
        (:func:`stand_lets_go`: serve judges the reply it sends, the host the same reply),
        after that reply was read: so a reply is the stand's until the first such reply,
        that reply included, and later ones carrying its sensor sample (the
        sensor unit had not sampled again: a lagging robot served later requests at the
        same instant). Usually that is period 0's reply; a unit that enables only after
        period 0's request was served (the start-up's setpoints reached it late) moves
        the release to a later request."""
        ack, tick = _ack_tick(frame)
        if self.first_seq is None or ack is None or self._release_tick is None:
            return True
        return tick == self._release_tick


#: Image index of the sensor unit's TM_TICK in a TELEMETRY reply.
_SENSOR_TICK_WORD = (TELEMETRY_SPEC.image_slices[-1][1]
                     + TELEMETRY_SPEC.names[-1].index("TM_TICK"))


def _image_frame(frame: Frame) -> ImageFrame:
    """The :class:`ImageFrame` of a message's :class:`Frame` (its words)."""
    spec = messages.spec_of(frame.msg)
    return ImageFrame(frame.seq, int(spec.mtype), np.array(spec.image(frame.msg), np.uint16),
                      frame.t_ns)


def _lets_go(frame: Any) -> bool:
    """:func:`stand_lets_go` of a TELEMETRY reply, a :class:`Frame` or an
    :class:`ImageFrame` (False for anything else)."""
    if isinstance(frame, ImageFrame):
        return frame.mtype == messages.MsgType.TELEMETRY and stand_lets_go(frame.image)
    msg = getattr(frame, "msg", None)
    return isinstance(msg, messages.Telemetry) and stand_lets_go(TELEMETRY_SPEC.image(msg))


def _ack_tick(frame: Any) -> tuple[int | None, int | None]:
    """(ack, the sensor unit's tick) of a TELEMETRY reply, a :class:`Frame` or an
    :class:`ImageFrame`; (None, None) for anything else."""
    if isinstance(frame, ImageFrame):
        if frame.mtype != messages.MsgType.TELEMETRY:
            return None, None
        return int(frame.image[0]), int(frame.image[_SENSOR_TICK_WORD])
    msg = getattr(frame, "msg", None)
    if not isinstance(msg, messages.Telemetry):
        return None, None
    return msg.ack, msg.sensor.tick


def telemetry_message(frame: Any) -> Any:
    """The message of a frame :class:`_TapLink` kept (of an image: made from its words);
    None for none."""
    if isinstance(frame, ImageFrame):
        return messages.SPECS[messages.MsgType(frame.mtype)].message_of_words(frame.image)
    return None if frame is None else frame.msg


def identify(link: Link, timeout_s: float = IDENTIFY_TIMEOUT_S) -> messages.Identity:
    """``link.identify()``, with "nothing answers" said plainly (:class:`LinkError`)."""
    try:
        return link.identify(timeout_s)
    except WallTimeoutError:
        raise LinkError(f"{link.url}: no robot answers (no IDENTITY reply within "
                        f"{timeout_s * 1e3:g} ms): start `lucy-hil serve --link ...` on the "
                        f"other end, or check the cable, baud rate and power") from None


class _HostFaults:
    """The :class:`~hil_tests.faults.FaultTarget` of a host over a link: host faults
    only (the periods to skip, known before the loop starts); robot and link faults
    are serve's (a note says so)."""

    robot = None
    medium = None

    def __init__(self, spec: BenchSpec) -> None:
        self.seed = spec.seed
        self.adc: AdcParams = spec.unit.adc
        self.skip: set[int] = set()
        self.events: list[tuple[int, str]] = []

    def at(self, t_ns: int, action: Callable[[int], None]) -> None:  # pragma: no cover
        raise LinkError("a host over a link runs no timed actions")

    def event(self, t_ns: int, text: str) -> None:
        self.events.append((t_ns, text))

    def skip_host_periods(self, t_ns: int, periods: int, text: str = "") -> bool:
        k0 = t_ns // PERIOD_NS
        self.skip.update(range(k0, k0 + periods))
        self.event(t_ns, text or f"host misses {periods} periods")
        return True


def run_host_over_link(scenario: Scenario, out_dir: str | Path | None = None, *,
                       url: str | None = None, cpu: int | None = None,
                       rt_priority: int | None = None,
                       stop_after_s: float | None = None,
                       on_start: Callable[[], None] | None = None,
                       controller: str | None = None,
                       hold_cpu_latency: bool = True) -> HostRunResult:
    """Run the scenario's host in real time over ``url`` (default: the scenario's link).

    ``stop_after_s``: end the loop early (wall time), as a host that dies would.
    ``on_start`` is called when the real-time loop is about to start. ``controller``:
    the host's controller factory instead of the scenario's (host_pc.port).
    ``hold_cpu_latency``: hold the CPUs' wake-up latency at 0 us during the loop, when
    permitted (:class:`host_pc.realtime.RealTimeLoop`).
    """
    spec = spec_from_scenario(scenario, controller)
    url = url or spec.link_url
    context, host = build_host(spec)
    duration_ns = duration_ns_of(spec, context.trajectory)
    if stop_after_s is not None:
        duration_ns = min(duration_ns, int(stop_after_s * 1e9))
    target = _HostFaults(spec)
    notes = [note for fault in scenario.timed_faults()
             if (note := fault.schedule(target)) is not None]
    if scenario.host_latency_ns != HOST_LATENCY_NS:
        notes.append(f"[host] latency_us = {scenario.host_latency_ns / 1e3:g} models the "
                     "in-process bench's host: over a link the host's own compute and "
                     "transfer time is what counts (realtime.compute_us)")
    if out_dir is not None:  # writable, and marked in progress, before the robot is asked
        notes += begin_output(out_dir, f"lucy-hil run {scenario.name} --link {url}")
    skip = target.skip
    rows: list[Row] = []
    # The garbage collector is paused from before the start-up on (the loop would pause
    # it only after a full collection, which can outlast the units' 10 ms safe timeout
    # between the start-up setpoints and period 0).
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        ident, report, link_stats, session = _host_session(
            url, spec, context, host, duration_ns, skip, rows, cpu, rt_priority, on_start,
            hold_cpu_latency)
    finally:
        if gc_was_enabled:
            gc.enable()
    lost = session["link_lost"]
    if lost is not None and not any(row[1] is not None for row in rows):
        raise LinkError(f"{lost[1]} (in period {lost[0]}, before any telemetry: nothing to "
                        "keep)")
    missed = fault_missed_periods(rows, skip)
    arrays, recorder = _recording(scenario, spec, context, rows)
    for t_ev, text in target.events:
        recorder.event(t_ev, FAULT_EVENT, "host", text=text)
    if lost is not None:
        recorder.event(lost[0] * PERIOD_NS, LINK_LOST_EVENT, "host", text=lost[1])
    files: list[Path] = []
    sha = ""
    if out_dir is not None:
        out = Path(out_dir)
        log = out / "run.mcap"
        sha = write_run_log(log, arrays, scenario.joint_names, events=recorder.events,
                            groups=("host", "units"),
                            scene=RobotScene(spec.plant.body, spec.configuration),
                            metadata={"scenario": scenario.name, "seed": str(scenario.seed),
                                      "side": "host (real time over a link)", "link": url})
        files.append(log)
    ran_ns = duration_ns if lost is None else lost[0] * PERIOD_NS  # the loop's course
    summary = _summary(scenario, spec, host, arrays, recorder, rows, report, link_stats, url,
                       sha, missed, ran_ns, session)
    summary["notes"] = notes
    if lost is not None:  # the run did not run its course: it cannot pass
        summary["realtime"]["link_lost"] = {"period": lost[0], "t_s": lost[0] * PERIOD_NS / 1e9,
                                            "error": lost[1]}
        summary["passed"] = False
    if out_dir is not None:
        write_summary(Path(out_dir) / "summary.json", summary)
        files.append(Path(out_dir) / "summary.json")
        end_output(out_dir, files)
    result = HostRunResult(summary, arrays, report, ident, files)
    if lost is not None:
        kept = "the period" if len(rows) == 1 else f"the {len(rows)} periods"
        raise LinkLostError(f"{lost[1]} (in period {lost[0]}, {lost[0] * PERIOD_NS / 1e9:.3f} s "
                            f"into the loop); kept: {kept} before it", result)
    return result


def fault_missed_periods(rows: Sequence[Row], skip: set[int]) -> int:
    """The periods a ``host_miss`` fault kept the host silent in a run: those of
    ``skip`` up to the last period the loop reached, whether the loop ran them (and
    sent nothing) or skipped them as it caught up after a deadline miss (a stall
    inside the fault's window sends nothing either)."""
    last = max((row[0] for row in rows), default=-1)
    return sum(1 for k in skip if k <= last)


def _host_session(url: str, spec: BenchSpec, context: HostContext, host: HostPort,
                  duration_ns: int, skip: set[int], rows: list[Row], cpu: int | None,
                  rt_priority: int | None, on_start: Callable[[], None] | None,
                  hold_cpu_latency: bool = True,
                  ) -> tuple[messages.Identity, LoopReport, Any, dict[str, Any]]:
    """Identify, start up, run the loop; the link is closed when it returns."""
    with open_link(url) as link:
        ident = identify(link)
        angles0 = stand_angles_rad(context.trajectory, context.estimated)
        cfg = startup_config(spec, angles0)
        rewarm = _warm_up(spec, context, angles0, link)
        started = start_up(link, host, cfg, stand_angles_rad=angles0,
                           joint_names=spec_joint_names(spec), period_ns=PERIOD_NS)
        tap = _TapLink(link, started.reply)
        cycle = LinkCycle(host, tap)  # type: ignore[arg-type]

        def observed() -> np.ndarray | None:
            """The host's joint angles this period (None before it heard the robot)."""
            angles = host.measured_angles_rad()
            return None if angles is None else np.array(angles, float)

        lost: list[tuple[int, str]] = []  # (period, why) when the link went away

        def work(k: int) -> object:
            if k in skip:
                rows.append((k, None, None, observed(), False))
                return None
            previous = tap.last_seq
            try:
                stats = cycle(k)  # re-homing configuration included
            except LinkError as exc:  # the periods before it are kept (LinkLostError)
                lost.append((k, str(exc)))
                return STOP
            tap.classify(previous)
            frame = tap.last  # its message is made after the loop
            rows.append((k, frame, stats.tau_nm if stats is not None else None, observed(),
                         tap.on_stand(frame)))
            return None

        loop = RealTimeLoop(PERIOD_NS, cpu=cpu, rt_priority=rt_priority, pause_gc=False,
                            hold_cpu_latency=hold_cpu_latency)
        if on_start is not None:
            on_start()
        rewarm()
        report = loop.run(work, duration_ns)
        rows[:] = [(k, telemetry_message(f), tau, a, st) for k, f, tau, a, st in rows]
        return ident, report, link.stats, {"replies": dict(tap.replies),
                                           "identify_attempts": link.identify_attempts,
                                           "link_lost": lost[0] if lost else None}


#: (period, telemetry, torques, joint angles, telemetry measured while the stand held the
#: robot: the start-up's replies and the reply to period 0's request)
Row = tuple[int, Any, Any, "np.ndarray | None", bool]


def spec_joint_names(spec: BenchSpec) -> tuple[str, ...]:
    """The six joints of the spec's configuration, in unit order."""
    return JOINT_NAMES[spec.configuration]


def _warm_up(spec: BenchSpec, context: HostContext, angles0: np.ndarray,
             link: Link | None = None) -> Callable[[], None]:
    """Run a second controller of the same factory through its first periods on
    made-up telemetry (the stand's angles, as from a running robot) and keep it aside:
    every first call (lazy set-up, numba kernels loaded from their cache) happens here,
    not in the real-time loop (a 3 ms first period made it skip six).
    Both of the loop's paths: messages (:meth:`HostPort.step`) and word images
    (``step_image``, which the loop runs over a link), and ``link``'s framing on
    word images (a TELEMETRY reply decoded and a SETPOINTS request encoded by
    throwaway endpoints of the same framing: the link itself is not touched). The
    identify and start-up exchanges warm the link's message paths.

    Returns a function that runs the trial's word-image periods again (:data:`REWARM_PERIODS`
    of them, about 0.1 ms), called just before the loop: the start-up's exchanges
    between this warm-up and period 0 wait on the robot, and period 0 ran 3-4x the
    median of the periods after it on the caches they left.
    """
    trial = make_controller(controller_of(spec), context)
    trial.step(None, 0)
    for k in range(1, 4):
        setpoints, _stats = trial.step(telemetry_from_angles(angles0, seq=k), k)
        setpoints_message(setpoints)
    trial.pending_config()
    step_image = getattr(trial, "step_image", None)
    if step_image is None or link is None:
        return lambda: None
    tm_spec = messages.SPECS[messages.MsgType.TELEMETRY]
    counts = [int(c) & 0xFFFF for c in rad_to_counts(np.asarray(angles0, float))]
    framing = link.endpoint.framing
    robot_end, host_end = Endpoint(framing, "robot"), Endpoint(framing, "host")
    periods = itertools.count(4)  # the trial's period numbers, on from the warm-up's

    def image_periods(n: int) -> None:
        for _ in range(n):
            k = next(periods)
            msg = messages.Telemetry(0, 0, (0,) * regmap.N_UNITS,
                                     tuple(messages.JointTelemetry(angle=c, tick=k & 0xFFFF)
                                           for c in counts),
                                     messages.SensorTelemetry(tick=k & 0xFFFF))
            image = np.array(tm_spec.image(msg), np.uint16)
            _seq, units = robot_end.encode_image(messages.MsgType.TELEMETRY, image)
            for unit in units:
                host_end.feed_images(unit, 0)
            out, _stats = step_image(image, k, 0)
            host_end.encode_image(messages.MsgType.SETPOINTS, out)
        trial.pending_config()

    image_periods(3)
    return lambda: image_periods(REWARM_PERIODS)


#: The trial controller's word-image periods run again just before the loop (_warm_up).
REWARM_PERIODS = 3


def _recording(scenario: Scenario, spec: BenchSpec, context: HostContext,
               rows: list[Row]) -> tuple[dict[str, Any], Recorder]:
    """The recording from the kept periods (after the loop: not real time)."""
    rec = RunRecording(scenario.joint_names, capacity=max(1, len(rows)))
    host_signals = HostSignals(context.trajectory, spec.plant, spec.configuration)
    telemetry = TelemetrySignals()
    # a walk's sensor unit reports the world x of the centre of pressure: the ZMP too
    single = spec.configuration in ("single_support", "ground")
    for k, msg, tau_cmd, angle, on_stand in rows:
        telemetry.update(msg, on_stand)
        host = host_signals(k, angle, None)
        if tau_cmd is not None:
            host["tau_cmd_nm"] = np.asarray(tau_cmd)
        plant = telemetry.plant_stand_ins(host["q_meas_rad"], single)
        rec.row(k * PERIOD_NS, host, telemetry.units(), plant)
    return rec.recorder.as_arrays(), rec.recorder


def _summary(scenario: Scenario, spec: Any, host: Any, arrays: dict[str, Any], recorder: Recorder,
             rows: list[Row], report: LoopReport, st: Any,
             url: str, sha: str, missed: int, duration_ns: int,
             session: dict[str, Any]) -> dict[str, Any]:
    link = {
        **host_link_figures(st, host.stats),
        "deadline_misses": report.deadline_misses,
        "periods_skipped": report.periods_skipped,
        "host_missed_periods": missed, "timeouts": st.timeouts,
    }
    units = _unit_figures(scenario, arrays, rows, spec.unit.cpu.budget_cycles)
    lat_us = report.latency_ns / 1e3
    replies = session["replies"]
    realtime = {
        "identify_attempts": session["identify_attempts"],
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
        "replies": {**replies, "stale_share": (replies["older"] + replies["none"])
                    / max(sum(replies.values()), 1)},
        "setup": {"affinity": report.setup.affinity, "scheduler": report.setup.scheduler,
                  "gc": report.setup.gc, "timer_slack": report.setup.timer_slack,
                  "cpu_latency": report.setup.cpu_latency},
    }
    summary = build_summary(
        arrays, scenario, sim_time_ns=duration_ns, wall_time_s=report.wall_ns / 1e9,
        link_stats=link, unit_stats=units, log_sha256=sha, events=recorder.events,
        host_stats=host_figures(host),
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
    verdicts = evaluate_criteria(summary, scenario.criteria)
    for v in verdicts:
        if v["value"] is None or (isinstance(v["value"], dict) and None in v["value"].values()):
            v["passed"] = None
            v["reason"] = "not observable from the host over a link"
    summary["criteria"] = verdicts
    summary["passed"] = all(v["passed"] is not False for v in verdicts)
    return summary
