"""The compiled host period against the equations' own Python entry points.

:class:`HostController` runs a period as one compiled call. Here the same
period is composed from the public pieces it stands for - the observer
(:class:`AlphaBetaObserver`), eq. 3 (:class:`ComputedTorque`, ``Mechanics``),
eqs. 4-7 (:class:`DeltaPUnit`) and numpy's products - and the two must agree
to the last bit, period after period; and :meth:`HostController.step_image`
must be :meth:`HostController.step` on the word images a link carries.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus import messages
from bus.regmap import (
    PA_PER_MBAR,
    SPF_ENABLE,
    SPF_PI_ENABLE,
    SPF_RESET_FAULTS,
    ST_ENCODER_FAULT,
    ST_RESET,
    ST_SAFE,
)
from host_pc.computed_torque import ComputedTorque
from host_pc.cycle import HostConfig, HostController, JointTelemetry, Telemetry
from host_pc.delta_p import DeltaPUnit
from host_pc.gait import GaitParameters
from host_pc.link_io import setpoints_message
from host_pc.state import AlphaBetaObserver, counts_to_rad, rad_to_counts
from host_pc.trajectory import GaitPlanner, SingleSupportPlan
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.params import PlantParams

ESTIMATED = PlantParams.default().with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)


@pytest.fixture(scope="module")
def plan() -> SingleSupportPlan:
    return GaitPlanner(PlantParams.default()).single_support(GaitParameters())


class Composed:
    """One period from the public pieces (no resets: stale, missing and skipped
    periods only), as the module doc of host_pc.cycle describes it."""

    def __init__(self, host: HostController) -> None:
        cfg = host.config
        self.host = host
        self.mech = host.mechanics
        self.ct = ComputedTorque(self.mech, cfg.gains)
        self.dpu = DeltaPUnit(lucy_joints(ESTIMATED), cfg.pm_pa, ESTIMATED.muscle.max_gauge_pa)
        self.obs = AlphaBetaObserver(6, cfg.period_ns * 1e-9, cfg.observer_bandwidth_rad_s)
        self.B = self.mech.rel_matrix
        self.accel = np.zeros(6)
        self.last_seq: list[int | None] = [None] * 6
        self.next = 0

    def step(self, tm: Telemetry | None, k: int) -> tuple[list[int], list[float], list[float]]:
        mech, obs, B = self.mech, self.obs, self.B
        traj = self.host.trajectory
        if obs.initialised:
            for _ in range(k - self.next):
                obs.update(obs.angle, np.zeros(6, bool), self.accel)
        self.next = k + 1
        q_des, w_des, wdot_des = traj.sample(k)
        theta_des = mech.joint_angles(q_des) if k < len(traj) else \
            traj.sample(len(traj))[0] @ B.T + mech.rel_offset
        if tm is not None:
            stale = [self.last_seq[i] is not None and j.seq == self.last_seq[i]
                     for i, j in enumerate(tm.joints)]
            self.last_seq = [j.seq for j in tm.joints]
            measured = counts_to_rad([j.angle_counts for j in tm.joints])
            if not obs.initialised:
                obs.reset(measured, B @ w_des)
            else:
                obs.update(measured, ~np.array(stale), self.accel)
        elif obs.initialised:
            obs.update(obs.angle, np.zeros(6, bool), self.accel)
        if obs.initialised:
            angle = obs.angle
            q = np.linalg.inv(B) @ (angle - mech.rel_offset)
            w = np.linalg.inv(B) @ obs.rate
        else:
            angle, q, w = theta_des, q_des, w_des
        reference = self.ct.reference_acceleration(q, w, q_des, w_des, wdot_des)
        tau = mech.joint_torques(self.ct.forces_for(q, w, reference))
        self.accel = B @ reference
        dp = self.dpu.compute(angle, tau).dp_pa
        return (np.rint(dp / PA_PER_MBAR).astype(int).tolist(), tau.tolist(),
                (angle - theta_des).tolist())


def _telemetry(host: HostController, k: int, seq: int) -> Telemetry:
    """The plan's joint angles at period k with a 0.5 deg, 3 Hz wobble, as counts."""
    q = host.trajectory.sample(k)[0]
    wobble = 0.009 * np.sin(2 * math.pi * 3.0 * k * 5e-4 + np.arange(6))
    counts = rad_to_counts(host.mechanics.joint_angles(q) + wobble).tolist()
    return Telemetry(tuple(JointTelemetry(c, 0, 0, 0, seq & 0xFFFF) for c in counts))


