"""The run recorder: one row of fixed signals per 500 us host period, columnar.

The testbench wiring calls :meth:`Recorder.record` once per host period with
every signal of :data:`SIGNALS` (the one declared table the MCAP schemas
(:mod:`hil_tests.runlog`), the summary (:mod:`hil_tests.summary`) and the
plots (:mod:`hil_tests.plots`) derive from) and :meth:`Recorder.event` for
discrete happenings (a fault injected, a phase change). Rows go into
preallocated blocks of one float64 row buffer (a full block is kept, or handed
out to a log written as the run goes, :meth:`Recorder.take_full`), so a call
costs a few microseconds and the recorder never holds references to the
caller's arrays.

Signals derived from others (the host's perfect-tracking references, the units'
pressures in Pa) may be **deferred** (:meth:`Recorder.defer`): a row then holds
only what a ``capture`` wrote into their columns (or NaN), and a ``fill``
computes their values for a block of rows at once, vectorized, when the rows are
read (:meth:`Recorder.as_arrays`, :meth:`Recorder.take_full`, :meth:`Recorder.last_row`)
or their buffer is full: a reader mid-run sees every signal, as if computed per row.

Array layouts (SI units; the unit is in each signal's name):

* ``joint`` signals: 6 values in unit order (:data:`plant.mechanics.JOINT_NAMES`);
* ``muscle`` signals: 12 values, muscle ``2*k + i`` of joint ``k`` with
  ``i = 0`` for muscle 1 (p1 of eq. 4) and ``i = 1`` for muscle 2, the order
  of the plant, the firmware and the valve port. Which of the two sits at the
  front of the leg depends on the joint: :data:`MUSCLE_FRONT_REAR`;
* ``unit`` signals: 7 values, the six joint units then the sensor unit
  (``bus.regmap.SENSOR_UNIT_INDEX``);
* ``valves``: per muscle, the valves open at the plant (after the 1 ms delay
  and any fault): number of inlets open minus number of outlets open, so
  +1/+2 inlets, -1..-4 outlets, 0 closed (the firmware's interlock never opens
  both kinds at once; a stuck valve can, and then the count is net).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bus.regmap import N_JOINT_UNITS, N_UNITS, SENSOR_UNIT_INDEX
from lucy_hil.errors import ParameterError
from plant.params import PlantParams

Shape = Literal["scalar", "joint", "muscle", "unit"]
Group = Literal["host", "units", "plant"]

#: Values per row of each shape (0: a scalar column).
WIDTH: dict[str, int] = {"scalar": 0, "joint": N_JOINT_UNITS, "muscle": 2 * N_JOINT_UNITS,
                         "unit": N_UNITS}
#: Name of the seventh unit (ground forces and body angle) in summaries and logs.
SENSOR_UNIT_NAME = "sensor"
if SENSOR_UNIT_INDEX != N_JOINT_UNITS:
    raise ImportError("bus.regmap: the sensor unit is no longer the unit after the joints")


@dataclass(frozen=True)
class Signal:
    """One recorded signal: name (with its unit), layout, dtype and meaning."""

    name: str
    shape: Shape
    dtype: str  #: numpy dtype of the column
    unit: str  #: for plots and the MCAP schema ("" when dimensionless)
    group: Group  #: MCAP channel: /host, /plant, or one /units/<name> per unit
    description: str
    #: An optional signal the wiring may leave out: its rows read NaN.
    required: bool = True

    @property
    def width(self) -> int:
        return WIDTH[self.shape]

    @property
    def json_type(self) -> str:
        """JSON-schema type of one element."""
        kind = np.dtype(self.dtype).kind
        return "boolean" if kind == "b" else "integer" if kind in "iu" else "number"


#: Every signal, in recording order. Add a signal here and the log schema, the
#: summary's checks and the plots see it.
SIGNALS: tuple[Signal, ...] = (
    Signal("q_des_rad", "joint", "f8", "rad", "host",
           "desired joint angle, the trajectory sample of this period (paper §3.1)"),
    Signal("qd_des_rad_s", "joint", "f8", "rad/s", "host", "desired joint rate"),
    Signal("q_meas_rad", "joint", "f8", "rad", "host",
           "joint angle the host read from the units' encoder telemetry"),
    Signal("tau_ff_nm", "joint", "f8", "N m", "host",
           "perfect-tracking torque: the joint torques the desired motion needs "
           "(the paper's feed-forward curve, Figs. 12 and 14)"),
    Signal("tau_cmd_nm", "joint", "f8", "N m", "host",
           "joint torque the computed-torque controller asked for (eq. 3)", required=False),
    Signal("zmp_des_x_m", "scalar", "f8", "m", "host",
           "ZMP of the desired motion (perfect tracking, Fig. 15)", required=False),
    Signal("p_des_pa", "muscle", "f8", "Pa", "units",
           "desired gauge pressure in force at the unit (delta-p and local PI, eqs. 5-8)"),
    Signal("p_meas_pa", "muscle", "f8", "Pa", "units",
           "gauge pressure the unit measured (ADC)", required=False),
    Signal("unit_status", "unit", "u2", "", "units", "status word (bus.regmap ST_* bits)"),
    Signal("safe", "unit", "?", "", "units", "unit in its safe state (ST_SAFE)"),
    Signal("q_rad", "joint", "f8", "rad", "plant", "true joint angle of the plant"),
    Signal("qd_rad_s", "joint", "f8", "rad/s", "plant", "true joint rate of the plant"),
    Signal("tau_nm", "joint", "f8", "N m", "plant", "muscle torque on each joint (eq. 4)"),
    Signal("p_pa", "muscle", "f8", "Pa", "plant", "true gauge pressure in each muscle"),
    Signal("valves", "muscle", "i1", "", "plant",
           "valves open at the plant: inlets open minus outlets open"),
    Signal("zmp_x_m", "scalar", "f8", "m", "plant",
           "zero moment point, forward of the stance ankle (NaN when suspended)"),
    Signal("body_angle_rad", "scalar", "f8", "rad", "plant",
           "absolute upper-body angle theta_3"),
    Signal("air_drawn_kg", "scalar", "f8", "kg", "plant",
           "air mass drawn from the supply since the start"),
    Signal("air_drawn_joint_kg", "joint", "f8", "kg", "plant",
           "air mass each joint's two muscles drew from the supply since the start",
           required=False),
    # the walking plant (plant.walking.WALKING_SIGNALS): world frame, floor at y = 0
    Signal("hip_x_m", "scalar", "f8", "m", "plant", "hip position, world x (walking plant)",
           required=False),
    Signal("hip_y_m", "scalar", "f8", "m", "plant", "hip height above the floor (walking plant)",
           required=False),
    Signal("fx_left_n", "scalar", "f8", "N", "plant",
           "floor's horizontal force on the left foot, heel + toe (walking plant)",
           required=False),
    Signal("fy_left_n", "scalar", "f8", "N", "plant",
           "floor's vertical force on the left foot (walking plant)", required=False),
    Signal("fx_right_n", "scalar", "f8", "N", "plant",
           "floor's horizontal force on the right foot (walking plant)", required=False),
    Signal("fy_right_n", "scalar", "f8", "N", "plant",
           "floor's vertical force on the right foot (walking plant)", required=False),
    Signal("fallen", "scalar", "f8", "", "plant",
           "1 once the robot has fallen (plant.walking: a knee, the hip or the head on the "
           "floor, or the upper body past its limit), else 0", required=False),
)
SIGNAL_BY_NAME: dict[str, Signal] = {s.name: s for s in SIGNALS}
#: The time column every ``as_arrays()`` result carries, integer virtual ns.
TIME_COLUMN = "t_ns"


def _front_rear() -> tuple[tuple[int, int], ...]:
    geometries = PlantParams.default().joint_geometries()
    return tuple((2 * k + g.front_muscle, 2 * k + 1 - g.front_muscle)
                 for k, g in enumerate(geometries))


#: Per joint in unit order, the (front, rear) index into a 12-muscle array
#: (``JointGeometry.front_muscle``: the ankle's muscle 1 is in front, the
#: knee's and hip's muscle 2).
MUSCLE_FRONT_REAR: tuple[tuple[int, int], ...] = _front_rear()


def unit_names(joint_names: Sequence[str]) -> tuple[str, ...]:
    """The seven unit names: the six joints, then :data:`SENSOR_UNIT_NAME`."""
    return (*joint_names, SENSOR_UNIT_NAME)


Detail = str | int | float | bool | None
#: The event kind the wiring records for an injected fault (the summary lists
#: them under ``faults``; the log shows them on /events and /log).
FAULT_EVENT = "fault"


@dataclass(frozen=True)
class RunEvent:
    """Something that happened at one instant: a fault injected, a safe-state
    entry. ``source`` names a unit, joint or component ("" when global);
    ``detail`` holds JSON scalars."""

    t_ns: int
    kind: str
    source: str = ""
    detail: Mapping[str, Detail] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Detail]:
        """``{"t_s", "kind", "source", **detail}`` for JSON output."""
        return {"t_s": self.t_ns * 1e-9, "kind": self.kind, "source": self.source,
                **self.detail}


def _check_detail(detail: Mapping[str, object]) -> dict[str, Detail]:
    out: dict[str, Detail] = {}
    for k, v in detail.items():
        if isinstance(v, np.generic):
            v = v.item()
        if not (v is None or isinstance(v, str | int | float | bool)):
            raise ParameterError(f"event detail {k}={v!r}: only str, int, float, bool, None")
        if k in ("t_s", "kind", "source"):
            raise ParameterError(f"event detail may not be named {k!r}")
        out[k] = v  # type: ignore[assignment]
    return out


#: ``fill(rows, t_ns)``: write the deferred signals' columns of ``rows`` (an ``(n,
#: ROW_WIDTH)`` view of the row buffer, in place) from what the rows hold and their times.
Fill = Callable[[NDArray[np.float64], NDArray[np.int64]], None]
#: ``capture(row)``: write what a fill needs into its signals' columns of the row being
#: recorded (a ``(ROW_WIDTH,)`` view), at :meth:`Recorder.record`.
Capture = Callable[[NDArray[np.float64]], None]


class Recorder:
    """Columnar in-memory record of a run, one row per host period.

    ``joint_names`` are the six joints in unit order (they name the per-joint
    values in the log and the summary); ``capacity`` is the number of rows to
    allocate at a time (e.g. duration / period): a full buffer is kept and a
