"""The ``lucy-hil`` command line.

Sub-commands are registered in :data:`COMMANDS`; each gets a parser and a
function returning the process exit code. A :class:`lucy_hil.errors.LucyHilError`
raised by a command is a user mistake: it is printed as one clear line and the
command exits with status 2, never with a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from lucy_hil import __version__
from lucy_hil.errors import LucyHilError

if TYPE_CHECKING:
    from hil_tests.scenario import Scenario

#: name -> (help, add-arguments, run); filled by :func:`command`.
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None],
                          Callable[[argparse.Namespace], int]]] = {}

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
#: lucy-hil itself failed (an unexpected exception: a bug; its traceback is printed).
EXIT_INTERNAL = 3
#: What a progress line says while numba compiles (hil_tests.warm.CompileWatch).
COMPILING_NOTE = "compiling kernels… (once; `lucy-hil warm` does it ahead)"


Runner = Callable[[argparse.Namespace], int]


def command(name: str, help_text: str,
            add_arguments: Callable[[argparse.ArgumentParser], None] = lambda p: None,
            ) -> Callable[[Runner], Runner]:
    """Register a sub-command (decorator)."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = (help_text, add_arguments, run)
        return run

    return register


def _plant_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=0.5, metavar="S",
                        help="simulated time in seconds (default 0.5)")
    parser.add_argument("--pressure-bar", type=float, default=2.0, metavar="BAR",
                        help="gauge pressure held in every muscle (default 2.0)")


@command("plant-demo", "hold Lucy in its initial single-support pose with fixed muscle "
         "pressures and print what happens", _plant_demo_arguments)
def _plant_demo(args: argparse.Namespace) -> int:
    from plant.demo import run_demo

    return run_demo(duration_s=args.duration, pressure_bar=args.pressure_bar)


def _conformance_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--link", action="append", metavar="URL", dest="links",
                        help="link URL to test (repeatable; default emu://), e.g. "
                        "serial://pty, serial:///dev/ttyUSB0?baud=6000000, "
                        "can://virtual/lucy?fd=1&rate_hz=1000")
    parser.add_argument("--robot", choices=("auto", "emulated", "external"), default="auto",
                        help="who answers behind the link: auto (emulated for emu://, "
                        "serial://pty and can://virtual/*), emulated, or external")
    parser.add_argument("-k", metavar="EXPR", dest="select",
                        help="only run tests matching EXPR (pytest -k)")
    parser.add_argument("-q", "--quiet", action="store_true", help="less output")
    _junit_argument(parser, "one testcase per conformance check (pytest's own JUnit file)")


@command("conformance", "run the protocol conformance suite against a link (and the robot "
         "behind it)", _conformance_arguments)
def _conformance(args: argparse.Namespace) -> int:
    from pathlib import Path

    import pytest

    from hil_tests.conformance.harness import (
        ExternalRobot,
        check_robot_url,
        make_robot,
        robot_kind,
    )
    from lucy_hil.errors import LinkError

    _check_output_files(args, None)
    links = args.links or ["emu://"]
    for url in links:  # a bad URL, parameter or bus load is a LinkError: exit 2
        check_robot_url(url, args.robot)
    for url in links:  # and a robot that is not there, or does not answer, one line too
        if robot_kind(url, args.robot) is ExternalRobot:  # (not a test error each)
            try:
                make_robot(url, args.robot).close()
            except LucyHilError as exc:
                raise LinkError(f"{url}: no robot answers there, nothing to test: {exc}") \
                    from None
    argv = [str(Path(__file__).parent / "conformance"), "-p", "no:cacheprovider",
            "--robot", args.robot, "-q" if args.quiet else "-v"]
    for url in links:
        argv += ["--link", url]
    if args.select:
        argv += ["-k", args.select]
    if args.junitxml:
        argv += [f"--junitxml={args.junitxml}", "-o", "junit_suite_name=lucy-hil conformance"]
    code = pytest.main(argv)
    if code == pytest.ExitCode.OK:
        return EXIT_OK
    if code == pytest.ExitCode.TESTS_FAILED:
        return EXIT_FAILED
    return EXIT_BAD_INPUT


def _junit_argument(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--junitxml", metavar="FILE", default=None,
                        help=f"also write JUnit XML to FILE: {what}")


def _check_output_files(args: argparse.Namespace, out: str | None,
                        reads: Sequence[object] = (), owned: Sequence[object] = ()) -> None:
    """--junitxml and --can-trace checked before anything runs
    (:func:`hil_tests.runlog.check_output_file`): writable, not a file the command reads
    or writes itself, not the same file twice."""
    from pathlib import Path

    from hil_tests.runlog import check_output_file
    from lucy_hil.errors import ParameterError

    given = [(flag, value) for flag, value in (("--junitxml", getattr(args, "junitxml", None)),
                                               ("--can-trace", getattr(args, "can_trace", None)))
             if value is not None]
    for flag, value in given:
        check_output_file(value, flag, reads=[str(r) for r in reads], out_dir=out,
                          owned=[str(o) for o in owned])
    if len(given) == 2 and Path(given[0][1]).resolve() == Path(given[1][1]).resolve():
        raise ParameterError(f"--junitxml and --can-trace name the same file {given[0][1]}")


