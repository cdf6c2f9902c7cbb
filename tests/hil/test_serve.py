"""``lucy-hil serve`` (the emulated robot behind a real link, wall-clock paced) and the
host in real time against it (``lucy-hil run --link``), docs/testbench.md, "Serving
the emulated robot".

Two processes over a pty: pytest starts ``serve`` as a subprocess, the host runs the
paper's scenario in this process (it must pass its criteria, with figures within
:data:`TRACKING_TOL_DEG` / :data:`ZMP_TOL_M` of the in-process run), the robot goes
back on its stand, a second host (a subprocess) starts it again and is killed
mid-run, then ``serve`` gets SIGINT. Every process is stopped by its PID;
everything is loopback.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from mcap.reader import make_reader

from bus.errors import BusLoadWarning
from bus.link import open_link
from bus.scheme import open_robot_end
from hil_tests.host_run import HostRunResult, identify, run_host_over_link
from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.recorder import ROW_WIDTH
from hil_tests.results import CANDUMP_NAME
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario
from hil_tests.serve import ServedRobot
from lucy_hil.errors import LinkError

#: On the wall clock: run alone, after the parallel part of `./dev test` (pyproject).
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_single_support.toml"
HOST_MISS = SCENARIOS / "fault_host_miss_100.toml"
DBC = Path(__file__).parents[2] / "bus" / "lucy.dbc"
#: The units' safe timeout (20 periods) plus the serve probe's 0.5 ms resolution and
#: the ISR phase within a period.
SAFE_WITHIN_MS = 10.0 + 1.5
#: How far the run over the pty may be from the in-process run: max tracking error per
#: joint, deg, and the ZMP range's ends, m. The host's ZMP is the sensor unit's centre
#: of pressure (within 1.6 mm of the plant's in process), the in-process one the
#: plant's; the real-time run meets the units at other ISR phases, sees some telemetry
#: a period late and misses a few periods. In process, the ZMP's extremes move by
#: 1.2 cm between seeds (min -0.87..-2.07 cm over seeds 1..8) and by 0.7 cm with the
#: host's latency (min -1.23 cm at 100 us, -1.91 cm at 250 and 350 us; over the pty
#: the host sends its setpoints after its compute, p50 150..280 us into the period,
#: and serve's 125 us poll grid and wake-up add to that).
TRACKING_TOL_DEG = 0.5
ZMP_TOL_M = 0.02
#: Each process on its own CPU, SCHED_FIFO (both fall back, and say so, where not
#: permitted): a normal task must not preempt either loop for milliseconds.
#: LUCY_TEST_RT=0 runs both SCHED_OTHER and unpinned.
_CPUS = sorted(os.sched_getaffinity(0))
RT_PRIORITY = int(os.environ.get("LUCY_TEST_RT", "20"))
SERVE_REALTIME = (("--cpu", str(_CPUS[0]), "--rt-priority", str(RT_PRIORITY))
                  if len(_CPUS) >= 2 and RT_PRIORITY else ())
HOST_REALTIME: dict[str, Any] = ({"cpu": _CPUS[1], "rt_priority": RT_PRIORITY}
                                 if len(_CPUS) >= 2 and RT_PRIORITY else {})
#: The real-time run is not deterministic: which ISR slot a setpoint lands in, the
#: periods a VM stall takes from either process, vary from run to run. The paper
#: scenario over the pty (pty_session) must pass the paper's criteria, within the
#: tolerances above of the in-process run, in its one run where both loops run pinned
#: and SCHED_FIFO (the host's set-up says so; serve asks for the same with the same
#: rights): no retry, issue 11's aim. With serve's log held while a host is served,
#: `bench/bench_served_loop.py --repeat 20 --cpu-pair 0,1` passed 40 of 40 in two
#: series (99.4 %, 99.6 % fresh, 2026-12-25). Where the system refuses them (both fall
#: back, unpinned: 19 of 20 in each of four series), in one of PAPER_ATTEMPTS runs.
#: Only when no run kept real time (kept_real_time: a process stalled for STALL_MS or
#: more) on a busy machine (1-min load average at least the CPU count) is it skipped,
#: with its figures; on a machine that is not busy, not keeping real time fails.
#: Other sessions (TCP, an own controller) take up to MAX_ATTEMPTS runs.
MAX_ATTEMPTS = 3
PAPER_ATTEMPTS = MAX_ATTEMPTS
#: A run kept real time when at most this share of its periods were skipped and no
#: overrun, wake-up or robot lag reached STALL_MS.
MAX_SKIPPED_SHARE = 0.05
STALL_MS = 5.0
#: Time for the units' 10 ms timeout and serve's 200 ms restand, with room.
RESTAND_WAIT_S = 0.5
#: Bounds on the wall time any process may take.
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0


def kept_real_time(summary: dict[str, Any], session: dict[str, Any] | None) -> bool:
    """Whether a host run over a link kept 2 kHz on both sides (see MAX_SKIPPED_SHARE);
    ``session`` is serve's report of the same run."""
    rt = summary["realtime"]
    stall_us = STALL_MS * 1e3
    return (rt["periods_skipped"] <= MAX_SKIPPED_SHARE * max(rt["periods_run"], 1)
            and rt["latency_us"]["max"] < stall_us and rt["compute_us"]["max"] < stall_us
            and (session is None or session["lag_us"]["max"] < stall_us))


