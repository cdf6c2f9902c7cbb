"""The recorder's plant group written by one compiled call (LucyPlant.signals_into)
gives the bits of the plant's signals() mapping, in every configuration; a plant that
overrides signals() (the walking plant) has its own values written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil_tests.recorder import ROW_SLOTS, ROW_WIDTH
from hil_tests.runner import build_bench
from hil_tests.scenario import load_scenario
from plant.plant import LucyPlant
from plant.port import PLANT_SIGNALS, SignalRows, signal_rows

SCENARIOS = Path(__file__).parents[2] / "hil_tests" / "scenarios"
COLS = np.array([s.start if isinstance(s, slice) else s
                 for s in (ROW_SLOTS[n] for n in PLANT_SIGNALS)], np.int64)


def _row_of_mapping(values: dict[str, object]) -> np.ndarray:
    row = np.full(ROW_WIDTH, np.nan)
    for name in PLANT_SIGNALS:
        row[ROW_SLOTS[name]] = values[name]
    return row


@pytest.mark.parametrize(("scenario", "compiled"), [("paper_single_support", True),
                                                    ("fault_valve_stuck_open", True),
                                                    ("air_walk", True),
                                                    ("walk_ground", False)])
def test_signals_into_writes_the_bits_of_signals(scenario: str, compiled: bool) -> None:
    bench = build_bench(load_scenario(SCENARIOS / f"{scenario}.toml"))
    plant = bench.plant
    assert isinstance(plant, LucyPlant) and isinstance(plant, SignalRows)
    assert plant.writes_signal_rows is compiled  # the kernel, or signals() written
    assert (signal_rows(plant) is plant) is compiled  # what a recording binds
    assert (bench.recording is not None and bench.recording._plant_bound) is compiled
    seen_valves = 0
    for k in range(60):  # along the run: stand, release, motion, valves switching
        bench.run_until(int(k * 3e6))
        want = _row_of_mapping(dict(plant.signals()))
        got = np.full(ROW_WIDTH, np.nan)
        plant.signals_into(got, COLS)
        assert got.tobytes() == want.tobytes(), f"at {k * 3} ms"
        seen_valves += int(np.any(want[ROW_SLOTS["valves"]] != 0))
    assert seen_valves > 0  # some valves were open at a probe


def test_the_recording_holds_the_plant_groups_signals_each_period() -> None:
    """The bench's recording (the plant group written by the plant) against the plant's
    signals() taken at every period, after the row (the bench's on_period): each plant
    column of every row, bit for bit."""
    bench = build_bench(load_scenario(SCENARIOS / "paper_single_support.toml"))
    rec = bench.recording
    assert rec is not None and rec._plant_bound
    want: list[np.ndarray] = []

    def probe(tb: object, t_rel: int) -> None:
        if t_rel >= 0:
            want.append(_row_of_mapping(dict(bench.plant.signals())))

    bench.on_period = probe
    bench.run_until(int(0.25e9))
    rows = np.concatenate([buf for buf, _t in rec.recorder.take_full(partial=True)])
    assert len(rows) == len(want) > 400
    cols = np.concatenate([np.arange(ROW_WIDTH)[ROW_SLOTS[n]].ravel() for n in PLANT_SIGNALS])
    assert rows[:, cols].tobytes() == np.array(want)[:, cols].tobytes()
