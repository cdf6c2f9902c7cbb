"""The walking plant on the start-up's stand: ``stand_pose`` of the walk's first sample and
``put_on_stand`` (braced on the floor, or pinned), as hil_tests.robot.EmulatedRobot uses
them, hold the robot where the host's start-up expects it."""

from __future__ import annotations

import numpy as np
import pytest

from host_pc.delta_p import DeltaPUnit
from host_pc.gait import GaitParameters
from host_pc.walking import GroundPlanner
from plant.joints import lucy_joints
from plant.mechanics import Mechanics
from plant.params import PlantParams
from plant.walking import WalkingPlant

PARAMS = PlantParams.default()


@pytest.fixture(scope="module")
def first_sample() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    plan = GroundPlanner(PARAMS).plan(GaitParameters(), n_steps=2)
    return plan.q[0], plan.w[0], plan.wdot[0]


@pytest.mark.parametrize("stand", ["floor", "pinned"])
def test_the_stand_holds_the_walks_start_and_lets_it_stand(
        first_sample: tuple[np.ndarray, np.ndarray, np.ndarray], stand: str) -> None:
    """The joint angles are the ground configuration's B q (the host's homing), the rates
    zero (a walk starts at rest); with the muscles filled by eq. 7 for the stand's torques
    (as the robot side does) and every valve closed, the released robot stands: the hip
    moves less than 2 mm in 0.3 s and nothing falls; both feet carry the weight."""
    plant = WalkingPlant(PARAMS, stand=stand)
    angles, rates, tau = plant.stand_pose(*first_sample)
    B = Mechanics(PARAMS, "single_support").rel_matrix
    assert np.allclose(angles, B @ first_sample[0]) and np.allclose(rates, 0.0)
    dp = DeltaPUnit(lucy_joints(PARAMS), 2.0e5, PARAMS.muscle.max_gauge_pa).compute(angles, tau)
    p = np.empty(12)
    p[0::2], p[1::2] = dp.p1_des_pa, dp.p2_des_pa
    plant.put_on_stand(angles, p, rates)
    assert plant.held
    assert np.allclose(plant.signals()["q_rad"], angles, atol=1e-12)
    hip0 = np.array(plant.base_pose()[:2])
    plant.release()
    plant.advance_to(plant.t_ns + 300_000_000)
    assert plant.fallen is None
    assert np.linalg.norm(np.array(plant.base_pose()[:2]) - hip0) < 2e-3
    f = plant.foot_forces()
    weight = plant.mechanics.total_mass_kg * plant.mechanics.gravity_mps2
    assert f[:, 1].sum() == pytest.approx(weight, rel=0.02)
    assert f[0:2, 1].sum() > 0.3 * weight and f[2:4, 1].sum() > 0.3 * weight
