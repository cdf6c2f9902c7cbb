"""Scenario files: the shipped ones load, and every kind of mistake is a clear error."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import regmap
from firmware_py.params import AdcParams, ControlParams, ki_q12, kp_q8
from hil_tests.faults import (
    FAULTS,
    CrystalError,
    EncoderGlitch,
    HostMiss,
    LinkLoss,
    SensorStuck,
    SupplyDrop,
    UnitReset,
    UsbCorrupt,
    ValveStuckOpen,
)
from hil_tests.scenario import (
    SCENARIO_DIR,
    infeasible_key,
    load_scenario,
    loads_scenario,
    shipped_scenarios,
)
from hil_tests.spec import HOST_LATENCY_NS, spec_from_scenario
from hil_tests.tables import split_unit
from host_pc.errors import GaitInfeasibleError
from host_pc.gait import SUSPENDED_GAIT, GaitParameters
from host_pc.trajectory import PAYLOAD_PARAMETER, PM_PARAMETER
from host_pc.walking import walk_duration_s
from lucy_hil.errors import LucyHilError, ScenarioError
from plant.mechanics import JOINT_NAMES
from plant.params import PlantParams

BASE = """
name = "t"
configuration = "single_support"
seed = 3
"""


def load(extra: str = "", base: str = BASE, **overrides: object):  # noqa: ANN201
    return loads_scenario(base + extra, "t.toml", **overrides)


def error(extra: str = "", base: str = BASE, **overrides: object) -> str:
    with pytest.raises(ScenarioError) as info:
        load(extra, base, **overrides)
    return str(info.value)


# --- the shipped files -----------------------------------------------------------------------
SHIPPED = shipped_scenarios()
EXPECTED = {"paper_single_support", "air_walk", "fault_host_miss_1", "fault_host_miss_10",
            "fault_host_miss_100", "fault_usb_corrupt_1pct", "fault_link_loss_50ms",
            "fault_valve_stuck_open", "fault_sensor_stuck_low", "fault_supply_drop_4bar",
            "fault_encoder_glitch_20", "fault_unit_reset", "fault_crystal_100ppm"}


def test_every_brief_scenario_is_shipped() -> None:
    assert {p.stem for p in SHIPPED} >= EXPECTED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scenario_loads(path: Path) -> None:
    s = load_scenario(path)
    assert s.name == path.stem  # the file is named for its scenario
    assert s.description and s.criteria
    assert s.link == "emu://"
    # its faults fit in the run the gait gives (the rule of host_pc.trajectory)
    g = s.gait
    duration_s = (g.single_support_time_s if s.configuration == "single_support"
                  else walk_duration_s(g, s.steps or 0) if s.configuration == "ground"
                  else 2 * (s.cycles or 0) * g.step_time_s)
    s.check_timing(round(duration_s * 1e9))
    # and what the wiring builds from it is valid
    s.plant_params(), s.estimated_params(), s.host_config(), s.unit_control()


def test_paper_single_support_is_section_5() -> None:
    s = load_scenario(SCENARIO_DIR / "paper_single_support.toml")
    assert s.configuration == "single_support" and s.faults == () and s.duration_ns is None
    g = s.gait
    assert (g.step_length_m, g.step_height_m, g.foot_lift_m, g.speed_m_per_s) == (
        0.15, 0.0, 0.02, 0.2)
    assert g.single_support_time_s == pytest.approx(0.58, abs=0.005)
    assert s.pm_pa == (2.0e5,) * 6
    e = s.model_errors
    assert (e.mass, e.com, e.inertia, e.force) == (0.05, 0.05, 0.10, 0.05)
    assert s.plant.valve_delay_ns == 1_000_000
    est = s.estimated_params()
    true = s.plant_params()
    assert est.body.links[0].mass_kg == pytest.approx(true.body.links[0].mass_kg * 1.05)
    assert est.body.links[0].inertia_kgm2 == pytest.approx(true.body.links[0].inertia_kgm2 * 1.1)
    signals = {c.name: c for c in s.criteria}
    assert (signals["zmp"].min, signals["zmp"].max) == (-0.03, 0.03)
    assert signals["no_safe_state"].equals == 0


def test_air_walk_is_section_6() -> None:
    s = load_scenario(SCENARIO_DIR / "air_walk.toml")
    assert s.configuration == "suspended" and s.cycles == 2
    assert s.pm_pa == (2.5e5,) * 6
    # the §5 step and hip height (the joint geometry carries them hanging at 2.5 bar)
    assert s.gait.step_length_m == GaitParameters().step_length_m == 0.15
    assert s.gait.hip_height_m == SUSPENDED_GAIT.hip_height_m == GaitParameters().hip_height_m
    assert s.gait.speed_m_per_s * 3.6 == pytest.approx(0.5, rel=1e-6)
    assert "0.15 m" in s.description
    assert s.joint_names == JOINT_NAMES["suspended"]


def test_fault_scenarios_carry_the_brief_faults() -> None:
    by_name = {p.stem: load_scenario(p) for p in SHIPPED}
    assert [f.periods for n in (1, 10, 100) for f in by_name[f"fault_host_miss_{n}"].faults
            if isinstance(f, HostMiss)] == [1, 10, 100]
    (usb,) = by_name["fault_usb_corrupt_1pct"].faults
    assert isinstance(usb, UsbCorrupt) and usb.fraction == 0.01
    (loss,) = by_name["fault_link_loss_50ms"].faults
    assert isinstance(loss, LinkLoss) and loss.duration_ns == 50_000_000
    (valve,) = by_name["fault_valve_stuck_open"].faults
    assert isinstance(valve, ValveStuckOpen) and valve.valve.startswith("inlet")
    (sensor,) = by_name["fault_sensor_stuck_low"].faults
    assert isinstance(sensor, SensorStuck) and sensor.adc_code() == 0
    (supply,) = by_name["fault_supply_drop_4bar"].faults
    assert isinstance(supply, SupplyDrop) and supply.to_gauge_pa == 4.0e5
    glitches = by_name["fault_encoder_glitch_20"].faults
    assert sorted(g.counts for g in glitches if isinstance(g, EncoderGlitch)) == [-20, 20]
    (reset,) = by_name["fault_unit_reset"].faults
    assert isinstance(reset, UnitReset)
    (crystal,) = by_name["fault_crystal_100ppm"].faults
    assert isinstance(crystal, CrystalError) and crystal.ppm == 100.0
    assert by_name["fault_crystal_100ppm"].crystal_ppm() == (0, 100.0, 0, 0, 0, 0, 0)


# --- defaults and builders -------------------------------------------------------------------
def test_defaults_come_from_the_components() -> None:
    s = load()
    assert s.gait == GaitParameters() and s.pm_pa == (2.0e5,) * 6 and s.cycles is None
    assert s.duration_ns is None and s.link == "emu://" and s.faults == () and s.criteria == ()
    p = PlantParams.default()
    assert s.plant_params() == p
    assert s.unit_control() == ControlParams()
    gains = s.host_config().gains
    assert gains.kp_per_s2 == pytest.approx(400.0) and gains.kd_per_s == pytest.approx(40.0)
    susp = load(base=BASE.replace("single_support", "suspended"))
    assert susp.gait == SUSPENDED_GAIT and susp.pm_pa == (2.5e5,) * 6 and susp.cycles == 2


def test_builders_apply_the_file() -> None:
    s = load("""
