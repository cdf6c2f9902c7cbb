"""WalkingPlant behind the plant port: registry, units, pins, stand, valves, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lucy_hil.errors import ParameterError
from plant.floating import CONTACT_POINTS
from plant.params import PlantParams
from plant.port import PLANT_SIGNALS, PlantPort, make_plant
from plant.walking import STANDING_POSE_DEG, WALKING_SIGNALS, WalkingPlant

POSE = np.radians(STANDING_POSE_DEG)
WEIGHT_N = WalkingPlant().mechanics.total_mass_kg * 9.81


def test_registered_as_walking_and_a_plant_port() -> None:
    plant = make_plant("walking", PlantParams.default(), "ground")
    assert isinstance(plant, WalkingPlant) and isinstance(plant, PlantPort)
    assert plant.configuration == "ground"
    assert plant.joint_names == ("left_ankle", "left_knee", "left_hip", "right_hip",
                                 "right_knee", "right_ankle")


def test_mistakes_are_clear_errors() -> None:
    with pytest.raises(ParameterError, match="valid: ground"):
        WalkingPlant(configuration="single_support")
    with pytest.raises(ParameterError, match="valid: floor, pinned"):
        WalkingPlant(stand="hanging")
    plant = WalkingPlant()
    with pytest.raises(ParameterError, match="unknown hold"):
        plant.place(POSE, hold="frozen")
    with pytest.raises(ParameterError, match="cannot stand on the floor"):
        plant.place(POSE, body_angle_rad=0.6)  # leaning far forward: the COM beyond the toes


def test_each_unit_has_its_joint() -> None:
    """Unit k drives joint k with that unit's geometry (ankle, knee, hip, hip, knee, ankle);
    its pins are the joint angle and the absolute pressures of its two muscles."""
    params = PlantParams.default()
    plant = WalkingPlant(params)
    pressures = np.linspace(1.0e5, 3.0e5, 12)
    plant.place(POSE + 0.05, pressures)
    for k, geometry in enumerate(params.joint_geometries()):
        assert plant.joints[k].geometry == geometry
        angle, p1, p2 = plant.joint_pins(k)
        assert angle == pytest.approx(POSE[k] + 0.05, abs=1e-12)
        assert (p1, p2) == pytest.approx(pressures[2 * k:2 * k + 2]
                                         + params.pneumatics.atmosphere_pa)


def test_the_floor_stand_holds_the_robot_standing_until_released() -> None:
    plant = WalkingPlant()
    rates = np.array([0.5, -0.3, 0.2, 0.1, 0.4, -0.2])
    plant.put_on_stand(POSE, np.full(12, 2e5), rates)
    assert plant.held
    fx, fy, cop, body = plant.sensor_pins()
    assert fy == pytest.approx(WEIGHT_N, rel=1e-9) and abs(fx) < 1e-9
    assert cop == pytest.approx(plant.mechanics.centre_of_mass(plant.q)[0], abs=1e-9)
    feet = plant.contact_points_m()
    assert np.abs(feet[:, 1]).max() < 1e-3  # on the floor, sunk by the contacts' give
    plant.advance_to(200_000_000)
    assert np.allclose(plant.joint_angles_rad(), POSE, atol=1e-15)
    assert np.allclose(plant.contact_points_m(), feet, atol=1e-9)
    plant.release()
    assert not plant.held
    assert np.allclose(plant.joint_rates_rad_s(), rates, atol=1e-12)  # the held rates, now
    plant.advance_to(200_050_000)
    moved = plant.joint_angles_rad() - POSE
    assert np.allclose(moved, rates * 50e-6, rtol=0.3)  # and the joints move with them


def test_the_pinned_stand_holds_it_just_touching_then_drops_it() -> None:
    plant = WalkingPlant(stand="pinned")
    plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
    assert plant.contact_points_m()[:, 1].min() == pytest.approx(0.0, abs=1e-12)
    base = plant.base_pose()
    plant.advance_to(100_000_000)
    assert plant.base_pose() == base and plant.held
    plant.release()
    plant.advance_to(150_000_000)
    assert plant.base_pose()[1] < base[1] - 1e-4  # it sinks and the knees give


def test_a_single_support_pose_stands_on_its_lower_foot() -> None:
    """Left leg straighter than the right: the left foot is put flat on the floor, the right
    one hangs above it."""
    joints = np.radians([5.0, 20.0, -15.0, -30.0, 50.0, 10.0])
    plant = WalkingPlant()
    plant.place(joints, 2e5, clearance_m=0.0)
    q = plant.q
    assert q[5] == pytest.approx(0.0, abs=1e-12)  # the left foot's angle: flat
    points = plant.contact_points_m()
    assert points[0:2, 1] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert points[2:4, 1].min() > 0.01


def test_sensor_pins_without_contact() -> None:
    plant = WalkingPlant()
    plant.place(POSE, 2e5, clearance_m=0.5)
    fx, fy, cop, body = plant.sensor_pins()
    assert (fx, fy) == (0.0, 0.0) and math.isnan(cop)
    assert body == plant.base_pose()[2]
    assert plant.foot_forces().shape == (len(CONTACT_POINTS), 2)


def test_foot_forces_add_up_to_the_ground_force() -> None:
    plant = WalkingPlant()
    plant.place(POSE, 2e5, body_angle_rad=0.05, clearance_m=-1e-3,
                base_velocity=(0.05, -0.1, 0.2))
    forces = plant.foot_forces()
    fx, fy, cop, _ = plant.sensor_pins()
    assert (fx, fy) == pytest.approx(tuple(forces.sum(axis=0)), rel=1e-12)
    points = plant.contact_points_m()
    moment = (points[:, 0] * forces[:, 1] - points[:, 1] * forces[:, 0]).sum()
    assert cop == pytest.approx(moment / fy, rel=1e-12)
    # on the floor line: the friction forces act up to the depth below it, mu d off the points
    slack = plant.params.ground.friction_coefficient * -points[:, 1].min()
    assert points[:, 0].min() - slack <= cop <= points[:, 0].max() + slack


def test_signals_are_the_recorders() -> None:
    plant = WalkingPlant()
    plant.advance_to(1_000_000)
    signals = plant.signals()
    assert tuple(signals) == PLANT_SIGNALS + WALKING_SIGNALS  # the plant port's, then its own
    assert np.allclose(signals["q_rad"], plant.joint_angles_rad())
    assert signals["zmp_x_m"] == plant.sensor_pins()[2]
    assert signals["body_angle_rad"] == plant.base_pose()[2]
    assert signals["tau_nm"].shape == (6,) and signals["p_pa"].shape == (12,)


def test_valves_follow_their_delay_and_the_supply() -> None:
    """LucyPlant's valves: a command at t opens the inlets at exactly t + 1 ms; a lower
    supply fills more slowly."""
    rises = []
    for supply_pa in (6e5, 3e5):
        plant = WalkingPlant()
        plant.put_on_stand(POSE, np.full(12, 1e5), np.zeros(6))
        plant.set_supply_pressure(0, supply_pa)
        plant.command_valves(1_000_000, 1, 0b000011)  # the left knee's muscle 1: both inlets
        plant.advance_to(1_999_999)
        assert plant.gauge_pressures_pa()[2] == pytest.approx(1e5, abs=1e-6)
        plant.advance_to(12_000_000)
        rises.append(plant.gauge_pressures_pa()[2] - 1e5)
        assert plant.air_drawn_kg > 0
        assert plant.supply_gauge_pa == supply_pa
    assert rises[0] > rises[1] > 1e3


def test_same_inputs_give_the_same_state() -> None:
    def run() -> np.ndarray:
        plant = WalkingPlant()
        plant.put_on_stand(POSE, np.full(12, 2e5), np.zeros(6))
        plant.release()
        for k in range(200):
            t = k * 500_000
            for joint in range(6):
                plant.command_valves(t, joint, (k * 37 + joint * 11) & 0xFFF)
            plant.advance_to(t + 500_000)
        return plant.x.copy()

    assert np.array_equal(run(), run())
