"""The lucy-hil command line: version, help, exit codes, no tracebacks for user mistakes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hil_tests.cli import main
from lucy_hil import __version__


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil_tests.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_version_and_help() -> None:
    res = run("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"lucy-hil {__version__}"
    res = run("--help")
    assert res.returncode == 0 and "plant-demo" in res.stdout


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: lucy-hil" in capsys.readouterr().out


def test_bad_input_is_one_clear_line_not_a_traceback() -> None:
    res = run("plant-demo", "--pressure-bar", "9")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "--pressure-bar must be within 0..3.5 bar gauge" in res.stderr
    res = run("plant-demo", "--duration", "abc")
    assert res.returncode == 2 and "invalid float value" in res.stderr


def test_plant_demo_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plant-demo", "--duration", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "stance_knee" in out and "air mass change with closed valves: 0.000e+00 kg" in out
