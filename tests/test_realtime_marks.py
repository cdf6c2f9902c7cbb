"""`./dev test` runs the tests not marked ``realtime`` spread over the CPUs (pytest-xdist),
then the ``realtime`` ones alone: a test paced by the wall clock (``lucy-hil serve``, a
host in real time) must not share the machine with other tests. Here: every test that
starts one is marked, by itself or by its module's ``pytestmark``."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
#: What starts something on the wall clock in a test: ``serve`` as a subprocess or in a
#: thread, its real-time options, the host's real-time loop, a host over a live link.
WALL_CLOCK = re.compile(r'_cli\(\s*"serve"|\.serve\(|SERVE_REALTIME|RealTimeLoop\('
                        r'|run_host_over_link\(')


def _is_realtime_mark(node: ast.expr) -> bool:
    """``pytest.mark.realtime`` (or a list of marks holding it)."""
    if isinstance(node, ast.List | ast.Tuple):
        return any(_is_realtime_mark(e) for e in node.elts)
    if isinstance(node, ast.Call):
        node = node.func
    return (isinstance(node, ast.Attribute) and node.attr == "realtime"
            and isinstance(node.value, ast.Attribute) and node.value.attr == "mark")


def unmarked_wall_clock_tests(source: str) -> list[str]:
    """The test functions (and fixtures) of a module that start something on the wall
    clock (:data:`WALL_CLOCK`) without the ``realtime`` mark."""
    tree = ast.parse(source)
    for stmt in tree.body:
        if (isinstance(stmt, ast.Assign) and _is_realtime_mark(stmt.value)
                and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in stmt.targets)):
            return []
    lines = source.splitlines()
    out = []
    for fn in ast.walk(tree):
        if not isinstance(fn, ast.FunctionDef) or not fn.name.startswith("test"):
            continue
        body = "\n".join(lines[fn.lineno - 1:fn.end_lineno])
        if WALL_CLOCK.search(body) and not any(_is_realtime_mark(d) for d in fn.decorator_list):
            out.append(fn.name)
    return out


@pytest.mark.parametrize("path", sorted(p for p in TESTS.rglob("test_*.py")
                                         if p != Path(__file__).resolve()),
                         ids=lambda p: str(p.relative_to(TESTS)))
def test_every_wall_clock_test_is_marked_realtime(path: Path) -> None:
    assert unmarked_wall_clock_tests(path.read_text()) == []


def test_the_check_finds_an_unmarked_test_and_accepts_both_marks() -> None:
    bare = 'def test_a():\n    serve = _cli("serve", "x")\n'
    assert unmarked_wall_clock_tests(bare) == ["test_a"]
    assert unmarked_wall_clock_tests("import pytest\n@pytest.mark.realtime\n" + bare) == []
    assert unmarked_wall_clock_tests("pytestmark = pytest.mark.realtime\n" + bare) == []
    assert unmarked_wall_clock_tests("pytestmark = [pytest.mark.slow]\n" + bare) == ["test_a"]
    assert unmarked_wall_clock_tests('def test_b():\n    parse(["serve"])\n') == []