def _realtime_arguments(parser: argparse.ArgumentParser, who: str) -> None:
    parser.add_argument("--cpu", type=int, metavar="N", default=None,
                        help=f"pin {who} to CPU N (default: leave the affinity alone)")
    parser.add_argument("--rt-priority", type=int, metavar="P", default=None,
                        help=f"run {who} SCHED_FIFO at priority 1..99 when permitted "
                        "(default: SCHED_OTHER); reported either way")
    parser.add_argument("--no-cpu-latency-hold", action="store_false",
                        dest="hold_cpu_latency",
                        help=f"do not hold the CPUs' wake-up latency at 0 us while {who} "
                        "runs (by default it is held, when permitted: PM QoS, "
                        "/dev/cpu_dma_latency, as cyclictest does; idle CPUs then poll)")


def _check_realtime(args: argparse.Namespace) -> None:
    """--cpu / --rt-priority checked before anything is built."""
    from host_pc.realtime import check_realtime_request

    check_realtime_request(args.cpu, args.rt_priority)


def _can_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can-trace", metavar="FILE", default=None,
                        help="can:// only: also write the CAN trace through python-can's "
                        "writer for FILE's suffix (.asc, .blf, .log, .csv, .trc, ...)")
    parser.add_argument("--listener", metavar="MODULE:FACTORY", action="append",
                        default=[], dest="listeners",
                        help="can:// only: hand every CAN frame to the python-can Listener "
                        "FACTORY() makes (package.module:factory or path/to/file.py:factory, "
                        "e.g. can:Printer); repeatable")


def _live_argument(parser: argparse.ArgumentParser, paced: str) -> None:
    parser.add_argument("--live", metavar="PORT", type=int, nargs="?", const=8765,
                        default=None,
                        help="stream the run log's channels (and Lucy in 3D) to Foxglove over "
                        f"its WebSocket protocol on 127.0.0.1:PORT (default 8765; 0: any free "
                        f"port), {paced}")


def _start_live(args: argparse.Namespace, who: str, joint_names: object, body: object,
                configuration: str, **options: object) -> Any:
    """The live view --live asks for (None without it); says where to connect."""
    if args.live is None:
        return None
    from hil_tests.live import LiveView

    live = LiveView(joint_names, body, configuration, port=args.live,  # type: ignore[arg-type]
                    **options)  # type: ignore[arg-type]
    print(f"lucy-hil {who}: live view on {live.url} (Foxglove: Open connection; "
          f"{live.app_url})", flush=True)
    return live


def _can_outputs(args: argparse.Namespace, link: str) -> list[Any]:
    """--can-trace and --listener checked before anything runs; the listeners made."""
    if not (args.can_trace or args.listeners):
        return []
    from hil_tests.listeners import check_can_trace_path, load_listener
    from lucy_hil.errors import ParameterError

    if not link.startswith("can://"):
        flag = "--can-trace" if args.can_trace else "--listener"
        raise ParameterError(f"{flag} takes CAN frames: the link is {link}, not can://")
    if args.can_trace:
        from bus.link_can import CanLink
        from bus.scheme import parse_url

        check_can_trace_path(args.can_trace, CanLink.settings(parse_url(link)).fd)
    return [load_listener(name) for name in args.listeners]


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file, or the name "
                        "of a shipped one (paper_single_support, air_walk, fault_*: "
                        "hil_tests/scenarios/)")
    parser.add_argument("--link", metavar="URL", default=None,
                        help="link URL (default: the scenario's, normally emu://)")
    parser.add_argument("--seed", type=int, metavar="N", default=None,
                        help="random seed (default: the scenario's)")
    parser.add_argument("--duration", type=float, metavar="S", default=None,
                        help="simulated seconds (default: the scenario's or the gait's)")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output folder (default: out/<scenario name>)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--controller", metavar="MODULE:FACTORY", default=None,
                        help="the host's controller: a factory taking a "
                        "host_pc.port.HostContext, as package.module:factory or "
                        "path/to/file.py:factory (default: the scenario's, normally the "
                        "paper's computed torque + delta-p)")
    _can_arguments(parser)
    _live_argument(parser, "paced by virtual time: the run waits while it is ahead of the "
                   "wall clock")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", dest="settings",
                        default=[], help="change one scenario key before it is validated "
                        "(repeatable), e.g. --set model_errors.mass=0.1 --set "
                        "faults[0].at_s=0.3; what a sweep's case command uses")
    _junit_argument(parser, "one testcase per criterion, value and limit as properties")
    _realtime_arguments(parser, "the host's real-time loop (--link to an external robot)")


