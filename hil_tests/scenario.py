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

import functools
import math
import re
import stat
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bus.link import DEFAULT_URL, check_url
from firmware_py.params import ControlParams, CpuParams, ki_q12, kp_q8
from hil_tests.faults import FAULTS, CrystalError, Fault, read_fault
from hil_tests.recorder import unit_names
from hil_tests.spec import CONFIGURATIONS, HOST_LATENCY_NS, JOINT_NAMES, PERIOD_NS, PLANT_OF
from hil_tests.summary import Criterion, check_signal_path
from hil_tests.tables import (
    MAX_DURATION_S,
    NS_PER_MS,
    NS_PER_S,
    NS_PER_US,
    Context,
    Problems,
    Table,
    describe,
    ns_of,
    scenario_error,
)
from host_pc.computed_torque import Gains
from host_pc.cycle import HostConfig
from host_pc.errors import GaitInfeasibleError
from host_pc.gait import (
    GROUND_STEPS,
    PM_SIMULATION_PA,
    PM_SUSPENDED_PA,
    SUSPENDED_GAIT,
    GaitParameters,
)
from host_pc.port import DEFAULT_CONTROLLER, load_controller
from host_pc.trajectory import PAYLOAD_PARAMETER, PM_PARAMETER, GaitPlanner
from host_pc.walking import GroundPlanner
from lucy_hil.errors import LucyHilError, ParameterError, ScenarioError
from plant.params import DEFAULT_JOINT_GEOMETRY, JOINT_GEOMETRY_SETS, PA_PER_BAR, PlantParams
from plant.port import DEFAULT_PLANT, PLANTS

__all__ = ["FAULTS", "ControlSettings", "ModelErrors", "PlantSettings", "Scenario",
           "find_scenario", "load_scenario", "loads_scenario", "parse_scenario",
           "shipped_scenarios"]
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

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
    #: The named joint-geometry set (``plant.params.JOINT_GEOMETRY_SETS``).
    joint_geometry: str = DEFAULT_JOINT_GEOMETRY
    #: The plant model (plant.port.PLANTS).
    model: str = DEFAULT_PLANT

    @classmethod
    def default(cls) -> PlantSettings:
        p = PlantParams.default()
        return cls(p.valves.delay_ns, p.pneumatics.supply_gauge_pa, p.muscle.hysteresis_enabled,
                   p.body.links[2].mass_kg, p.joint_geometry_name() or DEFAULT_JOINT_GEOMETRY)

    def apply(self, params: PlantParams) -> PlantParams:
        """``params`` with these settings."""
        links = list(params.body.links)
        links[2] = replace(links[2], mass_kg=self.upper_body_mass_kg)
        params = params.with_joint_geometry(self.joint_geometry)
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


