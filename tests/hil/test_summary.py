"""summary.json: the figures from synthetic arrays, the schema, criteria by key path."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_tests.recorder import TIME_COLUMN, RunEvent, unit_names
from hil_tests.scenario import load_scenario, shipped_scenarios
from hil_tests.spec import JOINT_NAMES
from hil_tests.summary import (
    ANY,
    JOINT,
    LINK_KEYS,
    SUMMARY_SCHEMA,
    UNIT,
    Criterion,
    ScenarioInfo,
    build_summary,
    check_signal_path,
    evaluate_criteria,
    format_summary,
    lookup,
    summary_json,
    write_summary,
)
from host_pc.walking_control import WalkStats
from lucy_hil.errors import ParameterError
from tests.hil.test_recorder import PERIOD_NS, synthetic_recorder

SS = JOINT_NAMES["single_support"]


@dataclass(frozen=True)
class Info:
    """Stands in for a Scenario (the summary needs only these)."""

    name: str = "synthetic"
    configuration: str = "single_support"
    seed: int = 7
    criteria: tuple[Criterion, ...] = ()
    pm_pa: tuple[float, ...] = (2.0e5, 1.7e5, 1.8e5, 1.8e5, 1.8e5, 2.0e5)
    pm_auto: tuple[bool, ...] = (False, True, True, True, True, False)
    #: the synthetic runs last 0.2 s (400 periods)
    planned_single_support_time_s: float | None = 0.2
    step_time_s: float = 0.1

    @property
    def joint_names(self) -> tuple[str, ...]:
        return JOINT_NAMES[self.configuration]


LINK = {"frames_sent": 400, "frames_received": 398, "crc_errors": 2, "sequence_gaps": 1,
        "stale_periods": 2, "deadline_misses": 0, "naks": 0}


def units(configuration: str = "single_support") -> dict[str, dict[str, Any]]:
    return {u: {"cpu_load": 0.42, "overruns": 0, "resets": 0}
            for u in unit_names(JOINT_NAMES[configuration])}


def summary(n: int = 400, info: ScenarioInfo | None = None, **kwargs: Any) -> dict[str, Any]:
    info = info or Info()
    rec = synthetic_recorder(n, info.configuration, safe_window=kwargs.pop("safe_window", None))
    arrays = kwargs.pop("arrays", None) or rec.as_arrays()
    return build_summary(arrays, info, sim_time_ns=n * PERIOD_NS, wall_time_s=0.5,
                         link_stats=kwargs.pop("link", LINK),
                         unit_stats=kwargs.pop("unit_stats", units(info.configuration)),
                         log_sha256="ab" * 32, events=rec.events, **kwargs)


# --- the schema -------------------------------------------------------------------------------
ISSUE_6_KEYS = {"scenario", "seed", "passed", "sim_time_s", "wall_time_s", "real_time_factor",
                "single_support_time_s", "zmp_x_m", "air_used_kg", "joints", "link", "units",
                "log_sha256", "criteria"}


def _check_against_schema(value: Any, schema: Any, path: str) -> None:
    if schema == ANY:
        return
    if isinstance(schema, dict):
        assert isinstance(value, dict), path
        for key, sub in value.items():
            spec = schema.get(key)
            if spec is None:
                spec = next((schema[p] for p in (JOINT, UNIT) if p in schema), None)
            if spec is None:
                spec = schema.get(ANY)
            assert spec is not None, f"{path}.{key} is not in SUMMARY_SCHEMA"
            _check_against_schema(sub, spec, f"{path}.{key}")
        for key in schema:
            if key not in (JOINT, UNIT, ANY):
                assert key in value or path.startswith("summary.units.sensor"), f"{path}.{key}"
        return
    kinds: dict[str, type | tuple[type, ...]] = {
        "string": str, "integer": int, "number": (int, float), "boolean": bool, "array": list}
    assert value is None or isinstance(value, kinds[schema]), f"{path}: {value!r} is no {schema}"


def test_summary_follows_the_schema_and_the_issue() -> None:
    s = summary()
    assert set(s) >= ISSUE_6_KEYS
    assert list(s) == list(SUMMARY_SCHEMA)  # the documented order
    _check_against_schema(s, SUMMARY_SCHEMA, "summary")
    assert list(s["joints"]) == list(SS) and list(s["units"]) == list(unit_names(SS))
    for j in s["joints"].values():
        assert set(j) >= {"max_abs_tracking_error_deg", "torque_nm", "pressure_bar",
                          "valve_switches"}
        assert set(j["pressure_bar"]) == {"front", "rear"}
    assert set(s["link"]) >= set(LINK_KEYS)
    for u in s["units"].values():
        assert set(u) >= {"cpu_load", "overruns", "safe_state_entries"}


def test_summary_is_strict_json() -> None:
    s = summary(info=Info(configuration="suspended"))
    text = summary_json(s)
    assert "NaN" not in text
    back = json.loads(text)
    assert back["zmp_x_m"] == {"min": None, "max": None}  # no ZMP when suspended
    assert back["single_support_time_s"] == 0.0
    assert back["zmp_within_foot"] is None and back["zmp_edge_margin_m"] is None
    assert back["phase_as_planned"] is None
    assert back["steps"] == pytest.approx(2.0)  # 0.2 s of 0.1 s steps
    assert back == s


# --- the figures ------------------------------------------------------------------------------
def test_figures_from_the_arrays() -> None:
    rec = synthetic_recorder(400)
    a = rec.as_arrays()
    s = summary(arrays=a)
    assert s["scenario"] == "synthetic" and s["seed"] == 7
    assert s["sim_time_s"] == pytest.approx(0.2)
    assert s["real_time_factor"] == pytest.approx(0.4)
    err = np.degrees(np.abs(a["q_rad"] - a["q_des_rad"])).max(axis=0)
    for k, name in enumerate(SS):
        j = s["joints"][name]
        assert j["max_abs_tracking_error_deg"] == pytest.approx(err[k])
        assert j["torque_nm"] == {"min": pytest.approx(a["tau_nm"][:, k].min()),
                                  "max": pytest.approx(a["tau_nm"][:, k].max())}
    # knee: the front muscle is muscle 2 (index 3), the rear muscle 1 (index 2)
    knee = s["joints"]["stance_knee"]["pressure_bar"]
    assert knee["front"]["max"] == pytest.approx(a["p_pa"][:, 3].max() / 1e5)
    assert knee["rear"]["min"] == pytest.approx(a["p_pa"][:, 2].min() / 1e5)
    ankle = s["joints"]["stance_ankle"]["pressure_bar"]
    assert ankle["front"]["max"] == pytest.approx(a["p_pa"][:, 0].max() / 1e5)
    assert s["air_used_kg"] == pytest.approx(a["air_drawn_kg"][-1] - a["air_drawn_kg"][0])
    zmp = a["zmp_x_m"]
    assert s["zmp_x_m"] == {"min": pytest.approx(zmp.min()), "max": pytest.approx(zmp.max())}
    assert s["single_support_time_s"] == pytest.approx(0.2)
    assert s["zmp_within_foot"] is True and s["phase_as_planned"] is True
    assert s["zmp_edge_margin_m"] == pytest.approx(min(zmp.min() + 0.10, 0.20 - zmp.max()))
    # air: one single-support phase is one step; per joint from the joint signal
    assert s["steps"] == 1.0 and s["air_used_per_step_kg"] == s["air_used_kg"]
    joint_air = a["air_drawn_joint_kg"][-1] - a["air_drawn_joint_kg"][0]
    for k, name in enumerate(SS):
        j = s["joints"][name]
        assert j["air_used_kg"] == pytest.approx(joint_air[k])
        assert j["air_used_per_step_kg"] == j["air_used_kg"]
        assert j["pm_bar"] == pytest.approx(Info.pm_pa[k] / 1e5)
        assert j["pm_auto"] is Info.pm_auto[k]
    assert sum(j["air_used_kg"] for j in s["joints"].values()) == pytest.approx(
        s["air_used_kg"])
    assert s["link"]["naks"] == 0 and s["link"]["crc_errors"] == 2
    assert s["units"]["sensor"]["resets"] == 0 and s["units"]["stance_knee"]["cpu_load"] == 0.42
    assert s["faults"] == [{"t_s": 0.05, "kind": "fault", "source": "link",
                            "fault": "link_loss", "duration_s": 0.05}]
    assert s["log_sha256"] == "ab" * 32 and s["passed"] is True  # no criteria


def test_valve_switches_count_individual_valves() -> None:
    a = synthetic_recorder(20).as_arrays()
    a["valves"][:] = 0
    a["valves"][5:10, 2] = 1  # stance knee muscle 1: one inlet opens and closes: 2 toggles
    a["valves"][12:14, 3] = -4  # muscle 2: four outlets open: 4
    a["valves"][14:16, 3] = 2  # then they close and two inlets open: 4 + 2; then closed: 2
    s = summary(20, arrays=a)
    knee = s["joints"]["stance_knee"]
    assert knee["valve_switches"] == 2 + 4 + 6 + 2
    assert knee["max_inlets_open"] == 2 and knee["max_outlets_open"] == 4
    assert s["joints"]["stance_ankle"]["valve_switches"] == 0


def test_safe_state_figures() -> None:
    s = summary(safe_window=(100, 140))
    for name in SS:
        u = s["units"][name]
        assert u["safe_state_entries"] == 1 and u["safe_at_end"] is False
        assert u["safe_time_s"] == pytest.approx(40 * PERIOD_NS * 1e-9)
        assert u["flags_seen"]["safe"] is True and u["flags_at_end"]["safe"] is False
        assert u["flags_seen"]["enabled"] is True and u["flags_seen"]["reset"] is False
    assert s["units"]["sensor"]["safe_state_entries"] == 0
    assert "sensor_fault_front" not in s["units"]["sensor"]["flags_seen"]
    assert s["safe_state_entries"] == 6


def test_sensor_fault_bits_read_front_and_rear() -> None:
    a = synthetic_recorder(10).as_arrays()
    a["unit_status"][5:, 0] |= 1 << 4  # ankle: sensor 1 = muscle 1 = front
    a["unit_status"][5:, 1] |= 1 << 4  # knee: sensor 1 = muscle 1 = rear
    s = summary(10, arrays=a)
    assert s["units"]["stance_ankle"]["flags_seen"]["sensor_fault_front"] is True
    assert s["units"]["stance_ankle"]["flags_seen"]["sensor_fault_rear"] is False
    assert s["units"]["stance_knee"]["flags_at_end"]["sensor_fault_rear"] is True


def test_single_support_time_ends_when_the_zmp_leaves_the_foot() -> None:
    a = synthetic_recorder(200).as_arrays()
    a["zmp_x_m"][150:] = 0.25  # beyond the toe (0.20 m)
    s = summary(200, arrays=a)
    assert s["single_support_time_s"] == pytest.approx(150 * PERIOD_NS * 1e-9)
    # a stability verdict and a duration, apart
    assert s["zmp_within_foot"] is False and s["zmp_edge_margin_m"] == pytest.approx(-0.05)
    assert s["phase_as_planned"] is False


def test_stability_and_duration_are_separate_verdicts() -> None:
    """A phase planned shorter than another is no fall (the issue's 0.517 s step), and a
    ZMP that stays on the foot in a run cut short is no completed phase."""
    short = summary(200, info=Info(planned_single_support_time_s=200 * PERIOD_NS * 1e-9))
    assert short["zmp_within_foot"] is True and short["phase_as_planned"] is True
    assert short["single_support_time_s"] == pytest.approx(0.1)  # < 0.58, still no fall
    cut = summary(200, info=Info(planned_single_support_time_s=0.58))
    assert cut["zmp_within_foot"] is True and cut["phase_as_planned"] is False


def test_missing_stats_are_refused() -> None:
    with pytest.raises(ParameterError, match="link_stats lacks deadline_misses"):
        summary(link={k: 0 for k in LINK_KEYS if k != "deadline_misses"})
    bad = units()
    del bad["sensor"]["overruns"]
    with pytest.raises(ParameterError, match=r"unit_stats\['sensor'\] lacks overruns"):
        summary(unit_stats=bad)
    with pytest.raises(ParameterError, match="unknown units"):
        summary(unit_stats={**units(), "unit9": {"cpu_load": 0, "overruns": 0}})
    with pytest.raises(ParameterError, match="host stat x must be a number"):
        summary(host_stats={"x": "many"})


def test_extra_and_host_sections() -> None:
    s = summary(host_stats={"cycles": 400, "compute_ns_max": np.int64(1234)},
                extra={"note": "hello", "nested": {"a": [1, 2]}})
    assert s["host"] == {"cycles": 400, "compute_ns_max": 1234}
    assert s["extra"]["nested"] == {"a": [1, 2]}


# --- criteria ---------------------------------------------------------------------------------
def test_criteria_by_key_path_with_globs() -> None:
    info = Info(criteria=(
        Criterion("zmp", "zmp_x_m", min=-0.03, max=0.03),
        Criterion("tracking", "joints.*.max_abs_tracking_error_deg", max=1.0),
        Criterion("pressure", "joints.*.pressure_bar.*", min=0.0, max=3.6),
        Criterion("no_safe", "safe_state_entries", equals=0),
        Criterion("crc", "link.crc_errors", max=0),
        Criterion("flags", "units.stance_*.flags_seen.encoder_fault", equals=False),
    ))
    s = summary(info=info)
    by_name: dict[str, list[dict[str, Any]]] = {}
    for v in s["criteria"]:
        assert set(v) >= {"name", "value", "limit", "passed", "signal"}
        by_name.setdefault(v["name"], []).append(v)
    assert [v["passed"] for v in by_name["zmp"]] == [True]
    assert by_name["zmp"][0]["value"] == s["zmp_x_m"]
    assert by_name["zmp"][0]["limit"] == {"min": -0.03, "max": 0.03}
    assert len(by_name["tracking"]) == 6 and all(v["passed"] for v in by_name["tracking"])
    assert by_name["tracking"][0]["pattern"] == "joints.*.max_abs_tracking_error_deg"
    assert len(by_name["pressure"]) == 12
    assert by_name["no_safe"][0]["passed"] is True
    (crc,) = by_name["crc"]
    assert crc["passed"] is False and crc["value"] == 2 and "2 > max 0" in crc["reason"]
    assert len(by_name["flags"]) == 3 and all(v["passed"] for v in by_name["flags"])
    assert s["passed"] is False


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_shipped_criteria_name_values_a_summary_has(path: Path) -> None:
    scenario = load_scenario(path)
    # the host's own figures: a walk's controller reports its touch-downs (host_pc)
    host = WalkStats().figures() if scenario.configuration == "ground" else None
    s = summary(info=scenario, host_stats=host)  # a Scenario is a ScenarioInfo
    for verdict in s["criteria"]:
        assert verdict.get("reason") != "no such value in the summary", verdict
    assert {v["name"] for v in s["criteria"]} == {c.name for c in scenario.criteria}


def test_criteria_that_cannot_be_judged_fail() -> None:
    s = {"a": 1.0, "b": None, "r": {"min": None, "max": 2.0}, "t": "text"}
    verdicts = evaluate_criteria(s, [Criterion("missing", "nope", max=1),
                                     Criterion("null", "b", max=1),
                                     Criterion("half", "r", max=3),
                                     Criterion("text", "t", equals=1),
                                     Criterion("ok", "a", min=1, max=1)])
    assert [v["passed"] for v in verdicts] == [False, False, False, False, True]
    assert verdicts[0]["reason"] == "no such value in the summary"
    assert "null" in verdicts[1]["reason"]


def test_range_values_must_lie_inside_the_limits() -> None:
    s = {"r": {"min": -0.01, "max": 0.04}}
    assert not evaluate_criteria(s, [Criterion("z", "r", min=-0.03, max=0.03)])[0]["passed"]
    assert evaluate_criteria(s, [Criterion("z", "r", min=-0.03)])[0]["passed"]
    assert evaluate_criteria({"b": True}, [Criterion("b", "b", equals=True)])[0]["passed"]
    assert not evaluate_criteria({"b": True}, [Criterion("b", "b", equals=False)])[0]["passed"]


def test_lookup() -> None:
    s = {"joints": {"a": {"x": 1}, "b": {"x": 2}, "c": {"y": 3}}}
    assert list(lookup(s, "joints.*.x")) == [("joints.a.x", 1), ("joints.b.x", 2)]
    assert list(lookup(s, "joints.[ab].x")) == [("joints.a.x", 1), ("joints.b.x", 2)]
    assert list(lookup(s, "joints.c")) == [("joints.c", {"y": 3})]
    assert list(lookup(s, "joints.d.x")) == []


@pytest.mark.parametrize("path,ok", [
    ("zmp_x_m", True), ("zmp_x_m.min", True), ("joints.stance_knee.pressure_bar.front", True),
    ("joints.*.pressure_bar.*", True), ("units.sensor.cpu_load", True),
    ("units.*.resets", True), ("link.naks", True), ("host.cycles", True),
    ("extra.anything.deep", True), ("joints.left_knee.valve_switches", False),
    ("joints.*", False), ("scenario", False), ("zmp_x_m.mean", False), ("", False),
])
def test_check_signal_path(path: str, ok: bool) -> None:
    assert (check_signal_path(path, SS) is None) is ok


# --- output -----------------------------------------------------------------------------------
def test_format_summary_table() -> None:
    info = Info(criteria=(Criterion("crc", "link.crc_errors", max=0),
                          Criterion("tracking", "joints.*.max_abs_tracking_error_deg", max=90)))
    text = format_summary(summary(info=info))
    assert text.startswith("scenario synthetic (single_support), seed 7: FAILED")
    for name in SS:
        assert name in text
    assert "FAIL  crc" in text and "2 > max 0" in text
    assert re.search(r"PASS  tracking +joints\.\*\.max_abs_tracking_error_deg  all 6 pass", text)
    assert "link: frames sent 400" in text and "0.0500 s link_loss (link): duration_s=0.05" in text


def test_write_summary_is_atomic(tmp_path: Path) -> None:
    s = summary()
    path = tmp_path / "out" / "summary.json"
    write_summary(path, s)
    assert json.loads(path.read_text()) == s
    assert [p.name for p in path.parent.iterdir()] == ["summary.json"]
    bad = dict(s, sim_time_s=float("nan"))
    with pytest.raises(ValueError):
        write_summary(path, bad)  # strict JSON: the old file stays, no temp file is left
    assert json.loads(path.read_text()) == s
    assert [p.name for p in path.parent.iterdir()] == ["summary.json"]


def test_time_column_is_used_for_durations() -> None:
    a = synthetic_recorder(10).as_arrays()
    a[TIME_COLUMN] = a[TIME_COLUMN] * 2  # 1 ms rows
    a["safe"][:] = True
    s = summary(10, arrays=a)
    # each row stands until the next one; the last until sim_time (10 * 0.5 ms < last row)
    assert s["units"]["stance_ankle"]["safe_time_s"] == pytest.approx(9e-3)
    assert isinstance(RunEvent(0, "x").as_dict(), dict)