[plant]
valve_delay_ms = 2.5
supply_bar = 5.0
hysteresis = true
upper_body_mass_kg = 25.0
[control]
kp_per_s2 = 900
kd_per_s = 30
observer_bandwidth_rad_s = 80
pi_enable = false
local_kp_mbar_per_count = -3.0
local_ki_mbar_per_count_s = -10
bang_bang_mbar = [15, 20, 60]
safe_timeout_ms = 5
[gait.pm_bar]
stance_ankle = 1.5
stance_knee = 2.0
stance_hip = 2.0
swing_hip = 2.5
swing_knee = 2.5
swing_ankle = 3.0
""")
    p = s.plant_params()
    assert p.valves.delay_ns == 2_500_000 and p.pneumatics.supply_gauge_pa == 5.0e5
    assert p.muscle.hysteresis_enabled and p.body.links[2].mass_kg == 25.0
    h = s.host_config()
    assert h.gains.natural_frequency_rad_s == pytest.approx(30.0)
    assert h.gains.damping_ratio == pytest.approx(0.5)
    assert h.observer_bandwidth_rad_s == 80 and not h.pi_enable
    assert h.pm_pa == (1.5e5, 2e5, 2e5, 2.5e5, 2.5e5, 3e5)
    c = s.unit_control()
    assert (c.kp_q8, c.ki_q12) == (kp_q8(-3.0), ki_q12(-10.0))
    assert (c.bb_close_mbar, c.bb_one_mbar, c.bb_all_mbar) == (15, 20, 60)
    assert c.safe_timeout_periods == 10


def test_kd_defaults_to_critical_damping() -> None:
    s = load("[control]\nkp_per_s2 = 100\n")
    assert s.control.kd_per_s == pytest.approx(20.0)
    assert s.control.gains.damping_ratio == pytest.approx(1.0)


def test_faults_are_typed_in_integer_ns() -> None:
    s = load("""
