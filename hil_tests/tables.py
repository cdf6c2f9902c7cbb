"""Reading validated TOML tables: keys with units, every problem reported at once.

Shared by the scenario reader (:mod:`hil_tests.scenario`) and the fault kinds
(:mod:`hil_tests.faults`): a :class:`Table` reads one TOML table key by key
(numbers with their unit and range, strings from a set of choices, booleans,
sub-tables), records each problem with its dotted key in :class:`Problems`,
and :meth:`Table.done` reports every key nobody read, suggesting the key meant
(a wrong or missing unit suffix: ``duration_ms`` -> ``duration_s``).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from lucy_hil.errors import ScenarioError

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000
NS_PER_US = 1_000
#: Longest run a scenario may ask for, s.
MAX_DURATION_S = 600.0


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


TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               list: "an array", dict: "a table"}
MISSING = object()


def describe(value: Any) -> str:
    for t, name in TYPE_NAMES.items():
        if type(value) is t:
            return f"{value!r} ({name.split(' ', 1)[1]})"
    return f"{value!r} ({type(value).__name__})"


def range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool,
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


class Problems:
    """Collects (key, message) pairs; all are reported together."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.items: list[tuple[str, str]] = []

    def add(self, key: str, message: str) -> None:
        self.items.append((key, message))

    def raise_if_any(self) -> None:
        if self.items:
            raise scenario_error(self.source, self.items)


class Table:
    """Reads one TOML table key by key; :meth:`done` reports the keys nobody read.

    ``origin`` maps a key to where its value came from when not the file
    (``--seed``).
    """

    def __init__(self, data: Mapping[str, Any], prefix: str, problems: Problems,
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
            return MISSING
        return self.data[name]

    def string(self, name: str, default: Any = MISSING, choices: Sequence[str] = (),
               what: str = "") -> Any:
        value = self._get(name, default is MISSING)
        if value is MISSING:
            return None if default is MISSING else default
        if not isinstance(value, str):
            self.problems.add(self.key(name), f"must be a string{what}, got {describe(value)}")
            return None
        if choices and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.problems.add(self.key(name), f"{value!r} is not one of "
                              f"{', '.join(map(repr, choices))}{hint}")
            return None
        return value

    def boolean(self, name: str, default: Any = MISSING) -> Any:
        value = self._get(name, default is MISSING)
        if value is MISSING:
            return None if default is MISSING else default
        if not isinstance(value, bool):
            self.problems.add(self.key(name), f"must be true or false, got {describe(value)}")
            return None
        return value

    def number(self, name: str, default: Any = MISSING, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
               integer: bool = False, nonzero: bool = False, unit: str | None = None) -> Any:
        """A number (``integer``: an integer) within the range; None on a problem."""
        value = self._get(name, default is MISSING)
        if value is MISSING:
            return None if default is MISSING else default
        unit = UNIT_SUFFIXES.get(split_unit(name)[1] or "", "") if unit is None else unit
        kind = "an integer" if integer else "a number"
        in_unit = f" of {unit}" if unit else ""
        allowed = range_text(lo, hi, lo_open, hi_open, unit)
        ok_type = (isinstance(value, int) if integer else isinstance(value, int | float))
        if isinstance(value, bool) or not ok_type:
            self.problems.add(self.key(name), f"must be {kind}{in_unit} ({allowed}), "
                              f"got {describe(value)}")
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
        if value is MISSING:
            return {}
        if not isinstance(value, dict):
            self.problems.add(self.key(name), f"must be a table ([{self.prefix}{name}]), got "
                              f"{describe(value)}")
            return None
        return value

    def array_of_tables(self, name: str) -> list[Mapping[str, Any]]:
        value = self._get(name, False)
        if value is MISSING:
            return []
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.problems.add(self.key(name), f"must be an array of tables ([[{name}]]), got "
                              f"{describe(value)}")
            return []
        return value

    def skip(self, name: str) -> Any:
        """Mark ``name`` known and return its raw value (or None)."""
        value = self._get(name, False)
        return None if value is MISSING else value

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


def ns_of(seconds: float | None, scale: int = NS_PER_S) -> int | None:
    """``seconds`` (or ms with ``scale=NS_PER_MS``) as integer ns; None stays None."""
    return None if seconds is None else round(seconds * scale)


@dataclass
class Context:
    """What fault and criteria readers need to know of the scenario so far."""

    problems: Problems
    configuration: str | None
    supply_gauge_pa: float | None
    crystal_units: set[str] = field(default_factory=set)


def scenario_error(source: str, problems: Sequence[tuple[str, str]]) -> ScenarioError:
    """One :class:`ScenarioError` listing every ``(key, message)`` of ``source``."""
    if len(problems) == 1:
        key, msg = problems[0]
        return ScenarioError(f"{source}: {key}: {msg}")
    lines = [f"{source}: {len(problems)} problems:"]
    lines += [f"  {key}: {msg}" for key, msg in problems]
    return ScenarioError("\n".join(lines))
