"""Scenario files: TOML, validated on load into frozen dataclasses (docs/scenarios.md).

:func:`load_scenario` reads a file (``tomllib``), applies the command line's
overrides (``--seed``, ``--duration``, ``--link``), checks every key and
value and returns a :class:`Scenario`. Every problem found is reported in one
:class:`~lucy_hil.errors.ScenarioError` whose lines name the file, the dotted
key (``faults[2].at_s``) and what is allowed: unknown keys (with the key
meant, when the unit suffix is wrong or missing: ``duration_ms`` ->
``duration_s``), missing values, wrong types, out-of-range numbers, joint
names that the configuration does not have, criteria key paths that
summary.json does not have.

Keys carry their unit (``_s``, ``_ms``, ``_m``, ``_m_per_s``, ``_bar``,
``_kg``, ``_ppm``, ``_counts``, ...); values are converted once, here, to
the SI units and integer nanoseconds used inside. Defaults come from the
components' own parameter dataclasses (``host_pc.gait``,
``host_pc.computed_torque``, ``plant.params``, ``firmware_py.params``), and
the objects they build are validated by those classes at load time too.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, Literal

from bus import regmap
from bus.link import DEFAULT_URL, check_url
from firmware_py.params import AdcParams, ControlParams, CpuParams, ki_q12, kp_q8
from hil_tests.recorder import MUSCLE_FRONT_REAR, unit_names
from hil_tests.summary import Criterion, check_signal_path
from host_pc.computed_torque import Gains
from host_pc.cycle import HostConfig
from host_pc.gait import PM_SIMULATION_PA, PM_SUSPENDED_PA, SUSPENDED_GAIT, GaitParameters
from lucy_hil.errors import LucyHilError, ParameterError, ScenarioError
from plant.mechanics import CONFIGURATIONS, JOINT_NAMES
from plant.params import PA_PER_BAR, PlantParams

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000
#: Longest run a scenario may ask for, s.
MAX_DURATION_S = 600.0
#: The host period (faults that count periods use it), ns.
HOST_PERIOD_NS = HostConfig().period_ns

Side = Literal["front", "rear"]
SIDES: tuple[str, ...] = ("front", "rear")
RAILS: tuple[str, ...] = ("high", "low")
#: Valve names of one muscle: its two inlets and four outlets (paper §3.4).
VALVES: tuple[str, ...] = ("inlet1", "inlet2", "outlet1", "outlet2", "outlet3", "outlet4")

#: Unit suffixes a key may carry, longest first, and what they mean.
UNIT_SUFFIXES: dict[str, str] = dict(sorted({
    "_mbar_per_count_s": "mbar per encoder count per second",
    "_mbar_per_count": "mbar per encoder count",
    "_rad_s": "rad/s", "_per_s2": "1/s^2", "_per_s": "1/s", "_m_per_s": "m/s",
    "_mps": "m/s", "_kmh": "km/h", "_counts": "encoder counts", "_ppm": "parts per million",
    "_ppb": "parts per billion", "_mbar": "mbar", "_bar": "bar gauge", "_psi": "psi",
    "_kpa": "kPa", "_pa": "Pa", "_kg": "kg", "_g": "g", "_ns": "nanoseconds",
    "_us": "microseconds", "_ms": "milliseconds", "_s": "seconds", "_min": "minutes",
    "_mm": "millimetres", "_cm": "centimetres", "_m": "metres", "_deg": "degrees",
    "_rad": "radians", "_pct": "percent", "_percent": "percent", "_hz": "Hz",
    "_periods": "host periods",
}.items(), key=lambda kv: -len(kv[0])))


def split_unit(key: str) -> tuple[str, str | None]:
    """``"duration_ms"`` -> ``("duration", "_ms")``; without a known unit ``(key, None)``."""
    for suffix in UNIT_SUFFIXES:
        if key.endswith(suffix) and len(key) > len(suffix):
            return key[: -len(suffix)], suffix
    return key, None


# --- the dataclasses ---------------------------------------------------------------------
@dataclass(frozen=True)
class ModelErrors:
    """Errors of the host's model of the robot, as fractions (paper §4.3: mass and
    centre of gravity 5 %, inertia 10 %, force functions 5 %);
    :meth:`plant.params.PlantParams.with_errors`."""

    mass: float = 0.0
    com: float = 0.0
    inertia: float = 0.0
    force: float = 0.0


@dataclass(frozen=True)
class PlantSettings:
    """What a scenario changes of the plant's parameters."""

    valve_delay_ns: int
    supply_gauge_pa: float
    hysteresis: bool
    upper_body_mass_kg: float

    @classmethod
    def default(cls) -> PlantSettings:
        p = PlantParams.default()
        return cls(p.valves.delay_ns, p.pneumatics.supply_gauge_pa, p.muscle.hysteresis_enabled,
                   p.body.links[2].mass_kg)

    def apply(self, params: PlantParams) -> PlantParams:
        """``params`` with these settings."""
        links = list(params.body.links)
        links[2] = replace(links[2], mass_kg=self.upper_body_mass_kg)
        return replace(
            params,
            body=replace(params.body, links=tuple(links)),
            muscle=replace(params.muscle, hysteresis_enabled=self.hysteresis),
            pneumatics=replace(params.pneumatics, supply_gauge_pa=self.supply_gauge_pa),
            valves=replace(params.valves, delay_ns=self.valve_delay_ns))