[[faults]]
kind = "host_miss"
at_s = 0.2
periods = 10
[[faults]]
kind = "valve_stuck_open"
at_s = 0.1
joint = "stance_knee"
muscle = "front"
valve = "outlet3"
duration_s = 0.05
[[faults]]
kind = "sensor_stuck"
at_s = 0.3
joint = "stance_ankle"
muscle = "rear"
rail = "high"
[[faults]]
kind = "unit_reset"
at_s = 0.25
unit = "sensor"
""")
    miss, valve, sensor, reset = s.faults
    assert isinstance(miss, HostMiss) and miss.at_ns == 200_000_000 and miss.end_ns == 205_000_000
    assert isinstance(valve, ValveStuckOpen) and valve.end_ns == 150_000_000
    # stance knee: the front muscle is muscle 2 (bits 6-11); outlet 3 is its bit 4
    assert valve.muscle_channel == 1
    assert valve.port_mask == 1 << (regmap.VALVES_PER_MUSCLE + 4)
    # stance ankle: the rear muscle is muscle 2; the high rail is full scale
    assert isinstance(sensor, SensorStuck) and sensor.muscle_channel == 1
    assert sensor.adc_code() == AdcParams().max_code and sensor.end_ns is None
    assert isinstance(reset, UnitReset) and reset.unit_index == regmap.SENSOR_UNIT_INDEX
    assert [f.at_ns for f in s.timed_faults()] == [100_000_000, 200_000_000, 250_000_000,
                                                   300_000_000]


@pytest.mark.parametrize("valve,bit", [("inlet1", 0), ("inlet2", 1), ("outlet1", 2),
                                       ("outlet4", 5)])
def test_valve_port_bits(valve: str, bit: int) -> None:
    f = ValveStuckOpen(0, "stance_ankle", "front", valve)  # ankle front = muscle 1
    assert f.port_mask == 1 << bit


# --- overrides ---------------------------------------------------------------------------------
def test_overrides_replace_the_file(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(BASE + "duration_s = 0.3\n")
    s = load_scenario(path, seed=9, duration_s=1.5, link="serial://loop://")
    assert (s.seed, s.duration_ns, s.link) == (9, 1_500_000_000, "serial://loop://")
    assert s.duration_s == 1.5


def test_overrides_are_validated_and_named() -> None:
    assert "seed (from --seed): -1 is out of range" in error(seed=-1)
    assert "duration_s (from --duration): 0 is out of range" in error(duration_s=0.0)
    msg = error(link="bogus://x")
    assert "link (from --link)" in msg and "valid schemes: emu://, serial://, can://" in msg


def test_duration_override_checks_fault_times() -> None:
    faults = "\n[[faults]]\nkind = \"link_loss\"\nat_s = 0.2\nduration_s = 0.05\n"
    assert load(faults, duration_s=1.0).faults
    msg = error(faults, duration_s=0.22)
    assert "faults[0]: ends at 0.25 s, after the end of the run (duration_s: 0.22 s)" in msg
    msg = error(faults, duration_s=0.1)
    assert "faults[0].at_s: 0.2 s is not before the end of the run" in msg


def test_check_timing_names_the_fault() -> None:
    s = load("\n[[faults]]\nkind = \"encoder_glitch\"\nat_s = 0.7\njoint = \"stance_hip\"\n"
             "counts = 5\n")
    s.check_timing(800_000_000)
    with pytest.raises(ScenarioError, match=r"t.toml: faults\[0\].at_s: 0.7 s is not before"):
        s.check_timing(580_000_000)


# --- mistakes ------------------------------------------------------------------------------------
def test_errors_are_project_errors() -> None:
    assert issubclass(ScenarioError, LucyHilError)


def test_missing_required_keys() -> None:
    msg = error(base="")
    assert msg.startswith("t.toml: 3 problems:")
    for key in ("name", "configuration", "seed"):
        assert f"{key}: missing; it is required" in msg


def test_unknown_key_suggests() -> None:
    assert "fault: unknown key; did you mean faults?" in error("fault = 1\n")
    msg = error("[gait]\nstep_lenght_m = 0.1\n")
    assert "gait.step_lenght_m: unknown key; did you mean step_length_m?" in msg
    assert "valid keys here:" in msg
    assert "unknown key; valid keys here: name" in error("colour = 'red'\n")


def test_wrong_unit_names_the_right_key() -> None:
    msg = error("duration_ms = 600\n")
    assert "duration_ms: wrong unit (milliseconds): this key is duration_s (seconds)" in msg
    msg = error("[gait]\nstep_length_cm = 15\n")
    assert "gait.step_length_cm: wrong unit (centimetres): this key is step_length_m" in msg
    msg = error("[gait]\nspeed_mps = 0.2\n")
    assert "gait.speed_mps: unknown key; this key is spelled speed_m_per_s (m/s)" in msg
    msg = error("[[faults]]\nkind = 'link_loss'\nat_ms = 200\nduration_s = 0.05\n")
    assert "faults[0].at_ms: wrong unit (milliseconds): this key is at_s (seconds)" in msg


def test_missing_unit_names_the_right_key() -> None:
    assert "duration: needs its unit: write duration_s (seconds)" in error("duration = 1\n")
    msg = error("[plant]\nsupply = 6\n")
    assert "plant.supply: needs its unit: write supply_bar (bar gauge)" in msg


def test_model_errors_are_fractions() -> None:
    msg = error("[model_errors]\nmass = 5\n")
    assert "model_errors.mass: 5 is out of range" in msg and "0.05 = 5 %" in msg
    msg = error("[model_errors]\nmass_pct = 5\n")
    assert "model_errors.mass_pct: unknown key; mass takes no unit" in msg


def test_wrong_types() -> None:
    assert "seed: must be an integer" in error(base=BASE.replace("seed = 3", "seed = 1.5"))
    assert "seed: must be an integer" in error(base=BASE.replace("seed = 3", "seed = true"))
    msg = error("[gait]\nstep_length_m = '0.15'\n")
    assert "gait.step_length_m: must be a number of metres" in msg and "(string)" in msg
    assert "plant.hysteresis: must be true or false" in error("[plant]\nhysteresis = 1\n")
    assert "gait: must be a table" in error("gait = 3\n")
    assert "faults: must be an array of tables" in error("faults = 3\n")
    assert "name: must be a string" in error(base=BASE.replace('"t"', "1"))


def test_out_of_range() -> None:
    msg = error("[plant]\nsupply_bar = 12\n")
    assert "plant.supply_bar: 12 is out of range; allowed: > 0 and <= 10 bar gauge" in msg
    # the gait's own limits (host_pc.gait), named by key
    msg = error("[gait]\nstep_length_m = 0.9\n")
    assert "gait.step_length_m: 0.9 is outside (0.0, 0.6]" in msg
    msg = error("[gait]\npm_bar = 4.0\n")
    assert "gait.pm_bar: 4 is out of range; allowed: > 0 and <= 3.5 bar gauge" in msg
    assert "control.bang_bang_mbar: must be three integers" in error(
        "[control]\nbang_bang_mbar = [60, 25, 20]\n")
    assert "not a whole number of 0.5 ms" in error("[control]\nsafe_timeout_ms = 1.2\n")
    # the firmware's register formats (kp_q8), found when the scenario is built
    msg = error("[control]\nlocal_ki_mbar_per_count_s = 90000\n")
    assert "control: " in msg and "ki" in msg


def test_bad_choices() -> None:
    msg = error(base=BASE.replace("single_support", "single-support"))
    assert "configuration: 'single-support' is not one of 'single_support', 'suspended'" in msg
    assert "(did you mean 'single_support'?)" in msg
    msg = error("[[faults]]\nkind = 'link_lost'\n")
    assert "faults[0].kind: 'link_lost' is not one of" in msg and "'link_loss'?" in msg


def test_joint_names_follow_the_configuration() -> None:
    fault = "[[faults]]\nkind = 'encoder_glitch'\nat_s = 0.1\njoint = 'left_knee'\ncounts = 20\n"
    msg = error(fault)
    assert "faults[0].joint: 'left_knee' is a joint of the suspended configuration" in msg
    assert load(fault, base=BASE.replace("single_support", "suspended")).faults[0].joint_index == 1
    msg = error("[gait]\npm_bar = {stance_ankle = 2.0}\n")
    assert "gait.pm_bar.stance_knee: missing" in msg


def test_fault_problems_are_named_by_index() -> None:
    msg = error("""
