"""PPAM force/volume (eq. 1) and the antagonistic joints (eq. 4)."""

from __future__ import annotations

import numpy as np
import pytest

from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.muscle import force_function, force_n, muscle_vector, volume_m3
from plant.params import (
    DEFAULT_JOINT_GEOMETRY,
    JOINT_GEOMETRY_SETS,
    PA_PER_BAR,
    MuscleParams,
    PlantParams,
)

MUSCLE = MuscleParams()
MV = muscle_vector(MUSCLE)


def test_force_matches_the_reference_figures() -> None:
    # lucy-parameters.md: F(3 bar, 5 %) ~ 5.0 kN, F(3 bar, 35 %) ~ 0.30 kN, F = 0 at ~0.42.
    assert force_n(3 * PA_PER_BAR, 0.05) == pytest.approx(5.0e3, rel=0.03)
    assert force_n(3 * PA_PER_BAR, 0.35) == pytest.approx(0.30e3, rel=0.05)
    assert MUSCLE.eps_zero_force == pytest.approx(0.42, abs=0.005)
    assert force_n(3 * PA_PER_BAR, MUSCLE.eps_zero_force + 0.01) == 0.0
    # paper §2: "about 5000-6000 N at low contraction" at the working pressure (<= 3.5 bar)
    assert 5000 <= force_n(3.5 * PA_PER_BAR, 0.05) <= 6000


@pytest.mark.parametrize("eps", [0.05, 0.15, 0.25, 0.35])
def test_force_is_linear_in_pressure_and_falls_with_contraction(eps: float) -> None:
    f1, f2, f3 = (force_n(p * PA_PER_BAR, eps) for p in (1, 2, 3))
    assert f2 == pytest.approx(2 * f1, rel=1e-12) and f3 == pytest.approx(3 * f1, rel=1e-12)
    assert force_n(3 * PA_PER_BAR, eps + 0.01) < f3


@pytest.mark.parametrize("eps", [0.01, 0.03, 0.05, 0.1, 0.2, 0.3, 0.35, 0.41])
def test_volume_is_energy_consistent(eps: float) -> None:
    """dV/d(eps) = l^3 f(eps): F = p dV/dx (checked numerically)."""
    h = 1e-6
    dv = (volume_m3(eps + h, MV) - volume_m3(eps - h, MV)) / (2 * h)
    assert dv == pytest.approx(MUSCLE.length_m ** 3 * force_function(eps, MV), rel=1e-6)


def test_volume_reference_values() -> None:
    assert volume_m3(0.05, MV) == pytest.approx(230e-6, rel=1e-12)
    assert volume_m3(0.35, MV) == pytest.approx(400e-6, rel=0.02)


def test_hysteresis_option_lowers_force_while_contracting() -> None:
    on = MuscleParams(hysteresis_enabled=True)
    p, eps = 2 * PA_PER_BAR, 0.2
    static = force_n(p, eps, on)
    assert force_n(p, eps, on, eps_rate_per_s=+1.0) == pytest.approx(static * 0.975, rel=1e-3)
    assert force_n(p, eps, on, eps_rate_per_s=-1.0) == pytest.approx(static * 1.025, rel=1e-3)
    assert force_n(p, eps, MUSCLE, eps_rate_per_s=+1.0) == static  # off by default


#: The three joints (ankle, knee, hip) of every named geometry set.
SET_JOINTS = [joint for name in JOINT_GEOMETRY_SETS
              for joint in lucy_joints(PlantParams.default().with_joint_geometry(name))[:3]]
SET_IDS = [f"{name}-{g}" for name in JOINT_GEOMETRY_SETS for g in ("ankle", "knee", "hip")]


def test_the_default_geometry_is_the_gait_band_set() -> None:
    p = PlantParams.default()
    assert p.joint_geometry_name() == DEFAULT_JOINT_GEOMETRY == "gait_band"
    old = p.with_joint_geometry("fig4_line")
    assert old.joint_geometry_name() == "fig4_line" and old.knee != p.knee
    assert (old.knee.theta_min_rad, old.knee.theta_max_rad) == (p.knee.theta_min_rad,
                                                                p.knee.theta_max_rad)
    with pytest.raises(ParameterError, match="unknown joint geometry"):
        p.with_joint_geometry("nope")


