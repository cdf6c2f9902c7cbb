"""``lucy-hil sweep`` end to end: local pool and Dask give the same bytes, Ctrl-C and resume,
exit codes, results.csv / Parquet / report.html / JUnit, the case commands, compare."""

from __future__ import annotations

import csv
import hashlib
import html
import json
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from junitparser import Error, Failure, JUnitXml, Properties

from hil_tests.cli import main
from hil_tests.scenario import SCENARIO_DIR
from tests.hil.short_scenario import SHORT

pytestmark = pytest.mark.slow

#: Six cases: a Latin hypercube of the mass error and two inertia errors.
VARY = ["--vary", "model_errors.mass=-0.1:0.1", "--vary", "model_errors.inertia=-0.1,0.1",
        "--samples", "6"]


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil_tests.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scenario") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def pool_sweep(short: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The six-case sweep on two local workers, with its JUnit file."""
    out = tmp_path_factory.mktemp("pool") / "sweep"
    res = cli("sweep", str(short), *VARY, "--workers", "2", "--out", str(out),
              "--junitxml", str(out / "junit.xml"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "6 of 6 cases pass" in res.stdout and "on 2 local workers" in res.stdout
    return out


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_sweep_on_two_local_workers_writes_cases_results_report(pool_sweep: Path) -> None:
    rows = _rows(pool_sweep)
    assert [r["id"] for r in rows] == ["0000", "0001", "0002", "0003", "0004", "0005"]
    assert {r["model_errors.inertia"] for r in rows} == {"-0.1", "0.1"}
    assert all(-0.1 <= float(r["model_errors.mass"]) <= 0.1 for r in rows)
    assert len({r["seed"] for r in rows}) == 6 and {r["passed"] for r in rows} == {"true"}
    for r in rows:
        summary = json.loads((pool_sweep / "cases" / r["id"] / "summary.json").read_text())
        assert summary["seed"] == int(r["seed"]) and summary["log_sha256"] == r["log_sha256"]
        assert float(r["zmp.value"]) == pytest.approx(summary["zmp_x_m"]["min"]) or \
            float(r["zmp.value"]) == pytest.approx(summary["zmp_x_m"]["max"])
        assert float(r["zmp.margin"]) > 0 and r["tracking.passed"] == "true"
        assert not list((pool_sweep / "cases" / r["id"]).glob("*.png"))  # no plots unless asked
        assert not (pool_sweep / "cases" / r["id"] / "run.mcap").exists()
    import pyarrow.parquet as pq

    table = pq.read_table(pool_sweep / "results.parquet")
    assert table.num_rows == 6 and table.column("passed").to_pylist() == [True] * 6
    assert table.column("model_errors.mass").to_pylist() == [
        float(r["model_errors.mass"]) for r in rows]
    page = (pool_sweep / "report.html").read_text()
    assert "Pass rate: 6 of 6 = 100.0 %" in page
    assert page.count("data:image/png;base64,") == 2  # margins, margin vs keys: inline
    assert "Worst cases" in page and "lucy-hil run " in page


def test_the_junit_file_has_one_testcase_per_case(pool_sweep: Path) -> None:
    xml = JUnitXml.fromfile(str(pool_sweep / "junit.xml"))
    suites = list(xml)
    assert len(suites) == 1 and suites[0].tests == 6 and suites[0].failures == 0
    cases = list(suites[0])
    assert len(cases) == 6 and all(c.is_passed for c in cases)
    props = {p.name: p.value for p in cases[0].child(Properties)}
    row = _rows(pool_sweep)[0]
    assert props["model_errors.mass"] == row["model_errors.mass"]
    assert props["seed"] == row["seed"] and props["zmp.value"] == row["zmp.value"]
    assert props["tracking.max"] == "3.0" and props["command"].startswith("lucy-hil run ")


def test_a_dask_local_cluster_gives_the_same_bytes(short: Path, pool_sweep: Path,
                                                   tmp_path: Path) -> None:
    res = cli("sweep", str(short), *VARY, "--dask", "local", "--workers", "2",
              "--out", str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "on a Dask LocalCluster of 2 workers" in res.stdout
    assert (tmp_path / "results.csv").read_bytes() == (pool_sweep / "results.csv").read_bytes()
    res = cli("compare", str(pool_sweep), str(tmp_path))
    assert res.returncode == 0 and "identical" in res.stdout
    assert "run logs identical in 6 of 6 cases" in res.stdout


def test_ctrl_c_stops_cleanly_and_the_same_command_resumes(short: Path, pool_sweep: Path,
                                                           tmp_path: Path) -> None:
    args = [sys.executable, "-m", "hil_tests.cli", "sweep", str(short), *VARY,
            "--workers", "1", "--out", str(tmp_path)]
    _stopped_after(args, tmp_path, 2, signal.SIGINT)
    kept = len(list(tmp_path.glob("cases/*/case.json")))
    assert 2 <= kept < 6 and not (tmp_path / "results.csv").exists()
    assert not list(tmp_path.glob("cases/.*"))  # no half-written case folder
    before = {p: p.stat().st_mtime_ns for p in tmp_path.glob("cases/*/summary.json")}
    args[args.index("--workers") + 1] = "2"  # the engine is not part of the sweep
    res = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{kept} finished before, {6 - kept} to run" in res.stdout
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())  # kept, not rerun
    assert (tmp_path / "results.csv").read_bytes() == (pool_sweep / "results.csv").read_bytes()


def test_a_failing_case_exits_1_names_it_and_its_command_reproduces_it(short: Path,
                                                                       tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    res = cli("sweep", str(short), "--vary", "criteria[1].max=0.0001,3.0", "--workers", "2",
              "--out", str(out), "--junitxml", str(out / "junit.xml"))
    assert res.returncode == 1, res.stdout + res.stderr
    assert "1 of 2 cases pass (50.0 %), 1 fail" in res.stdout
    assert "FAIL case 0000: failed criterion tracking " in res.stdout  # not a passing one
    rows = _rows(out)
    assert [r["tracking.passed"] for r in rows] == ["false", "true"]
    cases = list(next(iter(JUnitXml.fromfile(str(out / "junit.xml")))))
    failure = cases[0].result[0]
    assert isinstance(failure, Failure) and cases[1].is_passed
    assert "tracking: joints." in failure.message and "> max 0.0001" in failure.message
    page = (out / "report.html").read_text()
    assert "Failed cases" in page and "Pass rate: 1 of 2" in page
    # the failed case's command, as the report and case.json give it
    command = json.loads((out / "cases" / "0000" / "case.json").read_text())["command"]
    assert html.escape(command) in page
    argv = shlex.split(command)
    assert argv[:2] == ["lucy-hil", "run"] and "criteria[1].max=0.0001" in command
    rerun = cli(*argv[1:], "--no-plots", cwd=tmp_path)
    assert rerun.returncode == 1, rerun.stdout + rerun.stderr
    again = json.loads((tmp_path / "out" / "short-case-0000" / "summary.json").read_text())
    case = json.loads((out / "cases" / "0000" / "summary.json").read_text())
    assert again["log_sha256"] == case["log_sha256"] != ""
    # compare: the failed case's run against the passing one, and two sweeps that differ
    res = cli("compare", str(out / "cases" / "0000"), str(out / "cases" / "0001"))
    assert res.returncode == 1 and "tracking" in res.stdout and "DIFFERS" in res.stdout
    res = cli("compare", str(tmp_path / "out" / "short-case-0000"), str(out / "cases" / "0000"))
    assert res.returncode == 0 and "identical: bit-identical runs" in res.stdout
    loose = tmp_path / "loose"
    assert cli("sweep", str(short), "--vary", "criteria[1].max=3.0,3.0", "--workers", "2",
               "--out", str(loose)).returncode == 0
    res = cli("compare", str(out), str(loose))
    assert res.returncode == 1 and "1 case verdicts differ" in res.stdout
    assert "run logs identical in 2 of 2 cases" in res.stdout  # same seeds, same runs
    res = cli("compare", str(out), str(out / "cases" / "0000"))
    assert res.returncode == 2 and "compare two runs or two sweeps" in res.stderr


def test_a_case_the_planner_refuses_is_invalid_exit_2(short: Path, tmp_path: Path) -> None:
    """At a fixed pm a case's torques are checked when its bench is built (pm "auto" would
    refuse it already when the case is validated: bad input, exit 2 before any run)."""
    fixed = tmp_path / "fixed.toml"
    fixed.write_text(short.read_text().replace('pm_bar = "auto"', "pm_bar = 2.0"))
    res = cli("sweep", str(fixed), "--vary", "model_errors.force=-0.3", "--workers", "1",
              "--out", str(tmp_path), "--junitxml", str(tmp_path / "j.xml"))
    assert res.returncode == 2, res.stdout + res.stderr
    assert "invalid case 0000" in res.stdout and "model_errors:" in res.stdout
    row = _rows(tmp_path)[0]
    assert row["passed"] == "" and "beyond what its muscles give" in row["error"]
    assert "Invalid cases" in (tmp_path / "report.html").read_text()
    case = next(iter(next(iter(JUnitXml.fromfile(str(tmp_path / "j.xml"))))))
    assert isinstance(case.result[0], Error) and "beyond what its muscles give" in \
        case.result[0].message


def test_bad_input_exits_2_naming_it_before_anything_runs(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paper = str(SCENARIO_DIR / "paper_single_support.toml")
    for vary, samples, says in [
            ("model_errors.masss=0.1,0.2", None, "model_errors.masss: unknown key"),
            ("model_errors.mass=-0.7:0.1", "4", "--vary model_errors.mass=-0.7:0.1"),
            ("model_errors.mass=-0.1:0.1", None, "needs --samples"),
            ("gait.speed_m_per_s=fast", None, "gait.speed_m_per_s")]:
        argv = ["sweep", paper, "--vary", vary, "--out", str(tmp_path / "x")]
        assert main(argv + (["--samples", samples] if samples else [])) == 2
        err = capsys.readouterr().err
        assert err.startswith("lucy-hil sweep: error: ") and says in err, err
    assert not (tmp_path / "x").exists()  # nothing ran, nothing written
    assert main(["sweep", paper, "--workers", "0"]) == 2
    assert main(["compare", str(tmp_path), str(tmp_path)]) == 2
    assert "neither a run's output" in capsys.readouterr().err


def test_run_writes_junit_one_testcase_per_criterion(tmp_path: Path) -> None:
    paper = SCENARIO_DIR / "paper_single_support.toml"
    res = cli("run", str(paper), "--duration", "0.05", "--no-plots", "--out", str(tmp_path),
              "--set", "criteria[4].max=0.0001", "--junitxml", str(tmp_path / "run.xml"))
    assert res.returncode == 1, res.stdout + res.stderr
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "run.xml"))))
    cases = {c.name: c for c in suite}
    assert list(cases) == ["zmp", "stable", "duration", "single_support_time", "tracking",
                           "pressures", "upper_body", "no_safe_state", "no_overruns",
                           "no_crc_errors"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    worst = max((v for v in summary["criteria"] if v["name"] == "tracking"),
                key=lambda v: v["value"])
    tracking = cases["tracking"]
    props = {p.name: p.value for p in tracking.child(Properties)}
    assert props["worst_signal"] == worst["signal"] and props["max"] == "0.0001"
    assert float(props["value"]) == worst["value"] and float(props["margin"]) < 0
    failure = tracking.result[0]
    assert isinstance(failure, Failure) and worst["signal"] in failure.message
    assert "> max 0.0001" in failure.message
    assert cases["duration"].is_failure  # 50 ms is not the 0.58 s phase
    assert cases["zmp"].is_passed and suite.failures == 2 and suite.tests == 10
    assert not any(isinstance(r, Error) for c in suite for r in c.result)
    # --set names a bad key like the file would
    res = cli("run", str(paper), "--set", "gait.speed=0.1")
    assert res.returncode == 2 and "gait.speed: needs its unit" in res.stderr


def test_conformance_writes_pytest_junit_one_testcase_per_check(tmp_path: Path) -> None:
    res = cli("conformance", "--link", "emu://", "-q", "-k", "golden or identifies",
              "--junitxml", str(tmp_path / "c.xml"))
    assert res.returncode == 0, res.stdout + res.stderr
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "c.xml"))))
    names = [c.name for c in suite]
    assert suite.name == "lucy-hil conformance" and suite.tests == len(names) >= 2
    assert any(n.startswith("test_golden_vectors") for n in names)
    assert any(n.startswith("test_robot_identifies_all_units") for n in names)
    assert all(c.is_passed for c in suite)


