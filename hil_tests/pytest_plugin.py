"""pytest fixtures for HIL scenario scripts (registered as the ``lucy_hil`` plugin).

``bench`` is a factory: ``bench("paper_single_support", seed=3)`` loads a
shipped scenario (or any TOML path), builds the wired testbench with the
scenario's faults scheduled, and returns it unrun; drive it in virtual time
with ``run_for_s``, ``wait_for`` (a :class:`lucy_hil.errors.SimTimeoutError`
when a condition does not hold in time), inject faults at any moment with the
scenario file's keys in seconds (``link_loss(at_s=..., duration_s=...)``,
``host_miss``, ``valve_stuck_open``, ... or ``inject(kind, **keys)``), and read
any signal of the host (``bench.host``), the units (``bench.units``,
``bench.unit(name)``), the bus (``bench.bus``, ``bench.link``) and the plant
(``bench.plant``, through its port). ``bench.save(DIR)`` writes the run's log,
summary and figures; ``pytest --lucy-save-failed DIR`` does that for every bench
of a failing test, in ``DIR/<test name>/`` (``-<n>`` for a test's n-th bench).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from hil_tests.testbench import Testbench

SCENARIOS = Path(__file__).parent / "scenarios"


def scenario_path(name: str) -> Path:
    """A shipped scenario by name, or a path to a TOML file."""
    p = Path(name)
    return p if p.suffix == ".toml" else SCENARIOS / f"{name}.toml"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("lucy-hil")
    group.addoption("--lucy-save-failed", metavar="DIR", default=None,
                    help="save every bench of a failing test (run.mcap, summary.json, "
                    "figures) to DIR/<test name>/")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None],
                              ) -> Iterator[None]:
    report = yield
    item.stash.setdefault(_FAILED, False)
    if report.failed:  # type: ignore[attr-defined]
        item.stash[_FAILED] = True
    return report


_FAILED = pytest.StashKey[bool]()


@pytest.fixture
def bench(request: pytest.FixtureRequest) -> Iterator[Callable[..., Testbench]]:
    """Factory: ``bench(scenario="paper_single_support", **overrides) -> Testbench``.

    Every bench it made is closed (its links released) after the test, and saved when
    the test failed and ``--lucy-save-failed DIR`` was given.
    """
    from hil_tests.runner import build_bench
    from hil_tests.scenario import load_scenario

    made: list[Testbench] = []

    def make(scenario: str = "paper_single_support", **overrides: Any) -> Testbench:
        tb = build_bench(load_scenario(scenario_path(scenario), **overrides))
        made.append(tb)
        return tb

    yield make
    for tb in made:
        tb.close()
    save_dir = request.config.getoption("lucy_save_failed", default=None)
    if save_dir and request.node.stash.get(_FAILED, False):
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
        for i, tb in enumerate(made):
            out = Path(save_dir) / (name if len(made) == 1 else f"{name}-{i + 1}")
            tb.save(out)
