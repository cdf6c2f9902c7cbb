"""The run log: MCAP read back with the mcap reader, determinism, atomicity, candump."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader

from hil_tests.recorder import FAULT_EVENT, SIGNALS, TIME_COLUMN, RunEvent, unit_names
from hil_tests.runlog import (
    CandumpWriter,
    RunLogWriter,
    atomic_output,
    format_candump,
    sha256_file,
    write_candump,
    write_run_log,
)
from lucy_hil import __version__
from lucy_hil.errors import ParameterError
from plant.mechanics import JOINT_NAMES
from tests.hil.test_recorder import PERIOD_NS, synthetic_recorder

SS = JOINT_NAMES["single_support"]
N = 120
SERIES = {"/link": [(0, {"frames_sent": 0, "crc_errors": 0}),
                    (50 * PERIOD_NS, {"frames_sent": 50, "crc_errors": 1})]}
META = {"scenario": "synthetic", "seed": "1"}


def write(path: Path, n: int = N, safe_window: tuple[int, int] | None = (40, 60),
          configuration: str = "single_support") -> tuple[str, dict[str, Any], list[RunEvent]]:
    rec = synthetic_recorder(n, configuration, safe_window=safe_window)
    arrays = rec.as_arrays()
    sha = write_run_log(path, arrays, JOINT_NAMES[configuration], events=rec.events,
                        series=SERIES, metadata=META)
    return sha, arrays, rec.events


def read(path: Path) -> list[tuple[str, str, int, int, dict[str, Any]]]:
    """(topic, schema name, log_time, publish_time, payload) of every message, in order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [(c.topic, s.name if s else "", m.log_time, m.publish_time, json.loads(m.data))
                for s, c, m in reader.iter_messages(log_time_order=True)]


def test_topics_counts_and_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    sha, arrays, events = write(path)
    assert sha == sha256_file(path) and len(sha) == 64
    messages = read(path)
    by_topic: dict[str, list[Any]] = {}
    for topic, _schema, log_t, pub_t, payload in messages:
        assert log_t == pub_t
        by_topic.setdefault(topic, []).append((log_t, payload))
    unit_topics = [f"/units/{u}" for u in unit_names(SS)]
    assert set(by_topic) == {"/host", "/plant", *unit_topics, "/events", "/log", "/link"}
    t = arrays[TIME_COLUMN].tolist()
    for topic in ("/host", "/plant", *unit_topics):
        assert [lt for lt, _ in by_topic[topic]] == t, topic
    # one fault event + 6 safe-state entries + 6 exits, on /events and /log
    assert len(by_topic["/events"]) == len(by_topic["/log"]) == 1 + 12
    kinds = [p["kind"] for _, p in by_topic["/events"]]
    assert kinds.count(FAULT_EVENT) == 1 and kinds.count("safe_state_entry") == 6
    entry_t = {lt for lt, p in by_topic["/events"] if p["kind"] == "safe_state_entry"}
    assert entry_t == {40 * PERIOD_NS}
    assert [lt for lt, _ in by_topic["/link"]] == [0, 50 * PERIOD_NS]
    assert by_topic["/link"][1][1] == {"frames_sent": 50, "crc_errors": 1}