def test_plots_and_logs_when_asked_and_the_log_is_the_digested_one(short: Path,
                                                                   tmp_path: Path) -> None:
    res = cli("sweep", str(short), "--vary", "seed=3", "--plots", "--logs", "--workers", "1",
              "--out", str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    case = tmp_path / "cases" / "0000"
    summary = json.loads((case / "summary.json").read_text())
    assert summary["seed"] == 3
    assert hashlib.sha256((case / "run.mcap").read_bytes()).hexdigest() == summary["log_sha256"]
    assert len(list(case.glob("fig*.png"))) == 7


def test_sigterm_stops_a_sweep_as_ctrl_c_does(short: Path, tmp_path: Path) -> None:
    """CI's cancel and `timeout` send SIGTERM: the workers are stopped, what finished is
    kept and said (it once left the workers running and exited -15 in silence)."""
    _stopped_after([sys.executable, "-m", "hil_tests.cli", "sweep", str(short), *VARY,
                    "--workers", "1", "--out", str(tmp_path)], tmp_path, 1, signal.SIGTERM)


def _stopped_after(args: list[str], out: Path, cases: int, sig: signal.Signals) -> None:
    """Start the sweep ``args``, send it ``sig`` once ``cases`` cases have finished in
    ``out``: it stops as Ctrl-C stops it (exit 130, what is kept said)."""
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while len(list(out.glob("cases/*/case.json"))) < cases and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(sig)
    stdout, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout + err
    assert "Traceback" not in err and "rerun the same command to resume" in err


def test_a_pool_worker_ends_with_its_client() -> None:
    """A client killed outright (SIGKILL) cannot stop its workers: each ends by itself
    once the client is gone (hil_tests.sweep._worker_start)."""
    client = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    worker = subprocess.Popen([sys.executable, "-c",
                               "import time; from hil_tests.sweep import _worker_start; "
                               f"_worker_start({client.pid}); time.sleep(60)"])
    try:
        client.wait()
        assert worker.wait(timeout=20) == 1  # gone within a check or two, not after 60 s
    finally:
        worker.kill()


def test_a_worker_that_dies_is_one_line_not_a_traceback() -> None:
    """A local worker killed mid-sweep breaks the pool: one line saying what is kept and
    how to resume (exit 2), not concurrent.futures' traceback."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    from hil_tests.sweep import LocalPool
    from lucy_hil.errors import ParameterError

    class Broken:
        def submit(self, fn: object, task: object) -> Future[object]:
            f: Future[object] = Future()
            f.set_exception(BrokenProcessPool("a child process terminated abruptly"))
            return f

    pool = LocalPool.__new__(LocalPool)
    pool._pool = Broken()  # type: ignore[assignment]
    with pytest.raises(ParameterError, match="a worker process died .* run the same "
                                             "command again to resume"):
        list(pool.run(["a task"]))  # type: ignore[list-item]
