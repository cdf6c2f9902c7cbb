"""scripts/design_joint_geometry.py: its compiled torque functions are the plant's, and
the shipped geometry meets the design criterion the script states (docs/model.md)."""

from __future__ import annotations

import numpy as np
import pytest

from plant.joints import geometry_row, lucy_joints
from plant.muscle import muscle_vector
from plant.params import PA_PER_BAR, PlantParams
from scripts.design_joint_geometry import (
    _torque_functions,
    excess_nm,
    gait_demands,
    samples_by_type,
    tracking_pm_pa,
)


@pytest.mark.parametrize("name", ["gait_band", "fig4_line"])
def test_the_scripts_kernel_is_eq4_of_the_plant(name: str) -> None:
    """The design's vectorised t1, t2 (plant.joints.contractions and plant.muscle's
    f) equal AntagonisticJoint.torque_functions, the plant's and the host's."""
    params = PlantParams.default().with_joint_geometry(name)
    for joint in lucy_joints(params)[:3]:
        g = joint.geometry
        theta = np.linspace(g.theta_min_rad - 0.05, g.theta_max_rad + 0.05, 41)
        tf = _torque_functions(theta, geometry_row(g, params.muscle), params.muscle.length_m,
                               muscle_vector(params.muscle))
        ref = np.array([joint.torque_functions(th) for th in theta])
        contractions = np.array([joint.contractions(th) for th in theta])
        np.testing.assert_array_equal(tf[2], ref[:, 0])
        np.testing.assert_array_equal(tf[3], ref[:, 1])
        np.testing.assert_array_equal(tf[0], contractions[:, 0])


def test_the_shipped_geometry_meets_its_design_criterion() -> None:
    params = PlantParams.default()
    types = samples_by_type(gait_demands(params))
    for typ, g in enumerate((params.ankle, params.knee, params.hip)):
        # the limits (5..35 %, the shape, the band at 3 bar: tests/plant/test_muscle_joints.py);
        # the rod, to the 0.1 mm the geometry is rounded to
        assert g.rod_m(params.muscle.length_m) >= 0.0099
        assert excess_nm(g, params.muscle, types[typ]).min() > 0.0  # band holds, with margin
        # the 1 deg dead-band rule at the gait's pm (within the geometry's rounding)
        track = tracking_pm_pa(g, params.muscle, types[typ].theta_rad)
        assert np.all(track <= types[typ].pm_pa + 0.02 * PA_PER_BAR)
