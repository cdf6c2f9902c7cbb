"""walk_ground: ten steps and more on the floor, the walking plant behind the whole stack
(issue 15). One in-process run is shared by the module (it takes about a minute)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.results import RunResult
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.summary import JSON_SCHEMA_PATH

WALK = SCENARIOS / "walk_ground.toml"
#: The gait's step (paper §5): 0.15 m in 0.75 s, 0.169 s of it in double support.
STEP_LENGTH_M, STEP_TIME_S, DOUBLE_SUPPORT_S = 0.15, 0.75, 0.16875


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    return run_scenario(load_scenario(WALK), tmp_path_factory.mktemp("walk_ground"))


def test_walk_ground_passes_every_criterion(walk: RunResult) -> None:
    failed = [v for v in walk.summary["criteria"] if not v["passed"]]
    assert walk.passed, failed
    names = {v["name"] for v in walk.summary["criteria"]}
    assert {"no_fall", "steps", "zmp_margin", "tracking", "no_slip", "no_safe_state"} <= names


def test_every_planned_step_lands_with_its_figures(walk: RunResult) -> None:
    """Twelve touch-downs (the first step, ten full ones, the closing one), alternating
    right and left, each detected by the host from the sensor unit's foot forces; the
    full steps' time, length and double support near the plan's (the robot walks the
    gait it was given)."""
    w = walk.summary["walk"]
    steps = w["per_step"]
    assert w["fallen"] is False and w["steps_completed"] == len(steps) == 12
    assert [s["foot"] for s in steps] == ["right", "left"] * 6
    assert walk.summary["host"]["touchdowns_by_force"] == 12
    full = steps[1:-1]
    for s in full:
        assert abs(s["step_time_s"] - STEP_TIME_S) < 0.05, s
        assert abs(s["length_m"] - STEP_LENGTH_M) < 0.015, s
        assert 0.5 * DOUBLE_SUPPORT_S < s["double_support_time_s"] < 2.5 * DOUBLE_SUPPORT_S, s
        assert s["zmp_margin_m"] > 0.02 and s["air_kg"] > 0 and s["peak_impact_force_n"] > 30
    assert abs(steps[-1]["length_m"]) < 0.01  # the closing step lands beside the other foot
    assert w["distance_m"] == pytest.approx(11 * STEP_LENGTH_M, abs=0.1)


def test_the_walk_figures_are_written(walk: RunResult) -> None:
    names = {p.name for p in walk.files}
    for name in ("walk_stick.png", "walk_forces.png", "walk_zmp.png", "fig16_joint_tracking.png",
                 "pm_air.png"):
        assert name in names
    for p in walk.files:
        if p.suffix == ".png":
            assert p.stat().st_size > 10_000, p


def test_the_walk_summary_matches_the_shipped_schema(walk: RunResult) -> None:
    schema = json.loads(JSON_SCHEMA_PATH.read_text())
    jsonschema.validate(walk.summary, schema)
    walk_props = schema["properties"]["walk"]["properties"]
    assert {"per_step", "steps_completed", "zmp_margin_min_m"} <= set(walk_props)


def test_same_walk_and_seed_give_the_same_bytes(tmp_path: Path) -> None:
    """The walk's first two seconds (start, weight shift, first step) twice with the
    seed, once with another: the same log bytes, then different ones."""
    runs = [run_scenario(load_scenario(WALK, duration_s=2.0, seed=seed), tmp_path / str(i),
                         plots=False) for i, seed in enumerate((1, 1, 2))]
    a, b, c = (r.summary["log_sha256"] for r in runs)
    assert a == b != ""
    assert (tmp_path / "0" / "run.mcap").read_bytes() == (tmp_path / "1" / "run.mcap").read_bytes()
    assert c != a


#: Round-off-sized kicks of the hip's forward speed (m/s) at 1.2 s (the first step's swing).
KICKS_M_PER_S = (1e-12, -1e-12)
#: How far a kicked walk's per-step figures may stray from the unkicked one's: measured
#: at most 0.013 m (ZMP margin, any step) and 0.007 s (the full steps' double support)
#: over kicks of +-1e-12, 3e-12 and +-1e-9 m/s (0.005 m and 0.003 s for these two).
MARGIN_SPREAD_M, DOUBLE_SUPPORT_SPREAD_S = 0.02, 0.02


@pytest.mark.slow
def test_the_walk_is_robust_to_round_off(walk: RunResult, tmp_path: Path) -> None:
    """A kick of 1e-12 m/s to the hip's speed (the size of the plant's round-off) must not
    decide the walk: the touch-down detection's instant is itself sensitive (the foot meets
    the floor tangentially), so neither the weight transfer's timing nor the model's root
    may follow it (docs/control.md, "Touch-down from the sensor unit"). Every kicked walk
    passes its criteria, its closing step included, with every step's ZMP margin and double
    support near the unkicked walk's."""
    from plant.walking_integrator import WX_BASE_RATE

    base = walk.summary["walk"]["per_step"]
    for i, kick in enumerate(KICKS_M_PER_S):
        def setup(bench: object, kick: float = kick) -> None:
            def act(_t: int) -> None:
                bench.plant.x[WX_BASE_RATE] += kick  # type: ignore[attr-defined]
            bench.sched.at(bench.t_release_ns + 1_200_000_000, act)  # type: ignore[attr-defined]

        run = run_scenario(load_scenario(WALK), tmp_path / str(i), plots=False, setup=setup)
        assert run.passed, [v for v in run.summary["criteria"] if not v["passed"]]
        steps = run.summary["walk"]["per_step"]
        assert len(steps) == len(base) == 12
        for a, b in zip(steps, base, strict=True):
            assert abs(a["zmp_margin_m"] - b["zmp_margin_m"]) < MARGIN_SPREAD_M, (kick, a, b)
        for a, b in zip(steps[:-1], base[:-1], strict=True):  # the closing one: to the end
            assert abs(a["double_support_time_s"] - b["double_support_time_s"]) \
                < DOUBLE_SUPPORT_SPREAD_S, (kick, a, b)


