"""The lucy-hil command line: version, help, exit codes, no tracebacks for user mistakes."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hil_tests.cli import main
from hil_tests.runlog import IN_PROGRESS_NAME
from hil_tests.scenario import SCENARIO_DIR
from lucy_hil import __version__


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil_tests.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_version_and_help() -> None:
    res = run("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"lucy-hil {__version__}"
    res = run("--help")
    assert res.returncode == 0 and "plant-demo" in res.stdout


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: lucy-hil" in capsys.readouterr().out


def test_bad_input_is_one_clear_line_not_a_traceback() -> None:
    res = run("plant-demo", "--pressure-bar", "9")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "--pressure-bar must be within 0..3.5 bar gauge" in res.stderr
    res = run("plant-demo", "--duration", "abc")
    assert res.returncode == 2 and "invalid float value" in res.stderr


def test_plant_demo_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plant-demo", "--duration", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "stance_knee" in out and "air mass change with closed valves: 0.000e+00 kg" in out
    assert "has fallen" not in out  # 0.1 s: still standing


def test_plant_demo_says_when_lucy_has_fallen(capsys: pytest.CaptureFixture[str]) -> None:
    """Held by fixed pressures she tips over within a second and a half; past half a turn
    the model (no joint stops) is no robot: said once."""
    assert main(["plant-demo", "--duration", "2"]) == 0
    assert capsys.readouterr().out.count("a joint past half a turn: Lucy has fallen") == 1


# --- bad input: the table in docs/testbench.md, "Bad input on the command line" ------------
DOC = Path(__file__).parents[1] / "docs" / "testbench.md"
_ROW = re.compile(r"^\| `(?P<cmd>[^`]+)` \| (?P<code>\d+) \| `(?P<msg>[^`]+)` \|$")


def _edge_rows() -> list[tuple[str, int, str]]:
    text = DOC.read_text()
    table = text.split("<!-- cli-edges:begin -->")[1].split("<!-- cli-edges:end -->")[0]
    rows = [m.groups() for line in table.splitlines() if (m := _ROW.match(line))]
    assert len(rows) == sum(line.startswith("| `") for line in table.splitlines())
    return [(cmd, int(code), msg) for cmd, code, msg in rows]


EDGE_ROWS = _edge_rows()


@pytest.fixture(scope="module")
def edge_paths(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("cli_edges")
    (root / "file").write_text("x")
    (root / "dir").mkdir()
    os.mkfifo(root / "fifo")
    (root / "big.toml").write_bytes(b"#" * (2 << 20))
    (root / "binary.toml").write_bytes(b"\xff\xfe\x00name = 1\n")
    (root / "unreadable.toml").write_text("name = 'x'\n")
    (root / "unreadable.toml").chmod(0)
    busy = root / "busy"
    busy.mkdir()
    start = Path("/proc/1/stat").read_text().rpartition(")")[2].split()[19]
    (busy / IN_PROGRESS_NAME).write_text(json.dumps({"pid": 1, "process_start": start,
                                                     "what": "a test's stand-in"}))
    paper = SCENARIO_DIR / "paper_single_support.toml"
    (root / "copy.toml").write_bytes(paper.read_bytes())  # a scenario a bad flag must not touch
    text = paper.read_text()
    assert 'link = "emu://"' in text
    (root / "linked.toml").write_text(text.replace('link = "emu://"',
                                                   'link = "tcp://127.0.0.1:1"'))
    (root / "inway" / "run.mcap").mkdir(parents=True)  # a folder where a file goes
    (root / "dangling").symlink_to(root / "nowhere")
    (root / "ctl.py").write_text("def boom(context):\n    raise RuntimeError('no')\n")
    return {"paper": str(paper), "copy": str(root / "copy.toml"),
            "linked": str(root / "linked.toml"), "inway": str(root / "inway"),
            "dangling": str(root / "dangling"), "long": str(root / ("a" * 300)),
            "ctl": str(root / "ctl.py"),
            "file": str(root / "file"), "dir": str(root / "dir"), "fifo": str(root / "fifo"),
            "missing": str(root / "missing.toml"), "big": str(root / "big.toml"),
            "binary": str(root / "binary.toml"), "unreadable": str(root / "unreadable.toml"),
            "busy": str(busy), "root": str(root)}


@pytest.mark.parametrize(("command", "code", "message"), EDGE_ROWS,
                         ids=[row[0] for row in EDGE_ROWS])
def test_bad_input_is_one_line_and_exit_2(command: str, code: int, message: str,
                                          edge_paths: dict[str, str], tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str],
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    if "{unreadable}" in command and os.geteuid() == 0:
        pytest.skip("root reads a file without read permission")
    paths = {**edge_paths, "tmp": str(tmp_path / "out")}
    monkeypatch.chdir(tmp_path)  # defaults (out/...) land here
    argv = shlex.split(command.format(**paths))
    try:
        got = main(argv)
    except SystemExit as exc:  # argparse's own errors
        got = int(exc.code or 0)
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err
    assert message.format(**paths) in err, err
    assert sum(1 for line in err.splitlines() if ": error: " in line) == 1, err
    if "{tmp}" in command:  # the folder was marked in progress, then given back as it was
        assert not (tmp_path / "out" / IN_PROGRESS_NAME).exists()


def test_a_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    from hil_tests.scenario import load_scenario

    text = (SCENARIO_DIR / "paper_single_support.toml").read_bytes()
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + text)
    assert load_scenario(tmp_path / "bom.toml").name == \
        load_scenario(SCENARIO_DIR / "paper_single_support.toml").name


def test_a_reader_that_leaves_does_not_change_the_outcome(tmp_path: Path) -> None:
    """``lucy-hil run ... | head -1``: the run goes on when stdout's reader is gone, writes
    its files and exits with its own status (the paper's criteria fail in 10 ms)."""
    junit = tmp_path / "junit.xml"
    proc = subprocess.Popen([sys.executable, "-m", "hil_tests.cli", "run", "paper_single_support",
                             "--duration", "0.01", "--no-plots", "--out", str(tmp_path / "o"),
                             "--junitxml", str(junit)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before the run prints anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 1, err  # a failed criterion, not 0
    assert "Traceback" not in err and "BrokenPipe" not in err
    assert junit.is_file() and (tmp_path / "o" / "summary.json").is_file()


def test_reader_may_leave_drops_what_comes_after() -> None:
    from hil_tests.cli import _ReaderMayLeave

    class Pipe:
        def __init__(self) -> None:
            self.text = ""
            self.closed_after = 1

        def write(self, text: str) -> int:
            if self.closed_after == 0:
                raise BrokenPipeError
            self.closed_after -= 1
            self.text += text
            return len(text)

        def flush(self) -> None:
            if self.closed_after == 0:
                raise BrokenPipeError

    pipe = Pipe()
    stream = _ReaderMayLeave(pipe)
    assert stream.write("a") == 1 and not stream.gone
    assert stream.write("bc") == 2 and stream.gone  # dropped, no exception
    stream.flush()
    assert pipe.text == "a"


@pytest.mark.parametrize(("error", "code", "says"), [
    (RuntimeError("a bug"), 3, "internal error: lucy-hil itself failed"),
    (OSError(28, "No space left on device"), 2, "error: [Errno 28] No space left on device"),
])
def test_what_is_not_a_user_mistake_is_not_a_failed_criterion(
        error: Exception, code: int, says: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 1 means a criterion failed: a bug is 3 (its traceback printed), a machine that
    cannot write is 2 with one line."""
    from hil_tests import cli

    def fails(args: object) -> int:
        raise error

    help_text, arguments, _run = cli.COMMANDS["compare"]
    monkeypatch.setitem(cli.COMMANDS, "compare", (help_text, arguments, fails))
    assert main(["compare", "a", "b"]) == code
    err = capsys.readouterr().err
    assert says in err
    assert ("Traceback" in err) == (code == 3)


def test_a_failed_log_write_is_the_machine_s_error(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """foxglove's writer reports a write that failed (a full disk) as its own RuntimeError:
    it reaches the command line as an OSError naming the file."""
    from hil_tests import runlog
    from hil_tests.recorder import Recorder

    def full(self: object) -> str:
        raise RuntimeError("FoxgloveError: MCAP error: I/O error from writing: No space left "
                           "on device (os error 28)")

    monkeypatch.setattr(runlog.RunLogWriter, "close", full)
    path = tmp_path / "run.mcap"
    with pytest.raises(OSError, match=r"cannot write .*run\.mcap: .*No space left"):
        names = [f"j{k}" for k in range(6)]
        runlog.write_run_log(path, Recorder(names).as_arrays(), names)
    assert not path.exists()
