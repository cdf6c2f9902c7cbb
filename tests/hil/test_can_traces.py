"""CAN traces python-can's tools read, python-can listeners on the bench, and sniffer buses on
the bench's virtual channel that see everything and disturb nothing."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bus.errors import BusLoadWarning
from hil_tests.cli import main
from hil_tests.listeners import write_can_trace
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.results import CANDUMP_NAME
from hil_tests.runner import RunResult, bench_result, build_bench, run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.testbench import Testbench

PAPER = SCENARIOS / "paper_single_support.toml"
CAN_URL = "can://virtual/{}?fd=1&data_bitrate=10000000"
DURATION_S = 0.03
#: An identifier the project's layouts never use (they are 11-bit): the noise's.
NOISE_ID = 0x1ABCDEF


@pytest.fixture(autouse=True)
def _quiet_load() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)  # 95 % CAN FD: warned, accepted
        yield


def _run(channel: str, out: Path | None = None, setup: object = None) -> RunResult:
    scenario = load_scenario(PAPER, link=CAN_URL.format(channel), duration_s=DURATION_S)
    return run_scenario(scenario, out, plots=False, setup=setup)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        return _run("traces", tmp_path_factory.mktemp("traces"))


def _trace(result: RunResult) -> list[tuple[int, can.Message, str]]:
    trace = result.bench.medium.trace
    assert trace is not None and len(trace) > 50
    return trace


def _same_frames(a: list[can.Message], b: list[can.Message]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.arbitration_id, bytes(x.data), x.is_fd, x.bitrate_switch) == \
            (y.arbitration_id, bytes(y.data), y.is_fd, y.bitrate_switch)


# --- the trace's files -----------------------------------------------------------------------
def test_bus_log_is_read_by_can_logreader(run: RunResult) -> None:
    path = run.files[0].parent / CANDUMP_NAME
    assert path in run.files and path.suffix == ".log"
    frames = list(can.LogReader(path))  # by the suffix: python-can's candump reader
    trace = _trace(run)
    _same_frames(frames, [m for _, m, _ in trace])
    assert [f.timestamp for f in frames] == pytest.approx([(t // 1000) * 1e-6
                                                          for t, _, _ in trace])


def test_bus_log_converts_with_can_logconvert(run: RunResult, tmp_path: Path) -> None:
    src = run.files[0].parent / CANDUMP_NAME
    for suffix in (".asc", ".blf"):
        dst = tmp_path / f"converted{suffix}"
        done = subprocess.run([sys.executable, "-m", "can.logconvert", str(src), str(dst)],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        _same_frames(list(can.LogReader(dst)), list(can.LogReader(src)))


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_traces_round_trip(run: RunResult, tmp_path: Path, suffix: str) -> None:
    trace = _trace(run)
    path = write_can_trace(tmp_path / f"trace{suffix}", trace, "traces")
    assert path.exists() and not list(tmp_path.glob(".*part*"))  # renamed into place
    back = list(can.LogReader(path))
    _same_frames(back, [m for _, m, _ in trace])
    # the direction at the robot's connector: what the host sent arrives (Rx)
    assert [m.is_rx for m in back] == [d == "out" for _, _, d in trace]
    # the times between frames, to the microsecond (both formats count from the first)
    t0 = trace[0][0]
    assert [m.timestamp - back[0].timestamp for m in back] == pytest.approx(
        [(t - t0) * 1e-9 for t, _, _ in trace], abs=1.5e-6)


def test_a_trace_format_python_can_cannot_write_is_refused(run: RunResult,
                                                           tmp_path: Path) -> None:
    with pytest.raises(Exception, match=r"python-can writes .*\.asc.*\.blf"):
        write_can_trace(tmp_path / "trace.xyz", _trace(run))
    with pytest.raises(Exception, match="no CAN FD frames"):
        write_can_trace(tmp_path / "trace.trc", _trace(run))
    assert not list(tmp_path.iterdir())


# --- listeners -------------------------------------------------------------------------------
class _Recorder(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self.stopped = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)

    def stop(self) -> None:
        self.stopped += 1


def test_listeners_get_every_frame_in_virtual_time(tmp_path: Path) -> None:
    mine, buffered = _Recorder(), can.BufferedReader()
    asc = tmp_path / "live.asc"

    def setup(bench: Testbench) -> None:
        for listener in (mine, buffered, can.Logger(asc)):
            assert bench.add_listener(listener) is listener
    result = _run("listeners", setup=setup)
    trace = _trace(result)
    assert mine.stopped == 1 and buffered.is_stopped  # stopped when the run ended
    assert [m.timestamp for m in mine.frames] == [t * 1e-9 for t, _, _ in trace]
    _same_frames(mine.frames, [m for _, m, _ in trace])
    assert all(m.channel == "listeners" for m in mine.frames)
    _same_frames(list(can.LogReader(asc)), mine.frames)  # can.Logger wrote as it went
    # the listener changed nothing: the same bytes as a run without one
    assert result.summary["log_sha256"] == _run("listeners").summary["log_sha256"]


def test_a_listener_needs_a_can_link() -> None:
    with Testbench() as bench, pytest.raises(Exception, match="not can://"):
        bench.add_listener(can.BufferedReader())


def test_cli_can_trace_and_listener(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blf = tmp_path / "trace.blf"
    printed = tmp_path / "printed.txt"
    factory = tmp_path / "my_listener.py"  # a listener factory in a file of the user's
    factory.write_text(f"import can\n\ndef make():\n    return can.Printer({str(printed)!r})\n")
    code = main(["run", str(PAPER), "--link", CAN_URL.format("cli-trace"), "--duration",
                 str(DURATION_S), "--out", str(tmp_path / "out"), "--no-plots",
                 "--can-trace", str(blf), "--listener", f"{factory}:make"])
    out = capsys.readouterr().out
    assert code == 1  # too short for the paper's criteria
    frames = list(can.LogReader(blf))
    assert frames and str(blf) in out
    lines = printed.read_text().splitlines()  # can.Printer printed each frame, then stopped
    assert len(lines) == len(frames) and lines[0].startswith("Timestamp:")
    _same_frames(frames, list(can.LogReader(tmp_path / "out" / CANDUMP_NAME)))


@pytest.mark.parametrize(("argv", "says"), [
    (["--can-trace", "t.xyz"], "python-can writes"),
    (["--can-trace", "t.trc"], "no CAN FD frames"),
    (["--listener", "can:NoSuchListener"], "has no 'NoSuchListener'"),
    (["--listener", "can:__version__"], "is not callable"),
    (["--listener", "builtins:dict"], "not a python-can listener"),
])
def test_cli_can_options_say_what_is_wrong(argv: list[str], says: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(PAPER), "--link", CAN_URL.format("cli-bad"), *argv])
    assert code == 2 and says in capsys.readouterr().err


def test_cli_can_options_need_a_can_link(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(PAPER), "--can-trace", "t.asc"]) == 2
    assert "not can://" in capsys.readouterr().err


# --- sniffers on the bench's channel -------------------------------------------------------
def test_sniffers_see_every_frame_and_cannot_disturb_the_bench() -> None:
    channel = "sniffed"
    quiet = _run(channel)  # nobody else on the channel
    sniffer = can.Bus(interface="virtual", channel=channel)
    noisy = can.Bus(interface="virtual", channel=channel)
    notified = can.BufferedReader()
    notifier_bus = can.Bus(interface="virtual", channel=channel)
    notifier = can.Notifier(notifier_bus, [notified])
    stop = threading.Event()
    sent = [0]

    def noise() -> None:  # another sender on the channel while the bench runs
        while not stop.is_set():
            noisy.send(can.Message(arbitration_id=NOISE_ID, data=b"\x00" * 8))
            sent[0] += 1
            time.sleep(0.0005)
    thread = threading.Thread(target=noise)
    thread.start()
    try:
        result = _run(channel)
    finally:
        stop.set()
        thread.join()
    trace = _trace(result)
    try:
        # the bench ran as if alone: the same bytes
        assert result.summary["log_sha256"] == quiet.summary["log_sha256"]
        assert [m.arbitration_id for _, m, _ in trace] == \
            [m.arbitration_id for _, m, _ in _trace(quiet)]
        assert sent[0] > 0 and result.summary["link"]["decode_errors"] == 0
        # a sniffer bus (and a Notifier's) got every traced frame, stamped in virtual time
        got = [m for m in iter(lambda: sniffer.recv(0), None) if m.arbitration_id != NOISE_ID]
        _same_frames(got, [m for _, m, _ in trace])
        assert [m.timestamp for m in got] == [t * 1e-9 for t, _, _ in trace]
        deadline = time.monotonic() + 5.0
        heard: list[can.Message] = []
        while len(heard) < len(trace) and time.monotonic() < deadline:
            m = notified.get_message(0.1)
            if m is not None and m.arbitration_id != NOISE_ID:
                heard.append(m)
        _same_frames(heard, got)
    finally:
        notifier.stop()
        for bus in (sniffer, noisy, notifier_bus):
            bus.shutdown()


def test_two_benches_on_one_channel_run_alike() -> None:
    url = CAN_URL.format("shared")
    scenario = load_scenario(PAPER, link=url, duration_s=DURATION_S)
    a, b = build_bench(scenario), build_bench(scenario)
    try:
        for t in range(0, int(DURATION_S * 1e9) + 1, 5_000_000):  # interleaved
            a.run_until(t)
            b.run_until(t)
    finally:
        a.close()
        b.close()
    assert bench_result(a).summary["link"] == bench_result(b).summary["link"]
    assert a.medium.trace is not None and b.medium.trace is not None
    assert [(t, m.arbitration_id, bytes(m.data)) for t, m, _ in a.medium.trace] == \
        [(t, m.arbitration_id, bytes(m.data)) for t, m, _ in b.medium.trace]
