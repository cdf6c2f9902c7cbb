"""The paper's figures, rendered from synthetic arrays."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread

from hil_tests.plots import (
    Marks,
    _absolute,
    plot_pm_air,
    plot_run,
    plot_single_support,
    plot_suspended,
    single_support_figures,
    valve_levels,
)
from hil_tests.recorder import MUSCLE_FRONT_REAR
from hil_tests.summary import Criterion
from lucy_hil.errors import ParameterError
from plant.mechanics import JOINT_NAMES, Mechanics
from plant.params import PlantParams
from tests.hil.test_recorder import synthetic_recorder

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png(path: Path) -> None:
    assert path.exists() and path.read_bytes()[:8] == PNG_SIGNATURE
    image = imread(path)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300


def test_single_support_figures(tmp_path: Path) -> None:
    arrays = synthetic_recorder(300).as_arrays()
    paths = plot_single_support(arrays, tmp_path / "plots", "synthetic")
    assert [p.name for p in paths] == [
        "fig09_upper_leg.png", "fig13_upper_body.png", "fig10_knee_front_pressure.png",
        "fig11_knee_rear_pressure.png", "fig12_knee_torque.png", "fig14_ankle_torque.png",
        "fig15_zmp.png"]
    for p in paths:
        check_png(p)
    assert sorted(q.name for q in (tmp_path / "plots").iterdir()) == sorted(p.name for p in paths)


def test_suspended_figures(tmp_path: Path) -> None:
    arrays = synthetic_recorder(300, "suspended").as_arrays()
    paths = plot_run(arrays, "suspended", tmp_path, "air walk")
    assert [p.name for p in paths] == ["fig16_joint_tracking.png",
                                       "fig17_knee_front_pressure.png",
                                       "fig18_knee_rear_pressure.png"]
    for p in paths:
        check_png(p)
    right = plot_suspended(arrays, tmp_path / "right", leg="right")
    assert len(right) == 3
    with pytest.raises(ParameterError, match="leg must be"):
        plot_suspended(arrays, tmp_path, leg="middle")


def test_pm_and_air_figure(tmp_path: Path) -> None:
    arrays = synthetic_recorder(300).as_arrays()
    pm = (2.0e5, 1.7e5, 1.8e5, 1.8e5, 1.8e5, 2.0e5)
    paths = plot_run(arrays, "single_support", tmp_path, "synthetic", pm_pa=pm,
                     pm_auto=(False, True, True, True, True, False))
    assert paths[-1].name == "pm_air.png" and len(paths) == 8
    check_png(paths[-1])
    without = {k: v for k, v in arrays.items() if k != "air_drawn_joint_kg"}  # optional
    check_png(plot_pm_air(without, "suspended", pm, tmp_path / "s"))
    with pytest.raises(ParameterError, match="pm_pa needs 6"):
        plot_pm_air(arrays, "single_support", pm[:3], tmp_path)


def test_plot_run_checks_its_input(tmp_path: Path) -> None:
    arrays = synthetic_recorder(20).as_arrays()
    with pytest.raises(ParameterError, match="unknown configuration"):
        plot_run(arrays, "hopping", tmp_path)
    bad = {k: v for k, v in arrays.items() if k != "p_pa"}
    with pytest.raises(ParameterError, match="p_pa"):
        plot_run(bad, "single_support", tmp_path)


def test_optional_signals_may_be_missing(tmp_path: Path) -> None:
    arrays = synthetic_recorder(50).as_arrays()
    for name in ("zmp_des_x_m", "tau_cmd_nm", "p_meas_pa"):
        del arrays[name]
    assert len(plot_run(arrays, "single_support", tmp_path)) == 7


def test_valve_levels_follow_the_paper() -> None:
    # small peak up: one inlet; larger: two; small down: one outlet; larger: four
    levels = valve_levels(np.array([0, 1, 2, -1, -4, -2]))
    assert levels[:5].tolist() == [0.0, 1.0, 2.0, -1.0, -2.0]
    assert -2.0 < levels[5] < -1.0


def test_absolute_angles_from_joint_angles() -> None:
    # single support: theta_1 = ankle, theta_2 = theta_1 - knee, theta_3 = theta_2 - hip
    mech = Mechanics(PlantParams.default(), "single_support")
    joint = np.array([[0.1, 0.6, -0.2, -0.1, 0.5, 0.05], [0.0, 0.3, 0.1, 0.2, 0.4, -0.1]])
    q = _absolute(mech, joint)
    np.testing.assert_allclose(q[:, 0], joint[:, 0])
    np.testing.assert_allclose(q[:, 1], joint[:, 0] - joint[:, 1])
    np.testing.assert_allclose(q[:, 2], joint[:, 0] - joint[:, 1] - joint[:, 2])
    for row_q, row_joint in zip(q, joint, strict=True):
        np.testing.assert_allclose(mech.joint_angles(row_q), row_joint)


# --- faults, limits and the valve axis -------------------------------------------------------
def _vlines_at(ax: Any) -> list[float]:
    return [float(line.get_xdata()[0]) for line in ax.lines
            if str(line.get_label()).startswith("fault") or line.get_linestyle() == ":"]


def _bands(ax: Any) -> list[tuple[float, float]]:
    out = []
    for patch in ax.patches:  # axhspan: a rectangle in axes-x, data-y
        ys = patch.get_path().transformed(patch.get_patch_transform()).vertices[:, 1]
        out.append((round(float(ys.min()), 9), round(float(ys.max()), 9)))
    return out


def test_figures_mark_faults_and_draw_criterion_limits() -> None:
    arrays = synthetic_recorder(300).as_arrays()
    marks = Marks(faults=[(0.05, "link_loss"), (0.1, "link_loss")],
                  criteria=[Criterion("zmp", "zmp_x_m", min=-0.03, max=0.03),
                            Criterion("p", "joints.*.pressure_bar.*", min=0.0, max=3.6),
                            Criterion("knee_only", "joints.stance_knee.torque_nm", max=50.0)])
    figures = dict(single_support_figures(arrays, "synthetic", marks))
    for name, fig in figures.items():
        for ax in fig.axes:
            if ax.get_ylabel() != "valve action":
                assert _vlines_at(ax) == [0.05, 0.1], name  # every axis, both instants
    zmp_legend = figures["fig15_zmp.png"].axes[0].get_legend()
    assert zmp_legend is not None
    legend = [t.get_text() for t in zmp_legend.get_texts()]
    assert "fault: link_loss" in legend and legend.count("fault: link_loss") == 1
    # the ZMP's band in the figure's centimetres, the pressures' in bar
    assert _bands(figures["fig15_zmp.png"].axes[0]) == [(-3.0, 3.0)]
    assert _bands(figures["fig10_knee_front_pressure.png"].axes[0]) == [(0.0, 3.6)]
    # a one-sided limit is a line, on the figure of the joint it names only
    knee = figures["fig12_knee_torque.png"].axes[0]
    assert [np.asarray(line.get_ydata())[0] for line in knee.lines
            if line.get_linestyle() == "--" and line.get_color() == "C2"] == [50.0]
    ankle = figures["fig14_ankle_torque.png"].axes[0]
    assert not [line for line in ankle.lines if line.get_color() == "C2"]


def test_the_valve_trace_has_its_own_axis() -> None:
    arrays = synthetic_recorder(300).as_arrays()
    fig = dict(single_support_figures(arrays))["fig10_knee_front_pressure.png"]
    pressure, valves = fig.axes
    assert valves.get_ylabel() == "valve action" and pressure.get_ylabel().startswith("Pressure")
    trace = valves.lines[0]
    idx = MUSCLE_FRONT_REAR[JOINT_NAMES["single_support"].index("stance_knee")][0]
    np.testing.assert_array_equal(trace.get_ydata(), valve_levels(arrays["valves"][:, idx]))
    assert [t.get_text() for t in valves.get_yticklabels()] == [
        "4 outlets", "1 outlet", "closed", "1 inlet", "2 inlets"]
    assert not any(line.get_label() == "valve actions" for line in pressure.lines)


def test_a_far_limit_does_not_squash_the_signal() -> None:
    arrays = synthetic_recorder(300).as_arrays()
    zmp_cm = arrays["zmp_x_m"] * 100
    far = Marks(criteria=[Criterion("stays_up", "zmp_x_m", min=-0.10, max=0.20)])
    ax = dict(single_support_figures(arrays, marks=far))["fig15_zmp.png"].axes[0]
    lo, hi = ax.get_ylim()
    span = float(np.nanmax(zmp_cm) - np.nanmin(zmp_cm))
    assert hi - lo < 2 * span + 1e-9 < 30.0  # the view follows the signal
    assert _bands(ax) == [(-10.0, 20.0)]  # the whole band is drawn (beyond the view)
