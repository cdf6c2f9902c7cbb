"""Output folders (docs/testbench.md, "Output folders"): a run marks its folder in progress,
a killed run's mark and half-written files are found by the next run, an earlier run's
files are never lost silently nor taken for this run's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil_tests.pytest_plugin import SCENARIOS
from hil_tests.runlog import (
    IN_PROGRESS_NAME,
    MANIFEST_NAME,
    AtomicFile,
    begin_output,
    end_output,
)
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario

PAPER = SCENARIOS / "paper_single_support.toml"
ROOT = Path(__file__).parents[2]


def test_a_killed_rerun_leaves_its_mark_beside_the_earlier_result(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    first = run_scenario(load_scenario(PAPER), out, plots=False)
    before = (out / "summary.json").read_bytes()
    assert not (out / IN_PROGRESS_NAME).exists()
    assert json.loads((out / MANIFEST_NAME).read_text()) == ["run.mcap", "summary.json"]
    # a rerun with another seed, killed (SIGKILL, by PID) while it simulates
    proc = subprocess.Popen([sys.executable, "-m", "hil_tests.cli", "run", str(PAPER),
                             "--seed", "7", "--out", str(out), "--no-plots"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (out / IN_PROGRESS_NAME).exists() and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    mark = json.loads((out / IN_PROGRESS_NAME).read_text())
    assert mark["pid"] == proc.pid and "seed 7" in mark["what"]
    assert (out / "summary.json").read_bytes() == before  # the earlier result, intact
    # a half-written file of a killed writer, as an interrupted MCAP write leaves one
    part = AtomicFile(out / "run.mcap")
    part.file.close()
    stale = part.tmp_path.with_name(f".run.mcap.{proc.pid}.part")
    part.tmp_path.rename(stale)
    notes = begin_output(out, "the next run")
    assert any(f"pid {proc.pid}" in n and "did not finish" in n for n in notes), notes
    assert any("half-written" in n for n in notes), notes
    assert not stale.exists()
    again = run_scenario(load_scenario(PAPER), out, plots=False)
    assert again.summary["log_sha256"] == first.summary["log_sha256"]
    assert not (out / IN_PROGRESS_NAME).exists()


def test_files_an_earlier_run_wrote_and_this_one_did_not_are_removed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    begin_output(out, "an earlier run")
    for name in ("summary.json", "run.mcap", "bus.candump"):
        (out / name).write_text(name)
    end_output(out, [out / n for n in ("summary.json", "run.mcap", "bus.candump")])
    (out / "notes.txt").write_text("the user's own")
    begin_output(out, "a later run")
    assert begin_output(out, "the same run again") == []  # the same process: no notes
    (out / "summary.json").write_text("new")
    (out / "run.mcap").write_text("new")
    end_output(out, [out / "summary.json", out / "run.mcap"])
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "notes.txt", "run.mcap",
                                                     "summary.json"]


def test_a_killed_serve_s_log_writer_keeps_the_folder_until_it_is_done(tmp_path: Path) -> None:
    """serve's log writer outlives a killed serve to finish the log: the next command
    into the folder is refused while it lives (it would rename its file over the new
    run's), and accepted once it is gone."""
    import pytest

    from hil_tests.runlog import add_output_helper, check_output_dir
    from lucy_hil.errors import ParameterError

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a pid whose process is gone: the killed serve
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        begin_output(tmp_path, "lucy-hil serve (a test's)")
        add_output_helper(tmp_path, writer.pid)
        mark = json.loads((tmp_path / IN_PROGRESS_NAME).read_text())
        assert [h["pid"] for h in mark["helpers"]] == [writer.pid]
        mark["pid"] = gone.pid  # as the killed serve left it
        (tmp_path / IN_PROGRESS_NAME).write_text(json.dumps(mark))
        with pytest.raises(ParameterError, match=f"log writer \\(pid {writer.pid}\\)"):
            check_output_dir(tmp_path)
    finally:
        writer.kill()
        writer.wait()
    assert check_output_dir(tmp_path) == tmp_path  # the writer is done: the folder is free