@dataclass(frozen=True)
class ControlSettings:
    """The host's gains (eq. 3) and the units' local control (eq. 8, §3.4).

    ``None`` keeps the component's default (``HostConfig``, ``ControlParams``).
    """

    kp_per_s2: float
    kd_per_s: float
    observer_bandwidth_rad_s: float | None = None
    pi_enable: bool = True
    local_kp_mbar_per_count: float | None = None
    local_ki_mbar_per_count_s: float | None = None
    bang_bang_mbar: tuple[int, int, int] | None = None
    safe_timeout_ms: float | None = None

    @property
    def gains(self) -> Gains:
        """Eq. 3's K_p = w^2, K_d = 2 zeta w as :class:`host_pc.computed_torque.Gains`."""
        w = math.sqrt(self.kp_per_s2)
        return Gains(natural_frequency_rad_s=w, damping_ratio=self.kd_per_s / (2.0 * w))


# --- faults --------------------------------------------------------------------------------
@dataclass(frozen=True)
class HostMiss:
    """The host computes nothing for ``periods`` consecutive periods from ``at_ns``:
    no OUT transfer, the units keep the last setpoint (DPRAM, paper §3)."""

    kind: ClassVar[str] = "host_miss"
    at_ns: int
    periods: int

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.periods * HOST_PERIOD_NS


@dataclass(frozen=True)
class UsbCorrupt:
    """From ``at_ns`` for ``duration_ns``, a random ``fraction`` of the link's frames
    (both directions) get a corrupted byte (the CRC must catch them)."""

    kind: ClassVar[str] = "usb_corrupt"
    at_ns: int
    duration_ns: int
    fraction: float

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.duration_ns


@dataclass(frozen=True)
class LinkLoss:
    """No frame crosses the link from ``at_ns`` for ``duration_ns`` (cable pulled)."""

    kind: ClassVar[str] = "link_loss"
    at_ns: int
    duration_ns: int

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.duration_ns


def _muscle_channel(joint_index: int, side: str) -> int:
    """0 for muscle 1, 1 for muscle 2 of the joint: the ``side`` muscle."""
    return MUSCLE_FRONT_REAR[joint_index][SIDES.index(side)] - 2 * joint_index


@dataclass(frozen=True)
class ValveStuckOpen:
    """One valve of one muscle open whatever its driver is told, from ``at_ns``
    (for ``duration_ns``, or to the end when None)."""

    kind: ClassVar[str] = "valve_stuck_open"
    at_ns: int
    joint: str
    joint_index: int
    muscle: str  #: "front" or "rear"
    valve: str  #: one of :data:`VALVES`
    duration_ns: int | None = None

    @property
    def muscle_channel(self) -> int:
        """0 = muscle 1, 1 = muscle 2 of the joint (plant and port order)."""
        return _muscle_channel(self.joint_index, self.muscle)

    @property
    def port_mask(self) -> int:
        """The valve's bit in the joint unit's 12-bit port (``bus.regmap`` layout)."""
        group = regmap.INLET_MASK if self.valve.startswith("inlet") else regmap.OUTLET_MASK
        bits = [b for b in range(regmap.VALVES_PER_MUSCLE) if group >> b & 1]
        bit = bits[int(self.valve[-1]) - 1]
        return 1 << (regmap.VALVES_PER_MUSCLE * self.muscle_channel + bit)

    @property
    def end_ns(self) -> int | None:
        return None if self.duration_ns is None else self.at_ns + self.duration_ns


@dataclass(frozen=True)
class SensorStuck:
    """One muscle's pressure converter reads a rail code from ``at_ns`` (for
    ``duration_ns``, or to the end when None)."""

    kind: ClassVar[str] = "sensor_stuck"
    at_ns: int
    joint: str
    joint_index: int
    muscle: str  #: "front" or "rear"
    rail: str  #: "high" or "low"
    duration_ns: int | None = None

    @property
    def muscle_channel(self) -> int:
        """ADC channel: 0 = muscle 1, 1 = muscle 2 (``JointFaults.stick_sensor``)."""
        return _muscle_channel(self.joint_index, self.muscle)

    def adc_code(self, adc: AdcParams | None = None) -> int:
        """The code the stuck converter returns: 0 or full scale."""
        return (adc or AdcParams()).max_code if self.rail == "high" else 0

    @property
    def end_ns(self) -> int | None:
        return None if self.duration_ns is None else self.at_ns + self.duration_ns


@dataclass(frozen=True)
class SupplyDrop:
    """The supply falls from its pressure to ``to_gauge_pa`` over ``ramp_ns``
    (0: a step) starting at ``at_ns``."""

    kind: ClassVar[str] = "supply_drop"
    at_ns: int
    to_gauge_pa: float
    ramp_ns: int = 0

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.ramp_ns


