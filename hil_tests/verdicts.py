"""A criterion's verdicts read as one result: worst value, margin, message.

``summary.json`` holds one verdict per criterion *and matching value*
(``{"name", "signal", "value", "limit", "passed"}``, docs/summary.md): a
glob criterion such as ``joints.*.max_abs_tracking_error_deg`` yields six.
Sweeps, reports, JUnit files, the run comparison and the pytest plugin all
need the same reading of them, which lives here:

- the **margin** of a verdict: how far its value lies inside the limits, in
  the signal's own unit (``min(value - min, max - value)`` over the limits
  given; for a ``{min, max}`` range, its min against ``min`` and its max
  against ``max``); negative when the value is outside. An ``equals``
  criterion has margin ``-|value - equals|`` (0 when it holds) for numbers,
  none for booleans;
- the **relative margin**: the margin over the limit's scale (half the span
  when both limits are given, else the limit's magnitude, else 1), so that
  criteria of different units can be ranked;
- a criterion's **result**: its verdicts grouped by name, judged by the worst
  one (smallest margin; a failed verdict is worse than any passing one).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any


def _ends(value: Any) -> tuple[Any, Any]:
    if isinstance(value, Mapping) and set(value) == {"min", "max"}:
        return value["min"], value["max"]
    return value, value


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def margin(verdict: Mapping[str, Any]) -> tuple[float | None, Any]:
    """``(margin, binding value)`` of one verdict, in the signal's unit.

    The binding value is the end of a range (or the number) that sets the
    margin. ``(None, value)`` when no distance can be given (a null value, a
    boolean ``equals``)."""
    lo, hi = _ends(verdict.get("value"))
    limit = verdict.get("limit", {})
    if "equals" in limit:
        eq = limit["equals"]
        if isinstance(eq, bool) or not (_number(lo) and _number(hi)):
            return None, lo if lo == hi else verdict.get("value")
        worst = lo if abs(lo - eq) >= abs(hi - eq) else hi
        return (0.0 if worst == eq else -float(abs(worst - eq))), worst
    terms: list[tuple[float, Any]] = []
    if "min" in limit and _number(lo):
        terms.append((float(lo - limit["min"]), lo))
    if "max" in limit and _number(hi):
        terms.append((float(limit["max"] - hi), hi))
    if not terms or ("min" in limit and not _number(lo)) or ("max" in limit and not _number(hi)):
        return None, verdict.get("value")
    return min(terms, key=lambda t: t[0])


def scale(limit: Mapping[str, Any]) -> float:
    """The unit a margin is divided by for :func:`relative_margin` (signal's unit)."""
    if "min" in limit and "max" in limit and limit["max"] > limit["min"]:
        return (float(limit["max"]) - float(limit["min"])) / 2.0
    for key in ("min", "max", "equals"):
        x = limit.get(key)
        if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x:
            return abs(float(x))
    return 1.0


@dataclass(frozen=True)
class CriterionResult:
    """One criterion of one run: its verdicts judged together.

    ``passed`` is None when no verdict could be judged (over a link: not
    observable from the host). ``worst`` is the verdict with the smallest
    margin (a failing one first)."""

    name: str
    verdicts: tuple[Mapping[str, Any], ...]

    @property
    def passed(self) -> bool | None:
        judged = [v["passed"] for v in self.verdicts if v.get("passed") is not None]
        return all(judged) if judged else None

    @property
    def worst(self) -> Mapping[str, Any]:
        def key(v: Mapping[str, Any]) -> tuple[int, float]:
            m = margin(v)[0]
            return (0 if v.get("passed") is False else 1 if v.get("passed") else 2,
                    m if m is not None else math.inf)
        return min(self.verdicts, key=key)

    @property
    def margin(self) -> float | None:
        """The worst verdict's margin, in the signal's unit."""
        return margin(self.worst)[0]

    @property
    def value(self) -> Any:
        """The worst verdict's binding value (a number, a boolean or None)."""
        return margin(self.worst)[1]

    @property
    def signal(self) -> str:
        """The worst verdict's concrete key path."""
        return str(self.worst["signal"])

    @property
    def pattern(self) -> str:
        """The criterion's own key path (with its globs)."""
        w = self.worst
        return str(w.get("pattern", w["signal"]))

    @property
    def limit(self) -> Mapping[str, Any]:
        return self.worst.get("limit", {})

    @property
    def relative_margin(self) -> float | None:
        m = self.margin
        return None if m is None else m / scale(self.limit)

    def failures(self) -> list[Mapping[str, Any]]:
        return [v for v in self.verdicts if v.get("passed") is False]

    def message(self, sep: str = "; ") -> str:
        """What failed, naming each failing value and its limit (empty when it passed)."""
        return sep.join(failure_text(v) for v in self.failures())


def failure_text(verdict: Mapping[str, Any]) -> str:
    """``joints.stance_knee.max_abs_tracking_error_deg: 3.21 > max 3.0``,
    ``safe_state_entries = 1: not equal to 0.0``: the value and the limit it broke."""
    reason = verdict.get("reason") or f"fails {format_limit(verdict.get('limit', {}))}"
    if reason[:1].isdigit() or reason[:1] == "-":  # "3.21 > max 3.0": the value is in it
        return f"{verdict['signal']}: {reason}"
    return f"{verdict['signal']} = {format_value(verdict.get('value'))}: {reason}"


def criterion_results(verdicts: Iterable[Mapping[str, Any]]) -> list[CriterionResult]:
    """A summary's ``criteria`` list grouped by criterion name, in file order."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for v in verdicts:
        groups.setdefault(str(v["name"]), []).append(v)
    return [CriterionResult(name, tuple(vs)) for name, vs in groups.items()]


def format_value(x: Any) -> str:
    """A value as a report shows it: ``0.0123``, ``-0.01..0.02``, ``true``, ``null``."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        return f"{x:.6g}"
    if isinstance(x, Mapping) and set(x) == {"min", "max"}:
        return f"{format_value(x['min'])}..{format_value(x['max'])}"
    return str(x)


def exact_text(x: Any, null: str = "null") -> str:
    """A value written exactly (results.csv, JUnit properties): floats by ``repr``,
    ``true``/``false``, tables and arrays as JSON, None as ``null``."""
    if x is None:
        return null
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        return repr(x)
    if isinstance(x, list | dict):
        return json.dumps(x)
    return str(x)


def format_limit(limit: Mapping[str, Any]) -> str:
    """``min -0.03 max 0.03`` / ``equals 0``."""
    return " ".join(f"{k} {format_value(v)}" for k, v in limit.items())


def failed_names(verdicts: Sequence[Mapping[str, Any]]) -> list[str]:
    """Names of the criteria that failed (in file order)."""
    return [r.name for r in criterion_results(verdicts) if r.passed is False]
