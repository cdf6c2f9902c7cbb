"""Fault kinds: one class each, owning its keys, validation, description and scheduling.

A fault is a frozen dataclass with integer-ns times (relative to the release
of the robot from its stand). Each class

* reads and validates its scenario keys (:meth:`Fault.read`: a ``[[faults]]``
  table of a scenario file, or the keyword arguments of a script's
  ``bench.inject(kind, ...)``, with the same messages);
* says what it is (:meth:`Fault.describe`) and what it writes to the events;
* schedules itself on a :class:`FaultTarget` (:meth:`Fault.schedule`): the
  in-process testbench, ``lucy-hil serve`` (robot and medium faults) or a host
  running over a link (host faults); a target without the part a fault acts on
  gets a note saying where the fault does apply.

:data:`FAULTS` is the registry (kind -> class): a new fault is one class here
and one line in it (docs/architecture.md, "Adding a fault").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from bus import params, regmap
from bus.medium import Medium, corrupter, lose_all
from firmware_py.params import AdcParams, CpuParams
from hil_tests.recorder import MUSCLE_FRONT_REAR, unit_names
from hil_tests.spec import CONFIGURATIONS, JOINT_NAMES
from hil_tests.tables import MAX_DURATION_S, MISSING, Context, Problems, Table, ns_of
from lucy_hil.errors import ParameterError, ScenarioError
from plant.params import PA_PER_BAR

if TYPE_CHECKING:
    from hil_tests.robot import EmulatedRobot

SIDES: tuple[str, ...] = ("front", "rear")
RAILS: tuple[str, ...] = ("high", "low")
#: Valve names of one muscle: its two inlets and four outlets (paper §3.4).
VALVES: tuple[str, ...] = ("inlet1", "inlet2", "outlet1", "outlet2", "outlet3", "outlet4")
#: The host period (faults that count periods use it), ns.
HOST_PERIOD_NS = params.PERIOD_NS


class FaultTarget(Protocol):
    """What a fault is scheduled on (the bench, serve, a host over a link).

    ``robot`` / ``medium`` are None when the target has no such part (a host over a
    link has no robot; serve has no host)."""

    @property
    def seed(self) -> int:
        """The run's seed (the corruption stream is derived from it)."""

    @property
    def adc(self) -> AdcParams:
        """The units' converter (the codes a stuck sensor reads)."""

    @property
    def robot(self) -> EmulatedRobot | None:
        """The emulated robot (plant, units), or None."""

    @property
    def medium(self) -> Medium | None:
        """The link's medium at the robot's connector, or None."""

    def at(self, t_ns: int, action: Callable[[int], None]) -> None:
        """Run ``action(t)`` at ``t_ns`` after the release (``t``: that time)."""

    def event(self, t_ns: int, text: str) -> None:
        """Note what happened at ``t_ns`` after the release (the run's events)."""

    def skip_host_periods(self, t_ns: int, periods: int, text: str) -> bool:
        """The host computes nothing for ``periods`` periods from ``t_ns`` (``text``: for
        the events); False when there is no host here."""


class RobotFaultTarget:
    """The :class:`FaultTarget` parts a run with an :class:`EmulatedRobot` shares (the
    testbench, serve): the spec's seed and converter, the robot's clock and events."""

    spec: Any
    robot: Any

    @property
    def seed(self) -> int:
        return int(self.spec.seed)

    @property
    def adc(self) -> AdcParams:
        adc: AdcParams = self.spec.unit.adc
        return adc

    def at(self, t_ns: int, action: Callable[[int], None]) -> None:
        """Run ``action(t)`` at ``t_ns`` after the release (before anyone samples)."""
        self.robot.at(t_ns, action)

    def event(self, t_ns: int, text: str) -> None:
        """Note what happened at ``t_ns`` after the release (the robot's events)."""
        self.robot.event(t_ns, text)


def _joint_index(name: str) -> int:
    for names in JOINT_NAMES.values():
        if name in names:
            return names.index(name)
    raise ParameterError(f"unknown joint {name!r}")


