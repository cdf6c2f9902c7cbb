"""A gait the muscles cannot carry is refused before any simulation, naming what helps.

Every refusal path of the planner (host_pc.trajectory.GaitPlanner.resolve_pm and
the kinematic checks) reaches the user as one ScenarioError whose key is the
parameter that helps: a joint's pm, the payload, the step, the speed. The wiring
plans the gait (``runner.build_bench``) before the first simulated instant; the
command line exits 2.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hil_tests.cli import main
from hil_tests.runner import build_bench
from hil_tests.scenario import SCENARIO_DIR, load_scenario, loads_scenario
from host_pc.cycle import HostController
from lucy_hil.errors import ScenarioError

PAPER = SCENARIO_DIR / "paper_single_support.toml"


def _variant(**changes: str) -> str:
    """The paper scenario's text with ``key = value`` lines replaced."""
    text = PAPER.read_text()
    for key, value in changes.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    return text


def _refusal(text: str) -> str:
    """The ScenarioError of loading and wiring ``text``, without simulating."""
    with pytest.raises(ScenarioError) as info:
        build_bench(loads_scenario(text, "variant.toml"))
    return str(info.value)


@pytest.mark.parametrize(("changes", "key", "joint", "says"), [
    # payload: no pm holds the stance knee, the upper body is to blame
    ({"upper_body_mass_kg": "30.0", "pm_bar": '"auto"'}, "plant.upper_body_mass_kg",
     "stance_knee", "reduce upper_body_mass_kg (requested 30 kg; Table 1: 18 kg)"),
    # pm too high: the knee's band has narrowed around its centring torque
    ({"pm_bar": "2.5"}, "gait.pm_bar", "stance_knee", "lower the pm of stance_knee to at most"),
    # pm too low: the knee's band is too narrow
    ({"pm_bar": "1.0"}, "gait.pm_bar", "stance_knee", "raise the pm of stance_knee to at least"),
    # step: the swing knee would have to straighten beyond its range (kinematics)
    ({"step_length_m": "0.25"}, "gait.step_length_m", "swing_knee",
     "reduce step_length_m (requested 0.25)"),
    # speed: the stance knee's dynamic torque exceeds what any pm gives
    ({"speed_m_per_s": "0.4", "pm_bar": '"auto"'}, "gait.speed_m_per_s", "stance_knee",
     "reduce speed_m_per_s (requested 0.4)"),
])
def test_each_refusal_names_the_parameter_that_helps(changes: dict[str, str], key: str,
                                                     joint: str, says: str) -> None:
    message = _refusal(_variant(**changes))
    assert message.startswith(f"variant.toml: {key}: {joint} "), message
    assert says in message
    assert re.search(r"at t = [0-9.]+ s", message)  # when
    if key != "gait.step_length_m":  # a torque: how much, and the band there is
        assert re.search(r"needs -?[0-9.]+ N m .* give .*-?[0-9.]+\.\.-?[0-9.]+ N m", message)


def test_the_heavier_payload_runs_with_auto_pm_or_is_named() -> None:
    """A heavier upper body at the paper's 2 bar is refused naming the knee's pm (its
    band at 2 bar no longer holds); with pm "auto" the planner finds one that does."""
    text = _variant(upper_body_mass_kg="24.0")
    message = _refusal(text)
    assert message.startswith("variant.toml: gait.pm_bar: stance_knee needs")
    auto = loads_scenario(_variant(upper_body_mass_kg="24.0", pm_bar='"auto"'), "v.toml")
    assert all(auto.pm_auto) and auto.pm_pa[1] < 2.0e5
    bench = build_bench(auto)  # planned and accepted at the chosen pm
    try:
        assert isinstance(bench.host, HostController)
        assert tuple(bench.host.delta_p.pm_pa) == auto.pm_pa
    finally:
        bench.close()


def test_cli_refuses_before_any_simulation_with_exit_2(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "heavy.toml"
    bad.write_text(_variant(upper_body_mass_kg="30.0", pm_bar='"auto"'))
    assert main(["run", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "plant.upper_body_mass_kg" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing ran, nothing written
    high = tmp_path / "high.toml"
    high.write_text(_variant(pm_bar="2.5"))
    assert main(["run", str(high), "--out", str(tmp_path / "out2")]) == 2
    assert "gait.pm_bar" in capsys.readouterr().err
    assert not (tmp_path / "out2").exists()


def test_auto_pm_in_the_shipped_scenario_is_chosen_at_load() -> None:
    s = load_scenario(SCENARIO_DIR / "paper_auto_pm.toml")
    assert all(s.pm_auto)
    assert all(0 < p <= 3.5e5 for p in s.pm_pa)
    assert s.host_config().pm_pa == s.pm_pa
    assert max(s.pm_pa[1:5]) < 2.0e5  # knee and hips: less than the paper's 2 bar


def test_a_refusal_the_host_models_errors_cause_names_them() -> None:
    """The host plans on its model of the robot: when the robot's own parameters carry
    the gait and only the model errors make the planner refuse it, the message names
    model_errors, not a parameter the file did not change."""
    text = PAPER.read_text().replace("force = 0.05", "force = -0.3")
    scenario = loads_scenario(text.replace('name = "paper_single_support"', 'name = "m"'),
                              "m.toml")
    with pytest.raises(ScenarioError) as err:
        build_bench(scenario)
    message = str(err.value)
    assert message.startswith("m.toml: model_errors: stance_knee needs")
    assert "force -0.3" in message and "upper_body_mass_kg" not in message
