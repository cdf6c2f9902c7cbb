"""``summary.json``: a run's figures and each criterion's verdict (docs/summary.md).

:func:`build_summary` turns the recorder's arrays (:mod:`hil_tests.recorder`)
and the statistics the wiring hands in (link, units, host, wall time, the
log's sha256) into one JSON-ready dict, with the recorded numbers' own digest and
the environment they depend on (:mod:`hil_tests.digest`); :func:`evaluate_criteria` checks a
scenario's criteria against it by key path; :func:`format_summary` is the
plain-text table the terminal shows; :func:`write_summary` writes the file
atomically.

Key paths are dotted (``joints.stance_knee.max_abs_tracking_error_deg``);
each segment may be a glob (``joints.*.pressure_bar.*``, ``units.stance_*``),
which yields one verdict per matching value. A value is a number, a boolean,
or a ``{"min", "max"}`` range, which passes when the whole range lies inside
the limits. :data:`SUMMARY_SCHEMA` declares every key, so a scenario's key
paths are checked when the file is loaded, not when the run ends.
"""

from __future__ import annotations

import fnmatch
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bus import regmap
from hil_tests.digest import data_sha256, environment_fingerprint
from hil_tests.recorder import (
    FAULT_EVENT,
    MUSCLE_FRONT_REAR,
    SENSOR_UNIT_NAME,
    TIME_COLUMN,
    RunEvent,
    check_arrays,
    column,
    finite_or_none,
    rising_edges,
    unit_names,
)
from hil_tests.runlog import atomic_output
from hil_tests.spec import JOINT_NAMES
from hil_tests.walk import is_walk, no_walk, walk_figures
from lucy_hil import __version__
from lucy_hil.errors import ParameterError
from plant.params import PA_PER_BAR, BodyParams

#: Link counters every summary carries (the wiring merges the link's
#: ``LinkStats`` and the host's stale / deadline counts into one mapping).
LINK_KEYS = ("frames_sent", "frames_received", "crc_errors", "sequence_gaps", "stale_periods",
             "deadline_misses")
#: Unit statistics the wiring must hand in per unit; any other numbers are copied.
UNIT_KEYS = ("cpu_load", "overruns")


def _status_flags() -> dict[str, int]:
    flags = {name[3:].lower(): value for name, value in vars(regmap).items()
             if name.startswith("ST_") and isinstance(value, int)}
    return dict(sorted(flags.items(), key=lambda kv: kv[1]))


#: Status bits by name (``bus.regmap`` ST_*, lower case without the prefix).
#: In the summary a joint unit's ``sensor_fault_1`` / ``_2`` (its muscle 1 / 2)
#: read ``sensor_fault_front`` / ``sensor_fault_rear`` (:data:`MUSCLE_FRONT_REAR`).
STATUS_FLAGS: dict[str, int] = _status_flags()


def _flag_names() -> tuple[str, ...]:
    out = []
    for name in STATUS_FLAGS:
        if name == "sensor_fault_1":
            out += ["sensor_fault_front", "sensor_fault_rear"]
        elif name != "sensor_fault_2":
            out.append(name)
    return tuple(out)


#: Placeholders of :data:`SUMMARY_SCHEMA`.
JOINT = "<joint>"
UNIT = "<unit>"
ANY = "<any>"
_MINMAX: dict[str, Any] = {"min": "number", "max": "number"}
_FLAGS: dict[str, Any] = {name: "boolean" for name in _flag_names()}

#: The version of summary.json's layout (its ``schema_version`` key): raised when a key
#: is renamed, removed or changes its meaning (adding a key does not).
SCHEMA_VERSION = 1
#: The JSON Schema of summary.json (:func:`json_schema`), shipped with the package.
JSON_SCHEMA_PATH = Path(__file__).parent / "schemas" / "summary.schema.json"