@dataclass(frozen=True)
class EncoderGlitch:
    """``counts`` spurious flanks at one joint's decoder at ``at_ns`` (one-shot; the
    count keeps the slip: ``JointFaults.glitch_encoder``)."""

    kind: ClassVar[str] = "encoder_glitch"
    at_ns: int
    joint: str
    joint_index: int
    counts: int

    @property
    def end_ns(self) -> int:
        return self.at_ns


@dataclass(frozen=True)
class UnitReset:
    """One unit (joint unit or the sensor unit) resets at ``at_ns`` (watchdog,
    brown-out); it boots and waits for the host's reset request."""

    kind: ClassVar[str] = "unit_reset"
    at_ns: int
    unit: str
    unit_index: int

    @property
    def end_ns(self) -> int:
        return self.at_ns


@dataclass(frozen=True)
class CrystalError:
    """One unit's crystal is ``ppm`` off for the whole run (> 0 runs fast:
    ``firmware_py.params.CpuParams.crystal_ppm``)."""

    kind: ClassVar[str] = "crystal_error"
    unit: str
    unit_index: int
    ppm: float
    at_ns: int = 0

    @property
    def end_ns(self) -> int:
        return 0


Fault = (HostMiss | UsbCorrupt | LinkLoss | ValveStuckOpen | SensorStuck | SupplyDrop
         | EncoderGlitch | UnitReset | CrystalError)
FAULT_KINDS: dict[str, type[Any]] = {c.kind: c for c in (
    HostMiss, UsbCorrupt, LinkLoss, ValveStuckOpen, SensorStuck, SupplyDrop, EncoderGlitch,
    UnitReset, CrystalError)}


# --- the scenario ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Times are integer ns, pressures Pa gauge.

    ``duration_ns`` None: run for the gait's duration (the trajectory's); the
    wiring then calls :meth:`check_timing` with it. ``cycles`` is the number
    of suspended gait cycles (None in single support). ``pm_pa``: the mean
    pressure of each joint in unit order.
    """

    name: str
    description: str
    source: str  #: the file (or "<string>") it came from, for messages
    configuration: str  #: "single_support" or "suspended"
    seed: int
    duration_ns: int | None
    link: str
    model_errors: ModelErrors
    plant: PlantSettings
    gait: GaitParameters
    pm_pa: tuple[float, ...]
    cycles: int | None
    control: ControlSettings
    faults: tuple[Fault, ...] = ()
    criteria: tuple[Criterion, ...] = ()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The six joints in unit order (``plant.mechanics.JOINT_NAMES``)."""
        return JOINT_NAMES[self.configuration]

    @property
    def unit_names(self) -> tuple[str, ...]:
        """The seven units: the joints, then ``"sensor"``."""
        return unit_names(self.joint_names)

    @property
    def duration_s(self) -> float | None:
        return None if self.duration_ns is None else self.duration_ns / NS_PER_S

    def plant_params(self, base: PlantParams | None = None) -> PlantParams:
        """The true plant's parameters: ``base`` (default Table 1) with :attr:`plant`."""
        return self.plant.apply(base or PlantParams.default())

    def estimated_params(self, base: PlantParams | None = None) -> PlantParams:
        """The host's model: :meth:`plant_params` with :attr:`model_errors` applied."""
        e = self.model_errors
        return self.plant_params(base).with_errors(e.mass, e.com, e.inertia, e.force)

    def host_config(self) -> HostConfig:
        """The host cycle's settings: pm per joint, gains, observer, local PI on/off."""
        c = self.control
        config = HostConfig(pm_pa=self.pm_pa, gains=c.gains, pi_enable=c.pi_enable)
        if c.observer_bandwidth_rad_s is not None:
            config = replace(config, observer_bandwidth_rad_s=c.observer_bandwidth_rad_s)
        return config

    def unit_control(self, base: ControlParams | None = None) -> ControlParams:
        """The joint units' local control (PI gains, bang-bang levels, safe timeout)."""
        c = self.control
        changes: dict[str, int] = {}
        if c.local_kp_mbar_per_count is not None:
            changes["kp_q8"] = kp_q8(c.local_kp_mbar_per_count)
        if c.local_ki_mbar_per_count_s is not None:
            changes["ki_q12"] = ki_q12(c.local_ki_mbar_per_count_s)
        if c.bang_bang_mbar is not None:
            changes.update(zip(("bb_close_mbar", "bb_one_mbar", "bb_all_mbar"),
                               c.bang_bang_mbar, strict=True))
        if c.safe_timeout_ms is not None:
            changes["safe_timeout_periods"] = round(c.safe_timeout_ms * NS_PER_MS
                                                    / CpuParams().isr_period_ns)
        return replace(base or ControlParams(), **changes)

    def crystal_ppm(self) -> tuple[float, ...]:
        """Crystal error of each of the seven units, ppm (0 unless a crystal_error fault)."""
        ppm = [0.0] * len(self.unit_names)
        for f in self.faults:
            if isinstance(f, CrystalError):
                ppm[f.unit_index] = f.ppm
        return tuple(ppm)

    def timed_faults(self) -> tuple[Fault, ...]:
        """The faults that happen at an instant (all but crystal errors), by time."""
        return tuple(sorted((f for f in self.faults if not isinstance(f, CrystalError)),
                            key=lambda f: f.at_ns))

    def error(self, key: str, problem: str) -> ScenarioError:
        """A :class:`ScenarioError` about ``key`` of this scenario (e.g. for the
        wiring to turn a ``GaitInfeasibleError`` into ``gait.<parameter>``)."""
        return ScenarioError(f"{self.source}: {key}: {problem}")

    def check_timing(self, duration_ns: int) -> None:
        """Every fault starts before the end of a run of ``duration_ns`` and one with a
        duration also ends by then (ScenarioError naming the fault)."""
        problems = _timing_problems(self.faults, duration_ns, "the gait's duration")
        if problems:
            raise _scenario_error(self.source, problems)