new one of the same size started, so recording never copies what it holds
(a long ``serve`` does not stall for the copy) and the rows are joined by
:meth:`as_arrays`.

    All signals share one float64 row buffer (every declared dtype, int8,
    uint16 and bool, is exact in float64), so a row costs one slice store per
    signal; :meth:`as_arrays` casts each column to its declared dtype and
    checks that integer and boolean signals held whole numbers in range.
    """

    __slots__ = ("joint_names", "unit_names", "events", "_buf", "_t", "_n", "_i", "_cap",
                 "_full", "_last_t", "_slots", "_n_all", "_required", "_fills", "_captures",
                 "_deferred", "_filled")

    def __init__(self, joint_names: Sequence[str], capacity: int = 4096) -> None:
        if len(joint_names) != N_JOINT_UNITS or len(set(joint_names)) != N_JOINT_UNITS:
            raise ParameterError(
                f"Recorder needs {N_JOINT_UNITS} distinct joint names, got {list(joint_names)}")
        if capacity < 1:
            raise ParameterError(f"Recorder capacity must be >= 1, got {capacity}")
        self.joint_names: tuple[str, ...] = tuple(joint_names)
        self.unit_names: tuple[str, ...] = unit_names(self.joint_names)
        self.events: list[RunEvent] = []
        self._cap = int(capacity)
        self._buf = np.full((self._cap, _ROW_WIDTH), np.nan)
        self._t = np.zeros(self._cap, np.int64)
        self._n = 0  # rows recorded
        self._i = 0  # rows in the current buffer
        self._full: list[tuple[NDArray[np.float64], NDArray[np.int64]]] = []
        self._last_t = -(1 << 62)  # any start time, even before the release
        self._slots = _SLOTS
        self._n_all = len(SIGNALS)
        self._required = frozenset(s.name for s in SIGNALS if s.required)
        self._fills: list[Fill] = []
        self._captures: tuple[Capture, ...] = ()
        self._deferred: frozenset[str] = frozenset()
        self._filled = 0  # rows of the current buffer whose deferred signals are filled

    def defer(self, names: Sequence[str], fill: Fill | None,
              capture: Capture | None = None) -> None:
        """Compute the signals ``names`` later, a block of rows at a time (module
        docstring): :meth:`record` no longer requires them (values given for them are
        overwritten): their columns hold what ``capture``, called at each :meth:`record`
        after the given signals are stored, writes there (else NaN), until
        ``fill(rows, t_ns)`` writes their values in place, before any row is read or
        handed out. The fill must treat each row on its own (a block's rows give the
        values they would give one by one). ``fill`` None: what the capture writes are
        the values. Only before the first row."""
        unknown = [n for n in names if n not in SIGNAL_BY_NAME]
        if unknown:
            raise ParameterError(
                f"unknown signal {unknown[0]!r}; valid: {', '.join(SIGNAL_BY_NAME)}")
        if self._n:
            raise ParameterError("signals can only be deferred before the first row")
        if self._deferred & set(names):
            raise ParameterError(f"{sorted(self._deferred & set(names))} are deferred already")
        self._deferred |= frozenset(names)
        self._required -= self._deferred
        self._n_all = len(SIGNALS) - len(self._deferred)
        if fill is not None:
            self._fills.append(fill)
        if capture is not None:
            self._captures = (*self._captures, capture)

    @property
    def deferred(self) -> frozenset[str]:
        """The signals computed later (:meth:`defer`)."""
        return self._deferred

    def __len__(self) -> int:
        return self._n

    def record(self, t_ns: int, **signals: ArrayLike) -> None:
        """Append one row at virtual time ``t_ns`` (non-decreasing integer ns).

        Every required signal of :data:`SIGNALS` must be given, by name, with
        its shape (float64 / int64 / bool numpy arrays are fastest); optional
        ones may be left out (they read NaN). Values are copied.
        """
        if self._i == self._cap:
            self._next_buffer()
        i = self._i
        if t_ns < self._last_t:
            raise ParameterError(f"record at {t_ns} ns is before the previous one ({self._last_t})")
        row = self._buf[i]
        slots = self._slots
        try:
            for name, value in signals.items():
                row[slots[name]] = value
        except KeyError as exc:
            row[:] = np.nan
            raise ParameterError(
                f"unknown signal {exc.args[0]!r}; valid: {', '.join(SIGNAL_BY_NAME)}") from None
        except (ValueError, TypeError):
            row[:] = np.nan
            raise _bad_value(signals) from None
        if len(signals) != self._n_all and not signals.keys() >= self._required:
            row[:] = np.nan
            missing = sorted(self._required - signals.keys())
            raise ParameterError(f"record at {t_ns} ns is missing {', '.join(missing)}")
        if self._captures:
            try:
                for capture in self._captures:
                    capture(row)
            except BaseException:
                row[:] = np.nan
                raise
        self._t[i] = t_ns
        self._last_t = t_ns
        self._i = i + 1
        self._n += 1

    def event(self, t_ns: int, kind: str, source: str = "", /,
              **detail: Detail | np.generic) -> RunEvent:
        """Note an event (a fault injected, ...); kept in :attr:`events`, written to the log."""
        if not kind:
            raise ParameterError("an event needs a kind")
        ev = RunEvent(int(t_ns), kind, source, _check_detail(detail))
        self.events.append(ev)
        return ev

    def as_arrays(self) -> dict[str, NDArray[Any]]:
        """Copies of the recorded columns held (every row not handed out by
        :meth:`take_full`): :data:`TIME_COLUMN` and every signal, each in its
        declared dtype ((n,) for scalars, (n, width) otherwise)."""
        self.flush()
        i = self._i
        bufs = [b for b, _ in self._full] + [self._buf[:i]]
        buf = np.concatenate(bufs) if len(bufs) > 1 else bufs[0]
        t_all = np.concatenate([t for _, t in self._full] + [self._t[:i]])
        return block_arrays(buf, t_all)

    def take_full(self, partial: bool = False,
                  ) -> Sequence[tuple[NDArray[np.float64], NDArray[np.int64]]]:
        """Hand out the full blocks, ``(rows, times)`` each (the row buffer of
        :data:`ROW_WIDTH` float64 columns, and int64 ns), and forget them: a run
        that streams its log (``lucy-hil serve``) keeps one block in memory, not
        the whole run. ``partial``: the rows of the block being filled too (it
        starts again). :func:`block_arrays` turns a block into columns."""
        if partial and self._i:
            self.flush()
            self._full.append((self._buf[:self._i], self._t[:self._i]))
            self._buf = np.full((self._cap, _ROW_WIDTH), np.nan)
            self._t = np.zeros(self._cap, np.int64)
            self._i = 0
            self._filled = 0
        if not self._full:
            return ()
        full, self._full = self._full, []
        return full

    def last_row(self, names: Sequence[str]) -> dict[str, Any]:
        """The newest row's values of ``names`` (deferred ones filled), each as
        :meth:`as_arrays` gives a row of it (declared dtype; a scalar signal as a numpy
        scalar). A ParameterError before the first row."""
        if not self._i:
            raise ParameterError("no row recorded in the current block")
        self.flush()
        row = self._buf[self._i - 1]
        out: dict[str, Any] = {}
        for name in names:
            value = row[self._slots[name]]
            out[name] = value.astype(SIGNAL_BY_NAME[name].dtype)
        return out

    def flush(self) -> None:
        """Compute the deferred signals (:meth:`defer`) of every row recorded so far
        (the reads do it themselves; a benchmark calls it to count the cost)."""
        lo, hi = self._filled, self._i
        if hi > lo and self._fills:
            rows, t = self._buf[lo:hi], self._t[lo:hi]
            for fill in self._fills:
                fill(rows, t)
        self._filled = hi

    def _next_buffer(self) -> None:
        self.flush()
        self._full.append((self._buf, self._t))
        self._buf = np.full((self._cap, _ROW_WIDTH), np.nan)
        self._t = np.zeros(self._cap, np.int64)
        self._i = 0
        self._filled = 0


def block_arrays(buf: NDArray[np.float64], t: NDArray[np.int64]) -> dict[str, NDArray[Any]]:
    """Rows of the recorder's row buffer (``(n, ROW_WIDTH)`` float64, times ``t``) as
    :meth:`Recorder.as_arrays` columns, each in its declared dtype; a ParameterError
    when an integer or boolean signal holds a value its dtype cannot."""
    out: dict[str, NDArray[Any]] = {TIME_COLUMN: np.asarray(t, np.int64)}
    for s in SIGNALS:
        raw = buf[:, _SLOTS[s.name]]
        dtype = np.dtype(s.dtype)
        if dtype.kind != "f":
            lo, hi = (0, 1) if dtype.kind == "b" else (np.iinfo(dtype).min,
                                                      np.iinfo(dtype).max)
            bad = ~((raw == np.round(raw)) & (raw >= lo) & (raw <= hi))
            if bad.any():
                r = int(np.argwhere(bad)[0][0])
                raise ParameterError(f"signal {s.name} at {int(t[r])} ns holds "
                                     f"{raw[r].tolist()}; {s.dtype} needs whole numbers "
                                     f"in {lo}..{hi}")
        out[s.name] = raw.astype(dtype)
    return out


def _row_layout() -> tuple[dict[str, slice | int], int]:
    slots: dict[str, slice | int] = {}
    offset = 0
    for s in SIGNALS:
        slots[s.name] = slice(offset, offset + s.width) if s.width else offset
        offset += s.width or 1
    return slots, offset


_SLOTS, _ROW_WIDTH = _row_layout()
#: Columns of the recorder's float64 row buffer (every signal's values side by side).
ROW_WIDTH = _ROW_WIDTH
#: Each signal's place in a row of the buffer: its column (a scalar) or columns (a slice).
ROW_SLOTS: Mapping[str, slice | int] = _SLOTS


def _bad_value(signals: Mapping[str, ArrayLike]) -> ParameterError:
    for name, value in signals.items():
        s = SIGNAL_BY_NAME[name]
        want = (s.width,) if s.width else ()
        try:
            got = np.shape(value)
            np.asarray(value, float)
        except (ValueError, TypeError):
            got = None
        if got != want:
            shape = f"{s.width} values" if s.width else "a scalar"
            return ParameterError(f"signal {name} takes {shape}, got {value!r}")
    return ParameterError("a signal value does not fit its column")


def check_arrays(arrays: Mapping[str, NDArray[Any]]) -> int:
    """Check that ``arrays`` look like :meth:`Recorder.as_arrays` output; return the row count.

    Optional signals may be missing (the readers treat them as NaN).
    """
    if TIME_COLUMN not in arrays:
        raise ParameterError(f"recorded arrays have no {TIME_COLUMN!r} column")
    n = len(arrays[TIME_COLUMN])
    for s in SIGNALS:
        col = arrays.get(s.name)
        if col is None:
            if s.required:
                raise ParameterError(f"recorded arrays have no {s.name!r} column")
            continue
        want = (n, s.width) if s.width else (n,)
        if col.shape != want:
            raise ParameterError(f"recorded {s.name!r} has shape {col.shape}, expected {want}")
    return n


def column(arrays: Mapping[str, NDArray[Any]], name: str) -> NDArray[np.float64]:
    """A signal's column as float, NaN-filled when an optional signal is missing."""
    s = SIGNAL_BY_NAME[name]
    col = arrays.get(name)
    if col is None:
        n = len(arrays[TIME_COLUMN])
        return np.full((n, s.width) if s.width else (n,), np.nan)
    return np.asarray(col, float)


