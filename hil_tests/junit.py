"""JUnit XML for CI: ``--junitxml FILE`` on ``lucy-hil run`` and ``lucy-hil sweep``.

The file CI dashboards read (Jenkins, GitLab, GitHub test reporters):
``<testsuites><testsuite><testcase>``, a ``<failure>`` in each failed case.

- ``run``: one testsuite (the scenario), one testcase per **criterion**;
  its properties are the criterion's key path, the worst value and its
  concrete signal, the limits (``min``, ``max``, ``equals``) and the margin
  (:mod:`hil_tests.verdicts`); a failure's message names each failing value
  and its limit. A criterion that could not be judged (over a link: not
  observable from the host) is ``<skipped>``.
- ``sweep``: one testsuite (the sweep), one testcase per **case**; its
  properties are the varied values, the seed, each criterion's worst value and
  margin, and the command that reproduces it; the failure message names the
  failing criteria with their values and limits. An invalid case is an
  ``<error>``.
- ``conformance`` passes ``--junitxml`` to pytest, whose own file has one
  testcase per check.

Numbers are written with ``repr`` (exact); nothing from the wall clock but
the ``time`` attributes enters the file.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil_tests.runlog import atomic_output
from hil_tests.verdicts import (
    CriterionResult,
    criterion_results,
    exact_text,
    format_limit,
    format_value,
)

if TYPE_CHECKING:
    from hil_tests.sweep import CaseRecord


def _properties(parent: ET.Element, props: Sequence[tuple[str, Any]]) -> None:
    if props:
        el = ET.SubElement(parent, "properties")
        for name, value in props:
            ET.SubElement(el, "property", name=name, value=exact_text(value))


def criterion_properties(r: CriterionResult, prefix: str = "") -> list[tuple[str, Any]]:
    """A criterion's properties: key path, worst signal and value, limits, margin."""
    props: list[tuple[str, Any]] = [(f"{prefix}signal", r.pattern),
                                    (f"{prefix}worst_signal", r.signal),
                                    (f"{prefix}value", r.value)]
    props += [(f"{prefix}{k}", v) for k, v in r.limit.items()]
    props.append((f"{prefix}margin", r.margin))
    return props


def _suite(root: ET.Element, name: str, cases: Sequence[ET.Element],
           props: Sequence[tuple[str, Any]], time_s: float) -> ET.Element:
    """The one testsuite of ``root``, its counts copied onto ``root``."""
    counts = {attr: str(sum(1 for c in cases if c.find(tag) is not None))
              for tag, attr in (("failure", "failures"), ("error", "errors"),
                                ("skipped", "skipped"))}
    suite = ET.SubElement(root, "testsuite", {"name": name, "tests": str(len(cases)),
                                              **counts, "time": f"{time_s:.3f}"})
    _properties(suite, props)
    suite.extend(cases)
    root.set("tests", str(len(cases)))
    for attr, n in counts.items():
        root.set(attr, n)
    return suite


def run_junit(summary: Mapping[str, Any]) -> ET.Element:
    """A run's ``<testsuites>``: one testcase per criterion of its summary.json."""
    name = str(summary.get("scenario", "scenario"))
    cases = []
    for r in criterion_results(summary.get("criteria", [])):
        case = ET.Element("testcase", classname=f"lucy-hil.run.{name}", name=r.name,
                          time="0")
        _properties(case, criterion_properties(r))
        if r.passed is False:
            msg = f"{r.name}: {r.message()}"
            failure = ET.SubElement(case, "failure", message=msg, type="criterion")
            failure.text = "\n".join(
                f"{v['signal']} = {format_value(v.get('value'))} "
                f"(limit {format_limit(v.get('limit', {}))}): "
                f"{'PASS' if v.get('passed') else v.get('reason', 'FAIL')}"
                for v in r.verdicts)
        elif r.passed is None:
            reason = next((v.get("reason", "") for v in r.verdicts if "reason" in v),
                          "not judged")
            ET.SubElement(case, "skipped", message=f"{r.name}: {reason}")
        cases.append(case)
    root = ET.Element("testsuites", name="lucy-hil run")
    _suite(root, name, cases, [("seed", summary.get("seed")),
                               ("configuration", summary.get("configuration")),
                               ("lucy_hil_version", summary.get("lucy_hil_version")),
                               ("log_sha256", summary.get("log_sha256"))],
           float(summary.get("wall_time_s") or 0.0))
    return root


def sweep_junit(meta: Mapping[str, Any], records: Sequence[CaseRecord],
                wall_s: float = 0.0) -> ET.Element:
    """A sweep's ``<testsuites>``: one testcase per case."""
    name = str(meta.get("name", "sweep"))
    keys = list(meta.get("keys", []))
    cases = []
    for rec in records:
        label = ", ".join(f"{k}={format_value(rec.values.get(k))}" for k in keys)
        case = ET.Element("testcase", classname=f"lucy-hil.sweep.{name}",
                          name=f"case {rec.id}" + (f" ({label})" if label else ""), time="0")
        props: list[tuple[str, Any]] = [(k, rec.values.get(k)) for k in keys]
        props.append(("seed", rec.seed))
        results = criterion_results(rec.summary.get("criteria", [])) if rec.summary else []
        for r in results:
            props += [(f"{r.name}.value", r.value), (f"{r.name}.margin", r.margin)]
            props += [(f"{r.name}.{k}", v) for k, v in r.limit.items()]
        props.append(("command", rec.command))
        _properties(case, props)
        if rec.error is not None:
            ET.SubElement(case, "error", message=rec.error, type="invalid case")
        elif rec.passed is False:
            bad = [r for r in results if r.passed is False]
            msg = "; ".join(f"{r.name}: {r.message()}" for r in bad)
            failure = ET.SubElement(case, "failure", message=msg, type="criteria")
            failure.text = f"reproduce: {rec.command}"
        cases.append(case)
    root = ET.Element("testsuites", name="lucy-hil sweep")
    _suite(root, name, cases, [("scenario", meta.get("scenario")),
                               ("command", meta.get("command")),
                               ("code_version", meta.get("code_version"))], wall_s)
    return root


def write_junit(path: str | Path, root: ET.Element) -> Path:
    """Write the XML atomically (UTF-8, with its declaration)."""
    ET.indent(root)
    data = ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"
    path = Path(path)
    if path.parent != Path(""):
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as f:
        f.write(data)
    return path
