"""``lucy-hil compare OUT_A OUT_B``: two runs or two sweeps side by side.

A run's folder holds ``summary.json``, a sweep's ``sweep.json`` (and its
cases). For two runs: the headline figures of each with the difference, every
other figure that differs, each criterion's worst value and verdict
(:mod:`hil_tests.verdicts`), and the digests (the run logs' sha256: the same
scenario, seed and code give the same bytes). For two sweeps: the pass rates,
each criterion's passes and smallest margin, the cases (matched by id) whose
verdicts differ, and the digests (results.csv's sha256, how many cases have the
same run log). :func:`compare` returns the text and whether a criterion's
verdict differs, which is the command's exit status 1.

What it reads is checked first; what it cannot read as a run's or a sweep's output
is one :class:`ParameterError` line naming the file (the command's exit 2), never a
traceback or a hang: a file that is not a regular file (stat first: a FIFO or a
device is never opened), JSON that is not an object of the expected shape
(:data:`SUMMARY_KEYS`, the criteria as :mod:`hil_tests.verdicts` reads them, a
sweep's cases) or nests deeper than :data:`MAX_DEPTH`, an empty results.csv, and a
folder that still holds the in-progress mark of a run that did not finish
(:data:`hil_tests.runlog.IN_PROGRESS_NAME`: its files may be an earlier run's). Two
runs or sweeps of different scenarios are compared with a note saying so first.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_tests.files import read_regular_file
from hil_tests.runlog import IN_PROGRESS_NAME
from hil_tests.summary import SCHEMA_VERSION, SUMMARY_SCHEMA
from hil_tests.sweep import (
    CASE_JSON,
    CASES_DIR,
    HEADLINE,
    MAX_CASES,
    RESULTS_CSV,
    SUMMARY_JSON,
    SWEEP_JSON,
    load_sweep,
)
from hil_tests.verdicts import CriterionResult, criterion_results, format_value
from lucy_hil.errors import ParameterError

#: Keys that come from the wall clock (they differ from run to run): prefixes.
WALL_CLOCK = ("wall_time_s", "real_time_factor", "realtime", "host.compute_ns_max")
#: Other differing figures listed at most.
OTHERS_SHOWN = 40
#: The keys every summary.json has (hil_tests.summary.build_summary) that compare needs;
#: their JSON types are SUMMARY_SCHEMA's (not null).
SUMMARY_KEYS = ("schema_version", "scenario", "seed", "passed", "criteria")
#: The keys of a criterion's verdict (docs/summary.md) and their JSON types; "number"
#: admits integers, a tuple any of them.
VERDICT_KEYS: dict[str, str | tuple[str, ...]] = {
    "name": "string", "signal": "string", "value": "any", "limit": "object",
    "passed": ("boolean", "null")}
#: Optional keys of a verdict and their JSON types.
VERDICT_OPTIONAL = {"pattern": "string", "reason": "string"}
#: A verdict's limit keys; each a number or a boolean.
LIMIT_KEYS = ("min", "max", "equals")
#: The keys of sweep.json (hil_tests.sweep.plan_json) that compare needs, and of each case.
SWEEP_KEYS = {"name": "string", "scenario": "string", "cases": "array"}
SWEEP_CASE_KEYS = {"id": "string", "hash": "string", "values": "object", "seed": "integer"}
#: The keys of a case's case.json (hil_tests.sweep.read_case reads them).
CASE_KEYS: dict[str, str | tuple[str, ...]] = {
    "id": "string", "hash": "string", "values": "object", "seed": "integer",
    "command": "string", "error": ("string", "null")}
#: Deepest nesting of objects and arrays read (summary.json, case.json and sweep.json nest
#: 4 or 5 levels); deeper input could overflow the stack of the code that walks it.
MAX_DEPTH = 100
#: Problems a refusal names at most.
PROBLEMS_SHOWN = 4


@dataclass(frozen=True)
class Output:
    """A run's or a sweep's output folder, read."""

    path: Path
    kind: str  #: "run" or "sweep"
    data: dict[str, Any]  #: summary.json or sweep.json
    records: tuple[Any, ...] = ()  #: a sweep's CaseRecords


def load_output(path: str | Path) -> Output:
    """Read ``path``: a run's folder (or its summary.json) or a sweep's folder, checked
    (module docstring)."""
    p = Path(path)
    if p.is_dir() or os.path.lexists(p):
        check_finished(p if p.is_dir() else p.parent)
    if p.is_dir() and os.path.lexists(p / SWEEP_JSON):
        check_sweep(p)
        meta, records = load_sweep(p)
        return Output(p, "sweep", meta, tuple(records))
    summary = p / SUMMARY_JSON if p.is_dir() else p
    if not os.path.lexists(summary):
        raise ParameterError(f"{p}: neither a run's output (summary.json) nor a sweep's "
                             f"({SWEEP_JSON})")
    data = read_json(summary, "run summary")
    check_summary(data, summary)
    return Output(p, "run", data)


def _json_type(x: Any) -> str:
    """``x``'s JSON type in SUMMARY_SCHEMA's words."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "boolean"
    if isinstance(x, int):
        return "integer"
    if isinstance(x, float):
        return "number"
    if isinstance(x, str):
        return "string"
    return "array" if isinstance(x, list) else "object"


