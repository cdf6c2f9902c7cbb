"""Sweep planning: key paths, specs, grids and Latin hypercubes, seeds, validation, hashes."""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil_tests.scenario import SCENARIO_DIR, load_scenario, read_scenario_file
from hil_tests.sweep import (
    ENGINES,
    case_seed,
    controller_source,
    get_key,
    parse_key,
    parse_value,
    parse_vary,
    plan_sweep,
    run_sweep,
    set_key,
    split_list,
    toml_text,
)
from lucy_hil.errors import LucyHilError, ParameterError, ScenarioError

PAPER = SCENARIO_DIR / "paper_single_support.toml"
LINK_LOSS = SCENARIO_DIR / "fault_link_loss_50ms.toml"


def test_key_paths_read_and_set_without_touching_the_original() -> None:
    assert parse_key("faults[0].at_s") == ("faults", 0, "at_s")
    assert parse_key("gait.pm_bar.stance_knee") == ("gait", "pm_bar", "stance_knee")
    data = read_scenario_file(LINK_LOSS)
    changed = set_key(data, parse_key("faults[0].at_s"), 0.3)
    assert changed["faults"][0]["at_s"] == 0.3 and data["faults"][0]["at_s"] == 0.2
    assert get_key(changed, parse_key("model_errors.mass")) == 0.05
    # a missing table is created
    assert set_key({}, parse_key("control.kp_per_s2"), 100.0) == {"control": {"kp_per_s2": 100.0}}
    with pytest.raises(ParameterError, match=r"faults has 1 entry"):
        set_key(data, parse_key("faults[3].at_s"), 0.1)
    with pytest.raises(ParameterError, match="not an array"):
        set_key(data, parse_key("gait[0]"), 1)
    with pytest.raises(ParameterError, match="not a key path"):
        parse_key("gait..speed")


@given(st.floats(allow_nan=False, allow_infinity=False) | st.integers(-10**12, 10**12)
       | st.booleans() | st.text(st.characters(codec="ascii", exclude_characters="\x00\r\n"),
                                 max_size=12))
def test_values_round_trip_exactly(x: object) -> None:
    """What a case command writes (--set KEY=VALUE) reads back as the same value."""
    assert parse_value(toml_text(x)) == x
    assert type(parse_value(toml_text(x))) is type(x)


def test_list_split_keeps_brackets_and_quotes() -> None:
    assert split_list("1,2.5,true") == ["1", "2.5", "true"]
    assert split_list('[20, 25, 60],"a,b"') == ["[20, 25, 60]", '"a,b"']


def test_specs_ranges_grids_lists_and_integers() -> None:
    base = read_scenario_file(PAPER)
    v = parse_vary("model_errors.mass=-0.15:0.15", base)
    assert v.levels is None and (v.lo, v.hi) == (-0.15, 0.15) and not v.integer
    g = parse_vary("gait.speed_m_per_s=0.1:0.2:3", base)
    assert g.levels == (0.1, 0.15000000000000002, 0.2)
    seeds = parse_vary("seed=1:9:5", base)  # an integer key: integer levels
    assert seeds.levels == (1, 3, 5, 7, 9) and all(type(x) is int for x in seeds.levels)
    assert parse_vary("seed=0:3", base).draw(0.99) == 3
    assert type(parse_vary("plant.supply_bar=4:6", base).draw(0.5)) is float  # a float key
    assert parse_vary("plant.hysteresis=true,false", base).levels == (True, False)
    assert parse_vary("model_errors.com=0.02", base).levels == (0.02,)
    for bad, what in [("model_errors.mass", "KEY=SPEC"), ("x=0.2:0.1", "LO must be below"),
                      ("seed=0:10:4", "not whole numbers"), ("x=1:2:1", "STEPS must be 2"),
                      ("x=1,,2", "empty value")]:
        with pytest.raises(ParameterError, match=what):
            parse_vary(bad, base)
    # an underscore only between digits, as TOML and Python write numbers: "1_" is no range
    assert parse_vary("seed=1_0:2_0:2", base).levels == (10, 20)
    for bad in ("seed=1_:5:5", "seed=1__0:20", "seed=_1:5"):
        assert parse_vary(bad, base).levels == (bad.split("=", 1)[1],)  # a string: refused
    with pytest.raises(ScenarioError, match="must be an integer"):
        plan_sweep(PAPER, ["seed=1_:5:5"], duration_s=0.01)