def _unit_index(name: str) -> int:
    if name == "sensor":
        return regmap.SENSOR_UNIT_INDEX
    return _joint_index(name)


def _muscle_channel(joint: str, side: str) -> int:
    """0 for muscle 1, 1 for muscle 2 of the joint: its ``side`` muscle."""
    k = _joint_index(joint)
    return MUSCLE_FRONT_REAR[k][SIDES.index(side)] - 2 * k


@dataclass(frozen=True)
class Fault:
    """Base of the fault kinds (module docstring)."""

    kind: ClassVar[str]
    #: What it acts on: "robot", "medium", "host" or "build" (fixed when the robot is built).
    side: ClassVar[str]
    at_ns: int

    @property
    def end_ns(self) -> int | None:
        """When it is over (None: lasts to the end of the run)."""
        return self.at_ns

    @classmethod
    def read(cls, t: Table, ctx: Context) -> Fault | None:  # pragma: no cover - abstract
        """The fault of a table whose ``kind`` was read (problems recorded in ``ctx``;
        None when a value is missing or bad)."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line: what, where, when."""
        return f"{self.kind} at {self.at_ns / 1e9:g} s"

    def schedule(self, target: FaultTarget) -> str | None:  # pragma: no cover - abstract
        """Schedule on ``target``; returns a note when it does not apply there."""
        raise NotImplementedError


def _at(t: Table) -> Any:
    return ns_of(t.number("at_s", lo=0.0, hi=MAX_DURATION_S))


def _duration_ns(t: Table, key: str = "duration_s", default: Any = MISSING,
                 lo_open: bool = True) -> Any:
    """A time span in s from ``key``, as integer ns (None when absent or bad)."""
    return ns_of(t.number(key, default, lo=0.0, hi=MAX_DURATION_S, lo_open=lo_open))


def _joint(t: Table, ctx: Context) -> Any:
    if ctx.configuration is None:
        t.skip("joint")
        return None
    names = JOINT_NAMES[ctx.configuration]
    other = [c for c in CONFIGURATIONS if c != ctx.configuration and t.data.get("joint") in
             JOINT_NAMES[c]]
    if other and t.data.get("joint") not in names:  # ground and suspended share names
        t.known.append("joint")
        t.problems.add(t.key("joint"), f"{t.data['joint']!r} is a joint of the {other[0]} "
                       f"configuration; this scenario is {ctx.configuration}: "
                       f"{', '.join(names)}")
        return None
    return t.string("joint", choices=names)


def _unit(t: Table, ctx: Context) -> Any:
    if ctx.configuration is None:
        t.skip("unit")
        return None
    return t.string("unit", choices=unit_names(JOINT_NAMES[ctx.configuration]))


def _robot_note(fault: Fault) -> str:
    return (f"{fault.kind} is a robot fault: not applied here (lucy-hil serve applies it, "
            f"or the in-process testbench)")


def _medium_note(fault: Fault) -> str:
    return (f"{fault.kind} is a link fault: not applied here (lucy-hil serve applies it on "
            f"the link it answers on, or the in-process testbench)")


def _while(target: FaultTarget, fault: Fault, duration_ns: int | None,
           start: Callable[[], None], stop: Callable[[], None], text: str,
           text_over: str) -> None:
    """``start`` at the fault's time, ``stop`` ``duration_ns`` later (never when None),
    each noted in the events."""
    def begin(t: int) -> None:
        start()
        target.event(t, text)

    def end(t: int) -> None:
        stop()
        target.event(t, text_over)
    target.at(fault.at_ns, begin)
    if duration_ns is not None:
        target.at(fault.at_ns + duration_ns, end)


