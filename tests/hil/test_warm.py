"""Compiling ahead (``lucy-hil warm``) and noticing compilation (hil_tests.warm)."""

from __future__ import annotations

import subprocess
import sys

import numba as nb
import pytest

from hil_tests.cli import COMPILING_NOTE, main
from hil_tests.warm import WARM_SCENARIOS, CompileWatch


def test_compile_watch_sees_a_compilation_once_and_not_a_compiled_call() -> None:
    @nb.njit(cache=False)
    def inner(x: complex) -> complex:
        return x * 2.0

    @nb.njit(cache=False)
    def outer(x: complex) -> complex:
        return inner(x) + 1.0

    seen: list[str] = []
    with CompileWatch(lambda: seen.append("start"),
                      lambda s: seen.append(f"end {s >= 0}")) as watch:
        assert outer(1.0) == 3.0  # outer compiles, inner inside it: one notice
        assert outer(2.0) == 5.0  # compiled: none
    assert seen == ["start", "end True"] and watch.seconds > 0
    with CompileWatch(lambda: seen.append("again")):
        outer(3.0)
        outer(4)  # an int: a new signature, compiled
    assert seen[2:] == ["again"]
    outer(5.0j)  # after the watch: not seen (its listener is gone)
    assert seen[2:] == ["again"]


def test_warm_runs_every_configuration(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["warm"]) == 0
    out = capsys.readouterr().out
    for name in WARM_SCENARIOS:
        assert f"lucy-hil warm: {name}: " in out
    assert "lucy-hil warm: done in" in out
    assert "compiling kernels" in COMPILING_NOTE


_RUN_AND_REPORT = """
from hil_tests.spec import BenchSpec
from hil_tests.testbench import Testbench
from hil_tests.warm import CompileWatch

seen = []
with CompileWatch(lambda: seen.append(1)):
    Testbench(BenchSpec(), record=True).run()
print("compiled" if seen else "cached")
"""


def test_a_second_process_compiles_nothing() -> None:
    """The paper bench in a new process loads every kernel it runs from the cache (the
    robot core's and the gateway's structref packs included: numba compiles a proxy's
    constructor per process unless a cached kernel builds it, lucy_hil.argpack). The
    first process may compile (and fill the cache); the second must not."""
    said = [subprocess.run([sys.executable, "-c", _RUN_AND_REPORT], capture_output=True,
                           text=True, check=True, timeout=900).stdout.split()[-1]
            for _ in range(2)]
    assert said[1] == "cached", said


_SERVE_LOADS = """
import gc
from numba.core.dispatcher import Dispatcher
from hil_tests.robot import PERIOD_NS
from hil_tests.scenario import load_scenario
from hil_tests.serve import ServedRobot
from hil_tests.pytest_plugin import SCENARIOS

def kernels():
    return {(d.py_func.__module__, d.py_func.__qualname__): len(d.signatures)
            for d in gc.get_objects() if isinstance(d, Dispatcher) and d.signatures}

robot = ServedRobot(load_scenario(SCENARIOS / "paper_single_support.toml"), "serial://pty")
try:
    built = kernels()
    for k in range(1, 1201):  # 0.6 s on the stand: rows, a block of the log, the probes
        robot.sched.run_until(k * PERIOD_NS)
    new = sorted(f"{m}.{q}" for (m, q), n in kernels().items() if built.get((m, q)) != n)
finally:
    robot.port.close()
print("new:" + ",".join(new))
"""


def test_serving_loads_no_kernel_its_construction_did_not() -> None:
    """A served robot loads (or, after a change of the code, compiles) every kernel it
    runs while it is being built, before it answers: the recording's too (they once
    compiled at the first row served, 1.5 s inside the first host's session, and that
    host's robot fell off). A process of its own, so that no earlier test loaded them."""
    out = subprocess.run([sys.executable, "-c", _SERVE_LOADS], capture_output=True,
                         text=True, check=True, timeout=900).stdout.split()[-1]
    assert out == "new:", out


def test_warm_says_it_is_compiling_while_it_compiles(monkeypatch: pytest.MonkeyPatch) -> None:
    """A cold cache takes minutes: warm_kernels reports the kernels compiled so far (here
    at every one: the interval set to 0) instead of staying silent."""
    import hil_tests.runner
    import hil_tests.warm as warm

    def compiles_two(*args: object, **kwargs: object) -> None:
        for k in range(2):
            @nb.njit(cache=False)
            def f(x: float, k: int = k) -> float:
                return x + k

            f(1.0)

    monkeypatch.setattr(warm, "PROGRESS_EVERY_S", 0.0)
    monkeypatch.setattr(hil_tests.runner, "run_scenario", compiles_two)
    lines: list[str] = []
    assert warm.warm_kernels(lines.append) > 0
    name = WARM_SCENARIOS[0]
    assert [line.rpartition(",")[0] for line in lines[:2]] == [
        f"{name}: compiling... 1 kernels so far", f"{name}: compiling... 2 kernels so far"]
    assert lines[2].startswith(f"{name}: compiled in ")