def _timing_problems(faults: Sequence[Fault], duration_ns: int,
                     what: str) -> list[tuple[str, str]]:
    out = []
    for i, f in enumerate(faults):
        if isinstance(f, CrystalError):
            continue
        if f.at_ns >= duration_ns:
            out.append((f"faults[{i}].at_s", f"{f.at_ns / NS_PER_S:g} s is not before the end "
                        f"of the run ({what}: {duration_ns / NS_PER_S:g} s)"))
        elif f.end_ns is not None and f.end_ns > duration_ns:
            out.append((f"faults[{i}]", f"ends at {f.end_ns / NS_PER_S:g} s, after the end of "
                        f"the run ({what}: {duration_ns / NS_PER_S:g} s)"))
    return out


def _scenario_error(source: str, problems: Sequence[tuple[str, str]]) -> ScenarioError:
    if len(problems) == 1:
        key, msg = problems[0]
        return ScenarioError(f"{source}: {key}: {msg}")
    lines = [f"{source}: {len(problems)} problems:"]
    lines += [f"  {key}: {msg}" for key, msg in problems]
    return ScenarioError("\n".join(lines))


# --- reading -------------------------------------------------------------------------------
_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               list: "an array", dict: "a table"}
_MISSING = object()
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _describe(value: Any) -> str:
    for t, name in _TYPE_NAMES.items():
        if type(value) is t:
            return f"{value!r} ({name.split(' ', 1)[1]})"
    return f"{value!r} ({type(value).__name__})"


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool,
                unit: str) -> str:
    unit = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return (f"{'>' if lo_open else '>='} {lo:g} and {'<' if hi_open else '<='} "
                f"{hi:g}{unit}")
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}{unit}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}{unit}"
    return "any value"


