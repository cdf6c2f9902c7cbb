"""The ``lucy-hil`` command line.

Sub-commands are registered in :data:`COMMANDS`; each gets a parser and a
function returning the process exit code. A :class:`lucy_hil.errors.LucyHilError`
raised by a command is a user mistake: it is printed as one clear line and the
command exits with status 2, never with a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from lucy_hil import __version__
from lucy_hil.errors import LucyHilError

#: name -> (help, add-arguments, run); filled by :func:`command`.
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None],
                          Callable[[argparse.Namespace], int]]] = {}

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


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


@command("conformance", "run the protocol conformance suite against a link (and the robot "
         "behind it)", _conformance_arguments)
def _conformance(args: argparse.Namespace) -> int:
    from pathlib import Path

    import pytest

    from hil_tests.conformance.harness import check_robot_url

    links = args.links or ["emu://"]
    for url in links:  # a bad URL, parameter or bus load is a LinkError: exit 2
        check_robot_url(url, args.robot)
    argv = [str(Path(__file__).parent / "conformance"), "-p", "no:cacheprovider",
            "--robot", args.robot, "-q" if args.quiet else "-v"]
    for url in links:
        argv += ["--link", url]
    if args.select:
        argv += ["-k", args.select]
    code = pytest.main(argv)
    if code == pytest.ExitCode.OK:
        return EXIT_OK
    if code == pytest.ExitCode.TESTS_FAILED:
        return EXIT_FAILED
    return EXIT_BAD_INPUT


def _realtime_arguments(parser: argparse.ArgumentParser, who: str) -> None:
    parser.add_argument("--cpu", type=int, metavar="N", default=None,
                        help=f"pin {who} to CPU N (default: leave the affinity alone)")
    parser.add_argument("--rt-priority", type=int, metavar="P", default=None,
                        help=f"run {who} SCHED_FIFO at priority 1..99 when permitted "
                        "(default: SCHED_OTHER); reported either way")


def _check_realtime(args: argparse.Namespace) -> None:
    """--cpu / --rt-priority checked before anything is built."""
    from host_pc.realtime import check_realtime_request

    check_realtime_request(args.cpu, args.rt_priority)


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file "
                        "(hil_tests/scenarios/*.toml)")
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
    _realtime_arguments(parser, "the host's real-time loop (--link to an external robot)")


@command("run", "run a scenario: emulated robot + host stack, summary.json, MCAP log, "
         "figures; exit 0 when every criterion passes, 1 when one fails, 2 on bad input",
         _run_arguments)
def _run(args: argparse.Namespace) -> int:
    from hil_tests.runlog import abandon_output, begin_output
    from hil_tests.scenario import load_scenario

    scenario = load_scenario(args.scenario, seed=args.seed, duration_s=args.duration,
                             link=args.link)
    if args.controller is not None:
        from host_pc.port import load_controller

        load_controller(args.controller)  # a bad name is one line, before anything runs
    out = f"out/{scenario.name}" if args.out is None else args.out
    from hil_tests.host_run import needs_external_robot

    over_link = needs_external_robot(scenario.link)
    if over_link:
        _check_realtime(args)
    # the folder is checked, and marked in progress, before anything runs
    for note in begin_output(out, f"lucy-hil run {scenario.name} (seed {scenario.seed})"
                             + (f" --link {scenario.link}" if over_link else "")):
        print(f"lucy-hil run: note: {note}", file=sys.stderr)
    try:
        return _run_in_folder(scenario, out, args, over_link)
    except LucyHilError:
        abandon_output(out)  # the folder as it was, unless something was written
        raise


def _run_in_folder(scenario: object, out: str, args: argparse.Namespace,
                   over_link: bool) -> int:
    import time

    from tqdm import tqdm

    from hil_tests.runner import run_scenario
    from hil_tests.scenario import Scenario
    from hil_tests.summary import format_summary

    assert isinstance(scenario, Scenario)
    if over_link:
        return _run_over_link(scenario, out, args)
    bar = tqdm(total=None, unit="ms", desc=f"{scenario.name} (virtual time)", delay=2.0,
               leave=False, file=sys.stderr, mininterval=0.5)

    def progress(t_ns: int, end_ns: int) -> None:
        bar.total = end_ns // 1_000_000
        bar.update(t_ns // 1_000_000 - bar.n)

    start = time.perf_counter()
    try:
        result = run_scenario(scenario, out, progress, plots=not args.no_plots,
                              controller=args.controller)
    finally:
        bar.close()
    print(format_summary(result.summary))
    data = [f for f in result.files if f.suffix != ".png"]  # summary, log, CAN trace
    print(f"wrote {', '.join(str(f) for f in data)} and "
          f"{len(result.files) - len(data)} figures to {out}/ "
          f"({time.perf_counter() - start:.1f} s)")
    return EXIT_OK if result.passed else EXIT_FAILED


def _run_over_link(scenario: object, out: str, args: argparse.Namespace) -> int:
    """``run --link URL`` with a robot on the other end: the host in real time."""
    from hil_tests.host_run import run_host_over_link
    from hil_tests.scenario import Scenario
    from hil_tests.summary import format_summary

    assert isinstance(scenario, Scenario)
    print(f"lucy-hil run: host in real time over {scenario.link}; identifying the robot...",
          flush=True)
    result = run_host_over_link(
        scenario, out, cpu=args.cpu, rt_priority=args.rt_priority,
        controller=args.controller,
        on_start=lambda: print("lucy-hil run: robot identified, configured; real-time loop "
                               "started", flush=True))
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
    return EXIT_OK if result.passed else EXIT_FAILED


def _shipped(name: str) -> object:
    from hil_tests.scenario import SCENARIO_DIR

    return SCENARIO_DIR / f"{name}.toml"


def _serve_arguments(parser: argparse.ArgumentParser) -> None:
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
                        help="log folder: run.mcap, serve.json, bus.candump for CAN "
                        "(default: out/serve-<scenario name>)")
    _realtime_arguments(parser, "the serving loop")


@command("serve", "serve the emulated robot (plant, seven units, parallel bus, gateway) "
         "behind a real serial port, pty, TCP port or CAN bus, paced by the wall clock, "
         "until Ctrl-C or --duration", _serve_arguments)
def _serve(args: argparse.Namespace) -> int:
    import signal
    import threading

    from hil_tests.runlog import check_output_dir
    from hil_tests.scenario import load_scenario
    from hil_tests.serve import ServedRobot, check_duration

    _check_realtime(args)
    check_duration(args.duration, "--duration")
    scenario = load_scenario(args.scenario, seed=args.seed)
    out = f"out/serve-{scenario.name}" if args.out is None else args.out
    check_output_dir(out)  # before the warm-up; marked in progress when serving starts
    robot = ServedRobot(scenario, args.link, bind=args.bind)
    port = robot.port
    print(f"lucy-hil serve: {scenario.name} robot on {port.description}", flush=True)
    for note in robot.report.notes:
        print(f"lucy-hil serve: note: {note}", flush=True)
    print(f"lucy-hil serve: host URL: {port.host_url}", flush=True)
    print("lucy-hil serve: serving " + (f"for {args.duration:g} s" if args.duration
                                       else "until Ctrl-C"), flush=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt  # a second Ctrl-C: stop now (files stay atomic)
        stop.set()
        robot.report.stopped_by = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        report = robot.serve(args.duration, stop, out, cpu=args.cpu,
                             rt_priority=args.rt_priority)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    print(report.format(), flush=True)
    print(f"lucy-hil serve: wrote {', '.join(str(f) for f in report.files)}", flush=True)
    return EXIT_OK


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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(args.run(args))
    except LucyHilError as exc:
        print(f"lucy-hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # output piped into e.g. `head`
        sys.stderr.close()
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"lucy-hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