# --- host ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HostMiss(Fault):
    """The host computes nothing for ``periods`` consecutive periods from ``at_ns``:
    no OUT transfer, the units keep the last setpoint (DPRAM, paper §3)."""

    kind: ClassVar[str] = "host_miss"
    side: ClassVar[str] = "host"
    periods: int

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.periods * HOST_PERIOD_NS

    @classmethod
    def read(cls, t: Table, ctx: Context) -> HostMiss:
        return cls(_at(t), t.number("periods", lo=1, hi=1_000_000, integer=True,
                                    unit="host periods"))

    def text(self) -> str:
        return f"host misses {self.periods} periods"

    def describe(self) -> str:
        return f"{self.text()} from {self.at_ns / 1e9:g} s"

    def schedule(self, target: FaultTarget) -> str | None:
        if not target.skip_host_periods(self.at_ns, self.periods, self.text()):
            return (f"{self.kind} is a host fault: not applied here (lucy-hil run --link "
                    f"applies it)")
        return None


# --- the link's medium -----------------------------------------------------------------------
@dataclass(frozen=True)
class UsbCorrupt(Fault):
    """From ``at_ns`` for ``duration_ns``, a random ``fraction`` of the link's units
    (both directions) get a corrupted bit (the CRC must catch them)."""

    kind: ClassVar[str] = "usb_corrupt"
    side: ClassVar[str] = "medium"
    duration_ns: int
    fraction: float

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.duration_ns

    @classmethod
    def read(cls, t: Table, ctx: Context) -> UsbCorrupt:
        return cls(_at(t), _duration_ns(t), t.number("fraction", lo=0.0, hi=1.0,
                                                     lo_open=True, unit=""))

    def describe(self) -> str:
        return (f"{self.fraction:.1%} of the link's units corrupted from {self.at_ns / 1e9:g} s "
                f"for {self.duration_ns / 1e6:g} ms")

    def schedule(self, target: FaultTarget) -> str | None:
        medium = target.medium
        if medium is None:
            return _medium_note(self)
        hook = corrupter(target.seed, self.fraction, medium.count_corrupted)
        text = f"{self.fraction:.1%} of {medium.unit_name} corrupted"

        def start() -> None:
            medium.fault = hook

        def stop() -> None:
            medium.fault = None
        _while(target, self, self.duration_ns, start, stop, text, text + ": over")
        return None


@dataclass(frozen=True)
class LinkLoss(Fault):
    """No unit crosses the link from ``at_ns`` for ``duration_ns`` (cable pulled)."""

    kind: ClassVar[str] = "link_loss"
    side: ClassVar[str] = "medium"
    duration_ns: int

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.duration_ns

    @classmethod
    def read(cls, t: Table, ctx: Context) -> LinkLoss:
        return cls(_at(t), _duration_ns(t))

    def text(self) -> str:
        return f"link lost for {self.duration_ns / 1e6:g} ms"

    def describe(self) -> str:
        return f"{self.text()} from {self.at_ns / 1e9:g} s"

    def schedule(self, target: FaultTarget) -> str | None:
        medium = target.medium
        if medium is None:
            return _medium_note(self)

        def start() -> None:
            medium.fault = lose_all

        def stop() -> None:
            medium.fault = None
        _while(target, self, self.duration_ns, start, stop, self.text(),
               self.text() + ": over")
        return None


# --- the robot -------------------------------------------------------------------------------
@dataclass(frozen=True)
class _MuscleFault(Fault):
    """A fault on one muscle of one joint (its front or rear one) for ``duration_ns``
    (None: to the end); a subclass adds what it acts on and ``duration_ns``."""

    side: ClassVar[str] = "robot"
    joint: str
    muscle: str  #: "front" or "rear"

    def __post_init__(self) -> None:
        _joint_index(self.joint)
        if self.muscle not in SIDES:
            raise ParameterError(f"{self.kind}: muscle must be one of {SIDES}, got "
                                 f"{self.muscle!r}")

    @property
    def joint_index(self) -> int:
        return _joint_index(self.joint)

    @property
    def muscle_channel(self) -> int:
        """0 = muscle 1, 1 = muscle 2 of the joint (plant, port and ADC order)."""
        return _muscle_channel(self.joint, self.muscle)

    @property
    def end_ns(self) -> int | None:
        duration: int | None = getattr(self, "duration_ns", None)
        return None if duration is None else self.at_ns + duration


