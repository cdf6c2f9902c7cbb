"""PNG plots of a run, reproducing the paper's Figs. 9-16 from the recorder's arrays.

Single support (paper §5):

* Fig. 9 ``fig09_upper_leg.png``: stance upper-leg absolute angle theta_2 and rate;
* Figs. 10, 11 ``fig10_knee_front_pressure.png``, ``fig11_knee_rear_pressure.png``:
  the stance knee's front and rear muscle, desired and actual pressure, with
  the valve actions drawn as in the paper: a horizontal line at the initial
  pressure while the muscle is closed, a small peak up for one inlet open, a
  larger one for two, a small peak down for one outlet, a larger one for four;
* Fig. 12 ``fig12_knee_torque.png``: stance knee torque, pneumatic vs perfect tracking;
* Fig. 13 ``fig13_upper_body.png``: upper-body absolute angle theta_3 and rate;
* Fig. 14 ``fig14_ankle_torque.png``: stance ankle torque, pneumatic vs perfect tracking;
* Fig. 15 ``fig15_zmp.png``: the ZMP, actual and (when recorded) for perfect tracking.

Suspended (paper §6): Fig. 16 ``fig16_joint_tracking.png`` (desired and
measured ankle, knee and hip of one leg) and Figs. 17, 18 (that knee's front
and rear pressures, drawn like Figs. 10 and 11).

Every figure marks the run's faults (a dotted vertical line at each fault's start
and end, labelled with its kind) and draws the limits of the scenario's criteria
on what it plots (a shaded band between a criterion's ``min`` and ``max``, a
dashed line at each: the ZMP's on Fig. 15, the upper body's on Fig. 13, a muscle's
pressure range on its pressure figure, a joint's torque range on its torque
figure). The valve actions have an axis of their own, on the right.

Walking on the ground (``ground``, the walking plant): ``walk_stick.png``
(stick-figure snapshots of the gait every :data:`STICK_EVERY_S`, left leg blue,
right leg red, the floor, each foot's sole), ``walk_forces.png`` (the floor's
vertical and horizontal force on each foot, touch-downs marked),
``walk_zmp.png`` (the ZMP with the support polygon, the rearmost heel to the
foremost toe of the feet in contact, and the planned ZMP), and Fig. 16 and the
left knee's pressures as for a suspended run.

Every configuration, given the joints' mean pressures: ``pm_air.png``, each joint's pm (eqs.
5-6; the ones the planner chose marked "auto") and the air its two muscles
drew from the supply over the run.

Absolute angles come from the joint angles through the mechanics' own map
(``joint = B q + offset``, :class:`plant.mechanics.Mechanics`): in single
support theta_1 = ankle, theta_2 = theta_1 - knee, theta_3 = theta_2 - hip.
Figures are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas
(no pyplot, no global backend), and written atomically.
"""

from __future__ import annotations

import fnmatch
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from hil_tests.recorder import MUSCLE_FRONT_REAR, TIME_COLUMN, check_arrays, column
from hil_tests.runlog import atomic_output
from hil_tests.spec import CONFIGURATIONS, JOINT_NAMES
from hil_tests.walk import FEET, touchdowns, track
from lucy_hil.errors import ParameterError
from plant.floating import FloatingMechanics
from plant.mechanics import Mechanics
from plant.params import PA_PER_BAR, PlantParams

FloatArray = NDArray[np.float64]
_DPI = 120
_SIZE_IN = (6.4, 4.0)
#: The valve axis: its levels (:func:`valve_levels`) and what each means.
_VALVE_TICKS = {-2.0: "4 outlets", -1.0: "1 outlet", 0.0: "closed", 1.0: "1 inlet",
                2.0: "2 inlets"}
#: The valve axis spans more than its levels, so the trace keeps to the lower part.
_VALVE_AXIS = (-2.5, 6.0)


class Criterion(Protocol):
    """What the figures need of a criterion (:class:`hil_tests.summary.Criterion`)."""

    @property
    def name(self) -> str: ...
    @property
    def signal(self) -> str: ...
    @property
    def min(self) -> float | None: ...
    @property
    def max(self) -> float | None: ...