#: Every key of summary.json and the JSON type of its value; a dict is a
#: table, :data:`JOINT` / :data:`UNIT` stand for each joint / unit name and
#: :data:`ANY` for keys the wiring may add. docs/summary.md describes them.
SUMMARY_SCHEMA: dict[str, Any] = {
    "schema_version": "integer",
    "scenario": "string",
    "configuration": "string",
    "seed": "integer",
    "passed": "boolean",
    "lucy_hil_version": "string",
    "sim_time_s": "number",
    "wall_time_s": "number",
    "real_time_factor": "number",
    "single_support_time_s": "number",
    "planned_single_support_time_s": "number",
    "phase_as_planned": "boolean",
    "zmp_within_foot": "boolean",
    "zmp_edge_margin_m": "number",
    "zmp_x_m": _MINMAX,
    "body_angle_deg": _MINMAX,
    "air_used_kg": "number",
    "steps": "number",
    "air_used_per_step_kg": "number",
    "safe_state_entries": "integer",
    "walk": {"fallen": "boolean", "fall_time_s": "number", "steps_completed": "integer",
             "distance_m": "number", "zmp_margin_min_m": "number",
             "max_foot_slip_m": "number", "step_time_s": _MINMAX, "step_length_m": _MINMAX,
             "double_support_time_s": _MINMAX, "step_zmp_margin_m": _MINMAX,
             "air_per_step_kg": _MINMAX, "peak_impact_force_n": _MINMAX, "per_step": "array"},
    "joints": {JOINT: {
        "max_abs_tracking_error_deg": "number",
        "rms_tracking_error_deg": "number",
        "torque_nm": _MINMAX,
        "pressure_bar": {"front": _MINMAX, "rear": _MINMAX},
        "pressure_sum_bar": _MINMAX,
        "pm_bar": "number",
        "pm_auto": "boolean",
        "air_used_kg": "number",
        "air_used_per_step_kg": "number",
        "valve_switches": "integer",
        "max_inlets_open": "integer",
        "max_outlets_open": "integer",
    }},
    "link": {**{k: "integer" for k in LINK_KEYS}, ANY: "number"},
    "units": {UNIT: {
        "cpu_load": "number",
        "overruns": "integer",
        "safe_state_entries": "integer",
        "safe_at_end": "boolean",
        "safe_time_s": "number",
        "flags_seen": _FLAGS,
        "flags_at_end": _FLAGS,
        ANY: "number",
    }},
    "host": {ANY: "number"},
    "realtime": {ANY: ANY},
    "extra": {ANY: ANY},
    "faults": "array",
    "log_sha256": "string",
    "data_sha256": "string",
    "environment": {ANY: "string"},
    "criteria": "array",
}
_GLOB_CHARS = frozenset("*?[")
#: Flags a unit may lack (the sensor unit has no muscles).
_OPTIONAL_FLAGS = frozenset({"sensor_fault_front", "sensor_fault_rear"})


def json_schema() -> dict[str, Any]:
    """summary.json's JSON Schema (draft 2020-12), from :data:`SUMMARY_SCHEMA`: every
    key, its type (numbers, integers and booleans may be null: not finite, or not
    observable over a link), the joint and unit names of both configurations, no
    key the layout does not have (but where the wiring may add some)."""
    joints = sorted({n for names in JOINT_NAMES.values() for n in names})
    units = sorted({*joints, SENSOR_UNIT_NAME})

    def scalar(kind: str) -> dict[str, Any]:
        return {"type": kind} if kind in ("string", "array") else {"type": [kind, "null"]}

    def node(spec: Any, path: str) -> dict[str, Any]:
        if spec == ANY:
            return {}
        if not isinstance(spec, dict):
            return scalar(spec)
        props = {k: node(v, f"{path}.{k}") for k, v in spec.items()
                 if k not in (JOINT, UNIT, ANY)}
        out: dict[str, Any] = {"type": "object", "properties": props,
                               "required": [k for k in props if k not in _OPTIONAL_FLAGS]}
        for placeholder, names in ((JOINT, joints), (UNIT, units)):
            if placeholder in spec:
                out["propertyNames"] = {"enum": names}
                out["additionalProperties"] = node(spec[placeholder], path)
        if ANY in spec:
            out["additionalProperties"] = node(spec[ANY], path)
        elif JOINT not in spec and UNIT not in spec:
            out["additionalProperties"] = False
        return out

    top = node(SUMMARY_SCHEMA, "")
    top["properties"]["schema_version"] = {"const": SCHEMA_VERSION}
    limit = {"type": "object", "properties": {k: {"type": ["number", "boolean"]}
                                              for k in ("min", "max", "equals")},
             "additionalProperties": False}
    top["properties"]["faults"] = {"type": "array", "items": {
        "type": "object", "required": ["t_s", "kind", "source"],
        "properties": {"t_s": {"type": "number"}, "kind": {"const": FAULT_EVENT},
                       "source": {"type": "string"}, "text": {"type": "string"}}}}
    top["properties"]["criteria"] = {"type": "array", "items": {
        "type": "object", "required": ["name", "signal", "value", "limit", "passed"],
        "properties": {"name": {"type": "string"}, "signal": {"type": "string"},
                       "pattern": {"type": "string"}, "value": {}, "limit": limit,
                       "passed": {"type": ["boolean", "null"]},
                       "reason": {"type": "string"}},
        "additionalProperties": False}}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": "https://lucy-hil/schemas/summary.schema.json",
            "title": "lucy-hil summary.json",
            "description": f"A run's figures and verdicts, schema_version {SCHEMA_VERSION} "
                           f"(docs/summary.md)", **top}


