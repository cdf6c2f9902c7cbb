"""A sweep's ``report.html``: one self-contained page (figures inline as base64 PNG).

What it shows (docs/sweeps.md): the pass rate with its 95 % Wilson interval;
the varied keys; per criterion how many cases pass and its margin's minimum,
median and maximum (the margin of :mod:`hil_tests.verdicts`: how far the
worst value lies inside the limits, in the signal's unit); the distribution
of each criterion's margin; the margin against each varied key; the worst
cases, each with the one ``lucy-hil run`` command that reproduces it; the
failed and the invalid cases. Criteria whose margin is the same in every
case (a count that stays 0, a time that is the run's length) are listed,
not plotted, and do not rank the worst cases.

The figures are also written to ``DIR/figures/*.png``. Nothing from the wall
clock enters the page: the same results give the same bytes.
"""

from __future__ import annotations

import base64
import html
import io
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil_tests.runlog import atomic_output
from hil_tests.tables import UNIT_SUFFIXES, split_unit
from hil_tests.verdicts import CriterionResult, criterion_results, format_limit, format_value

if TYPE_CHECKING:
    from hil_tests.sweep import CaseRecord

#: Worst cases listed.
WORST_SHOWN = 10
#: Failed or invalid cases listed at most.
LISTED_MAX = 50
#: The 95 % two-sided normal quantile of the Wilson interval.
Z_95 = 1.959963984540054
FIGURES_DIR = "figures"
REPORT_HTML = "report.html"
_PASS_COLOUR = "#2b7bba"
_FAIL_COLOUR = "#d7301f"


