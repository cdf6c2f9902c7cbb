"""The ``lucy_hil`` pytest plugin: scenario files as tests, and the ``bench`` fixture.

Installed with lucy-hil and registered by its ``pytest11`` entry point, so no
conftest line is needed.

**Scenario files.** ``pytest my_scenario.toml`` (or a folder of them) runs
each scenario once and reports each of its criteria as a test item
(``my_scenario.toml::tracking``), failing with the values and limits that
failed (:mod:`hil_tests.verdicts`); the worst value, its signal, the limits
and the margin are the item's ``user_properties`` (pytest's own
``--junitxml`` writes them). A file is collected when it is TOML with
top-level ``name`` and ``configuration`` keys (a file named on the command
line always is, so its errors show). The ini option ``lucy_hil_scenarios``
chooses which: ``all`` (default: every scenario file pytest finds) or
``explicit`` (only files named on the command line or under a folder named
there, not those reached through ``testpaths``; this repository uses it, so
``./dev test`` does not run the shipped scenarios a second time: their own
test does). ``--hil-out DIR`` writes each run's summary.json and log to
``DIR/<scenario name>/``. A scenario that cannot be loaded is a collection
error of one line.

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
import tomllib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from lucy_hil.errors import LucyHilError

if TYPE_CHECKING:  # the simulation is imported when a bench or a scenario is first used
    from hil_tests.testbench import Testbench

SCENARIOS = Path(__file__).parent / "scenarios"
#: ``lucy_hil_scenarios`` ini values.
COLLECT_MODES = ("all", "explicit")


def scenario_path(name: str) -> Path:
    """A shipped scenario by name, or a path to a TOML file."""
    p = Path(name)
    return p if p.suffix == ".toml" else SCENARIOS / f"{name}.toml"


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


# --- scenario files as tests ----------------------------------------------------------------
def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addini("lucy_hil_scenarios", "which scenario TOML files are collected: all (every "
                  "one found) or explicit (only those named on the command line, or under a "
                  "folder named there)", default="all")
    group = parser.getgroup("lucy-hil")
    group.addoption("--hil-out", metavar="DIR", default=None,
                    help="write each collected scenario's summary.json and run log to "
                    "DIR/<name>/")
    group.addoption("--lucy-save-failed", metavar="DIR", default=None,
                    help="save every bench of a failing test (run.mcap, summary.json, "
                    "figures) to DIR/<test name>/")


def _named_paths(config: pytest.Config) -> list[Path]:
    """The paths named on the command line (none when pytest used testpaths)."""
    if config.args_source != pytest.Config.ArgsSource.ARGS:
        return []
    root = Path(config.invocation_params.dir)
    return [(root / arg.split("::")[0]).resolve() for arg in config.args]


def _is_scenario(path: Path) -> bool:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return "name" in data and "configuration" in data


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if file_path.suffix != ".toml":
        return None
    config = parent.config
    mode = config.getini("lucy_hil_scenarios")
    if mode not in COLLECT_MODES:
        raise pytest.UsageError(f"lucy_hil_scenarios = {mode!r}: choose "
                                f"{' or '.join(COLLECT_MODES)}")
    path = file_path.resolve()
    named = _named_paths(config)
    given = path in named
    if mode == "explicit" and not (given or any(n in path.parents for n in named)):
        return None
    if not given and not _is_scenario(file_path):
        return None
    return ScenarioFile.from_parent(parent, path=file_path)


class ScenarioFile(pytest.File):
    """A scenario TOML file: loaded (validated) at collection, run once on first use."""

    def collect(self) -> Iterable[pytest.Item]:
        from hil_tests.scenario import load_scenario

        self.scenario = load_scenario(self.path)
        self._summary: dict[str, Any] | None = None
        self._error: LucyHilError | None = None
        names = list(dict.fromkeys(c.name for c in self.scenario.criteria))
        for name in names or [RUN_ITEM]:
            yield CriterionItem.from_parent(self, name=name)

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException],
                     style: Any = None) -> Any:
        if isinstance(excinfo.value, LucyHilError):
            return str(excinfo.value)
        return super().repr_failure(excinfo)  # a Collector's takes no style

    def summary(self) -> dict[str, Any]:
        """The run's summary (the scenario is run on the first call); a LucyHilError
        from the run is raised again for every item."""
        if self._summary is None and self._error is None:
            from hil_tests.runner import run_scenario

            out = self.config.getoption("hil_out")
            try:
                self._summary = run_scenario(self.scenario, Path(out) / self.scenario.name
                                             if out else None, plots=False).summary
            except LucyHilError as exc:
                self._error = exc
        if self._error is not None:
            raise self._error
        assert self._summary is not None
        return self._summary


#: The one item of a scenario without criteria: the run completes.
RUN_ITEM = "run"


class CriterionFailed(Exception):
    """A criterion of a collected scenario failed (its message names values and limits)."""


class CriterionItem(pytest.Item):
    """One criterion of a collected scenario."""

    parent: ScenarioFile

    def runtest(self) -> None:
        from hil_tests.junit import criterion_properties
        from hil_tests.verdicts import criterion_results, exact_text

        summary = self.parent.summary()
        if self.name == RUN_ITEM and not self.parent.scenario.criteria:
            return
        result = next(r for r in criterion_results(summary["criteria"]) if r.name == self.name)
        self.user_properties += [(k, exact_text(v)) for k, v in criterion_properties(result)]
        if result.passed is False:
            lines = result.message(sep="\n  ")  # one failing value a line
            raise CriterionFailed(f"{self.name}:\n  {lines}")
        if result.passed is None:
            pytest.skip(f"{self.name}: not judged ({result.worst.get('reason', '')})")

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException],
                     style: Any = None) -> Any:
        if isinstance(excinfo.value, CriterionFailed | LucyHilError):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, f"{self.parent.scenario.name}::{self.name}"