@command("run", "run a scenario: emulated robot + host stack, summary.json, MCAP log, "
         "figures; exit 0 when every criterion passes, 1 when one fails, 2 on bad input, 3 "
         "when lucy-hil itself fails", _run_arguments)
def _run(args: argparse.Namespace) -> int:
    from hil_tests.host_run import needs_external_robot
    from hil_tests.runlog import abandon_output, begin_output

    scenario = _load_with_settings(args)
    if args.controller is not None:
        from host_pc.port import load_controller

        load_controller(args.controller)  # a bad name is one line, before anything runs
    out = f"out/{scenario.name}" if args.out is None else args.out
    _check_output_files(args, out, _files_read(args, scenario))
    over_link = needs_external_robot(scenario.link)
    if over_link:
        if args.can_trace or args.listeners or args.live is not None:
            from lucy_hil.errors import ParameterError

            raise ParameterError("--can-trace, --listener and --live watch the robot's end: "
                                 "give them to lucy-hil serve, not to a host over a link")
        _check_realtime(args)
    elif args.cpu is not None or args.rt_priority is not None or not args.hold_cpu_latency:
        from lucy_hil.errors import ParameterError

        raise ParameterError("--cpu, --rt-priority and --no-cpu-latency-hold set up the "
                             "host's real-time loop over a link (--link to an external "
                             "robot); this run is in virtual time")
    # the folder is checked, and marked in progress, before anything runs
    for note in begin_output(out, f"lucy-hil run {scenario.name} (seed {scenario.seed})"
                             + (f" --link {scenario.link}" if over_link else "")):
        print(f"lucy-hil run: note: {note}", file=sys.stderr)
    try:
        return _run_in_folder(scenario, out, args, over_link)
    except LucyHilError:
        abandon_output(out)  # the folder as it was, unless something was written
        raise


def _files_read(args: argparse.Namespace, scenario: Scenario) -> list[object]:
    """The files a run reads: its scenario and a controller's own file."""
    from host_pc.port import factory_file

    files: list[object] = [scenario.source]
    controller = args.controller or scenario.controller
    if controller:
        files += [f for f in [factory_file(controller)] if f is not None]
    return files