@dataclass(frozen=True)
class Marks:
    """What the figures draw besides the signals: ``faults`` ``(t_s, label)`` (time after
    the release, the fault's kind) and the scenario's ``criteria``."""

    faults: Sequence[tuple[float, str]] = ()
    criteria: Sequence[Criterion] = ()

    def decorate(self, axes: Sequence[Axes], summary_path: str | None = None,
                 scale: float = 1.0) -> None:
        """Fault lines on every axis; on ``axes[0]`` the limits of the criteria whose key
        path matches ``summary_path`` (a concrete summary key, e.g. ``zmp_x_m``), in the
        figure's units (the summary's times ``scale``). The view widens to show a limit
        within one data span of the signal; a farther one stays off it (its band fills
        the view) rather than squash the signal."""
        for i, ax in enumerate(axes):
            labelled: set[str] = set()
            for t_s, label in self.faults:
                ax.axvline(t_s, color="C3", ls=":", lw=1.0,
                           label=None if label in labelled else f"fault: {label}")
                labelled.add(label)
            if i == 0 and summary_path is not None:
                self._limits(ax, summary_path, scale)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize=8)

    def _limits(self, ax: Axes, summary_path: str, scale: float) -> None:
        y0, y1 = ax.get_ylim()
        lo_view, hi_view = y0, y1
        for c in self.criteria:
            if not fnmatch.fnmatchcase(summary_path, c.signal):
                continue
            lo, hi = (None if x is None else x * scale for x in (c.min, c.max))
            if lo is not None and hi is not None:
                ax.axhspan(lo, hi, color="C2", alpha=0.08, lw=0, label=f"{c.name} limits")
            for limit in (lo, hi):
                if limit is None:
                    continue
                ax.axhline(limit, color="C2", ls="--", lw=0.8,
                           label=None if None not in (lo, hi) else f"{c.name} limit")
                if y0 - (y1 - y0) <= limit <= y1 + (y1 - y0):
                    lo_view, hi_view = min(lo_view, limit), max(hi_view, limit)
        margin = 0.03 * (hi_view - lo_view)
        ax.set_ylim(lo_view - margin * (lo_view < y0), hi_view + margin * (hi_view > y1))


def _absolute(mech: Mechanics, joint: FloatArray) -> FloatArray:
    """Absolute angles from joint angles, rows of 6 (``joint = B q + offset``)."""
    return np.asarray(np.linalg.solve(mech.rel_matrix, (joint - mech.rel_offset).T).T, float)


def _absolute_rates(mech: Mechanics, joint_rates: FloatArray) -> FloatArray:
    """Absolute rates from joint rates (``w_joint = B w``)."""
    return np.asarray(np.linalg.solve(mech.rel_matrix, joint_rates.T).T, float)


def valve_levels(valves: NDArray[Any]) -> FloatArray:
    """The paper's valve-action trace of one muscle: +1 / +2 for one / two inlets open,
    -1 for one outlet, -2 for four (two and three outlets in between), 0 closed."""
    v = np.asarray(valves, float)
    return np.where(v >= 0, v, -(1.0 + (-v - 1.0) / 3.0))


def _time_s(arrays: Mapping[str, NDArray[Any]]) -> FloatArray:
    t = np.asarray(arrays[TIME_COLUMN], np.int64)
    return (t - (t[0] if t.size else 0)) * 1e-9


def _figure(title: str, rows: int = 1) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(_SIZE_IN[0], _SIZE_IN[1] * (1 if rows == 1 else 0.75 * rows)),
                 dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    fig.suptitle(title, fontsize=10)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("Time (s)")
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    with atomic_output(path) as f:
        f.write(buf.getvalue())
    return path


def _pair(ax: Axes, t: FloatArray, actual: FloatArray, desired: FloatArray, ylabel: str,
          actual_label: str = "actual", desired_label: str = "desired") -> None:
    ax.plot(t, actual, label=actual_label, color="C0", lw=1.2)
    if np.isfinite(desired).any():
        ax.plot(t, desired, label=desired_label, color="C1", lw=1.0, ls="--")
    ax.set_ylabel(ylabel)
    ax.legend(loc="best", fontsize=8)


