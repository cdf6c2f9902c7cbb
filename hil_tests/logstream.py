"""A run log written while the run goes on, by a helper process: bounded memory for
``lucy-hil serve`` sessions of hours.

Encoding the MCAP log (:class:`hil_tests.runlog.RunLogWriter`: JSON per message,
zstd chunks) costs about 100 us per recorded row on the development machine
(foxglove-sdk's writer, orjson): done in the serving loop, 2000 rows a second
would take 20 % of its time, and a thread would take it from the loop through
the interpreter lock. So the serving
process only copies each full block of the recorder (:meth:`Recorder.take_full`,
500 rows, 0.25 s) and the events and CAN frames of that time into a pipe, without
ever blocking (:meth:`LogStream.pump`, once per period, writes what the pipe
takes); a helper process (``python -m hil_tests.logstream``, SCHED_IDLE (else
niced), in its own session so a terminal's Ctrl-C reaches only serve) decodes them and writes the
MCAP log and the candump trace as they come.

What an interruption leaves: the files are :class:`hil_tests.runlog.AtomicFile`
ones, renamed into place when complete. :meth:`LogStream.close` (serve stopped
by Ctrl-C, SIGTERM, ``--duration``) sends what is left and a close record and
waits for the helper to finish them (at normal priority from then on). If the serving
process dies (SIGKILL), the
helper reads end-of-file and completes the files with everything it received:
a complete, readable log up to the moment serve died. If both die, the
previous complete files stay and the half-written ``.<name>.<pid>.part`` is
removed by the next run into that folder (:func:`hil_tests.runlog.begin_output`).

If the helper cannot keep up (a machine with no idle time), up to
:data:`MAX_BUFFERED_BYTES` wait in the serving process; beyond that whole blocks
are dropped and counted (:attr:`LogStream.rows_dropped`, in ``serve.json``).

Holding (:meth:`LogStream.hold`): while a host is being served, the helper only
reads the pipe and keeps what it reads, up to ``hold_bytes`` (:data:`HOLD_BYTES`,
about two minutes of serve's rows); it encodes them once serve says the host went
quiet, at the close, or at end-of-file (serve died), and the oldest as they come
beyond ``hold_bytes``. The records are encoded in the order they came either way,
so the log's bytes do not depend on when. Why: the helper's encoding, even in the
idle class, cost the real-time pair on the 2-core development VM: with it, 94.4-96.2 %
of the host's periods saw the reply to their own request, held 98.6-99.6 %
(``bench/bench_served_loop.py --repeat 6`` against ``--log-hold 0``, alternating,
2026-12-25; docs/testbench.md, "Speed").
"""

from __future__ import annotations

import argparse
import base64
import errno
import fcntl
import json
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hil_tests.recorder import ROW_WIDTH, RunEvent, block_arrays
from lucy_hil.errors import ParameterError

if TYPE_CHECKING:
    from plant.params import BodyParams

#: Bytes of records the serving process holds for the helper before it drops blocks
#: (about 50 s of serve's log).
MAX_BUFFERED_BYTES = 64 << 20
#: Most bytes one :meth:`LogStream.pump` hands to the pipe (a few tens of us).
PUMP_BYTES = 64 << 10
#: The pipe's size asked of the kernel (Linux F_SETPIPE_SZ; its default is 64 KiB).
PIPE_BYTES = 1 << 20
#: How long :meth:`LogStream.close` waits for the helper to finish the files, s.
CLOSE_TIMEOUT_S = 600.0
#: How long the helper may take to start (imports, files opened), s.
READY_TIMEOUT_S = 60.0
#: Nice value of the helper where SCHED_IDLE is not available: idle time, not the loops'.
HELPER_NICE = 10
#: Bytes of records the helper keeps unencoded while a host is served (:meth:`LogStream.hold`):
#: 128 s of serve's rows (a row is 1 KiB, 2000 a second).
HOLD_BYTES = 256 << 20
#: Serve holds the log while a request came within this much virtual time (a host is
#: being served): longer than a host's own planned pauses (the host_miss scenario's
#: 50 ms), shorter than the stand's return (the units' 10 ms safe timeout + 200 ms).
HOST_QUIET_NS = 150_000_000

