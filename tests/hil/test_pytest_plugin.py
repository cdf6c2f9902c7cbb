"""The lucy_hil pytest plugin, as a user meets it: no conftest, scenario files as tests."""

from __future__ import annotations

import pytest
from junitparser import JUnitXml, Properties

from tests.hil.short_scenario import SHORT

pytest_plugins = ["pytester"]
pytestmark = pytest.mark.slow

STRICT = SHORT.replace('name = "short"', 'name = "strict"') + """
[[criteria]]
name = "tight"
description = "no joint can track within 0.0001 degrees"
signal = "joints.*.max_abs_tracking_error_deg"
max = 0.0001
"""


def test_a_folder_of_scenarios_runs_each_with_its_criteria_as_items(
        pytester: pytest.Pytester) -> None:
    folder = pytester.mkdir("scenarios")
    (folder / "short.toml").write_text(SHORT)
    (folder / "strict.toml").write_text(STRICT)
    (folder / "tool.toml").write_text("[tool.something]\nx = 1\n")  # not a scenario
    res = pytester.runpytest_subprocess("scenarios", "-v", "--junitxml=j.xml")
    res.assert_outcomes(passed=6, failed=1)
    res.stdout.fnmatch_lines(["*scenarios/short.toml::zmp PASSED*",
                              "*scenarios/strict.toml::tight FAILED*"])
    assert "tool.toml" not in res.stdout.str()
    res.stdout.fnmatch_lines(["tight:", "  joints.*.max_abs_tracking_error_deg: * > max 0.0001"])
    assert "Traceback" not in res.stdout.str()
    suite = next(iter(JUnitXml.fromfile(str(pytester.path / "j.xml"))))
    cases = {(c.classname, c.name): c for c in suite}
    tight = cases[("scenarios.strict.toml", "tight")]
    props = {p.name: p.value for p in tight.child(Properties)}
    assert props["max"] == "0.0001" and float(props["value"]) > 0.0001
    assert float(props["margin"]) < 0 and props["worst_signal"].startswith("joints.")
    assert tight.is_failure and cases[("scenarios.short.toml", "zmp")].is_passed


def test_a_scenario_that_does_not_load_is_one_line(pytester: pytest.Pytester) -> None:
    path = pytester.path / "broken.toml"
    path.write_text(SHORT.replace("seed = 1", "seed = 1\nspeed_of_light = 3"))
    res = pytester.runpytest_subprocess(str(path))
    assert res.ret == pytest.ExitCode.INTERRUPTED  # a collection error
    res.stdout.fnmatch_lines(["*broken.toml: speed_of_light: unknown key*"])
    assert "Traceback" not in res.stdout.str()


def test_the_bench_fixture_needs_no_conftest(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user="""
        def test_bench(bench):
            tb = bench("paper_single_support", duration_s=0.01)
            t0 = tb.t_ns
            tb.run_for_s(0.005)
            assert tb.t_ns - t0 == 5_000_000
    """)
    assert not (pytester.path / "conftest.py").exists()
    pytester.runpytest_subprocess("test_user.py").assert_outcomes(passed=1)


def test_explicit_mode_collects_only_what_the_command_line_names(
        pytester: pytest.Pytester) -> None:
    """What this repository's pyproject.toml chooses: `pytest` (testpaths) runs no scenario
    file, `pytest scenarios` does."""
    pytester.makepyprojecttoml('[tool.pytest.ini_options]\ntestpaths = ["scenarios"]\n'
                               'lucy_hil_scenarios = "explicit"\n')
    folder = pytester.mkdir("scenarios")
    (folder / "short.toml").write_text(SHORT)
    (folder / "test_nothing.py").write_text("def test_here():\n    pass\n")
    res = pytester.runpytest_subprocess("--collect-only", "-q")
    assert "short.toml" not in res.stdout.str() and "test_here" in res.stdout.str()
    res = pytester.runpytest_subprocess("scenarios", "--collect-only", "-q")
    res.stdout.fnmatch_lines(["scenarios/short.toml::zmp", "scenarios/short.toml::tracking"])
