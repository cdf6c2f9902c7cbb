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

import numpy as np
from numpy.typing import NDArray

from bus import messages, regmap
from bus.dpram import VAL
from hil_tests.recorder import Recorder
from plant.mechanics import Mechanics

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
    """The host group of one period: the trajectory's sample ``k``, the controller's
    measured angles and commanded torques, and the true model's perfect-tracking
    torques and ZMP (eq. 2 inverse dynamics on the desired motion; Figs. 12, 14, 15)."""

    def __init__(self, trajectory: TabulatedTrajectory, true_params: PlantParams,
                 configuration: str) -> None:
        self.trajectory = trajectory
        self._tau_ff: NDArray[np.float64] | None = None
        if configuration == "ground":  # a walk: its own inverse dynamics (host_pc.walking),
            # every row once (a real-time host records each period in its loop)
            from host_pc.walking import GroundPlanner
            plan = trajectory.plan  # type: ignore[attr-defined]
            walk = GroundPlanner(true_params)
            self._tau_ff = np.array([walk.joint_torques(plan, k) for k in range(len(plan.t_s))])
            self._zmp = plan.zmp_plan_m
            configuration = "single_support"  # its coordinates (hil_tests.spec)
        self.mechanics = Mechanics(true_params, configuration)  # type: ignore[arg-type]
        self._B = self.mechanics.rel_matrix
        self._off = self.mechanics.rel_offset
        self._single = configuration == "single_support" and self._tau_ff is None

    def __call__(self, k: int, measured_rad: NDArray[np.float64] | None,
                 stats: CycleStats | None) -> dict[str, Any]:
        mech = self.mechanics
        q_des, w_des, wd_des = self.trajectory.sample(k)
        if self._tau_ff is not None:
            row = min(max(k, 0), len(self._tau_ff) - 1)
            return {
                "q_des_rad": self._B @ q_des, "qd_des_rad_s": self._B @ w_des,
                "q_meas_rad": measured_rad if measured_rad is not None else _NAN6,
                "tau_ff_nm": self._tau_ff[row],
                "tau_cmd_nm": np.array(stats.tau_nm) if stats is not None else _NAN6,
                "zmp_des_x_m": float(self._zmp[row]),
            }
        return {
            "q_des_rad": self._B @ q_des + self._off, "qd_des_rad_s": self._B @ w_des,
            "q_meas_rad": measured_rad if measured_rad is not None else _NAN6,
            "tau_ff_nm": mech.joint_torques(mech.inverse_dynamics(q_des, w_des, wd_des)),
            "tau_cmd_nm": np.array(stats.tau_nm) if stats is not None else _NAN6,
            "zmp_des_x_m": mech.zmp_x(q_des, w_des, wd_des) if self._single else np.nan,
        }


class UnitSignals:
    """The units group in process: each joint unit's pressure words straight from its
    DPRAM's telemetry block, every unit's status word (cheap: serve runs it 2000
    times a second on the wall clock)."""

    def __init__(self, units: Sequence[JointUnit], sensor: SensorUnit) -> None:
        self._all: list[JointUnit | SensorUnit] = [*units, sensor]
        self._mems = [u.dpram.mem for u in units]
        self._words = np.empty((len(units), 4), np.int64)

    def __call__(self) -> dict[str, Any]:
        words = self._words
        for i, m in enumerate(self._mems):
            words[i] = m[VAL, _TM_P_FIRST:_TM_P_FIRST + 4]
        mbar = ((words + 0x8000) & 0xFFFF) - 0x8000  # int16 two's complement
        status = np.array([u.status for u in self._all], np.int64)
        return {"p_des_pa": mbar[:, 2:].ravel() * regmap.PA_PER_MBAR,
                "p_meas_pa": mbar[:, :2].ravel() * regmap.PA_PER_MBAR,
                "unit_status": status, "safe": (status & regmap.ST_SAFE) != 0}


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


class RunRecording:
    """A run's :class:`Recorder` fed by groups (module docstring): :meth:`row` takes
    the host, units and plant groups of one period (a mapping each) and hands the
    row to every :attr:`taps` entry after recording it."""

    def __init__(self, joint_names: Sequence[str], capacity: int = 4096) -> None:
        self.recorder = Recorder(joint_names, capacity=capacity)
        #: Called with every row recorded (``hil_tests.live``); they must not keep it.
        self.taps: list[RowTap] = []

    def row(self, t_ns: int, host: Mapping[str, Any], units: Mapping[str, Any],
            plant: Mapping[str, Any]) -> None:
        self.recorder.record(t_ns, **host, **units, **plant)
        if self.taps:
            merged = {**host, **units, **plant}
            for tap in self.taps:
                tap(t_ns, merged)
