"""The run log: MCAP (Foxglove-openable) from the recorder, and candump CAN traces.

MCAP layout (``json`` messages with ``jsonschema`` schemas, every message
stamped with its virtual time in ns as both log and publish time):

===================  =========================================================
topic                content
===================  =========================================================
``/host``            the host's signals of :data:`~hil_tests.recorder.SIGNALS`
``/plant``           the plant's signals
``/units/<unit>``    one unit's slice of the ``units`` signals (7 channels)
``/events``          :class:`~hil_tests.recorder.RunEvent`: faults injected,
                     safe-state entries and exits (derived from ``safe``)
``/log``             the same events as ``foxglove.Log`` (Foxglove's Log panel)
``/scene``           the robot in 3D, ``foxglove.SceneUpdate`` every 10 ms
                     (:mod:`hil_tests.scene`; Foxglove's 3D panel)
series topics        periodic statistics a caller hands in (:meth:`RunLog.write_series`;
                     none of the shipped runs writes one)
===================  =========================================================

Per-joint values are objects keyed by joint name, per-muscle values objects
``{"<joint>": {"front": .., "rear": ..}}`` (so a Foxglove plot path reads
``/plant.p_pa.stance_knee.front``); NaN is written as null. One metadata
record ``lucy_hil.run`` names lucy-hil's version, the scenario, seed and joints.

The same channels stream live to Foxglove (:mod:`hil_tests.live`): a
:class:`RunLog` writes to a :class:`LogSink`, an MCAP file or a WebSocket server.

Writing: foxglove-sdk's MCAP writer (Rust; zstd chunks compressed in the
writing thread) and orjson for the messages: about 2.5x faster than the
plain-Python ``mcap`` writer with ``json`` (``lucy-hil serve``'s log helper runs
all along). Determinism: nothing from the wall clock or the host enters the
file (the MCAP library field names foxglove-sdk's version, the metadata record
lucy-hil's), so identical inputs give identical bytes with the same
foxglove-sdk and orjson versions (the summary's ``environment``). Files are written
under a temporary name and renamed when complete (:class:`AtomicFile`): an
interrupted run leaves no truncated log.

Output folders (:func:`begin_output`, :func:`end_output`): a run first checks
that its folder can be written (one clear line if not, before anything runs),
removes the ``.part`` files a killed writer left there, and marks the folder
:data:`IN_PROGRESS_NAME` (its pid, start time, what runs) until it has written
everything; a run killed on the way leaves the mark, so the files of an
earlier run beside it cannot pass for this run's. The earlier run's files stay
until this run's replace them (never lost silently), and the files an earlier
run wrote that this one does not (a CAN trace, figures) are removed at the end
(:data:`MANIFEST_NAME` lists what each run wrote; nothing else is touched).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol, Self

import can
import foxglove
import numpy as np
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from numpy.typing import NDArray

from hil_tests.recorder import (
    FAULT_EVENT,
    MUSCLE_FRONT_REAR,
    SIGNALS,
    TIME_COLUMN,
    RunEvent,
    Signal,
    check_arrays,
    column,
    safe_state_events,
    unit_names,
)
from hil_tests.scene import SCENE_SCHEMA_NAME, SCENE_TOPIC, SCENE_UPDATE_SCHEMA, RobotScene
from lucy_hil import __version__
from lucy_hil.errors import ParameterError

NS_PER_S = 1_000_000_000
#: Schema name prefix of our channels.
SCHEMA_PREFIX = "lucy_hil."
_JSON_SEPARATORS = (",", ":")
#: Messages are encoded by orjson (compact; NaN and inf as null; numpy scalars and arrays
#: as numbers and lists).
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
#: The MCAP writer's options (foxglove-sdk's Rust writer): zstd chunks compressed in the
#: writing thread (no worker threads: the same bytes every time, and nothing competes
#: with a real-time loop), no profile.
MCAP_OPTIONS = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0,
                                profile="")


# --- atomic files ----------------------------------------------------------------------------
class AtomicFile:
    """A binary file written under ``.<name>.<pid>.part`` beside ``path`` and
    renamed onto ``path`` by :meth:`commit` (after an fsync); :meth:`abort`
    removes it. Readers never see a half-written file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_path = self.path.with_name(f".{self.path.name}.{os.getpid()}.part")
        self.file: IO[bytes] = open(self.tmp_path, "wb")  # closed by commit/abort

    def commit(self) -> str:
        """Flush, fsync, rename onto the final name; return the file's sha256 (hex)."""
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp_path, self.path)
        return sha256_file(self.path)

    def abort(self) -> None:
        """Close and remove the temporary file (the final name is left untouched)."""
        self.file.close()
        self.tmp_path.unlink(missing_ok=True)


