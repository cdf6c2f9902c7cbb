"""A user's own controller behind the host port: the example (hil_tests/examples/
pd_controller.py) runs the paper scenario in virtual time and, unchanged, in real
time over a pty against ``lucy-hil serve``; bad controller names are one clear line."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from bus.errors import BusLoadWarning
from hil_tests.cli import main
from hil_tests.host_run import HostRunResult, run_host_over_link
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario, loads_scenario
from host_pc.port import HostPort, make_controller
from lucy_hil.errors import ParameterError, ScenarioError
from tests.hil.test_serve import (
    HOST_REALTIME,
    MAX_ATTEMPTS,
    RESTAND_WAIT_S,
    SERVE_REALTIME,
    START_TIMEOUT_S,
    _cli,
    _figures,
    _read_until,
    _stop,
    kept_real_time,
)

PAPER = SCENARIOS / "paper_single_support.toml"
EXAMPLE = "hil_tests.examples.pd_controller:make"
EXAMPLE_FILE = str(Path(__file__).parents[2] / "hil_tests" / "examples" / "pd_controller.py")


def test_the_example_is_a_host_port_and_passes_the_paper_in_virtual_time() -> None:
    result = run_scenario(load_scenario(PAPER), None, plots=False, controller=EXAMPLE)
    assert isinstance(result.bench.host, HostPort)
    assert type(result.bench.host).__name__ == "PdController"
    failed = [c for c in result.summary["criteria"] if not c["passed"]]
    assert result.passed, failed
    # not the shipped controller: the same robot, other figures
    ref = run_scenario(load_scenario(PAPER), None, plots=False).summary
    assert result.summary["zmp_x_m"] != ref["zmp_x_m"]


def test_a_file_path_and_the_scenario_name_the_controller_too(tmp_path: Path) -> None:
    text = PAPER.read_text().replace('name = "paper_single_support"', 'name = "own"')
    text += f'\n[host]\ncontroller = "{EXAMPLE_FILE}:make"\n'
    scenario = loads_scenario(text)
    assert scenario.controller.endswith("pd_controller.py:make")
    result = run_scenario(scenario, None, plots=False)
    assert type(result.bench.host).__name__ == "PdController" and result.passed


@pytest.mark.parametrize(("name", "says"), [
    ("hil_tests.examples.pd_controller", "package.module:factory"),
    ("no_such_module_x:make", "no module 'no_such_module_x'"),
    ("hil_tests.examples.pd_controller:nope", "has no 'nope'"),
    ("hil_tests.examples.pd_controller:NATURAL_FREQUENCY_RAD_S", "is not callable"),
    ("/nonexistent/ctrl.py:make", "no such file"),
])
def test_bad_controller_names_are_one_clear_line(name: str, says: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(PAPER), "--controller", name, "--duration", "0.01",
                 "--no-plots", "--out", "/tmp/never-written"])
    err = capsys.readouterr().err
    assert code == 2 and says in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ScenarioError, match="host.controller"):
        loads_scenario(PAPER.read_text() + f'\n[host]\ncontroller = "{name}"\n')


def test_a_module_that_fails_to_import_says_why(tmp_path: Path) -> None:
    bad = tmp_path / "broken.py"
    bad.write_text("import numpy\nraise RuntimeError('oops in the user module')\n")
    with pytest.raises(ParameterError, match="fails to import: RuntimeError: oops"):
        make_controller(f"{bad}:make", None)  # type: ignore[arg-type]
    incomplete = tmp_path / "incomplete.py"
    incomplete.write_text("def make(context):\n    return object()\n")
    with pytest.raises(ParameterError, match="without configure, hold_setpoints"):
        make_controller(f"{incomplete}:make", None)  # type: ignore[arg-type]


@pytest.mark.realtime
def test_the_example_runs_unchanged_over_a_pty_against_serve(tmp_path: Path) -> None:
    """Real time, two processes: serve on a pty, the example controller as the host
    (up to MAX_ATTEMPTS tries, as tests/hil/test_serve.py: a VM stall can cost a run)."""
    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--out", str(tmp_path / "serve"), *SERVE_REALTIME)
    try:
        _head, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        attempts: list[HostRunResult] = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BusLoadWarning)
            while len(attempts) < MAX_ATTEMPTS:
                if attempts:
                    time.sleep(RESTAND_WAIT_S)
                attempts.append(run_host_over_link(load_scenario(PAPER), tmp_path / "host",
                                                   url=url, controller=EXAMPLE,
                                                   **HOST_REALTIME))
                if attempts[-1].passed:
                    break
        _stop(serve, signal.SIGINT)
    finally:
        if serve.poll() is None:
            _stop(serve, signal.SIGKILL)
    report = "; ".join(_figures(a.summary) for a in attempts)
    # every attempt's loop went through the scenario's periods (an attempt a VM stall
    # hit skips the periods it missed: they count, they were the loop's too)
    assert all(a.summary["realtime"]["periods_run"] + a.summary["realtime"]["periods_skipped"]
               > 1000 for a in attempts), report
    if not any(a.passed for a in attempts):
        if not any(kept_real_time(a.summary, None) for a in attempts):
            pytest.skip(f"no host run kept real time on this machine: {report}")
        raise AssertionError(f"the example failed over the pty: {report}")


def test_cli_runs_the_example(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "hil_tests.cli", "run", str(PAPER),
                          "--controller", EXAMPLE, "--no-plots", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).parents[2])
    assert res.returncode == 0, res.stdout + res.stderr
    assert "PASS" in res.stdout and (tmp_path / "summary.json").exists()