# --- the scenario ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Times are integer ns, pressures Pa gauge.

    ``duration_ns`` None: run for the gait's duration (the trajectory's); the
    wiring then calls :meth:`check_timing` with it. ``cycles`` is the number
    of suspended gait cycles (None in single support). ``pm_pa``: the mean
    pressure of each joint in unit order; ``pm_auto`` says which of them the
    planner chose (``pm_bar = "auto"``) when the file was loaded.
    """

    name: str
    description: str
    source: str  #: the file (or "<string>") it came from, for messages
    configuration: str  #: "single_support", "suspended" or "ground"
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
    pm_auto: tuple[bool, ...] = (False,) * 6
    #: The host's controller factory (host_pc.port.load_controller).
    controller: str = DEFAULT_CONTROLLER
    #: Steps of a walk on the ground (configuration "ground"; None: the default).
    steps: int | None = None
    #: ``[host] latency_us``: the in-process bench's host latency, from a period's start
    #: to its setpoints leaving, ns (hil_tests.spec.BenchSpec.host_latency_ns).
    host_latency_ns: int = HOST_LATENCY_NS

    @property
    def plant_model(self) -> str:
        """The plant model (``[plant] model``; plant.port.PLANTS)."""
        return self.plant.model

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

    @property
    def planned_single_support_time_s(self) -> float | None:
        """The gait's single-support phase, s (None when suspended)."""
        return self.gait.single_support_time_s if self.configuration == "single_support" else None

    @property
    def step_time_s(self) -> float:
        """One step (single + double support) of the gait, s."""
        return self.gait.step_time_s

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
        return tuple(sorted((f for f in self.faults if f.side != "build"),
                            key=lambda f: f.at_ns))

    def error(self, key: str, problem: str) -> ScenarioError:
        """A :class:`ScenarioError` about ``key`` of this scenario (e.g. for the
        wiring to turn a ``GaitInfeasibleError`` into ``gait.<parameter>``)."""
        return ScenarioError(f"{self.source}: {key}: {problem}")

    def gait_error(self, exc: GaitInfeasibleError) -> ScenarioError:
        """The planner's refusal as a :class:`ScenarioError` naming the key that helps:
        ``gait.pm_bar`` (the joint's pm), ``plant.upper_body_mass_kg`` (the payload),
        ``gait.<parameter>``, or ``model_errors`` when the robot's own parameters carry
        the gait and only the host's model of them (the planner plans on it) does not."""
        key = infeasible_key(exc)
        e = self.model_errors
        if key != "gait.pm_bar" and any((e.mass, e.com, e.inertia, e.force)):
            planner = GaitPlanner(self.plant_params())
            try:
                if self.configuration == "single_support":
                    planner.single_support(self.gait, self.plan_request())
                else:
                    planner.suspended(self.gait, self.cycles or 2, self.plan_request())
            except GaitInfeasibleError:
                pass  # the robot itself cannot: the planner's key stands
            else:
                what = re.sub(r"; (?:increase|reduce|change) \w+ \(requested .*\)$", "",
                              str(exc))
                return self.error("model_errors", f"{what}; the robot's own parameters carry "
                                  f"this gait, the host's model of them (mass {e.mass:+g}, com "
                                  f"{e.com:+g}, inertia {e.inertia:+g}, force {e.force:+g}) "
                                  f"does not: smaller model errors")
        return self.error(key, str(exc))

    def plan_request(self) -> tuple[float | None, ...]:
        """The pm request for the planner: None where it chose (or is to choose) it."""
        return tuple(None if a else p for p, a in zip(self.pm_pa, self.pm_auto, strict=True))

    def check_timing(self, duration_ns: int) -> None:
        """Every fault starts before the end of a run of ``duration_ns`` and one with a
        duration also ends by then (ScenarioError naming the fault)."""
        problems = _timing_problems(self.faults, duration_ns, "the gait's duration")
        if problems:
            raise scenario_error(self.source, problems)


def infeasible_key(exc: GaitInfeasibleError) -> str:
    """The scenario key a :class:`GaitInfeasibleError` names (its ``parameter``)."""
    if exc.parameter == PM_PARAMETER:
        return "gait.pm_bar"
    if exc.parameter == PAYLOAD_PARAMETER:
        return f"plant.{PAYLOAD_PARAMETER}"
    return f"gait.{exc.parameter}"


def _timing_problems(faults: Sequence[Fault], duration_ns: int,
                     what: str) -> list[tuple[str, str]]:
    out = []
    for i, f in enumerate(faults):
        if f.side == "build":
            continue
        if f.at_ns >= duration_ns:
            out.append((f"faults[{i}].at_s", f"{f.at_ns / NS_PER_S:g} s is not before the end "
                        f"of the run ({what}: {duration_ns / NS_PER_S:g} s)"))
        elif f.end_ns is not None and f.end_ns > duration_ns:
            out.append((f"faults[{i}]", f"ends at {f.end_ns / NS_PER_S:g} s, after the end of "
                        f"the run ({what}: {duration_ns / NS_PER_S:g} s)"))
    return out


# --- reading -------------------------------------------------------------------------------
def _read_criterion(raw: Mapping[str, Any], i: int, ctx: Context,
                    names: set[str]) -> Criterion | None:
    t = Table(raw, f"criteria[{i}].", ctx.problems)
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
                         f"must be a number or true/false, got {describe(equals)}")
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