@contextmanager
def atomic_output(path: str | Path) -> Iterator[IO[bytes]]:
    """``with atomic_output(p) as f: f.write(...)``: ``p`` appears only when the block ends
    without an exception (KeyboardInterrupt included)."""
    out = AtomicFile(path)
    try:
        yield out.file
    except BaseException:
        out.abort()
        raise
    out.commit()


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


# --- output folders ----------------------------------------------------------------------------
#: Present in an output folder while a run writes it (module docstring).
IN_PROGRESS_NAME = "RUN_IN_PROGRESS.json"
#: The names of the files the last finished run wrote into its folder.
MANIFEST_NAME = ".lucy-hil-files.json"


def _pid_alive(pid: int, started: str | None = None) -> bool:
    """Whether process ``pid`` runs (and, given ``started``, is the one that started
    then: a pid is reused once its process is gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        pass
    return started is None or _process_start(pid) in (started, None)


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (Linux ``/proc/PID/stat``), None elsewhere."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rpartition(")")[2].split()[19]


#: The files a run, ``serve`` or a sweep writes into its output folder by these names
#: (besides its figures, ``*.png``): another output given the same name would replace
#: one of them (:func:`check_output_file`).
RUN_OUTPUT_NAMES = frozenset({"summary.json", "run.mcap", "bus.log", "serve.json",
                              "sweep.json", "results.csv", "report.html", IN_PROGRESS_NAME,
                              MANIFEST_NAME})
#: Suffixes of the files the commands write into their output folders: a folder of
#: such a name there stands where a file goes (:func:`check_output_dir`).
OUTPUT_SUFFIXES = (".json", ".mcap", ".png", ".csv", ".html", ".log", ".xml")


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """``path`` as a folder this process can write (created when missing); one
    :class:`ParameterError` line naming the problem otherwise: an empty name, a
    file (or a file on the way), a place that cannot be created or written, a name
    too long, a folder where an output file goes (``run.mcap/``), a folder another
    live lucy-hil process is writing."""
    if str(path).strip() == "":
        raise ParameterError(f"{option} must name a folder, got an empty string")
    p = Path(path)
    try:
        for parent in [p, *p.parents]:
            if parent.is_symlink() and not parent.exists():
                raise ParameterError(f"{option} {path}: {parent} is a symbolic link to "
                                     "nothing (its target is missing, or a loop)")
            if parent.exists() and not parent.is_dir():
                what = "is a file, not a folder" if parent == p else f"is under {parent}, a file"
                raise ParameterError(f"{option} {path}: {what}")
        p.mkdir(parents=True, exist_ok=True)
        in_the_way = sorted(q.name for q in p.iterdir()
                            if q.suffix in OUTPUT_SUFFIXES and q.is_dir())
    except OSError as exc:
        raise ParameterError(f"{option} {path}: cannot create the folder: "
                             f"{exc.strerror or exc}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise ParameterError(f"{option} {path}: the folder is not writable")
    if in_the_way:
        raise ParameterError(f"{option} {path}: {in_the_way[0]} there is a folder, where an "
                             "output file goes; move it away or give another " + option)
    mark, pid = _read_mark(p)
    if pid not in (-1, os.getpid()) and _pid_alive(pid, mark.get("process_start")):
        raise ParameterError(f"{option} {path}: another lucy-hil process (pid {pid}: "
                             f"{mark.get('what', '?')}) is writing this folder; give "
                             f"another {option}")
    helpers = mark.get("helpers") if pid != os.getpid() else None
    for helper in helpers if isinstance(helpers, list) else []:
        try:  # a killed serve's log writer finishes its file: it still writes here
            hpid, started = int(helper["pid"]), helper.get("process_start")
        except (KeyError, TypeError, ValueError):
            continue
        if _pid_alive(hpid, started):
            raise ParameterError(f"{option} {path}: the log writer (pid {hpid}) of an "
                                 f"earlier {mark.get('what', 'run')} (pid {pid}, gone) is "
                                 f"still finishing its files here; wait for it or give "
                                 f"another {option}")
    return p


def add_output_helper(path: str | Path, pid: int) -> None:
    """Name process ``pid`` in ``path``'s in-progress mark (this process's) as writing
    into the folder too (serve's log writer, which outlives a killed serve to finish
    the log): :func:`check_output_dir` refuses the folder while it lives."""
    marker = Path(path) / IN_PROGRESS_NAME
    mark, owner = _read_mark(Path(path))
    if owner != os.getpid():
        return
    helpers = mark.get("helpers")
    mark["helpers"] = [*(helpers if isinstance(helpers, list) else []),
                       {"pid": pid, "process_start": _process_start(pid)}]
    with atomic_output(marker) as f:
        f.write(json.dumps(mark, indent=1).encode())


def check_output_file(path: str | Path, option: str, *, reads: Iterable[str | Path] = (),
                      out_dir: str | Path | None = None,
                      owned: Iterable[str | Path] = ()) -> Path:
    """``path`` as a file this process can write when its command ends (its folder made
    then), checked before anything runs; one :class:`ParameterError` line otherwise:
    an empty name, a folder or a device, a place under a file or where nothing can be
    created, a name too long, a file the command ``reads`` (the scenario), or a file
    the command writes into its output folder ``out_dir`` (:data:`RUN_OUTPUT_NAMES`, a
    figure) or into a folder it ``owned`` (a sweep's cases)."""
    if str(path).strip() == "":
        raise ParameterError(f"{option} must name a file, got an empty string")
    p = Path(path)
    try:
        if p.is_dir():
            raise ParameterError(f"{option} {path}: is a folder, not a file")
        if p.exists() and not p.is_file():
            raise ParameterError(f"{option} {path}: not a regular file (a device, FIFO or "
                                 "socket)")
        resolved = p.resolve()
        for d in resolved.parents:  # the first that exists must take a new file
            if not d.exists():
                continue
            if not d.is_dir():
                raise ParameterError(f"{option} {path}: is under {d}, a file")
            with tempfile.TemporaryFile(dir=d):
                pass
            break
        same = [q for q in reads if Path(q).resolve() == resolved]
    except OSError as exc:
        raise ParameterError(f"{option} {path}: cannot write there: "
                             f"{exc.strerror or exc}") from None
    if same:
        raise ParameterError(f"{option} {path}: is {same[0]}, which this command reads; "
                             "give another file")
    for folder in owned:
        if Path(folder).resolve() in resolved.parents:
            raise ParameterError(f"{option} {path}: is in {folder}, which the command "
                                 "writes itself; give another file")
    if (out_dir is not None and resolved.parent == Path(out_dir).resolve()
            and (p.name in RUN_OUTPUT_NAMES or p.suffix == ".png")):
        raise ParameterError(f"{option} {path}: the command writes its own {p.name} into "
                             f"{out_dir}; give another name")
    return p


def _read_mark(folder: Path) -> tuple[dict[str, Any], int]:
    """The in-progress mark of ``folder`` and its pid (``{}, -1`` when none or unreadable)."""
    try:
        mark = json.loads((folder / IN_PROGRESS_NAME).read_text())
        return mark, int(mark["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}, -1


def begin_output(path: str | Path, what: str, option: str = "--out") -> list[str]:
    """Check ``path`` (:func:`check_output_dir`), remove the ``.part`` files of writers
    that are gone, and mark the folder as written by this process (``what`` runs);
    the notes to tell the user. Again from the same process: only the clean-up. The
    folders it creates are named in the mark (:func:`abandon_output` removes them
    again when nothing was written)."""
    try:
        created = [str(d) for d in [Path(path), *Path(path).parents] if not d.exists()]
    except OSError:  # a name too long: check_output_dir says so
        created = []
    p = check_output_dir(path, option)
    notes: list[str] = []
    marker = p / IN_PROGRESS_NAME
    mark, pid = _read_mark(p)
    if pid == os.getpid():
        _remove_stale_parts(p)
        return notes
    if marker.exists():
        notes.append(f"{path}: an earlier run (pid {pid}, {mark.get('what', '?')}, started "
                     f"{mark.get('started', '?')}) did not finish; the files beside its mark "
                     f"were not all its own")
    removed = _remove_stale_parts(p)
    if removed:
        notes.append(f"{path}: removed {removed} half-written file(s) of a killed writer")
    try:
        with atomic_output(marker) as f:
            f.write(json.dumps({"pid": os.getpid(), "process_start": _process_start(os.getpid()),
                                "what": what,
                                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                "created": created,
                                "note": "a lucy-hil run is writing this folder, or died "
                                        "doing so: the other files here are not (all) "
                                        "its own"}, indent=1).encode())
    except OSError as exc:
        raise ParameterError(f"{option} {path}: cannot write into the folder: "
                             f"{exc.strerror or exc}") from None
    return notes


def _remove_stale_parts(folder: Path) -> int:
    """Remove ``.<name>.<pid>.part`` files (:class:`AtomicFile`) whose writer is gone."""
    removed = 0
    for part in folder.glob(".*.part"):
        pid_text = part.name[:-len(".part")].rpartition(".")[2]
        if pid_text.isdigit() and not _pid_alive(int(pid_text)):
            part.unlink(missing_ok=True)
            removed += 1
    return removed


def abandon_output(path: str | Path) -> None:
    """A run that began ``path`` stopped on an error: its mark goes if it is this
    process's and nothing was written beside it since, with the folders the run
    created (the place is as it was); otherwise it stays and says the run did not
    finish."""
    marker = Path(path) / IN_PROGRESS_NAME
    try:
        mark = json.loads(marker.read_text())
        t_mark = marker.stat().st_mtime_ns
        touched = any(f.stat().st_mtime_ns > t_mark for f in Path(path).iterdir()
                      if f.name != IN_PROGRESS_NAME)
    except (OSError, ValueError):
        return
    if mark.get("pid") == os.getpid() and not touched:
        marker.unlink(missing_ok=True)
        for folder in mark.get("created", []):  # deepest first: the run made them
            try:
                Path(folder).rmdir()
            except OSError:  # not empty (someone else's), or gone
                break


def end_output(path: str | Path, files: Iterable[str | Path]) -> None:
    """The run that began ``path`` wrote ``files`` (into it) and is done: files an
    earlier run wrote there and this one did not are removed, the list is kept for
    the next run, and the in-progress mark goes."""
    p = Path(path)
    names = sorted({Path(f).name for f in files if Path(f).parent.resolve() == p.resolve()})
    manifest = p / MANIFEST_NAME
    try:
        previous = set(json.loads(manifest.read_text()))
    except (OSError, ValueError, TypeError):
        previous = set()
    for name in previous - set(names) - {IN_PROGRESS_NAME, MANIFEST_NAME}:
        if "/" not in name and name not in (".", ".."):
            (p / name).unlink(missing_ok=True)
    with atomic_output(manifest) as f:
        f.write(json.dumps(names).encode())
    (p / IN_PROGRESS_NAME).unlink(missing_ok=True)


# --- MCAP ------------------------------------------------------------------------------------
def _element_schema(s: Signal) -> dict[str, Any]:
    kind = s.json_type
    out: dict[str, Any] = {"type": [kind, "null"] if kind == "number" else kind}
    if s.unit:
        out["description"] = s.unit
    return out


def _named(names: Sequence[str], element: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "properties": {n: element for n in names},
            "required": list(names), "additionalProperties": False}


_FRONT_REAR = ("front", "rear")


def _signal_schema(s: Signal, joints: Sequence[str], units: Sequence[str],
                   unit: int | None) -> dict[str, Any]:
    """Schema of one signal's value on a group channel (``unit`` None) or a unit channel."""
    element = _element_schema(s)
    if s.shape == "scalar" or (unit is not None and s.shape in ("joint", "unit")):
        schema = element
    elif s.shape == "muscle":
        pair = _named(_FRONT_REAR, element)
        schema = pair if unit is not None else _named(joints, pair)
    else:
        schema = _named(joints if s.shape == "joint" else units, element)
    return {**schema, "title": s.name, "description": f"{s.description} [{s.unit or '-'}]"}


def _fits_unit(s: Signal, unit: int, n_joints: int) -> bool:
    return s.shape in ("unit", "scalar") or unit < n_joints


class _Channel:
    """One topic: its schema and a row -> message function."""

    def __init__(self, topic: str, schema_name: str, signals: Sequence[Signal],
                 joints: Sequence[str], units: Sequence[str], unit: int | None) -> None:
        self.topic = topic
        self.schema_name = schema_name
        self.signals = tuple(signals)
        self.unit = unit
        self.joints = tuple(joints)
        self.units = tuple(units)
        props = {s.name: _signal_schema(s, joints, units, unit) for s in self.signals}
        self.schema: dict[str, Any] = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": schema_name, "type": "object", "properties": props,
            "required": list(props), "additionalProperties": False}

    def message(self, cols: Mapping[str, list[Any]], r: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        u = self.unit
        for s in self.signals:
            row = cols[s.name][r]
            if s.shape == "scalar":
                out[s.name] = row
            elif s.shape == "muscle":
                if u is not None:
                    f, b = MUSCLE_FRONT_REAR[u]
                    out[s.name] = {"front": row[f], "rear": row[b]}
                else:
                    out[s.name] = {j: {"front": row[f], "rear": row[b]}
                                   for j, (f, b) in zip(self.joints, MUSCLE_FRONT_REAR,
                                                        strict=True)}
            elif u is not None:
                out[s.name] = row[u]
            else:
                names = self.joints if s.shape == "joint" else self.units
                out[s.name] = dict(zip(names, row, strict=True))
        return out


_EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "Event", "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "fault, safe_state_entry, safe_state_exit, ..."},
        "source": {"type": "string", "description": "unit, joint or component ('' if global)"},
        "detail": {"type": "object", "description": "what the event carries (JSON scalars)"},
    },
    "required": ["kind", "source", "detail"],
}
#: Foxglove's log message (https://docs.foxglove.dev/docs/visualization/message-schemas/log).
_FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                       "nsec": {"type": "integer", "minimum": 0}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
    },
}
_LEVEL_INFO, _LEVEL_WARNING = 2, 3
_WARNING_KINDS = frozenset({FAULT_EVENT, "safe_state_entry"})