[[faults]]
kind = "host_miss"
at_s = 0.1
periods = 1
[[faults]]
kind = "host_miss"
at_s = 0.2
periods = 0
[[faults]]
kind = "link_loss"
at_s = -0.5
""")
    assert "faults[1].periods: 0 is out of range; allowed: >= 1" in msg
    assert "faults[2].at_s: -0.5 is out of range; allowed: >= 0 and <= 600 seconds" in msg
    assert "faults[2].duration_s: missing; it is required" in msg
    assert "faults[0]" not in msg


def test_fault_specific_rules() -> None:
    msg = error("[[faults]]\nkind = 'unit_reset'\nat_s = 0.1\njoint = 'stance_knee'\n")
    assert 'faults[0].joint: unknown key; this fault takes unit = "<unit>"' in msg
    msg = error("[[faults]]\nkind = 'crystal_error'\nunit = 'sensor'\nppm = 50\nat_s = 0.1\n")
    assert "faults[0].at_s: a crystal error lasts the whole run; remove at_s" in msg
    two = "[[faults]]\nkind = 'crystal_error'\nunit = 'sensor'\nppm = 50\n"
    assert "faults[1].unit: 'sensor' already has a crystal_error" in error(two + two)
    msg = error("[[faults]]\nkind = 'supply_drop'\nat_s = 0.1\nto_bar = 7\n")
    assert "faults[0].to_bar: 7 is out of range; allowed: >= 0 and < 6" in msg
    msg = error("[[faults]]\nkind = 'encoder_glitch'\nat_s = 0.1\njoint = 'stance_knee'\n"
                "counts = 0\n")
    assert "faults[0].counts: 0 is out of range" in msg and "not 0" in msg
    msg = error("[gait]\ncycles = 2\n")
    assert "gait.cycles: gait cycles apply to configuration = 'suspended' only" in msg


def test_criteria_are_checked_against_the_summary_schema() -> None:
    ok = load("""