def _limit(t: Table, name: str) -> float | None:
    value = t.skip(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        t.problems.add(t.key(name), f"must be a finite number (in the signal's unit), got "
                       f"{describe(value)}")
        return None
    return float(value)


#: The ``pm_bar`` value (or table entry) that lets the planner choose.
PM_AUTO = "auto"


def _read_pm(t: Table, ctx: Context, default_pa: float) -> tuple[float | None, ...] | None:
    """``pm_bar``: one number, a table naming all six joints, or ``"auto"`` (also per
    joint in the table); Pa gauge per joint in unit order, None where the planner
    chooses. None (and a problem) on a bad value."""
    p_max_bar = PlantParams.default().muscle.max_gauge_pa / PA_PER_BAR
    unit = 'bar gauge, "auto", or a table per joint'
    raw = t.skip("pm_bar")
    if raw is None:
        return (default_pa,) * 6
    if raw == PM_AUTO:
        return (None,) * 6
    if isinstance(raw, dict):
        if ctx.configuration is None:
            return None
        names = JOINT_NAMES[ctx.configuration]
        sub = Table(raw, f"{t.prefix}pm_bar.", ctx.problems)
        values: list[float | None] = []
        bad = False
        for n in names:
            if sub.data.get(n) == PM_AUTO:
                sub.skip(n)
                values.append(None)
                continue
            v = sub.number(n, lo=0.0, hi=p_max_bar, lo_open=True, unit='bar gauge or "auto"')
            bad = bad or v is None
            values.append(None if v is None else v * PA_PER_BAR)
        sub.done()
        return None if bad else tuple(values)
    if isinstance(raw, str):
        t.problems.add(t.key("pm_bar"), f"{raw!r} is not a pressure; give {unit}")
        return None
    value = Table({"pm_bar": raw}, t.prefix, ctx.problems).number(
        "pm_bar", lo=0.0, hi=p_max_bar, lo_open=True, unit=unit)
    return None if value is None else (value * PA_PER_BAR,) * 6


_GAIT_KEYS = ("step_length_m", "step_height_m", "foot_lift_m", "speed_m_per_s",
              "double_support_fraction", "hip_height_m")


def _read_gait(t: Table, ctx: Context) -> tuple[GaitParameters | None, int | None, int | None]:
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
    steps: int | None = None
    if ctx.configuration == "ground":
        steps = t.number("steps", GROUND_STEPS, lo=2, hi=1000, integer=True, unit="steps")
    elif "steps" in t.data:
        t.known.append("steps")
        ctx.problems.add(t.key("steps"), "steps apply to configuration = 'ground' only")
    try:
        gait = replace(base, **changes)
    except ParameterError as exc:
        key = next((k for k in _GAIT_KEYS if f"GaitParameters.{k}" in str(exc)), "")
        ctx.problems.add(f"{t.prefix}{key}" if key else t.prefix.rstrip("."),
                         str(exc).replace(f"GaitParameters.{key} = ", "", 1))
        return None, cycles, steps
    return gait, cycles, steps


def _read_control(t: Table) -> ControlSettings | None:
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
                           f"mbar (paper: [20, 25, 60]), got {describe(bb_raw)}")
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


def _read_plant(t: Table) -> PlantSettings | None:
    d = PlantSettings.default()
    delay = t.number("valve_delay_ms", d.valve_delay_ns / NS_PER_MS, lo=0.0, hi=100.0)
    supply = t.number("supply_bar", d.supply_gauge_pa / PA_PER_BAR, lo=0.0, hi=10.0,
                      lo_open=True)
    hyst = t.boolean("hysteresis", d.hysteresis)
    body = t.number("upper_body_mass_kg", d.upper_body_mass_kg, lo=0.0, hi=200.0, lo_open=True)
    geometry = t.string("joint_geometry", d.joint_geometry, choices=tuple(JOINT_GEOMETRY_SETS))
    model = t.string("model", d.model, choices=tuple(PLANTS))
    if None in (delay, supply, hyst, body, geometry, model):
        return None
    return PlantSettings(round(delay * NS_PER_MS), supply * PA_PER_BAR, hyst, body, geometry,
                         model)


def _read_host(t: Table) -> tuple[str | None, int | None]:
    """``[host] controller``: a factory named ``package.module:factory`` or
    ``path/to/file.py:factory`` (host_pc.port), checked by loading it; ``latency_us``:
    the in-process bench's host latency (ns returned), shorter than a host period so
    that a period's setpoints leave before the next period reads."""
    latency = t.number("latency_us", HOST_LATENCY_NS / NS_PER_US, lo=0.0,
                       hi=PERIOD_NS / NS_PER_US, hi_open=True)
    latency_ns = None if latency is None else round(latency * NS_PER_US)
    name = t.string("controller", DEFAULT_CONTROLLER, what=" (package.module:factory)")
    if name is None:
        return None, latency_ns
    try:
        load_controller(name)
    except ParameterError as exc:
        t.problems.add(t.key("controller"), str(exc).removeprefix(f"controller {name!r}: "))
        return None, latency_ns
    return str(name), latency_ns


def _read_model_errors(t: Table) -> ModelErrors | None:
    values = [t.number(k, 0.0, lo=-0.5, hi=0.5, lo_open=True, hi_open=True,
                       unit="(a fraction: 0.05 = 5 %)")
              for k in ("mass", "com", "inertia", "force")]
    if None in values:
        return None
    return ModelErrors(*values)


