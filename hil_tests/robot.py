"""The emulated robot: plant on its test stand, six joint units, the sensor unit,
the 16-bit parallel bus and the gateway's turn, on one scheduler.

:class:`EmulatedRobot` is everything behind the gateway (DESIGN.md, "Data path
of one 500 us period", steps 3-5) and nothing of the host: the in-process
:class:`hil_tests.testbench.Testbench` adds the host and the link's medium on
the same virtual clock, ``lucy-hil serve`` (:mod:`hil_tests.serve`) paces it by
the wall clock behind a real serial port, TCP socket or CAN bus.

Events it schedules (``hil_tests/scheduler.py``):

* every unit's ISR at its own phase and crystal (:meth:`JointUnit.next_isr_ns`):
  the plant is brought to the ISR's instant, the unit samples its pins (joint
  angle, muscle pressures; the sensor unit: ground force, centre of pressure,
  body angle) and its port change is handed to the plant at the instant the
  firmware writes it (the valves follow after their delay, in the plant). The
  units' ISRs run as one compiled span up to the next other event
  (:mod:`hil_tests.core`) when the plant allows it (the sensor unit's where its
  pins are LucyPlant's own), one event each otherwise: the same bytes either way;
* every 125 us, ``poll(t_ns, bus)``: the gateway's turn (the caller's), which
  performs the parallel-bus word cycles into the DPRAMs.

The plant is any :class:`plant.port.PlantPort` (``spec.plant_model``): the robot
side reaches it only through that port. It starts held at the trajectory's
initial state (a test stand); :meth:`release` lets it go. Robot-side faults
(:mod:`hil_tests.faults`: stuck valve, stuck sensor, supply drop, encoder
glitch, unit reset) are scheduled with :meth:`at`, times relative to the
release; before the release is known (``serve``: the host decides when it
starts) they wait and are scheduled when it happens.

Randomness: every unit's noise and the ISR phases come from
``numpy.random.SeedSequence(spec.seed)``, so the same spec and seed give the
same robot.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from bus import params, regmap
from bus.gateway import SparseTurns
from bus.parallel_bus import ParallelBus
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.sensor_unit import SensorPins, SensorUnit
from hil_tests.core import RobotCore, supports
from hil_tests.scheduler import PRIO_BUS, PRIO_FAULT, PRIO_UNIT_ISR, EventHandle, Scheduler
from hil_tests.spec import PERIOD_NS, BenchSpec
from host_pc.delta_p import DeltaPUnit
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.port import PlantPort, foot_force_source, make_plant

__all__ = ["MICROFRAME_NS", "PERIOD_NS", "EmulatedRobot", "Poll"]

MICROFRAME_NS = params.MICROFRAME_NS

#: ``poll(t_ns, bus)``: the gateway's turn every :data:`MICROFRAME_NS`.
Poll = Callable[[int, ParallelBus], Any]


class EmulatedRobot:
    """Plant + seven units + parallel bus + the gateway's turn, on ``sched``.

    ``initial``: the trajectory's first sample ``(q, w, wdot)`` (absolute
    angles, eq. 9), where the stand holds the robot and from which the
    muscles' start pressures follow (delta-p at the initial torques).
    ``poll`` is the gateway's turn, every microframe; ``sparse``: the gateway itself
    when it names the turns that have anything to do (:class:`bus.gateway.SparseTurns`,
    the FX2's): only those run (:meth:`_sparse_turns`). ``t_release_ns``: when the
    stand lets go (scheduled here), or None to call :meth:`release` later.
    ``compiled_core=False``: an event per ISR instead of the robot core's spans.
    """

    def __init__(self, spec: BenchSpec, sched: Scheduler,
                 initial: tuple[np.ndarray, np.ndarray, np.ndarray], poll: Poll,
                 t_release_ns: int | None = None, compiled_core: bool = True,
                 sparse: SparseTurns | None = None) -> None:
        self.spec = spec
        self.sched = sched
        self.poll = poll
        self._sparse = sparse
        seeds = np.random.SeedSequence(spec.seed).spawn(regmap.N_UNITS + 2)
        # --- plant, held at the trajectory's initial state ----------------------------
        self.plant: PlantPort = make_plant(spec.plant_model, spec.plant, spec.configuration)
        angles0, rates0, tau0 = self.plant.stand_pose(*initial)
        self.angles0 = angles0
        pre = DeltaPUnit(lucy_joints(spec.plant), spec.pm_pa,
                         spec.plant.muscle.max_gauge_pa).compute(angles0, tau0)
        p0 = np.empty(12)
        p0[0::2], p0[1::2] = pre.p1_des_pa, pre.p2_des_pa
        self._stand_state = (angles0, p0, rates0)
        self.plant.put_on_stand(*self._stand_state)  # held until the release
        # --- units and bus ------------------------------------------------------------
        phase_rng = np.random.default_rng(seeds[-1])
        self.units: list[JointUnit] = []
        for k in range(regmap.N_JOINT_UNITS):
            params = replace(spec.unit, cpu=replace(spec.unit.cpu,
                                                    crystal_ppm=spec.crystal_ppm[k]))
            self.units.append(JointUnit(params, k, np.random.default_rng(seeds[k]),
                                        first_isr_ns=int(phase_rng.integers(0, PERIOD_NS))))
        sparams = replace(spec.sensor, cpu=replace(spec.sensor.cpu,
                                                   crystal_ppm=spec.crystal_ppm[6]))
        self.sensor = SensorUnit(sparams, np.random.default_rng(seeds[6]),
                                 first_isr_ns=int(phase_rng.integers(0, PERIOD_NS)))
        #: The units and the plant in one compiled span (None: an ISR event each, for a
        #: plant that cannot join it, or ``compiled_core=False``).
        self.core = (RobotCore(self.units, self.plant, sched, self.sensor)
                     if compiled_core and supports(self.plant, self.units) else None)
        self.bus = ParallelBus([u.dpram for u in self.units] + [self.sensor.dpram])
        #: Release instant (virtual ns), None while the stand holds the robot.
        self.t_release_ns: int | None = None
        self._pending: list[tuple[int, Callable[[int], None]]] = []
        #: ``(t_ns since the release, text)`` of the release and every fault.
        self.events: list[tuple[int, str]] = []
        self._schedule()
        if t_release_ns is not None:
            self.t_release_ns = t_release_ns
            sched.at(t_release_ns, self.release, PRIO_FAULT)

    # --- wiring ----------------------------------------------------------------------------
    def _schedule(self) -> None:
        s = self.sched
        if self.core is None:
            for unit in self.units:
                self._chain(unit, self._make_isr(unit, JointPins()))
        if self.core is None or self.core.sensor is None:
            self._chain(self.sensor, self._make_sensor_isr())
        bus, poll, push = self.bus, self.poll, s.push
        if self._sparse is not None:
            self._sparse_turns(self._sparse)
            return

        def turn(t: int) -> None:  # the gateway's turn, re-armed every microframe
            poll(t, bus)
            push(t + MICROFRAME_NS, turn, PRIO_BUS)

        s.at(0, turn, PRIO_BUS)

    def _sparse_turns(self, gateway: SparseTurns) -> None:
        """The gateway's turns on the microframe grid, only those with anything to
        do: after each, the next one it names (``next_turn_ns``), and when the host
        queues a request (``on_input``) the first microframe that has not run yet.
        Every microframe left out would have returned at once, or only handed the
        host a reply, which whoever looks next has done first (``lazy_turns``: the
        FX2's IN packets), so the bytes are the same as with a turn every microframe
        (``tests/hil/test_core.py``); the robot core's spans between them join."""
        s, bus, poll = self.sched, self.bus, self.poll
        next_turn = gateway.next_turn_ns
        pending: list[EventHandle | None] = [None]

        def turn(t: int) -> None:
            pending[0] = None
            poll(t, bus)
            t_next = next_turn(t)
            if t_next is not None:
                pending[0] = s.at(t_next, turn, PRIO_BUS)

        def wake() -> None:  # a request queued now: the first microframe still to run
            now = s.now_ns
            t = -(-now // MICROFRAME_NS) * MICROFRAME_NS
            if t == now and not s.still_to_run(PRIO_BUS):
                t += MICROFRAME_NS
            handle = pending[0]
            if handle is not None:
                if handle.t_ns <= t:
                    return
                handle.cancel()
            pending[0] = s.at(t, turn, PRIO_BUS)

        def past(t: int) -> bool:  # the turn at t ran, or would have run, before now
            now = s.now_ns
            return t < now or (t == now and not s.still_to_run(PRIO_BUS))

        gateway.on_input(wake)
        gateway.lazy_turns(past)
        pending[0] = s.at(0, turn, PRIO_BUS)

    def _chain(self, unit: JointUnit | SensorUnit,
               body: Callable[[int], None]) -> None:
        """``unit``'s ISR events: ``body(t)`` at the unit's next ISR, re-armed after
        each. A reset restarts the unit's clock (its first ISR after the boot): it
        starts a new chain there and the pending event of the old one does nothing."""
        push, at = self.sched.push, self.sched.at
        clock = unit.clock
        chains = [0]

        def start() -> None:
            chains[0] += 1
            this = chains[0]

            def isr(t: int) -> None:
                if chains[0] == this:
                    body(t)
                    push(clock.next_isr_ns, isr, PRIO_UNIT_ISR)

            at(clock.next_isr_ns, isr, PRIO_UNIT_ISR)

        unit.on_restart = start
        start()

    def _make_isr(self, unit: JointUnit, pins: JointPins) -> Callable[[int], None]:
        """Joint unit ``unit``'s ISR (the per-event path, :meth:`_chain`): bring the
        plant to ``t``, set the pins (encoder angle, absolute pressures), run the
        unit, hand its port to the plant. Runs ~12 000 times per simulated second:
        everything it needs is bound here, once."""
        plant = self.plant
        k = unit.unit
        advance_to, joint_pins = plant.advance_to, plant.joint_pins
        command_valves, unit_isr = plant.command_valves, unit.isr

        def isr(t: int) -> None:
            advance_to(t)
            pins.angle_rad, pins.p1_abs_pa, pins.p2_abs_pa = joint_pins(k)
            port, t_port = unit_isr(t, pins)
            t_plant = plant.t_ns
            command_valves(t_port if t_port > t_plant else t_plant, k, port)

        return isr

    def _make_sensor_isr(self) -> Callable[[int], None]:
        """The sensor unit's ISR (as :meth:`_make_isr`)."""
        plant, sensor = self.plant, self.sensor
        advance_to, sensor_pins, sensor_isr = plant.advance_to, plant.sensor_pins, sensor.isr
        feet = foot_force_source(plant)
        pins = SensorPins()

        def isr(t: int) -> None:
            advance_to(t)
            pins.fx_n, pins.fy_n, pins.cop_x_m, pins.body_angle_rad = sensor_pins()
            pins.fy_left_n, pins.fy_right_n = feet(pins.fy_n)
            sensor_isr(t, pins)

        return isr

    def release(self, t: int) -> None:
        """The stand lets the robot go at ``t`` (now); pending faults are scheduled."""
        self.plant.advance_to(t)
        self.plant.release()
        if self.t_release_ns is None or self.t_release_ns != t:
            self.t_release_ns = t
        self.events.append((t - self.t_release_ns, "release"))
        pending, self._pending = self._pending, []
        for t_rel, action in pending:
            self.at(t_rel, action)

    def restand(self, t: int) -> None:
        """Back on the stand at ``t`` (now), as an operator puts the robot back between
        two runs: the plant is set to its initial pose, rates and start pressures and
        held, and every unit is power-cycled (its encoder counts from the stand's
        pose again, so the start-up's homing holds). A later :meth:`release` starts
        it as the first did; the scenario's faults belonged to the first run."""
        self.plant.advance_to(t)
        self.plant.put_on_stand(*self._stand_state)
        for unit in self.all_units:
            unit.reset(t)
        self.t_release_ns = None

    @property
    def released(self) -> bool:
        return self.t_release_ns is not None and self.sched.now_ns >= self.t_release_ns

    @property
    def all_units(self) -> list[JointUnit | SensorUnit]:
        return [*self.units, self.sensor]

    @property
    def now_ns(self) -> int:
        """The robot's virtual time (the scheduler's), ns."""
        return self.sched.now_ns

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.plant.joint_names

    # --- faults and events (times relative to the release) ------------------------------------
    def at(self, t_ns: int, action: Callable[[int], None]) -> None:
        """Run ``action(t)`` at ``t_ns`` after the release (before anyone samples);
        before the release is known it waits for it."""
        if self.t_release_ns is None:
            self._pending.append((t_ns, action))
            return
        t0 = self.t_release_ns
        self.sched.at(t_ns + t0, lambda t: action(t - t0), PRIO_FAULT)

    def event(self, t_ns: int, text: str) -> None:
        """Note what happened at ``t_ns`` after the release (:attr:`events`)."""
        self.events.append((t_ns, text))

    def joint_index(self, joint: str | int) -> int:
        """Unit index of a joint named as in the reports (or an index 0..5)."""
        names = self.plant.joint_names
        if isinstance(joint, int) and not isinstance(joint, bool) and 0 <= joint < len(names):
            return joint
        if joint in names:
            return names.index(joint)  # type: ignore[arg-type]
        raise ParameterError(f"unknown joint {joint!r}; valid: {', '.join(names)} "
                             f"(or an index 0..{len(names) - 1})")


