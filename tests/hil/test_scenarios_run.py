"""Every shipped scenario passes its own criteria; same scenario + seed -> same bytes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario

#: walk_ground runs once, in tests/hil/test_walk_ground.py (a module fixture).
FILES = sorted(p for p in SCENARIOS.glob("*.toml") if p.stem != "walk_ground")


@pytest.mark.slow
@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_shipped_scenario_passes_its_criteria(path: Path) -> None:
    result = run_scenario(load_scenario(path))
    failed = [c for c in result.summary["criteria"] if not c["passed"]]
    assert result.passed, f"{path.name}: failed criteria {failed}"
    assert result.summary["sim_time_s"] > 0.5


def test_same_scenario_and_seed_give_bit_identical_logs(tmp_path: Path) -> None:
    path = SCENARIOS / "fault_usb_corrupt_1pct.toml"  # randomness: ADC noise and corruption
    a = run_scenario(load_scenario(path), tmp_path / "a", plots=False)
    b = run_scenario(load_scenario(path), tmp_path / "b", plots=False)
    c = run_scenario(load_scenario(path, seed=2), tmp_path / "c", plots=False)
    assert a.summary["log_sha256"] == b.summary["log_sha256"] != ""
    assert (tmp_path / "a" / "run.mcap").read_bytes() == (tmp_path / "b" / "run.mcap").read_bytes()
    assert c.summary["log_sha256"] != a.summary["log_sha256"]  # the seed matters


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil_tests.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_cli_run_writes_the_summary_and_exits_by_verdict(tmp_path: Path) -> None:
    paper = SCENARIOS / "paper_single_support.toml"
    res = _cli("run", str(paper), "--out", str(tmp_path / "ok"))
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((tmp_path / "ok" / "summary.json").read_text())
    assert summary["passed"] and summary["scenario"] == "paper_single_support"
    assert (tmp_path / "ok" / "run.mcap").stat().st_size > 0
    assert len(list((tmp_path / "ok").glob("fig*.png"))) == 7
    # a criterion that cannot hold: exit 1
    strict = tmp_path / "strict.toml"
    strict.write_text(paper.read_text().replace("max = 3.0", "max = 0.0001"))
    res = _cli("run", str(strict), "--duration", "0.05", "--out", str(tmp_path / "bad"),
               "--no-plots")  # tracking within 0.0001 deg fails even in 50 ms
    assert res.returncode == 1 and "FAIL" in res.stdout
    # bad input: exit 2, one clear line, no traceback
    broken = tmp_path / "broken.toml"
    broken.write_text(paper.read_text().replace("seed = 1", "seed = 1\nspeed_of_light = 3"))
    res = _cli("run", str(broken))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "speed_of_light" in res.stderr


@pytest.mark.parametrize("seed", [16, 25])
def test_a_unit_phase_locked_to_the_gateways_write_still_runs(seed: int) -> None:
    """With these seeds one joint unit's ISR reads its setpoint block while the gateway
    writes it, every period (both run at 2 kHz, so the phase never drifts): the unit
    reads the torn block again at once and takes it (firmware_py.params
    SEQLOCK_READ_RETRIES), so it never goes safe."""
    result = run_scenario(load_scenario(SCENARIOS / "paper_single_support.toml", seed=seed),
                          None, plots=False)
    assert all(u.stats().torn_rejects == 0 for u in result.bench.units)
    assert result.summary["safe_state_entries"] == 0
    assert result.passed, [c for c in result.summary["criteria"] if not c["passed"]]