def rising_edges(flags: ArrayLike) -> NDArray[np.bool_]:
    """Where a boolean column (n,) or columns (n, k) turn true, same shape.

    Row 0 counts as an edge when it starts true (a unit that boots safe has
    entered its safe state).
    """
    f = np.asarray(flags, bool)
    prev = np.concatenate([np.zeros_like(f[:1]), f[:-1]])
    return f & ~prev


def safe_state_events(arrays: Mapping[str, NDArray[Any]],
                      names: Sequence[str]) -> list[RunEvent]:
    """Safe-state entries and exits of every unit, from the ``safe`` column.

    ``names`` are the seven unit names (:func:`unit_names`). Events are in time
    order, unit order within one instant.
    """
    t = np.asarray(arrays[TIME_COLUMN], np.int64)
    safe = np.asarray(arrays["safe"], bool)
    if safe.shape[1:] != (len(names),):
        raise ParameterError(f"'safe' has {safe.shape[1:]} units, names give {len(names)}")
    prev = np.concatenate([np.zeros_like(safe[:1]), safe[:-1]])
    changes = np.argwhere(safe != prev)  # rows in order, then units
    return [RunEvent(int(t[r]), "safe_state_entry" if safe[r, u] else "safe_state_exit",
                     names[u]) for r, u in changes]


def finite_or_none(x: float) -> float | None:
    """``x`` as a Python float, or None when it is NaN or infinite (JSON has neither)."""
    x = float(x)
    return x if math.isfinite(x) else None