def json_schema_text() -> str:
    """:func:`json_schema` as the shipped file holds it."""
    return json.dumps(json_schema(), indent=1) + "\n"


@dataclass(frozen=True)
class Criterion:
    """A pass/fail check on one key path of the summary (a scenario's ``[[criteria]]``).

    ``signal`` is a dotted key path (segments may be globs); the value passes
    when it is >= ``min``, <= ``max`` and == ``equals`` (each when given; for
    a ``{"min", "max"}`` range, its min and max must both pass).
    """

    name: str
    signal: str
    min: float | None = None
    max: float | None = None
    equals: float | bool | None = None
    description: str = ""

    @property
    def limit(self) -> dict[str, float | bool]:
        """The limits given, as the summary reports them."""
        out: dict[str, float | bool] = {}
        if self.min is not None:
            out["min"] = self.min
        if self.max is not None:
            out["max"] = self.max
        if self.equals is not None:
            out["equals"] = self.equals
        return out


class ScenarioInfo(Protocol):
    """What the summary needs of a scenario (:class:`hil_tests.scenario.Scenario`)."""

    @property
    def name(self) -> str: ...
    @property
    def configuration(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def joint_names(self) -> tuple[str, ...]: ...
    @property
    def criteria(self) -> tuple[Criterion, ...]: ...
    @property
    def pm_pa(self) -> tuple[float, ...]: ...
    @property
    def pm_auto(self) -> tuple[bool, ...]: ...
    @property
    def planned_single_support_time_s(self) -> float | None: ...
    @property
    def step_time_s(self) -> float: ...


# --- key paths -----------------------------------------------------------------------------
def check_signal_path(path: str, joint_names: Sequence[str]) -> str | None:
    """Why ``path`` names no checkable value of :data:`SUMMARY_SCHEMA`, or None if it does.

    ``joint_names`` stand for :data:`JOINT` (and, with the sensor unit, for
    :data:`UNIT`); a leaf must be a number, a boolean or a ``{"min", "max"}``
    range.
    """
    names = {JOINT: tuple(joint_names), UNIT: unit_names(joint_names)}
    segments = path.split(".")
    if not path or any(not s for s in segments):
        return "a key path is dot-separated keys, e.g. joints.stance_knee.valve_switches"
    nodes: list[Any] = [SUMMARY_SCHEMA]
    for depth, seg in enumerate(segments):
        where = ".".join(segments[:depth]) or "the summary"
        next_nodes: list[Any] = []
        choices: list[str] = []
        if ANY in nodes:
            return None  # free-form below here (``extra``)
        tables = [node for node in nodes if isinstance(node, dict)]
        if not tables:
            return f"{where} is not a table (JSON {nodes[0]}), it has no key {seg!r}"
        for node in tables:
            matched = False
            for key, sub in node.items():
                keys = names.get(key, (key,)) if key != ANY else ()
                choices += keys
                if any(fnmatch.fnmatchcase(k, seg) for k in keys):
                    next_nodes.append(sub)
                    matched = True
            if ANY in node and (not matched or _has_glob(seg)):
                next_nodes.append(node[ANY])  # keys the wiring may add
        if not next_nodes:
            deeper = _paths_ending_in(seg)
            hint = f"; did you mean {' or '.join(deeper)}?" if deeper else ""
            return (f"{where} has no key {seg!r}{hint} (valid here: "
                    f"{', '.join(dict.fromkeys(choices))})")
        nodes = next_nodes
    for node in nodes:
        if node == _MINMAX or (node == ANY):
            continue
        if isinstance(node, dict):
            table_keys = [n for k in node if k != ANY for n in names.get(k, (k,))]
            return (f"{path} is a table; continue with one of {', '.join(table_keys)}"
                    if table_keys
                    else f"{path} is a table; continue with a key the wiring put in it")
        if node not in ("number", "integer", "boolean", ANY):
            return (f"{path} is not a number (JSON {node}); a criterion needs a number, "
                    "a boolean or a min/max range")
    return None


def _paths_ending_in(key: str) -> list[str]:
    """Key paths of :data:`SUMMARY_SCHEMA` whose last key is ``key`` (for hints)."""
    found: list[str] = []

    def walk(node: Any, prefix: str) -> None:
        if not isinstance(node, dict):
            return
        for k, sub in node.items():
            path = f"{prefix}.{k}" if prefix else k
            if k == key:
                found.append(path)
            walk(sub, path)

    walk(SUMMARY_SCHEMA, "")
    return found


def _has_glob(segment: str) -> bool:
    return bool(_GLOB_CHARS & set(segment))


def lookup(summary: Mapping[str, Any], path: str) -> Iterator[tuple[str, Any]]:
    """Every (concrete path, value) of ``summary`` that ``path`` matches, in key order."""

    def walk(node: Any, segments: list[str], prefix: list[str]) -> Iterator[tuple[str, Any]]:
        if not segments:
            yield ".".join(prefix), node
            return
        if not isinstance(node, Mapping):
            return
        seg, rest = segments[0], segments[1:]
        if not _has_glob(seg):
            if seg in node:
                yield from walk(node[seg], rest, [*prefix, seg])
            return
        for key in node:
            if fnmatch.fnmatchcase(str(key), seg):
                yield from walk(node[key], rest, [*prefix, str(key)])

    yield from walk(summary, path.split("."), [])


def evaluate_criteria(summary: Mapping[str, Any],
                      criteria: Sequence[Criterion]) -> list[dict[str, Any]]:
    """One verdict per criterion and matching value:
    ``{"name", "signal", "value", "limit", "passed"}``, + ``"pattern"`` (the
    criterion's key path) when it has globs, + ``"reason"`` when it failed."""
    out: list[dict[str, Any]] = []
    for c in criteria:
        matches = list(lookup(summary, c.signal))
        if not matches:
            out.append({"name": c.name, "signal": c.signal, "value": None, "limit": c.limit,
                        "passed": False, "reason": "no such value in the summary"})
        for path, value in matches:
            verdict: dict[str, Any] = {"name": c.name, "signal": path, "value": value,
                                       "limit": c.limit}
            if path != c.signal:
                verdict["pattern"] = c.signal
            reason = _judge(c, value)
            verdict["passed"] = reason is None
            if reason:
                verdict["reason"] = reason
            out.append(verdict)
    return out


def _judge(c: Criterion, value: Any) -> str | None:
    """None when ``value`` passes ``c``, else why not."""
    if isinstance(value, Mapping) and set(value) == {"min", "max"}:
        lo, hi = value["min"], value["max"]
    elif isinstance(value, bool | int | float) or value is None:
        lo = hi = value
    else:
        return f"value is a {type(value).__name__}, not a number or min/max range"
    if lo is None or hi is None:
        return "value is null (not a finite number)"
    if c.equals is not None and not (lo == c.equals and hi == c.equals):
        return f"not equal to {c.equals}"
    if c.min is not None and lo < c.min:
        return f"{lo} < min {c.min}"
    if c.max is not None and hi > c.max:
        return f"{hi} > max {c.max}"
    return None


# --- figures -------------------------------------------------------------------------------
#: ``phase_as_planned`` allows the run to end up to one host period before the plan.
_PERIOD_TOLERANCE_S = 0.0005


def _minmax(x: NDArray[np.float64]) -> dict[str, float | None]:
    finite = x[np.isfinite(x)]
    if finite.size == 0:
        return {"min": None, "max": None}
    return {"min": float(finite.min()), "max": float(finite.max())}


def _periods_s(t_ns: NDArray[np.int64], sim_time_ns: int) -> NDArray[np.float64]:
    """How long each row stands for: to the next row, the last one to the end."""
    if t_ns.size == 0:
        return np.zeros(0)
    ends = np.append(t_ns[1:], max(int(t_ns[-1]), sim_time_ns))
    return np.asarray((ends - t_ns) * 1e-9, np.float64)


def _joint_figures(arrays: Mapping[str, NDArray[Any]], k: int, pm_pa: float, pm_auto: bool,
                   steps: float) -> dict[str, Any]:
    err_deg = np.degrees(column(arrays, "q_rad")[:, k] - column(arrays, "q_des_rad")[:, k])
    err_deg = err_deg[np.isfinite(err_deg)]
    p_bar = column(arrays, "p_pa") / PA_PER_BAR
    front, rear = MUSCLE_FRONT_REAR[k]
    valves = np.asarray(arrays["valves"], np.int64)[:, [2 * k, 2 * k + 1]]
    switches = int(np.abs(np.diff(valves, axis=0, prepend=0)).sum())
    air = _used(column(arrays, "air_drawn_joint_kg")[:, k])
    return {
        "max_abs_tracking_error_deg": float(np.abs(err_deg).max()) if err_deg.size else None,
        "rms_tracking_error_deg": (float(np.sqrt(np.mean(err_deg**2)))
                                   if err_deg.size else None),
        "torque_nm": _minmax(column(arrays, "tau_nm")[:, k]),
        "pressure_bar": {"front": _minmax(p_bar[:, front]), "rear": _minmax(p_bar[:, rear])},
        "pressure_sum_bar": _minmax(p_bar[:, front] + p_bar[:, rear]),
        "pm_bar": pm_pa / PA_PER_BAR,
        "pm_auto": bool(pm_auto),
        "air_used_kg": air,
        "air_used_per_step_kg": air / steps if steps > 0 else None,
        "valve_switches": switches,
        "max_inlets_open": int(max(valves.max(initial=0), 0)),
        "max_outlets_open": int(max(-valves.min(initial=0), 0)),
    }


def _flags(status: int, unit: int) -> dict[str, bool]:
    out: dict[str, bool] = {}
    for name, bit in STATUS_FLAGS.items():
        if name in ("sensor_fault_1", "sensor_fault_2"):
            if unit >= len(MUSCLE_FRONT_REAR):
                continue  # the sensor unit has no muscles
            muscle = 0 if name.endswith("1") else 1
            side = "front" if MUSCLE_FRONT_REAR[unit][0] == 2 * unit + muscle else "rear"
            out[f"sensor_fault_{side}"] = bool(status & bit)
        else:
            out[name] = bool(status & bit)
    return dict(sorted(out.items(), key=lambda kv: _FLAG_ORDER[kv[0]]))


_FLAG_ORDER = {name: i for i, name in enumerate(_flag_names())}


def _unit_figures(arrays: Mapping[str, NDArray[Any]], u: int, periods_s: NDArray[np.float64],
                  stats: Mapping[str, Any]) -> dict[str, Any]:
    safe = np.asarray(arrays["safe"], bool)[:, u]
    status = np.asarray(arrays["unit_status"], np.int64)[:, u]
    seen = int(np.bitwise_or.reduce(status)) if status.size else 0
    last = int(status[-1]) if status.size else 0
    out: dict[str, Any] = {"cpu_load": float(stats["cpu_load"]), "overruns": int(stats["overruns"]),
                           "safe_state_entries": int(rising_edges(safe).sum()),
                           "safe_at_end": bool(safe[-1]) if safe.size else False,
                           "safe_time_s": float((periods_s * safe).sum()),
                           "flags_seen": _flags(seen, u), "flags_at_end": _flags(last, u)}
    for key, value in stats.items():
        if key not in out:
            out[key] = _number(value, f"unit stat {key}")
    return out


def _number(value: Any, what: str) -> int | float | None:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"{what} must be a number, got {value!r}")
    return value if isinstance(value, int) else finite_or_none(value)


