"""``[host] latency_us``: when the in-process bench's host sends its setpoints.

The bench's host reads its telemetry at the start of each period and sends the
period's setpoints ``latency_us`` later (hil_tests.testbench); a sweep over it
shows how the controller meets the setpoints' arrival relative to the units'
ISRs and the FX2's microframes (docs/testbench.md, "The host's latency")."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.scenario import load_scenario, loads_scenario
from hil_tests.spec import PERIOD_NS, spec_from_scenario
from hil_tests.testbench import Testbench

SCENARIO = """
name = "latency"
configuration = "single_support"
seed = 1
duration_s = 0.004
"""


def _send_offsets(latency_us: float, url: str) -> list[int]:
    """The bench's request times after each period's start (ns), over ``url``."""
    sc = loads_scenario(SCENARIO + f'link = "{url}"\n[host]\nlatency_us = {latency_us}\n')
    tb = Testbench(spec_from_scenario(sc), scenario=sc, record=False)
    sent: list[int] = []
    send_image = tb.link.send_image

    def timed(*args: Any) -> Any:
        sent.append(tb.sched.now_ns)
        return send_image(*args)

    tb.link.send_image = timed
    tb.run()
    return [(t - tb.t_release_ns) % PERIOD_NS for t in sent if t >= tb.t_release_ns]


@pytest.mark.parametrize("url", ["emu://", "serial://pty"])
@pytest.mark.parametrize("latency_us", [0, 100, 312.5])
def test_the_host_sends_latency_us_after_its_period_starts(latency_us: float, url: str) -> None:
    offsets = _send_offsets(latency_us, url)
    assert len(offsets) >= 7  # every period of the 4 ms run
    assert set(offsets) == {round(latency_us * 1000)}


def _paper_zmp(latency_us: float) -> Any:
    """The paper run's recorded ZMP (m, per period) with the host's latency at ``latency_us``."""
    sc = load_scenario(SCENARIOS / "paper_single_support.toml")
    spec = spec_from_scenario(sc)
    tb = Testbench(replace(spec, host_latency_ns=round(latency_us * 1000)), scenario=sc)
    tb.run()
    return tb.recording.recorder.as_arrays()["zmp_x_m"]  # type: ignore[union-attr]


def test_latencies_within_one_microframe_give_the_same_run() -> None:
    # docs/testbench.md, "The host's latency": on emu:// the setpoints move at the FX2's
    # 125 us microframes, so 0 and 100 us give the same bytes; 150 us reaches the units
    # a microframe later, and the start transient differs
    z0, z100, z150 = _paper_zmp(0), _paper_zmp(100), _paper_zmp(150)
    assert np.array_equal(z0, z100, equal_nan=True)
    assert not np.array_equal(z100, z150, equal_nan=True)
    assert np.nanmin(z150) < np.nanmin(z100) - 0.002  # 0.5 cm deeper (-2.13 vs -1.64 cm)
