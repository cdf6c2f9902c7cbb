"""The host clears a safe state caused by stale setpoints, never a latched fault."""

from __future__ import annotations

import pytest

from bus.regmap import SPF_RESET_FAULTS, ST_ENCODER_FAULT, ST_SAFE, ST_SENSOR_FAULT_2
from host_pc.cycle import HostController, JointTelemetry, Telemetry, telemetry_from_angles
from host_pc.gait import GaitParameters
from host_pc.trajectory import GaitPlanner
from plant.params import PlantParams

NOMINAL = PlantParams.default()


@pytest.fixture(scope="module")
def host_factory():  # noqa: ANN201
    plan = GaitPlanner(NOMINAL).single_support(GaitParameters())
    return lambda: HostController(plan, NOMINAL)


@pytest.mark.parametrize(("status", "expect_reset"), [
    (ST_SAFE, True),
    (ST_SAFE | ST_SENSOR_FAULT_2, False),
    (ST_SAFE | ST_ENCODER_FAULT, False),
    (0, False),
])
def test_reset_request_follows_the_cause_of_the_safe_state(host_factory, status: int,  # noqa: ANN001
                                                           expect_reset: bool) -> None:
    host = host_factory()
    q = host.trajectory.sample(0)[0]
    tm = telemetry_from_angles(host.mechanics.joint_angles(q), seq=1)
    joints = list(tm.joints)
    joints[4] = JointTelemetry(joints[4].angle_counts, 0, 0, status, joints[4].seq)
    setpoints, _ = host.step(Telemetry(tuple(joints)))
    flags = [bool(s.flags & SPF_RESET_FAULTS) for s in setpoints]
    assert flags == [False] * 4 + [expect_reset, False]


def test_a_unit_reset_mid_run_is_re_homed_on_its_desired_angle(host_factory) -> None:  # noqa: ANN001
    from bus import messages
    from bus.regmap import RAD_PER_COUNT, ST_RESET

    host = host_factory()
    host.unit_configs = [messages.JointConfig(enc_offset=100 + i) for i in range(6)]
    q = host.trajectory.sample(0)[0]
    angles = host.mechanics.joint_angles(q)
    host.step(telemetry_from_angles(angles, seq=1))
    assert host.pending_config() is None  # running normally: nothing to re-home
    tm = telemetry_from_angles(angles, seq=2)
    joints = list(tm.joints)
    joints[1] = JointTelemetry(7, 0, 0, ST_RESET, 2)  # count restarted: 7 counts since reset
    setpoints, _ = host.step(Telemetry(tuple(joints)))
    assert setpoints[1].flags & SPF_RESET_FAULTS
    config = host.pending_config()
    assert config is not None
    theta_des = host.mechanics.joint_angles(host.trajectory.sample(1)[0])[1]
    assert config.units[1].enc_offset == 7 - round(theta_des / RAD_PER_COUNT)
    assert [u.enc_offset for i, u in enumerate(config.units) if i != 1] == [100, 102, 103,
                                                                          104, 105]
    assert host.pending_config() is None  # sent once
