"""The live view: a run's log channels streamed to Foxglove while it runs (``--live``).

:class:`LiveView` serves Foxglove's WebSocket protocol (foxglove-sdk, subprotocol
``foxglove.sdk.v1``) on loopback, default port :data:`DEFAULT_PORT` (the one the
Foxglove app opens by default): open the printed ``ws://127.0.0.1:PORT`` with
"Open connection" in Foxglove, or its app link. The channels are those of
``run.mcap`` (:class:`hil_tests.runlog.RunLog`, the same schemas and messages:
``/host``, ``/plant``, ``/units/<unit>``, ``/events``, ``/log``, ``/scene``), so the
shipped layout (``hil_tests/foxglove/lucy_layout.json``) shows a live run and a
recorded one alike. Message times are the recording's (virtual ns since the
release in ``run``; since serve started in ``serve``), and the server
broadcasts that time (Foxglove's clock follows it).

Rows come from the run's recording (:meth:`hil_tests.recording.RunRecording.taps`)
and are sent in batches of :data:`BATCH_NS` of recording time:

* ``lucy-hil run --live`` (:meth:`LiveView.paced_tap`): the run starts when a
  client subscribes (or after :data:`WAIT_FOR_CLIENT_S` without one); on the bench's thread,
  paced by virtual time: a batch is sent when the bench has run it, and the bench
  waits while its virtual time is ahead of the wall clock since the first row
  (it runs at most real time; it cannot run faster than it computes). The
  waiting changes nothing the run records: it stays bit-identical.
* ``lucy-hil serve --live`` (:meth:`LiveView.queued_tap`): serve's loop only
  queues a row every :data:`SERVE_ROW_PERIOD_NS` (its wall-clock pacing is
  untouched: ~19 us to copy a row, ~1 us a period on average); a thread sends what
  is queued every :data:`BATCH_NS` of wall time. Encoding a row's messages takes
  ~0.5 ms of the interpreter, so all 2000 a second would take serve's loop the
  lock for most of every second: live, serve sends 100 rows a second (the scene's
  rate; ``run.mcap`` keeps them all, and the safe-state changes exactly).

Nothing is sent to any address but loopback.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from hil_tests.recorder import SIGNALS, TIME_COLUMN, RunEvent
from hil_tests.runlog import FoxgloveSink, RunLog
from hil_tests.scene import RobotScene
from lucy_hil.errors import ParameterError
from plant.params import BodyParams

#: The Foxglove app's default WebSocket port.
DEFAULT_PORT = 8765
#: Loopback only.
HOST = "127.0.0.1"
#: ``run --live`` waits this long for a client before it runs without one, s.
WAIT_FOR_CLIENT_S = 15.0
#: Rows are sent in batches of this much recording time, ns.
BATCH_NS = 20_000_000
#: ``serve --live`` sends the rows at multiples of this much robot time, ns (100 Hz).
SERVE_ROW_PERIOD_NS = 10_000_000
#: The server stays up this long after the last batch so that clients get it (the SDK
#: sends from its own threads and drops what is queued when it stops), s.
LINGER_S = 0.5

Row = tuple[int, dict[str, Any]]


def _foxglove() -> Any:
    try:
        import foxglove
    except ImportError as exc:  # pragma: no cover - a runtime dependency
        raise ParameterError(f"--live needs the foxglove-sdk package: {exc}") from None
    return foxglove


class LiveView:
    """A Foxglove WebSocket server streaming one run's log channels (module docstring).

    ``joint_names``: the six joints in unit order; ``body``, ``configuration``: the
    robot, for the 3D scene; ``groups``: the signal groups the run has (serve: units
    and plant); ``port``: 0 picks a free one (:attr:`port` says which). ``events``:
    a callable returning the run's events so far (faults), polled at each batch.
    ``row_period_ns``: :meth:`queued_tap` keeps only the rows at multiples of it
    (0: every row).
    """

    def __init__(self, joint_names: Sequence[str], body: BodyParams, configuration: str, *,
                 groups: Sequence[str] = ("host", "units", "plant"), port: int = DEFAULT_PORT,
                 name: str = "lucy-hil",
                 events: Callable[[], Sequence[RunEvent]] | None = None,
                 row_period_ns: int = 0) -> None:
        if not 0 <= port <= 65535:
            raise ParameterError(f"--live port must be 0..65535 (0: any free port), got {port}")
        fg = _foxglove()
        from foxglove.websocket import Capability

        self.context = fg.Context()
        try:
            self.server = fg.start_server(name=name, host=HOST, port=port,
                                          context=self.context,
                                          capabilities=[Capability.Time])
        except Exception as exc:  # the port is taken, ...
            raise ParameterError(f"--live: cannot serve on {HOST}:{port}: {exc}") from None
        self._sink = FoxgloveSink(self.context)
        self.log = RunLog(self._sink, joint_names, groups=groups,
                          scene=RobotScene(body, configuration))
        self._events = events or (lambda: ())
        self._row_period_ns = row_period_ns
        self._events_sent = 0
        self._pending: list[Row] = []
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0: tuple[int, float] | None = None  # (first row's t_ns, its wall time)
        self._batch_end = 0
        #: Rows sent so far.
        self.rows_sent = 0
        self._closed = False

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        """The WebSocket URL Foxglove opens."""
        return f"ws://{HOST}:{self.port}"

    @property
    def app_url(self) -> str:
        """A link that opens this connection in the Foxglove app."""
        return str(self.server.app_url())

    def wait_for_client(self, timeout_s: float) -> bool:
        """Wait (wall clock, at most ``timeout_s``) until a client subscribed to a channel;
        whether one did."""
        deadline = time.monotonic() + timeout_s
        while not any(ch.has_sinks() for ch in self._sink.channels):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True

    # --- rows in -------------------------------------------------------------------------
    def paced_tap(self, t_ns: int, row: Mapping[str, Any]) -> None:
        """A recording tap for the bench: batch the row, send a batch when it is complete,
        and wait while the run is ahead of the wall clock (module docstring)."""
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = (t_ns, now)
            self._batch_end = t_ns + BATCH_NS
        self._pending.append((t_ns, _copy(row)))
        if t_ns < self._batch_end:
            return
        self._batch_end = t_ns + BATCH_NS
        ahead_s = (t_ns - self._t0[0]) * 1e-9 - (now - self._t0[1])
        if ahead_s > 0:
            time.sleep(ahead_s)
        self.flush()

    def queued_tap(self, t_ns: int, row: Mapping[str, Any]) -> None:
        """A recording tap for serve: queue the row (a thread sends the queue); only those
        at multiples of ``row_period_ns``."""
        if self._row_period_ns and t_ns % self._row_period_ns:
            return
        with self._lock:
            self._pending.append((t_ns, _copy(row)))
        if self._thread is None:
            self._thread = threading.Thread(target=self._send_loop, name="lucy-hil live",
                                            daemon=True)
            self._thread.start()

    def _send_loop(self) -> None:
        while not self._stop.wait(BATCH_NS * 1e-9):
            self.flush()

    # --- out ----------------------------------------------------------------------------------
    def flush(self) -> None:
        """Send every row taken so far (and the events up to its time)."""
        with self._lock:
            rows, self._pending = self._pending, []
        if not rows:
            return
        events = list(self._events())
        new, self._events_sent = events[self._events_sent:], len(events)
        self.log.write_rows(_arrays(rows), events=new)
        self.rows_sent += len(rows)
        self.server.broadcast_time(rows[-1][0])

    def write_events(self, events: Iterable[RunEvent]) -> None:
        """Events known only at the end (serve's faults, releases)."""
        for ev in events:
            self.log.write_event(ev)

    def close(self) -> None:
        """Send what is left, stop the server (after :data:`LINGER_S`)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        try:
            self.flush()
            if self.rows_sent:
                time.sleep(LINGER_S)
        finally:
            for ch in self._sink.channels:
                ch.close()
            self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _copy(row: Mapping[str, Any]) -> dict[str, Any]:
    return {k: np.array(v, copy=True) for k, v in row.items()}


def _arrays(rows: Sequence[Row]) -> dict[str, np.ndarray]:
    """Rows as :meth:`hil_tests.recorder.Recorder.as_arrays` gives them."""
    out: dict[str, np.ndarray] = {TIME_COLUMN: np.array([t for t, _ in rows], np.int64)}
    for s in SIGNALS:
        if s.name in rows[0][1]:
            out[s.name] = np.stack([r[s.name] for _, r in rows]).astype(s.dtype)
    return out