def test_grid_is_the_product_first_vary_slowest() -> None:
    plan = plan_sweep(PAPER, ["model_errors.mass=0.0,0.1", "model_errors.force=0:0.1:3"])
    assert [tuple(c.values.values()) for c in plan.cases] == [
        (0.0, 0.0), (0.0, 0.05), (0.0, 0.1), (0.1, 0.0), (0.1, 0.05), (0.1, 0.1)]
    assert [c.id for c in plan.cases] == ["0000", "0001", "0002", "0003", "0004", "0005"]
    assert plan.cases[4].task.data["model_errors"]["force"] == 0.05
    assert plan.cases[4].task.data["model_errors"]["inertia"] == 0.10  # the file's, kept


def test_latin_hypercube_has_one_point_in_each_stratum_of_each_key() -> None:
    n = 16
    plan = plan_sweep(PAPER, ["model_errors.mass=-0.15:0.15", "model_errors.inertia=0:0.3",
                              "model_errors.force=-0.1,0.0,0.1,0.2"], samples=n, seed=7)
    mass = np.array([c.values["model_errors.mass"] for c in plan.cases])
    inertia = np.array([c.values["model_errors.inertia"] for c in plan.cases])
    assert sorted(np.floor((mass + 0.15) / 0.3 * n).astype(int)) == list(range(n))
    assert sorted(np.floor(inertia / 0.3 * n).astype(int)) == list(range(n))
    force = [c.values["model_errors.force"] for c in plan.cases]
    assert all(force.count(level) == n // 4 for level in (-0.1, 0.0, 0.1, 0.2))
    random = plan_sweep(PAPER, ["model_errors.mass=-0.15:0.15"], samples=n, seed=7,
                        sampler="random")
    assert [c.values for c in random.cases] != [c.values for c in plan.cases][:n]


def test_the_sweep_seed_makes_the_sweep_reproducible() -> None:
    args = (PAPER, ["model_errors.mass=-0.15:0.15"])
    a = plan_sweep(*args, samples=8, seed=3)
    b = plan_sweep(*args, samples=8, seed=3)
    c = plan_sweep(*args, samples=8, seed=4)
    assert [(x.values, x.seed, x.task.hash) for x in a.cases] == [
        (x.values, x.seed, x.task.hash) for x in b.cases]
    assert [x.values for x in a.cases] != [x.values for x in c.cases]
    seeds = [x.seed for x in a.cases]
    assert len(set(seeds)) == 8 and all(0 <= s < 2**63 for s in seeds)
    assert seeds == [case_seed(3, i) for i in range(8)]
    assert a.cases[0].task.data["seed"] == seeds[0]
    # the default sweep seed is the scenario's; --vary seed=... fixes the cases' seeds
    assert plan_sweep(*args, samples=2).seed == 1
    fixed = plan_sweep(PAPER, ["model_errors.mass=-0.15:0.15", "seed=1"], samples=3)
    assert [x.seed for x in fixed.cases] == [1, 1, 1]


def test_the_case_hash_covers_content_overrides_and_outputs() -> None:
    base = plan_sweep(PAPER, ["model_errors.mass=0.0,0.1"])
    h = [c.task.hash for c in base.cases]
    assert len(set(h)) == 2
    assert [c.task.hash for c in plan_sweep(PAPER, ["model_errors.mass=0.0,0.1"]).cases] == h
    assert plan_sweep(PAPER, ["model_errors.mass=0.0,0.1"], duration_s=0.1).cases[0].task.hash \
        not in h
    assert plan_sweep(PAPER, ["model_errors.mass=0.0,0.1"], plots=True).cases[0].task.hash \
        not in h


def test_the_case_hash_covers_a_users_own_controller_file(tmp_path: Path) -> None:
    """Editing one's own controller (outside the project's packages) reruns the cases;
    the project's own controllers are in the code version already."""
    example = Path(__file__).parents[2] / "hil_tests" / "examples" / "pd_controller.py"
    ctrl = tmp_path / "my_ctrl.py"
    ctrl.write_text(example.read_text())
    scenario = tmp_path / "mine.toml"
    scenario.write_text(PAPER.read_text() + f'\n[host]\ncontroller = "{ctrl}:make"\n')
    before = [c.task.hash for c in plan_sweep(scenario, ["model_errors.mass=0.0,0.1"]).cases]
    assert [c.task.hash for c in plan_sweep(scenario, ["model_errors.mass=0.0,0.1"]).cases] \
        == before
    ctrl.write_text(ctrl.read_text() + "\n# tuned\n")
    after = [c.task.hash for c in plan_sweep(scenario, ["model_errors.mass=0.0,0.1"]).cases]
    assert not set(after) & set(before)
    assert controller_source("hil_tests.examples.pd_controller:make") is None


def test_every_case_is_validated_before_any_runs() -> None:
    with pytest.raises(ScenarioError) as exc:
        plan_sweep(PAPER, ["model_errors.mass=-0.6:0.1"], samples=4)
    assert "--vary model_errors.mass=-0.6:0.1" in str(exc.value)
    assert "model_errors.mass: -0.6 is out of range; allowed: > -0.5" in str(exc.value)
    with pytest.raises(ScenarioError, match="model_errors.masss: unknown key"):
        plan_sweep(PAPER, ["model_errors.masss=0.1,0.2"])
    with pytest.raises(ScenarioError, match=r"faults\[0\].at_s"):
        plan_sweep(LINK_LOSS, ["faults[0].at_s=0.1,0.6"], duration_s=0.5)
    with pytest.raises(ParameterError, match="needs --samples"):
        plan_sweep(PAPER, ["model_errors.mass=-0.1:0.1"])
    with pytest.raises(ParameterError, match="more than once"):
        plan_sweep(PAPER, ["seed=1,2", "seed=3"])
    with pytest.raises(ParameterError, match="more than once"):  # the same path, spelt apart
        plan_sweep(LINK_LOSS, ["faults[0].at_s=0.1,0.2", "faults[00].at_s=0.15"])
    with pytest.raises(ParameterError, match="1000000000 steps make more than"):
        plan_sweep(PAPER, ["model_errors.mass=-0.1:0.1:1000000000"])  # at once, no memory
    with pytest.raises(ParameterError, match="and a key inside it"):
        plan_sweep(PAPER, ["model_errors.mass=-0.1,0.0", "model_errors={mass=0.02}"])
    with pytest.raises(LucyHilError, match=r"faults has 1 entry: faults\[0\]"):
        plan_sweep(LINK_LOSS, ["faults[1].at_s=0.1"])


def test_combinations_are_validated_case_by_case(tmp_path: Path) -> None:
    """Each end is valid alone; together, their fault would outlast the run."""
    path = tmp_path / "ll.toml"
    path.write_text(LINK_LOSS.read_text().replace("seed = 1", "seed = 1\nduration_s = 0.4"))
    with pytest.raises(ScenarioError) as exc:
        plan_sweep(path, ["faults[0].at_s=0.1,0.3", "faults[0].duration_s=0.05,0.15"])
    text = str(exc.value)
    assert "1 of 4 cases are invalid" in text and "case 0003" in text
    assert "ends at 0.45 s, after the end of the run" in text


def test_bad_sweep_options_are_user_errors() -> None:
    for kwargs in ({"samples": 0}, {"sampler": "sobol"}, {"seed": -1}):
        with pytest.raises(LucyHilError):
            plan_sweep(PAPER, ["model_errors.mass=-0.1:0.1"], **kwargs)  # type: ignore[arg-type]
    assert math.prod([2, 3]) == len(plan_sweep(PAPER, ["seed=1,2", "gait.pm_bar=1.8:2.2:3"])
                                    .cases)


def test_dask_without_distributed_is_one_clear_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    with pytest.raises(ParameterError, match=r"--dask needs .*pip install 'lucy-hil\[dask\]'"):
        ENGINES["dask"](None, "local")


def test_a_bad_dask_address_writes_nothing(tmp_path: Path) -> None:
    plan = plan_sweep(PAPER, ["seed=1,2"])
    with pytest.raises(ParameterError, match="give the scheduler's address"):
        run_sweep(plan, tmp_path / "out", "dask", address="8786")
    with pytest.raises(ParameterError, match="--workers applies to the local pool"):
        run_sweep(plan, tmp_path / "out", "dask", workers=2, address="tcp://127.0.0.1:1")
    assert not (tmp_path / "out").exists()


def test_a_sweep_runs_emulated_cases_only() -> None:
    with pytest.raises(ScenarioError, match="needs a robot on its other end"):
        plan_sweep(PAPER, ["seed=1,2"], link="serial:///dev/ttyUSB0")
    links = ["emu://", "serial://pty"]
    assert [c.task.data["link"] for c in plan_sweep(PAPER, [f"link={','.join(links)}"]).cases] \
        == links


def test_more_random_samples_keep_the_first_cases() -> None:
    """So a random sweep extended with --samples 2N resumes from its first N cases."""
    few = plan_sweep(PAPER, ["model_errors.mass=-0.15:0.15"], samples=4, sampler="random")
    more = plan_sweep(PAPER, ["model_errors.mass=-0.15:0.15"], samples=8, sampler="random")
    assert [c.task.hash for c in more.cases[:4]] == [c.task.hash for c in few.cases]


def test_an_index_into_what_the_scenario_lacks_names_it() -> None:
    with pytest.raises(LucyHilError, match=r"faults is not in the scenario"):
        plan_sweep(PAPER, ["faults[0].at_s=0.1"])
    with pytest.raises(LucyHilError, match=r"gait.pm_bar is a value, not a table"):
        plan_sweep(PAPER, ["gait.pm_bar.stance_knee=1.8,2.2"])


def _finished(out: Path, case_id: str, values: dict[str, object], seed: int,
              summary: object = None) -> Path:
    """A case folder as a finished case leaves it (case.json and summary.json)."""
    import json

    d = out / "cases" / case_id
    d.mkdir(parents=True)
    (d / "case.json").write_text(json.dumps({"id": case_id, "values": values, "seed": seed,
                                             "hash": "h", "command": "c", "error": None}))
    (d / "summary.json").write_text(json.dumps(
        {"passed": True, "criteria": []} if summary is None else summary))
    return d


def test_a_folder_of_another_plan_s_finished_cases_is_refused(tmp_path: Path) -> None:
    """Never silently lost: a finished case this plan would delete (an id it has not)
    or replace (its id with other values) refuses the folder; the same cases (an
    earlier code version's hash) are taken, and so is a folder without cases."""
    from hil_tests.sweep import check_sweep_folder, plan_sweep

    paper = SCENARIO_DIR / "paper_single_support.toml"
    plan = plan_sweep(paper, ["model_errors.mass=0.1,0.2"], duration_s=0.01)
    check_sweep_folder(plan, tmp_path / "new")  # nothing there
    out = tmp_path / "s"
    (out / "cases").mkdir(parents=True)
    with pytest.raises(ParameterError, match="no sweep.json: not a sweep's folder"):
        check_sweep_folder(plan, out)  # someone's own folder of cases
    (out / "sweep.json").write_text("{}")
    first = plan.cases[0]
    _finished(out, first.id, first.values, first.seed)
    check_sweep_folder(plan, out)  # the same case: kept or run again
    other = _finished(out, "0007", {"model_errors.mass": 0.3}, 1)
    with pytest.raises(ParameterError, match="1 finished case\\(s\\) of another plan "
                                             "\\(first: 0007\\)"):
        check_sweep_folder(plan, out)
    import shutil

    shutil.rmtree(other)
    shutil.rmtree(out / "cases" / first.id)
    _finished(out, first.id, {"model_errors.mass": 0.15}, first.seed)  # same id, other value
    with pytest.raises(ParameterError, match="another plan"):
        check_sweep_folder(plan, out)


@pytest.mark.parametrize("summary", [{}, [], {"passed": "yes", "criteria": []},
                                     {"passed": True, "criteria": 5}])
def test_a_case_whose_summary_is_not_a_case_s_runs_again(tmp_path: Path,
                                                        summary: object) -> None:
    """An edited or corrupted case summary is not a finished case (it once stopped every
    resume with a KeyError)."""
    from hil_tests.sweep import read_case

    good = _finished(tmp_path / "a", "0000", {"k": 1}, 1)
    assert read_case(good) is not None
    assert read_case(_finished(tmp_path / "b", "0000", {"k": 1}, 1, summary)) is None


@pytest.mark.parametrize("name", ["case.json", "summary.json"])
def test_a_fifo_in_a_case_s_place_runs_the_case_again_without_blocking(
        tmp_path: Path, name: str) -> None:
    """A FIFO where a case's file was is never opened for reading (that blocks until
    someone writes it, and a resume waited forever): the case is not finished."""
    import os
    import threading

    from hil_tests.sweep import read_case

    d = _finished(tmp_path, "0000", {"k": 1}, 1)
    (d / name).unlink()
    os.mkfifo(d / name)
    got: list[object] = []
    reader = threading.Thread(target=lambda: got.append(read_case(d)), daemon=True)
    reader.start()
    reader.join(timeout=10)
    assert not reader.is_alive(), "read_case blocked on a FIFO"
    assert got == [None]


@pytest.mark.parametrize(("content", "says"), [
    (None, "a FIFO, not a regular file"),
    ("[1, 2]", "not a sweep's sweep.json"),
    ('{"cases": [{"id": 7}]}', "not a sweep's sweep.json"),
    ("{", "not valid JSON"),
])
def test_a_sweep_json_that_is_not_one_is_one_line(tmp_path: Path, content: str | None,
                                                  says: str) -> None:
    import os

    from hil_tests.sweep import load_sweep

    if content is None:
        os.mkfifo(tmp_path / "sweep.json")  # never opened for reading: no block
    else:
        (tmp_path / "sweep.json").write_text(content)
    with pytest.raises(ParameterError, match=says):
        load_sweep(tmp_path)


@pytest.mark.parametrize(("address", "says"), [
    ("tcp://127.0.0.1:abc", "write tcp://HOST:PORT, PORT 1..65535"),
    ("tcp://127.0.0.1:99999", "write tcp://HOST:PORT, PORT 1..65535"),
    ("tcp://", "write tcp://HOST:PORT"),
    ("http://x:1", "give the scheduler's address"),
    ("tcp://127.0.0.1:1", "cannot reach the Dask scheduler"),
])
def test_a_dask_address_is_checked_before_connecting(address: str, says: str) -> None:
    import time

    from hil_tests.sweep import check_dask_address

    t0 = time.monotonic()
    with pytest.raises(ParameterError, match=re.escape(says)):
        check_dask_address(address)
    assert time.monotonic() - t0 < 5.0  # refused at once, not after a client's timeout


def test_a_failed_case_is_named_by_a_criterion_it_failed() -> None:
    """The sweep's worst cases: a case that failed a criterion without a margin (a
    boolean) is named by it, not by a passing criterion at margin 0."""
    from hil_tests.report import worst_cases
    from hil_tests.sweep import CaseRecord

    def case(case_id: str, duration_ok: bool, crc: int) -> CaseRecord:
        criteria = [
            {"name": "no_crc_errors", "signal": "link.crc_errors", "value": crc,
             "limit": {"max": 0}, "passed": crc <= 0},
            {"name": "duration", "signal": "ran_to_the_end", "value": duration_ok,
             "limit": {"equals": True}, "passed": duration_ok},
        ]
        return CaseRecord(case_id, {}, 1, "h", "c",
                          {"passed": duration_ok and crc <= 0, "criteria": criteria}, None)

    ranked = worst_cases([case("0000", True, 0), case("0001", False, 0)])
    assert [(rec.id, name) for rec, name, _ in ranked][0] == ("0001", "duration")
    assert math.isnan(ranked[0][2])  # a boolean has no margin


def test_a_second_sweep_into_a_running_one_s_folder_is_refused(tmp_path: Path) -> None:
    """Two sweeps into one --out once both ran every case over each other's: the folder
    is held (flock) while one runs, and let go when it ends."""
    from hil_tests.sweep import lock_sweep_folder

    first = lock_sweep_folder(tmp_path)
    try:
        with pytest.raises(ParameterError, match=f"another lucy-hil sweep \\(pid "
                                                 f"{os.getpid()}\\) is running into"):
            lock_sweep_folder(tmp_path)
    finally:
        first.close()
    lock_sweep_folder(tmp_path).close()  # free again


def test_auto_pm_is_planned_once_for_cases_the_plan_does_not_tell_apart() -> None:
    """pm_bar = "auto": cases that differ only in what the gait planner does not see (the
    seed) share one plan; another host model (a model error) is planned anew; a kept plan
    is the planner's own answer."""
    from hil_tests.scenario import planned_pm

    planned_pm.cache_clear()
    done: list[tuple[int, int]] = []
    plan = plan_sweep(SCENARIO_DIR / "paper_auto_pm.toml", ["seed=1:4:4"], duration_s=0.01,
                      progress=lambda i, n: done.append((i, n)))
    assert done == [(1, 4), (2, 4), (3, 4), (4, 4)]  # each case checked, said as it goes
    assert len(plan.cases) == 4 and planned_pm.cache_info().misses == 1
    other_models = ["model_errors.mass=0.11,0.13"]
    plan_sweep(SCENARIO_DIR / "paper_auto_pm.toml", other_models, duration_s=0.01)
    assert planned_pm.cache_info().misses == 3  # two other host models: planned anew
    plan_sweep(SCENARIO_DIR / "paper_auto_pm.toml", other_models, duration_s=0.01)
    assert planned_pm.cache_info().misses == 3  # and kept
    s = load_scenario(SCENARIO_DIR / "paper_auto_pm.toml")
    args = (s.configuration, s.estimated_params(), s.gait, s.plan_request(), s.cycles,
            s.steps)
    assert planned_pm(*args) == planned_pm.__wrapped__(*args) == s.pm_pa