def test_payloads_match_the_arrays(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _, arrays, _ = write(path)
    messages = read(path)
    host = [p for topic, _, _, _, p in messages if topic == "/host"]
    plant = [p for topic, _, _, _, p in messages if topic == "/plant"]
    knee = [p for topic, _, _, _, p in messages if topic == "/units/stance_knee"]
    sensor = [p for topic, _, _, _, p in messages if topic == "/units/sensor"]
    r = 17
    assert host[r]["q_des_rad"]["stance_hip"] == arrays["q_des_rad"][r, 2]
    # knee: front = muscle 2 (index 3), rear = muscle 1 (index 2)
    assert plant[r]["p_pa"]["stance_knee"] == {"front": arrays["p_pa"][r, 3],
                                              "rear": arrays["p_pa"][r, 2]}
    assert plant[r]["valves"]["stance_knee"]["front"] == int(arrays["valves"][r, 3])
    assert knee[r]["p_des_pa"] == {"front": arrays["p_des_pa"][r, 3],
                                   "rear": arrays["p_des_pa"][r, 2]}
    assert knee[r]["unit_status"] == int(arrays["unit_status"][r, 1])
    assert knee[45]["safe"] is True and knee[r]["safe"] is False
    assert set(sensor[r]) == {"unit_status", "safe"}  # the sensor unit has no muscles
    assert set(host[r]) == {s.name for s in SIGNALS if s.group == "host"}
    assert set(plant[r]) == {s.name for s in SIGNALS if s.group == "plant"}


def test_nan_is_null_and_schemas_are_json_schema(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write(path, configuration="suspended")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            body = json.loads(schema.data)
            assert body["type"] == "object" and "properties" in body
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
        # written by foxglove-sdk's MCAP writer; the metadata names lucy-hil's version
        fg = importlib.metadata.version("foxglove-sdk")
        assert reader.get_header().library.startswith(f"foxglove-sdk-python/{fg} ")
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "lucy_hil.run"
        assert meta.metadata == {"lucy_hil_version": __version__, **META}
        plant = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/plant"])]
    assert all(p["zmp_x_m"] is None for p in plant)  # suspended: no ZMP, NaN -> null


def test_identical_inputs_give_identical_bytes(tmp_path: Path) -> None:
    a, _, _ = write(tmp_path / "a.mcap")
    b, _, _ = write(tmp_path / "sub" / "b.mcap")
    assert a == b
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "sub" / "b.mcap").read_bytes()
    c, _, _ = write(tmp_path / "c.mcap", safe_window=(41, 60))
    assert c != a


def test_incremental_writing_gives_the_same_log(tmp_path: Path) -> None:
    rec = synthetic_recorder(N, safe_window=(40, 60))
    arrays = rec.as_arrays()
    whole = write_run_log(tmp_path / "whole.mcap", arrays, SS, events=rec.events, metadata=META)
    with RunLogWriter(tmp_path / "chunks.mcap", SS, metadata=META) as log:
        done = 0
        for stop in (30, 45, 45, 100, N):  # as the run goes, chunks of rows
            events = [e for e in rec.events if arrays[TIME_COLUMN][done] <= e.t_ns
                      < (arrays[TIME_COLUMN][stop] if stop < N else 1 << 62)]
            log.write_rows(arrays, done, stop, events=events)
            done = stop
        chunked = log.close()
    assert chunked == whole


def test_an_interrupted_run_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    arrays = synthetic_recorder(10).as_arrays()
    with pytest.raises(KeyboardInterrupt), RunLogWriter(path, SS) as log:
        log.write_rows(arrays)
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    # an existing log is kept until the new one is complete
    write_run_log(path, arrays, SS)
    before = path.read_bytes()
    with pytest.raises(RuntimeError), RunLogWriter(path, SS) as log:
        log.write_rows(arrays, 0, 5)
        raise RuntimeError("crash")
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["run.mcap"]


def test_atomic_output(tmp_path: Path) -> None:
    path = tmp_path / "x.bin"
    with atomic_output(path) as f:
        f.write(b"abc")
        assert not path.exists()
    assert path.read_bytes() == b"abc"
    assert sha256_file(path) == hashlib.sha256(b"abc").hexdigest()


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    arrays = synthetic_recorder(10).as_arrays()
    with RunLogWriter(tmp_path / "r.mcap", SS, series_topics=["/link"]) as log:
        with pytest.raises(ParameterError, match="not declared"):
            log.write_series("/host_stats", 0, {"x": 1})
        with pytest.raises(ParameterError, match="outside"):
            log.write_rows(arrays, 5, 20)
        with pytest.raises(ParameterError, match=">= 0 ns"):
            log.write_event(RunEvent(-1, "fault"))
    bad = dict(arrays)
    del bad["p_pa"]
    with pytest.raises(ParameterError, match="no 'p_pa' column"):
        write_run_log(tmp_path / "s.mcap", bad, SS)
    assert not (tmp_path / "s.mcap").exists()


# --- candump ---------------------------------------------------------------------------------
FRAMES = [
    (0, can.Message(arbitration_id=0x123, data=bytes([1, 2, 3]), is_extended_id=False)),
    (1_234_567, can.Message(arbitration_id=0x1ABCDE0, data=bytes(8), is_extended_id=True)),
    (2_000_000_999, can.Message(arbitration_id=0x40, data=bytes(range(12)), is_fd=True,
                                bitrate_switch=True, is_extended_id=False)),
    (3_000_000_000, can.Message(arbitration_id=0x7FF, is_remote_frame=True,
                                is_extended_id=False)),
]


def test_candump_lines() -> None:
    lines = [format_candump(t, m, "vcan0") for t, m in FRAMES]
    assert lines == ["(0.000000) vcan0 123#010203",
                     "(0.001234) vcan0 01ABCDE0#0000000000000000",
                     "(2.000000) vcan0 040##1000102030405060708090A0B",
                     "(3.000000) vcan0 7FF#R"]
    with pytest.raises(ParameterError, match="one word"):
        format_candump(0, FRAMES[0][1], "can 0")


def test_candump_reads_back_with_python_can(tmp_path: Path) -> None:
    path = tmp_path / "trace.log"
    sha = write_candump(path, FRAMES, "can0")
    assert sha == sha256_file(path)
    back = list(can.CanutilsLogReader(path))
    assert len(back) == len(FRAMES)
    for (t, sent), got in zip(FRAMES, back, strict=True):
        assert got.timestamp == pytest.approx((t // 1000) * 1e-6)
        assert got.arbitration_id == sent.arbitration_id
        assert got.is_extended_id == sent.is_extended_id
        assert got.is_fd == sent.is_fd and got.bitrate_switch == sent.bitrate_switch
        assert got.is_remote_frame == sent.is_remote_frame
        if not sent.is_remote_frame:
            assert bytes(got.data) == bytes(sent.data)
        assert got.channel == "can0"
    assert write_candump(tmp_path / "again.log", FRAMES, "can0") == sha


def test_candump_writer_is_atomic_and_ordered(tmp_path: Path) -> None:
    path = tmp_path / "trace.log"
    with pytest.raises(ParameterError, match="before the previous"), CandumpWriter(path) as out:
        out.write(10, FRAMES[0][1])
        out.write(5, FRAMES[0][1])
    assert list(tmp_path.iterdir()) == []
    with CandumpWriter(path) as out:
        out.write(10, FRAMES[0][1])
    assert path.read_text() == "(0.000000) can0 123#010203\n"


def test_large_log_sizes_stay_reasonable(tmp_path: Path) -> None:
    # the paper's 0.58 s run is ~1160 rows; the log must stay small enough to keep beside
    # every run (zstd-compressed JSON)
    path = tmp_path / "run.mcap"
    write(path, n=1160)
    assert path.stat().st_size < 2_000_000


def test_a_runs_safe_state_changes_are_on_the_events_once(tmp_path: Path) -> None:
    """fault_link_loss_50ms: every unit goes safe and comes back once; each change is one
    message on /events and one on /log (the safe column is the one source)."""
    from hil_tests.pytest_plugin import SCENARIOS
    from hil_tests.runner import run_scenario
    from hil_tests.scenario import load_scenario

    run_scenario(load_scenario(SCENARIOS / "fault_link_loss_50ms.toml", seed=3), tmp_path,
                 plots=False)
    by_topic: dict[str, list[Any]] = {}
    for topic, _schema, _log_t, _pub_t, payload in read(tmp_path / "run.mcap"):
        by_topic.setdefault(topic, []).append(payload)
    kinds = [p["kind"] for p in by_topic["/events"]]
    assert kinds.count("safe_state_entry") == kinds.count("safe_state_exit") == 6
    assert kinds.count(FAULT_EVENT) == 2  # the loss and its end
    assert len(by_topic["/log"]) == len(kinds) == 14
    keys = [json.dumps(p, sort_keys=True) for p in by_topic["/events"]]
    assert len(set(keys)) == len(keys)  # no message twice