class _Problems:
    """Collects (key, message) pairs; all are reported together."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.items: list[tuple[str, str]] = []

    def add(self, key: str, message: str) -> None:
        self.items.append((key, message))

    def raise_if_any(self) -> None:
        if self.items:
            raise _scenario_error(self.source, self.items)


class _Table:
    """Reads one TOML table key by key; :meth:`done` reports the keys nobody read.

    ``origin`` maps a key to where its value came from when not the file
    (``--seed``).
    """

    def __init__(self, data: Mapping[str, Any], prefix: str, problems: _Problems,
                 origin: Mapping[str, str] | None = None,
                 hints: Mapping[str, str] | None = None) -> None:
        self.data = data
        self.prefix = prefix
        self.problems = problems
        self.origin = origin or {}
        self.hints = hints or {}
        self.known: list[str] = []

    def key(self, name: str) -> str:
        full = f"{self.prefix}{name}"
        return f"{full} (from {self.origin[name]})" if name in self.origin else full

    def _get(self, name: str, required: bool) -> Any:
        self.known.append(name)
        if name not in self.data:
            if required:
                self.problems.add(self.key(name), "missing; it is required")
            return _MISSING
        return self.data[name]

    def string(self, name: str, default: Any = _MISSING, choices: Sequence[str] = (),
               what: str = "") -> Any:
        value = self._get(name, default is _MISSING)
        if value is _MISSING:
            return None if default is _MISSING else default
        if not isinstance(value, str):
            self.problems.add(self.key(name), f"must be a string{what}, got {_describe(value)}")
            return None
        if choices and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.problems.add(self.key(name), f"{value!r} is not one of "
                              f"{', '.join(map(repr, choices))}{hint}")
            return None
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> Any:
        value = self._get(name, default is _MISSING)
        if value is _MISSING:
            return None if default is _MISSING else default
        if not isinstance(value, bool):
            self.problems.add(self.key(name), f"must be true or false, got {_describe(value)}")
            return None
        return value

    def number(self, name: str, default: Any = _MISSING, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
               integer: bool = False, nonzero: bool = False, unit: str | None = None) -> Any:
        """A number (``integer``: an integer) within the range; None on a problem."""
        value = self._get(name, default is _MISSING)
        if value is _MISSING:
            return None if default is _MISSING else default
        unit = UNIT_SUFFIXES.get(split_unit(name)[1] or "", "") if unit is None else unit
        kind = "an integer" if integer else "a number"
        in_unit = f" of {unit}" if unit else ""
        allowed = _range_text(lo, hi, lo_open, hi_open, unit)
        ok_type = (isinstance(value, int) if integer else isinstance(value, int | float))
        if isinstance(value, bool) or not ok_type:
            self.problems.add(self.key(name), f"must be {kind}{in_unit} ({allowed}), "
                              f"got {_describe(value)}")
            return None
        if not integer and not math.isfinite(value):
            self.problems.add(self.key(name), f"must be a finite number, got {value}")
            return None
        bad = ((lo is not None and (value <= lo if lo_open else value < lo))
               or (hi is not None and (value >= hi if hi_open else value > hi)))
        if bad or (nonzero and value == 0):
            allowed += ", not 0" if nonzero else ""
            self.problems.add(self.key(name), f"{value:g} is out of range; allowed: {allowed}")
            return None
        return int(value) if integer else float(value)

    def table(self, name: str) -> Mapping[str, Any] | None:
        """A sub-table ({} when absent); None (and a problem) when not a table."""
        value = self._get(name, False)
        if value is _MISSING:
            return {}
        if not isinstance(value, dict):
            self.problems.add(self.key(name), f"must be a table ([{self.prefix}{name}]), got "
                              f"{_describe(value)}")
            return None
        return value

    def array_of_tables(self, name: str) -> list[Mapping[str, Any]]:
        value = self._get(name, False)
        if value is _MISSING:
            return []
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.problems.add(self.key(name), f"must be an array of tables ([[{name}]]), got "
                              f"{_describe(value)}")
            return []
        return value

    def skip(self, name: str) -> Any:
        """Mark ``name`` known and return its raw value (or None)."""
        value = self._get(name, False)
        return None if value is _MISSING else value

    def done(self) -> None:
        """Report every key that no reader asked for, with the key probably meant."""
        for key in self.data:
            if key in self.known:
                continue
            self.problems.add(self.key(key), self._unknown(key))

    def _unknown(self, key: str) -> str:
        valid = f"valid keys here: {', '.join(self.known)}" if self.known else "none are valid"
        if key in self.hints:
            return f"unknown key; {self.hints[key]}"
        stem, unit = split_unit(key)
        for known in self.known:
            kstem, kunit = split_unit(known)
            if kstem != stem:
                continue
            meaning = UNIT_SUFFIXES.get(kunit or "", "")
            if kunit is None:
                return (f"unknown key; {known} takes no unit (a plain number"
                        f"{', a fraction: 0.05 = 5 %' if unit in ('_pct', '_percent') else ''})"
                        f": write {known}")
            if unit is None:
                return f"needs its unit: write {known} ({meaning})"
            if UNIT_SUFFIXES[unit] == meaning:
                return f"unknown key; this key is spelled {known} ({meaning})"
            return (f"wrong unit ({UNIT_SUFFIXES[unit]}): this key is {known} "
                    f"({meaning}); convert the value and write {known}")
        close = difflib.get_close_matches(key, self.known, n=1, cutoff=0.7)
        if close:
            return f"unknown key; did you mean {close[0]}? ({valid})"
        return f"unknown key; {valid}"


def _ns(seconds: float | None, scale: int = NS_PER_S) -> int | None:
    return None if seconds is None else round(seconds * scale)


@dataclass
class _Context:
    """What fault and criteria readers need to know of the scenario so far."""

    problems: _Problems
    configuration: str | None
    supply_gauge_pa: float | None
    crystal_units: set[str] = field(default_factory=set)


def _joint(t: _Table, ctx: _Context) -> tuple[Any, int]:
    if ctx.configuration is None:
        t.skip("joint")
        return None, -1
    names = JOINT_NAMES[ctx.configuration]
    other = [c for c in CONFIGURATIONS if c != ctx.configuration and t.data.get("joint") in
             JOINT_NAMES[c]]
    if other:
        t.known.append("joint")
        t.problems.add(t.key("joint"), f"{t.data['joint']!r} is a joint of the {other[0]} "
                       f"configuration; this scenario is {ctx.configuration}: "
                       f"{', '.join(names)}")
        return None, -1
    name = t.string("joint", choices=names)
    return name, (names.index(name) if name in names else -1)


def _unit(t: _Table, ctx: _Context) -> tuple[Any, int]:
    if ctx.configuration is None:
        t.skip("unit")
        return None, -1
    names = unit_names(JOINT_NAMES[ctx.configuration])
    name = t.string("unit", choices=names)
    return name, (names.index(name) if name in names else -1)


def _at(t: _Table) -> Any:
    return _ns(t.number("at_s", lo=0.0, hi=MAX_DURATION_S))


def _read_fault(raw: Mapping[str, Any], i: int, ctx: _Context) -> Fault | None:
    """One ``[[faults]]`` table; None when it has a problem (recorded in ``ctx``)."""
    t = _Table(raw, f"faults[{i}].", ctx.problems)
    before = len(ctx.problems.items)
    kind = t.string("kind", choices=tuple(FAULT_KINDS))
    if kind is None:
        return None
    if kind in ("unit_reset", "crystal_error"):
        t.hints = {"joint": 'this fault takes unit = "<unit>" (a joint name or "sensor")'}
    fault: Fault
    if kind == "host_miss":
        fault = HostMiss(_at(t), t.number("periods", lo=1, hi=1_000_000, integer=True,
                                          unit="host periods"))
    elif kind == "usb_corrupt":
        fault = UsbCorrupt(_at(t), _duration(t), t.number("fraction", lo=0.0, hi=1.0,
                                                          lo_open=True, unit=""))
    elif kind == "link_loss":
        fault = LinkLoss(_at(t), _duration(t))
    elif kind == "valve_stuck_open":
        fault = ValveStuckOpen(_at(t), *_joint(t, ctx), t.string("muscle", choices=SIDES),
                               t.string("valve", choices=VALVES), _duration(t, None))
    elif kind == "sensor_stuck":
        fault = SensorStuck(_at(t), *_joint(t, ctx), t.string("muscle", choices=SIDES),
                            t.string("rail", choices=RAILS), _duration(t, None))
    elif kind == "supply_drop":
        hi = ctx.supply_gauge_pa / PA_PER_BAR if ctx.supply_gauge_pa else None
        to_bar = t.number("to_bar", lo=0.0, hi=hi, hi_open=True,
                          unit="bar gauge, below the supply")
        to_pa: Any = None if to_bar is None else to_bar * PA_PER_BAR
        fault = SupplyDrop(_at(t), to_pa, _duration_ns(t, "ramp_s", 0.0, lo_open=False))
    elif kind == "encoder_glitch":
        fault = EncoderGlitch(_at(t), *_joint(t, ctx),
                              t.number("counts", lo=-32767, hi=32767, integer=True,
                                       nonzero=True))
    elif kind == "unit_reset":
        fault = UnitReset(_at(t), *_unit(t, ctx))
    else:  # crystal_error: the whole run
        unit, index = _unit(t, ctx)
        ppm = t.number("ppm", lo=-10_000.0, hi=10_000.0, lo_open=True, hi_open=True,
                       nonzero=True)
        if "at_s" in raw:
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
        fault = CrystalError(unit, index, ppm)  # type: ignore[arg-type]
    t.done()
    # A missing or bad value was recorded as a problem and read as None.
    return None if len(ctx.problems.items) > before else fault


def _duration(t: _Table, default: Any = _MISSING) -> Any:
    return _duration_ns(t, "duration_s", default)


def _duration_ns(t: _Table, key: str, default: Any = _MISSING, lo_open: bool = True) -> Any:
    """A time span in s from ``key``, as integer ns (None when absent or bad)."""
    return _ns(t.number(key, default, lo=0.0, hi=MAX_DURATION_S, lo_open=lo_open))


def _read_criterion(raw: Mapping[str, Any], i: int, ctx: _Context,
                    names: set[str]) -> Criterion | None:
    t = _Table(raw, f"criteria[{i}].", ctx.problems)
    before = len(ctx.problems.items)
    name = t.string("name")
    signal = t.string("signal", what=" (a key path of summary.json)")
    description = t.string("description", "")
    lo = _limit(t, "min")
    hi = _limit(t, "max")
    equals = t.skip("equals")
    t.done()
    if equals is not None and not isinstance(equals, bool | int | float):
        ctx.problems.add(f"criteria[{i}].equals",
                         f"must be a number or true/false, got {_describe(equals)}")
    if name is not None:
        if name in names:
            ctx.problems.add(f"criteria[{i}].name", f"{name!r} is used by another criterion")
        names.add(name)
    if lo is None and hi is None and equals is None and len(ctx.problems.items) == before:
        ctx.problems.add(f"criteria[{i}]", "needs min, max (or both) or equals")
    if equals is not None and (lo is not None or hi is not None):
        ctx.problems.add(f"criteria[{i}]", "give equals or min/max, not both")
    if lo is not None and hi is not None and lo > hi:
        ctx.problems.add(f"criteria[{i}]", f"min {lo:g} is above max {hi:g}")
    if signal is not None and ctx.configuration is not None:
        problem = check_signal_path(signal, JOINT_NAMES[ctx.configuration])
        if problem:
            ctx.problems.add(f"criteria[{i}].signal", problem)
    if len(ctx.problems.items) > before or name is None or signal is None:
        return None
    if isinstance(equals, int) and not isinstance(equals, bool):
        equals = float(equals)
    return Criterion(name, signal, lo, hi, equals, description)


def _limit(t: _Table, name: str) -> float | None:
    value = t.skip(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        t.problems.add(t.key(name), f"must be a finite number (in the signal's unit), got "
                       f"{_describe(value)}")
        return None
    return float(value)


def _read_pm(t: _Table, ctx: _Context, default_pa: float) -> tuple[float, ...] | None:
    p_max_bar = PlantParams.default().muscle.max_gauge_pa / PA_PER_BAR
    raw = t.skip("pm_bar")
    if raw is None:
        return (default_pa,) * 6
    if isinstance(raw, dict):
        if ctx.configuration is None:
            return None
        names = JOINT_NAMES[ctx.configuration]
        sub = _Table(raw, f"{t.prefix}pm_bar.", ctx.problems)
        values = [sub.number(n, lo=0.0, hi=p_max_bar, lo_open=True, unit="bar gauge")
                  for n in names]
        sub.done()
        if any(v is None for v in values):
            return None
        return tuple(v * PA_PER_BAR for v in values)
    value = _Table({"pm_bar": raw}, t.prefix, ctx.problems).number(
        "pm_bar", lo=0.0, hi=p_max_bar, lo_open=True, unit="bar gauge (or a table per joint)")
    return None if value is None else (value * PA_PER_BAR,) * 6


_GAIT_KEYS = ("step_length_m", "step_height_m", "foot_lift_m", "speed_m_per_s",
              "double_support_fraction", "hip_height_m")


def _read_gait(t: _Table, ctx: _Context) -> tuple[GaitParameters | None, int | None]:
    base = SUSPENDED_GAIT if ctx.configuration == "suspended" else GaitParameters()
    changes = {}
    for key in _GAIT_KEYS:
        unit = "" if key == "double_support_fraction" else None
        value = t.number(key, None, unit=unit)
        if value is not None:
            changes[key] = value
    cycles: int | None = None
    if ctx.configuration == "suspended":
        cycles = t.number("cycles", 2, lo=1, hi=1000, integer=True, unit="gait cycles")
    elif "cycles" in t.data:
        t.known.append("cycles")
        ctx.problems.add(t.key("cycles"), "gait cycles apply to configuration = 'suspended' "
                         "only; a single_support scenario is one single-support phase")
    try:
        gait = replace(base, **changes)
    except ParameterError as exc:
        key = next((k for k in _GAIT_KEYS if f"GaitParameters.{k}" in str(exc)), "")
        ctx.problems.add(f"{t.prefix}{key}" if key else t.prefix.rstrip("."),
                         str(exc).replace(f"GaitParameters.{key} = ", "", 1))
        return None, cycles
    return gait, cycles


def _read_control(t: _Table) -> ControlSettings | None:
    defaults = Gains()
    kp = t.number("kp_per_s2", defaults.kp_per_s2, lo=0.0, hi=1e6, lo_open=True)
    # Without kd, keep the default critically damped design (zeta = 1, docs/control.md).
    kd_default = None if kp is None else 2.0 * defaults.damping_ratio * math.sqrt(kp)
    kd = t.number("kd_per_s", kd_default, lo=0.0, hi=1e4, lo_open=True)
    bw = t.number("observer_bandwidth_rad_s", None, lo=0.0, hi=1e5, lo_open=True)
    pi = t.boolean("pi_enable", True)
    lkp = t.number("local_kp_mbar_per_count", None, lo=-127.0, hi=127.0)
    lki = t.number("local_ki_mbar_per_count_s", None, lo=-1e5, hi=1e5)
    bb_raw = t.skip("bang_bang_mbar")
    bb: tuple[int, int, int] | None = None
    if bb_raw is not None:
        if (not isinstance(bb_raw, list) or len(bb_raw) != 3
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in bb_raw)
                or not 0 <= bb_raw[0] <= bb_raw[1] <= bb_raw[2] <= 1000):
            t.problems.add(t.key("bang_bang_mbar"), "must be three integers "
                           "[close, one valve, all valves] with 0 <= close <= one <= all <= 1000 "
                           f"mbar (paper: [20, 25, 60]), got {_describe(bb_raw)}")
        else:
            bb = (bb_raw[0], bb_raw[1], bb_raw[2])
    period_ms = CpuParams().isr_period_ns / NS_PER_MS
    timeout = t.number("safe_timeout_ms", None, lo=period_ms, hi=30_000.0)
    if timeout is not None and abs(timeout / period_ms - round(timeout / period_ms)) > 1e-9:
        t.problems.add(t.key("safe_timeout_ms"),
                       f"{timeout:g} ms is not a whole number of {period_ms:g} ms unit periods")
        timeout = None
    if None in (kp, kd, pi):
        return None
    return ControlSettings(kp, kd, bw, pi, lkp, lki, bb, timeout)


def _read_plant(t: _Table) -> PlantSettings | None:
    d = PlantSettings.default()
    delay = t.number("valve_delay_ms", d.valve_delay_ns / NS_PER_MS, lo=0.0, hi=100.0)
    supply = t.number("supply_bar", d.supply_gauge_pa / PA_PER_BAR, lo=0.0, hi=10.0,
                      lo_open=True)
    hyst = t.boolean("hysteresis", d.hysteresis)
    body = t.number("upper_body_mass_kg", d.upper_body_mass_kg, lo=0.0, hi=200.0, lo_open=True)
    if None in (delay, supply, hyst, body):
        return None
    return PlantSettings(round(delay * NS_PER_MS), supply * PA_PER_BAR, hyst, body)


def _read_model_errors(t: _Table) -> ModelErrors | None:
    values = [t.number(k, 0.0, lo=-0.5, hi=0.5, lo_open=True, hi_open=True,
                       unit="(a fraction: 0.05 = 5 %)")
              for k in ("mass", "com", "inertia", "force")]
    if None in values:
        return None
    return ModelErrors(*values)


def _check_link(url: Any, key: str, problems: _Problems) -> None:
    if url is None:
        return
    try:
        check_url(url)
    except LucyHilError as exc:
        problems.add(key, str(exc))


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>", *,
                   seed: int | None = None, duration_s: float | None = None,
                   link: str | None = None) -> Scenario:
    """Validate a scenario already parsed from TOML (``source`` names it in messages);
    the keyword arguments override the file's values and are checked the same way."""
    problems = _Problems(source)
    data = dict(data)
    origin: dict[str, str] = {}
    for key, value, flag in (("seed", seed, "--seed"), ("duration_s", duration_s, "--duration"),
                             ("link", link, "--link")):
        if value is not None:
            data[key] = value
            origin[key] = flag
    top = _Table(data, "", problems, origin)
    name = top.string("name")
    if name is not None and not _NAME_RE.match(name):
        problems.add("name", f"{name!r}: use letters, digits, '_', '-' and '.' only")
    description = top.string("description", "")
    configuration = top.string("configuration", choices=CONFIGURATIONS)
    seed_v = top.number("seed", lo=0, hi=2**63 - 1, integer=True, unit="")
    duration = top.number("duration_s", None, lo=0.0, hi=MAX_DURATION_S, lo_open=True)
    link_v = top.string("link", DEFAULT_URL, what=" (a link URL such as emu://)")
    _check_link(link_v, top.key("link"), problems)

    sections = {name: top.table(name) for name in ("model_errors", "plant", "gait", "control")}
    fault_tables = top.array_of_tables("faults")
    criteria_tables = top.array_of_tables("criteria")
    top.done()

    def section(name: str) -> _Table:
        return _Table(sections[name] or {}, f"{name}.", problems)

    t = section("model_errors")
    model_errors = _read_model_errors(t)
    t.done()
    t = section("plant")
    plant = _read_plant(t)
    t.done()
    ctx = _Context(problems, configuration, plant.supply_gauge_pa if plant else None)
    t = section("gait")
    gait, cycles = _read_gait(t, ctx)
    pm_default = PM_SUSPENDED_PA if configuration == "suspended" else PM_SIMULATION_PA
    pm = _read_pm(t, ctx, pm_default)
    t.done()
    t = section("control")
    control = _read_control(t)
    t.done()
    faults = [_read_fault(raw, i, ctx) for i, raw in enumerate(fault_tables)]
    names: set[str] = set()
    criteria = [_read_criterion(raw, i, ctx, names) for i, raw in enumerate(criteria_tables)]
    duration_ns = _ns(duration)
    if duration_ns is not None and all(f is not None for f in faults):
        for key, msg in _timing_problems(faults, duration_ns, "duration_s"):  # type: ignore[arg-type]
            problems.add(key, msg)
    problems.raise_if_any()
    assert (name is not None and configuration is not None and seed_v is not None
            and model_errors is not None and plant is not None and gait is not None
            and pm is not None and control is not None)
    scenario = Scenario(
        name=name, description=description, source=source, configuration=configuration,
        seed=seed_v, duration_ns=duration_ns, link=link_v, model_errors=model_errors,
        plant=plant, gait=gait, pm_pa=pm, cycles=cycles, control=control,
        faults=tuple(f for f in faults if f is not None),
        criteria=tuple(c for c in criteria if c is not None))
    _check_builds(scenario, problems)
    problems.raise_if_any()
    return scenario