def _pressure_figure(arrays: Mapping[str, NDArray[Any]], t: FloatArray, joint: int,
                     side: str, joint_name: str, title: str, marks: Marks) -> Figure:
    idx = MUSCLE_FRONT_REAR[joint][0 if side == "front" else 1]
    p = column(arrays, "p_pa")[:, idx] / PA_PER_BAR
    p_des = column(arrays, "p_des_pa")[:, idx] / PA_PER_BAR
    fig, (ax,) = _figure(f"{title}: {side} muscle of the {joint_name.replace('_', ' ')}")
    _pair(ax, t, p, p_des, f"Pressure {side} muscle (bar)")
    valves = ax.twinx()  # the valve actions' own axis (the paper draws them as peaks)
    valves.plot(t, valve_levels(np.asarray(arrays["valves"])[:, idx]), color="0.45", lw=0.7,
                drawstyle="steps-post", label="valve actions")
    valves.set_ylim(*_VALVE_AXIS)
    valves.set_yticks(list(_VALVE_TICKS), list(_VALVE_TICKS.values()), fontsize=7)
    valves.set_ylabel("valve action", fontsize=8)
    marks.decorate([ax], f"joints.{joint_name}.pressure_bar.{side}")
    handles, labels = ax.get_legend_handles_labels()
    more, more_labels = valves.get_legend_handles_labels()
    old = ax.get_legend()
    if old is not None:
        old.remove()  # one legend for both axes, above both
    valves.legend(handles + more, labels + more_labels, loc="best", fontsize=8)
    return fig


def single_support_figures(arrays: Mapping[str, NDArray[Any]], title: str = "single support",
                           marks: Marks | None = None) -> list[tuple[str, Figure]]:
    """Figs. 9-15 of a single-support run: ``(file name, figure)``."""
    check_arrays(arrays)
    marks = marks or Marks()
    joints = JOINT_NAMES["single_support"]
    mech = Mechanics(PlantParams.default(), "single_support")
    t = _time_s(arrays)
    q = _absolute(mech, column(arrays, "q_rad"))
    q_des = _absolute(mech, column(arrays, "q_des_rad"))
    w = _absolute_rates(mech, column(arrays, "qd_rad_s"))
    w_des = _absolute_rates(mech, column(arrays, "qd_des_rad_s"))
    out = []
    for number, k, name, what, path in ((9, 1, "upper_leg", "stance upper leg", None),
                                        (13, 2, "upper_body", "upper body", "body_angle_deg")):
        theta = rf"$\theta_{k + 1}$"
        fig, (a1, a2) = _figure(f"{title}: {what}, absolute angle {theta}", rows=2)
        _pair(a1, t, np.degrees(q[:, k]), np.degrees(q_des[:, k]), f"{theta} (deg)")
        _pair(a2, t, np.degrees(w[:, k]), np.degrees(w_des[:, k]),
              rf"$\dot\theta_{k + 1}$ (deg/s)")
        marks.decorate([a1, a2], path)
        out.append((f"fig{number:02d}_{name}.png", fig))
    knee = joints.index("stance_knee")
    for number, side in ((10, "front"), (11, "rear")):
        out.append((f"fig{number}_knee_{side}_pressure.png",
                    _pressure_figure(arrays, t, knee, side, "stance_knee", title, marks)))
    tau = column(arrays, "tau_nm")
    tau_ff = column(arrays, "tau_ff_nm")
    for number, joint, name in ((12, "stance_knee", "knee"), (14, "stance_ankle", "ankle")):
        k = joints.index(joint)
        fig, (ax,) = _figure(f"{title}: torque in the {joint.replace('_', ' ')}")
        _pair(ax, t, tau[:, k], tau_ff[:, k], "Joint torque (N m)",
              "torque (pneumatic tracking)", "torque (perfect tracking)")
        marks.decorate([ax], f"joints.{joint}.torque_nm")
        out.append((f"fig{number}_{name}_torque.png", fig))
    fig, (ax,) = _figure(f"{title}: zero moment point")
    _pair(ax, t, column(arrays, "zmp_x_m") * 100.0, column(arrays, "zmp_des_x_m") * 100.0,
          "ZMP forward of the ankle (cm)", "ZMP (pneumatic tracking)", "ZMP (perfect tracking)")
    marks.decorate([ax], "zmp_x_m", scale=100.0)
    out.append(("fig15_zmp.png", fig))
    return out