def _py_columns(arrays: Mapping[str, NDArray[Any]], start: int, stop: int) -> dict[str, list[Any]]:
    """Rows ``start:stop`` of each signal as Python lists."""
    cols: dict[str, list[Any]] = {}
    for s in SIGNALS:
        a = arrays.get(s.name)
        if a is None:  # an optional signal not recorded
            width = (s.width,) if s.width else ()
            a = np.full((len(arrays[TIME_COLUMN]), *width), np.nan)
        cols[s.name] = a[start:stop].tolist()  # NaN and inf: orjson writes null
    return cols


class _AtomicWriter:
    """What both log writers share: an :class:`AtomicFile`, abort, and the
    context-manager rule (an exception drops the file, else it is committed)."""

    _file: AtomicFile
    _closed: bool

    def close(self) -> str:  # pragma: no cover - overridden
        raise NotImplementedError

    def abort(self) -> None:
        """Drop the file: nothing is left at its path."""
        if not self._closed:
            self._closed = True
            self._file.abort()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._closed:
            self.close()


class LogSink(Protocol):
    """Where a :class:`RunLog` puts its channels and messages (an MCAP file, a live
    Foxglove server)."""

    def channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """Declare a topic with its JSON schema; its channel id."""

    def message(self, channel_id: int, t_ns: int, data: bytes) -> None:
        """One JSON message on a declared channel at ``t_ns``."""