def _run_in_folder(scenario: Scenario, out: str, args: argparse.Namespace,
                   over_link: bool) -> int:
    import time

    from tqdm import tqdm

    from hil_tests.results import fault_events
    from hil_tests.runner import run_scenario
    from hil_tests.summary import format_summary
    from hil_tests.testbench import Testbench
    from hil_tests.warm import CompileWatch

    if over_link:
        return _run_over_link(scenario, out, args)
    listeners = _can_outputs(args, scenario.link)
    desc = f"{scenario.name} (virtual time)"
    bar = tqdm(total=None, unit="ms", desc=desc, delay=2.0,
               leave=False, file=sys.stderr, mininterval=0.5)

    def progress(t_ns: int, end_ns: int) -> None:
        bar.total = end_ns // 1_000_000
        bar.update(t_ns // 1_000_000 - bar.n)
        if t_ns >= end_ns:  # simulated; what follows takes seconds on a long run
            bar.set_description_str(f"{scenario.name}: writing the log, summary"
                                    + ("" if args.no_plots else " and figures"))

    compile_s = [0.0]

    def compiling() -> None:
        bar.set_description_str(f"{scenario.name}: {COMPILING_NOTE}, {compile_s[0]:.0f} s so "
                                "far")

    def compiled(seconds: float) -> None:
        # the compile time is no virtual-time rate: the timer restarts after it (no ETA
        # from it); the line shows the run's progress again at its next update (the next
        # kernel to compile, usually right after, keeps the line saying so)
        compile_s[0] += seconds
        bar.unpause()
        bar.set_description_str(desc, refresh=False)

    live: list[Any] = []

    def setup(bench: Testbench) -> None:
        _warn_past_the_gait(bench)
        for listener in listeners:
            bench.add_listener(listener)
        view = _start_live(args, "run", scenario.joint_names, bench.spec.plant.body,
                           bench.spec.configuration,
                           events=lambda: fault_events(bench.events, bench.faults))
        if view is not None:
            from hil_tests.live import WAIT_FOR_CLIENT_S

            assert bench.recording is not None
            bench.recording.taps.append(view.paced_tap)
            live.append(view)
            print(f"lucy-hil run: waiting up to {WAIT_FOR_CLIENT_S:g} s for a Foxglove "
                  f"client...", flush=True)
            if not view.wait_for_client(WAIT_FOR_CLIENT_S):
                print("lucy-hil run: no client came; running (run.mcap has it all)",
                      flush=True)

    start = time.perf_counter()
    try:
        with CompileWatch(compiling, compiled):
            result = run_scenario(scenario, out, progress, plots=not args.no_plots,
                                  controller=args.controller, setup=setup)
    finally:
        bar.close()
        for view in live:
            view.close()
    print(format_summary(result.summary))
    if args.can_trace:
        from hil_tests.listeners import write_can_trace

        medium = result.bench.medium
        assert medium.trace is not None
        result.files.append(write_can_trace(args.can_trace, medium.trace,
                                            medium.trace_name or "can0"))
    data = [f for f in result.files if f.suffix != ".png"]  # summary, log, CAN trace
    print(f"wrote {', '.join(str(f) for f in data)} and "
          f"{len(result.files) - len(data)} figures to {out}/ "
          f"({time.perf_counter() - start:.1f} s)")
    _write_run_junit(args, result.summary)
    return EXIT_OK if result.passed else EXIT_FAILED


def _warn_past_the_gait(bench: Any) -> None:
    """A run longer than its gait: say what happens after the trajectory's end."""
    gait_ns = int(round(bench.trajectory.duration_s * 1e9))
    if bench.duration_ns <= gait_ns:
        return
    tail = (": nothing keeps Lucy balanced on one foot from there, she tips over"
            if bench.spec.configuration == "single_support" else "")
    print(f"lucy-hil run: warning: the run lasts {bench.duration_ns / 1e9:g} s, past the end "
          f"of the gait at {gait_ns / 1e9:g} s; the host then holds the trajectory's last "
          f"sample{tail}", file=sys.stderr, flush=True)
def _load_with_settings(args: argparse.Namespace) -> Scenario:
    """``run``'s scenario: the file, its ``--set`` changes, then --seed/--duration/--link."""
    from hil_tests.scenario import find_scenario, load_scenario, parse_scenario, read_scenario_file
    from hil_tests.sweep import apply_setting
    from lucy_hil.errors import ParameterError

    if not args.settings:
        return load_scenario(args.scenario, seed=args.seed, duration_s=args.duration,
                             link=args.link)
    keys = [text.partition("=")[0].strip() for text in args.settings]
    twice = sorted({k for k in keys if k and keys.count(k) > 1})
    if twice:  # which one was meant? (a later one would silently win)
        raise ParameterError(f"--set {twice[0]} given more than once; give each key once")
    path = find_scenario(args.scenario)
    data = read_scenario_file(path)
    for text in args.settings:
        data = apply_setting(data, text)
    return parse_scenario(data, str(path), seed=args.seed, duration_s=args.duration,
                          link=args.link)


def _write_run_junit(args: argparse.Namespace, summary: dict[str, Any]) -> None:
    if args.junitxml:
        from hil_tests.junit import run_junit, write_junit

        print(f"wrote {write_junit(args.junitxml, run_junit(summary))}")


def _run_over_link(scenario: object, out: str, args: argparse.Namespace) -> int:
    """``run --link URL`` with a robot on the other end: the host in real time."""
    from hil_tests.host_run import HostRunResult, run_host_over_link
    from hil_tests.scenario import Scenario
    from hil_tests.summary import format_summary
    from lucy_hil.errors import LinkLostError

    assert isinstance(scenario, Scenario)
    print(f"lucy-hil run: host in real time over {scenario.link}; identifying the robot...",
          flush=True)
    lost: LinkLostError | None = None
    with _compile_notice("run"):
        try:
            result = run_host_over_link(
                scenario, out, cpu=args.cpu, rt_priority=args.rt_priority,
                controller=args.controller, hold_cpu_latency=args.hold_cpu_latency,
                on_start=lambda: print("lucy-hil run: robot identified, configured; "
                                       "real-time loop started", flush=True))
        except LinkLostError as exc:  # the run's files are written: the summary says so
            lost = exc
            assert isinstance(exc.result, HostRunResult)
            result = exc.result
    print(format_summary(result.summary))
    rt = result.summary["realtime"]
    lat = rt["latency_us"]
    print(f"real time: {rt['periods_run']} periods, deadline misses {rt['deadline_misses']}, "
          f"skipped {rt['periods_skipped']}; wake-up latency p50 {lat['p50']:.1f} us, p99 "
          f"{lat['p99']:.1f} us, max {lat['max']:.1f} us; {rt['setup']['scheduler']}")
    not_judged = [v["name"] for v in result.summary["criteria"] if v["passed"] is None]
    if not_judged:
        print("not observable from the host (not judged): " + ", ".join(sorted(set(not_judged))))
    print(f"wrote {', '.join(str(f) for f in result.files)}")
    _write_run_junit(args, result.summary)
    if lost is not None:
        print(f"lucy-hil run: error: {lost}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return EXIT_OK if result.passed else EXIT_FAILED


def _compile_notice(who: str) -> Any:
    """A :class:`~hil_tests.warm.CompileWatch` printing one line when numba starts
    compiling and one when it is done (the outermost compilation only)."""
    from hil_tests.warm import CompileWatch

    return CompileWatch(
        lambda: print(f"lucy-hil {who}: {COMPILING_NOTE}", flush=True),
        lambda seconds: print(f"lucy-hil {who}: compiled in {seconds:.1f} s", flush=True))


@command("warm", "compile and cache every numba kernel a run uses (./dev's install step "
         "runs it), so the first run is as fast as the next")
def _warm(args: argparse.Namespace) -> int:
    import time

    from hil_tests.warm import warm_kernels

    start = time.perf_counter()
    print("lucy-hil warm: compiling the kernels a run uses (cached kernels load in "
          "seconds)...", flush=True)
    seconds = warm_kernels(lambda line: print(f"lucy-hil warm: {line}", flush=True))
    print(f"lucy-hil warm: done in {time.perf_counter() - start:.1f} s ({seconds:.1f} s "
          "compiling)", flush=True)
    return EXIT_OK


def _digest_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenarios", metavar="SCENARIO", nargs="*",
                        help="scenario files or shipped names to run (their seed); none: "
                        "only the fingerprint")


@command("digest", "print this machine's environment fingerprint (what a run's numbers "
         "depend on) and, for each scenario named, a docs/results.md row of its "
         "data_sha256 and log_sha256", _digest_arguments)
def _digest(args: argparse.Namespace) -> int:
    import tempfile

    from hil_tests.digest import fingerprint_json
    from hil_tests.host_run import needs_external_robot
    from hil_tests.runner import run_scenario
    from hil_tests.scenario import load_scenario
    from lucy_hil.errors import ParameterError

    scenarios = [load_scenario(name) for name in args.scenarios]  # bad names: one line
    for scenario in scenarios:  # all checked before the first row is printed
        if needs_external_robot(scenario.link):
            raise ParameterError(f"{scenario.source}: its link {scenario.link} needs a robot "
                                 "outside this process; digest runs each scenario emulated "
                                 "in process (set link = \"emu://\")")
    print(fingerprint_json(), flush=True)
    for k, scenario in enumerate(scenarios, 1):
        print(f"lucy-hil digest: running {scenario.name} ({k} of {len(scenarios)})...",
              file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory(prefix="lucy-digest-") as tmp:
            s = run_scenario(scenario, tmp, plots=False).summary
        print(f"| `{scenario.name}` | `{s['data_sha256']}` | `{s['log_sha256'][:16]}…` |",
              flush=True)
    return EXIT_OK


def _shipped(name: str) -> object:
    from hil_tests.scenario import SCENARIO_DIR

    return SCENARIO_DIR / f"{name}.toml"


def _serve_arguments(parser: argparse.ArgumentParser) -> None:
    from hil_tests.logstream import HOLD_BYTES, HOST_QUIET_NS

    parser.add_argument("scenario", metavar="SCENARIO", nargs="?",
                        default=str(_shipped("paper_single_support")),
                        help="scenario TOML file: the robot's parameters, seed and robot-side "
                        "faults (default: the paper's single-support scenario)")
    parser.add_argument("--link", metavar="URL", required=True,
                        help="where the robot answers: serial://pty (a new pty pair; its "
                        "device is printed), serial:///dev/ttyX?baud=N, tcp://:PORT "
                        "(hosts open tcp://HOST:PORT), can://INTERFACE/CHANNEL")
    parser.add_argument("--duration", type=float, metavar="S", default=None,
                        help="stop after S seconds of wall time (default: until Ctrl-C)")
    parser.add_argument("--bind", metavar="ADDR", default=None,
                        help="tcp:// only: listen address (default 127.0.0.1, loopback only)")
    parser.add_argument("--seed", type=int, metavar="N", default=None,
                        help="random seed (default: the scenario's)")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="log folder: run.mcap, serve.json, bus.log for CAN "
                        "(default: out/serve-<scenario name>)")
    parser.add_argument("--no-log", action="store_true",
                        help="write no log folder (no run.mcap, no serve.json): serve's "
                        "figures are printed at the end only")
    parser.add_argument("--log-hold", type=float, metavar="MIB", default=None,
                        help="while a host is served, the log's writer keeps up to MIB MiB "
                        "of rows unencoded (a MiB is about half a second of rows) and "
                        f"encodes them once no request came for {HOST_QUIET_NS // 10**6} "
                        "ms: its work then does not compete with the real-time pair; 0 "
                        f"encodes as the rows come (default {HOLD_BYTES >> 20})")
    _can_arguments(parser)
    _live_argument(parser, "paced by the wall clock (the loop only queues the rows)")
    _realtime_arguments(parser, "the serving loop")


def _log_hold_bytes(mib: float) -> int:
    """``--log-hold MIB`` in bytes: 0 up to half this machine's memory (ParameterError)."""
    import math
    import os

    from lucy_hil.errors import ParameterError

    half_mib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 / (1 << 20)
    if not (math.isfinite(mib) and 0 <= mib <= half_mib):
        raise ParameterError(f"--log-hold must be a number of MiB in 0..{half_mib:.0f} (half "
                             f"this machine's memory), got {mib:g}")
    return int(mib * (1 << 20))


@command("serve", "serve the emulated robot (plant, seven units, parallel bus, gateway) "
         "behind a real serial port, pty, TCP port or CAN bus, paced by the wall clock, "
         "until Ctrl-C or --duration", _serve_arguments)
def _serve(args: argparse.Namespace) -> int:
    import signal
    import threading

    from hil_tests.logstream import HOLD_BYTES
    from hil_tests.runlog import check_output_dir
    from hil_tests.scenario import load_scenario
    from hil_tests.serve import ServedRobot, check_duration
    from lucy_hil.errors import ParameterError

    _check_realtime(args)
    check_duration(args.duration, "--duration")
    scenario = load_scenario(args.scenario, seed=args.seed)
    if args.no_log and args.out is not None:
        raise ParameterError("--no-log and --out exclude each other")
    if args.no_log and args.log_hold is not None:
        raise ParameterError("--no-log and --log-hold exclude each other")
    hold_bytes = HOLD_BYTES if args.log_hold is None else _log_hold_bytes(args.log_hold)
    out = None if args.no_log else (f"out/serve-{scenario.name}" if args.out is None
                                    else args.out)
    if out is not None:
        check_output_dir(out)  # before the warm-up; marked in progress when serving starts
    _check_output_files(args, out, [scenario.source])
    listeners = _can_outputs(args, args.link)
    with _compile_notice("serve"):  # the warm-up calls every kernel once
        robot = ServedRobot(scenario, args.link, bind=args.bind)
    port = robot.port
    robot.on_problem = lambda text: print(f"lucy-hil serve: error: {text}", file=sys.stderr,
                                          flush=True)
    if listeners:
        from hil_tests.listeners import attach_listener

        for listener in listeners:
            attach_listener(port.medium, listener)
    from hil_tests.live import SERVE_ROW_PERIOD_NS

    live = _start_live(args, "serve", scenario.joint_names, robot.spec.plant.body,
                       robot.spec.configuration, groups=("units", "plant"),
                       row_period_ns=SERVE_ROW_PERIOD_NS)
    if live is not None:
        robot.recording.taps.append(live.queued_tap)
    trace_tap = None
    if args.can_trace:  # written as the frames pass (serve keeps no trace)
        from bus.link_can import CanLink
        from bus.scheme import parse_url
        from hil_tests.listeners import CanTraceTap

        trace_tap = CanTraceTap(args.can_trace, port.medium,
                                CanLink.settings(parse_url(args.link)).fd)
    print(f"lucy-hil serve: {scenario.name} robot on {port.description}", flush=True)
    for note in robot.report.notes:
        print(f"lucy-hil serve: note: {note}", flush=True)
    stop = threading.Event()

    def ready() -> None:  # the log's writer is up: a host may come at once
        print(f"lucy-hil serve: host URL: {port.host_url}", flush=True)
        print("lucy-hil serve: serving " + (f"for {args.duration:g} s" if args.duration
                                           else "until Ctrl-C"), flush=True)

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt  # a second Ctrl-C: stop now (files stay atomic)
        stop.set()
        robot.report.stopped_by = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        report = robot.serve(args.duration, stop, out, cpu=args.cpu,
                             rt_priority=args.rt_priority, on_ready=ready,
                             hold_cpu_latency=args.hold_cpu_latency,
                             log_hold_bytes=hold_bytes)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if listeners or trace_tap is not None:
            from hil_tests.listeners import stop_listeners

            stop_listeners(port.medium)  # the trace renamed into place
        if live is not None:
            live.close()
    if trace_tap is not None:
        report.files.append(trace_tap.path)
    print(report.format(), flush=True)
    if report.files:
        print(f"lucy-hil serve: wrote {', '.join(str(f) for f in report.files)}", flush=True)
    if report.log_failure is not None:  # nothing lost silently: the log is not whole
        print(f"lucy-hil serve: error: the run log is incomplete: {report.log_failure}",
              file=sys.stderr, flush=True)
        return EXIT_FAILED
    return EXIT_OK


def _sweep_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    parser.add_argument("--vary", action="append", metavar="KEY=SPEC", default=[],
                        help="a scenario key and its values (repeatable): LO:HI uniform "
                        "(needs --samples), LO:HI:STEPS a grid, A,B,C a list; KEY is a dotted "
                        "path: model_errors.mass, gait.speed_m_per_s, faults[0].at_s, seed")
    parser.add_argument("--samples", type=int, metavar="N", default=None,
                        help="draw N cases of all --vary keys together (Monte Carlo); "
                        "without it the --vary values combine as a grid")
    parser.add_argument("--sampler", choices=("lhs", "random"), default="lhs",
                        help="with --samples: lhs, a Latin hypercube (default), or random, "
                        "independent uniform points")
    parser.add_argument("--seed", type=int, metavar="S", default=None,
                        help="sweep seed: the sample and every case's seed derive from it "
                        "(default: the scenario's seed)")
    parser.add_argument("--workers", type=int, metavar="K", default=None,
                        help="local worker processes (default: the cores; with --dask local "
                        "the cluster's workers)")
    parser.add_argument("--dask", metavar="ADDRESS", default=None,
                        help="run on a Dask cluster: tcp://HOST:8786 (a running scheduler) or "
                        "local (a LocalCluster on 127.0.0.1); needs lucy-hil[dask]")
    parser.add_argument("--duration", type=float, metavar="S", default=None,
                        help="simulated seconds of every case (default: the scenario's)")
    parser.add_argument("--link", metavar="URL", default=None,
                        help="link URL of every case (default: the scenario's)")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output folder (default: out/sweep-<scenario name>); rerunning "
                        "the same command there resumes")
    parser.add_argument("--plots", action="store_true", help="write each case's figures")
    parser.add_argument("--logs", action="store_true", help="keep each case's run.mcap")
    _junit_argument(parser, "one testcase per case")


