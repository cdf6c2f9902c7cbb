"""Lucy in 3D and the live view: the MCAP's /scene validates against Foxglove's schemas, a
client speaking Foxglove's WebSocket protocol receives the run log's channels live, and the
shipped layout plots paths the log has."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import threading
import time
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import jsonschema
import numpy as np
import pytest
import websockets
from mcap.reader import make_reader

from hil_tests.layout import LAYOUT_PATH, layout_json, plotted_paths
from hil_tests.live import SERVE_ROW_PERIOD_NS, LiveView
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.results import bench_result, fault_events
from hil_tests.runner import RunResult, build_bench, run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.scene import (
    FORCE_M_PER_N,
    SCENE_PERIOD_NS,
    SCENE_SCHEMA_NAME,
    SCENE_TOPIC,
    SCENE_UPDATE_SCHEMA,
    RobotScene,
)
from hil_tests.testbench import Testbench
from plant.mechanics import Mechanics
from plant.params import BodyParams

#: On the wall clock: run alone, after the parallel part of `./dev test` (pyproject).
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_single_support.toml"
AIR = SCENARIOS / "air_walk.toml"
#: Foxglove's WebSocket subprotocol (foxglove-sdk's server speaks it).
SUBPROTOCOL = "foxglove.sdk.v1"
LIVE_S = 0.1


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    return run_scenario(load_scenario(PAPER), tmp_path_factory.mktemp("paper"), plots=False)


def _mcap(result: RunResult) -> dict[str, list[tuple[int, bytes]]]:
    """topic -> [(log_time, data)] of a run's MCAP, and its schemas by topic."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(result.files[0].parent / "run.mcap", "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((msg.log_time, msg.data))
    return out