def _used(cumulative: NDArray[np.float64]) -> float:
    """What a cumulative column grew by over the run (NaN when it was not recorded)."""
    return float(cumulative[-1] - cumulative[0]) if cumulative.size else 0.0


def _zmp_outside(arrays: Mapping[str, NDArray[Any]], body: BodyParams,
                 ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Per row: the ZMP at or beyond the foot's edge (−heel … toe; NaN counts as
    beyond), and its distance inside the nearer edge, m (negative beyond)."""
    zmp = column(arrays, "zmp_x_m")
    inside_m = np.minimum(zmp + body.foot_heel_m, body.foot_toe_m - zmp)
    outside = ~(inside_m > 0)  # NaN is outside
    # ... except before the first measurement (over a link: the replies read while the
    # stand still held the robot carry no ZMP)
    outside[:int(np.argmax(np.isfinite(zmp))) if np.isfinite(zmp).any() else zmp.size] = False
    return outside, inside_m


def _single_support_time_s(arrays: Mapping[str, NDArray[Any]], configuration: str,
                           sim_time_s: float, body: BodyParams) -> float:
    """How long single support lasted: to the end of the run, or to the first instant
    the ZMP reached the foot's edge (paper §5: the robot tips over); 0 when suspended."""
    if configuration != "single_support":
        return 0.0
    t = np.asarray(arrays[TIME_COLUMN], np.int64)
    outside, _ = _zmp_outside(arrays, body)
    if not outside.any():
        return sim_time_s
    return float((t[int(np.argmax(outside))] - (t[0] if t.size else 0)) * 1e-9)


