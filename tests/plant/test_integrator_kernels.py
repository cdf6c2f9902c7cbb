"""The RK4 kernels' shortcuts (plant.integrator): series for cos/sin of a stage's small
angle increment and for ln eps near the step's first stage, each against libm, and the
whole RK4 step against an RK4 made of single right-hand-side evaluations (libm trig and
logs at every stage), for LucyPlant and the walking plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lucy_hil.errors import ParameterError
from plant.integrator import (
    _STAGE_H,
    _WEIGHT,
    LOG_SERIES_MAX,
    LOG_SHORT_MAX,
    SMALL_ANGLE_RAD,
    TINY_ANGLE_RAD,
    joint_rows,
    log_near,
    sincos_small,
)
from plant.params import PA_PER_BAR
from plant.plant import LucyPlant
from plant.walking import WalkingPlant

POSE = np.radians([3.0, 25.0, -12.0, -18.0, 30.0, 0.0])
ULP = 2.0 ** -52


@pytest.mark.parametrize("limit", [TINY_ANGLE_RAD, SMALL_ANGLE_RAD, 1.0])
def test_small_angle_sine_and_cosine_are_libms_to_rounding(limit: float) -> None:
    rng = np.random.default_rng(3)
    for d in np.concatenate([rng.uniform(-limit, limit, 2000), [limit, -limit, 0.0]]):
        cd, sd = sincos_small(float(d))
        assert abs(cd - math.cos(d)) <= 2 * ULP
        assert abs(sd - math.sin(d)) <= 2 * ULP * max(abs(d), 1e-300) + 1e-300


@pytest.mark.parametrize("limit", [LOG_SHORT_MAX, LOG_SERIES_MAX, 0.1])
def test_log_near_a_known_log_is_libms_to_rounding(limit: float) -> None:
    rng = np.random.default_rng(4)
    for x0 in (0.02, 0.17, 0.41):
        for rel in np.concatenate([rng.uniform(-limit, limit, 500), [limit, -limit, 0.0]]):
            x = x0 * (1.0 + rel)
            got = log_near(x, x0, 1.0 / x0, math.log(x0))
            assert abs(got - math.log(x)) <= 4 * ULP * abs(math.log(x))


def _rk4_by_evaluations(plant: LucyPlant, n_steps: int) -> np.ndarray:
    """RK4 steps of the plant's step size from single evaluations (plant.derivatives):
    libm trigonometry and logarithms at every stage."""
    h = plant.params.integrator.step_ns * 1e-9
    x0 = plant.x.copy()
    for _ in range(n_steps):
        acc = np.zeros_like(x0)
        k = np.zeros_like(x0)
        for stage in range(4):
            plant.x[:] = x0 + _STAGE_H[stage] * h * k
            k = plant.derivatives()[0]
            acc += _WEIGHT[stage] * k
        x0 = x0 + h * acc
    return x0


def _check_rk4_equals_evaluations(plant: LucyPlant, n_steps: int) -> None:
    start = plant.x.copy()
    expected = _rk4_by_evaluations(plant, n_steps)
    plant.x[:] = start
    plant.advance_to(n_steps * plant.params.integrator.step_ns)
    scale = np.maximum(np.abs(expected), np.abs(start))
    np.testing.assert_array_less(np.abs(plant.x - expected), 1e-11 * scale + 1e-300)


def test_lucy_rk4_equals_rk4_of_single_evaluations() -> None:
    plant = LucyPlant()
    plant.reset(POSE, 2.0 * PA_PER_BAR, np.array([1.0, -2.0, 0.5, 1.5, -1.0, 0.3]))
    for joint in range(6):  # every chamber sees flow: an inlet and an outlet each
        plant.command_valves(0, joint, 0b000100_000001 if joint % 2 else 0b000001_000100)
    plant.advance_to(plant.params.valves.delay_ns)
    plant.t_ns = 0  # the grid: the same steps as the evaluations below
    plant.steps = 0
    _check_rk4_equals_evaluations(plant, 40)


def test_walking_rk4_equals_rk4_of_single_evaluations() -> None:
    plant = WalkingPlant()
    plant.x[6:12] = [0.4, -0.3, 0.2, 0.5, -0.6, 0.1]  # the legs moving, the robot on the floor
    for joint in range(6):
        plant.command_valves(0, joint, 0b000001_000100)
    plant.advance_to(plant.params.valves.delay_ns)
    plant.t_ns = 0
    _check_rk4_equals_evaluations(plant, 40)


def test_a_joint_angle_must_be_one_or_two_coordinates() -> None:
    geom = np.zeros((6, 7))
    bad = np.eye(6)
    bad[2] = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    with pytest.raises(ParameterError, match="joint 2"):
        joint_rows(bad, np.zeros(6), geom)
    bad = np.eye(6)
    bad[4, 4] = 2.0
    with pytest.raises(ParameterError, match="joint 4"):
        joint_rows(bad, np.zeros(6), geom)