@dataclass(frozen=True)
class ValveStuckOpen(_MuscleFault):
    """One valve of one muscle open whatever its driver is told, from ``at_ns``
    (for ``duration_ns``, or to the end when None)."""

    kind: ClassVar[str] = "valve_stuck_open"
    valve: str  #: one of :data:`VALVES`
    duration_ns: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.valve not in VALVES:
            raise ParameterError(f"valve_stuck_open: valve must be one of {VALVES}, got "
                                 f"{self.valve!r}")

    @property
    def port_mask(self) -> int:
        """The valve's bit in the joint unit's 12-bit port (``bus.regmap`` layout)."""
        group = regmap.INLET_MASK if self.valve.startswith("inlet") else regmap.OUTLET_MASK
        bits = [b for b in range(regmap.VALVES_PER_MUSCLE) if group >> b & 1]
        bit = bits[int(self.valve[-1]) - 1]
        return 1 << (regmap.VALVES_PER_MUSCLE * self.muscle_channel + bit)

    @classmethod
    def read(cls, t: Table, ctx: Context) -> ValveStuckOpen:
        return cls(_at(t), _joint(t, ctx), t.string("muscle", choices=SIDES),
                   t.string("valve", choices=VALVES), _duration_ns(t, default=None))

    def describe(self) -> str:
        return (f"{self.joint} {self.muscle} {self.valve} stuck open from "
                f"{self.at_ns / 1e9:g} s" + _for(self.duration_ns))

    def schedule(self, target: FaultTarget) -> str | None:
        robot = target.robot
        if robot is None:
            return _robot_note(self)
        faults = robot.units[self.joint_index].faults
        mask = self.port_mask

        def start() -> None:
            faults.valve_stuck_open_mask |= mask

        def stop() -> None:
            faults.valve_stuck_open_mask &= ~mask
        name = f"{self.joint} valves 0x{mask:03x}"
        _while(target, self, self.duration_ns, start, stop, f"{name} stuck open",
               f"{name} free again")
        return None


def _for(duration_ns: int | None) -> str:
    return "" if duration_ns is None else f" for {duration_ns / 1e6:g} ms"


@dataclass(frozen=True)
class SensorStuck(_MuscleFault):
    """One muscle's pressure converter reads a rail code from ``at_ns`` (for
    ``duration_ns``, or to the end when None)."""

    kind: ClassVar[str] = "sensor_stuck"
    rail: str  #: "high" or "low"
    duration_ns: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rail not in RAILS:
            raise ParameterError(f"sensor_stuck: rail must be one of {RAILS}, got "
                                 f"{self.rail!r}")

    def adc_code(self, adc: AdcParams | None = None) -> int:
        """The code the stuck converter returns: 0 or full scale."""
        return (adc or AdcParams()).max_code if self.rail == "high" else 0

    @classmethod
    def read(cls, t: Table, ctx: Context) -> SensorStuck:
        return cls(_at(t), _joint(t, ctx), t.string("muscle", choices=SIDES),
                   t.string("rail", choices=RAILS), _duration_ns(t, default=None))

    def describe(self) -> str:
        return (f"{self.joint} {self.muscle} pressure sensor stuck {self.rail} from "
                f"{self.at_ns / 1e9:g} s" + _for(self.duration_ns))

    def schedule(self, target: FaultTarget) -> str | None:
        robot = target.robot
        if robot is None:
            return _robot_note(self)
        faults = robot.units[self.joint_index].faults
        channel, code = self.muscle_channel, self.adc_code(target.adc)

        def start() -> None:
            faults.stick_sensor(channel, code)

        def stop() -> None:
            faults.stick_sensor(channel, None)
        name = f"{self.joint} pressure sensor {channel + 1}"
        _while(target, self, self.duration_ns, start, stop, f"{name} stuck at code {code}",
               f"{name} released")
        return None


