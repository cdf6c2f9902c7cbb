"""Soak test: ``lucy-hil serve`` on a pty and on TCP for a long time, abused.

    .venv/bin/python bench/soak_serve.py [--minutes 10] [--links pty,tcp] [--out DIR]

Bounded (``--minutes`` of serving in all, split evenly between the links, one
after the other), loopback and ptys only, stops by itself. Each link gets its own
process (``--child``): the served robot (:class:`hil_tests.serve.ServedRobot`,
what ``lucy-hil serve`` runs, with its log streamed to ``--out``) in the main
thread, and an orchestrator thread that, until the time is up, cycles through

1. a host (``lucy-hil run`` paper scenario, a subprocess) that runs to the end;
2. a host killed (SIGKILL, by PID) 0.05..0.4 s into its loop;
3. a garbage burst: a client writes 8 KiB of random bytes and half a frame, and
   dies (closes without ending it);
4. a slow reader: a client sends 2000 IDENT_REQUESTs a second for 2 s and reads
   1 KiB every 100 ms, then reads everything (serve must drop whole replies and
   count each: what it says it sent during the phase must equal what the client
   received, what it dropped the rest);
5. a second client while a host runs (pty: a second host's link on the same
   device, refused by its lock; TCP: a second connection, closed by the endpoint);
   the first host must not notice;
6. link loss: 50 ms in which the robot's connector loses every unit, while a host
   runs (the units go safe, the host brings them back).

At the end each link prints its figures and the parent the total; the last line:

    soak: M min, P periods served, replies sent S / dropped D (slow readers received R
    of their S'), safe-state entries E (latency a..b ms after the last request),
    hosts identified at the first try H of N, lag p99 max X ms, rss growth X MB

Targets (issue 13): RSS growth <= 50 MB over 60 min, no lag sample silently empty,
every dropped reply counted, every host after a fault identifies at its first try,
units safe within 11.5 ms of every host death.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import socket
import subprocess
import sys
import tempfile
import termios
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bus.cobs_framing import CobsDecoder, CobsFraming  # noqa: E402
from bus.link import open_link  # noqa: E402
from bus.medium import lose_all  # noqa: E402
from bus.messages import REPLY_TYPES, IdentRequest  # noqa: E402
from hil_tests.pytest_plugin import SCENARIOS  # noqa: E402
from hil_tests.scenario import load_scenario  # noqa: E402
from hil_tests.serve import ServedRobot  # noqa: E402
from lucy_hil.errors import LinkError  # noqa: E402

PAPER = SCENARIOS / "paper_single_support.toml"
ROOT = Path(__file__).resolve().parents[1]
#: Units' safe timeout (20 periods) + the probe's resolution + the ISR phase, ms.
SAFE_WITHIN_MS = 11.5
#: Time for the units' 10 ms timeout and serve's 200 ms restand, with room, s.
RESTAND_S = 0.5
HOST_TIMEOUT_S = 120.0
URLS = {"pty": "serial://pty", "tcp": "tcp://:0"}
#: serve on the first CPU and every host on the second, both SCHED_FIFO 20 (each falls
#: back, and says so, where not permitted): the figures say what serve does, not how a
#: shared machine schedules it (``--no-realtime``: both SCHED_OTHER, unpinned).
_CPUS = sorted(os.sched_getaffinity(0))
SERVE_RT: dict[str, int] = {"cpu": _CPUS[0], "rt_priority": 20} if len(_CPUS) >= 2 else {}
HOST_RT: tuple[str, ...] = (("--cpu", str(_CPUS[1]), "--rt-priority", "20")
                            if len(_CPUS) >= 2 else ())


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of a process, MB (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _cli(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "hil_tests.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _wait_line(proc: subprocess.Popen[bytes], marker: str, timeout_s: float) -> str:
    assert proc.stdout is not None
    fd, seen = proc.stdout.fileno(), b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if select.select([fd], [], [], 0.2)[0]:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            seen += chunk
            if marker.encode() in seen:
                return seen.decode(errors="replace")
        elif proc.poll() is not None:
            break
    raise RuntimeError(f"no {marker!r}: {seen.decode(errors='replace')[-800:]}")


class Orchestrator:
    """The abuse cycle against one served robot (module docstring)."""

    def __init__(self, robot: ServedRobot, kind: str, seconds: float, out: Path,
                 seed: int) -> None:
        self.robot = robot
        self.kind = kind
        self.url = robot.port.host_url
        self.deadline = time.monotonic() + seconds
        self.out = out
        self.rng = random.Random(seed)
        self.stop = threading.Event()
        self.log: list[str] = []
        self.hosts: list[dict[str, Any]] = []
        self.kills_ns: list[int] = []  # virtual time of each host death / link loss
        self.slow: list[dict[str, int]] = []
        self.rss: list[tuple[float, float, float]] = []  # (t, serve MB, log writer MB)
        self.problems: list[str] = []
        self.n = 0

    # --- helpers -------------------------------------------------------------------------
    def note(self, text: str) -> None:
        line = f"[{self.kind} {time.strftime('%H:%M:%S')}] {text}"
        self.log.append(line)
        print(line, flush=True)

    def sample_rss(self) -> None:
        writer = self.robot._log.proc.pid if self.robot._log is not None else None
        self.rss.append((time.monotonic(), rss_mb(), rss_mb(writer) if writer else 0.0))

    def _host(self, tag: str) -> subprocess.Popen[bytes]:
        self.n += 1
        return _cli("run", str(PAPER), "--link", self.url, "--no-plots",
                    "--out", str(self.out / "hosts" / f"{self.n:04d}-{tag}"), *HOST_RT)

    def _finish_host(self, proc: subprocess.Popen[bytes], tag: str) -> dict[str, Any] | None:
        try:
            out, _ = proc.communicate(timeout=HOST_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate()
            self.problems.append(f"host {self.n} ({tag}) did not finish in time")
            return None
        summary_path = self.out / "hosts" / f"{self.n:04d}-{tag}" / "summary.json"
        if not summary_path.exists():
            text = (out or b"").decode(errors="replace").strip().splitlines()
            self.problems.append(f"host {self.n} ({tag}) exit {proc.returncode}: "
                                 f"{text[-1] if text else ''}")
            return None
        s = json.loads(summary_path.read_text())
        rt = s["realtime"]
        h = {"n": self.n, "tag": tag, "passed": s["passed"], "rc": proc.returncode,
             "identify_attempts": rt["identify_attempts"],
             "frames_sent": s["link"]["frames_sent"],
             "frames_received": s["link"]["frames_received"],
             "crc_errors": s["link"]["crc_errors"],
             "stale_share": rt["replies"]["stale_share"],
             "periods_skipped": rt["periods_skipped"]}
        self.hosts.append(h)
        self.note(f"host {self.n} ({tag}): passed {h['passed']}, identify attempts "
                  f"{h['identify_attempts']}, frames {h['frames_sent']}/{h['frames_received']}, "
                  f"stale share {h['stale_share']:.3f}, skipped {h['periods_skipped']}")
        return h

    def _open_raw(self) -> tuple[int, socket.socket | None]:
        """A raw client on the robot's port: a pty descriptor, or a TCP socket."""
        if self.kind == "pty":  # as a host's session starts: stale input discarded
            path = self.url.removeprefix("serial://").partition("?")[0]
            fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            termios.tcflush(fd, termios.TCIFLUSH)
            time.sleep(0.002)
            termios.tcflush(fd, termios.TCIFLUSH)
            return fd, None
        host, _, port = self.url.removeprefix("tcp://").rpartition(":")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a slow reader fills it
        sock.settimeout(2.0)
        sock.connect((host, int(port)))
        sock.setblocking(False)
        return sock.fileno(), sock

    def _close_raw(self, fd: int, sock: socket.socket | None) -> None:
        if sock is not None:
            sock.close()
        else:
            os.close(fd)

    # --- the phases ------------------------------------------------------------------------
    def host_run(self) -> None:
        self._finish_host(self._host("run"), "run")

    def host_killed(self) -> None:
        proc = self._host("killed")
        try:
            _wait_line(proc, "real-time loop started", 60)
            time.sleep(self.rng.uniform(0.05, 0.4))
        except RuntimeError as exc:
            self.problems.append(f"killed host {self.n} never started: {exc}")
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            self.kills_ns.append(self.robot.sched.now_ns)
            proc.communicate()
        self.note(f"host {self.n} killed")

    def garbage(self) -> None:
        fd, sock = self._open_raw()
        try:
            data = self.rng.randbytes(8192) + CobsFraming().encode(IdentRequest(), 7)[0][:5]
            sent = 0
            t_end = time.monotonic() + 2.0
            while sent < len(data) and time.monotonic() < t_end:
                try:
                    sent += sock.send(data[sent:]) if sock else os.write(fd, data[sent:])
                except BlockingIOError:
                    time.sleep(0.001)
        finally:
            self._close_raw(fd, sock)
        self.note("garbage burst: 8 KiB and half a frame, then the client died")

    def slow_reader(self) -> None:
        gw = self.robot.port.gateway
        medium = self.robot.port.medium
        before = (gw.requests_served, gw.stats.frames_sent, medium.dropped_units)
        fd, sock = self._open_raw()
        dec = CobsDecoder(REPLY_TYPES)
        got = errors = 0

        def take(n: int) -> int:
            nonlocal got, errors
            try:
                data = sock.recv(n) if sock else os.read(fd, n)
            except (BlockingIOError, InterruptedError):
                return 0
            for r in dec.feed(data):
                if isinstance(r, tuple):
                    got += 1
                else:
                    errors += 1
            return len(data)

        framing = CobsFraming()
        sent = 0
        try:
            os.write(fd, b"\x00") if sock is None else sock.send(b"\x00")  # end old frames
            t0 = time.monotonic()
            t_read = t0
            while time.monotonic() - t0 < 2.0:
                unit = framing.encode(IdentRequest(), 1 + sent % 60000)[0]
                try:
                    n = sock.send(unit) if sock else os.write(fd, unit)
                    sent += n == len(unit)
                except BlockingIOError:
                    pass
                if time.monotonic() - t_read > 0.1:
                    take(1024)
                    t_read = time.monotonic()
                time.sleep(0.0005)
            idle = time.monotonic()
            while time.monotonic() - idle < 0.5:  # now read everything
                if take(65536):
                    idle = time.monotonic()
                else:
                    time.sleep(0.005)
        finally:
            self._close_raw(fd, sock)
        after = (gw.requests_served, gw.stats.frames_sent, medium.dropped_units)
        served, encoded, dropped = (a - b for a, b in zip(after, before, strict=True))
        rec = {"requests": sent, "served": served, "sent": encoded - dropped,
               "dropped": dropped, "received": got, "errors": errors}
        self.slow.append(rec)
        ok = rec["sent"] == got and errors == 0 and served == sent
        if not ok:
            self.problems.append(f"slow reader: {rec}")
        self.note(f"slow reader: {rec}{'' if ok else '  <-- MISMATCH'}")

    def second_client(self) -> None:
        first = self._host("first")
        try:
            _wait_line(first, "real-time loop started", 60)
            if self.kind == "pty":  # a second host's link on the same device
                try:
                    open_link(self.url).close()
                    refused = False
                except LinkError as exc:
                    refused = "another process" in str(exc)
            else:
                fd, sock = self._open_raw()
                try:
                    assert sock is not None
                    sock.setblocking(True)
                    sock.settimeout(2.0)
                    try:
                        refused = sock.recv(1) == b""
                    except (ConnectionResetError, TimeoutError):
                        refused = False
                finally:
                    self._close_raw(fd, sock)
            if not refused:
                self.problems.append(f"second client on {self.kind} was not refused")
            self.note(f"second client refused: {refused}")
        finally:
            self._finish_host(first, "first")

    def link_loss(self) -> None:
        proc = self._host("link-loss")
        try:
            _wait_line(proc, "real-time loop started", 60)
            time.sleep(0.2)
            medium = self.robot.port.medium
            medium.fault = lose_all
            self.kills_ns.append(self.robot.sched.now_ns)
            time.sleep(0.05)
            medium.fault = None
        finally:
            self._finish_host(proc, "link-loss")
        self.note("link lost for 50 ms during a host run")

    def run(self) -> None:
        phases = [self.host_run, self.host_killed, self.garbage, self.host_run,
                  self.slow_reader, self.host_run, self.second_client, self.link_loss]
        try:
            self.sample_rss()
            last_rss = time.monotonic()
            while time.monotonic() < self.deadline:
                for phase in phases:
                    if time.monotonic() >= self.deadline:
                        break
                    phase()
                    time.sleep(RESTAND_S)
                    if time.monotonic() - last_rss > 30:
                        self.sample_rss()
                        last_rss = time.monotonic()
            self.sample_rss()
        except Exception as exc:  # noqa: BLE001 - report it, stop serving
            self.problems.append(f"orchestrator: {type(exc).__name__}: {exc}")
        finally:
            self.stop.set()


