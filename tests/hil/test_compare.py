"""``lucy-hil compare`` on bad input: one clear line and exit 2, never a traceback or a
hang; and on good input the same comparison as before.

One real 50 ms run of the paper scenario (module fixture) gives the summary every
folder here is made from; a sweep is written with hil_tests.sweep's own writers
(plan, case folders, sweep.json, results.csv) around copies of that summary."""

from __future__ import annotations

import copy
import json
import os
import shutil
import threading
from pathlib import Path
from typing import Any

import pytest

from hil_tests.cli import main
from hil_tests.runlog import IN_PROGRESS_NAME, begin_output
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.sweep import (
    CaseOutcome,
    case_row,
    code_version,
    plan_json,
    plan_sweep,
    read_case,
    results_csv,
    write_case,
)

PREFIX = "lucy-hil compare: error: "


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run's folder (paper_single_support, 50 ms, seed 1)."""
    out = tmp_path_factory.mktemp("base") / "run"
    run_scenario(load_scenario("paper_single_support", duration_s=0.05), out, plots=False)
    return out


@pytest.fixture(scope="module")
def summary(base: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((base / "summary.json").read_text())
    return data


@pytest.fixture(scope="module")
def sweep(base: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-case sweep's folder; each case holds the base run's summary."""
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    plan = plan_sweep("paper_single_support", ["model_errors.mass=0.0,0.05"], duration_s=0.05)
    files = {"summary.json": (base / "summary.json").read_bytes()}
    for case in plan.cases:
        write_case(out, plan, case, CaseOutcome(case.id, case.task.hash, code_version(),
                                                dict(files)))
    (out / "sweep.json").write_text(json.dumps(plan_json(plan, out), indent=2) + "\n")
    records = [read_case(out / "cases" / c.id) for c in plan.cases]
    assert all(r is not None for r in records)
    (out / "results.csv").write_text(results_csv([case_row(r, plan.keys)
                                                  for r in records if r is not None]))
    return out


def compare(capsys: pytest.CaptureFixture[str], a: Path | str, b: Path | str,
            ) -> tuple[int, str, str]:
    """``lucy-hil compare A B`` in this process: exit status, stdout, stderr."""
    rc = main(["compare", str(a), str(b)])
    out, err = capsys.readouterr()
    return rc, out, err


def refused(capsys: pytest.CaptureFixture[str], a: Path | str, b: Path | str) -> str:
    """The one error line of a compare that must exit 2 (nothing on stdout)."""
    rc, out, err = compare(capsys, a, b)
    assert rc == 2, out + err
    assert out == "" and err.startswith(PREFIX) and err.count("\n") == 1, err
    return err[len(PREFIX):].rstrip("\n")


def run_folder(tmp_path: Path, name: str, text: str) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    (folder / "summary.json").write_text(text)
    return folder


def copy_sweep(sweep: Path, tmp_path: Path, name: str = "copy") -> Path:
    return Path(shutil.copytree(sweep, tmp_path / name))


def edit_json(path: Path, change: Any) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


# --- good input: as before ------------------------------------------------------------------
def test_two_runs_and_two_sweeps_compare_as_before(
        base: Path, sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    twin = Path(shutil.copytree(base, tmp_path / "twin"))
    rc, out, err = compare(capsys, base, twin / "summary.json")
    assert rc == 0 and err == "", err
    assert out.startswith(f"A: {base} (paper_single_support, seed 1)\n")
    assert "  identical: bit-identical runs" in out and "verdicts: 10 criteria, 0 differ" in out
    assert "note:" not in out
    rc, out, err = compare(capsys, sweep, copy_sweep(sweep, tmp_path))
    assert rc == 0 and err == "", err
    assert "2 of 2 cases finished" in out and "run logs identical in 2 of 2 cases" in out
    assert "results.csv sha256" in out and "  identical\n" in out and "note:" not in out


def test_a_sweep_without_results_csv_says_so(
        sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stopped = copy_sweep(sweep, tmp_path)
    (stopped / "results.csv").unlink()
    rc, out, _ = compare(capsys, sweep, stopped)
    assert rc == 0 and "  not both written" in out and "B -\n" in out


# --- 1, 2: a summary.json that is not an object, or not a file --------------------------------
@pytest.mark.parametrize("text", ["[1,2]", "3", '"summary"', "null", "true"])
def test_a_summary_that_is_not_an_object_is_refused(
        text: str, base: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = run_folder(tmp_path, "x", text)
    assert refused(capsys, base, folder) == (
        f"{folder}/summary.json: not a lucy-hil run summary (a JSON object expected)")


def test_a_summary_that_is_a_folder_is_refused(
        base: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x" / "summary.json").mkdir(parents=True)
    assert refused(capsys, base, tmp_path / "x") == (
        f"{tmp_path}/x/summary.json: a folder, not a regular file")


def test_invalid_json_is_refused(
        base: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = run_folder(tmp_path, "x", '{"scenario": ')
    assert refused(capsys, base, folder).startswith(f"{folder}/summary.json: not valid JSON: ")
    (folder / "summary.json").write_bytes(b'{"scenario": "\xff"}')
    assert refused(capsys, base, folder).startswith(f"{folder}/summary.json: not valid JSON: ")


# --- 3, 6: the shape of what compare reads ----------------------------------------------------
@pytest.mark.parametrize(("criteria", "says"), [
    (5, "criteria is an integer, not an array"),
    ("abc", "criteria is a string, not an array"),
    ([1, "x", None], "criteria[0] is an integer, not an object; criteria[1] is a string, "
                     "not an object; criteria[2] is null, not an object"),
    ([{"signal": "zmp_x_m", "value": 0.0, "limit": {}, "passed": True}],
     "criteria[0] has no name"),
    ([{"name": 3, "signal": "s", "value": 0.0, "limit": {}, "passed": True}],
     "criteria[0].name is an integer, not a string"),
    ([{"name": "zmp", "signal": "s", "value": 0.0, "limit": {"min": "low"}, "passed": True}],
     "criteria[0].limit.min is a string, not a number or a boolean"),
    ([{"name": "zmp", "signal": "s", "value": 0.0, "limit": [0], "passed": True}],
     "criteria[0].limit is an array, not an object"),
    ([{"name": "zmp", "signal": "s", "value": 0.0, "limit": {}, "passed": "yes"}],
     "criteria[0].passed is a string, not a boolean or null"),
])
def test_criteria_of_another_shape_are_refused_naming_what(
        criteria: Any, says: str, base: Path, summary: dict[str, Any], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    folder = run_folder(tmp_path, "x", json.dumps(dict(summary, criteria=criteria)))
    assert refused(capsys, base, folder) == (
        f"{folder}/summary.json: not a lucy-hil run summary: {says}")


def test_an_object_without_a_summarys_keys_is_refused(
        base: Path, summary: dict[str, Any], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    folder = run_folder(tmp_path, "x", "{}")
    assert refused(capsys, folder, base) == (
        f"{folder}/summary.json: not a lucy-hil run summary: it has no schema_version, "
        f"scenario, seed, passed, criteria")
    (folder / "summary.json").write_text(json.dumps(dict(summary, seed=True)))
    assert refused(capsys, base, folder).endswith("seed is a boolean, not an integer")
    (folder / "summary.json").write_text(json.dumps(dict(summary, schema_version=2)))
    assert refused(capsys, base, folder) == (
        f"{folder}/summary.json: schema_version 2; this lucy-hil reads summaries of "
        f"schema_version 1")


def test_an_integer_no_float_holds_is_refused(
        base: Path, summary: dict[str, Any], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    text = json.dumps(dict(summary, sim_time_s="HUGE")).replace('"HUGE"', "9" * 400)
    folder = run_folder(tmp_path, "x", text)
    assert "beyond a float's range" in refused(capsys, base, folder)


# --- 4: nesting --------------------------------------------------------------------------------
def test_json_nested_too_deeply_is_refused(
        base: Path, summary: dict[str, Any], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    folder = run_folder(tmp_path, "x", "[" * 100_000 + "]" * 100_000)
    assert refused(capsys, base, folder) == (
        f"{folder}/summary.json: not a lucy-hil run summary: JSON nested too deeply to read")
    deep = json.dumps(dict(summary, extra={"x": "DEEP"})).replace('"DEEP"',
                                                                  "[" * 900 + "]" * 900)
    (folder / "summary.json").write_text(deep)  # json reads it; walking it must not recurse
    assert refused(capsys, base, folder) == (
        f"{folder}/summary.json: not a lucy-hil run summary: nested deeper than 100 levels")


# --- 5, 6: sweeps ------------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "says"), [
    ("[]", "not a lucy-hil sweep (a JSON object expected)"),
    ("{}", "not a lucy-hil sweep: it has no name, scenario, cases"),
    ('{"name": "s", "scenario": "s.toml", "cases": []}', "not a lucy-hil sweep: it lists no "
                                                         "cases"),
    ('{"name": "s", "scenario": "s.toml", "cases": [7]}', "not a lucy-hil sweep: cases[0] is "
                                                          "an integer, not an object"),
])
def test_a_sweep_json_of_another_shape_is_refused(
        text: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "sweep.json").write_text(text)
    assert refused(capsys, tmp_path / "s", tmp_path / "s") == f"{tmp_path}/s/sweep.json: {says}"


def test_a_case_id_that_leaves_the_cases_folder_is_refused(
        sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = copy_sweep(sweep, tmp_path)
    edit_json(bad / "sweep.json", lambda m: m["cases"][0].__setitem__("id", "../../etc"))
    assert refused(capsys, sweep, bad) == (
        f"{bad}/sweep.json: not a lucy-hil sweep: cases[0].id '../../etc' is not a case "
        f"folder's name")
    edit_json(bad / "sweep.json", lambda m: m["cases"][0].__setitem__("id", "0001"))
    assert refused(capsys, sweep, bad).endswith("case id 0001 is listed more than once")


def test_an_empty_results_csv_is_refused(
        sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = copy_sweep(sweep, tmp_path)
    (bad / "results.csv").write_text("")
    assert refused(capsys, sweep, bad) == (
        f"{bad}/results.csv: empty; a sweep's results.csv has a header and a row per case")
    (bad / "results.csv").write_text('{"not": "a table"}\n')
    assert "first column is not id" in refused(capsys, bad, sweep)


def test_a_case_folder_of_another_shape_is_refused(
        sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = copy_sweep(sweep, tmp_path)
    case = bad / "cases" / "0001"
    good_case_json = (case / "case.json").read_text()
    (case / "case.json").write_text("[]")
    assert refused(capsys, sweep, bad) == (
        f"{case}/case.json: not a lucy-hil sweep case (a JSON object expected)")
    (case / "case.json").write_text(good_case_json)
    edit_json(case / "case.json", lambda c: c.__setitem__("id", "0007"))
    assert refused(capsys, sweep, bad).endswith("its id is '0007', its folder's '0001'")
    (case / "case.json").write_text(good_case_json)
    edit_json(case / "summary.json", lambda s: s.__setitem__("criteria", {"zmp": 1}))
    assert refused(capsys, sweep, bad) == (
        f"{case}/summary.json: not a lucy-hil run summary: criteria is an object, not an "
        f"array")
    (case / "summary.json").unlink()
    assert refused(capsys, sweep, bad) == (
        f"{case}: case.json says the case ran, but it has no summary.json")


# --- 7: FIFOs and devices are never opened ---------------------------------------------------
def _refused_without_blocking(capsys: pytest.CaptureFixture[str], a: Path | str,
                              b: Path | str, fifos: list[Path]) -> str:
    """refused(), in a thread: should it block on a FIFO, the FIFO is opened for writing
    (which lets the read end) and the test fails instead of hanging."""
    result: list[str] = []
    errors: list[BaseException] = []

    def target() -> None:
        try:
            result.append(refused(capsys, a, b))
        except BaseException as exc:  # an assertion inside the thread: raised below
            errors.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(15)
    if t.is_alive():
        for fifo in fifos:
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        t.join(15)
        pytest.fail(f"compare {a} {b} blocked on a FIFO")
    if errors:
        raise errors[0]
    return result[0]


def test_a_fifo_or_a_device_is_refused_without_opening_it(
        base: Path, sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x").mkdir()
    fifo = tmp_path / "x" / "summary.json"
    os.mkfifo(fifo)
    assert _refused_without_blocking(capsys, base, tmp_path / "x", [fifo]) == (
        f"{fifo}: a FIFO, not a regular file")
    assert _refused_without_blocking(capsys, fifo, base, [fifo]) == (
        f"{fifo}: a FIFO, not a regular file")
    assert refused(capsys, base, os.devnull) == f"{os.devnull}: a character device, not a " \
        "regular file"
    bad = copy_sweep(sweep, tmp_path)
    for name in ("summary.json", "case.json"):
        case = bad / "cases" / "0000"
        (case / name).rename(case / f"{name}.kept")
        os.mkfifo(case / name)
        assert _refused_without_blocking(capsys, sweep, bad, [case / name]) == (
            f"{case / name}: a FIFO, not a regular file")
        (case / name).unlink()
        (case / f"{name}.kept").rename(case / name)
    os.mkfifo(bad / "results.csv.fifo")
    (bad / "results.csv").unlink()
    (bad / "results.csv.fifo").rename(bad / "results.csv")
    assert _refused_without_blocking(capsys, sweep, bad, [bad / "results.csv"]) == (
        f"{bad}/results.csv: a FIFO, not a regular file")


# --- 8: the in-progress mark -------------------------------------------------------------------
def test_a_folder_a_run_did_not_finish_is_refused_naming_the_run(
        base: Path, sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    killed = Path(shutil.copytree(base, tmp_path / "killed"))
    begin_output(killed, "lucy-hil run paper_single_support (seed 7)")  # as a run marks it
    assert (killed / IN_PROGRESS_NAME).is_file()
    for given in (killed, killed / "summary.json"):
        says = refused(capsys, base, given)
        assert says.startswith(f"{killed}: a run into this folder did not finish or still "
                               "runs (lucy-hil run paper_single_support (seed 7), pid "), says
        assert "the files there may be an earlier run's" in says
    (killed / IN_PROGRESS_NAME).unlink()  # a mark that cannot be read still refuses
    os.mkfifo(killed / IN_PROGRESS_NAME)
    says = _refused_without_blocking(capsys, killed, base, [killed / IN_PROGRESS_NAME])
    assert f"did not finish or still runs (its {IN_PROGRESS_NAME} is unreadable)" in says
    bad = copy_sweep(sweep, tmp_path)
    (bad / "cases" / "0001" / IN_PROGRESS_NAME).write_text(json.dumps(
        {"pid": 12345, "what": "lucy-hil run paper_single_support --seed 3"}))
    assert refused(capsys, sweep, bad) == (
        f"{bad}/cases/0001: a run into this folder did not finish or still runs (lucy-hil "
        f"run paper_single_support --seed 3, pid 12345): the files there may be an earlier "
        f"run's; rerun it, or compare another folder")


# --- 9: different scenarios ------------------------------------------------------------------
def test_runs_of_different_scenarios_get_a_note_first(
        base: Path, summary: dict[str, Any], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    other = copy.deepcopy(summary)
    other["scenario"] = "air_walk"
    folder = run_folder(tmp_path, "other", json.dumps(other))
    rc, out, err = compare(capsys, base, folder)
    assert rc == 0 and err == "", err
    lines = out.splitlines()
    assert lines[0] == "note: different scenarios: paper_single_support vs air_walk"
    assert lines[1] == f"A: {base} (paper_single_support, seed 1)"
    assert sum(line.startswith("note:") for line in lines) == 1


def test_sweeps_of_different_scenarios_get_a_note_first(
        sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = copy_sweep(sweep, tmp_path)
    edit_json(other / "sweep.json", lambda m: m.__setitem__("name", "air_walk"))
    rc, out, _ = compare(capsys, sweep, other)
    assert rc == 0
    assert out.splitlines()[0] == "note: different scenarios: paper_single_support vs air_walk"