def test_the_compiled_period_is_the_composed_equations_to_the_last_bit(
        plan: SingleSupportPlan) -> None:
    host = HostController(plan, ESTIMATED, HostConfig(pm_pa=2.0e5))
    ref = Composed(host)
    n = len(host.trajectory)
    k = seq = 0
    periods = stale = 0
    rng = np.random.default_rng(3)
    while k < n + 40:  # past the end: the held final position
        r = rng.random()
        if r >= 0.1 or periods == 0:
            seq += 1
        tm = None if r < 0.05 and periods else _telemetry(host, k, seq)
        stale += r < 0.1 and periods > 0
        setpoints, stats = host.step(tm, k)
        dp, tau, err = ref.step(tm, k)
        assert [s.dp_mbar for s in setpoints] == dp
        assert list(stats.tau_nm) == tau and list(stats.tracking_error_rad) == err
        assert np.array_equal(host.observer.angle, ref.obs.angle)
        assert np.array_equal(host.observer.rate, ref.obs.rate)
        periods += 1
        k += 1 if rng.random() < 0.97 else 3  # a few skipped periods
    assert periods > n * 0.9
    assert host.delta_p.saturation_counts.tolist() == ref.dpu.saturation_counts.tolist()
    assert host.stats.stale_counts == [stale] * 6 and 0 < stale < periods / 5


def _image(tm: Telemetry) -> np.ndarray:
    """The TELEMETRY reply's word image carrying ``tm``."""
    joints = tuple(messages.JointTelemetry(angle=j.angle_counts, status=j.status, tick=j.seq)
                   for j in tm.joints)
    msg = messages.Telemetry(0, 0, (3,) * 7, joints, messages.SensorTelemetry())
    return np.array(messages.SPECS[messages.MsgType.TELEMETRY].image(msg), np.uint16)


def test_step_image_is_step_on_the_words_a_link_carries(plan: SingleSupportPlan) -> None:
    by_objects = HostController(plan, ESTIMATED)
    by_images = HostController(plan, ESTIMATED)
    for host in (by_objects, by_images):
        host.unit_configs = [messages.JointConfig(enc_offset=i) for i in range(6)]
    statuses = {40: (4, ST_SAFE), 60: (1, ST_RESET), 61: (1, ST_RESET), 80: (2, ST_SAFE
                                                                             | ST_ENCODER_FAULT)}
    spec = messages.SPECS[messages.MsgType.SETPOINTS]
    for k in range(120):
        tm = None if k % 17 == 5 else _telemetry(by_objects, k, k)
        if tm is not None and k in statuses:
            i, st = statuses[k]
            joints = list(tm.joints)
            joints[i] = JointTelemetry(-1234 if st & ST_RESET else joints[i].angle_counts,
                                       0, 0, st, joints[i].seq)
            tm = Telemetry(tuple(joints), link_errors=k // 10)
        setpoints, stats = by_objects.step(tm, k)
        reset = [bool(sp.flags & SPF_RESET_FAULTS) for sp in setpoints]
        if k in (40, 60, 61):  # a safe state from stale setpoints, a reset: cleared
            assert reset == [i == statuses[k][0] for i in range(6)]
        elif k == 80:  # a latched encoder fault is left for a person
            assert not any(reset)
        words, stats_i = by_images.step_image(None if tm is None else _image(tm), k,
                                              0 if tm is None else tm.link_errors)
        assert words.dtype == np.uint16
        assert words.tolist() == list(spec.image(setpoints_message(setpoints)))
        assert stats_i.__dict__ | {"compute_ns": 0} == stats.__dict__ | {"compute_ns": 0}
        config = by_objects.pending_config()
        assert by_images.pending_config() == config
        assert (config is not None) == (k == 60)  # the unit reset mid-run is re-homed
    assert by_images.stats.__dict__ | {"compute_ns_total": 0, "compute_ns_max": 0} == \
        by_objects.stats.__dict__ | {"compute_ns_total": 0, "compute_ns_max": 0}
    s = by_images.stats
    assert s.status_seen[1] & ST_RESET and s.status_seen[4] == ST_SAFE
    assert s.periods_without_telemetry == 7 and s.link_errors > 0
    assert words.tolist()[3:3 + 5 * 6:5] == [SPF_ENABLE | SPF_PI_ENABLE] * 6


def test_step_image_refuses_what_is_not_a_telemetry_image(plan: SingleSupportPlan) -> None:
    host = HostController(plan, ESTIMATED)
    with pytest.raises(ParameterError, match="TELEMETRY image"):
        host.step_image(np.zeros(10, np.uint16), 0)
    with pytest.raises(ParameterError, match="TELEMETRY image"):
        host.step_image(np.zeros(101, np.int64), 0)  # type: ignore[arg-type]


def test_a_period_at_an_angle_without_torque_authority_saturates(
        plan: SingleSupportPlan) -> None:
    """Telemetry putting the hip at 180 deg (no muscle can pull there: eq. 7's t1 + t2 = 0)
    gives a saturated hip and setpoints that fit, both ways in: the host once stopped with
    ZeroDivisionError from the compiled period (run against a robot served for another
    scenario)."""
    for way in ("image", "objects"):
        host = HostController(plan, ESTIMATED)
        for k in range(3):
            tm = _telemetry(host, k, k)
            joints = list(tm.joints)
            joints[2] = JointTelemetry(int(rad_to_counts(np.array([math.pi]))[0]), 0, 0, 0, k)
            tm = Telemetry(tuple(joints))
            if way == "image":
                _words, stats = host.step_image(_image(tm), k)
            else:
                _setpoints, stats = host.step(tm, k)
        assert stats.saturated[2] and not stats.stale[2]
        assert host.stats.saturation_counts[2] == 3