def suspended_figures(arrays: Mapping[str, NDArray[Any]], title: str = "suspended",
                      leg: str = "left", marks: Marks | None = None,
                      ) -> list[tuple[str, Figure]]:
    """Fig. 16 (ankle, knee, hip of ``leg``: desired and measured) and Figs. 17, 18
    (that knee's pressures) of a suspended run: ``(file name, figure)``."""
    if leg not in ("left", "right"):
        raise ParameterError(f"leg must be 'left' or 'right', got {leg!r}")
    check_arrays(arrays)
    marks = marks or Marks()
    joints = JOINT_NAMES["suspended"]
    t = _time_s(arrays)
    measured = column(arrays, "q_meas_rad")
    if not np.isfinite(measured).any():
        measured = column(arrays, "q_rad")
    desired = column(arrays, "q_des_rad")
    fig, axes = _figure(f"{title}: {leg} leg, desired and measured joint angles", rows=3)
    for ax, part in zip(axes, ("ankle", "knee", "hip"), strict=True):
        k = joints.index(f"{leg}_{part}")
        _pair(ax, t, np.degrees(measured[:, k]), np.degrees(desired[:, k]),
              f"{part} (deg)", "measured", "desired")
    marks.decorate(axes)
    out = [("fig16_joint_tracking.png", fig)]
    knee = joints.index(f"{leg}_knee")
    for number, side in ((17, "front"), (18, "rear")):
        out.append((f"fig{number}_knee_{side}_pressure.png",
                    _pressure_figure(arrays, t, knee, side, f"{leg}_knee", title, marks)))
    return out


#: Stick-figure snapshots of a walk, one every this many seconds.
STICK_EVERY_S = 0.25
_LEG_COLOURS = ("C0", "C3")