[[criteria]]
name = "a"
signal = "joints.*.pressure_bar.*"
max = 3.6
[[criteria]]
name = "b"
signal = "units.stance_knee.flags_seen.sensor_fault_front"
equals = true
[[criteria]]
name = "c"
signal = "link.naks"
max = 0
""")
    assert [c.name for c in ok.criteria] == ["a", "b", "c"] and ok.criteria[1].equals is True
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'joints.left_knee.valve_switches'\nmax = 1\n")
    assert "criteria[0].signal: joints has no key 'left_knee' (valid here: stance_ankle" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'max_abs_tracking_error_deg'\nmax = 1\n")
    assert "did you mean joints.<joint>.max_abs_tracking_error_deg?" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'zmp_x_m'\n")
    assert "criteria[0]: needs min, max (or both) or equals" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'zmp_x_m'\nmin = 1\nmax = 0\n")
    assert "criteria[0]: min 1 is above max 0" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'zmp_x_m'\nmax = 1\n"
                "[[criteria]]\nname = 'x'\nsignal = 'air_used_kg'\nmax = 1\n")
    assert "criteria[1].name: 'x' is used by another criterion" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'scenario'\nequals = 1\n")
    assert "criteria[0].signal: scenario is not a number" in msg
    msg = error("[[criteria]]\nname = 'x'\nsignal = 'zmp_x_m'\nmax = '3 cm'\n")
    assert "criteria[0].max: must be a finite number" in msg


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError, match=r"bad.toml: not valid TOML"):
        load_scenario(bad)
    named = tmp_path / "named.toml"
    named.write_text(BASE + "[gait]\nstep_length_mm = 150\n")
    with pytest.raises(ScenarioError, match=r"named.toml: gait.step_length_mm: wrong unit"):
        load_scenario(named)
    assert "name: 'a b'" in error(base=BASE.replace('"t"', '"a b"'))


def test_split_unit() -> None:
    assert split_unit("duration_ms") == ("duration", "_ms")
    assert split_unit("speed_m_per_s") == ("speed", "_m_per_s")
    assert split_unit("local_ki_mbar_per_count_s") == ("local_ki", "_mbar_per_count_s")
    assert split_unit("mass") == ("mass", None)
    assert split_unit("_s") == ("_s", None)


def test_every_fault_kind_has_a_shipped_or_tested_example() -> None:
    shipped = {type(f).kind for p in SHIPPED for f in load_scenario(p).faults}
    assert shipped == set(FAULTS)


@settings(max_examples=40, deadline=None)
@given(st.floats(-10, 700, allow_nan=False))
def test_property_at_s_accepted_iff_in_range(at_s: float) -> None:
    text = f"[[faults]]\nkind = 'unit_reset'\nat_s = {at_s!r}\nunit = 'stance_hip'\n"
    if 0 <= at_s <= 600:
        assert load(text).faults[0].at_ns == round(at_s * 1e9)
    else:
        assert "faults[0].at_s" in error(text)


@settings(max_examples=30, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True))
def test_property_any_number_is_accepted_or_a_scenario_error(value: float) -> None:
    text = f"[plant]\nvalve_delay_ms = {'nan' if math.isnan(value) else repr(value)}\n"
    try:
        s = load(text)
    except ScenarioError as exc:
        assert "plant.valve_delay_ms" in str(exc)
    else:
        assert 0 <= s.plant.valve_delay_ns <= 100_000_000


# --- pm_bar: a number, a table per joint, or "auto" -------------------------------------------
def test_pm_bar_auto_is_chosen_by_the_planner_at_load() -> None:
    s = load('[gait]\npm_bar = "auto"\n')
    assert s.pm_auto == (True,) * 6
    assert all(1e3 <= p <= 3.5e5 for p in s.pm_pa) and s.pm_pa != (2.0e5,) * 6
    assert s.plan_request() == (None,) * 6
    assert load("[gait]\npm_bar = 2.0\n").pm_auto == (False,) * 6


def test_pm_bar_table_may_leave_joints_to_the_planner() -> None:
    s = load("""