def _schemas(result: RunResult) -> dict[str, tuple[str, dict[str, Any]]]:
    with open(result.files[0].parent / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {ch.topic: (summary.schemas[ch.schema_id].name,
                       json.loads(summary.schemas[ch.schema_id].data))
            for ch in summary.channels.values()}


# --- the scene against Foxglove's own message classes --------------------------------------
_CLASSES: dict[str, Any] = {
    "entities": fm.SceneEntity, "deletions": fm.SceneEntityDeletion,
    "timestamp": fm.Timestamp, "lifetime": fm.Duration, "metadata": fm.KeyValuePair,
    "arrows": fm.ArrowPrimitive, "cubes": fm.CubePrimitive, "spheres": fm.SpherePrimitive,
    "cylinders": fm.CylinderPrimitive, "lines": fm.LinePrimitive,
    "triangles": fm.TriangleListPrimitive, "texts": fm.TextPrimitive,
    "models": fm.ModelPrimitive, "pose": fm.Pose, "position": fm.Vector3,
    "orientation": fm.Quaternion, "size": fm.Vector3, "color": fm.Color, "colors": fm.Color,
    "points": fm.Point3}
_LINE_TYPES = {t.value: t for t in (fm.LinePrimitiveLineType.LineStrip,
                                    fm.LinePrimitiveLineType.LineLoop,
                                    fm.LinePrimitiveLineType.LineList)}


def foxglove_message(cls: Any, data: dict[str, Any], parent: str = "") -> Any:
    """``data`` (JSON) as foxglove-sdk's generated class of the official schema: an unknown
    field or a value of the wrong type raises (TypeError)."""
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if parent == "lines" and key == "type":
            kwargs[key] = _LINE_TYPES[value]
        elif isinstance(value, list):
            kwargs[key] = [foxglove_message(_CLASSES[key], v, key) if isinstance(v, dict)
                           else v for v in value]
        elif isinstance(value, dict):
            kwargs[key] = foxglove_message(_CLASSES[key], value, key)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def test_the_checker_refuses_what_foxglove_would() -> None:
    for bad in ({"entities": [{"bogus": 1}]}, {"entities": [{"frame_id": 3}]},
                {"entities": [{"cubes": [{"size": {"x": "wide"}}]}]}):
        with pytest.raises(TypeError):
            foxglove_message(fm.SceneUpdate, bad)


def test_the_scene_validates_against_foxglove_schemas(paper: RunResult) -> None:
    scenes = _mcap(paper)[SCENE_TOPIC]
    name, schema = _schemas(paper)[SCENE_TOPIC]
    assert name == SCENE_SCHEMA_NAME == "foxglove.SceneUpdate"  # what the 3D panel reads
    assert schema == SCENE_UPDATE_SCHEMA
    jsonschema.Draft202012Validator.check_schema(schema)
    t_end = int(paper.arrays["t_ns"][-1])
    assert [t for t, _ in scenes] == list(range(0, t_end + 1, SCENE_PERIOD_NS))
    for t_ns, data in scenes:
        message = json.loads(data)
        jsonschema.validate(message, schema)
        encoded = foxglove_message(fm.SceneUpdate, message).encode()  # the official schema
        assert len(encoded) > 500
        ids = [e["id"] for e in message["entities"]]
        assert ids == ["robot", "desired", "ground"]
        assert all(e["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}
                   for e in message["entities"])


def _scene_at(paper: RunResult, k: int) -> tuple[int, dict[str, Any]]:
    t_ns, data = _mcap(paper)[SCENE_TOPIC][k]
    return t_ns, json.loads(data)


def _rotate_y(v: tuple[float, float, float], q: dict[str, float]) -> np.ndarray:
    """``v`` turned by the quaternion ``q`` (about y only: what the scene writes)."""
    assert q["x"] == q["z"] == 0.0
    b = 2 * math.atan2(q["y"], q["w"])
    x, y, z = v
    return np.array([x * math.cos(b) + z * math.sin(b), y, -x * math.sin(b) + z * math.cos(b)])


def test_the_scene_is_the_recorded_robot(paper: RunResult) -> None:
    body = BodyParams()
    mech = Mechanics(body, "single_support")
    scene = RobotScene(body, "single_support")
    arrays = paper.arrays
    for k in (0, 29, 58):
        t_ns, message = _scene_at(paper, k)
        r = int(np.searchsorted(arrays["t_ns"], t_ns))
        q = mech.absolute_from_joint_angles(arrays["q_rad"][r])
        joints = mech.joint_positions(q)
        robot = message["entities"][0]
        # each link box spans its two joints: both ends, +-half its length along its z axis
        for cube, (a, b) in zip(robot["cubes"][:4], ((0, 1), (1, 2), (3, 4), (4, 5)),
                                strict=True):
            centre = np.array([cube["pose"]["position"][c] for c in "xyz"])
            half = _rotate_y((0.0, 0.0, cube["size"]["z"] / 2), cube["pose"]["orientation"])
            for end, j in ((centre - half, a), (centre + half, b)):
                assert end[0] == pytest.approx(joints[j][0], abs=2e-6)
                assert end[2] == pytest.approx(joints[j][1] + scene.z0, abs=2e-6)
        # the stance sole is on the ground, the ZMP on it, the force holds Lucy up
        ground = message["entities"][-1]
        zmp = ground["spheres"][0]["pose"]["position"]
        assert (zmp["x"], zmp["z"]) == (pytest.approx(arrays["zmp_x_m"][r], abs=1e-6), 0.0)
        arrow = ground["arrows"][0]
        force_n = (arrow["shaft_length"] + arrow["head_length"]) / FORCE_M_PER_N
        weight_n = (mech.total_mass_kg + mech.stance_foot_mass_kg) * body.gravity_mps2
        assert force_n == pytest.approx(weight_n, rel=0.25)  # accelerations move it
        up = _rotate_y((1.0, 0.0, 0.0), arrow["pose"]["orientation"])
        assert up[2] > 0.9  # mostly upward
    stance_foot = _scene_at(paper, 0)[1]["entities"][0]["cubes"][5]
    bottom = stance_foot["pose"]["position"]["z"] - stance_foot["size"]["z"] / 2
    assert bottom == pytest.approx(0.0, abs=1e-6)


def test_the_scene_is_the_same_in_chunks(paper: RunResult) -> None:
    arrays = paper.arrays
    t = arrays["t_ns"].tolist()
    cols = {k: arrays[k] for k in ("q_rad", "qd_rad_s", "zmp_x_m", "q_des_rad")}
    whole = RobotScene(BodyParams(), "single_support").rows(t, cols)
    chunked = RobotScene(BodyParams(), "single_support")
    parts = []
    for a in range(0, len(t), 37):
        part = chunked.rows(t[a:a + 37], {k: v[a:a + 37] for k, v in cols.items()})
        parts += [(r + a, tt, m) for r, tt, m in part]
    assert parts == whole


def test_suspended_runs_draw_both_legs_in_the_air(tmp_path: Path) -> None:
    result = run_scenario(load_scenario(AIR, duration_s=0.05), tmp_path, plots=False)
    _t, message = _scene_at(result, 1)
    jsonschema.validate(message, SCENE_UPDATE_SCHEMA)
    foxglove_message(fm.SceneUpdate, message).encode()
    ground = message["entities"][-1]
    assert ground["arrows"] == [] and ground["spheres"] == []  # no contact
    feet = message["entities"][0]["cubes"][5:]
    assert all(f["pose"]["position"]["z"] > 0.0 for f in feet)


# --- live: a Foxglove WebSocket client on loopback ---------------------------------------------
class _Client:
    """A Foxglove WebSocket client (its protocol, on loopback): subscribes to every
    advertised channel and keeps what arrives."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.channels: dict[int, dict[str, Any]] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self.times: list[int] = []
        self.server_info: dict[str, Any] = {}
        self.subscribed = threading.Event()
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="foxglove client")

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by the test
            self.error = exc
            self.subscribed.set()

    async def _main(self) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{self.port}",
                                      subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
            assert ws.subprotocol == SUBPROTOCOL
            self.server_info = json.loads(await ws.recv())
            while not self.done.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except websockets.ConnectionClosedOK:  # the server stopped
                    return
                except TimeoutError:
                    if self.channels and not self.subscribed.is_set():
                        subs = [{"id": cid, "channelId": cid} for cid in self.channels]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        self.subscribed.set()
                    continue
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        self.channels.update({c["id"]: c for c in op["channels"]})
                elif frame[0] == 1:  # message data: subscription id, log time, payload
                    sub, t_ns = struct.unpack_from("<IQ", frame, 1)
                    topic = self.channels[sub]["topic"]
                    self.messages.setdefault(topic, []).append((t_ns, bytes(frame[13:])))
                elif frame[0] == 2:  # time
                    self.times.append(struct.unpack_from("<Q", frame, 1)[0])


def _wait(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _bench() -> Testbench:
    bench = build_bench(load_scenario(PAPER, duration_s=LIVE_S))
    bench.link_loss(at_s=0.04, duration_s=0.02)
    return bench


def test_a_foxglove_client_receives_the_channels_live(tmp_path: Path) -> None:
    bench = _bench()
    scenario = bench.scenario
    assert scenario is not None
    live = LiveView(scenario.joint_names, bench.spec.plant.body, bench.spec.configuration,
                    port=0, events=lambda: fault_events(bench.events, bench.faults))
    client = _Client(live.port)
    client.thread.start()
    try:
        client.subscribed.wait(10.0)
        assert client.error is None, client.error
        _wait(lambda: all(ch.has_sinks() for ch in live._sink.channels))
        assert bench.recording is not None
        bench.recording.taps.append(live.paced_tap)
        start = time.monotonic()
        bench.run()
        wall = time.monotonic() - start
        live.close()
        _wait(lambda: any(t >= int(LIVE_S * 1e9) - 10**7 for t, _ in
                          client.messages.get("/plant", [])))
    finally:
        client.done.set()
        client.thread.join(10.0)
        bench.close()
    assert client.error is None, client.error
    result = bench_result(bench, tmp_path, plots=False)
    logged = _mcap(result)
    schemas = _schemas(result)
    # every channel of the log is advertised, with the log's schema, and arrives
    advertised = {c["topic"]: c for c in client.channels.values()}
    assert set(advertised) == set(logged) == set(schemas)
    for topic, channel in advertised.items():
        assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
        assert (channel["schemaName"], json.loads(channel["schema"])) == schemas[topic]
    assert set(client.messages) == set(logged)
    for topic, got in client.messages.items():
        assert set(got) <= set(logged[topic]), topic  # the very messages of run.mcap
    assert len(client.messages["/plant"]) == len(logged["/plant"])  # nothing dropped
    events = [json.loads(d) for _, d in client.messages["/events"]]
    assert {"kind": "fault", "source": "link_loss", "detail": {"text": "link lost for 20 ms"}} \
        in events
    # paced by virtual time: never ahead of the wall clock; the time follows the rows
    assert wall >= LIVE_S * 0.95
    assert client.times == sorted(client.times) and client.times[-1] == logged["/plant"][-1][0]
    # and it changed nothing the run records
    with _bench() as alone:
        alone.run()
    assert bench_result(alone, tmp_path / "alone", plots=False).summary["log_sha256"] == \
        result.summary["log_sha256"]


def test_serve_streams_live_on_the_wall_clock(tmp_path: Path) -> None:
    from hil_tests.serve import ServedRobot

    scenario = load_scenario(PAPER)
    robot = ServedRobot(scenario, "serial://pty")
    live = LiveView(scenario.joint_names, robot.spec.plant.body, robot.spec.configuration,
                    groups=("units", "plant"), port=0, row_period_ns=SERVE_ROW_PERIOD_NS)
    client = _Client(live.port)
    client.thread.start()
    try:
        client.subscribed.wait(10.0)
        _wait(lambda: all(ch.has_sinks() for ch in live._sink.channels))
        robot.recording.taps.append(live.queued_tap)
        report = robot.serve(0.3, out_dir=tmp_path)
        live.close()
        _wait(lambda: len(client.messages.get("/plant", [])) >=
              report.virtual_ns // SERVE_ROW_PERIOD_NS)
    finally:
        client.done.set()
        client.thread.join(10.0)
    assert client.error is None, client.error
    topics = {c["topic"] for c in client.channels.values()}
    assert "/host" not in topics and {"/plant", "/units/sensor", SCENE_TOPIC} <= topics
    assert len(client.messages[SCENE_TOPIC]) >= 20  # every 10 ms of 0.3 s
    times = [t for t, _ in client.messages["/plant"]]
    assert all(t % SERVE_ROW_PERIOD_NS == 0 for t in times)  # 100 rows a second
    for _t, data in client.messages[SCENE_TOPIC]:
        foxglove_message(fm.SceneUpdate, json.loads(data))


def test_live_refuses_a_bad_port() -> None:
    from lucy_hil.errors import ParameterError

    with pytest.raises(ParameterError, match="0..65535"):
        LiveView(("a", "b", "c", "d", "e", "f"), BodyParams(), "single_support", port=70000)


# --- the shipped layout ----------------------------------------------------------------------
def test_the_shipped_layout_is_what_the_sdk_builds() -> None:
    assert LAYOUT_PATH.read_text() == layout_json()


def _resolve(schema: dict[str, Any], fields: list[str]) -> dict[str, Any]:
    for f in fields:
        schema = schema["properties"][f]
    return schema


def test_every_plotted_path_is_in_the_log(paper: RunResult, tmp_path: Path) -> None:
    air = run_scenario(load_scenario(AIR, duration_s=0.02), tmp_path, plots=False)
    runs = [_schemas(paper), _schemas(air)]  # single support's tab, the suspended one's
    paths = plotted_paths(LAYOUT_PATH.read_text())
    assert len(paths) >= 20
    for path in paths:
        leaves = []
        for schemas in runs:
            topic = next((t for t in sorted(schemas, key=len, reverse=True)
                          if path.startswith(t + ".")), "")
            try:
                leaves.append(_resolve(schemas[topic][1], path[len(topic) + 1:].split(".")))
            except (KeyError, TypeError):
                continue  # not in this configuration's log
        assert leaves, f"{path} is in no run's log"
        for leaf in leaves:
            assert "number" in leaf["type"] or leaf["type"] == "integer", path
    layout = json.loads(LAYOUT_PATH.read_text())
    text = json.dumps(layout)
    assert '"/scene"' in text and '"panelType": "ThreeDee"' in text and '"/log"' in text


def test_the_scene_is_one_more_channel_and_changes_nothing_else(paper: RunResult,
                                                                 tmp_path: Path) -> None:
    from hil_tests.runlog import write_run_log

    assert paper.summary["faults"] == []  # the run log's events are the recorder's
    plain = tmp_path / "plain.mcap"
    write_run_log(plain, paper.arrays, paper.recorder.joint_names,
                  events=paper.recorder.events,
                  metadata={"scenario": "paper_single_support", "seed": "1"})
    with open(plain, "rb") as f:
        without = [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]
    with_scene = [(t, lt, d) for t, msgs in _mcap(paper).items() for lt, d in msgs]
    assert SCENE_TOPIC not in {t for t, _, _ in without}
    assert sorted(without) == sorted(x for x in with_scene if x[0] != SCENE_TOPIC)


def test_cli_run_live_waits_for_a_client_and_streams(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    from hil_tests.cli import main

    with socket.socket() as probe:  # a free loopback port for the server
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    class _Retrying(_Client):
        async def _main(self) -> None:
            for _ in range(200):  # until the run's server is up
                try:
                    await _Client._main(self)
                    return
                except OSError:
                    await asyncio.sleep(0.05)

    client = _Retrying(port)
    client.thread.start()
    try:
        code = main(["run", "paper_single_support", "--duration", "0.05", "--no-plots",
                     "--out", str(tmp_path), "--live", str(port)])
    finally:
        client.done.set()
        client.thread.join(10.0)
    out = capsys.readouterr().out
    assert code == 1 and f"live view on ws://127.0.0.1:{port}" in out
    assert "no client came" not in out  # it waited for this one
    assert client.error is None, client.error
    assert len(client.messages["/plant"]) == 101  # every row of 50 ms, from the first
