"""One recording of a run's signals, whoever runs it: the bench, serve, a host over a link.

Every run records one row of :data:`hil_tests.recorder.SIGNALS` per host
period, in three groups, each from one source:

* **host** (:class:`HostSignals`): the trajectory's sample, what the controller
  measured and asked for (``q_meas_rad``, ``tau_cmd_nm``) and the perfect-tracking
  references of the true model (``tau_ff_nm``, ``zmp_des_x_m``);
* **units**: the units' pressures and status, read in process from their DPRAM
  telemetry blocks (:func:`unit_signals`) or, over a link, from the TELEMETRY
  reply (:class:`TelemetrySignals`);
* **plant**: :meth:`plant.port.PlantPort.signals` (or, over a link, the measured
  values standing in for them, :meth:`TelemetrySignals.plant_stand_ins`).

A group a run cannot see is NaN (:data:`NAN_HOST`, :data:`NAN_PLANT`). The
in-process bench (``Testbench``), ``lucy-hil serve`` and ``lucy-hil run --link``
all record through :class:`RunRecording`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from bus import messages, regmap
from bus.dpram import VAL
from hil_tests.recorder import ROW_SLOTS, Recorder
from plant.mechanics import Mechanics, bias_gravity_into, mass_matrix_into
from plant.port import PLANT_SIGNALS, SignalRows

if TYPE_CHECKING:
    from firmware_py.joint_unit import JointUnit
    from firmware_py.sensor_unit import SensorUnit
    from host_pc.cycle import CycleStats
    from host_pc.trajectory import TabulatedTrajectory
    from plant.params import PlantParams

_NAN6 = np.full(regmap.N_JOINT_UNITS, np.nan)
_NAN12 = np.full(2 * regmap.N_JOINT_UNITS, np.nan)
#: The host group of a run with no host (serve).
NAN_HOST: dict[str, Any] = {"q_des_rad": _NAN6, "qd_des_rad_s": _NAN6, "q_meas_rad": _NAN6,
                            "tau_ff_nm": _NAN6}
#: The plant group of a run that cannot see the plant (never used as is: over a link the
#: measured values stand in, :meth:`TelemetrySignals.plant_stand_ins`).
NAN_PLANT: dict[str, Any] = {"q_rad": _NAN6, "qd_rad_s": _NAN6, "tau_nm": _NAN6,
                             "p_pa": _NAN12, "valves": np.zeros(12), "zmp_x_m": np.nan,
                             "body_angle_rad": np.nan, "air_drawn_kg": np.nan}
#: The four telemetry words each joint unit's log takes: p1, p2, p1_des, p2_des.
_TM_P_FIRST = regmap.TM_P1_MBAR
assert (regmap.TM_P2_MBAR, regmap.TM_P1_DES_MBAR, regmap.TM_P2_DES_MBAR) == tuple(
    _TM_P_FIRST + i for i in (1, 2, 3))


class HostSignals:
    """The host group: the trajectory's sample ``k``, the controller's measured angles
    and commanded torques, and the true model's perfect-tracking torques and ZMP
    (eq. 2 inverse dynamics on the desired motion; Figs. 12, 14, 15).

    Only the measured part changes with the run (:meth:`measured`); the rest
    (:data:`REFERENCES`) is a function of the sample ``k`` alone, computed for many
    rows at once (:meth:`references`): bound to a :class:`RunRecording`, the row
    recorded at ``t_ns`` (since the release) gets sample ``t_ns // period_ns`` when
    its rows are read (:meth:`hil_tests.recorder.Recorder.defer`).
    """

    #: The signals that depend on the trajectory's sample alone.
    REFERENCES: tuple[str, ...] = ("q_des_rad", "qd_des_rad_s", "tau_ff_nm", "zmp_des_x_m")

    def __init__(self, trajectory: TabulatedTrajectory, true_params: PlantParams,
                 configuration: str) -> None:
        self.trajectory = trajectory
        #: The host period a row's time counts in: row ``t_ns`` is sample ``t_ns // period``.
        self.period_ns = int(trajectory.period_ns)
        self._tau_ff: NDArray[np.float64] | None = None
        self._ground = configuration == "ground"
        if self._ground:  # a walk: its own inverse dynamics (host_pc.walking),
            # every row once (a real-time host records each period in its loop)
            from host_pc.walking import GroundPlanner
            plan = trajectory.plan  # type: ignore[attr-defined]
            walk = GroundPlanner(true_params)
            self._tau_ff = np.array([walk.joint_torques(plan, k) for k in range(len(plan.t_s))])
            self._zmp = np.asarray(plan.zmp_plan_m, float)
            configuration = "single_support"  # its coordinates (hil_tests.spec)
        self.mechanics = Mechanics(true_params, configuration)  # type: ignore[arg-type]
        self._B = self.mechanics.rel_matrix
        self._off = self.mechanics.rel_offset
        self._single = configuration == "single_support" and not self._ground

    def measured(self, measured_rad: NDArray[np.float64] | None,
                 stats: CycleStats | None) -> dict[str, Any]:
        """The part of one period's host group that comes from the run: the angles the
        controller measured, the torques it commanded (NaN when it has none)."""
        return {"q_meas_rad": measured_rad if measured_rad is not None else _NAN6,
                "tau_cmd_nm": np.array(stats.tau_nm) if stats is not None else _NAN6}

    def references(self, k: NDArray[np.int64]) -> dict[str, NDArray[np.float64]]:
        """:data:`REFERENCES` of samples ``k`` (n,): joint angles and rates (rad, rad/s,
        eq. 9), the perfect-tracking joint torques (N m, eq. 2) and the ZMP (m; NaN
        but in single support) of the desired motion, one row per sample."""
        k = np.asarray(k, np.int64)
        q, w, wd = _samples(self.trajectory, k)
        B = self._B
        if self._tau_ff is not None:
            row = np.clip(k, 0, len(self._tau_ff) - 1)
            return {"q_des_rad": _matvec(B, q), "qd_des_rad_s": _matvec(B, w),
                    "tau_ff_nm": self._tau_ff[row], "zmp_des_x_m": self._zmp[row]}
        return {"q_des_rad": _matvec(B, q) + self._off, "qd_des_rad_s": _matvec(B, w),
                "tau_ff_nm": inverse_dynamics_rows(self.mechanics, q, w, wd),
                "zmp_des_x_m": (zmp_rows(self.mechanics, q, w, wd) if self._single
                                else np.full(len(k), np.nan))}

    def fill(self, rows: NDArray[np.float64], t_ns: NDArray[np.int64]) -> None:
        """:data:`REFERENCES` of recorded rows, in place (a recorder's ``fill``)."""
        for name, value in self.references(t_ns // self.period_ns).items():
            rows[:, ROW_SLOTS[name]] = value

    def __call__(self, k: int, measured_rad: NDArray[np.float64] | None,
                 stats: CycleStats | None) -> dict[str, Any]:
        """The whole host group of period ``k`` (:meth:`references` of one row and
        :meth:`measured`)."""
        ref = self.references(np.array([k]))
        out: dict[str, Any] = {name: v[0] for name, v in ref.items()}
        out["zmp_des_x_m"] = float(out["zmp_des_x_m"])
        out.update(self.measured(measured_rad, stats))
        return out


def _samples(trajectory: TabulatedTrajectory, k: NDArray[np.int64],
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(q, w, w_dot) of samples ``k``, (n, 6) each, as ``trajectory.sample`` gives them
    one by one (row 0 before the start; past the end, its held sample)."""
    n = len(trajectory.q)
    row = np.clip(k, 0, n - 1)
    q, w, wd = trajectory.q[row], trajectory.w[row], trajectory.wdot[row]
    past = k >= n
    if past.any():
        q[past], w[past], wd[past] = trajectory.sample(n)
    return q, w, wd


def _matvec(A: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``A @ x[i]`` for every row ``i`` of ``x`` (n, m): numpy's stacked matmul does one
    matrix-vector product per row, bit for bit what ``A @ x[i]`` gives."""
    return np.matmul(A, x[..., None])[..., 0]


@nb.njit(cache=True)
def _dynamics_rows(M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float,
                   q: np.ndarray, w: np.ndarray, D: np.ndarray, bias: np.ndarray,
                   grav: np.ndarray) -> None:  # pragma: no cover - compiled
    """D(q), C(q, w) w and G(q) of eq. 10 for every row, with the plant's kernels."""
    for i in range(q.shape[0]):
        zr, zi = np.cos(q[i]), np.sin(q[i])
        mass_matrix_into(M, inertia, zr, zi, D[i])
        bias_gravity_into(M, Kg, g, zr, zi, w[i], bias[i], grav[i])


def inverse_dynamics_rows(mech: Mechanics, q: NDArray[np.float64], w: NDArray[np.float64],
                          wdot: NDArray[np.float64]) -> NDArray[np.float64]:
    """``mech.joint_torques(mech.inverse_dynamics(q[i], w[i], wdot[i]))`` for every row
    (N m, (n, 6)): tau = B^-T (D w_dot + C w + G), eq. 2 with Q = B^T tau, in one compiled
    call and three stacked products (bit-identical to the per-row methods:
    tests/hil/test_recording.py)."""
    n = len(q)
    D, bias, grav = np.empty((n, 6, 6)), np.empty((n, 6)), np.empty((n, 6))
    _dynamics_rows(mech.M, mech.inertias_kgm2, mech.Kg, float(mech.gravity_mps2),
                   np.ascontiguousarray(q, float), np.ascontiguousarray(w, float), D, bias, grav)
    Q = np.matmul(D, np.asarray(wdot, float)[..., None])[..., 0] + bias + grav
    B_inv_T = np.asarray(np.linalg.inv(mech.rel_matrix).T, np.float64)  # as Mechanics' own
    return _matvec(B_inv_T, Q)


def zmp_rows(mech: Mechanics, q: NDArray[np.float64], w: NDArray[np.float64],
             wdot: NDArray[np.float64]) -> NDArray[np.float64]:
    """``mech.zmp_x(q[i], w[i], wdot[i])`` for every row (m, (n,)): the centre of
    pressure of :meth:`plant.mechanics.Mechanics.ground_reaction` (Newton-Euler on the
    whole robot, the stance foot flat), the same operations in the same order on a
    leading axis of rows (bit-identical: tests/hil/test_recording.py)."""
    g = mech.gravity_mps2
    m = mech.masses_kg
    q, w, wdot = (np.asarray(x, float) for x in (q, w, wdot))
    e = np.exp(-1j * q)
    z = _matvec(mech.K_com, e)  # type: ignore[arg-type]
    pos = np.stack([z.real, z.imag], axis=-1)
    z = _matvec(mech.K_com, (-1j * wdot - w * w) * e)  # type: ignore[arg-type]
    acc = np.stack([z.real, z.imag], axis=-1)
    fy = (m * (acc[..., 1] + g)).sum(axis=-1) + mech.stance_foot_mass_kg * g
    y0 = -mech.body.ankle_height_m
    moment = (m * ((acc[..., 1] + g) * pos[..., 0] - acc[..., 0] * (pos[..., 1] - y0))
              ).sum(axis=-1)
    moment += (mech.inertias_kgm2 * wdot).sum(axis=-1) * -1.0
    moment += mech.stance_foot_mass_kg * g * mech.stance_foot_com[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(fy != 0.0, moment / fy, np.nan)


class UnitSignals:
    """The units group in process: each joint unit's pressure words straight from its
    DPRAM's telemetry block, every unit's status word (cheap: serve runs it 2000
    times a second on the wall clock).

    Bound to a :class:`RunRecording`, a row takes only the raw words and status
    (:meth:`capture`); the pressures in Pa and the safe flags are computed when the
    rows are read (:meth:`fill`). :meth:`__call__` gives the group at once (the same
    two steps on one row).
    """

    #: The group's signals: :meth:`capture` writes the status words and the pressure
    #: words raw, :meth:`fill` the pressures in Pa and the safe flags.
    SIGNALS: tuple[str, ...] = ("p_des_pa", "p_meas_pa", "unit_status", "safe")

    def __init__(self, units: Sequence[JointUnit], sensor: SensorUnit) -> None:
        self._all: list[JointUnit | SensorUnit] = [*units, sensor]
        #: Each joint unit's four telemetry words (p1, p2, p1_des, p2_des), live views.
        self._views = [u.dpram.mem[VAL, _TM_P_FIRST:_TM_P_FIRST + 4] for u in units]
        self._words = np.empty((len(units), 4), np.int64)
        # capture's compiled form: the DPRAMs and the status words where they live
        mems = tuple(u.dpram.mem for u in units)
        at = [u.status_word_at() for u in self._all]
        states = tuple(a for a, _ in at)
        same = len({nb.typeof(m) for m in mems}) == 1 and len({nb.typeof(a) for a in states}) == 1
        self._compiled = ((mems, states, np.array([i for _, i in at], np.int64))
                          if same and mems else None)

    def capture(self, row: NDArray[np.float64]) -> None:
        """Into a recorder row: the status words, and each joint unit's four words, raw,
        side by side in the 24 columns of ``p_des_pa`` and ``p_meas_pa`` (one compiled
        call, :func:`_capture_words`, when the units' arrays are of one type)."""
        c = self._compiled
        if c is not None:
            _capture_words(c[0], c[1], c[2], row, VAL, _TM_P_FIRST, _P_LO, _STATUS_LO)
            return
        np.concatenate(self._views, out=row[_P_LO:_P_LO + 24])
        row[_STATUS] = [u.status for u in self._all]

    def fill(self, rows: NDArray[np.float64], t_ns: NDArray[np.int64]) -> None:
        """The raw words of :meth:`capture` as pressures (Pa) and the safe flags, in place
        (one compiled pass over the block, :func:`_fill_rows`: serve fills a block of 500
        rows every quarter second inside its wall-clock loop, and numpy's dozen passes
        over strided columns took 240 us of it)."""
        _fill_rows(rows, _P_LO, _STATUS_LO, _SAFE_LO, len(self._all), regmap.ST_SAFE)

    def safe(self) -> NDArray[np.bool_]:
        """Which units are in their safe state now (the ``safe`` signal, at once)."""
        return _safe(np.array([u.status for u in self._all], np.int64))

    def __call__(self) -> dict[str, Any]:
        words = self._words
        for i, v in enumerate(self._views):
            words[i] = v
        p_des, p_meas = _pressures_pa(words)
        status = np.array([u.status for u in self._all], np.int64)
        return {"p_des_pa": p_des, "p_meas_pa": p_meas, "unit_status": status,
                "safe": _safe(status)}


@nb.njit(cache=True)
def _capture_words(mems: tuple[NDArray[np.int64], ...], states: tuple[NDArray[np.int64], ...],
                   status_ix: NDArray[np.int64], row: NDArray[np.float64], val: int,
                   first: int, p_lo: int, status_lo: int) -> None:
    """:meth:`UnitSignals.capture`: joint unit ``k``'s four telemetry words from row
    ``val`` of its DPRAM (words ``first`` ..) into columns ``p_lo + 4 k ..``, unit ``u``'s
    status word (``states[u][status_ix[u]]``) into column ``status_lo + u``."""
    for k in range(len(mems)):
        for i in range(4):
            row[p_lo + 4 * k + i] = mems[k][val, first + i]
    for u in range(len(states)):
        row[status_lo + u] = states[u][status_ix[u]]


@nb.njit(cache=True, inline="always")
def _word_pa(word: float) -> float:
    """A telemetry pressure word (int16 mbar, as its 16 bits) in Pa: exact, whole mbar
    times 100."""
    mbar = ((np.int64(word) + 0x8000) & 0xFFFF) - 0x8000  # int16 two's complement
    return float(mbar) * regmap.PA_PER_MBAR


@nb.njit(cache=True)
def _pressures_into(words: NDArray[np.int64], p_des: NDArray[np.float64],
                    p_meas: NDArray[np.float64]) -> None:
    """:func:`_pressures_pa` for one set of words (6, 4) into two (12,) arrays."""
    for k in range(words.shape[0]):
        for i in range(2):
            p_meas[2 * k + i] = _word_pa(words[k, i])
            p_des[2 * k + i] = _word_pa(words[k, 2 + i])


def _pressures_pa(words: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Desired and measured muscle pressures (Pa, (12,), muscle ``2*k + i``) from the
    joint units' telemetry words p1, p2, p1_des, p2_des ((6, 4), int16 mbar)."""
    p_des = np.empty(2 * len(words))
    p_meas = np.empty(2 * len(words))
    _pressures_into(words, p_des, p_meas)
    return p_des, p_meas


@nb.njit(cache=True)
def _fill_rows(rows: NDArray[np.float64], p_lo: int, status_lo: int, safe_lo: int,
               n_units: int, st_safe: int) -> None:
    """:meth:`UnitSignals.fill`: per row, the joint units' raw words (columns ``p_lo ..
    p_lo + 24``, four per unit: p1, p2, p1_des, p2_des) become the desired pressures
    (Pa, the first 12 of those columns) and the measured ones (the next 12), as
    :func:`_pressures_pa`; each unit's status word (``status_lo + u``) its safe flag
    (``safe_lo + u``: 1.0 in its safe state, else 0.0)."""
    words = np.empty((6, 4), np.int64)
    for r in range(rows.shape[0]):
        for j in range(24):
            words[j // 4, j % 4] = np.int64(rows[r, p_lo + j])
        _pressures_into(words, rows[r, p_lo:p_lo + 12], rows[r, p_lo + 12:p_lo + 24])
        for u in range(n_units):
            rows[r, safe_lo + u] = 1.0 if np.int64(rows[r, status_lo + u]) & st_safe else 0.0


def _safe(status: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Units in their safe state, from their status words (ST_SAFE)."""
    return (status & regmap.ST_SAFE) != 0


_P_DES, _P_MEAS = ROW_SLOTS["p_des_pa"], ROW_SLOTS["p_meas_pa"]
_STATUS, _SAFE = ROW_SLOTS["unit_status"], ROW_SLOTS["safe"]
assert isinstance(_P_DES, slice) and isinstance(_P_MEAS, slice)
if _P_DES.stop != _P_MEAS.start:  # UnitSignals.capture's 24 columns
    raise ImportError("hil_tests.recorder: p_des_pa and p_meas_pa are no longer side by side")
_P_LO = int(_P_DES.start)
assert isinstance(_STATUS, slice) and isinstance(_SAFE, slice)
_STATUS_LO = int(_STATUS.start)
_SAFE_LO = int(_SAFE.start)


class TelemetrySignals:
    """The units group over a link, from the newest TELEMETRY reply (held while none
    comes), and the measured values that stand in for the plant's."""

    def __init__(self) -> None:
        self.p_des = _NAN12.copy()
        self.p_meas = _NAN12.copy()
        self.status = np.zeros(regmap.N_UNITS, np.int64)
        self.zmp = self.body = np.nan
        #: The sensor unit's feet forces (protocol 2.0): fy left, fy right, N.
        self.feet = np.full(2, np.nan)

    def update(self, msg: Any, on_stand: bool) -> None:
        """Take a reply (anything but TELEMETRY is ignored); ``on_stand``: measured while
        the stand held the robot (its ground force is not the ZMP's)."""
        if not isinstance(msg, messages.Telemetry):
            return
        for i, j in enumerate(msg.joints):
            self.p_des[2 * i], self.p_des[2 * i + 1] = j.p1_des_mbar, j.p2_des_mbar
            self.p_meas[2 * i], self.p_meas[2 * i + 1] = j.p1_mbar, j.p2_mbar
            self.status[i] = j.status & 0xFFFF
        s = msg.sensor
        self.status[regmap.SENSOR_UNIT_INDEX] = s.status & 0xFFFF
        self.body = regmap.to_int16(s.body_angle) * 1e-4
        self.zmp = (np.nan if s.status & regmap.ST_COP_INVALID or on_stand
                    else regmap.to_int16(s.cop_x) * 1e-4)
        self.feet[:] = [regmap.to_int16(w) * regmap.N_PER_FORCE_LSB
                        for w in (s.fy_left, s.fy_right)]

    def units(self) -> dict[str, Any]:
        return {"p_des_pa": self.p_des * regmap.PA_PER_MBAR,
                "p_meas_pa": self.p_meas * regmap.PA_PER_MBAR,
                "unit_status": self.status, "safe": (self.status & regmap.ST_SAFE) != 0}

    def plant_stand_ins(self, q_meas: NDArray[np.float64], single_support: bool,
                        ) -> dict[str, Any]:
        """Measured values in the plant's signals: the encoders' angles, the units'
        ADC pressures, the sensor unit's centre of pressure and body angle
        (docs/summary.md, "Over a link"); what the host cannot observe is NaN."""
        out = {"q_rad": q_meas, "qd_rad_s": _NAN6, "tau_nm": _NAN6,
               "p_pa": self.p_meas * regmap.PA_PER_MBAR, "valves": np.zeros(12),
               "zmp_x_m": self.zmp if single_support else np.nan,
               "body_angle_rad": self.body, "air_drawn_kg": np.nan}
        if np.isfinite(self.feet).all():  # the sensor unit's feet forces (walking)
            out.update(zip(("fy_left_n", "fy_right_n"), self.feet.tolist(), strict=True))
        return out


#: ``(t_ns, row) -> None``: sees every recorded row (its signals by name), e.g. the live view.
RowTap = Callable[[int, Mapping[str, Any]], None]


def _first_column(slot: slice | int) -> int:
    return int(slot.start) if isinstance(slot, slice) else int(slot)


class RunRecording:
    """A run's :class:`Recorder` fed by groups (module docstring): :meth:`row` takes
    the host, units and plant groups of one period (a mapping each) and hands the
    row to every :attr:`taps` entry after recording it.

    ``host``: a :class:`HostSignals` whose :data:`HostSignals.REFERENCES` the recorder
    computes when the rows are read (then :meth:`row`'s host group is
    :meth:`HostSignals.measured`); ``units``: a :class:`UnitSignals` that captures the
    units group of every row itself (then :meth:`row`'s units group is empty);
    ``plant``: a plant that writes its group into every row itself
    (:class:`plant.port.SignalRows`; then :meth:`row`'s plant group is empty).
    """

    def __init__(self, joint_names: Sequence[str], capacity: int = 4096, *,
                 host: HostSignals | None = None, units: UnitSignals | None = None,
                 plant: SignalRows | None = None) -> None:
        self.recorder = Recorder(joint_names, capacity=capacity)
        #: Called with every row recorded (``hil_tests.live``); they must not keep it.
        self.taps: list[RowTap] = []
        self._bound: tuple[str, ...] = ()
        if host is not None:
            self.recorder.defer(HostSignals.REFERENCES, host.fill)
            self._bound += HostSignals.REFERENCES
        if units is not None:
            self.recorder.defer(UnitSignals.SIGNALS, units.fill, units.capture)
            self._bound += UnitSignals.SIGNALS
        self._plant_bound = plant is not None
        if plant is not None:
            cols = np.array([_first_column(ROW_SLOTS[n]) for n in PLANT_SIGNALS], np.int64)
            write = plant.signals_into
            self.recorder.defer(PLANT_SIGNALS, None, lambda row: write(row, cols))
            self._bound += PLANT_SIGNALS

    def plant_group(self, plant: Any) -> Callable[[], Mapping[str, Any]]:
        """What :meth:`row`'s plant group is for ``plant`` each period: nothing when the
        recording writes it itself (bound as ``plant``), else its :meth:`signals`."""
        if self._plant_bound:
            return dict
        signals: Callable[[], Mapping[str, Any]] = plant.signals
        return signals

    def row(self, t_ns: int, host: Mapping[str, Any], units: Mapping[str, Any],
            plant: Mapping[str, Any]) -> None:
        self.recorder.record(t_ns, **host, **units, **plant)
        if self.taps:
            merged = {**host, **units, **plant}
            if self._bound:  # the bound groups' signals as recorded (computed now)
                merged.update(self.recorder.last_row(self._bound))
            for tap in self.taps:
                tap(t_ns, merged)