[gait.pm_bar]
stance_ankle = 2.0
stance_knee = "auto"
stance_hip = 2.0
swing_hip = 2.0
swing_knee = "auto"
swing_ankle = 2.0
""")
    assert s.pm_auto == (False, True, False, False, True, False)
    assert s.pm_pa[0] == 2.0e5 and s.pm_pa[1] != 2.0e5 and s.pm_pa[4] != 2.0e5
    assert s.plan_request()[:2] == (2.0e5, None)


@pytest.mark.parametrize(("extra", "says"), [
    ('[gait]\npm_bar = "fast"\n', "gait.pm_bar: 'fast' is not a pressure"),
    ("[gait]\npm_bar = 4.0\n", "gait.pm_bar: 4 is out of range"),
    ('[gait.pm_bar]\nstance_ankle = "auto"\n', "gait.pm_bar.stance_knee: missing"),
])
def test_bad_pm_bar_is_a_clear_error(extra: str, says: str) -> None:
    assert says in error(extra)


def test_joint_geometry_is_selectable() -> None:
    s = load('[plant]\njoint_geometry = "fig4_line"\n')
    assert s.plant.joint_geometry == "fig4_line"
    assert s.plant_params().joint_geometry_name() == "fig4_line"
    assert s.estimated_params().joint_geometry_name() == "fig4_line"
    assert load().plant_params().joint_geometry_name() == "gait_band"
    assert "plant.joint_geometry: 'fig4' is not one of" in error(
        '[plant]\njoint_geometry = "fig4"\n')


def test_planner_refusals_become_the_key_that_helps() -> None:
    s = load()
    for parameter, key in ((PM_PARAMETER, "gait.pm_bar"),
                           (PAYLOAD_PARAMETER, "plant.upper_body_mass_kg"),
                           ("step_length_m", "gait.step_length_m")):
        exc = GaitInfeasibleError("stance_knee needs more", joint="stance_knee",
                                  parameter=parameter)
        assert infeasible_key(exc) == key
        assert str(s.gait_error(exc)) == f"t.toml: {key}: stance_knee needs more"


def test_host_latency_is_microseconds_shorter_than_a_period() -> None:
    assert load().host_latency_ns == HOST_LATENCY_NS
    s = load("[host]\nlatency_us = 312.5\n")
    assert s.host_latency_ns == 312_500
    assert spec_from_scenario(s).host_latency_ns == 312_500
    assert load("[host]\nlatency_us = 0\n").host_latency_ns == 0
    msg = error("[host]\nlatency_us = 500\n")
    assert "host.latency_us: 500 is out of range; allowed: >= 0 and < 500 microseconds" in msg
    assert "host.latency_us: -1 is out of range" in error("[host]\nlatency_us = -1\n")
    assert "host.latency_us: must be a number of microseconds" in error(
        "[host]\nlatency_us = 'soon'\n")
    assert "host.latency_ms: wrong unit (milliseconds): this key is latency_us" in error(
        "[host]\nlatency_ms = 0.1\n")
