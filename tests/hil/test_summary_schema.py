"""summary.json's JSON Schema and version, and the terminal's lines for globs and faults."""

from __future__ import annotations

import copy
import json
from typing import Any

import jsonschema
import pytest

from hil_tests.summary import (
    JSON_SCHEMA_PATH,
    SCHEMA_VERSION,
    Criterion,
    format_summary,
    json_schema,
)
from hil_tests.summary import json_schema_text as schema_text
from tests.hil.test_summary import SS, Info, summary


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(JSON_SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_shipped_schema_is_the_generated_one() -> None:
    assert JSON_SCHEMA_PATH.read_text() == schema_text()
    assert json_schema()["properties"]["schema_version"] == {"const": SCHEMA_VERSION}


@pytest.mark.parametrize("configuration", ["single_support", "suspended"])
def test_summaries_validate(validator: jsonschema.Draft202012Validator,
                            configuration: str) -> None:
    s = summary(info=Info(configuration=configuration))
    assert next(iter(s)) == "schema_version" and s["schema_version"] == SCHEMA_VERSION
    validator.validate(json.loads(json.dumps(s)))


def _broken(s: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(s)
    *parents, last = path.split(".")
    node = out
    for key in parents:
        node = node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return out


@pytest.mark.parametrize(("path", "value"), [
    ("schema_version", 2),
    ("seed", "seven"),
    ("zmp_x_m.min", "low"),
    ("joints.stance_knee.pressure_bar.side", {"min": 0, "max": 1}),  # no such key
    ("joints.left_elbow", {}),  # no such joint
    ("units.sensor.cpu_load", KeyError),
    ("link.frames_sent", KeyError),
    ("criteria", [{"name": "x"}]),
    ("faults", [{"t_s": 0.1, "kind": "note", "source": ""}]),
])
def test_what_the_schema_refuses(validator: jsonschema.Draft202012Validator, path: str,
                                 value: Any) -> None:
    s = json.loads(json.dumps(summary()))
    validator.validate(s)
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(_broken(s, path, value))


def test_a_shipped_run_validates(validator: jsonschema.Draft202012Validator) -> None:
    from hil_tests.pytest_plugin import SCENARIOS
    from hil_tests.runner import run_scenario
    from hil_tests.scenario import load_scenario

    result = run_scenario(load_scenario(SCENARIOS / "fault_link_loss_50ms.toml",
                                        duration_s=0.3), None, plots=False)
    validator.validate(json.loads(json.dumps(result.summary)))
    assert result.summary["faults"][0]["source"] == "link_loss"
    assert "0.2000 s link_loss: link lost for 50 ms" in format_summary(result.summary)


def test_a_glob_criterion_lists_every_failing_member() -> None:
    info = Info(criteria=(Criterion("tracking", "joints.*.max_abs_tracking_error_deg",
                                    max=1e-9),
                          Criterion("loose", "joints.*.max_abs_tracking_error_deg", max=90)))
    s = summary(info=info)
    failing = [v for v in s["criteria"] if v["name"] == "tracking" and not v["passed"]]
    assert len(failing) == len(SS) > 1
    lines = [line for line in format_summary(s).splitlines() if "  tracking  " in line]
    assert len(lines) == len(SS)
    for i, (line, joint) in enumerate(zip(lines, SS, strict=True), 1):
        assert line.startswith("FAIL")
        assert f"joints.{joint}.max_abs_tracking_error_deg" in line
        assert f"[{i}/{len(SS)} failing of {len(SS)}]" in line
    assert sum("  loose  " in line for line in format_summary(s).splitlines()) == 1
