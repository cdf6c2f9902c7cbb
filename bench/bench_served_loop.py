"""Benchmark: the host's 2 kHz real-time loop against the emulated robot in another process.

Starts ``lucy-hil serve`` (the emulated robot: plant, seven units, parallel
bus, serial gateway, paced by the wall clock) behind a pseudo-terminal, then
runs the unchanged host stack in *this* process in real time over that tty
for ``--duration`` seconds (default 10) and prints both sides' figures: the
host loop's deadline misses, wake-up latency and compute time (p50/p99/max,
like cyclictest), and how far the served robot fell behind the wall clock.

    .venv/bin/python bench/bench_served_loop.py [--duration 10] [--scenario air_walk]
    .venv/bin/python bench/bench_served_loop.py --repeat 20 [--load]

``--repeat N`` runs a scenario (the paper's single support unless ``--scenario``) for
its own duration N times against one serve (the robot back on its stand in between)
and prints, per run, whether its criteria passed, the ZMP range, the worst tracking
error, the deadline misses and the share of periods whose telemetry did not answer
the period's own request (*stale*: an older reply or none), the host's work in its
first periods against its median (the first run on cold caches) and the host periods
skipped in the first 50 ms after the release (the start transient: the runs that failed
on their ZMP had skipped 4-17 there, those that passed mostly none); then the stale
share over all runs, those early skips of the runs that passed and failed, and, as the
last line, ``served paper runs passed: K of N``. ``--rtt N`` times N
request -> reply exchanges instead of a host, then the same exchanges between two
bare processes on a pty once serve has stopped: the floor this machine's pty and
wake-ups set. ``--load`` starts
one extra busy process (a Python loop spinning, stopped by its PID at the end) for the
whole benchmark.

Neither process is pinned nor SCHED_FIFO unless ``--cpu-pair S,H`` says so. Both
share this machine's cores (with ``--load``, the busy process too); the figures say
what this machine keeps, not what the protocol could.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil_tests.host_run import run_host_over_link  # noqa: E402
from hil_tests.pytest_plugin import scenario_path  # noqa: E402
from hil_tests.scenario import load_scenario  # noqa: E402
from lucy_hil.errors import LucyHilError  # noqa: E402

#: The scenario ``--repeat`` runs unless told otherwise.
PAPER = "paper_single_support"


def _uptime() -> str:
    """The load averages (1, 5, 15 min) and the CPU count, as uptime(1) shows them."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} CPUs"


def _wait_for_line(proc: subprocess.Popen[bytes], marker: str, timeout_s: float) -> str:
    assert proc.stdout is not None
    fd, seen, deadline = proc.stdout.fileno(), b"", time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if select.select([fd], [], [], 0.2)[0]:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            seen += chunk
            for line in seen.decode(errors="replace").splitlines():
                if marker in line:
                    return line
        elif proc.poll() is not None:
            break
    raise SystemExit(f"serve did not print {marker!r}: {seen.decode(errors='replace')}")


#: serve's ``--duration`` with ``--repeat``: longer than any benchmark; stopped at the end.
SERVE_UNTIL_STOPPED_S = 86_400.0
#: The busy process of ``--load``: one core's worth of pure-Python spinning.
BUSY_LOOP = "while True:\n    pass\n"


#: The host periods :func:`_first_periods` shows one by one.
FIRST_PERIODS = 6


def _first_periods(compute_ns: Any) -> str:
    """The host's work time in the loop's first periods it ran and the median of the
    rest, us: the first periods run on caches cold from the start-up."""
    import numpy as np

    us = np.asarray(compute_ns) / 1e3
    first = ", ".join(f"{v:.0f}" for v in us[:FIRST_PERIODS])
    rest = f"{np.median(us[FIRST_PERIODS:]):.0f}" if us.size > FIRST_PERIODS else "-"
    return f"host work in its first periods run (us): {first}; median of the rest {rest}"


#: The start transient after the release: host periods skipped in it are counted apart.
EARLY_NS = 50_000_000