def _stability(arrays: Mapping[str, NDArray[Any]], configuration: str,
               body: BodyParams) -> tuple[bool | None, float | None]:
    """(the ZMP never reached the foot's edge, its smallest distance inside an edge, m):
    the stability verdict of §5; (None, None) when suspended."""
    if configuration != "single_support":
        return None, None
    outside, inside_m = _zmp_outside(arrays, body)
    finite = inside_m[np.isfinite(inside_m)]
    return (not bool(outside.any()),
            float(finite.min()) if finite.size else None)


def build_summary(arrays: Mapping[str, NDArray[Any]], scenario: ScenarioInfo, *,
                  sim_time_ns: int, wall_time_s: float,
                  link_stats: Mapping[str, int | float],
                  unit_stats: Mapping[str, Mapping[str, int | float]],
                  log_sha256: str, events: Sequence[RunEvent] = (),
                  host_stats: Mapping[str, int | float] | None = None,
                  extra: Mapping[str, Any] | None = None,
                  body: BodyParams | None = None,
                  realtime: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The summary of one run (docs/summary.md), criteria evaluated.

    ``arrays``: :meth:`Recorder.as_arrays`. ``sim_time_ns``: virtual time the
    run covered. ``link_stats``: at least :data:`LINK_KEYS` (other numbers
    are copied). ``unit_stats``: per unit name (the six joints and
    ``"sensor"``) at least :data:`UNIT_KEYS`, ``cpu_load`` as a fraction of the
    cycle budget (mean); other numbers are copied. ``events``: the recorder's
    events; those of kind :data:`FAULT_EVENT` are listed under ``faults``.
    ``host_stats`` (numbers) goes to ``host``, ``extra`` (any JSON) to
    ``extra``. ``realtime``: the wall-clock loop's figures of a real-time run
    (empty in virtual time). ``body`` gives the foot length for ``single_support_time_s``.
    Non-finite numbers become null. ``data_sha256`` is :func:`~hil_tests.digest.data_sha256`
    of ``arrays``, ``environment`` :func:`~hil_tests.digest.environment_fingerprint`.
    """
    check_arrays(arrays)
    joints = tuple(scenario.joint_names)
    units = unit_names(joints)
    missing = [k for k in LINK_KEYS if k not in link_stats]
    if missing:
        raise ParameterError(f"link_stats lacks {', '.join(missing)}")
    for u in units:
        lacking = [k for k in UNIT_KEYS if k not in unit_stats.get(u, {})]
        if lacking:
            raise ParameterError(f"unit_stats[{u!r}] lacks {', '.join(lacking)}")
    unknown = sorted(set(unit_stats) - set(units))
    if unknown:
        raise ParameterError(f"unit_stats names unknown units {unknown}; valid: {list(units)}")
    sim_time_s = sim_time_ns * 1e-9
    t = np.asarray(arrays[TIME_COLUMN], np.int64)
    periods = _periods_s(t, sim_time_ns)
    air = _used(column(arrays, "air_drawn_kg"))
    unit_figs = {name: _unit_figures(arrays, u, periods, unit_stats[name])
                 for u, name in enumerate(units)}
    body = body or BodyParams()
    single = scenario.configuration == "single_support"
    ss_time = _single_support_time_s(arrays, scenario.configuration, sim_time_s, body)
    planned = scenario.planned_single_support_time_s
    within, edge = _stability(arrays, scenario.configuration, body)
    # A step's air: the single-support phase stands for its step; a suspended run
    # covers sim_time / T_step steps; a walk on the ground counts its touch-downs.
    walk = walk_figures(arrays, body) if is_walk(arrays) else no_walk()
    if walk["steps_completed"] is not None:
        steps = float(walk["steps_completed"])
    else:
        steps = ((1.0 if single else sim_time_s / scenario.step_time_s) if sim_time_s > 0
                 else 0.0)
    summary: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "configuration": scenario.configuration,
        "seed": int(scenario.seed),
        "passed": False,
        "lucy_hil_version": __version__,
        "sim_time_s": sim_time_s,
        "wall_time_s": float(wall_time_s),
        "real_time_factor": sim_time_s / wall_time_s if wall_time_s > 0 else None,
        "single_support_time_s": ss_time,
        "planned_single_support_time_s": planned,
        # the planned phase ran to its end (within a period) without tipping over
        "phase_as_planned": (ss_time >= planned - _PERIOD_TOLERANCE_S
                             if single and planned is not None else None),
        "zmp_within_foot": within,
        "zmp_edge_margin_m": edge,
        "zmp_x_m": _minmax(column(arrays, "zmp_x_m")),
        "body_angle_deg": _minmax(np.degrees(column(arrays, "body_angle_rad"))),
        "air_used_kg": air,
        "steps": steps,
        "air_used_per_step_kg": air / steps if steps > 0 else None,
        "safe_state_entries": sum(f["safe_state_entries"] for f in unit_figs.values()),
        "walk": walk,
        "joints": {name: _joint_figures(arrays, k, scenario.pm_pa[k], scenario.pm_auto[k], steps)
                   for k, name in enumerate(joints)},
        "link": {k: _number(v, f"link stat {k}") for k, v in link_stats.items()},
        "units": unit_figs,
        "host": {k: _number(v, f"host stat {k}") for k, v in (host_stats or {}).items()},
        "realtime": dict(realtime or {}),
        "extra": dict(extra or {}),
        "faults": [e.as_dict() for e in events if e.kind == FAULT_EVENT],
        "log_sha256": log_sha256,
        # the numbers' digest (no file format in it) and what the numbers depend on
        "data_sha256": data_sha256(arrays),
        "environment": environment_fingerprint(),
    }
    summary = _json_safe(summary)
    verdicts = evaluate_criteria(summary, scenario.criteria)
    summary["criteria"] = verdicts
    summary["passed"] = all(v["passed"] for v in verdicts)
    return summary


def _json_safe(x: Any) -> Any:
    """Numpy scalars to Python, non-finite floats to None, tuples to lists."""
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def summary_json(summary: Mapping[str, Any]) -> str:
    """The file's text: strict JSON (no NaN), two-space indent, key order kept."""
    return json.dumps(summary, indent=2, allow_nan=False) + "\n"


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> None:
    """Write ``summary.json`` atomically (temp file, then rename)."""
    text = summary_json(summary).encode()
    with atomic_output(path) as f:
        f.write(text)


# --- the terminal table ----------------------------------------------------------------------
def _fmt(x: Any, spec: str = ".3g") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return format(x, spec)
    if isinstance(x, Mapping) and set(x) == {"min", "max"}:
        return f"{_fmt(x['min'], spec)}..{_fmt(x['max'], spec)}"
    return str(x)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(header, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
              for r in rows]
    return lines


def _by_name(verdicts: Sequence[Mapping[str, Any]]) -> list[list[Mapping[str, Any]]]:
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for v in verdicts:
        groups.setdefault(v["name"], []).append(v)
    return list(groups.values())


def _criterion_rows(group: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The terminal lines of one criterion: one per failing value (every member of a glob
    that fails, marked ``k/n`` of the glob's n), else one saying all passed."""
    failing = [v for v in group if not v["passed"]]
    if not failing:
        shown = group[0]
        limit = " ".join(f"{k} {_fmt(x, '.4g')}" for k, x in shown["limit"].items())
        if len(group) == 1:
            return [["PASS", str(shown["name"]), shown["signal"], _fmt(shown["value"], ".4g"),
                     limit]]
        return [["PASS", str(shown["name"]), str(shown.get("pattern", shown["signal"])),
                 f"all {len(group)} pass", limit]]
    rows = []
    for i, v in enumerate(failing, 1):
        limit = " ".join(f"{k} {_fmt(x, '.4g')}" for k, x in v["limit"].items())
        if "reason" in v:
            limit += f" ({v['reason']})"
        if len(group) > 1:
            limit += f" [{i}/{len(failing)} failing of {len(group)}]"
        verdict = "FAIL" if v["passed"] is False else "N/A"
        rows.append([verdict, str(v["name"]), v["signal"], _fmt(v["value"], ".4g"), limit])
    return rows


def _fault_line(f: Mapping[str, Any]) -> str:
    """``0.2000 s link_loss: link lost for 50 ms``: when, which fault (its kind: the
    event's ``fault`` detail or its source), what it did (its text, or its details)."""
    kind = f.get("fault") or f["source"] or f["kind"]
    where = f" ({f['source']})" if f.get("fault") and f["source"] else ""
    what = f.get("text") or ", ".join(f"{k}={v}" for k, v in f.items()
                                      if k not in ("t_s", "kind", "source", "fault"))
    return f"{_fmt(f['t_s'], '.4f')} s {kind}{where}" + (f": {what}" if what else "")


def _grams(kg: float | None) -> float | None:
    return None if kg is None else kg * 1e3


def format_summary(summary: Mapping[str, Any]) -> str:
    """A plain-text report of a summary for the terminal."""
    s = summary
    verdict = "PASSED" if s["passed"] else "FAILED"
    lost = (s.get("realtime") or {}).get("link_lost")
    if lost:  # a run over a link that lost it mid-run (hil_tests.host_run.LinkLostError)
        verdict += (f" (the link was lost {lost['t_s']:.3f} s into the loop, in period "
                    f"{lost['period']}: the figures are of the periods before)")
    lines = [f"scenario {s['scenario']} ({s['configuration']}), seed {s['seed']}: {verdict}",
             f"sim {_fmt(s['sim_time_s'], '.3f')} s, wall {_fmt(s['wall_time_s'], '.2f')} s, "
             f"real-time factor {_fmt(s['real_time_factor'], '.2f')}; single support "
             f"{_fmt(s['single_support_time_s'], '.3f')} s; ZMP x {_fmt(s['zmp_x_m'], '.4f')} m; "
             f"upper body {_fmt(s['body_angle_deg'], '.2f')} deg; air used "
             f"{_fmt(_grams(s['air_used_kg']), '.3f')} g, "
             f"{_fmt(_grams(s['air_used_per_step_kg']), '.3f')} g per step",
             ""]
    rows = [[name, _fmt(j["max_abs_tracking_error_deg"], ".2f"), _fmt(j["torque_nm"], ".1f"),
             _fmt(j["pressure_bar"]["front"], ".2f"), _fmt(j["pressure_bar"]["rear"], ".2f"),
             _fmt(j["pm_bar"], ".2f") + (" auto" if j["pm_auto"] else ""),
             _fmt(_grams(j["air_used_per_step_kg"]), ".3f"), str(j["valve_switches"])]
            for name, j in s["joints"].items()]
    lines += _table(["joint", "max|err| deg", "torque N m", "front bar", "rear bar", "pm bar",
                     "air g/step", "valve switches"], rows)
    lines.append("")
    rows = [[name, _fmt(u["cpu_load"] * 100 if u["cpu_load"] is not None else None, ".1f"),
             str(u["overruns"]), str(u["safe_state_entries"]), _fmt(u["safe_at_end"])]
            for name, u in s["units"].items()]
    lines += _table(["unit", "cpu %", "overruns", "safe entries", "safe at end"], rows)
    link = s["link"]
    lines += ["", "link: " + ", ".join(f"{k.replace('_', ' ')} {_fmt(link.get(k))}"
                                        for k in LINK_KEYS)]
    if s["faults"]:
        lines.append("faults: " + "; ".join(_fault_line(f) for f in s["faults"]))
    lines.append("")
    rows = [row for group in _by_name(s["criteria"]) for row in _criterion_rows(group)]
    if rows:
        lines += _table(["", "criterion", "signal", "value", "limit"], rows)
    else:
        lines.append("no criteria")
    return "\n".join(lines) + "\n"


__all__ = ["ANY", "FAULT_EVENT", "JOINT", "JSON_SCHEMA_PATH", "LINK_KEYS", "SCHEMA_VERSION",
           "SENSOR_UNIT_NAME", "STATUS_FLAGS", "SUMMARY_SCHEMA", "UNIT", "UNIT_KEYS", "Criterion",
           "ScenarioInfo", "build_summary", "check_signal_path", "evaluate_criteria",
           "format_summary", "json_schema", "lookup", "summary_json", "write_summary"]


if __name__ == "__main__":  # python -m hil_tests.summary: (re)write the shipped JSON Schema
    JSON_SCHEMA_PATH.parent.mkdir(parents=True, exist_ok=True)
    JSON_SCHEMA_PATH.write_text(json_schema_text())
    print(f"wrote {JSON_SCHEMA_PATH}")
