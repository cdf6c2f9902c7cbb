"""``lucy-hil serve`` under abuse (issue 13): the lag is never a silent 0, replies a host
does not read are counted, a second TCP host is refused in one line, serve holds one block
of its log and streams the rest, a killed serve still leaves a readable log, and the
paper scenario passes over TCP as over the pty. Loopback and ptys of this process only;
every process is stopped by its PID."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from bus import golden
from bus.cobs_framing import CobsDecoder, CobsFraming
from bus.link import open_link
from bus.messages import REPLY_TYPES, IdentRequest, Telemetry
from hil_tests.host_run import LINK_LOST_EVENT, HostRunResult, run_host_over_link
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.recorder import ROW_WIDTH
from hil_tests.runlog import IN_PROGRESS_NAME, MANIFEST_NAME
from hil_tests.scenario import load_scenario
from hil_tests.serve import (
    GATHER_NS,
    LAG_BIN_EDGES_NS,
    LagStats,
    ServedRobot,
    ServeReport,
    ServeSession,
)
from hil_tests.spec import PERIOD_NS
from lucy_hil.errors import LinkError, LinkLostError, ParameterError
from tests.hil.test_serve import (
    START_TIMEOUT_S,
    _cli,
    _read_until,
    _stop,
    assert_paper_passes_like_in_process,
    two_process_session,
)

#: On the wall clock: run alone, after the parallel part of `./dev test` (pyproject).
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_single_support.toml"


# --- the lag: a histogram, never a silent 0 ------------------------------------------------
def test_lag_stats_percentiles_and_an_empty_stretch() -> None:
    empty = LagStats()
    assert empty.as_dict() == {"p50": None, "p99": None, "max": None, "batches": 0,
                               "batches_later_than_period": 0}
    lag = LagStats()
    for us in [*range(1, 100), 250, 2_000, 400_000]:
        lag.add(us * 1000 + 500)
    assert lag.n == 102 and lag.late == 2
    assert lag.percentile_us(50) == 51.0  # 1 us bins below 1 ms
    assert lag.percentile_us(99) == 2000.0  # 100 us bins to 100 ms
    assert lag.max_ns == 400_000_500
    assert sum(lag.histogram_us().values()) == lag.n
    assert lag.histogram_us()["1000"] == 2  # everything from 1 ms on, as the host's
    assert LAG_BIN_EDGES_NS[-1] == 10_000_000_000


def test_a_host_session_without_a_batch_reads_null_not_zero() -> None:
    report = ServeReport("serial://pty", "serial:///dev/pts/9", virtual_ns=10**9)
    report.host_sessions.append(ServeSession(400_000_000, 400_500_000))
    ses = report.sessions()[0]
    assert ses["lag_us"]["p50"] is None and ses["lag_us"]["batches"] == 0
    assert "no lag sample" in report.format()
    assert report.as_dict()["lag_us"]["p50"] is None


def test_an_ended_host_session_keeps_its_figures_not_its_histogram() -> None:
    ses = ServeSession(0)
    for lag_ns in (5_000, 7_000, 2_000_000):
        ses.lag.add(lag_ns)
    before = ses.lag_figures()
    ses.end(10**9)
    assert ses.lag_figures() == before and before["batches"] == 3 and before["p50"] == 7.0
    assert ses.lag.counts == []  # hundreds of hosts an hour: figures only


# --- a served robot in a thread of this process --------------------------------------------
class _Served:
    """ServedRobot.serve in a thread, stopped by an event (the test's thread is the host)."""

    def __init__(self, url: str, out: Path | None) -> None:
        self.robot = ServedRobot(load_scenario(PAPER), url)
        self.stop = threading.Event()
        self.reports: list[ServeReport] = []
        self.thread = threading.Thread(target=lambda: self.reports.append(
            self.robot.serve(120.0, self.stop, out)), name="serve")
        self.thread.start()

    def finish(self) -> ServeReport:
        self.stop.set()
        self.thread.join(60)
        assert not self.thread.is_alive()
        return self.reports[0]


def test_replies_a_host_does_not_read_are_dropped_whole_and_counted(tmp_path: Path) -> None:
    """A host that sends and stops reading: serve never blocks on it (it once waited 10 ms
    per reply and fell seconds behind), every reply it could not send is counted as
    dropped, not sent, and what the host reads later are whole replies, as many as
    serve says it sent."""
    served = _Served("serial://pty", None)
    fd = os.open(served.robot.port.host_url.removeprefix("serial://"),
                 os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        framing = CobsFraming()
        n = 1500
        for k in range(n):  # IDENT_REQUESTs: each is answered, none moves the robot
            os.write(fd, framing.encode(IdentRequest(), 1 + k)[0])
            if k % 50 == 49:
                time.sleep(0.002)
        time.sleep(0.3)
        dec = CobsDecoder(REPLY_TYPES)
        got = errors = 0
        idle_since = time.monotonic()
        # now read it all (serve flushes its rest; 2 s of quiet: a busy machine's serve
        # thread may wait that long for its turn)
        while time.monotonic() - idle_since < 2.0:
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            idle_since = time.monotonic()
            for r in dec.feed(data):
                got, errors = (got + 1, errors) if isinstance(r, tuple) else (got, errors + 1)
    finally:
        report = served.finish()
        os.close(fd)
    assert report.requests_served == n
    assert report.frames_dropped > 0
    assert report.frames_sent + report.frames_dropped == n
    assert errors == 0 and got == report.frames_sent
    assert report.as_dict()["frames"]["dropped"] == report.frames_dropped


def test_a_second_tcp_host_is_refused_in_one_line_while_the_first_runs() -> None:
    served = _Served("tcp://:0", None)
    url = served.robot.port.host_url
    try:
        with open_link(url) as first:
            first.identify(0.5)
            with open_link(url) as second:
                with pytest.raises(LinkError, match="one host at a time"):
                    second.identify(2.0)  # refused at once; the time is for a busy machine
            reply = first.exchange(golden.SETPOINTS, 0.5).msg  # the first is still served
            assert isinstance(reply, Telemetry)
    finally:
        report = served.finish()
    assert report.refused_connections == 1
    assert report.as_dict()["frames"]["refused_connections"] == 1


def test_waiting_on_the_port_the_robots_events_gather() -> None:
    """With a descriptor to wait on, the loop runs the robot's events in batches at most
    every GATHER_NS (plus catching up after a stall, a period at a time), not at each ISR
    and 125 us poll (some 10 wake-ups a period with no host): at most 4 batches per
    period of wall time; its CPU share is reported; at its end every event up to it ran
    (none left to gather)."""
    report = ServedRobot(load_scenario(PAPER), "serial://pty").serve(0.4)
    assert GATHER_NS >= PERIOD_NS // 4
    periods = report.wall_ns / PERIOD_NS
    assert report.batches <= 4 * periods, (report.batches, periods)
    assert report.virtual_ns == 400_000_000 and report.stopped_by == "duration"
    share = report.as_dict()["cpu_share"]
    assert share is not None and 0 < share <= 1.05
    assert "of a core" in report.format()


def test_serve_streams_its_log_and_holds_no_rows(tmp_path: Path) -> None:
    """The rows go to the log's writer block by block: the serving process holds none at
    the end (it once held every row, ~100 MB a minute), and the log has them all."""
    out = tmp_path / "serve"
    served = _Served("serial://pty", out)
    time.sleep(3.0)
    assert (out / IN_PROGRESS_NAME).exists()  # marked while it serves
    report = served.finish()
    recorder = served.robot.recording.recorder
    assert len(recorder.as_arrays()["t_ns"]) == 0
    assert len(recorder) == report.virtual_ns // 500_000 + 1
    assert not (out / IN_PROGRESS_NAME).exists()
    assert json.loads((out / MANIFEST_NAME).read_text()) == ["run.mcap", "serve.json"]
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        n = sum(1 for _ in reader.iter_messages(topics=["/plant"]))
    assert n == len(recorder)
    assert not list(out.glob(".*.part"))


def test_a_killed_serve_leaves_a_complete_readable_log(tmp_path: Path) -> None:
    out = tmp_path / "serve"
    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--out", str(out))
    try:
        _read_until(serve, "host URL:", START_TIMEOUT_S)
        time.sleep(2.0)
    finally:
        _stop(serve, signal.SIGKILL)
    log = out / "run.mcap"
    deadline = time.monotonic() + 60
    while not log.exists() and time.monotonic() < deadline:
        time.sleep(0.2)  # the log's writer completes the file with what it received
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = sum(1 for _ in reader.iter_messages(topics=["/plant"]))
    assert n >= 500  # at least the first block
    assert (out / IN_PROGRESS_NAME).exists()  # serve did not finish: the mark says so
    assert not (out / "serve.json").exists()


def test_a_serve_killed_while_serving_a_host_leaves_the_held_rows_in_its_log(
        tmp_path: Path) -> None:
    """SIGKILL while a host is served: the writer holds the session's rows unencoded
    (logstream, "Holding"), reads end-of-file and encodes them: the log is complete and
    reaches into the session, up to the last block serve had handed over."""
    out = tmp_path / "serve"
    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--out", str(out))
    run_s = 0.45  # the host's time before the kill: at least one block (0.25 s) inside it
    try:
        _, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        timer = threading.Timer(run_s, lambda: os.kill(serve.pid, signal.SIGKILL))
        with pytest.raises(LinkLostError) as lost:  # the robot's end went away under the host
            run_host_over_link(load_scenario(PAPER), tmp_path / "host", url=url,
                               on_start=timer.start)
        timer.join()
    finally:
        _stop(serve, signal.SIGKILL)
    # the host kept what it measured before the loss: its files, a summary that fails
    kept = lost.value.result
    assert isinstance(kept, HostRunResult) and not kept.passed
    on_disk = json.loads((tmp_path / "host" / "summary.json").read_text())
    link_lost = on_disk["realtime"]["link_lost"]
    assert on_disk["passed"] is False and "link lost" in link_lost["error"]
    assert 0.1 < link_lost["t_s"] < run_s + 0.5
    assert on_disk["sim_time_s"] == pytest.approx(link_lost["t_s"])
    assert on_disk["realtime"]["periods_run"] >= 0.1 / (PERIOD_NS * 1e-9)
    assert not (tmp_path / "host" / IN_PROGRESS_NAME).exists()
    with open(tmp_path / "host" / "run.mcap", "rb") as f:
        events = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(
            topics=["/events"])]
    assert [e["kind"] for e in events].count(LINK_LOST_EVENT) == 1
    log = out / "run.mcap"
    deadline = time.monotonic() + 60
    while not log.exists() and time.monotonic() < deadline:
        time.sleep(0.2)  # the writer completes the file with what it held and read
    with open(log, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        (release,) = [m.log_time for _, _, m in reader.iter_messages(topics=["/events"])
                      if json.loads(m.data)["kind"] == "release"]
        last = max(m.log_time for _, _, m in reader.iter_messages(topics=["/plant"]))
    assert last >= release + int((run_s - 0.25 - 0.05) * 1e9)
    assert (out / IN_PROGRESS_NAME).exists() and not (out / "serve.json").exists()


def test_run_that_loses_its_link_keeps_its_files_and_says_so(tmp_path: Path) -> None:
    """``lucy-hil run --link`` whose robot goes away mid-run: exit 2 with one error line
    saying what is kept, the summary of the periods before (FAILED, the loss said), its
    log and JUnit file written, no in-progress mark left."""
    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--no-log")
    try:
        _, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        out, junit = tmp_path / "host", tmp_path / "junit.xml"
        host = _cli("run", str(PAPER), "--link", url, "--out", str(out), "--no-plots",
                    "--junitxml", str(junit))
        try:
            _read_until(host, "real-time loop started", START_TIMEOUT_S)
            time.sleep(0.2)
            _stop(serve, signal.SIGKILL)
            text = host.communicate(timeout=60)[0].decode(errors="replace")
        finally:
            if host.poll() is None:
                _stop(host, signal.SIGKILL)
    finally:
        if serve.poll() is None:
            _stop(serve, signal.SIGKILL)
    assert host.returncode == 2, text
    assert "Traceback" not in text
    (error,) = [ln for ln in text.splitlines() if ln.startswith("lucy-hil run: error:")]
    assert "link lost" in error and "kept: the " in error and "periods before it" in error, error
    assert "FAILED (the link was lost" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["passed"] is False and summary["realtime"]["link_lost"]["period"] > 0
    assert (out / "run.mcap").stat().st_size > 0 and junit.stat().st_size > 0
    assert not (out / IN_PROGRESS_NAME).exists()


def test_a_link_lost_in_period_0_keeps_nothing_and_in_period_1_keeps_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The host's link failing in its loop's period 0 (no telemetry yet) is a plain
    LinkError, nothing written; in period 1 the one period before it is kept."""
    from host_pc import link_io

    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--no-log")
    real = link_io.LinkCycle.__call__
    try:
        _, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        for at in (0, 1):
            def lose(self: link_io.LinkCycle, k: int, at: int = at) -> object:
                if k >= at:
                    raise LinkError("the cable came out")
                return real(self, k)

            monkeypatch.setattr(link_io.LinkCycle, "__call__", lose)
            time.sleep(0.5)  # serve puts the robot back on its stand
            out = tmp_path / f"at{at}"
            with pytest.raises(LinkError) as raised:
                run_host_over_link(load_scenario(PAPER), out, url=url)
            if at == 0:
                assert not isinstance(raised.value, LinkLostError)
                assert "nothing to keep" in str(raised.value)
                assert not (out / "summary.json").exists()
            else:
                assert isinstance(raised.value, LinkLostError)
                assert "kept: the period before it" in str(raised.value)
                summary = json.loads((out / "summary.json").read_text())
                assert summary["realtime"]["link_lost"]["period"] == 1
                assert summary["realtime"]["periods_run"] == 2  # the period lost included
                assert summary["passed"] is False
    finally:
        _stop(serve, signal.SIGKILL)


# --- two processes over TCP -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tcp_session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return two_process_session(tmp_path_factory.mktemp("serve_tcp"), "tcp://:0", faults=False,
                               serve_args=("--no-cpu-latency-hold",))


def test_paper_scenario_passes_over_tcp_like_the_in_process_run(
        tcp_session: dict[str, Any]) -> None:
    """The TCP endpoint carries a host (it once dropped every host within 50 ms)."""
    assert tcp_session["url"].startswith("tcp://127.0.0.1:")
    assert tcp_session["serve_rc"] == 0, tcp_session["serve_out"]
    st = tcp_session["serve"]
    assert st["frames"]["crc_errors"] == 0
    # at most the reply to each host's last request, sent after it hung up
    assert st["frames"]["dropped"] <= len(tcp_session["attempts"])
    # woken by the socket (or, more than a period behind, served as the loop caught up)
    assert st["requests_on_arrival"] + st["requests_caught_up"] == st["requests_served"] > 0
    assert st["requests_on_arrival"] > st["requests_caught_up"]
    assert_paper_passes_like_in_process(tcp_session)
    # serve was told --no-cpu-latency-hold: its set-up note says nothing was asked
    setup = next(n for n in st["notes"] if n.startswith("affinity:"))
    assert setup.endswith("; not requested"), setup


@pytest.fixture(scope="module")
def link_loss_log(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A run's arrays and events (one more between two rows), and the sha256 of the log
    write_run_log writes of them in one go."""
    from hil_tests.recorder import FAULT_EVENT, RunEvent
    from hil_tests.runlog import write_run_log
    from hil_tests.runner import run_scenario

    run = run_scenario(load_scenario(SCENARIOS / "fault_link_loss_50ms.toml"), None,
                       plots=False)
    arrays, names = run.arrays, run.recorder.joint_names
    events = [*run.recorder.events, RunEvent(int(arrays["t_ns"][300]) + 1, FAULT_EVENT,
                                             "serve", {"text": "between two rows"})]
    meta = {"scenario": "x", "seed": "1"}
    sha = write_run_log(tmp_path_factory.mktemp("once") / "once.mcap", arrays, names,
                        events=events, groups=("units", "plant"), metadata=meta)
    return {"arrays": arrays, "names": names, "events": events, "meta": meta, "sha": sha}


def _open_stream(path: Path, log: dict[str, Any], **options: Any) -> Any:
    from hil_tests.logstream import LogStream

    stream = LogStream(path, log["names"], groups=("units", "plant"), metadata=log["meta"],
                       **options)
    stream.wait_ready()
    return stream


def _feed(stream: Any, log: dict[str, Any]) -> None:
    """Every row of ``log`` to ``stream`` in blocks of 97 rows (block edges everywhere),
    each block's events with it, the rest after the last row."""
    from hil_tests.recorder import SIGNALS, Recorder

    arrays = log["arrays"]
    rec = Recorder(log["names"], capacity=97)
    pending = sorted(log["events"], key=lambda e: e.t_ns)
    t_all = arrays["t_ns"]
    for i, t in enumerate(t_all):
        rec.record(int(t), **{s.name: arrays[s.name][i] for s in SIGNALS if s.name in arrays})
        for buf, ts in rec.take_full(partial=i == len(t_all) - 1):
            mine = [e for e in pending if e.t_ns <= ts[-1]]
            pending = pending[len(mine):]
            stream.rows(buf, ts, mine)
            stream.pump()
    if pending:
        stream.rows(np.zeros((0, ROW_WIDTH)), np.zeros(0, np.int64), pending)


def _drain(stream: Any) -> None:
    """Pump until the pipe took everything queued."""
    deadline = time.monotonic() + 30.0
    while stream.queued_bytes and time.monotonic() < deadline:
        stream.pump()
        time.sleep(0.001)
    assert stream.queued_bytes == 0


def _part_size(path: Path, stream: Any) -> int:
    """Size of the log the helper is writing (its AtomicFile's part file)."""
    return (path.with_name(f".{path.name}.{stream.proc.pid}.part")).stat().st_size


def _grows(path: Path, stream: Any, size: int, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _part_size(path, stream) > size:
            return True
        time.sleep(0.02)
    return False


def test_the_streamed_log_is_the_log_written_at_once(tmp_path: Path,
                                                     link_loss_log: dict[str, Any]) -> None:
    """The helper writes block by block what write_run_log writes in one go: the same
    bytes, events and safe-state changes across block edges included."""
    from hil_tests.runlog import sha256_file

    stream = _open_stream(tmp_path / "streamed.mcap", link_loss_log)
    # the helper runs in idle time only: the serving loop and the host come first
    assert os.sched_getscheduler(stream.proc.pid) == os.SCHED_IDLE
    _feed(stream, link_loss_log)
    got = stream.close()
    assert got["rows"] == len(link_loss_log["arrays"]["t_ns"])
    assert got["log_sha256"] == link_loss_log["sha"] == sha256_file(tmp_path / "streamed.mcap")


def test_a_held_log_is_encoded_once_let_go_to_the_same_bytes(
        tmp_path: Path, link_loss_log: dict[str, Any]) -> None:
    """While held (serve is serving a host) the helper encodes nothing of what it reads;
    let go, it encodes it all: the same bytes as a log written as the rows came. A
    stream told not to hold (hold_bytes 0), fed alongside, grows meanwhile: the check
    could fail."""
    rows = len(link_loss_log["arrays"]["t_ns"])
    held_path, free_path = tmp_path / "held.mcap", tmp_path / "free.mcap"
    held = _open_stream(held_path, link_loss_log)
    free = _open_stream(free_path, link_loss_log, hold_bytes=0)
    sizes = {}
    for path, stream in ((held_path, held), (free_path, free)):
        sizes[path] = _part_size(path, stream)
        stream.hold(True)
        _feed(stream, link_loss_log)
        _drain(stream)
    assert _grows(free_path, free, sizes[free_path])  # encoding as it reads
    time.sleep(0.3)  # the held helper has had the same time and more
    assert _part_size(held_path, held) == sizes[held_path]
    held.hold(False)
    _drain(held)
    assert _grows(held_path, held, sizes[held_path])  # let go: it encodes
    got, free_got = held.close(), free.close()
    assert got["log_sha256"] == free_got["log_sha256"] == link_loss_log["sha"]
    assert got["rows"] == free_got["rows"] == rows
    assert got["rows_encoded_while_holding"] == 0
    assert got["held_max_bytes"] >= rows * 8 * (ROW_WIDTH + 1)
    assert free_got["rows_encoded_while_holding"] == rows and free_got["held_max_bytes"] > 0


def test_a_full_hold_encodes_its_oldest_rows_and_the_log_is_the_same(
        tmp_path: Path, link_loss_log: dict[str, Any]) -> None:
    """Beyond hold_bytes the helper encodes the oldest records as new ones come, so its
    memory stays bounded; the log's bytes are the same, the count says how many."""
    rows = len(link_loss_log["arrays"]["t_ns"])
    block_bytes = 97 * 8 * (ROW_WIDTH + 1)
    stream = _open_stream(tmp_path / "bounded.mcap", link_loss_log, hold_bytes=3 * block_bytes)
    stream.hold(True)
    _feed(stream, link_loss_log)
    got = stream.close()
    assert got["log_sha256"] == link_loss_log["sha"]
    assert 0 < got["rows_encoded_while_holding"] < rows
    assert got["held_max_bytes"] <= 4 * block_bytes + 4096  # the bound, one record over
    with pytest.raises(ParameterError, match="whole number of bytes"):
        _open_stream(tmp_path / "bad.mcap", link_loss_log, hold_bytes=-1)


# --- a stall of serve does not look like a dead host to the units --------------------------
#: The stall serve is made to take (SIGSTOP .. SIGCONT, as a VM or a busy machine holds a
#: process): three times the units' 10 ms safe timeout.
STALL_S = 0.030
#: How long the host runs, s; the stall comes STALL_AT_S into its loop.
HOST_S = 0.4
STALL_AT_S = 0.15
#: Runs until one has no unit in its safe state. Without the catch-up poll every run
#: has them (measured: all six units, 6 and 12 entries in 2 of 2 runs); with it, 10 of
#: 14 runs on the 2-core VM had none (the others: a 10 ms gap in what the host itself
#: sent while serve caught up, or another stall at the host's start-up; a real-time
#: run in a VM is not deterministic).
STALL_ATTEMPTS = 3


def _stalled_run(out: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Serve in its own process, stopped for STALL_S while the host runs the paper
    scenario HOST_S long; (host summary, serve.json)."""
    serve = _cli("serve", str(PAPER), "--link", "serial://pty", "--duration", "60",
                 "--out", str(out / "serve"))
    try:
        _, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()

        def stall() -> None:
            os.kill(serve.pid, signal.SIGSTOP)
            time.sleep(STALL_S)
            os.kill(serve.pid, signal.SIGCONT)

        timer = threading.Timer(STALL_AT_S, stall)
        host = run_host_over_link(load_scenario(PAPER, duration_s=HOST_S), None, url=url,
                                  on_start=timer.start)
        timer.join()
    finally:
        _stop(serve)
    return host.summary, json.loads((out / "serve" / "serve.json").read_text())


def test_requests_sent_during_a_stall_of_serve_reach_the_units_as_it_catches_up(
        tmp_path: Path) -> None:
    """Serve (its own process) is stopped for 30 ms while the host goes on sending:
    catching up, serve serves those requests at the 125 us poll's instants as it runs
    through the stall, so no unit times out (before, it served them only once caught
    up: every unit had been 30 ms without a setpoint and entered its safe state)."""
    seen = []
    for k in range(STALL_ATTEMPTS):
        host, report = _stalled_run(tmp_path / f"run{k}")
        assert report["lag_us"]["max"] >= 0.8 * STALL_S * 1e6  # the stall happened
        (session,) = report["sessions"]
        seen.append([(round(e["t_s"] - session["release_s"], 4), e["unit"])
                     for e in report["safe_state_entries"] if e["t_s"] >= session["release_s"]])
        if host["safe_state_entries"] == 0:  # what the host saw of the units all along
            assert report["requests_caught_up"] > 0  # the catch-up poll served them
            return
    raise AssertionError(f"units went safe in each of {STALL_ATTEMPTS} runs (s after the "
                         f"release, unit): {seen}")


def test_a_log_writer_that_dies_is_said_at_once_and_its_rows_counted(tmp_path: Path) -> None:
    """The log's writer killed while serve runs: serve says so when it notices (not only
    in a note at the end), counts every row from there as dropped, and its report says
    the log is incomplete (the command line then exits 1)."""
    out = tmp_path / "serve"
    served = _Served("serial://pty", out)
    said: list[str] = []
    served.robot.on_problem = said.append
    deadline = time.monotonic() + START_TIMEOUT_S
    while served.robot.sched.now_ns < 500_000_000 and time.monotonic() < deadline:
        time.sleep(0.05)  # serving (its writer started and ready) for 0.5 s
    log = served.robot._log
    assert log is not None and served.robot.sched.now_ns >= 500_000_000
    os.kill(log.proc.pid, signal.SIGKILL)
    time.sleep(2.0)  # some blocks of rows after it died
    report = served.finish()
    assert len(said) == 1 and "writer stopped" in said[0], said
    assert report.log_failure is not None and "writer stopped" in report.log_failure
    assert report.log_rows_dropped >= 500  # at least one 0.25 s block after it died
    assert json.loads((out / "serve.json").read_text())["log_failure"] == report.log_failure