def _figures(summary: dict[str, Any]) -> str:
    rt, link = summary["realtime"], summary["link"]
    return (f"{rt['periods_run']} periods, deadline misses {rt['deadline_misses']} "
            f"({rt['periods_skipped']} skipped), wake-up latency p99 "
            f"{rt['latency_us']['p99']:.0f} us max {rt['latency_us']['max']:.0f} us, periods "
            f"without telemetry {link['periods_without_telemetry']}, stale joint-periods "
            f"{link['stale_periods']}; ZMP {summary['zmp_x_m']}, passed {summary['passed']}")


def _read_until(proc: subprocess.Popen[bytes], marker: str, timeout_s: float,
                ) -> tuple[str, str]:
    """``proc``'s output up to the line containing ``marker``, and that line."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    seen = b""
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            seen += chunk
            text = seen.decode(errors="replace")
            for line in text.splitlines(keepends=True):
                if marker in line and line.endswith("\n"):
                    return text, line
        elif proc.poll() is not None:
            break
    raise AssertionError(f"no {marker!r} within {timeout_s} s; output so far:\n"
                         f"{seen.decode(errors='replace')}")


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> str:
    """Signal ``proc`` by its PID and wait (bounded); its remaining output."""
    if proc.poll() is None:
        os.kill(proc.pid, sig)
    try:
        out, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=5)
        raise AssertionError(f"pid {proc.pid} did not stop within {STOP_TIMEOUT_S} s") from None
    return (out or b"").decode(errors="replace")


def _cli(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "hil_tests.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            cwd=Path(__file__).parents[2])


def realtime_applied(summary: dict[str, Any]) -> bool:
    """Whether a host run's loop ran pinned and SCHED_FIFO (its set-up's sentences)."""
    setup = summary["realtime"]["setup"]
    return setup["affinity"].startswith("pinned") and setup["scheduler"].startswith("SCHED_FIFO")


def host_attempts(url: str, scenario: Path, out: Path, attempts_max: int, *,
                  retry_when_realtime: bool = True) -> list[HostRunResult]:
    """The host in real time over ``url`` on ``scenario`` until a run passes, at most
    ``attempts_max`` runs, the robot back on its stand between them (``out/host<k>``);
    ``retry_when_realtime`` False: no second run after one that ran pinned and
    SCHED_FIFO (:func:`realtime_applied`)."""
    attempts: list[HostRunResult] = []
    while len(attempts) < attempts_max:
        if attempts:
            time.sleep(RESTAND_WAIT_S)  # the robot goes back on its stand
        attempts.append(run_host_over_link(load_scenario(scenario), out / f"host{len(attempts)}",
                                           url=url, **HOST_REALTIME))
        if attempts[-1].passed or (not retry_when_realtime
                                   and realtime_applied(attempts[-1].summary)):
            break
    return attempts


def two_process_session(out: Path, link: str, *, faults: bool = True,
                        attempts_max: int = MAX_ATTEMPTS, retry_when_realtime: bool = True,
                        serve_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """``lucy-hil serve --link LINK [serve_args]`` in a subprocess and the host in this
    process: the paper scenario up to ``attempts_max`` times (until one passes), then
    (``faults``) the host-miss scenario and a second host killed mid-run; serve is stopped
    with SIGINT. Returns what the tests look at."""
    serve = _cli("serve", str(PAPER), "--link", link, "--duration", "120",
                 "--out", str(out / "serve"), *SERVE_REALTIME, *serve_args)
    missed = None
    try:
        head, line = _read_until(serve, "host URL:", START_TIMEOUT_S)
        url = line.split("host URL:")[1].strip()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BusLoadWarning)  # CAN FD at 10 Mbit/s: > 70 %
            attempts = host_attempts(url, PAPER, out, attempts_max,
                                     retry_when_realtime=retry_when_realtime)
            load = os.getloadavg()[0]  # how busy the machine was over the paper runs
            time.sleep(RESTAND_WAIT_S)
            if faults:
                # the host stops for 50 ms mid-run (the scenario's host_miss fault)
                missed = run_host_over_link(load_scenario(HOST_MISS), out / "miss", url=url,
                                            **HOST_REALTIME)
                time.sleep(RESTAND_WAIT_S)
        if faults:
            # a second host, killed (SIGKILL, by PID) 0.2 s into its loop
            victim = _cli("run", str(PAPER), "--link", url, "--out", str(out / "victim"),
                          "--no-plots")
            try:
                _read_until(victim, "real-time loop started", START_TIMEOUT_S)
                time.sleep(0.2)
            finally:
                _stop(victim, signal.SIGKILL)
            time.sleep(0.3)  # the units' 10 ms, and the serve loop's lag, with room
        tail = _stop(serve, signal.SIGINT)
    finally:
        if serve.poll() is None:
            _stop(serve, signal.SIGKILL)
    return {"url": url, "host": attempts[-1], "attempts": attempts, "missed": missed,
            "load_avg": load,
            "serve_out": head + tail, "serve_rc": serve.returncode,
            "serve": json.loads((out / "serve" / "serve.json").read_text()),
            "mcap": out / "serve" / "run.mcap", "out": out}


@pytest.fixture(scope="module")
def pty_session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return two_process_session(tmp_path_factory.mktemp("serve_pty"), "serial://pty",
                               attempts_max=PAPER_ATTEMPTS, retry_when_realtime=False)


def assert_paper_passes_like_in_process(session: dict[str, Any]) -> None:
    """The paper scenario passed (in its one run, or in one of the session's attempts),
    with figures within the stated tolerance of the in-process run (TRACKING_TOL_DEG,
    ZMP_TOL_M); skipped only when no run kept real time on a busy machine."""
    attempts = [a.summary for a in session["attempts"]]
    sessions = session["serve"]["sessions"]
    assert len(sessions) >= len(attempts)
    report = "; ".join(f"attempt {i + 1}: {_figures(a)}; serve lag {ses['lag_us']}"
                       for i, (a, ses) in enumerate(zip(attempts, sessions, strict=False)))
    passing = [a for a in attempts if a["passed"]]
    busy = session["load_avg"] >= len(_CPUS)
    if not passing:
        if busy and not any(kept_real_time(a, ses)
                            for a, ses in zip(attempts, sessions, strict=False)):
            pytest.skip(f"no host run kept real time in {len(attempts)} attempts on this "
                        f"busy machine (1-min load average {session['load_avg']:.1f} on "
                        f"{len(_CPUS)} CPUs): {report}")
        failed = [v for v in attempts[-1]["criteria"] if v["passed"] is False]
        raise AssertionError(f"the paper scenario failed over {session['url']} in "
                             f"{len(attempts)} attempts (last: {failed}): {report}")
    host = passing[0]
    ref = run_scenario(load_scenario(PAPER), None, plots=False).summary
    for joint, fig in ref["joints"].items():
        got = host["joints"][joint]["max_abs_tracking_error_deg"]
        assert abs(got - fig["max_abs_tracking_error_deg"]) < TRACKING_TOL_DEG, (joint, report)
    for end in ("min", "max"):
        assert abs(host["zmp_x_m"][end] - ref["zmp_x_m"][end]) < ZMP_TOL_M, (end, report)


def test_host_identifies_the_served_robot_and_frames_flow(pty_session: dict[str, Any]) -> None:
    host: HostRunResult = pty_session["host"]
    assert pty_session["url"].startswith("serial:///dev/")
    assert len(host.identity.units) == 7  # identify() raised otherwise
    s = host.summary
    link = s["link"]
    periods = s["realtime"]["periods_run"]
    assert periods > 0
    # one reply per request; a reply still in flight when the loop ends is not counted
    assert link["frames_received"] >= link["frames_sent"] - 5
    assert link["frames_sent"] >= periods
    assert isinstance(link["deadline_misses"], int)
    rt = s["realtime"]
    assert {"p50", "p99", "max"} <= set(rt["latency_us"]) and rt["histogram_us"]
    assert s["air_used_kg"] is None and s["joints"]["stance_knee"]["torque_nm"]["min"] is None
    judged = {v["name"]: v["passed"] for v in s["criteria"]}
    assert judged["no_crc_errors"] is True
    n = len(pty_session["attempts"])
    assert (Path(pty_session["out"]) / f"host{n - 1}" / "summary.json").exists()


def test_serve_reports_its_statistics(pty_session: dict[str, Any]) -> None:
    assert pty_session["serve_rc"] == 0, pty_session["serve_out"]
    st = pty_session["serve"]
    assert st["stopped_by"] == "SIGINT"
    assert st["requests_served"] >= pty_session["host"].summary["link"]["frames_sent"]
    assert st["frames"]["crc_errors"] == 0
    assert st["lag_us"]["max"] >= st["lag_us"]["p99"] >= st["lag_us"]["p50"] >= 0
    # the lag's histogram (1 us bins, like the host's latency) covers every batch
    assert sum(st["lag_us"]["histogram"].values()) == st["lag_us"]["batches"] > 0
    # every request was served the moment it arrived (the loop waits on the pty) or, while
    # the loop was more than a period behind the wall clock, as it caught up
    assert st["requests_on_arrival"] + st["requests_caught_up"] == st["requests_served"]
    assert st["requests_on_arrival"] > st["requests_caught_up"]
    assert all(ses["lag_us"]["batches"] > 0 for ses in st["sessions"])  # never a silent 0
    assert st["release_s"] is not None
    assert "lag behind real time" in pty_session["serve_out"]
    # both loops held the CPUs' wake-up latency (or said why not), and say so
    held = ("CPU wake-up latency held at 0 us", "CPU wake-up latency not held (")
    setup = next(n for n in st["notes"] if n.startswith("affinity:"))
    assert setup.split("; ")[-1].startswith(held), setup
    assert pty_session["host"].summary["realtime"]["setup"]["cpu_latency"].startswith(held)
    # the log's writer held the rows while the hosts were served (the paper run's 1 160
    # rows: two full blocks of 500 at least) and encoded none of them meanwhile
    assert st["log_held_max_bytes"] >= 2 * 500 * 8 * (ROW_WIDTH + 1)
    assert st["log_rows_encoded_while_holding"] == 0


def test_units_go_safe_when_the_host_is_killed(pty_session: dict[str, Any]) -> None:
    st = pty_session["serve"]
    # the paper runs and the host-miss run, each followed by a restand, then the second
    # host's (killed)
    releases, restands = st["releases_s"], st["restands_s"]
    assert len(releases) == len(pty_session["attempts"]) + 2, st
    for i in range(len(releases) - 1):
        assert releases[i] < restands[i] < releases[i + 1], st
    victim_start = releases[-1]
    joints = ["stance_ankle", "stance_knee", "stance_hip", "swing_hip", "swing_knee",
              "swing_ankle"]
    for joint in joints:
        entries = [e for e in st["safe_state_entries"]
                   if e["unit"] == joint and e["t_s"] > victim_start]
        assert entries, f"{joint} never went safe after the kill"
        first = entries[0]  # the kill's: a restand later power-cycles it again
        assert first["since_last_request_ms"] is not None
        # Safe no later than the timeout after the host's last request (the exact 10 ms
        # hold is tested in virtual time by tests/firmware and hil_tests/scripts).
        assert 0.0 <= first["since_last_request_ms"] <= SAFE_WITHIN_MS, first
    assert "safe-state entries:" in pty_session["serve_out"]


def test_units_hold_then_go_safe_while_the_host_stops_and_recover(
        pty_session: dict[str, Any]) -> None:
    """fault_host_miss_100 over the pty: the host sends nothing for 100 periods; the
    units hold, go safe 10 ms after the last setpoints, and the host brings them back."""
    s = pty_session["missed"].summary
    st = pty_session["serve"]
    figures = _figures(s)
    assert s["link"]["host_missed_periods"] == 100, figures
    joints = list(s["joints"])
    for joint in joints:
        unit = s["units"][joint]
        assert unit["safe_state_entries"] >= 1, (joint, figures)  # the host saw it
        assert unit["safe_at_end"] is False, (joint, figures)  # and brought it back
    # serve's side: every joint unit safe within the timeout of the host's last request
    t0 = st["releases_s"][len(pty_session["attempts"])]
    t1 = st["restands_s"][len(pty_session["attempts"])]
    for joint in joints:
        entries = [e for e in st["safe_state_entries"]
                   if e["unit"] == joint and t0 < e["t_s"] < t1]
        assert entries, (joint, figures)
        assert 10.0 <= entries[0]["since_last_request_ms"] <= SAFE_WITHIN_MS, entries
    judged = {v["name"]: v["passed"] for v in s["criteria"]}
    assert judged["recovered"] is True and judged["stance_units_safe"] is True, judged


def test_serve_log_is_valid_after_sigint(pty_session: dict[str, Any]) -> None:
    path: Path = pty_session["mcap"]
    assert not list(path.parent.glob(".*.part"))  # nothing half-written left
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {ch.topic for ch in summary.channels.values()}
        n = sum(1 for _ in reader.iter_messages(topics=["/plant"]))
    assert "/plant" in topics and "/units/stance_knee" in topics and "/host" not in topics
    assert n > 1000


def test_paper_scenario_passes_over_the_pty_like_the_in_process_run(
        pty_session: dict[str, Any]) -> None:
    """In one run, no retry, where both loops ran pinned and SCHED_FIFO (PAPER_ATTEMPTS)."""
    attempts = pty_session["attempts"]
    if realtime_applied(attempts[0].summary):
        assert len(attempts) == 1
        setup = next(n for n in pty_session["serve"]["notes"] if n.startswith("affinity:"))
        assert "pinned to CPU" in setup and "SCHED_FIFO priority" in setup, setup
    assert_paper_passes_like_in_process(pty_session)


# --- CAN: python-can's virtual bus, serve in a thread, the host in this one ------------------
CAN_URL = "can://virtual/serve-two-threads?fd=1&data_bitrate=10000000"


def test_serve_and_host_over_virtual_can_in_two_threads(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER, duration_s=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        robot = ServedRobot(scenario, CAN_URL)
        stop = threading.Event()
        reports: list[Any] = []
        thread = threading.Thread(target=lambda: reports.append(
            robot.serve(30.0, stop, tmp_path / "serve")), name="serve")
        thread.start()
        try:
            host = run_host_over_link(scenario, tmp_path / "host", url=CAN_URL)
        finally:
            stop.set()
            thread.join(STOP_TIMEOUT_S)
    assert not thread.is_alive()
    report = reports[0]
    assert report.stopped_by == "stop request"
    assert host.summary["link"]["frames_received"] >= host.summary["realtime"]["periods_run"] // 2
    assert report.requests_served >= host.summary["link"]["frames_sent"] - 5
    trace = tmp_path / "serve" / CANDUMP_NAME
    db = cantools.database.load_file(str(DBC))
    assert isinstance(db, cantools.database.can.Database)
    frames = list(can.CanutilsLogReader(str(trace)))
    assert len(frames) >= host.summary["link"]["frames_received"] > 0  # both directions
    for msg in frames:
        db.decode_message(msg.arbitration_id, bytes(msg.data))


@pytest.mark.hardware
def test_paper_scenario_passes_over_socketcan_in_two_processes(tmp_path: Path) -> None:
    """Where a SocketCAN interface exists: serve on vcan0 in a subprocess, the host here,
    CAN FD with a 10 Mbit/s data phase (the 2 kHz load needs >= 9.3 Mbit/s)."""
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("no SocketCAN interface vcan0 (this kernel has no vcan module: "
                    "`ip link add vcan0 type vcan` is not available)")
    session = two_process_session(tmp_path, "can://socketcan/vcan0?fd=1&data_bitrate=10000000",
                                  faults=False)
    assert session["serve_rc"] == 0, session["serve_out"]
    assert_paper_passes_like_in_process(session)
    trace = tmp_path / "serve" / CANDUMP_NAME
    db = cantools.database.load_file(str(DBC))
    assert isinstance(db, cantools.database.can.Database)
    frames = list(can.CanutilsLogReader(str(trace)))
    assert frames
    for msg in frames:
        db.decode_message(msg.arbitration_id, bytes(msg.data))


# --- start-up checks and the TCP endpoint ---------------------------------------------------
def test_identify_says_nobody_answers() -> None:
    master, slave = os.openpty()
    try:
        with open_link(f"serial://{os.ttyname(slave)}") as link:
            with pytest.raises(LinkError, match="no robot answers"):
                identify(link, timeout_s=0.05)
    finally:
        os.close(master)
        os.close(slave)


def test_tcp_endpoint_listens_on_loopback_unless_bound() -> None:
    port = open_robot_end("tcp://:0", lambda: 0)
    try:
        assert "127.0.0.1" in port.description and "loopback only" in port.description
        assert port.host_url.startswith("tcp://127.0.0.1:")
    finally:
        port.close()
    with pytest.raises(LinkError, match="--bind"):
        open_robot_end("tcp://0.0.0.0:0", lambda: 0)
    with pytest.raises(LinkError, match="tcp:// only"):
        open_robot_end("serial://pty", lambda: 0, bind="0.0.0.0")
