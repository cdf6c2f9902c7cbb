"""``[host] latency_us``: when the in-process bench's host sends its setpoints.

The bench's host reads its telemetry at the start of each period and sends the
period's setpoints ``latency_us`` later (hil_tests.testbench); a sweep over it
shows how the controller meets the setpoints' arrival relative to the units'
ISRs and the FX2's microframes (docs/testbench.md, "The host's latency")."""

from __future__ import annotations

from typing import Any

import pytest

from hil_tests.scenario import loads_scenario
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
