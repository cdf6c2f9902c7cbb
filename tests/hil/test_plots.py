"""The paper's figures, rendered from synthetic arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hil_tests.plots import (
    _absolute,
    plot_pm_air,
    plot_run,
    plot_single_support,
    plot_suspended,
    valve_levels,
)
from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics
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
