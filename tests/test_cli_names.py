"""The command line for a new user: shipped scenarios by name from any folder, serve's
default scenario from the installed package, a warning past the gait, options that
cannot apply refused in one line."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil_tests.cli import build_parser, main
from hil_tests.scenario import SCENARIO_DIR, find_scenario, load_scenario
from lucy_hil.errors import ScenarioError


@pytest.fixture
def elsewhere(tmp_path: Path) -> Iterator[Path]:
    """Run from a folder that is not the repository."""
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        yield tmp_path
    finally:
        os.chdir(old)


def test_shipped_scenarios_are_found_by_name(elsewhere: Path) -> None:
    assert find_scenario("paper_single_support") == SCENARIO_DIR / "paper_single_support.toml"
    assert find_scenario("air_walk.toml") == SCENARIO_DIR / "air_walk.toml"
    own = elsewhere / "paper_single_support.toml"  # a file of the user's comes first
    own.write_text("")
    assert find_scenario("paper_single_support.toml") == Path("paper_single_support.toml")
    with pytest.raises(ScenarioError, match=r"no shipped scenario of that name \(shipped: "
                                            r"air_walk, .*paper_single_support.*\)"):
        find_scenario("paper_single")
    assert find_scenario("sub/paper_single_support") == Path("sub/paper_single_support")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario("sub/paper_single_support")  # a path is taken as a path


def test_run_takes_a_shipped_name(elsewhere: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "paper_single_support", "--duration", "0.01", "--no-plots",
                 "--out", str(elsewhere / "out")])
    assert code == 1  # 10 ms cannot meet the paper's criteria
    assert "scenario paper_single_support" in capsys.readouterr().out
    assert (elsewhere / "out" / "summary.json").exists()
    assert main(["run", "no_such_scenario"]) == 2
    assert "shipped: air_walk" in capsys.readouterr().err


def test_serves_default_scenario_is_the_installed_one(elsewhere: Path) -> None:
    args = build_parser().parse_args(["serve", "--link", "serial://pty"])
    assert Path(args.scenario).is_absolute() and Path(args.scenario).is_file()
    assert Path(args.scenario) == SCENARIO_DIR / "paper_single_support.toml"


def test_a_run_past_the_gait_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    main(["run", "paper_single_support", "--duration", "0.6", "--no-plots",
          "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert "warning: the run lasts 0.6 s, past the end of the gait at 0.58125 s" in err
    assert "she tips over" in err
    main(["run", "paper_single_support", "--duration", "0.5", "--no-plots",
          "--out", str(tmp_path)])
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--live"], ["--can-trace", "t.asc"],
                                    ["--listener", "can:Printer"]])
def test_robot_side_options_are_refused_for_a_host_over_a_link(
        option: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "paper_single_support", "--link", "serial:///dev/lucy-hil-none",
                 *option])
    assert code == 2 and "give them to lucy-hil serve" in capsys.readouterr().err