def walk_figures(arrays: Mapping[str, NDArray[Any]], title: str = "walk",
                 marks: Marks | None = None, params: PlantParams | None = None,
                 ) -> list[tuple[str, Figure]]:
    """The walking figures (module doc) of a walking-plant run: ``(file name, figure)``."""
    check_arrays(arrays)
    marks = marks or Marks()
    params = params or PlantParams.default()
    tr = track(arrays, params)
    t = tr.t_s - (tr.t_s[0] if tr.t_s.size else 0.0)
    tds = touchdowns(tr)
    out: list[tuple[str, Figure]] = []
    # stick figures
    mech = FloatingMechanics(params)
    fig = Figure(figsize=(12.0, 3.6), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    fig.suptitle(f"{title}: the gait every {STICK_EVERY_S:g} s (left leg blue, right red)",
                 fontsize=10)
    rows: Sequence[int] = (np.searchsorted(t, np.arange(0.0, t[-1] + 1e-9, STICK_EVERY_S))
                           .tolist() if t.size else [])
    for k in rows:
        q = tr.q[min(int(k), len(t) - 1)]
        if not np.isfinite(q).all():
            continue
        p = {name: mech.point(name, q) for name in mech.K_points}
        ax.plot(*np.array([p["hip"], p["head"]]).T, color="0.3", lw=1.2)
        for f, side in enumerate(FEET):
            chain = [p["hip"], p[f"{side}_knee"], p[f"{side}_ankle"]]
            ax.plot(*np.array(chain).T, color=_LEG_COLOURS[f], lw=0.9)
            ax.plot(*np.array([p[f"{side}_heel"], p[f"{side}_toe"], p[f"{side}_ankle"],
                               p[f"{side}_heel"]]).T, color=_LEG_COLOURS[f], lw=0.6)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    out.append(("walk_stick.png", fig))
    # ground forces per foot
    fig, (a1, a2) = _figure(f"{title}: the floor's force on each foot", rows=2)
    fx = np.stack([column(arrays, "fx_left_n"), column(arrays, "fx_right_n")], axis=-1)
    for f, side in enumerate(FEET):
        a1.plot(t, tr.fy_n[:, f], color=_LEG_COLOURS[f], lw=1.0, label=side)
        a2.plot(t, fx[:, f], color=_LEG_COLOURS[f], lw=1.0, label=side)
    for k, f in tds:
        a1.axvline(t[k], color=_LEG_COLOURS[f], lw=0.5, ls=":")
    a1.set_ylabel("vertical (N)")
    a2.set_ylabel("horizontal (N)")
    a1.legend(loc="upper right", fontsize=7)
    marks.decorate([a1, a2])
    out.append(("walk_forces.png", fig))
    # the ZMP and the support polygon
    fig, (ax,) = _figure(f"{title}: ZMP and support polygon")
    ax.fill_between(t, tr.support_lo_m, tr.support_hi_m, color="0.85",
                    label="support polygon (feet in contact)")
    ax.plot(t, tr.zmp_x_m, color="C0", lw=1.0, label="ZMP (centre of pressure)")
    planned = column(arrays, "zmp_des_x_m")
    if np.isfinite(planned).any():
        ax.plot(t, planned, color="C1", lw=0.9, ls="--", label="planned (perfect tracking)")
    ax.set_ylabel("x (m)")
    ax.legend(loc="upper left", fontsize=7)
    marks.decorate([ax])
    out.append(("walk_zmp.png", fig))
    return out


def _save_all(figures: Sequence[tuple[str, Figure]], out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    return [_save(fig, out / name) for name, fig in figures]


def plot_single_support(arrays: Mapping[str, NDArray[Any]], out_dir: str | Path,
                        title: str = "single support", marks: Marks | None = None,
                        ) -> list[Path]:
    """Figs. 9-15 of a single-support run into ``out_dir``; the files written."""
    return _save_all(single_support_figures(arrays, title, marks), out_dir)


def plot_suspended(arrays: Mapping[str, NDArray[Any]], out_dir: str | Path,
                   title: str = "suspended", leg: str = "left",
                   marks: Marks | None = None) -> list[Path]:
    """Fig. 16 (ankle, knee, hip of ``leg``: desired and measured) and Figs. 17, 18
    (that knee's pressures) of a suspended run into ``out_dir``; the files written."""
    return _save_all(suspended_figures(arrays, title, leg, marks), out_dir)


def plot_pm_air(arrays: Mapping[str, NDArray[Any]], configuration: str, pm_pa: Sequence[float],
                out_dir: str | Path, title: str = "run",
                pm_auto: Sequence[bool] | None = None) -> Path:
    """``pm_air.png``: each joint's mean pressure pm (bars; "auto" where the planner
    chose it) and the air each joint drew from the supply over the run (lines, g)."""
    check_arrays(arrays)
    if len(pm_pa) != len(JOINT_NAMES[configuration]):
        raise ParameterError(f"pm_pa needs {len(JOINT_NAMES[configuration])} values, "
                             f"got {len(pm_pa)}")
    joints = JOINT_NAMES[configuration]
    auto = list(pm_auto) if pm_auto is not None else [False] * len(joints)
    t = _time_s(arrays)
    air_g = column(arrays, "air_drawn_joint_kg") * 1e3
    air_g = air_g - (air_g[0] if air_g.size else 0.0)
    fig, (a1, a2) = _figure(f"{title}: mean pressure and air per joint", rows=2)
    a2.set_xlabel("")
    x = np.arange(len(joints))
    bars = a1.bar(x, np.asarray(pm_pa, float) / PA_PER_BAR,
                  color=["C2" if a else "C0" for a in auto])
    for bar, a in zip(bars, auto, strict=True):
        a1.annotate(f"{bar.get_height():.2f}" + (" auto" if a else ""),
                    (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center",
                    va="bottom", fontsize=7)
    a1.set_xticks(x, [n.replace("_", " ") for n in joints], fontsize=7)
    a1.set_ylabel("pm (bar)")
    for k, name in enumerate(joints):
        a2.plot(t, air_g[:, k], lw=1.0, label=name.replace("_", " "))
    a2.set_ylabel("Air drawn (g)")
    a2.set_xlabel("Time (s)")
    a2.legend(loc="upper left", fontsize=7, ncol=2)
    return _save(fig, Path(out_dir) / "pm_air.png")


def plot_run(arrays: Mapping[str, NDArray[Any]], configuration: str, out_dir: str | Path,
             title: str | None = None, marks: Marks | None = None,
             pm_pa: Sequence[float] | None = None,
             pm_auto: Sequence[bool] | None = None) -> list[Path]:
    """The paper's figures for a run of ``configuration``, with ``marks`` (its faults and
    criteria), and, given the joints' mean pressures, :func:`plot_pm_air`; the files
    written."""
    if configuration not in CONFIGURATIONS:
        raise ParameterError(f"unknown configuration {configuration!r}; valid: "
                             f"{', '.join(CONFIGURATIONS)}")
    if configuration == "single_support":
        written = plot_single_support(arrays, out_dir, title or "single support", marks)
    elif configuration == "ground":
        written = _save_all([*walk_figures(arrays, title or "walk", marks),
                             *suspended_figures(arrays, title or "walk", marks=marks)], out_dir)
    else:
        written = plot_suspended(arrays, out_dir, title or "suspended", marks=marks)
    if pm_pa is not None:
        written.append(plot_pm_air(arrays, configuration, pm_pa, out_dir,
                                   title or configuration.replace("_", " "), pm_auto))
    return written


__all__: Sequence[str] = ("Marks", "plot_pm_air", "plot_run", "plot_single_support",
                          "plot_suspended", "single_support_figures", "suspended_figures",
                          "valve_levels", "walk_figures")