def child(kind: str, seconds: float, out: Path, seed: int) -> int:
    """One link: serve here, abuse from a thread; print the figures as JSON."""
    robot = ServedRobot(load_scenario(PAPER), URLS[kind])
    orch = Orchestrator(robot, kind, seconds, out, seed)
    print(f"[{kind}] serving at {robot.port.host_url} for {seconds:.0f} s", flush=True)
    def abuse() -> None:
        time.sleep(1.0)  # serving has started
        orch.run()

    thread = threading.Thread(target=abuse, name="soak")
    thread.start()
    report = robot.serve(None, orch.stop, out / "serve", cpu=SERVE_RT.get("cpu"),
                         rt_priority=SERVE_RT.get("rt_priority"))
    thread.join(300)
    d = report.as_dict()
    hosts = orch.hosts
    # the first safe-state entry of each joint unit after each host death or link loss,
    # before the robot is put back on its stand (a restand power-cycles the units, which
    # then time out 10 ms later waiting for a host: that entry is the restand's, not the
    # death's); a host killed in its start-up, before it released the robot, finds the
    # units safe already (they timed out after the restand) and is not counted
    latencies: list[float] = []
    missing = 0
    restands = sorted(report.restands_ns)
    for t_kill in orch.kills_ns:
        t_next = next((t for t in restands if t >= t_kill), None)
        t_prev = max((t for t in restands if t < t_kill), default=-1)
        if not any(t_prev < t <= t_kill for t in report.releases_ns):
            continue  # died before the release: nothing was running
        for unit in robot.robot.plant.joint_names:
            entry = next((e for e in report.safe_entries
                          if e.unit == unit and e.t_ns >= t_kill
                          and (t_next is None or e.t_ns < t_next)), None)
            if entry is None or entry.since_last_request_ns is None:
                missing += 1
            else:
                latencies.append(entry.since_last_request_ns / 1e6)
    empty = [s for s in d["sessions"] if not s["lag_us"]["batches"]]
    rss = orch.rss
    fig = {
        "link": kind, "minutes": report.wall_ns / 60e9, "periods": d["periods"],
        "requests_served": d["requests_served"],
        "requests_on_arrival": d["requests_on_arrival"],
        "requests_caught_up": d["requests_caught_up"], "frames": d["frames"],
        "log_rows_dropped": d["log_rows_dropped"],
        "lag_us": {k: d["lag_us"][k] for k in ("p50", "p99", "max", "batches")},
        "sessions": len(d["sessions"]), "sessions_without_lag_sample": len(empty),
        "session_lag_us": [s["lag_us"] for s in d["sessions"]],
        "hosts": len(hosts),
        # the link-loss hosts' units go safe by design (no_safe_state fails there)
        "plain_hosts": sum(h["tag"] != "link-loss" for h in hosts),
        "hosts_passed": sum(bool(h["passed"]) for h in hosts if h["tag"] != "link-loss"),
        "hosts_identified_first_try": sum(h["identify_attempts"] == 1 for h in hosts),
        "deaths": len(orch.kills_ns), "safe_latency_ms": latencies,
        "safe_missing": missing, "slow_readers": orch.slow,
        "rss_mb": {"serve_start": rss[0][1] if rss else None,
                   "serve_end": rss[-1][1] if rss else None,
                   "serve_max": max(r[1] for r in rss) if rss else None,
                   "writer_start": rss[0][2] if rss else None,
                   "writer_end": rss[-1][2] if rss else None},
        "problems": orch.problems, "stopped_by": report.stopped_by,
    }
    print("SOAK-FIGURES " + json.dumps(fig), flush=True)
    return 0