def wilson_interval(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a pass rate k/n (0..1 each end)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def signal_unit(pattern: str) -> str:
    """The unit a criterion's key path names (``joints.*.pressure_bar.*`` -> bar gauge)."""
    for segment in reversed(pattern.split(".")):
        suffix = split_unit(segment)[1]
        if suffix:
            return UNIT_SUFFIXES[suffix]
    return ""


class _Criterion:
    """One criterion across the sweep's cases."""

    def __init__(self, name: str, per_case: dict[str, CriterionResult]) -> None:
        self.name = name
        self.per_case = per_case
        self.margins = {cid: r.margin for cid, r in per_case.items() if r.margin is not None}
        first = next(iter(per_case.values()))
        self.pattern = first.pattern
        self.limit = first.limit
        self.unit = signal_unit(self.pattern)

    @property
    def varies(self) -> bool:
        return len(set(self.margins.values())) > 1

    @property
    def passes(self) -> int:
        return sum(1 for r in self.per_case.values() if r.passed)


def _criteria(records: Sequence[CaseRecord]) -> list[_Criterion]:
    groups: dict[str, dict[str, CriterionResult]] = {}
    for rec in records:
        if rec.summary is None:
            continue
        for r in criterion_results(rec.summary.get("criteria", [])):
            groups.setdefault(r.name, {})[rec.id] = r
    return [_Criterion(name, per_case) for name, per_case in groups.items()]


def worst_cases(records: Sequence[CaseRecord], criteria: Sequence[_Criterion] | None = None,
                ) -> list[tuple[CaseRecord, str, float]]:
    """Cases from the worst: failed first (most failing criteria), then by the smallest
    relative margin over the criteria whose margin varies; ``(record, criterion,
    margin)``, the criterion of a failed case one it failed (margin nan for a
    criterion without one, a boolean's)."""
    criteria = _criteria(records) if criteria is None else criteria
    ranking = [c for c in criteria if c.varies] or list(criteria)
    scored = []
    for rec in records:
        if rec.summary is None:
            continue
        results = [(c.name, c.per_case[rec.id]) for c in ranking if rec.id in c.per_case]
        rel: list[tuple[float, str, float]] = []
        for name, r in results:
            m, rm = r.margin, r.relative_margin
            if m is not None and rm is not None:
                rel.append((rm, name, m))
        failed = [(c.name, c.per_case[rec.id]) for c in criteria if rec.id in c.per_case
                  and c.per_case[rec.id].passed is False]
        n_failed = len(failed)
        worst = min(rel) if rel else (math.inf, "", math.nan)
        if failed:  # a failed case is named by a criterion it failed, not a passing one
            by_margin = [(r.relative_margin, name, r.margin) for name, r in failed
                         if r.margin is not None and r.relative_margin is not None]
            worst = min(by_margin) if by_margin else (-math.inf, failed[0][0], math.nan)
        scored.append(((-n_failed, worst[0], rec.id), rec, worst[1], worst[2]))
    scored.sort(key=lambda s: s[0])
    return [(rec, name, m) for _, rec, name, m in scored]


# --- figures --------------------------------------------------------------------------------
def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    return buf.getvalue()


def _figure(width_in: float, height_in: float) -> Any:
    """A figure with fixed margins in inches (a constrained layout costs as much again as
    drawing, and the report is drawn after the cases, on the sweep's critical path)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    fig.subplots_adjust(left=0.75 / width_in, right=1 - 0.15 / width_in,
                        bottom=0.55 / height_in, top=1 - 0.55 / height_in,
                        wspace=0.3, hspace=0.45)
    return fig


def _view(c: _Criterion, failed: set[str]) -> tuple[float, float]:
    """The margin range a plot shows: the passing cases' and 0 (the limit), padded; the
    failed cases far outside it are drawn at its lower edge."""
    ok = [m for cid, m in c.margins.items() if cid not in failed] or list(c.margins.values())
    lo, hi = min(min(ok), 0.0), max(max(ok), 0.0)
    pad = 0.08 * (hi - lo or 1.0)
    return lo - pad, hi + pad


def _margin_figure(criteria: Sequence[_Criterion], records: Sequence[CaseRecord]) -> Any:
    n = len(criteria)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig = _figure(4.0 * cols, 2.8 * rows)
    failed = {r.id for r in records if r.passed is False}
    for i, c in enumerate(criteria):
        ax = fig.add_subplot(rows, cols, i + 1)
        lo, hi = _view(c, failed)
        inside = [m for m in c.margins.values() if m >= lo]
        ok = [m for cid, m in c.margins.items() if cid not in failed and m >= lo]
        bad = [m for cid, m in c.margins.items() if cid in failed and m >= lo]
        bins = [min(inside) + (max(inside) - min(inside)) * k / 20 for k in range(21)]
        ax.hist([ok, bad], bins=bins, stacked=True, color=[_PASS_COLOUR, _FAIL_COLOUR],
                label=["case passed", "case failed"])
        ax.axvline(0.0, color=_FAIL_COLOUR, lw=1.0, ls="--")
        ax.set_xlim(lo, hi)
        below = len(c.margins) - len(inside)
        if below:
            ax.text(0.02, 0.95, f"{below} failed cases below {lo:.3g}", transform=ax.transAxes,
                    fontsize=7, color=_FAIL_COLOUR, va="top")
        ax.set_title(c.name, fontsize=10)
        ax.set_xlabel(f"margin ({c.unit})" if c.unit else "margin", fontsize=8)
        ax.set_ylabel("cases", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle("distribution of each criterion's margin (dashed: the limit)", fontsize=10)
    return fig


def _scatter_figure(criteria: Sequence[_Criterion], records: Sequence[CaseRecord],
                    keys: Sequence[str]) -> Any:
    from matplotlib.ticker import MaxNLocator

    recs = [r for r in records if r.summary is not None]
    failed = {r.id for r in recs if r.passed is False}
    fig = _figure(3.4 * len(keys), 2.4 * len(criteria))
    for i, c in enumerate(criteria):
        lo, hi = _view(c, failed)
        shown = [r for r in recs if r.id in c.margins]
        ms = [max(c.margins[r.id], lo) for r in shown]
        clipped = [c.margins[r.id] < lo for r in shown]
        colours = [_FAIL_COLOUR if r.id in failed else _PASS_COLOUR for r in shown]
        for j, key in enumerate(keys):
            ax = fig.add_subplot(len(criteria), len(keys), i * len(keys) + j + 1)
            xs_raw = [r.values.get(key) for r in shown]
            numeric = all(isinstance(x, int | float) and not isinstance(x, bool)
                          for x in xs_raw)
            if numeric:
                xs: list[Any] = xs_raw
                ax.xaxis.set_major_locator(MaxNLocator(4))
            else:  # levels that are not numbers: one column each, in first-seen order
                levels = list(dict.fromkeys(format_value(x) for x in xs_raw))
                xs = [levels.index(format_value(x)) for x in xs_raw]
                ax.set_xticks(range(len(levels)), levels, fontsize=7)
            for marker, pick in (("o", False), ("v", True)):
                idx = [k for k in range(len(shown)) if clipped[k] == pick]
                ax.scatter([xs[k] for k in idx], [ms[k] for k in idx], s=14 if pick else 12,
                           c=[colours[k] for k in idx], marker=marker, linewidths=0)
            ax.axhline(0.0, color=_FAIL_COLOUR, lw=0.8, ls="--")
            ax.set_ylim(lo, hi)
            ax.tick_params(labelsize=7)
            if i == len(criteria) - 1:
                ax.set_xlabel(key, fontsize=8)
            if j == 0:
                unit = f" ({c.unit})" if c.unit else ""
                ax.set_ylabel(f"{c.name}{unit}", fontsize=8)
    fig.suptitle("margin against each varied key (dashed: the limit; red: a case that "
                 "failed; a triangle: far below, at the edge)", fontsize=10)
    return fig


# --- the page -------------------------------------------------------------------------------
_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 72em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
code { font-size: 0.85em; word-break: break-all; }
.pass { color: #1a7f37; font-weight: bold; } .fail { color: #c62828; font-weight: bold; }
img { max-width: 100%; }
"""


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """An HTML table; cells are HTML already (escape before)."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _e(x: Any) -> str:
    return html.escape(str(x))


def _verdict(passed: bool | None) -> str:
    if passed is None:
        return "invalid"
    return '<span class="pass">PASS</span>' if passed else '<span class="fail">FAIL</span>'


def _values(rec: CaseRecord, keys: Sequence[str]) -> str:
    return ", ".join(f"{_e(k)} = {_e(format_value(rec.values.get(k)))}" for k in keys) or "-"


def render_report(meta: Mapping[str, Any], records: Sequence[CaseRecord],
                  figures: Mapping[str, bytes]) -> str:
    """The page's HTML for a sweep's ``sweep.json`` content and its records."""
    keys = list(meta.get("keys", []))
    n = len(records)
    judged = [r for r in records if r.passed is not None]
    k = sum(1 for r in judged if r.passed)
    lo, hi = wilson_interval(k, len(judged))
    criteria = _criteria(records)
    parts = [f"<h1>Sweep of {_e(meta.get('name', ''))}</h1>",
             f"<p>Scenario <code>{_e(meta.get('scenario', ''))}</code>, {n} cases "
             f"({_e(meta.get('sampler', ''))}, sweep seed {_e(meta.get('seed', ''))}), code "
             f"{_e(meta.get('code_version', ''))}. Reproduce the whole sweep:</p>",
             f"<p><code>{_e(meta.get('command', ''))}</code></p>"]
    rate = 100.0 * k / len(judged) if judged else 0.0
    parts.append(f"<h2>Pass rate: {k} of {len(judged)} = {rate:.1f} %</h2>"
                 f"<p>95 % Wilson interval {100 * lo:.1f} … {100 * hi:.1f} %"
                 + (f"; {n - len(judged)} invalid cases (below)" if n > len(judged) else "")
                 + ".</p>")
    if keys:
        parts.append("<h2>Varied keys</h2>" + _table(
            ["key", "spec", "values taken"],
            [[_e(key), _e(spec), _e(_span(records, key))]
             for key, spec in zip(keys, meta.get("vary", []), strict=False)]))
    rows = []
    for c in criteria:
        ms = sorted(c.margins.values())
        stats = ([format_value(ms[0]), format_value(statistics.median(ms)),
                  format_value(ms[-1])] if ms else ["-", "-", "-"])
        worst_id = (min(c.margins, key=lambda cid: (c.margins[cid], cid))
                    if ms and c.varies else "-")
        rows.append([_e(c.name), f"<code>{_e(c.pattern)}</code>", _e(format_limit(c.limit)),
                     _e(c.unit), f"{c.passes} / {len(c.per_case)}", *map(_e, stats), _e(worst_id),
                     "" if c.varies else "same in every case"])
    parts.append("<h2>Criteria</h2><p>Margin: how far the worst value lies inside the "
                 "limits, in the signal's unit (negative: outside).</p>" + _table(
                     ["criterion", "signal", "limit", "unit", "cases passing", "min margin",
                      "median", "max", "worst case", ""], rows))
    for name, title in (("margins", "Margins"), ("margin_vs_keys", "Margin against each key")):
        if name in figures:
            b64 = base64.b64encode(figures[name]).decode()
            parts.append(f"<h2>{title}</h2><img alt='{name}' src='data:image/png;base64,{b64}'>")
    worst = worst_cases(records, criteria)[:WORST_SHOWN]
    if worst:
        parts.append("<h2>Worst cases</h2><p>Ranked by failing criteria, then by the "
                     "smallest margin relative to its limit (among criteria whose margin "
                     "varies). Each command reproduces its case from the sweep's folder.</p>"
                     + _table(["case", "verdict", "values", "seed", "closest criterion",
                               "margin", "reproduce"],
                              [[_e(r.id), _verdict(r.passed), _values(r, keys), _e(r.seed),
                                _e(name), _e(format_value(m)), f"<code>{_e(r.command)}</code>"]
                               for r, name, m in worst]))
    failed = [r for r in records if r.passed is False][:LISTED_MAX]
    if failed:
        parts.append("<h2>Failed cases</h2>" + _table(
            ["case", "values", "seed", "failed criteria"],
            [[_e(r.id), _values(r, keys), _e(r.seed), _e(_failures(r))] for r in failed]))
    invalid = [r for r in records if r.error is not None][:LISTED_MAX]
    if invalid:
        parts.append("<h2>Invalid cases</h2><p>These could not be built (the gait planner "
                     "refused them or a fault falls after the gait's end).</p>" + _table(
                         ["case", "values", "why"],
                         [[_e(r.id), _values(r, keys), _e(r.error)] for r in invalid]))
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>lucy-hil sweep: {_e(meta.get('name', ''))}</title><style>{_CSS}</style>"
            "</head><body>\n" + "\n".join(parts) + "\n</body></html>\n")


def _span(records: Sequence[CaseRecord], key: str) -> str:
    xs = [r.values.get(key) for r in records]
    nums = [x for x in xs if isinstance(x, int | float) and not isinstance(x, bool)]
    if xs and len(nums) == len(xs):
        return f"{format_value(min(nums))} … {format_value(max(nums))}"
    return ", ".join(dict.fromkeys(format_value(x) for x in xs))


def _failures(rec: CaseRecord) -> str:
    assert rec.summary is not None
    return "; ".join(f"{r.name}: {r.message()}" for r in
                     criterion_results(rec.summary.get("criteria", [])) if r.passed is False)


def report_figures(meta: Mapping[str, Any], records: Sequence[CaseRecord]) -> dict[str, bytes]:
    """The report's figures as PNG bytes: ``margins`` and ``margin_vs_keys`` (when there
    is something to plot)."""
    plotted = [c for c in _criteria(records) if c.varies and "equals" not in c.limit]
    out: dict[str, bytes] = {}
    if plotted:
        out["margins"] = _png(_margin_figure(plotted, records))
        if meta.get("keys"):
            out["margin_vs_keys"] = _png(_scatter_figure(plotted, records, meta["keys"]))
    return out


def write_report(out: Path, meta: Mapping[str, Any], records: Sequence[CaseRecord],
                 ) -> list[Path]:
    """``out/report.html`` and ``out/figures/*.png``; the files written."""
    figures = report_figures(meta, records)
    files = [out / REPORT_HTML]
    if figures:
        (out / FIGURES_DIR).mkdir(exist_ok=True)
    for name, png in figures.items():
        files.append(out / FIGURES_DIR / f"{name}.png")
        with atomic_output(files[-1]) as f:
            f.write(png)
    with atomic_output(files[0]) as f:
        f.write(render_report(meta, records, figures).encode())
    return files