class FoxgloveSink:
    """foxglove-sdk channels of one :class:`foxglove.Context` as a :class:`LogSink`: the
    context's sinks (an MCAP writer, a WebSocket server) get every message. Sequence
    numbers are foxglove's own (per channel, from 1)."""

    def __init__(self, context: Any) -> None:
        self.context = context
        self.channels: list[Any] = []

    def channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        self.channels.append(foxglove.Channel(
            topic, schema=foxglove.Schema(name=schema_name, encoding="jsonschema",
                                          data=schema),
            message_encoding="json", context=self.context))
        return len(self.channels) - 1

    def message(self, channel_id: int, t_ns: int, data: bytes) -> None:
        self.channels[channel_id].log(data, log_time=t_ns)


class RunLog:
    """The run log's channels and messages (module docstring), written to a
    :class:`LogSink`: :class:`RunLogWriter` (an MCAP file) or the live view
    (:mod:`hil_tests.live`).

    ``joint_names``: the six joints in unit order. ``series_topics``: topics of
    periodic statistics (:meth:`write_series`). ``groups``: the signal groups
    logged (a side that sees only some: ``lucy-hil serve`` logs units and plant,
    a host against a link host and units). ``scene``: the robot's 3D scene on
    ``/scene`` (:class:`hil_tests.scene.RobotScene`), None for none.
    """

    def __init__(self, sink: LogSink, joint_names: Sequence[str], *,
                 series_topics: Sequence[str] = (),
                 groups: Sequence[str] = ("host", "units", "plant"),
                 scene: RobotScene | None = None) -> None:
        self._sink = sink
        self.joint_names = tuple(joint_names)
        self.unit_names = unit_names(self.joint_names)
        n_joints = len(self.joint_names)
        self._channels: list[tuple[_Channel, int]] = []
        bad = sorted(set(groups) - {"host", "units", "plant"})
        if bad:
            raise ParameterError(f"unknown signal groups {bad}; valid: host, units, plant")
        by_group = {g: [s for s in SIGNALS if s.group == g] for g in ("host", "plant")
                    if g in groups}
        for group, signals in by_group.items():
            ch = _Channel(f"/{group}", SCHEMA_PREFIX + group.capitalize(), signals,
                          self.joint_names, self.unit_names, None)
            self._channels.append((ch, self._register(ch.topic, ch.schema_name, ch.schema)))
        unit_signals = [s for s in SIGNALS if s.group == "units"]
        for u, name in enumerate(self.unit_names if "units" in groups else ()):
            kind = "JointUnit" if u < n_joints else "SensorUnit"
            ch = _Channel(f"/units/{name}", SCHEMA_PREFIX + kind,
                          [s for s in unit_signals if _fits_unit(s, u, n_joints)],
                          self.joint_names, self.unit_names, u)
            self._channels.append((ch, self._register(ch.topic, ch.schema_name, ch.schema)))
        self._events_id = self._register("/events", SCHEMA_PREFIX + "Event", _EVENT_SCHEMA)
        self._log_id = self._register("/log", "foxglove.Log", _FOXGLOVE_LOG_SCHEMA)
        self._scene = scene
        self._scene_id = (None if scene is None else
                          self._register(SCENE_TOPIC, SCENE_SCHEMA_NAME, SCENE_UPDATE_SCHEMA))
        self._series: dict[str, int] = {}
        self._series_topics = tuple(series_topics)
        self._prev_safe: list[bool] | None = None

    def _register(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> int:
        return self._sink.channel(topic, schema_name,
                                  json.dumps(schema, separators=_JSON_SEPARATORS).encode())

    def _add(self, channel_id: int, t_ns: int, payload: Mapping[str, Any]) -> None:
        if t_ns < 0:
            raise ParameterError(f"log time must be >= 0 ns, got {t_ns}")
        self._sink.message(channel_id, t_ns, orjson.dumps(payload, option=_ORJSON_OPTIONS))

    def write_event(self, event: RunEvent) -> None:
        """One event on /events and /log."""
        self._add(self._events_id, event.t_ns, {"kind": event.kind, "source": event.source,
                                                "detail": dict(event.detail)})
        detail = ", ".join(f"{k}={v}" for k, v in event.detail.items())
        text = event.kind + (f" {event.source}" if event.source else "") + (
            f": {detail}" if detail else "")
        self._add(self._log_id, event.t_ns, {
            "timestamp": {"sec": event.t_ns // NS_PER_S, "nsec": event.t_ns % NS_PER_S},
            "level": _LEVEL_WARNING if event.kind in _WARNING_KINDS else _LEVEL_INFO,
            "message": text, "name": event.source or "lucy-hil", "file": "", "line": 0})

    def write_series(self, topic: str, t_ns: int, values: Mapping[str, int | float]) -> None:
        """One sample of periodic statistics on ``topic`` (declared in ``series_topics``);
        its keys fix the topic's schema at the first sample."""
        if topic not in self._series_topics:
            raise ParameterError(f"series topic {topic!r} not declared; declared: "
                                 f"{', '.join(self._series_topics) or 'none'}")
        if topic not in self._series:
            props = {k: {"type": ["number", "null"]} for k in values}
            schema = {"$schema": "https://json-schema.org/draft/2020-12/schema",
                      "title": SCHEMA_PREFIX + "Stats" + topic.replace("/", "."),
                      "type": "object", "properties": props}
            self._series[topic] = self._register(topic, str(schema["title"]), schema)
        clean = {}
        for k, v in values.items():
            v = v.item() if isinstance(v, np.generic) else v
            clean[k] = None if isinstance(v, float) and not np.isfinite(v) else v
        self._add(self._series[topic], int(t_ns), clean)

    def write_rows(self, arrays: Mapping[str, NDArray[Any]], start: int = 0,
                   stop: int | None = None, events: Iterable[RunEvent] = ()) -> None:
        """Rows ``start:stop`` of :meth:`Recorder.as_arrays` output, with ``events`` and the
        safe-state changes of those rows merged in time order (an event goes before a row of
        the same instant), and the scene of the rows it is due at."""
        n = check_arrays(arrays)
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise ParameterError(f"rows {start}:{stop} outside 0:{n}")
        t = np.asarray(arrays[TIME_COLUMN], np.int64)[start:stop].tolist()
        cols = _py_columns(arrays, start, stop)
        pending = sorted([*events, *self._safe_changes(arrays, start, stop)],
                         key=lambda e: e.t_ns)
        scenes: dict[int, dict[str, Any]] = {}
        if self._scene is not None:
            window = {name: column(arrays, name)[start:stop]
                      for name in ("q_rad", "qd_rad_s", "zmp_x_m", "q_des_rad")}
            scenes = {r: msg for r, _, msg in self._scene.rows(t, window)}
        k = 0
        for r, t_ns in enumerate(t):
            while k < len(pending) and pending[k].t_ns <= t_ns:
                self.write_event(pending[k])
                k += 1
            for ch, cid in self._channels:
                self._add(cid, t_ns, ch.message(cols, r))
            scene = scenes.get(r)
            if scene is not None:
                assert self._scene_id is not None
                self._add(self._scene_id, t_ns, scene)
        for ev in pending[k:]:
            self.write_event(ev)

    def _safe_changes(self, arrays: Mapping[str, NDArray[Any]], start: int,
                      stop: int) -> list[RunEvent]:
        if stop == start:
            return []
        window = {TIME_COLUMN: np.asarray(arrays[TIME_COLUMN])[start:stop],
                  "safe": np.asarray(arrays["safe"], bool)[start:stop]}
        if self._prev_safe is not None:  # continue from the previous chunk's last row
            window = {TIME_COLUMN: np.concatenate([[-1], window[TIME_COLUMN]]),
                      "safe": np.vstack([self._prev_safe, window["safe"]])}
        events = [e for e in safe_state_events(window, self.unit_names) if e.t_ns >= 0]
        self._prev_safe = window["safe"][-1].tolist()
        return events


class RunLogWriter(RunLog, _AtomicWriter):
    """An MCAP run log written as the run goes (or all at once by :func:`write_run_log`).

    ``metadata``: strings for the ``lucy_hil.run`` record (scenario, seed, ...); the
    other arguments are :class:`RunLog`'s. Use as a context manager: an exception
    (Ctrl-C included) aborts and leaves no file; :meth:`close` commits and returns
    the sha256.
    """

    def __init__(self, path: str | Path, joint_names: Sequence[str], *,
                 metadata: Mapping[str, str] | None = None,
                 series_topics: Sequence[str] = (),
                 groups: Sequence[str] = ("host", "units", "plant"),
                 scene: RobotScene | None = None) -> None:
        self._file = AtomicFile(path)
        try:
            context = foxglove.Context()  # this file's channels only
            self._writer = foxglove.open_mcap(self._file.file, context=context,
                                              writer_options=MCAP_OPTIONS)
            self._writer.write_metadata(SCHEMA_PREFIX + "run", {
                "lucy_hil_version": __version__,
                **{str(k): str(v) for k, v in (metadata or {}).items()}})
            RunLog.__init__(self, FoxgloveSink(context), joint_names,
                            series_topics=series_topics, groups=groups, scene=scene)
        except BaseException:
            self._file.abort()
            raise
        self._closed = False

    def close(self) -> str:
        """Finish the MCAP (summary and index), rename it into place; its sha256."""
        if self._closed:
            raise ParameterError("run log already closed")
        self._closed = True
        try:
            self._writer.close()
        except BaseException:
            self._file.abort()
            raise
        return self._file.commit()



def write_run_log(path: str | Path, arrays: Mapping[str, NDArray[Any]],
                  joint_names: Sequence[str], *, events: Iterable[RunEvent] = (),
                  series: Mapping[str, Sequence[tuple[int, Mapping[str, int | float]]]]
                  | None = None,
                  metadata: Mapping[str, str] | None = None,
                  groups: Sequence[str] = ("host", "units", "plant"),
                  scene: RobotScene | None = None) -> str:
    """Write a whole run's MCAP log at once; return its sha256 (hex).

    ``arrays``: :meth:`Recorder.as_arrays`; ``events``: the recorder's events
    (safe-state changes are added from the ``safe`` column); ``series``: topic
    -> [(t_ns, {name: number})] of periodic statistics (none of the shipped runs
    writes one); ``scene``: the robot's 3D scene (:mod:`hil_tests.scene`).
    """
    series = series or {}
    try:
        with RunLogWriter(path, joint_names, metadata=metadata, series_topics=list(series),
                          groups=groups, scene=scene) as log:
            log.write_rows(arrays, events=events)
            # Series after the rows: a reader orders by log time (make_reader(...,
            # log_time_order=True), Foxglove always does); keeping them apart keeps
            # each topic's messages contiguous in the chunks.
            for topic, samples in series.items():
                for t_ns, values in samples:
                    log.write_series(topic, t_ns, values)
            return log.close()
    except RuntimeError as exc:  # foxglove's writer reports a failed write as its own
        if "I/O error" not in str(exc):
            raise
        raise OSError(f"cannot write {path}: {exc}") from None


# --- candump ---------------------------------------------------------------------------------
def format_candump(t_ns: int, msg: can.Message, interface: str = "can0") -> str:
    """One candump log line, ``(seconds.micros) interface ID#DATA`` (``ID##F`` + data for
    CAN FD, ``ID#R`` for a remote frame), the format ``can.CanutilsLogReader`` reads.
    The timestamp is the virtual time, formatted from integer ns (no float)."""
    if t_ns < 0:
        raise ParameterError(f"CAN frame time must be >= 0 ns, got {t_ns}")
    if not interface or any(c.isspace() for c in interface):
        raise ParameterError(f"candump interface name {interface!r} must be one word")
    sec, ns = divmod(int(t_ns), NS_PER_S)
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        body = "R"
    elif msg.is_fd:
        flags = (0x01 if msg.bitrate_switch else 0) | (0x02 if msg.error_state_indicator else 0)
        body = f"#{flags:X}{bytes(msg.data).hex().upper()}"
    else:
        body = bytes(msg.data).hex().upper()
    return f"({sec}.{ns // 1000:06d}) {interface} {ident}#{body}"


class CandumpWriter(_AtomicWriter):
    """A CAN trace in candump log format, written atomically (context manager)."""

    def __init__(self, path: str | Path, interface: str = "can0") -> None:
        format_candump(0, can.Message(), interface)  # validates the interface name
        self.interface = interface
        self._file = AtomicFile(path)
        self._closed = False
        self._last_t = 0

    def write(self, t_ns: int, msg: can.Message) -> None:
        """One frame at virtual time ``t_ns`` (non-decreasing)."""
        if t_ns < self._last_t:
            raise ParameterError(f"CAN frame at {t_ns} ns is before the previous one")
        self._last_t = t_ns
        self._file.file.write((format_candump(t_ns, msg, self.interface) + "\n").encode())

    def close(self) -> str:
        """Rename the trace into place; its sha256."""
        self._closed = True
        return self._file.commit()



def write_candump(path: str | Path, frames: Iterable[tuple[Any, ...]],
                  interface: str = "can0") -> str:
    """Write ``(t_ns, can.Message, ...)`` frames (a medium's trace entries) as a candump
    log; return its sha256."""
    with CandumpWriter(path, interface) as out:
        for t_ns, msg, *_ in frames:
            out.write(t_ns, msg)
        return out.close()
