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
