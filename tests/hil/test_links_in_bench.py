"""The in-process testbench over every link kind: emu://, can://virtual (CAN FD), serial://pty.

The robot side is the matching gateway on the same parallel bus and units, all
on the bench's virtual clock (docs/testbench.md, "Links"). The paper scenario
must give the same figures over each link within a stated tolerance, CAN runs
leave a candump trace that cantools and python-can read back, faults act on
the chosen link's frames, and the same scenario and seed give the same bytes.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from bus.can_framing import CanFraming
from bus.cobs_framing import wire_bytes
from bus.endpoint import Endpoint
from bus.errors import BusLoadWarning
from bus.messages import MsgType
from bus.params import MICROFRAME_NS
from hil_tests.cli import main
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.runlog import sha256_file
from hil_tests.runner import CANDUMP_NAME, RunResult, run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.testbench import BenchSpec, Testbench
from lucy_hil.errors import LinkError

PAPER = SCENARIOS / "paper_single_support.toml"
DBC = Path(__file__).parents[2] / "bus" / "lucy.dbc"
#: CAN FD at 1/10 Mbit/s: 2 kHz loads it to ~95 % (accepted, with a BusLoadWarning);
#: 5 Mbit/s would be refused (~157 %).
CAN_URL = "can://virtual/{}?fd=1&data_bitrate=10000000"
#: 8 Mbaud (the default, bus.params.SERIAL_DEFAULT_BAUD): 2 kHz loads it to 53.5 %;
#: 4.28 Mbaud is the least that fits (protocol 2.0's telemetry, with the feet's forces).
SERIAL_URL = "serial://pty"
#: Tolerances against the emu:// run. The links differ only in when the gateway touches
#: the DPRAMs inside a period: the FX2's 8051 checks the OUT frame for 66 us first, the CAN
#: and serial gateways act at the 125 us poll (no wire time is modelled). A unit whose ISR
#: falls in that window gets its setpoint, and reports its telemetry, one period
#: later or earlier. With the scenario's seed 1 no ISR does and the runs are bit-identical;
#: over seeds 1..10 the differences reached 0.11 deg (max tracking error), 11.5 mm (a ZMP
#: extreme: single-period spikes) and 0.20 deg (any joint angle at any period), the same
#: order as the emu's own seed-to-seed spread (ZMP minimum -8.7 .. -20.7 mm).
TRACKING_TOL_DEG = 0.2
ZMP_TOL_M = 0.015
ANGLE_TOL_DEG = 0.3
#: A seed whose unit phases fall in that window (the links' runs differ).
DIFFERING_SEED = 3
#: IDs from 0x480 up are replies (bus/can_framing.py, FD layout); below them, requests.
FD_REPLY_BASE = 0x480


@pytest.fixture
def quiet_load_warnings() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        yield


def _run(url: str, out: Path | None, scenario: Path = PAPER, seed: int | None = None,
         ) -> RunResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)  # 95 % CAN FD load: warned, accepted
        return run_scenario(load_scenario(scenario, link=url, seed=seed), out, plots=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    out = tmp_path_factory.mktemp("links")
    return {
        "emu": _run("emu://", out / "emu"),
        # the same channel again: the first run released it (and names the trace's interface)
        "can": _run(CAN_URL.format("bench-a"), out / "can"),
        "can_again": _run(CAN_URL.format("bench-a"), out / "can_again"),
        "serial": _run(SERIAL_URL, out / "serial"),
        "serial_again": _run(SERIAL_URL, out / "serial_again"),
        "emu_seed3": _run("emu://", None, seed=DIFFERING_SEED),
        "can_seed3": _run(CAN_URL.format("bench-a"), None, seed=DIFFERING_SEED),
    }


def _out(result: RunResult) -> Path:
    return result.files[0].parent


@pytest.mark.parametrize(("kind", "emu"), [("can", "emu"), ("serial", "emu"),
                                           ("can_seed3", "emu_seed3")])
def test_paper_scenario_agrees_with_emu(runs: dict[str, RunResult], kind: str,
                                        emu: str) -> None:
    ref, got = runs[emu].summary, runs[kind].summary
    assert ref["passed"]
    assert got["passed"], [c for c in got["criteria"] if not c["passed"]]
    assert got["extra"]["link_kind"] == kind.partition("_")[0]
    angles = np.abs(runs[emu].arrays["q_rad"] - runs[kind].arrays["q_rad"])
    assert np.degrees(angles).max() <= ANGLE_TOL_DEG
    for joint, figs in ref["joints"].items():
        assert got["joints"][joint]["max_abs_tracking_error_deg"] == pytest.approx(
            figs["max_abs_tracking_error_deg"], abs=TRACKING_TOL_DEG), joint
    for end in ("min", "max"):
        assert got["zmp_x_m"][end] == pytest.approx(ref["zmp_x_m"][end], abs=ZMP_TOL_M)
    assert got["single_support_time_s"] == pytest.approx(ref["single_support_time_s"],
                                                         abs=0.0005)
    link = got["link"]
    # every period's request answered in time, nothing lost, nothing stale
    assert link["frames_sent"] == ref["link"]["frames_sent"]
    assert link["frames_received"] == ref["link"]["frames_received"]
    for key in ("crc_errors", "decode_errors", "sequence_gaps", "stale_periods",
                "periods_without_telemetry", "lost_units", "robot_dropped_frames"):
        assert link[key] == 0, key
    assert set(ref["link"]) - {"usb_out_naks", "usb_lost_packets"} == set(link)


def test_serial_and_can_runs_are_identical(runs: dict[str, RunResult]) -> None:
    # both gateways serve at the same polls; only the bytes on the wire differ
    assert runs["can"].summary["log_sha256"] == runs["serial"].summary["log_sha256"]


def test_same_scenario_and_seed_give_identical_bytes_over_can_and_serial(
        runs: dict[str, RunResult]) -> None:
    for a, b in (("can", "can_again"), ("serial", "serial_again")):
        assert runs[a].summary["log_sha256"] == runs[b].summary["log_sha256"] != ""
        assert (_out(runs[a]) / "run.mcap").read_bytes() == \
            (_out(runs[b]) / "run.mcap").read_bytes()
    sha = runs["can"].summary["extra"]["candump_sha256"]
    assert sha == runs["can_again"].summary["extra"]["candump_sha256"]
    assert sha == sha256_file(_out(runs["can"]) / CANDUMP_NAME)


def _read_trace(path: Path) -> list[can.Message]:
    return list(can.CanutilsLogReader(path))


def _decode_trace(frames: list[can.Message]) -> tuple[Endpoint, Endpoint]:
    """Feed a trace to a fresh host and robot decoder (requests to the robot's)."""
    host, robot = Endpoint(CanFraming(True), "host"), Endpoint(CanFraming(True), "robot")
    for m in frames:
        (host if m.arbitration_id >= FD_REPLY_BASE else robot).feed(m, 0)
    return host, robot


def test_can_run_writes_a_candump_trace_that_decodes(runs: dict[str, RunResult]) -> None:
    result = runs["can"]
    bench = result.bench
    assert bench.pair.kind == "can"
    path = _out(result) / CANDUMP_NAME
    assert path in result.files
    back = _read_trace(path)
    trace = bench.medium.trace  # at the robot's connector, both directions
    assert trace is not None
    assert len(back) == len(trace) > 0
    for (t_ns, sent, _direction), got in zip(trace, back, strict=True):
        assert got.timestamp == pytest.approx((t_ns // 1000) * 1e-6)
        assert got.arbitration_id == sent.arbitration_id and got.is_fd and got.bitrate_switch
        assert bytes(got.data) == bytes(sent.data)
        assert got.channel == "bench-a"
    times = [m.timestamp for m in back]
    # the CONFIG the host sends at t = 0 reaches the robot at its next turn (125 us)
    assert times == sorted(times) and times[0] == MICROFRAME_NS * 1e-9
    assert times[-1] <= (bench.t_release_ns + bench.duration_ns) * 1e-9
    # both directions, every frame named by the DBC, the setpoints' pm is the scenario's
    db = cantools.database.load_file(DBC)
    assert isinstance(db, cantools.database.can.Database)
    names = set()
    setpoints = 0
    for m in back:
        message = db.get_message_by_frame_id(m.arbitration_id)
        names.add(message.name)
        signals: Any = db.decode_message(m.arbitration_id, m.data)
        if message.name == "FD_SETPOINTS_U0123456" and signals["U0_SP_FLAGS"] & 1:
            setpoints += 1
            assert all(signals[f"U{u}_SP_PM_MBAR"] == 2000 for u in range(6))
    assert {"FD_CONFIG_U012", "FD_SETPOINTS_U0123456", "FD_TELEMETRY_U01",
            "FD_TELEMETRY_U6_GW"} <= names
    assert setpoints == bench.link.stats.frames_sent - 1  # all but the start-up CONFIG
    # the trace holds every frame the robot received and sent: decoding it again gives
    # what both ends counted (the host's last request may still be on its way to the
    # robot's next turn, the last reply on its way to the host's next period)
    host, robot = _decode_trace(back)
    assert robot.stats.frames_received == bench.gateway.stats.frames_received
    assert bench.link.stats.frames_sent - bench.gateway.stats.frames_received in (0, 1)
    assert host.stats.frames_received == bench.gateway.stats.frames_sent
    assert bench.gateway.stats.frames_sent - bench.link.stats.frames_received in (0, 1)
    assert host.stats.decode_errors == robot.stats.decode_errors == 0


def test_serial_run_uses_a_pty_pair(runs: dict[str, RunResult]) -> None:
    bench = runs["serial"].bench
    assert bench.pair.kind == "serial"
    assert "/dev/" in bench.pair.robot.description
    assert bench.link.closed  # run_scenario releases the medium
    host, robot = bench.link.stats, bench.gateway.stats
    assert host.bytes_sent == robot.bytes_received > 0  # every byte crossed the pty
    in_flight = robot.bytes_sent - host.bytes_received  # the last reply, not yet read
    assert in_flight in (0, wire_bytes(MsgType.TELEMETRY))
    assert not (_out(runs["serial"]) / CANDUMP_NAME).exists()


@pytest.mark.parametrize("url", [CAN_URL.format("bench-loss"), SERIAL_URL])
def test_link_loss_acts_on_the_chosen_link(url: str) -> None:
    result = _run(url, None, SCENARIOS / "fault_link_loss_50ms.toml")
    assert result.passed, [c for c in result.summary["criteria"] if not c["passed"]]
    link = result.summary["link"]
    assert link["lost_units"] >= 100  # 50 ms: every period's request (and nothing back)
    assert link["periods_without_telemetry"] >= 99
    assert result.summary["safe_state_entries"] == 6


def test_corrupted_can_frames_are_in_the_trace_and_caught(tmp_path: Path) -> None:
    result = _run(CAN_URL.format("bench-corrupt"), tmp_path,
                  SCENARIOS / "fault_usb_corrupt_1pct.toml")
    assert result.passed, [c for c in result.summary["criteria"] if not c["passed"]]
    link = result.summary["link"]
    assert link["corrupted_packets"] >= 10 and link["crc_errors"] == link["corrupted_packets"]
    assert any("CAN frames corrupted" in f["text"] for f in result.summary["faults"])
    host, robot = _decode_trace(_read_trace(tmp_path / CANDUMP_NAME))
    assert host.stats.crc_errors + robot.stats.crc_errors == link["corrupted_packets"]


def test_corrupted_serial_frames_are_caught() -> None:
    result = _run(SERIAL_URL, None, SCENARIOS / "fault_usb_corrupt_1pct.toml")
    assert result.passed, [c for c in result.summary["criteria"] if not c["passed"]]
    link = result.summary["link"]
    assert link["corrupted_packets"] >= 10 and link["decode_errors"] >= link["crc_errors"] >= 1


@pytest.mark.parametrize(("url", "message"), [
    ("serial://loop://", "loop:// sends the host's bytes back to the host"),
    ("serial:///dev/ttyUSB0", "use serial://pty"),
    ("can://socketcan/vcan0?fd=1&data_bitrate=10000000", "virtual interface"),
    ("can://virtual/x?fd=1&rate_hz=1000", "must carry 2000 Hz, not rate_hz=1000"),
    ("can://virtual/x?fd=1", "refused"),  # 5 Mbit/s data phase: 157 %
    ("serial://pty?baud=115200", "needs 4280000 baud"),
])
@pytest.mark.usefixtures("quiet_load_warnings")
def test_links_the_bench_cannot_run_are_refused_clearly(url: str, message: str) -> None:
    with pytest.raises(LinkError, match=message.replace("?", r"\?")):
        Testbench(BenchSpec(link_url=url))


@pytest.mark.usefixtures("quiet_load_warnings")
def test_cli_run_over_can_writes_the_trace(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(PAPER), "--link", CAN_URL.format("bench-cli"), "--duration", "0.05",
                 "--out", str(tmp_path), "--no-plots"])
    out = capsys.readouterr().out
    assert code == 1  # 0.05 s is not the planned 0.58 s of single support (duration)
    assert (tmp_path / CANDUMP_NAME).stat().st_size > 0 and CANDUMP_NAME in out
    assert main(["run", str(PAPER), "--link", "serial://loop://"]) == 2
    assert "loop://" in capsys.readouterr().err