def _check_builds(s: Scenario, problems: _Problems) -> None:
    """Build what the wiring will build, so that their own checks fire at load time."""
    for key, build in (("plant", s.plant_params), ("model_errors", s.estimated_params),
                       ("control", s.host_config), ("control", s.unit_control)):
        try:
            build()
        except ParameterError as exc:
            problems.add(key, str(exc))


def load_scenario(path: str | Path, *, seed: int | None = None, duration_s: float | None = None,
                  link: str | None = None) -> Scenario:
    """Read and validate a scenario file; the keyword arguments are the command line's
    overrides (``--seed``, ``--duration``, ``--link``), checked like the file's values.

    Raises :class:`~lucy_hil.errors.ScenarioError` naming the file, the key and what is
    allowed (all problems at once).
    """
    return parse_scenario(read_scenario_file(path), str(Path(path)), seed=seed,
                          duration_s=duration_s, link=link)


def read_scenario_file(path: str | Path) -> dict[str, Any]:
    """A scenario file's TOML as a dict, not yet validated (:func:`parse_scenario` does
    that; ``lucy-hil sweep`` changes keys in between). A ScenarioError names the file
    when it cannot be read or is not TOML."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{p}: is a directory, not a scenario file") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None


def loads_scenario(text: str, source: str = "<string>", **overrides: Any) -> Scenario:
    """:func:`load_scenario` on TOML text (for tests and scripts)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return parse_scenario(data, source, **overrides)


#: The shipped scenario files.
SCENARIO_DIR = Path(__file__).parent / "scenarios"


def shipped_scenarios() -> list[Path]:
    """Every scenario file under ``hil_tests/scenarios/``, sorted by name."""
    return sorted(SCENARIO_DIR.glob("*.toml"))