# --- over a pty against lucy-hil serve (tests/hil/test_serve.py's machinery) -----------------
#: Attempts of the real-time walk (test_serve.py runs the paper's 0.58 s up to 3 times;
#: a walk is 10.6 s and serve's log of it takes tens of seconds to write). Unpinned, a
#: served walk fell in 4 of 24 runs on the development VM (`bench/bench_served_loop.py
#: --scenario walk_ground --repeat 6`, four series, 2026-12-25: 5 of 6 each, whether serve
#: gathered its events or not), so two attempts both fell in some 3 % of test runs, three
#: in some 0.5 %.
WALK_ATTEMPTS = 3


def _served_plant(mcap: Path, t0_s: float, t1_s: float) -> tuple[list[float], list[float]]:
    """serve's recording of the robot between ``t0_s`` and ``t1_s`` (its virtual time):
    the hip's x and the fall flag, per row."""
    from mcap.reader import make_reader
    hip, fallen = [], []
    with open(mcap, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=["/plant"]):
            if t0_s <= message.log_time * 1e-9 < t1_s:
                row = json.loads(message.data)
                hip.append(row["hip_x_m"])
                fallen.append(row["fallen"])
    return hip, fallen


@pytest.mark.realtime
@pytest.mark.slow
def test_walk_ground_passes_over_a_pty_against_serve(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """``lucy-hil serve walk_ground --link serial://pty`` in another process, the host in
    this one on the wall clock: the host judges what it can observe (the encoders'
    tracking, the units' safe states, ten steps and more from the sensor unit's foot
    forces), serve's own recording of the robot says it walked and never fell. The
    real-time run may need another attempt (test_serve.py's rule: skipped when no attempt
    kept real time on this machine; :data:`WALK_ATTEMPTS` of them, each 11 s of walk)."""
    import signal
    import time

    from hil_tests.host_run import HostRunResult
    from tests.hil import test_serve
    from tests.hil.test_serve import (
        RESTAND_WAIT_S,
        SERVE_REALTIME,
        START_TIMEOUT_S,
        _cli,
        _figures,
        _read_until,
        _stop,
        host_attempts,
        kept_real_time,
    )
    # serve writes its log of every session when it stops: ten seconds a session here
    monkeypatch.setattr(test_serve, "STOP_TIMEOUT_S", 240.0)
    serve = _cli("serve", str(WALK), "--link", "serial://pty", "--duration", "200",
                 "--out", str(tmp_path / "serve"), *SERVE_REALTIME)
    attempts: list[HostRunResult] = []
    try:
        _head, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        attempts = host_attempts(url, WALK, tmp_path, WALK_ATTEMPTS)
        time.sleep(RESTAND_WAIT_S)
        _stop(serve, signal.SIGINT)
    finally:
        if serve.poll() is None:
            _stop(serve, signal.SIGKILL)
    report = json.loads((tmp_path / "serve" / "serve.json").read_text())
    sessions = report["sessions"]
    figures = "; ".join(f"attempt {i + 1}: {_figures(a.summary)}"
                        for i, a in enumerate(attempts))
    passing = [i for i, a in enumerate(attempts) if a.passed]
    if not passing:
        if not any(kept_real_time(a.summary, ses)
                   for a, ses in zip(attempts, sessions, strict=False)):
            pytest.skip(f"no host run kept real time in {len(attempts)} attempts: {figures}")
        failed = [v for v in attempts[-1].summary["criteria"] if v["passed"] is False]
        raise AssertionError(f"walk_ground failed over {url}: {failed}; {figures}")
    i = passing[0]
    host = attempts[i].summary
    assert host["walk"]["steps_completed"] >= 10, figures  # from the sensor unit's forces
    assert host["walk"]["fallen"] is None  # the host cannot see the plant ...
    judged = {v["name"]: v["passed"] for v in host["criteria"]}
    assert judged["no_fall"] is None and judged["steps"] is True and judged["tracking"] is True
    hip, fallen = _served_plant(tmp_path / "serve" / "run.mcap", sessions[i]["release_s"],
                                sessions[i]["end_s"])  # ... serve's recording can
    assert max(fallen) == 0.0 and max(hip) - min(hip) > 10 * STEP_LENGTH_M, figures
