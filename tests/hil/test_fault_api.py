"""Faults from scripts: seconds and the scenario file's keys, validated with the same
messages, the project's errors (never a bare ValueError/IndexError), noted in the
events; one class per kind in one registry; saving a script's run."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from hil_tests.faults import FAULTS, Fault, ValveStuckOpen, fault_from_keys
from hil_tests.testbench import Testbench
from lucy_hil.errors import LucyHilError, ParameterError, ScenarioError


def test_a_script_injects_faults_in_seconds_and_they_reach_the_events(
        bench: Callable[..., Testbench], tmp_path: Path) -> None:
    tb = bench("paper_single_support")
    tb.run_until_s(0.05)
    stuck = tb.valve_stuck_open(at_s=0.06, joint="stance_knee", muscle="front",
                                valve="inlet1", duration_s=0.02)
    tb.link_loss(at_s=tb.t_s, duration_s=0.01)
    assert isinstance(stuck, ValveStuckOpen) and stuck.at_ns == 60_000_000
    tb.run_until_s(0.1)
    knee = tb.unit("stance_knee")
    assert knee.faults.valve_stuck_open_mask == 0  # freed again at 0.08 s
    texts = [text for _t, text in tb.events]
    assert f"stance_knee valves 0x{stuck.port_mask:03x} stuck open" in texts
    assert "link lost for 10 ms" in texts and "link lost for 10 ms: over" in texts
    result = tb.save(tmp_path)
    faults = json.loads((tmp_path / "summary.json").read_text())["faults"]
    assert [f["text"] for f in faults] == [t for t in texts if t != "release"]
    assert (tmp_path / "run.mcap").stat().st_size > 0 and result.summary["sim_time_s"] == 0.1
    assert len(list(tmp_path.glob("fig*.png"))) == 7


@pytest.mark.parametrize(("call", "says"), [
    (lambda tb: tb.valve_stuck_open(0.2e9, "stance_knee", "front", "inlet1"),
     "at_s: 2e+08 is out of range"),  # a time in ns where seconds belong
    (lambda tb: tb.valve_stuck_open(0.2, "stance_kne", "front", "inlet1"),
     "joint: 'stance_kne' is not one of"),
    (lambda tb: tb.valve_stuck_open(0.2, "left_knee", "front", "inlet1"),
     "a joint of the suspended configuration"),
    (lambda tb: tb.valve_stuck_open(0.2, "stance_knee", "middle", "inlet1"),
     "muscle: 'middle' is not one of 'front', 'rear'"),
    (lambda tb: tb.valve_stuck_open(0.2, "stance_knee", "front", "inlet3"),
     "valve: 'inlet3' is not one of"),
    (lambda tb: tb.sensor_stuck(0.2, "stance_knee", "rear", "middle"),
     "rail: 'middle' is not one of 'high', 'low'"),
    (lambda tb: tb.supply_drop(0.2, to_bar=9.0), "to_bar: 9 is out of range"),
    (lambda tb: tb.encoder_glitch(0.2, "stance_hip", 0), "counts: 0 is out of range"),
    (lambda tb: tb.unit_reset(0.2, "stance_kneee"), "'stance_knee'?"),
    (lambda tb: tb.host_miss(0.2, periods=-1), "periods: -1 is out of range"),
    (lambda tb: tb.inject("link_loss", at_s=0.2, duration_ms=50), "write duration_s"),
    (lambda tb: tb.inject("link_lost", at_s=0.2), "'link_loss'?"),
])
def test_bad_script_faults_are_the_scenario_files_messages(
        bench: Callable[..., Testbench], call: Callable[[Testbench], Fault], says: str) -> None:
    tb = bench("paper_single_support")
    with pytest.raises(ScenarioError) as err:
        call(tb)
    assert says in str(err.value)
    assert not isinstance(err.value, ValueError | IndexError)


def test_faults_in_the_past_or_fixed_at_build_are_refused(
        bench: Callable[..., Testbench]) -> None:
    tb = bench("paper_single_support")
    tb.run_until_s(0.1)
    with pytest.raises(ParameterError, match="lies in the past"):
        tb.link_loss(at_s=0.05, duration_s=0.01)
    with pytest.raises(ParameterError, match="fixed when the robot is built"):
        tb.inject("crystal_error", unit="stance_knee", ppm=100)


def test_fault_values_are_checked_by_the_classes_themselves() -> None:
    with pytest.raises(ParameterError, match="unknown joint"):
        ValveStuckOpen(0, "stance_kne", "front", "inlet1")
    with pytest.raises(TypeError):  # no index to disagree with the name
        ValveStuckOpen(0, joint="stance_knee", joint_index=2, muscle="front",  # type: ignore[call-arg]
                       valve="inlet1")
    knee = ValveStuckOpen(0, "stance_knee", "front", "inlet1")
    assert knee.joint_index == 1 and knee.port_mask & 0xFFF == knee.port_mask
    with pytest.raises(LucyHilError):
        fault_from_keys("valve_stuck_open", "single_support", 6e5, at_s=0.1)  # keys missing


def test_every_kind_is_one_class_in_the_registry() -> None:
    assert len(FAULTS) == len(set(FAULTS.values())) == 9
    for kind, cls in FAULTS.items():
        assert cls.kind == kind and cls.side in ("robot", "medium", "host", "build")
        assert cls.read is not Fault.read and cls.schedule is not Fault.schedule


def test_save_failed_writes_the_benches_of_a_failing_test(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_x="""
        def test_fails(bench):
            tb = bench("paper_single_support", duration_s=0.01)
            tb.run()
            assert False, "on purpose"

        def test_passes(bench):
            bench("paper_single_support", duration_s=0.01).run()
    """)
    out = pytester.path / "saved"
    res = pytester.runpytest("--lucy-save-failed", str(out))  # the plugin: its entry point
    res.assert_outcomes(passed=1, failed=1)
    assert (out / "test_fails" / "summary.json").exists()
    assert (out / "test_fails" / "run.mcap").exists()
    assert not (out / "test_passes").exists()