def _early_skips(t_ns: Any) -> int:
    """Host periods skipped in the first :data:`EARLY_NS` after the release: the gaps
    between the recorded rows' times (ns since the release, one row per period run)."""
    import numpy as np

    from hil_tests.spec import PERIOD_NS

    t = np.asarray(t_ns, dtype=np.int64)
    t = t[(t >= 0) & (t <= EARLY_NS)]
    return int((np.diff(t) // PERIOD_NS - 1).clip(min=0).sum()) if t.size > 1 else 0


def _failed(summary: dict[str, Any]) -> str:
    """``"  failed: NAME, ..."`` naming the criteria a run failed (empty when none)."""
    names = sorted({c["name"] for c in summary["criteria"] if not c.get("passed", True)})
    return f"  failed: {', '.join(names)}" if names else ""


def _repeat(path: Path, url: str, n: int, out: Path, rt_host: dict[str, Any]) -> str:
    """Run ``path`` ``n`` times over ``url``, print each run's figures; the verdict line."""
    passed = 0
    stale: list[float] = []
    stale_periods = judged_periods = 0
    early: dict[bool, list[int]] = {True: [], False: []}
    for i in range(n):
        time.sleep(0.5)  # the units' safe timeout and serve's restand (200 ms)
        try:
            result = run_host_over_link(load_scenario(path, link=url), out / f"host{i}",
                                        **rt_host)
        except LucyHilError as exc:  # e.g. serve too far behind to answer the identify
            print(f"run {i + 1}: FAIL  {exc}", flush=True)
            continue
        s = result.summary
        passed += bool(s["passed"])
        replies = s["realtime"]["replies"]
        stale.append(replies["stale_share"])
        stale_periods += replies["older"] + replies["none"]
        judged_periods += replies["older"] + replies["none"] + replies["previous_request"]
        worst = max(j["max_abs_tracking_error_deg"] for j in s["joints"].values())
        rt = s["realtime"]
        print(f"run {i + 1}: {'PASS' if s['passed'] else 'FAIL'}  ZMP "
              f"{s['zmp_x_m']['min'] * 100:+.2f}..{s['zmp_x_m']['max'] * 100:+.2f} cm  "
              f"max tracking error {worst:.2f} deg  deadline misses {rt['deadline_misses']} "
              f"({rt['periods_skipped']} periods skipped) of {rt['periods_run']}  periods "
              f"without telemetry {s['link']['periods_without_telemetry']}  stale fraction "
              f"{rt['replies']['stale_share']:.4f}{_failed(s)}", flush=True)
        skips = _early_skips(result.arrays["t_ns"])
        early[bool(s["passed"])].append(skips)
        print(f"  {_first_periods(result.loop.compute_ns)}; host periods skipped in the "
              f"first {EARLY_NS // 1_000_000} ms after the release: {skips}", flush=True)
    share = stale_periods / max(judged_periods, 1)
    print(f"host periods skipped in the first {EARLY_NS // 1_000_000} ms after the release, "
          f"per run: passed {sorted(early[True])}, failed {sorted(early[False])}")
    if stale:
        print(f"stale fraction per run: {min(stale):.4f}..{max(stale):.4f}; over the "
              f"{len(stale)} runs that ran: {stale_periods} of {judged_periods} periods = "
              f"{share:.4f} ({1 - share:.2%} fresh)")
    else:
        print("stale fraction: no run got past the identify")
    name = "paper" if path.stem == PAPER else path.stem
    return f"served {name} runs passed: {passed} of {n}"


def _round_trips(url: str, n: int, rt_host: dict[str, Any]) -> int:
    """Time ``n`` IDENT_REQUEST -> IDENTITY exchanges: how fast serve answers a request."""
    import random

    import numpy as np

    from bus.link import open_link
    from bus.messages import IdentRequest
    from host_pc.realtime import apply_realtime

    _setup, restore = apply_realtime(rt_host.get("cpu"), rt_host.get("rt_priority"),
                                     hold_cpu_latency=rt_host["hold_cpu_latency"])
    rng = random.Random(1)
    rtt = np.zeros(n, np.int64)
    try:
        with open_link(url) as link:
            link.identify(0.5)
            for i in range(n):
                time.sleep(rng.uniform(0.5e-3, 1e-3))
                t0 = time.perf_counter_ns()
                link.exchange(IdentRequest(), 0.5)
                rtt[i] = time.perf_counter_ns() - t0
    finally:
        restore()
    print(f"round trip (us) over {n} requests: {_percentiles_us(rtt)}")
    return 0


def _percentiles_us(ns: Any) -> str:
    import numpy as np

    us = np.asarray(ns) / 1e3
    return (f"p50 {np.percentile(us, 50):.0f}, p90 {np.percentile(us, 90):.0f}, "
            f"p99 {np.percentile(us, 99):.0f}, max {us.max():.0f}")


def _pty_floor_ns(n: int) -> Any:
    """``n`` round trips over a raw pty between this process and a forked echo that
    answers each request with a reply of the serial TELEMETRY frame's size, paced as
    :func:`_round_trips` paces its requests: what the kernel's pty and the wake-ups
    of two sleeping processes cost on this machine, before serve does any work."""
    import random
    import tty

    import numpy as np

    from bus.cobs_framing import CobsFraming
    from bus.endpoint import Endpoint
    from bus.messages import SPECS, MsgType

    def frame_bytes(role: str, mtype: MsgType) -> int:
        image = np.zeros(SPECS[mtype].image_len, np.uint16)
        return sum(len(u) for u in Endpoint(CobsFraming(), role).encode_image(mtype, image)[1])

    request = b"\1" * frame_bytes("host", MsgType.SETPOINTS)
    reply = b"\2" * frame_bytes("robot", MsgType.TELEMETRY)
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    pid = os.fork()
    if pid == 0:  # the echo: read a whole request, answer it; b"q" ends it
        try:
            os.close(slave)
            got = 0
            while True:
                select.select([master], [], [])
                data = os.read(master, 4096)
                if not data or data.endswith(b"q"):
                    break
                got += len(data)
                while got >= len(request):
                    got -= len(request)
                    os.write(master, reply)
        finally:
            os._exit(0)
    os.close(master)
    rng = random.Random(1)
    rtt = np.zeros(n, np.int64)
    try:
        for i in range(n):
            time.sleep(rng.uniform(0.5e-3, 1e-3))
            t0 = time.perf_counter_ns()
            os.write(slave, request)
            got = 0
            while got < len(reply):
                select.select([slave], [], [])
                got += len(os.read(slave, 4096))
            rtt[i] = time.perf_counter_ns() - t0
        os.write(slave, b"q")
    finally:
        os.close(slave)  # the echo then reads an error and ends, whatever happened here
        os.waitpid(pid, 0)
    return rtt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="host loop, seconds")
    ap.add_argument("--scenario", default=None,
                    help="shipped scenario or TOML path (default: air_walk; with --repeat "
                    f"{PAPER})")
    ap.add_argument("--repeat", type=int, default=0, metavar="N",
                    help="run the scenario (its own duration) N times; print the pass rate")
    ap.add_argument("--load", action="store_true",
                    help="start one extra busy process (a spinning Python loop) meanwhile")
    ap.add_argument("--link", default="serial://pty", metavar="URL",
                    help="where serve answers (serial://pty, tcp://:0)")
    ap.add_argument("--rtt", type=int, default=0, metavar="N",
                    help="measure N request -> reply round trips (IDENT_REQUEST, one every "
                    "0.5..1 ms at a random phase) instead of running a host")
    ap.add_argument("--no-serve-log", action="store_true",
                    help="serve with --no-log (no run log written while serving)")
    ap.add_argument("--log-hold", type=float, default=None, metavar="MIB",
                    help="serve's --log-hold (default: serve's; 0: its log encoded while "
                    "the host is served)")
    ap.add_argument("--no-cpu-latency-hold", action="store_false", dest="hold_cpu_latency",
                    help="serve and the host without holding the CPUs' wake-up latency at "
                    "0 us (their --no-cpu-latency-hold)")
    ap.add_argument("--cpu-pair", default="none", metavar="S,H",
                    help="CPUs for serve and the host (SCHED_FIFO 20 each); default 'none': "
                    "affinity and scheduling left alone")
    args = ap.parse_args()
    if args.scenario is None:
        args.scenario = PAPER if args.repeat else "air_walk"
    rt_serve: list[str] = []
    rt_host: dict[str, Any] = {"hold_cpu_latency": args.hold_cpu_latency}
    if args.cpu_pair != "none":
        cs, ch = (int(c) for c in args.cpu_pair.split(","))
        rt_serve = ["--cpu", str(cs), "--rt-priority", "20"]
        rt_host.update(cpu=ch, rt_priority=20)
    path = scenario_path(args.scenario)
    out = Path(tempfile.mkdtemp(prefix="lucy-served-"))
    busy = None
    if args.load:
        busy = subprocess.Popen([sys.executable, "-c", BUSY_LOOP])
        print(f"load: one busy process (pid {busy.pid})")
    print(f"uptime before: {_uptime()}", flush=True)
    serve = subprocess.Popen(
        [sys.executable, "-m", "hil_tests.cli", "serve", str(path), "--link", args.link,
         # --repeat: until this script stops it (SIGINT), however long the runs take
         "--duration", str(SERVE_UNTIL_STOPPED_S if args.repeat else args.duration + 30),
         *(("--no-log",) if args.no_serve_log else ("--out", str(out / "serve"))),
         *(() if args.log_hold is None else ("--log-hold", f"{args.log_hold:g}")),
         *(() if args.hold_cpu_latency else ("--no-cpu-latency-hold",)),
         *rt_serve],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        url = _wait_for_line(serve, "host URL:", 60).split("host URL:")[1].strip()
        print(f"runs against: lucy-hil serve (pid {serve.pid}) at {url}")
        if args.rtt:
            _round_trips(url, args.rtt, rt_host)
        elif args.repeat:
            verdict = _repeat(path, url, args.repeat, out, rt_host)
        else:
            scenario = load_scenario(path, duration_s=args.duration, link=url)
            result = run_host_over_link(scenario, out / "host", **rt_host)
    finally:
        if serve.poll() is None:
            os.kill(serve.pid, signal.SIGINT)
        tail = (serve.communicate(timeout=60)[0] or b"").decode(errors="replace")
        if busy is not None:
            os.kill(busy.pid, signal.SIGKILL)
            busy.wait()
        print(f"uptime after: {_uptime()}", flush=True)
    if args.rtt:  # serve stopped: the machine as it was before
        from host_pc.realtime import hold_cpu_wake_latency

        held, release = (hold_cpu_wake_latency() if args.hold_cpu_latency
                         else ("CPU wake-up latency not held", lambda: None))
        try:
            floor = _pty_floor_ns(args.rtt)
        finally:
            release()
        print(f"the floor, serve stopped: the same exchanges between two bare Python "
              f"processes on a pty (a SETPOINTS-sized request, a TELEMETRY-sized reply, "
              f"each side sleeping in select; {held}): {_percentiles_us(floor)}")
        return 0
    if args.repeat:
        print(_served_robot(out, tail))
        print(f"figures and logs in {out}")
        print(verdict)  # the last line
        return 0
    rt = result.summary.get("realtime", {})
    link = result.summary["link"]
    print(f"host loop: {result.loop.periods_run} periods, deadline misses "
          f"{link['deadline_misses']}, skipped {result.loop.periods_skipped}")
    print("host wake-up latency (us): " + json.dumps(rt.get("latency_us")))
    print("host compute (us): " + json.dumps(rt.get("compute_us")))
    print(f"stale telemetry joint-periods: {link['stale_periods']}")
    rep = rt.get("replies", {})
    print(f"host telemetry answering the previous request: {rep.get('previous_request')}, "
          f"an older one: {rep.get('older')}, none new: {rep.get('none')}; "
          f"stale fraction {rep.get('stale_share', float('nan')):.4f}")
    print(_served_robot(out, tail))
    print(f"figures and logs in {out}")
    return 0


def _served_robot(out: Path, tail: str) -> str:
    """serve's figures (serve.json, written when it stopped), or its output's end."""
    serve_json = out / "serve" / "serve.json"
    if not serve_json.exists():
        return "served robot (its output):\n" + tail[-2000:]
    s = json.loads(serve_json.read_text())
    lag = dict(s["lag_us"])
    hist = {int(k): v for k, v in lag.pop("histogram").items()}
    total = max(sum(hist.values()), 1)
    lag["share_up_to_100us"] = round(sum(v for k, v in hist.items() if k <= 100) / total, 4)
    lag["share_from_1ms"] = round(hist.get(1000, 0) / total, 5)
    return "served robot: " + json.dumps({"real_time_factor": s["real_time_factor"],
                                          "cpu_share": s.get("cpu_share"),
                                          "lag_us": lag,
                                          "requests_served": s.get("requests_served"),
                                          "on_arrival": s.get("requests_on_arrival"),
                                          "caught_up": s.get("requests_caught_up")})


if __name__ == "__main__":
    sys.exit(main())