@pytest.mark.parametrize("joint", SET_JOINTS, ids=SET_IDS)
def test_both_muscles_stay_within_5_to_35_percent(joint) -> None:  # noqa: ANN001
    g = joint.geometry
    for theta in np.linspace(g.theta_min_rad, g.theta_max_rad, 501):
        e1, de1, e2, de2 = joint.contractions(theta)
        assert 0.05 <= e1 <= 0.35 and 0.05 <= e2 <= 0.35
        assert de1 > 0 > de2  # muscle 1 contracts as theta grows, muscle 2 extends
    assert g.rod_m(joint.muscle.length_m) > 0.0  # a pull rod, not a push


#: The joints designed to the Fig.-4 shape: the default set's three and the first knee.
FALLING = [*lucy_joints()[:3], lucy_joints(PlantParams.default().with_joint_geometry(
    "fig4_line"))[1]]


@pytest.mark.parametrize("joint", FALLING, ids=["ankle", "knee", "hip", "fig4_line-knee"])
def test_each_muscles_torque_falls_as_it_contracts(joint) -> None:  # noqa: ANN001
    """The Fig.-4 shape, which gives the pair a positive passive stiffness at every pm:
    -d(p1 t1 - p2 t2)/dtheta > 0 for any pressures (the adaptable compliance of §2)."""
    g = joint.geometry
    thetas = np.linspace(g.theta_min_rad, g.theta_max_rad, 501)
    t = np.array([joint.torque_functions(th) for th in thetas]) * 3 * PA_PER_BAR
    assert np.all(np.diff(t[:, 0]) < 0)  # muscle 1 contracts with theta
    assert np.all(np.diff(t[:, 1]) > 0)  # muscle 2 contracts as theta falls
    assert t.min() >= 20.0 and t.max() <= 75.0  # within Fig. 4's band at 3 bar


@pytest.mark.parametrize("name", list(JOINT_GEOMETRY_SETS))
def test_knee_torque_functions_have_the_shape_of_fig4(name: str) -> None:
    knee = lucy_joints(PlantParams.default().with_joint_geometry(name))[1]
    g = knee.geometry
    thetas = np.linspace(g.theta_min_rad, g.theta_max_rad, 501)
    t = np.array([knee.torque_functions(th) for th in thetas]) * 3 * PA_PER_BAR
    assert t.max() > 65.0  # peaks near 70 N m like Fig. 4
    # the two muscles' curves cross mid-range (the mirror image of each other)
    mid = len(thetas) // 2
    assert t[mid, 0] == pytest.approx(t[mid, 1], rel=1e-9)


@pytest.mark.parametrize("joint", SET_JOINTS, ids=SET_IDS)
def test_torque_equals_pressure_times_volume_derivative(joint) -> None:  # noqa: ANN001
    """tau = p1 dV1/dtheta + p2 dV2/dtheta: the work of the gas is the work on the joint."""
    g = joint.geometry
    h = 1e-7
    for theta in np.linspace(g.theta_min_rad, g.theta_max_rad, 7):
        v_plus, v_minus = joint.volumes_m3(theta + h), joint.volumes_m3(theta - h)
        dv1, dv2 = ((a - b) / (2 * h) for a, b in zip(v_plus, v_minus, strict=True))
        p1, p2 = 2.7e5, 1.3e5
        assert joint.torque_nm(theta, p1, p2) == pytest.approx(p1 * dv1 + p2 * dv2, rel=1e-6)


def test_estimated_force_error_scales_the_torque_functions() -> None:
    nominal = lucy_joints(PlantParams.default())[1]
    est = lucy_joints(PlantParams.default().with_errors(force=0.05))[1]
    th = 0.5
    assert np.allclose(est.torque_functions(th), 1.05 * np.array(nominal.torque_functions(th)))
