"""The conformance suite over the other links (the default run covers emu://):
serial over a pty, classic CAN and CAN FD on python-can's virtual bus, and on
SocketCAN vcan0 when this machine has it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.bus.conftest import VCAN0_SKIP

#: On the wall clock: run alone, after the parallel part of `./dev test` (pyproject).
pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[2]


def _run(*urls: str) -> subprocess.CompletedProcess[str]:
    args = [sys.executable, "-m", "pytest", str(ROOT / "hil_tests" / "conformance"), "-q",
            "-p", "no:cacheprovider", "-W", "ignore::bus.errors.BusLoadWarning"]
    for url in urls:
        args += ["--link", url]
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_conformance_over_serial_pty_and_virtual_can() -> None:
    run = _run("serial://pty", "can://virtual/conformance-fd?fd=1&rate_hz=1000",
               "can://virtual/conformance-classic?rate_hz=100")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "failed" not in run.stdout


def test_conformance_over_socketcan_vcan0() -> None:
    if VCAN0_SKIP:
        pytest.skip(VCAN0_SKIP)
    run = _run("can://socketcan/vcan0?fd=1&rate_hz=1000")
    assert run.returncode == 0, run.stdout[-3000:]
