"""The host cycle: telemetry in -> setpoints out, and its per-cycle statistics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bus.regmap import SPF_ENABLE, SPF_PI_ENABLE, SPF_RESET_FAULTS, ST_RESET
from host_pc.cycle import (
    HostConfig,
    HostController,
    JointTelemetry,
    Telemetry,
    telemetry_from_angles,
)
from host_pc.gait import PM_SUSPENDED_PA, GaitParameters
from host_pc.state import counts_to_rad, rad_to_counts
from host_pc.trajectory import GaitPlanner, SingleSupportPlan
from lucy_hil.errors import ParameterError
from plant.params import PlantParams

NOMINAL = PlantParams.default()


@pytest.fixture(scope="module")
def plan() -> SingleSupportPlan:
    return GaitPlanner(NOMINAL).single_support(GaitParameters())


def _on_plan(host: HostController, k: int, seq: int | None = None,
             link_errors: int = 0) -> Telemetry:
    q = host.trajectory.sample(k)[0]
    return telemetry_from_angles(host.mechanics.joint_angles(q), seq=k if seq is None else seq,
                                 link_errors=link_errors)


def test_setpoints_carry_the_regmap_scaling(plan: SingleSupportPlan) -> None:
    pm = (2.0e5, 1.75e5, 1.9e5, 2.1e5, 2.2e5, 1.8e5)
    host = HostController(plan, NOMINAL, HostConfig(pm_pa=pm))
    setpoints, stats = host.step(_on_plan(host, 0))
    q_des = host.trajectory.sample(0)[0]
    expected = rad_to_counts(host.mechanics.joint_angles(q_des))
    assert [s.theta_des_counts for s in setpoints] == expected.tolist()
    assert [s.pm_mbar for s in setpoints] == [2000, 1750, 1900, 2100, 2200, 1800]
    assert all(s.flags == SPF_ENABLE | SPF_PI_ENABLE for s in setpoints)
    # dp is eq. 7 for the torques of eq. 3 at the measured (quantised) angle, in mbar.
    theta = counts_to_rad(np.array([j.angle_counts for j in _on_plan(host, 0).joints]))
    for i, s in enumerate(setpoints):
        t1, t2 = host.delta_p.joints[i].torque_functions(float(theta[i]))
        dp = (stats.tau_nm[i] + pm[i] * (t2 - t1)) / (t1 + t2)
        assert not stats.saturated[i]
        assert s.dp_mbar == round(dp / 100.0)
    assert stats.cycle == 0 and stats.t_ns == 0 and not any(stats.stale)


def test_stale_telemetry_and_missing_periods_are_counted(plan: SingleSupportPlan) -> None:
    host = HostController(plan, NOMINAL)
    host.step(_on_plan(host, 0, seq=7))
    _, stats = host.step(_on_plan(host, 1, seq=7))  # same sequence word: nothing new
    assert all(stats.stale)
    _, stats = host.step(None)
    assert all(stats.stale)
    _, stats = host.step(_on_plan(host, 3, seq=8))
    assert not any(stats.stale) and stats.t_ns == 3 * 500_000
    assert host.stats.stale_counts == [2] * 6
    assert host.stats.periods_without_telemetry == 1
    assert host.stats.cycles == 4


def test_link_errors_are_accumulated_from_the_links_counter(plan: SingleSupportPlan) -> None:
    host = HostController(plan, NOMINAL)
    new = [host.step(_on_plan(host, k, link_errors=e))[1].link_errors_new
           for k, e in enumerate([0, 3, 3, 5, 1])]  # the counter restarts at the end
    assert new == [0, 3, 0, 2, 1]
    assert host.stats.link_errors == 6


def test_a_reset_unit_is_asked_to_clear_its_faults(plan: SingleSupportPlan) -> None:
    host = HostController(plan, NOMINAL)
    tm = _on_plan(host, 0)
    joints = list(tm.joints)
    joints[2] = JointTelemetry(joints[2].angle_counts, 0, 0, ST_RESET, joints[2].seq)
    setpoints, _ = host.step(Telemetry(tuple(joints)))
    assert [bool(s.flags & SPF_RESET_FAULTS) for s in setpoints] == [False, False, True,
                                                                     False, False, False]
    assert host.stats.status_seen[2] == ST_RESET


def test_saturations_and_compute_time_in_the_statistics(plan: SingleSupportPlan) -> None:
    ticks = itertools.count(0, 1000)
    host = HostController(plan, NOMINAL, HostConfig(pm_pa=0.05e5), clock_ns=lambda: next(ticks))
    for k in range(5):
        _, stats = host.step(_on_plan(host, k))
    # 50 mbar mean pressure cannot hold the stance knee against gravity.
    assert stats.saturated[1]
    assert host.stats.saturation_counts == host.delta_p.saturation_counts.tolist()
    assert host.stats.saturation_counts[1] == 5
    assert stats.compute_ns == 1000 and host.stats.compute_ns_max == 1000


def test_bad_inputs_are_parameter_errors(plan: SingleSupportPlan) -> None:
    with pytest.raises(ParameterError, match="pm_pa"):
        HostConfig(pm_pa=(2e5, 2e5))
    host = HostController(plan, NOMINAL)
    tm = _on_plan(host, 0)
    with pytest.raises(ParameterError, match="joints"):
        host.step(Telemetry(tm.joints[:5]))


def test_suspended_gait_runs_through_the_same_cycle() -> None:
    gait = GaitPlanner(NOMINAL).suspended(cycles=1)
    host = HostController(gait, NOMINAL, HostConfig(pm_pa=PM_SUSPENDED_PA))
    assert host.mechanics.configuration == "suspended"
    for k in range(len(host.trajectory)):  # the robot follows the plan exactly
        setpoints, stats = host.step(_on_plan(host, k, seq=k))
        assert not any(stats.saturated)
    assert setpoints[0].pm_mbar == 2500
    assert np.all(np.isfinite(stats.tau_nm))


def test_skipped_periods_keep_the_trajectory_on_wall_time(plan: SingleSupportPlan) -> None:
    host = HostController(plan, NOMINAL)
    host.step(_on_plan(host, 0))
    _, stats = host.step(_on_plan(host, 5), cycle=5)
    assert stats.cycle == 5 and stats.t_ns == 5 * 500_000 and host.cycle == 6
    assert max(abs(e) for e in stats.tracking_error_rad) < 1e-3
    with pytest.raises(ParameterError):
        host.step(None, cycle=2)