@dataclass(frozen=True)
class SupplyDrop(Fault):
    """The supply falls from its pressure to ``to_gauge_pa`` over ``ramp_ns``
    (0: a step) starting at ``at_ns``."""

    kind: ClassVar[str] = "supply_drop"
    side: ClassVar[str] = "robot"
    to_gauge_pa: float
    ramp_ns: int = 0

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.ramp_ns

    @classmethod
    def read(cls, t: Table, ctx: Context) -> SupplyDrop:
        hi = ctx.supply_gauge_pa / PA_PER_BAR if ctx.supply_gauge_pa else None
        to_bar = t.number("to_bar", lo=0.0, hi=hi, hi_open=True,
                          unit="bar gauge, below the supply")
        to_pa: Any = None if to_bar is None else to_bar * PA_PER_BAR
        return cls(_at(t), to_pa, _duration_ns(t, "ramp_s", 0.0, lo_open=False))

    def describe(self) -> str:
        ramp = f" over {self.ramp_ns / 1e6:g} ms" if self.ramp_ns else ""
        return (f"supply falls to {self.to_gauge_pa / PA_PER_BAR:.2f} bar{ramp} at "
                f"{self.at_ns / 1e9:g} s")

    def schedule(self, target: FaultTarget) -> str | None:
        robot = target.robot
        if robot is None:
            return _robot_note(self)
        plant = robot.plant
        to_pa, ramp_ns = self.to_gauge_pa, self.ramp_ns

        def act(t: int) -> None:
            start = plant.supply_gauge_pa
            steps = max(1, ramp_ns // 1_000_000)  # 1 ms steps
            now = robot.now_ns
            for i in range(1, steps + 1):
                plant.set_supply_pressure(now + (ramp_ns * i) // steps,
                                          start + (to_pa - start) * i / steps)
            target.event(t, f"supply falls to {to_pa / 1e5:.2f} bar")
        target.at(self.at_ns, act)
        return None


@dataclass(frozen=True)
class EncoderGlitch(Fault):
    """``counts`` spurious flanks at one joint's decoder at ``at_ns`` (one-shot; the
    count keeps the slip: ``JointFaults.glitch_encoder``)."""

    kind: ClassVar[str] = "encoder_glitch"
    side: ClassVar[str] = "robot"
    joint: str
    counts: int

    def __post_init__(self) -> None:
        _joint_index(self.joint)

    @property
    def joint_index(self) -> int:
        return _joint_index(self.joint)

    @classmethod
    def read(cls, t: Table, ctx: Context) -> EncoderGlitch:
        return cls(_at(t), _joint(t, ctx), t.number("counts", lo=-32767, hi=32767,
                                                    integer=True, nonzero=True))

    def describe(self) -> str:
        return f"{self.joint} encoder glitch {self.counts:+d} counts at {self.at_ns / 1e9:g} s"

    def schedule(self, target: FaultTarget) -> str | None:
        robot = target.robot
        if robot is None:
            return _robot_note(self)
        faults = robot.units[self.joint_index].faults

        def act(t: int) -> None:
            faults.glitch_encoder(self.counts)
            target.event(t, f"{self.joint} encoder glitch {self.counts:+d}")
        target.at(self.at_ns, act)
        return None


@dataclass(frozen=True)
class UnitReset(Fault):
    """One unit (joint unit or the sensor unit) resets at ``at_ns`` (watchdog,
    brown-out); it boots and waits for the host's reset request."""

    kind: ClassVar[str] = "unit_reset"
    side: ClassVar[str] = "robot"
    unit: str

    def __post_init__(self) -> None:
        _unit_index(self.unit)

    @property
    def unit_index(self) -> int:
        return _unit_index(self.unit)

    @classmethod
    def read(cls, t: Table, ctx: Context) -> UnitReset:
        t.hints = {"joint": 'this fault takes unit = "<unit>" (a joint name or "sensor")'}
        return cls(_at(t), _unit(t, ctx))

    def describe(self) -> str:
        return f"{self.unit} unit resets at {self.at_ns / 1e9:g} s"

    def schedule(self, target: FaultTarget) -> str | None:
        robot = target.robot
        if robot is None:
            return _robot_note(self)
        unit = robot.all_units[self.unit_index]

        def act(t: int) -> None:
            unit.reset(robot.now_ns)
            target.event(t, f"{self.unit} unit reset")
        target.at(self.at_ns, act)
        return None


@dataclass(frozen=True)
class CrystalError(Fault):
    """One unit's crystal is ``ppm`` off for the whole run (> 0 runs fast:
    ``firmware_py.params.CpuParams.crystal_ppm``); built into the unit's clock."""

    kind: ClassVar[str] = "crystal_error"
    side: ClassVar[str] = "build"
    unit: str
    ppm: float

    def __post_init__(self) -> None:
        _unit_index(self.unit)

    @property
    def unit_index(self) -> int:
        return _unit_index(self.unit)

    @property
    def end_ns(self) -> int:
        return 0

    @classmethod
    def read(cls, t: Table, ctx: Context) -> CrystalError:
        t.hints = {"joint": 'this fault takes unit = "<unit>" (a joint name or "sensor")'}
        unit = _unit(t, ctx)
        ppm = t.number("ppm", lo=-10_000.0, hi=10_000.0, lo_open=True, hi_open=True,
                       nonzero=True)
        if "at_s" in t.data:
            t.known.append("at_s")
            ctx.problems.add(t.key("at_s"), "a crystal error lasts the whole run; remove at_s")
        if unit is not None and unit in ctx.crystal_units:
            ctx.problems.add(t.key("unit"), f"{unit!r} already has a crystal_error")
        if unit is not None:
            ctx.crystal_units.add(unit)
        if ppm is not None:
            try:
                CpuParams(crystal_ppm=ppm)
            except ParameterError as exc:
                ctx.problems.add(t.key("ppm"), str(exc))
        return cls(0, unit, ppm)

    def describe(self) -> str:
        return f"{self.unit} crystal {self.ppm:+g} ppm (the whole run)"

    def schedule(self, target: FaultTarget) -> str | None:
        return None  # built into the unit's clock (BenchSpec.crystal_ppm)


#: kind -> class: the fault registry (module docstring).
FAULTS: dict[str, type[Fault]] = {c.kind: c for c in (
    HostMiss, UsbCorrupt, LinkLoss, ValveStuckOpen, SensorStuck, SupplyDrop, EncoderGlitch,
    UnitReset, CrystalError)}


def read_fault(raw: Mapping[str, Any], prefix: str, ctx: Context) -> Fault | None:
    """One fault table (``prefix`` names it in messages: ``faults[2].``); None when it has
    a problem (recorded in ``ctx``)."""
    t = Table(raw, prefix, ctx.problems)
    before = len(ctx.problems.items)
    kind = t.string("kind", choices=tuple(FAULTS))
    if kind is None:
        return None
    try:
        fault = FAULTS[kind].read(t, ctx)
    except (ParameterError, TypeError):
        fault = None  # a value already reported missing or bad reached the constructor
    t.done()
    # A missing or bad value was recorded as a problem and read as None.
    return None if len(ctx.problems.items) > before or fault is None else fault


def fault_from_keys(kind: str, configuration: str, supply_gauge_pa: float,
                    **keys: Any) -> Fault:
    """The fault a script names by keyword arguments in the scenario file's keys and
    units (``at_s``, ``joint``, ``muscle``, ``duration_s``, ...), validated with the same
    messages; :class:`ScenarioError` when anything is wrong."""
    problems = Problems(f"{kind}(...)")
    ctx = Context(problems, configuration, supply_gauge_pa)
    fault = read_fault({"kind": kind, **keys}, "", ctx)
    problems.raise_if_any()
    if fault is None:  # pragma: no cover - every None comes with a problem
        raise ScenarioError(f"{kind}: not a valid fault")
    return fault