def _check_link(url: Any, key: str, problems: Problems) -> None:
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
    problems = Problems(source)
    data = dict(data)
    origin: dict[str, str] = {}
    for key, value, flag in (("seed", seed, "--seed"), ("duration_s", duration_s, "--duration"),
                             ("link", link, "--link")):
        if value is not None:
            data[key] = value
            origin[key] = flag
    top = Table(data, "", problems, origin)
    name = top.string("name")
    if name is not None and not _NAME_RE.match(name):
        problems.add("name", f"{name!r}: use letters, digits, '_', '-' and '.' only")
    description = top.string("description", "")
    configuration = top.string("configuration", choices=CONFIGURATIONS)
    seed_v = top.number("seed", lo=0, hi=2**63 - 1, integer=True, unit="")
    # at least one host period: a shorter run has no period to judge
    duration = top.number("duration_s", None, lo=PERIOD_NS / NS_PER_S, hi=MAX_DURATION_S)
    link_v = top.string("link", DEFAULT_URL, what=" (a link URL such as emu://)")
    _check_link(link_v, top.key("link"), problems)

    sections = {name: top.table(name)
                for name in ("model_errors", "plant", "gait", "control", "host")}
    fault_tables = top.array_of_tables("faults")
    criteria_tables = top.array_of_tables("criteria")
    top.done()

    def section(name: str) -> Table:
        return Table(sections[name] or {}, f"{name}.", problems)

    t = section("model_errors")
    model_errors = _read_model_errors(t)
    t.done()
    t = section("plant")
    plant = _read_plant(t)
    t.done()
    ctx = Context(problems, configuration, plant.supply_gauge_pa if plant else None)
    t = section("gait")
    gait, cycles, steps = _read_gait(t, ctx)
    need = PLANT_OF.get(configuration or "")
    if plant is not None and need is not None and plant.model != need:
        problems.add("plant.model", f"configuration = {configuration!r} needs model = "
                     f"{need!r} (got {plant.model!r})")
    if plant is not None and configuration in ("single_support", "suspended") \
            and plant.model == "walking":
        problems.add("plant.model", f"the walking plant stands on the ground: it needs "
                     f"configuration = 'ground' (got {configuration!r})")
    pm_default = PM_SUSPENDED_PA if configuration == "suspended" else PM_SIMULATION_PA
    pm = _read_pm(t, ctx, pm_default)
    t.done()
    t = section("control")
    control = _read_control(t)
    t.done()
    t = section("host")
    controller, host_latency_ns = _read_host(t)
    t.done()
    faults = [read_fault(raw, f"faults[{i}].", ctx) for i, raw in enumerate(fault_tables)]
    names: set[str] = set()
    criteria = [_read_criterion(raw, i, ctx, names) for i, raw in enumerate(criteria_tables)]
    duration_ns = ns_of(duration)
    if duration_ns is not None and all(f is not None for f in faults):
        for key, msg in _timing_problems(faults, duration_ns, "duration_s"):  # type: ignore[arg-type]
            problems.add(key, msg)
    problems.raise_if_any()
    assert (name is not None and configuration is not None and seed_v is not None
            and model_errors is not None and plant is not None and gait is not None
            and pm is not None and control is not None and controller is not None
            and host_latency_ns is not None)
    auto = tuple(p is None for p in pm)
    scenario = Scenario(
        name=name, description=description, source=source, configuration=configuration,
        seed=seed_v, duration_ns=duration_ns, link=link_v, model_errors=model_errors,
        plant=plant, gait=gait, pm_pa=tuple(pm_default if p is None else p for p in pm),
        cycles=cycles, control=control, faults=tuple(f for f in faults if f is not None),
        criteria=tuple(c for c in criteria if c is not None), pm_auto=auto,
        controller=controller, steps=steps, host_latency_ns=host_latency_ns)
    _check_builds(scenario, problems)
    problems.raise_if_any()
    if any(auto):
        scenario = _choose_pm(scenario)
    return scenario


def _choose_pm(s: Scenario) -> Scenario:
    """``pm_bar = "auto"``: the planner's lowest pm per joint for this gait, on the
    host's model (``GaitPlanner.resolve_pm``); a gait no pm holds is refused here,
    naming the key that helps."""
    try:
        pm_pa = planned_pm(s.configuration, s.estimated_params(), s.gait, s.plan_request(),
                           s.cycles, s.steps)
    except GaitInfeasibleError as exc:
        raise s.gait_error(exc) from None
    return replace(s, pm_pa=pm_pa)