_HEADER = struct.Struct("<BI")
_ROWS, _EVENTS, _FRAMES, _HOLD, _CLOSE = 1, 2, 3, 4, 9


class LogStream:
    """The serving side of a streamed run log (module docstring).

    ``log_path``: the MCAP file; ``joint_names``, ``groups``, ``metadata`` as for
    :class:`~hil_tests.runlog.RunLogWriter`; ``candump``: ``(path, interface)`` of a
    CAN trace, or None; ``scene``: ``(body, configuration)`` of the ``/scene``
    channel (:class:`hil_tests.scene.RobotScene`), or None.
    """

    def __init__(self, log_path: str | Path, joint_names: Sequence[str], *,
                 groups: Sequence[str], metadata: dict[str, str],
                 candump: tuple[str | Path, str] | None = None,
                 scene: tuple[BodyParams, str] | None = None,
                 hold_bytes: int = HOLD_BYTES) -> None:
        if not isinstance(hold_bytes, int) or hold_bytes < 0:
            raise ParameterError(f"the run log's hold must be a whole number of bytes >= 0, "
                                 f"got {hold_bytes!r}")
        argv = [sys.executable, "-m", "hil_tests.logstream", str(log_path),
                "--joints", ",".join(joint_names), "--groups", ",".join(groups),
                "--metadata", json.dumps(metadata), "--hold-bytes", str(hold_bytes)]
        if scene is not None:  # our own child reads it: a pickle of plain dataclasses
            argv += ["--scene", base64.b64encode(pickle.dumps(scene)).decode()]
        if candump is not None:
            argv += ["--candump", str(candump[0]), "--interface", candump[1]]
        self.log_path = Path(log_path)
        self.candump_path = None if candump is None else Path(candump[0])
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, start_new_session=True)
        assert self.proc.stdin is not None
        self._fd = self.proc.stdin.fileno()
        try:
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:  # a smaller limit (/proc/sys/fs/pipe-max-size): the default
            pass
        os.set_blocking(self._fd, False)
        self._out: deque[memoryview] = deque()
        self._queued = 0
        #: Rows sent to the helper, and rows dropped because it fell too far behind.
        self.rows_sent = 0
        self.rows_dropped = 0
        #: Whether the helper was last told to hold (:meth:`hold`).
        self.holding = False
        #: Why the helper stopped early (None while it runs).
        self.failure: str | None = None

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the helper has started and opened its files (its imports must not
        compete with the first host served); :class:`ParameterError` if it failed."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        line = b""
        deadline = time.monotonic() + timeout_s
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self.abort()
                raise ParameterError(f"the run log's writer did not start within "
                                     f"{timeout_s:g} s")
            chunk = os.read(fd, 1)
            if not chunk:
                raise ParameterError(f"the run log's writer could not start: "
                                     f"{self._stderr_tail()}")
            line += chunk

    # --- the serving side: never blocks --------------------------------------------------
    def _queue(self, kind: int, *parts: bytes | memoryview) -> None:
        """One record: its header, then ``parts`` (not copied: the caller hands them over)."""
        views = [memoryview(p).cast("B") for p in parts]  # bytes, whatever the items
        length = sum(v.nbytes for v in views)
        self._out.append(memoryview(_HEADER.pack(kind, length)))
        self._out.extend(views)
        self._queued += _HEADER.size + length

    def rows(self, buf: NDArray[np.float64], t: NDArray[np.int64],
             events: Sequence[RunEvent] = (),
             frames: Sequence[tuple[Any, ...]] = ()) -> None:
        """Queue one block of rows (the recorder's row buffer and times, handed over: not
        copied, not to be changed after) with the events and CAN frames
        ``(t_ns, can.Message)`` of its time (events go before the rows of their instant)."""
        n = len(t)
        if self.failure is not None:  # the writer is gone: these rows are lost, counted
            self.rows_dropped += n
            return
        if self._queued > MAX_BUFFERED_BYTES:
            self.rows_dropped += n
            return
        if events:
            self._queue(_EVENTS, json.dumps([[e.t_ns, e.kind, e.source, dict(e.detail)]
                                             for e in events]).encode())
        if frames:
            self._queue(_FRAMES, json.dumps([_frame_record(t_ns, m) for t_ns, m, *_ in frames])
                        .encode())
        self._queue(_ROWS, struct.pack("<I", n), np.ascontiguousarray(t, np.int64).data,
                    np.ascontiguousarray(buf, np.float64).data)
        self.rows_sent += n

    @property
    def queued_bytes(self) -> int:
        """Bytes of records waiting in this process for the pipe to take them."""
        return self._queued

    def hold(self, on: bool) -> None:
        """Tell the helper to keep what comes unencoded (``on``: a host is being served)
        or to encode what it holds and what comes (module docstring, "Holding"); a
        record goes only when this changes."""
        on = bool(on)
        if on != self.holding and self.failure is None:
            self.holding = on
            self._queue(_HOLD, b"\x01" if on else b"\x00")

    def pump(self, limit: int = PUMP_BYTES) -> None:
        """Hand the pipe what it takes now (at most ``limit`` bytes); never blocks."""
        out = self._out
        while out and limit > 0 and self.failure is None:
            head = out[0]
            try:
                n = os.write(self._fd, head[:limit])
            except BlockingIOError:
                return
            except OSError as exc:  # EPIPE: the helper died
                self._failed(exc)
                return
            limit -= n
            self._queued -= n
            if n == len(head):
                out.popleft()
            else:
                out[0] = head[n:]

    def _failed(self, exc: BaseException) -> None:
        self.failure = f"the run log's writer stopped ({exc}): {self._stderr_tail()}"
        self._out.clear()
        self._queued = 0

    def _stderr_tail(self) -> str:
        try:
            assert self.proc.stderr is not None
            self.proc.wait(timeout=5)
            err = self.proc.stderr.read().decode(errors="replace").strip()
        except Exception:  # noqa: BLE001 - only for the message
            err = ""
        return err.splitlines()[-1] if err else f"exit status {self.proc.returncode}"

    # --- the end --------------------------------------------------------------------------
    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> dict[str, Any]:
        """Send the rest and the close record, wait for the helper to complete the
        files; what it wrote (``log_sha256``, ``rows``, ``candump_sha256``). Raises
        :class:`ParameterError` saying why when it failed."""
        if self.failure is None:
            self._queue(_CLOSE, b"")
            self._hurry()
            os.set_blocking(self._fd, True)
            try:
                while self._out:
                    head = self._out.popleft()
                    os.write(self._fd, head)
                assert self.proc.stdin is not None
                self.proc.stdin.close()
                self.proc.stdin = None  # communicate() below only reads
            except OSError as exc:
                self._failed(exc)
        if self.failure is not None:
            raise ParameterError(self.failure)
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            raise ParameterError(f"the run log's writer did not finish within {timeout_s:g} s"
                                 ) from None
        if self.proc.returncode != 0:
            tail = err.decode(errors="replace").strip().splitlines()
            raise ParameterError("the run log's writer failed: "
                                 + (tail[-1] if tail else f"exit status {self.proc.returncode}"))
        result: dict[str, Any] = json.loads(out.decode().strip().splitlines()[-1])
        return result

    def _hurry(self) -> None:
        """Serving has stopped: the helper need not stand aside any more. On a machine
        with no idle time (SCHED_IDLE gets none) it would otherwise take as long as the
        other jobs let it to finish what is queued, and Ctrl-C would seem to hang."""
        try:
            os.sched_setscheduler(self.proc.pid, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, 0)
        except (AttributeError, OSError):  # not permitted, or gone: it finishes anyway
            pass

    def abort(self) -> None:
        """Stop the helper without completing the files (nothing replaces the old ones)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate()


def _frame_record(t_ns: int, msg: Any) -> list[Any]:
    return [int(t_ns), msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_fd),
            bool(msg.bitrate_switch), bool(msg.error_state_indicator),
            bool(msg.is_remote_frame), bytes(msg.data).hex()]


def _frame(rec: list[Any]) -> tuple[int, Any]:
    import can

    t_ns, ident, ext, fd, brs, esi, rtr, data = rec
    return t_ns, can.Message(arbitration_id=ident, is_extended_id=ext, is_fd=fd,
                             bitrate_switch=brs, error_state_indicator=esi,
                             is_remote_frame=rtr, data=bytes.fromhex(data), check=False)


# --- the helper process ------------------------------------------------------------------------
def _read_exact(stream: Any, n: int) -> bytes | None:
    data = b""
    while len(data) < n:
        chunk = stream.read(n - len(data))
        if not chunk:
            return None
        data += chunk
    return data


def helper_main(argv: Sequence[str] | None = None) -> int:
    """Read records from stdin and write the files (module docstring); print what was
    written as one JSON line when the stream closes or ends."""
    from hil_tests.runlog import CandumpWriter, RunLogWriter

    ap = argparse.ArgumentParser(prog="python -m hil_tests.logstream")
    ap.add_argument("log")
    ap.add_argument("--joints", required=True)
    ap.add_argument("--groups", required=True)
    ap.add_argument("--metadata", default="{}")
    ap.add_argument("--candump", default=None)
    ap.add_argument("--interface", default="can0")
    ap.add_argument("--scene", default=None)
    ap.add_argument("--hold-bytes", type=int, default=HOLD_BYTES)
    args = ap.parse_args(argv)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # serve decides when the log ends
    try:  # idle time only: the serving loop and the host come first, always
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        try:
            os.nice(HELPER_NICE)
        except OSError:
            pass
    scene = None
    if args.scene is not None:
        from hil_tests.scene import RobotScene

        scene = RobotScene(*pickle.loads(base64.b64decode(args.scene)))
    log = RunLogWriter(args.log, args.joints.split(","), metadata=json.loads(args.metadata),
                       groups=args.groups.split(","), scene=scene)
    trace = None if args.candump is None else CandumpWriter(args.candump, args.interface)
    print("ready", flush=True)
    stdin = sys.stdin.buffer
    events: list[RunEvent] = []
    rows = 0

    def write(kind: int, payload: bytes) -> int:
        """Encode one record; the rows it held."""
        nonlocal events
        if kind == _EVENTS:
            events += [RunEvent(t, k, src, detail) for t, k, src, detail in
                       json.loads(payload)]
        elif kind == _FRAMES and trace is not None:
            for rec in json.loads(payload):
                trace.write(*_frame(rec))
        elif kind == _ROWS:
            (n,) = struct.unpack_from("<I", payload)
            t = np.frombuffer(payload, np.int64, n, 4)
            buf = np.frombuffer(payload, np.float64, n * ROW_WIDTH, 4 + 8 * n)
            log.write_rows(block_arrays(buf.reshape(n, ROW_WIDTH), t), events=events)
            events = []
            return n
        return 0

    held: deque[tuple[int, bytes]] = deque()  # records kept while holding, oldest first
    held_bytes = held_max = rows_while_held = 0
    holding = False
    try:
        while True:
            head = _read_exact(stdin, _HEADER.size)
            if head is None:
                break  # serve died: complete the files with what came
            kind, length = _HEADER.unpack(head)
            payload = _read_exact(stdin, length) if length else b""
            if payload is None:
                break
            if kind == _CLOSE:
                break
            if kind == _HOLD:
                holding = payload == b"\x01"
            else:
                held.append((kind, payload))
                held_bytes += length
                if holding:
                    held_max = max(held_max, held_bytes)
            # encode what is held: all of it unless holding, else the oldest beyond the bound
            while held and (not holding or held_bytes > args.hold_bytes):
                kind, payload = held.popleft()
                held_bytes -= len(payload)
                n = write(kind, payload)
                rows += n
                rows_while_held += n if holding else 0
        for kind, payload in held:  # the close, or serve died: everything held
            rows += write(kind, payload)
        held.clear()
        if events:  # after the last rows
            log.write_rows(block_arrays(np.zeros((0, ROW_WIDTH)), np.zeros(0, np.int64)),
                           events=events)
        result: dict[str, Any] = {"log_sha256": log.close(), "rows": rows,
                                  "held_max_bytes": held_max,
                                  "rows_encoded_while_holding": rows_while_held}
        if trace is not None:
            result["candump_sha256"] = trace.close()
    except BaseException:
        log.abort()
        if trace is not None:
            trace.abort()
        raise
    try:
        print(json.dumps(result), flush=True)
    except OSError as exc:  # serve died: nobody reads the answer
        if exc.errno != errno.EPIPE:
            raise
    return 0


if __name__ == "__main__":
    sys.exit(helper_main())
