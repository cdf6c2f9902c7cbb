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
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_tests.sweep import HEADLINE, RESULTS_CSV, SWEEP_JSON, load_sweep
from hil_tests.verdicts import CriterionResult, criterion_results, format_value
from lucy_hil.errors import ParameterError

#: Keys that come from the wall clock (they differ from run to run): prefixes.
WALL_CLOCK = ("wall_time_s", "real_time_factor", "realtime", "host.compute_ns_max")
#: Other differing figures listed at most.
OTHERS_SHOWN = 40


@dataclass(frozen=True)
class Output:
    """A run's or a sweep's output folder, read."""

    path: Path
    kind: str  #: "run" or "sweep"
    data: dict[str, Any]  #: summary.json or sweep.json
    records: tuple[Any, ...] = ()  #: a sweep's CaseRecords


def load_output(path: str | Path) -> Output:
    """Read ``path``: a run's folder (or its summary.json) or a sweep's folder."""
    p = Path(path)
    if p.is_dir() and (p / SWEEP_JSON).exists():
        meta, records = load_sweep(p)
        return Output(p, "sweep", meta, tuple(records))
    summary = p / "summary.json" if p.is_dir() else p
    if not summary.exists():
        raise ParameterError(f"{p}: neither a run's output (summary.json) nor a sweep's "
                             f"({SWEEP_JSON})")
    try:
        return Output(p, "run", json.loads(summary.read_text()))
    except ValueError as exc:
        raise ParameterError(f"{summary}: not valid JSON: {exc}") from None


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


def compare_runs(a: Output, b: Output) -> tuple[list[str], bool]:
    """Two summaries: figures, criteria, digests; True when a verdict differs."""
    sa, sb = a.data, b.data
    lines = [f"A: {a.path} ({sa.get('scenario')}, seed {sa.get('seed')})",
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


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return ""


def compare_sweeps(a: Output, b: Output) -> tuple[list[str], bool]:
    """Two sweeps: pass rates, criteria, the cases whose verdicts differ, digests."""
    lines = []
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
    ha, hb = _sha256(a.path / RESULTS_CSV), _sha256(b.path / RESULTS_CSV)
    same_logs = sum(1 for i in ids if i in ra and i in rb and ra[i].summary and rb[i].summary
                    and ra[i].summary.get("log_sha256")
                    and ra[i].summary.get("log_sha256") == rb[i].summary.get("log_sha256"))
    both = sum(1 for i in ids if i in ra and i in rb)
    lines += ["", f"results.csv sha256: A {ha or '-'}", f"                    B {hb or '-'}",
              "  " + ("identical" if ha and ha == hb else "different"),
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