#: How many ``pm_bar = "auto"`` plans :func:`planned_pm` keeps (a sweep's distinct ones).
PM_PLANS_KEPT = 256


@functools.lru_cache(maxsize=PM_PLANS_KEPT)
def planned_pm(configuration: str, params: PlantParams, gait: Any, request: Any,
               cycles: int | None, steps: int | None) -> tuple[float, ...]:
    """The planner's pm per joint (Pa) for this gait on the host's model ``params``: all it
    depends on is in the arguments (frozen, hashable), so the same plan is made once per
    process. A sweep's cases that differ only in what the plan does not see (the seed,
    faults, the true plant) are planned once; about 1.4 s each on the development VM
    (``paper_auto_pm``), in the client that validates them and in each worker.
    GaitInfeasibleError when no pm holds the gait (not kept: it is made again)."""
    planner = GaitPlanner(params)
    if configuration == "ground":
        plan: Any = GroundPlanner(params, planner).plan(gait, steps or GROUND_STEPS, request)
    elif configuration == "single_support":
        plan = planner.single_support(gait, request)
    else:
        plan = planner.suspended(gait, cycles or 2, request)
    return tuple(plan.pm.pm_pa)


def _check_builds(s: Scenario, problems: Problems) -> None:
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

    ``path`` may also name a shipped scenario (:func:`find_scenario`). Raises
    :class:`~lucy_hil.errors.ScenarioError` naming the file, the key and what is allowed
    (all problems at once).
    """
    p = find_scenario(path)
    return parse_scenario(read_scenario_file(p), str(p), seed=seed,
                          duration_s=duration_s, link=link)


def read_scenario_file(path: str | Path) -> dict[str, Any]:
    """A scenario file's TOML as a dict, not yet validated (:func:`parse_scenario` does
    that; ``lucy-hil sweep`` and ``run --set`` change keys in between). ``path`` may name
    a shipped scenario (:func:`find_scenario`). A ScenarioError names the file when it
    cannot be read or is not TOML."""
    p = find_scenario(path)
    try:
        st = p.stat()
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError
        if not stat.S_ISREG(st.st_mode):  # /dev/zero never ends, a FIFO may never open
            raise ScenarioError(f"{p}: not a regular file (a device, FIFO or socket)")
        if st.st_size > MAX_SCENARIO_BYTES:
            raise ScenarioError(f"{p}: {st.st_size} bytes is not a scenario file (at most "
                                f"{MAX_SCENARIO_BYTES} bytes)")
        text = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{p}: is a directory, not a scenario file") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror}") from None
    try:  # utf-8-sig: a byte-order mark some editors write is not TOML's business
        return tomllib.loads(text.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:  # tomllib's parser recurses into nested arrays and tables
        raise ScenarioError(f"{p}: not a scenario file: nested deeper than TOML's parser "
                            "goes") from None


def loads_scenario(text: str, source: str = "<string>", **overrides: Any) -> Scenario:
    """:func:`load_scenario` on TOML text (for tests and scripts)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return parse_scenario(data, source, **overrides)


#: A scenario file larger than this is refused before it is read (the shipped ones
#: are a few kB).
MAX_SCENARIO_BYTES = 1 << 20
#: The shipped scenario files.
SCENARIO_DIR = Path(__file__).parent / "scenarios"


def shipped_scenarios() -> list[Path]:
    """Every scenario file under ``hil_tests/scenarios/``, sorted by name."""
    return sorted(SCENARIO_DIR.glob("*.toml"))


def find_scenario(name: str | Path) -> Path:
    """The scenario file ``name`` names: a path to a file, or else the name of a shipped
    scenario (``paper_single_support``, with or without ``.toml``), wherever the package
    is installed. :class:`ScenarioError` listing the shipped names when it is neither."""
    if str(name).strip() == "":
        raise ScenarioError("SCENARIO must name a scenario file or a shipped scenario, got an "
                            "empty string")
    p = Path(name)
    if p.exists() or p.parent != Path("."):
        return p
    shipped = SCENARIO_DIR / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
    if shipped.is_file():
        return shipped
    names = ", ".join(q.stem for q in shipped_scenarios())
    raise ScenarioError(f"{p}: no such scenario file, and no shipped scenario of that name "
                        f"(shipped: {names})")