def _a(json_type: str) -> str:
    return json_type if json_type == "null" else (
        f"an {json_type}" if json_type[0] in "aeiou" else f"a {json_type}")


def _type_problem(where: str, x: Any, want: str | tuple[str, ...]) -> str | None:
    """Why ``x`` is not of JSON type ``want`` (or one of them), or None."""
    wants = (want,) if isinstance(want, str) else want
    got = _json_type(x)
    if "any" in wants or got in wants or (got == "integer" and "number" in wants):
        return None
    return f"{where} is {_a(got)}, not {' or '.join(_a(w) for w in wants)}"


def _refuse(path: Path, what: str, problems: Sequence[str]) -> None:
    """One ParameterError line naming ``path`` and its first problems (none: nothing)."""
    if problems:
        more = len(problems) - PROBLEMS_SHOWN
        raise ParameterError(f"{path}: not a lucy-hil {what}: "
                             + "; ".join(problems[:PROBLEMS_SHOWN])
                             + (f" (and {more} more)" if more > 0 else ""))


def _depth_problem(x: Any) -> str | None:
    """Why the JSON value ``x`` is too deep, or holds an integer no float can hold (the
    figures are floats), or None; iterative, so that it cannot overflow the stack."""
    stack = [(x, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict | list):
            if depth > MAX_DEPTH:
                return f"nested deeper than {MAX_DEPTH} levels"
            stack += [(c, depth + 1) for c in (v.values() if isinstance(v, dict) else v)]
        elif (isinstance(v, int) and not isinstance(v, bool)
              and abs(v) > sys.float_info.max):
            return f"an integer of {v.bit_length()} bits, beyond a float's range"
    return None


def read_json(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in the regular file ``path``
    (:func:`hil_tests.files.read_regular_file`); one ParameterError line naming ``path``
    otherwise, ``what`` saying what was expected
    ("run summary")."""
    data = read_regular_file(path)
    try:
        x = json.loads(data)
    except RecursionError:
        raise ParameterError(f"{path}: not a lucy-hil {what}: JSON nested too deeply to "
                             f"read") from None
    except ValueError as exc:  # UnicodeDecodeError too
        raise ParameterError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(x, dict):
        raise ParameterError(f"{path}: not a lucy-hil {what} (a JSON object expected)")
    _refuse(path, what, [p for p in [_depth_problem(x)] if p])
    return x


def _keys_problems(x: Mapping[str, Any], keys: Mapping[str, str | tuple[str, ...]],
                   where: str = "") -> list[str]:
    """Each of ``keys`` missing from ``x`` or of another JSON type."""
    missing = [k for k in keys if k not in x]
    problems = [f"{where or 'it'} has no {', '.join(missing)}"] if missing else []
    return problems + [p for k, want in keys.items() if k in x
                       for p in [_type_problem(f"{where}{'.' if where else ''}{k}", x[k],
                                               want)] if p]


def _verdict_problems(v: Any, where: str) -> list[str]:
    """Why ``v`` is not a verdict :mod:`hil_tests.verdicts` can read."""
    if not isinstance(v, dict):
        return [p for p in [_type_problem(where, v, "object")] if p]
    problems = _keys_problems(v, VERDICT_KEYS, where)
    problems += [p for k, want in VERDICT_OPTIONAL.items() if k in v
                 for p in [_type_problem(f"{where}.{k}", v[k], want)] if p]
    if "name" in v and v["name"] == "":
        problems.append(f"{where}.name is empty")
    limit = v.get("limit")
    if isinstance(limit, dict):
        problems += [f"{where}.limit.{k} is not a limit ({', '.join(LIMIT_KEYS)})"
                     for k in limit if k not in LIMIT_KEYS]
        problems += [p for k in LIMIT_KEYS if k in limit
                     for p in [_type_problem(f"{where}.limit.{k}", limit[k],
                                             ("number", "boolean"))] if p]
    return problems


def check_summary(data: Mapping[str, Any], path: Path) -> None:
    """One ParameterError line unless ``data`` is a summary.json compare can read: the
    :data:`SUMMARY_KEYS` of their types, this layout's schema_version, and criteria that
    are verdicts (:data:`VERDICT_KEYS`)."""
    problems = _keys_problems(data, {k: SUMMARY_SCHEMA[k] for k in SUMMARY_KEYS})
    criteria = data.get("criteria")
    if isinstance(criteria, list):
        problems += [p for i, v in enumerate(criteria)
                     for p in _verdict_problems(v, f"criteria[{i}]")]
    _refuse(path, "run summary", problems)
    if data["schema_version"] != SCHEMA_VERSION:
        raise ParameterError(f"{path}: schema_version {data['schema_version']}; this "
                             f"lucy-hil reads summaries of schema_version {SCHEMA_VERSION}")


def check_finished(folder: Path) -> None:
    """One ParameterError line when ``folder`` holds the in-progress mark of a run
    (:data:`~hil_tests.runlog.IN_PROGRESS_NAME`) that did not finish or still runs: its
    files may be an earlier run's beside a killed one's. The mark's command is named."""
    mark = folder / IN_PROGRESS_NAME
    if not os.path.lexists(mark):
        return
    try:
        info = read_json(mark, "in-progress mark")
    except ParameterError:
        info = {}
    said = ", ".join(" ".join(str(w).split()) for w in [  # one line, whatever the mark says
        info.get("what") if isinstance(info.get("what"), str) else "",
        f"pid {info['pid']}" if _json_type(info.get("pid")) == "integer" else "",
        f"started {info['started']}" if isinstance(info.get("started"), str) else ""] if w)
    raise ParameterError(f"{folder}: a run into this folder did not finish or still runs"
                         f" ({said or 'its ' + IN_PROGRESS_NAME + ' is unreadable'}): the "
                         f"files there may be an earlier run's; rerun it, or compare "
                         f"another folder")


def _case_id_problem(x: Any, where: str) -> str | None:
    if isinstance(x, str) and (x in ("", ".", "..") or x.startswith(".") or "/" in x
                               or "\0" in x):
        return f"{where} {x!r} is not a case folder's name"
    return None


def check_sweep(folder: Path) -> dict[str, Any]:
    """sweep.json, checked with the files of each case it lists that
    :func:`hil_tests.sweep.load_sweep` will read (case.json, the summary, no in-progress
    mark); one ParameterError line naming the file at fault otherwise."""
    path = folder / SWEEP_JSON
    meta = read_json(path, "sweep")
    problems = _keys_problems(meta, SWEEP_KEYS)
    cases = meta.get("cases")
    if isinstance(cases, list):
        if not cases:
            problems.append("it lists no cases")
        elif len(cases) > MAX_CASES:
            problems.append(f"it lists {len(cases)} cases, more than {MAX_CASES}")
        for i, c in enumerate(cases[:MAX_CASES + 1]):
            where = f"cases[{i}]"
            if not isinstance(c, dict):
                problems += [p for p in [_type_problem(where, c, "object")] if p]
                continue
            problems += _keys_problems(c, SWEEP_CASE_KEYS, where)
            problems += [p for p in [_case_id_problem(c.get("id"), f"{where}.id")] if p]
        ids = [c.get("id") for c in cases if isinstance(c, dict)]
        twice = sorted({i for i in ids if isinstance(i, str) and ids.count(i) > 1})
        if twice:
            problems.append(f"case id {twice[0]} is listed more than once")
    _refuse(path, "sweep", problems)
    for c in meta["cases"]:
        check_case(folder / CASES_DIR / c["id"], c["id"])
    return meta


def check_case(folder: Path, case_id: str) -> None:
    """A sweep's case folder as :func:`hil_tests.sweep.read_case` reads it: none yet
    (an unfinished case), or case.json and, unless the case is invalid, its summary."""
    check_finished(folder)
    path = folder / CASE_JSON
    if not os.path.lexists(path):
        return
    meta = read_json(path, "sweep case")
    problems = _keys_problems(meta, CASE_KEYS)
    if not problems and meta["id"] != case_id:
        problems.append(f"its id is {meta['id']!r}, its folder's {case_id!r}")
    _refuse(path, "sweep case", problems)
    if not meta["error"]:
        summary = folder / SUMMARY_JSON
        if not os.path.lexists(summary):
            raise ParameterError(f"{folder}: {CASE_JSON} says the case ran, but it has no "
                                 f"{SUMMARY_JSON}")
        check_summary(read_json(summary, "run summary"), summary)


def flatten(x: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """Dotted paths and the numbers, booleans and strings under them (lists skipped)."""
    if isinstance(x, Mapping):
        for k, v in x.items():
            yield from flatten(v, f"{prefix}{k}.")
    elif not isinstance(x, list):
        yield prefix[:-1], x


def _diff(a: Any, b: Any) -> str:
    if (isinstance(a, int | float) and isinstance(b, int | float)
            and not isinstance(a, bool) and not isinstance(b, bool)):
        return format_value(b - a)
    return "same" if a == b else "differs"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
            for r in [header, *rows]]


def _verdict_text(r: CriterionResult | None) -> str:
    if r is None:
        return "-"
    v = {True: "PASS", False: "FAIL", None: "not judged"}[r.passed]
    return f"{format_value(r.value)} {v}"


def _scenario_note(name_a: Any, name_b: Any) -> list[str]:
    """The first line when A and B ran different scenarios (their figures and criteria
    then mean different things)."""
    return [] if name_a == name_b else [f"note: different scenarios: {name_a} vs {name_b}"]


def compare_runs(a: Output, b: Output) -> tuple[list[str], bool]:
    """Two summaries: figures, criteria, digests; True when a verdict differs."""
    sa, sb = a.data, b.data
    lines = _scenario_note(sa.get("scenario"), sb.get("scenario"))
    lines += [f"A: {a.path} ({sa.get('scenario')}, seed {sa.get('seed')})",
              f"B: {b.path} ({sb.get('scenario')}, seed {sb.get('seed')})", ""]
    fa, fb = dict(flatten(sa)), dict(flatten(sb))
    rows = [[k, format_value(fa.get(k)), format_value(fb.get(k)), _diff(fa.get(k), fb.get(k))]
            for k in HEADLINE]
    lines += _table(["figure", "A", "B", "B - A"], rows)
    others = [k for k in dict.fromkeys([*fa, *fb])
              if k not in HEADLINE and not k.startswith(WALL_CLOCK)
              and k not in ("log_sha256", "data_sha256") and fa.get(k) != fb.get(k)]
    if others:
        lines += ["", f"{len(others)} other figures differ"
                  + (f" (first {OTHERS_SHOWN})" if len(others) > OTHERS_SHOWN else "") + ":"]
        lines += _table(["figure", "A", "B", "B - A"],
                        [[k, format_value(fa.get(k)), format_value(fb.get(k)),
                          _diff(fa.get(k), fb.get(k))] for k in others[:OTHERS_SHOWN]])
    ca = {r.name: r for r in criterion_results(sa.get("criteria", []))}
    cb = {r.name: r for r in criterion_results(sb.get("criteria", []))}
    differ = []
    rows = []
    for name in dict.fromkeys([*ca, *cb]):
        ra, rb = ca.get(name), cb.get(name)
        same = ra is not None and rb is not None and ra.passed == rb.passed
        if not same:
            differ.append(name)
        rows.append([name, _verdict_text(ra), _verdict_text(rb), "same" if same else "DIFFERS"])
    lines += ["", *_table(["criterion", "A (worst value)", "B (worst value)", "verdict"], rows)]
    la, lb = sa.get("log_sha256") or "", sb.get("log_sha256") or ""
    lines += ["", f"run log sha256: A {la or '-'}", f"                B {lb or '-'}",
              "  " + ("identical: bit-identical runs" if la and la == lb else
                      "different" if la and lb else "not both written")]
    da, db = sa.get("data_sha256") or "", sb.get("data_sha256") or ""
    if da or db:  # the numbers' own digest (hil_tests.digest), file format aside
        lines += [f"data sha256:    A {da or '-'}", f"                B {db or '-'}",
                  "  " + ("identical numbers" if da == db else "different numbers")]
    lines.append(f"verdicts: {len(rows)} criteria, {len(differ)} differ"
                 + (f" ({', '.join(differ)})" if differ else ""))
    return lines, bool(differ)


def results_sha256(folder: Path) -> str:
    """results.csv's sha256, "" when the sweep has none (it is written when every case
    has run); an empty file or one not headed by the id column is refused."""
    path = folder / RESULTS_CSV
    if not os.path.lexists(path):
        return ""
    data = read_regular_file(path)
    if not data.strip():
        raise ParameterError(f"{path}: empty; a sweep's results.csv has a header and a row "
                             f"per case")
    if data.split(b"\n", 1)[0].split(b",", 1)[0] != b"id":
        raise ParameterError(f"{path}: not a lucy-hil sweep's results (its first column "
                             f"is not id)")
    return hashlib.sha256(data).hexdigest()


def compare_sweeps(a: Output, b: Output) -> tuple[list[str], bool]:
    """Two sweeps: pass rates, criteria, the cases whose verdicts differ, digests."""
    lines = _scenario_note(a.data.get("name"), b.data.get("name"))
    for tag, o in (("A", a), ("B", b)):
        recs = o.records
        k = sum(1 for r in recs if r.passed)
        lines.append(f"{tag}: {o.path} ({o.data.get('name')}, {len(recs)} of "
                     f"{len(o.data.get('cases', []))} cases finished, {k} pass)")
    ra = {r.id: r for r in a.records}
    rb = {r.id: r for r in b.records}
    ids = list(dict.fromkeys([*ra, *rb]))
    redefined = [i for i in ids if i in ra and i in rb
                 and (ra[i].values != rb[i].values or ra[i].seed != rb[i].seed)]
    if redefined:
        lines.append(f"note: {len(redefined)} cases have other values or seeds in B "
                     f"(first: {redefined[0]}); they are compared by id")
    per_crit: dict[str, list[list[CriterionResult | None]]] = {}
    differ: list[list[str]] = []
    for i in ids:
        res = []
        for side_records in (ra, rb):
            rec = side_records.get(i)
            res.append({r.name: r for r in criterion_results(rec.summary.get("criteria", []))}
                       if rec is not None and rec.summary is not None else None)
        names = list(dict.fromkeys([*(res[0] or {}), *(res[1] or {})]))
        for name in names:
            x = (res[0] or {}).get(name)
            y = (res[1] or {}).get(name)
            per_crit.setdefault(name, []).append([x, y])
            if x is None or y is None or x.passed != y.passed:
                differ.append([i, name, _case_verdict(ra.get(i), x), _case_verdict(rb.get(i), y)])
        if not names and (ra.get(i) is None) != (rb.get(i) is None):
            differ.append([i, "-", _case_verdict(ra.get(i), None), _case_verdict(rb.get(i), None)])
    rows = []
    for name, pairs in per_crit.items():
        cells = [name]
        for side in (0, 1):
            rs = [r for r in (p[side] for p in pairs) if r is not None]
            ms = [m for m in (r.margin for r in rs) if m is not None]
            cells += [f"{sum(1 for r in rs if r.passed)}/{len(rs)}",
                      format_value(min(ms)) if ms else "-"]
        rows.append(cells)
    lines += ["", *_table(["criterion", "A passes", "A min margin", "B passes", "B min margin"],
                          rows)]
    if differ:
        lines += ["", f"{len(differ)} case verdicts differ:",
                  *_table(["case", "criterion", "A", "B"], differ)]
    ha, hb = results_sha256(a.path), results_sha256(b.path)
    same_logs = sum(1 for i in ids if i in ra and i in rb and ra[i].summary and rb[i].summary
                    and ra[i].summary.get("log_sha256")
                    and ra[i].summary.get("log_sha256") == rb[i].summary.get("log_sha256"))
    both = sum(1 for i in ids if i in ra and i in rb)
    lines += ["", f"results.csv sha256: A {ha or '-'}", f"                    B {hb or '-'}",
              "  " + ("identical" if ha and ha == hb else "different" if ha and hb else
                      "not both written (a sweep writes it once every case has run)"),
              f"run logs identical in {same_logs} of {both} cases present in both",
              f"verdicts: {len(differ)} differ"]
    return lines, bool(differ)


def _case_verdict(rec: Any, r: CriterionResult | None) -> str:
    if rec is None:
        return "missing"
    if rec.error is not None:
        return "invalid"
    return _verdict_text(r)


def compare(path_a: str | Path, path_b: str | Path) -> tuple[str, bool]:
    """The comparison's text, and True when a criterion's verdict differs."""
    a, b = load_output(path_a), load_output(path_b)
    if a.kind != b.kind:
        raise ParameterError(f"{a.path} is a {a.kind}, {b.path} a {b.kind}: compare two runs "
                             "or two sweeps")
    lines, differs = (compare_runs if a.kind == "run" else compare_sweeps)(a, b)
    return "\n".join(lines) + "\n", differs
