"""pytest fixtures for HIL scenario scripts (registered as the ``lucy_hil`` plugin).

``bench`` is a factory: ``bench("paper_single_support", seed=3)`` loads a
shipped scenario (or any TOML path), builds the wired testbench with the
scenario's faults scheduled, and returns it unrun; drive it in virtual time
with ``run_for_s``, ``wait_for`` (a :class:`lucy_hil.errors.SimTimeoutError`
when a condition does not hold in time), inject faults at any moment
(``link_loss``, ``host_miss``, ``valve_stuck_open``, ...), and read any signal
of the host (``bench.host``), the units (``bench.units``, ``bench.unit(name)``),
the bus (``bench.bus``, ``bench.link``) and the plant (``bench.plant``).
"""

from __future__ import annotations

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


@pytest.fixture
def bench() -> Iterator[Callable[..., Testbench]]:
    """Factory: ``bench(scenario="paper_single_support", **overrides) -> Testbench``.

    Every bench it made is closed (its links released) after the test.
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
