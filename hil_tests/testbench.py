"""The testbench: plant, seven units, parallel bus, a link and the host on one clock.

Wiring (docs/architecture.md, "The data path of one period"):

* the robot side is an :class:`hil_tests.robot.EmulatedRobot`: every unit's ISR
  at its own phase and crystal, the plant (any :class:`plant.port.PlantPort`)
  brought to each ISR's instant; every 125 us the robot end of the link takes
  its turn (the FX2 gateway's microframe on ``emu://``, the CAN or serial gateway
  on ``can://virtual/...`` and ``serial://pty``) and performs the parallel-bus
  word cycles into the DPRAMs;
* the link is an in-process pair from the link registry (:func:`bus.scheme.pair_link`):
  the host's :class:`bus.link.Link` on this bench's virtual clock, the robot's
  gateway, and the :class:`bus.medium.Medium` between them where link faults act;
* every 500 us the host cycle reads the newest telemetry, steps the controller
  (any :class:`host_pc.port.HostPort`; the scenario's or ``--controller``'s) and
  sends its setpoints after a modelled compute/transfer latency;
* every host period one row of every signal is recorded
  (:class:`hil_tests.recording.RunRecording`); :meth:`Testbench.save` writes the
  run's log, summary and figures.

Start-up: the robot is held at the trajectory's initial state (a test stand)
while the host configures the units (gains, bang-bang levels, encoder
homing) and clears their power-on reset; at :attr:`Testbench.t_release_ns` the
plant is released and the trajectory's time starts. Times reported by the
bench are relative to the release.

Scripts drive it in virtual time (:meth:`Testbench.run_for_s`,
:meth:`Testbench.wait_for`) and inject faults at any moment with the scenario
file's keys and units (:meth:`Testbench.inject`, or one method per fault kind:
:meth:`Testbench.link_loss`, :meth:`Testbench.valve_stuck_open`, ...).

Same spec and seed -> bit-identical recordings: every random stream is
spawned from one :class:`numpy.random.SeedSequence`, and nothing read from
the wall clock enters the recordings.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from bus import regmap
from bus.gateway import SparseTurns
from bus.link import check_url, parse_url
from bus.medium import Medium
from bus.scheme import LinkPair, pair_link
from firmware_py.joint_unit import JointUnit
from hil_tests.faults import Fault, RobotFaultTarget, fault_from_keys
from hil_tests.listeners import attach_listener, stop_listeners
from hil_tests.recording import HostSignals, RunRecording, UnitSignals
from hil_tests.results import RunResult, bench_result
from hil_tests.robot import EmulatedRobot
from hil_tests.scheduler import PRIO_FAULT, PRIO_HOST, Scheduler
from hil_tests.spec import (
    PERIOD_NS,
    PREROLL_NS,
    BenchSpec,
    build_host,
    duration_ns_of,
    model_configuration,
    startup_config,
)
from host_pc.link_io import LinkCycle
from lucy_hil.errors import LinkError, ParameterError
from plant.mechanics import Mechanics
from plant.port import signal_rows

if TYPE_CHECKING:
    from hil_tests.scenario import Scenario

__all__ = ["BENCH_RATE_HZ", "PERIOD_NS", "PREROLL_NS", "BenchSpec", "Testbench",
           "check_bench_url"]

#: The bench runs the host cycle at this rate; a link opened for another rate is refused.
BENCH_RATE_HZ = 1_000_000_000 // PERIOD_NS


def check_bench_url(url: str) -> None:
    """Check that the bench can run ``url`` in process and deterministically: its
    parameters and bus load, its rate, and a medium the bench can pair itself
    (:class:`LinkError` saying what to use instead)."""
    u = parse_url(url)
    check_url(url)  # parameters and bus load (refused above 100 %, warned above 70 %)
    rate = int(u.params.get("rate_hz", BENCH_RATE_HZ))
    if rate != BENCH_RATE_HZ:
        hint = (" (raise the data phase instead: can://virtual/CHANNEL?fd=1&"
                "data_bitrate=10000000 carries it)" if u.scheme == "can" else "")
        raise LinkError(f"{url!r}: the testbench runs the host cycle at {BENCH_RATE_HZ} Hz, "
                        f"so its link must carry {BENCH_RATE_HZ} Hz, not rate_hz={rate}{hint}")


class Testbench(RobotFaultTarget):
    """One wired, deterministic emulated robot + host; drive it with :meth:`run_for_s`.

    The robot side is an :class:`hil_tests.robot.EmulatedRobot` (:attr:`robot`;
    :attr:`plant`, :attr:`units`, :attr:`sensor`, :attr:`bus` are its parts),
    the link an in-process :class:`bus.scheme.LinkPair` (:attr:`pair`: :attr:`link`,
    :attr:`gateway`, :attr:`medium`), the host a :class:`host_pc.port.HostPort`
    (:attr:`host`) given :attr:`context`. ``scenario``: the scenario the spec came
    from (its name and criteria for :meth:`save`). ``compiled_core=False``: an event
    per ISR instead of the robot core's spans; ``every_microframe``: the gateway's turn
    at every microframe, the idle ones too, instead of only those with anything to do
    (:class:`bus.gateway.SparseTurns`). Both give the same bytes; they are the
    references the faster paths are tested against.
    """

    __test__ = False  # not a pytest test class despite its name

    def __init__(self, spec: BenchSpec | None = None,
                 on_period: Callable[[Testbench, int], None] | None = None, *,
                 scenario: Scenario | None = None, record: bool = True,
                 compiled_core: bool = True, every_microframe: bool = False) -> None:
        self.spec = spec = spec or BenchSpec()
        self.scenario = scenario
        check_bench_url(spec.link_url)  # before anything is built
        self.sched = Scheduler()
        self.t_release_ns = PREROLL_NS
        self.context, self.host = build_host(spec)
        self.trajectory = self.context.trajectory
        self.estimated = self.context.estimated
        self.duration_ns = duration_ns_of(spec, self.trajectory)
        sched = weakref.ref(self.sched)  # the finalizer below must not keep the bench alive
        #: The in-process link: host end, robot end, the medium between.
        self.pair: LinkPair = pair_link(spec.link_url, lambda: sched().now_ns)  # type: ignore[union-attr]
        self._finalizer = weakref.finalize(self, self.pair.close)
        # --- the robot: plant on its stand, units, bus; the link's turn every 125 us
        # (the gateway's poll, bound: LinkPair.poll is RobotEnd.poll is the gateway's) ---
        gateway = self.pair.gateway
        sparse = (gateway if not every_microframe and isinstance(gateway, SparseTurns)
                  else None)
        self.robot = EmulatedRobot(spec, self.sched, self.trajectory.sample(0), gateway.poll,
                                   compiled_core=compiled_core, sparse=sparse)
        self.plant = self.robot.plant
        self.units = self.robot.units
        self.sensor = self.robot.sensor
        self.bus = self.robot.bus
        self.link: Any = self.pair.link
        self.gateway: Any = self.pair.gateway
        self._cycle = LinkCycle(self.host, self.link)
        self.on_period = on_period
        # --- host-side state ---------------------------------------------------------------
        self.host_skip_periods = 0  # fault: periods the host misses from now on
        self.host_missed = 0
        self.last_cycle_stats: Any = None
        #: ``(t_ns since the release, text)`` of the release and every fault.
        self.events: list[tuple[int, str]] = self.robot.events
        #: Every fault scheduled (the scenario's and the scripts').
        self.faults: list[Fault] = []
        self.wall_s = 0.0
        self._true_mechanics = Mechanics(spec.plant, model_configuration(  # type: ignore[arg-type]
            spec.configuration))
        # --- recording ---------------------------------------------------------------------
        self.recording: RunRecording | None = None
        if record:
            n = self.duration_ns // PERIOD_NS + 1
            # the references and the units' pressures are computed when the rows are read
            self._host_signals = HostSignals(self.trajectory, spec.plant, spec.configuration)
            self.recording = RunRecording(
                self.plant.joint_names, capacity=max(1, n), host=self._host_signals,
                units=UnitSignals(self.units, self.sensor),
                plant=signal_rows(self.plant))
            self._plant_group = self.recording.plant_group(self.plant)
        self._schedule(self.robot.angles0)

    def close(self) -> None:
        """Stop the python-can listeners (:meth:`add_listener`), release the link's medium
        (virtual CAN buses, the pty pair); the bench's figures stay readable. The medium
        is also released when the bench is garbage-collected."""
        stop_listeners(self.medium)
        self._finalizer()

    def __enter__(self) -> Testbench:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- wiring ----------------------------------------------------------------------------
    @property
    def medium(self) -> Medium:
        """The link's medium (link faults act here)."""
        return self.pair.medium

    def _schedule(self, angles0: Any) -> None:
        s = self.sched
        # Start-up: configuration with the homing offsets, then setpoints that clear reset.
        cfg = startup_config(self.spec, angles0)
        self.host.configure(cfg)
        s.at(0, lambda t: self.link.send(cfg), PRIO_HOST)
        s.at(2 * PERIOD_NS, lambda t: self.link.send(self.host.hold_setpoints()), PRIO_HOST)
        s.at(self.t_release_ns, self.robot.release, PRIO_FAULT)
        s.every(self.t_release_ns, PERIOD_NS, self._host_cycle, PRIO_HOST)

    def _host_cycle(self, t: int) -> None:
        if self.host_skip_periods > 0:
            self.host_skip_periods -= 1
            self.host_missed += 1
            self._probe(t)
            return
        # the newest telemetry in, the controller, the re-homing CONFIG and the setpoints
        # out after the modelled compute/transfer latency (host_pc.link_io.LinkCycle)
        self.last_cycle_stats = self._cycle.compute((t - self.t_release_ns) // PERIOD_NS)
        self.sched.at(t + self.spec.host_latency_ns, self._send_pending, PRIO_HOST)
        self._probe(t)

    def _send_pending(self, t: int) -> None:
        self._cycle.send_pending()

    def _probe(self, t: int) -> None:
        self.plant.advance_to(t)
        t_rel = t - self.t_release_ns
        if self.recording is not None and t_rel >= 0:  # recording starts at the release
            self._record(t_rel)
        if self.on_period is not None:
            self.on_period(self, t_rel)

    def _record(self, t_rel: int) -> None:
        # safe-state entries and exits are not events here: the run log derives them
        # from the recorded ``safe`` column (hil_tests.runlog), once
        rec = self.recording
        assert rec is not None
        host = self._host_signals.measured(self.host.measured_angles_rad(),
                                           self.last_cycle_stats)
        rec.row(t_rel, host, {}, self._plant_group())

    # --- running -------------------------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """Virtual time since the release (negative during start-up), ns."""
        return self.sched.now_ns - self.t_release_ns

    @property
    def t_s(self) -> float:
        """Virtual time since the release, s."""
        return self.t_ns * 1e-9

    def run_until(self, t_ns: int) -> None:
        """Run to ``t_ns`` (integer ns) after the release."""
        start = time.perf_counter()
        self.sched.run_until(t_ns + self.t_release_ns)
        self.plant.advance_to(self.sched.now_ns)
        self.wall_s += time.perf_counter() - start

    def run_for(self, duration_ns: int) -> None:
        """Run ``duration_ns`` (integer ns) of virtual time."""
        self.run_until(self.t_ns + duration_ns)

    def run(self) -> None:
        """Run the whole spec (its duration after the release)."""
        self.run_until(self.duration_ns)

    def run_until_s(self, t_s: float) -> None:
        """Run to ``t_s`` seconds after the release (virtual time)."""
        self.run_until(int(round(t_s * 1e9)))

    def run_for_s(self, duration_s: float) -> None:
        """Run ``duration_s`` seconds of virtual time."""
        self.run_for(int(round(duration_s * 1e9)))

    def wait_for(self, predicate: Callable[[Testbench], bool], timeout_s: float,
                 check_every_s: float = 0.0005) -> float:
        """Run until ``predicate(bench)`` holds; return the virtual time (s since release).

        Raises :class:`lucy_hil.errors.SimTimeoutError` (virtual time, distinct from a
        wall-clock timeout) when it does not hold within ``timeout_s``.
        """
        start = time.perf_counter()
        t = self.sched.run_until_true(lambda: predicate(self), int(round(timeout_s * 1e9)),
                                      int(round(check_every_s * 1e9)))
        self.plant.advance_to(self.sched.now_ns)
        self.wall_s += time.perf_counter() - start
        return (t - self.t_release_ns) * 1e-9

    def add_listener(self, listener: Any) -> Any:
        """Hand every CAN frame at the robot's connector to a python-can ``Listener``
        (``can.Printer()``, ``can.Logger("trace.blf")``, ...) from now on, stamped with
        the virtual time, on this bench's thread; it is stopped by :meth:`close`
        (:mod:`hil_tests.listeners`; a ``can://`` link only). Returns ``listener``."""
        attach_listener(self.medium, listener)
        return listener

    # --- faults: the FaultTarget of hil_tests.faults (seed, adc, at, event: shared) -----
    def skip_host_periods(self, t_ns: int, periods: int, text: str = "") -> bool:
        def act(t: int) -> None:
            self.host_skip_periods += periods
            self.event(t, text or f"host misses {periods} periods")
        self.at(t_ns, act)
        return True

    def apply(self, fault: Fault) -> Fault:
        """Schedule a fault (a scenario's, or one a script made); returns it."""
        if fault.side == "build":
            raise ParameterError(f"{fault.kind} is fixed when the robot is built: give it in "
                                 f"the scenario file")
        if fault.at_ns < self.t_ns:
            raise ParameterError(f"{fault.kind} at {fault.at_ns * 1e-9:g} s lies in the past "
                                 f"(the bench is at {self.t_s:g} s)")
        note = fault.schedule(self)
        if note is not None:  # pragma: no cover - the bench has host, robot and medium
            raise ParameterError(note)
        self.faults.append(fault)
        return fault

    def inject(self, kind: str, **keys: Any) -> Fault:
        """Inject a fault with the keys (and units) of a scenario's ``[[faults]]`` table,
        e.g. ``bench.inject("link_loss", at_s=0.2, duration_s=0.05)``; validated with the
        same messages (:class:`ScenarioError`). Times are seconds after the release."""
        fault = fault_from_keys(kind, self.spec.configuration,
                                self.spec.plant.pneumatics.supply_gauge_pa, **keys)
        return self.apply(fault)

    def host_miss(self, at_s: float, periods: int) -> Fault:
        """The host misses ``periods`` consecutive periods from ``at_s`` (sends nothing)."""
        return self.inject("host_miss", at_s=at_s, periods=periods)

    def link_loss(self, at_s: float, duration_s: float) -> Fault:
        """Every unit on the link's medium lost, both directions, for ``duration_s``
        (USB packets on ``emu://``, CAN frames on ``can://``, bytes on ``serial://``)."""
        return self.inject("link_loss", at_s=at_s, duration_s=duration_s)

    def usb_corrupt(self, at_s: float, duration_s: float, fraction: float) -> Fault:
        """A ``fraction`` of the units on the link's medium get one bit flipped (seeded)."""
        return self.inject("usb_corrupt", at_s=at_s, duration_s=duration_s, fraction=fraction)

    def valve_stuck_open(self, at_s: float, joint: str, muscle: str, valve: str,
                         duration_s: float | None = None) -> Fault:
        """One valve (``inlet1``..``outlet4``) of a joint's ``front``/``rear`` muscle
        stuck open from ``at_s`` (for ``duration_s``, or to the end)."""
        return self.inject("valve_stuck_open", at_s=at_s, joint=joint, muscle=muscle,
                           valve=valve, **_optional(duration_s=duration_s))

    def sensor_stuck(self, at_s: float, joint: str, muscle: str, rail: str,
                     duration_s: float | None = None) -> Fault:
        """A muscle's pressure converter reads its ``high``/``low`` rail from ``at_s``."""
        return self.inject("sensor_stuck", at_s=at_s, joint=joint, muscle=muscle, rail=rail,
                           **_optional(duration_s=duration_s))

    def supply_drop(self, at_s: float, to_bar: float, ramp_s: float = 0.0) -> Fault:
        """The supply falls to ``to_bar`` gauge (linearly over ``ramp_s``, 1 ms steps)."""
        return self.inject("supply_drop", at_s=at_s, to_bar=to_bar, ramp_s=ramp_s)

    def encoder_glitch(self, at_s: float, joint: str, counts: int) -> Fault:
        """``counts`` spurious encoder flanks on a joint at ``at_s``."""
        return self.inject("encoder_glitch", at_s=at_s, joint=joint, counts=counts)

    def unit_reset(self, at_s: float, unit: str) -> Fault:
        """A unit (a joint's, or ``"sensor"``) resets at ``at_s``."""
        return self.inject("unit_reset", at_s=at_s, unit=unit)

    # --- reading (scripts) -------------------------------------------------------------------
    def joint_index(self, joint: str | int) -> int:
        """Unit index of a joint named as in the reports (or an index 0..5)."""
        return self.robot.joint_index(joint)

    def unit(self, joint: str | int) -> JointUnit:
        """The joint unit driving ``joint`` (name or index)."""
        return self.units[self.joint_index(joint)]

    def in_safe_state(self, joint: str | int) -> bool:
        """Whether that joint's unit is in its safe state (ST_SAFE)."""
        return bool(self.unit(joint).status & regmap.ST_SAFE)

    def joint_angle_deg(self, joint: str | int) -> float:
        """The plant's true joint angle, degrees."""
        return math.degrees(self.plant.joint_pins(self.joint_index(joint))[0])

    def tracking_error_deg(self, joint: str | int) -> float:
        """True joint angle minus the trajectory's, degrees, now."""
        k = self.joint_index(joint)
        q_des = self.trajectory.sample(max(0, self.t_ns) // PERIOD_NS)[0]
        des = self._true_mechanics.joint_angles(q_des)[k]
        return math.degrees(self.plant.joint_pins(k)[0] - des)

    # --- results ---------------------------------------------------------------------------------
    def result(self, out_dir: str | Path | None = None, plots: bool = True) -> RunResult:
        """The run so far as a :class:`hil_tests.runner.RunResult` (summary, arrays,
        events), written to ``out_dir`` (run.mcap, summary.json, figures) when given."""
        return bench_result(self, out_dir, plots)

    def save(self, out_dir: str | Path, plots: bool = True) -> RunResult:
        """Write the run so far to ``out_dir``: run.mcap, summary.json (with the
        scenario's criteria), the figures, and bus.log (candump) on CAN."""
        return self.result(out_dir, plots)


def _optional(**keys: Any) -> dict[str, Any]:
    return {k: v for k, v in keys.items() if v is not None}