def _range(xs: list[float]) -> str:
    return f"{min(xs):.1f}..{max(xs):.1f}" if xs else "-"


def parent(args: argparse.Namespace) -> int:
    links = [k.strip() for k in args.links.split(",") if k.strip()]
    bad = [k for k in links if k not in URLS]
    if bad or not links:
        raise SystemExit(f"--links: pty and/or tcp, not {', '.join(bad) or 'nothing'}")
    if not args.minutes > 0:
        raise SystemExit(f"--minutes must be > 0, got {args.minutes}")
    out = Path(args.out or tempfile.mkdtemp(prefix="lucy-soak-"))
    seconds = args.minutes * 60 / len(links)
    figs = []
    for i, kind in enumerate(links):
        proc = subprocess.Popen([sys.executable, __file__, "--child", kind, "--seconds",
                                 str(seconds), "--out", str(out / kind), "--seed",
                                 str(args.seed + i),
                                 *(("--no-realtime",) if args.no_realtime else ())],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        assert proc.stdout is not None
        fig = None
        for raw in proc.stdout:
            line = raw.decode(errors="replace").rstrip()
            if line.startswith("SOAK-FIGURES "):
                fig = json.loads(line.removeprefix("SOAK-FIGURES "))
            else:
                print(line, flush=True)
        proc.wait(timeout=seconds + 600)
        if fig is None:
            raise SystemExit(f"[{kind}] the soak child failed (exit {proc.returncode})")
        figs.append(fig)
    for f in figs:
        lag = f["lag_us"]
        r = f["rss_mb"]
        print(f"[{f['link']}] {f['minutes']:.1f} min, {f['periods']} periods, requests "
              f"{f['requests_served']} ({f['requests_on_arrival']} on arrival, "
              f"{f['requests_caught_up']} catching up); frames "
              f"{json.dumps(f['frames'])}; log rows dropped {f['log_rows_dropped']}")
        print(f"[{f['link']}] lag p50 {lag['p50']} us, p99 {lag['p99']} us, max {lag['max']} us"
              f" over {lag['batches']} batches; {f['sessions']} host sessions, "
              f"{f['sessions_without_lag_sample']} without a lag sample")
        for i, s in enumerate(f["session_lag_us"], 1):
            print(f"[{f['link']}]   host session {i}: lag p50 {s['p50']} us, p99 {s['p99']} us, "
                  f"max {s['max']} us ({s['batches']} batches)")
        print(f"[{f['link']}] hosts {f['hosts']} (without link loss {f['plain_hosts']}, of which "
              f"passed the paper's criteria {f['hosts_passed']}; identified at the first try "
              f"{f['hosts_identified_first_try']} of {f['hosts']}); deaths {f['deaths']}, "
              f"safe within {_range(f['safe_latency_ms'])} ms of the last request "
              f"({f['safe_missing']} missing); slow readers {f['slow_readers']}")
        print(f"[{f['link']}] rss serve {r['serve_start']:.1f} -> {r['serve_end']:.1f} MB (max "
              f"{r['serve_max']:.1f}), log writer {r['writer_start']:.1f} -> "
              f"{r['writer_end']:.1f} MB; problems: {f['problems'] or 'none'}")
    periods = sum(f["periods"] for f in figs)
    sent = sum(f["frames"]["sent"] for f in figs)
    dropped = sum(f["frames"]["dropped"] for f in figs)
    slow_recv = sum(s["received"] for f in figs for s in f["slow_readers"])
    slow_sent = sum(s["sent"] for f in figs for s in f["slow_readers"])
    lat = [x for f in figs for x in f["safe_latency_ms"]]
    hosts = sum(f["hosts"] for f in figs)
    first = sum(f["hosts_identified_first_try"] for f in figs)
    entries = sum(len(f["safe_latency_ms"]) for f in figs)
    p99 = max((f["lag_us"]["p99"] or 0) for f in figs) / 1e3
    growth = max(f["rss_mb"]["serve_end"] - f["rss_mb"]["serve_start"] for f in figs)
    print(f"soak: {args.minutes:g} min, {periods} periods served, replies sent {sent} / dropped "
          f"{dropped} (slow readers received {slow_recv} of the {slow_sent} sent to them), "
          f"safe-state entries {entries} (latency {_range(lat)} ms after the last request), "
          f"hosts identified at the first try {first} of {hosts}, lag p99 max {p99:.2f} ms, "
          f"rss growth {growth:.1f} MB")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0,
                    help="serving time in all, split between the links (default 10)")
    ap.add_argument("--links", default="pty,tcp", help="pty, tcp or both (default)")
    ap.add_argument("--out", default=None, help="folder for serve's and the hosts' files")
    ap.add_argument("--seed", type=int, default=13, help="seed of the abuse (default 13)")
    ap.add_argument("--no-realtime", action="store_true",
                    help="serve and hosts SCHED_OTHER and unpinned (default: pinned, FIFO)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.no_realtime:
        global SERVE_RT, HOST_RT
        SERVE_RT, HOST_RT = {}, ()
    if args.child:
        return child(args.child, args.seconds, Path(args.out), args.seed)
    return parent(args)


if __name__ == "__main__":
    sys.exit(main())