@command("sweep", "run a scenario over a grid or a Monte Carlo sample of its keys on local "
         "workers or a Dask cluster: DIR/cases/*/summary.json, results.csv, report.html; exit "
         "0 when every case passes, 1 when one fails, 2 on bad input, 3 when lucy-hil itself "
         "fails", _sweep_arguments)
def _sweep(args: argparse.Namespace) -> int:
    import signal

    def terminated(signum: int, frame: object) -> None:  # CI's cancel, `timeout`: as Ctrl-C
        raise KeyboardInterrupt

    # the workers stopped and what finished kept, as on Ctrl-C
    previous = signal.signal(signal.SIGTERM, terminated)
    try:
        return _sweep_run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _sweep_run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from tqdm import tqdm

    from hil_tests.runlog import check_output_dir
    from hil_tests.sweep import (
        CASES_DIR,
        MAX_WORKERS_PER_CORE,
        CaseRecord,
        check_sweep_folder,
        default_workers,
        finished_cases,
        lock_sweep_folder,
        plan_sweep,
        run_sweep,
    )

    if args.workers is not None and args.workers < 1:
        raise LucyHilError(f"--workers {args.workers}: must be 1 or more")
    most = MAX_WORKERS_PER_CORE * default_workers()
    if args.workers is not None and args.workers > most:
        raise LucyHilError(f"--workers {args.workers}: at most {most} here "
                           f"({MAX_WORKERS_PER_CORE} per core; each worker is a process "
                           "holding the whole simulation)")
    if args.dask is not None and not args.dask.strip():
        raise LucyHilError("--dask must name a scheduler (tcp://HOST:PORT) or local, got an "
                           "empty string")
    # checking each case takes a planner's run where pm_bar = "auto": said after 2 s
    checking = tqdm(total=None, unit="case", desc="checking the cases", delay=2.0,
                    leave=False, file=sys.stderr, mininterval=0.5)

    def checked(done: int, total: int) -> None:
        checking.total = total
        checking.update(done - checking.n)

    try:
        plan = plan_sweep(args.scenario, args.vary, samples=args.samples,
                          sampler=args.sampler, seed=args.seed, duration_s=args.duration,
                          link=args.link, plots=args.plots, logs=args.logs, progress=checked)
    finally:
        checking.close()
    out = args.out if args.out is not None else f"out/sweep-{plan.name}"
    check_output_dir(out)  # before anything runs: writable, no file in the way
    lock = lock_sweep_folder(out)  # noqa: F841 - held until this function returns
    check_sweep_folder(plan, out)  # no finished case of another plan lost
    _check_output_files(args, out, [plan.scenario_path], owned=[Path(out) / CASES_DIR])
    engine = "dask" if args.dask else "local"
    how = (f"{plan.sampler} sample" if plan.samples is not None else "grid") + (
        f" of {', '.join(plan.keys)}" if plan.keys else "")
    bar: Any = None

    started = [time.monotonic(), 0]  # when and after how many kept cases the run started

    def on_start(kept: int, todo: int, workers: int) -> None:
        nonlocal bar
        started[:] = [time.monotonic(), kept]
        where = (f"the Dask cluster at {args.dask} ({workers} worker threads)"
                 if args.dask and args.dask != "local" else
                 f"a Dask LocalCluster of {workers} workers" if args.dask else
                 f"{workers} local workers")
        print(f"lucy-hil sweep: {plan.name}, {len(plan.cases)} cases ({how}), sweep seed "
              f"{plan.seed}; {kept} finished before, {todo} to run"
              + (f" on {where}" if todo else ""), flush=True)
        bar = tqdm(total=len(plan.cases), initial=kept, unit="case", desc=plan.name,
                   file=sys.stderr, mininterval=1.0, dynamic_ncols=True,
                   disable=not sys.stderr.isatty())

    def progress(rec: CaseRecord, done: int, bad: int, total: int) -> None:
        bar.set_postfix_str(f"failed {bad}", refresh=False)
        bar.update(1)
        if bar.disable and (done == total or done % max(1, total // 10) == 0):
            # not a terminal (a CI log): a line every tenth of the sweep, with the ETA
            elapsed = time.monotonic() - started[0]
            eta = elapsed / max(done - started[1], 1) * (total - done)
            print(f"lucy-hil sweep: {done} of {total} cases done, {bad} failed, "
                  f"ETA {eta:.0f} s", file=sys.stderr, flush=True)

    try:
        result = run_sweep(plan, out, engine, workers=args.workers, address=args.dask,
                           progress=progress, on_start=on_start)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        done = len(finished_cases(plan, Path(out)))
        print(f"lucy-hil sweep: interrupted; {done} of {len(plan.cases)} cases finished and "
              f"kept in {out}/cases; rerun the same command to resume", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    n, failed, invalid = len(result.records), len(result.failed), len(result.invalid)
    judged = n - invalid
    rate = 100.0 * len(result.passed) / judged if judged else 0.0
    start = (f" (+{result.engine_start_s:.1f} s to start the cluster)"
             if result.engine_start_s >= 0.1 else "")
    print(f"lucy-hil sweep: {len(result.passed)} of {judged} cases pass ({rate:.1f} %), "
          f"{failed} fail, {invalid} invalid; ran {result.ran} in {result.run_s:.1f} s{start}, "
          f"kept {result.kept}")
    from hil_tests.report import worst_cases

    for rec, crit, margin in worst_cases(result.records)[:3]:
        which = "failed criterion" if rec.passed is False else "closest criterion"
        verdict = "FAIL" if rec.passed is False else "pass"
        print(f"  {verdict} case {rec.id}: {which} {crit} (margin {margin:.4g}): "
              f"{rec.command}")
    for rec in result.invalid[:3]:
        print(f"  invalid case {rec.id}: {rec.error}")
    if args.junitxml:
        from hil_tests.junit import sweep_junit, write_junit
        from hil_tests.sweep import plan_json

        result.files.append(write_junit(args.junitxml, sweep_junit(
            plan_json(plan, out), result.records, result.run_s)))
    print(f"wrote {', '.join(str(f) for f in result.files)}")
    if invalid:
        return EXIT_BAD_INPUT
    return EXIT_FAILED if failed else EXIT_OK


def _compare_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="OUT_A", help="a run's output folder (or its "
                        "summary.json), or a sweep's")
    parser.add_argument("b", metavar="OUT_B", help="the other run or sweep")


@command("compare", "two runs' or two sweeps' figures side by side with the differences and "
         "the digests; exit 1 when a criterion's verdict differs", _compare_arguments)
def _compare(args: argparse.Namespace) -> int:
    from hil_tests.compare import compare

    text, differs = compare(args.a, args.b)
    print(text, end="")
    return EXIT_FAILED if differs else EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lucy-hil",
        description="Firmware emulator and hardware-in-the-loop testbench for the "
        "pneumatic biped Lucy.")
    parser.add_argument("--version", action="version", version=f"lucy-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_arguments, run) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


class _ReaderMayLeave:
    """A standard stream whose reader may go away (``lucy-hil run ... | head -1``): what
    is written after that is dropped (its descriptor then points at /dev/null, so the
    interpreter's last flush does not fail either) and the command goes on, its files
    written and its exit status its own."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.gone = False

    def write(self, text: str) -> int:
        if not self.gone:
            try:
                return int(self.stream.write(text))
            except BrokenPipeError:
                self._left()
        return len(text)

    def flush(self) -> None:
        if not self.gone:
            try:
                self.stream.flush()
            except BrokenPipeError:
                self._left()

    def _left(self) -> None:
        self.gone = True
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self.stream.fileno())
            os.close(null)
        except (OSError, ValueError, AttributeError):  # no descriptor (a test's capture)
            pass

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str,
                      lineno: int, file: Any = None, line: str | None = None) -> None:
    """A warning as one line, ``lucy-hil: warning: ...`` (not Python's two lines with
    the source line that raised it)."""
    print(f"lucy-hil: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; the exit status: 0 passed, 1 a criterion failed, 2 bad input
    (or an environment that cannot be used: a file that cannot be written), 3 lucy-hil
    itself failed (a bug: its traceback is printed), 130 interrupted."""
    import warnings

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    streams = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _ReaderMayLeave(sys.stdout), _ReaderMayLeave(sys.stderr)  # type: ignore[assignment]
    shown = warnings.showwarning
    warnings.showwarning = _one_line_warning
    try:
        return int(args.run(args))
    except LucyHilError as exc:
        print(f"lucy-hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # the machine's, not the input's: a full disk, a lost device
        print(f"lucy-hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"lucy-hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - a bug: said as one, not as a failed criterion
        import traceback

        traceback.print_exc()
        mine = (" or the controller given with --controller (it runs inside)"
                if getattr(args, "controller", None) else "")
        print(f"lucy-hil {args.command}: internal error: lucy-hil itself failed{mine} (not a "
              "criterion; the traceback above says where; please report it)", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        for s in (sys.stdout, sys.stderr):
            try:
                s.flush()
            except BrokenPipeError:  # pragma: no cover - _ReaderMayLeave takes it
                pass
        sys.stdout, sys.stderr = streams
        warnings.showwarning = shown


if __name__ == "__main__":
    sys.exit(main())
