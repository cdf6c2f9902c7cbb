"""The host's start-up over a link (host_pc.startup) against a scripted robot."""

from __future__ import annotations

import numpy as np
import pytest

from bus import messages, regmap
from host_pc.cycle import HostController
from host_pc.gait import GaitParameters
from host_pc.startup import READY_REPLIES, hold_setpoints, start_up
from host_pc.trajectory import GaitPlanner
from lucy_hil.errors import LinkError, WallTimeoutError
from plant.params import PlantParams

NOMINAL = PlantParams.default()


@pytest.fixture(scope="module")
def plan():  # noqa: ANN201
    return GaitPlanner(NOMINAL).single_support(GaitParameters())


class ScriptedRobot:
    """A link whose units come up ``up_after`` start-up setpoints after the config,
    reading ``angles`` (counts) at the stand; unit ``stuck`` never clears its reset."""

    url = "scripted://"

    def __init__(self, angles_counts: list[int], up_after: int = 1, stuck: int | None = None,
                 answer: bool = True) -> None:
        self.angles = angles_counts
        self.up_after = up_after
        self.stuck = stuck
        self.answer = answer
        self.sent: list[object] = []
        self.status = [regmap.ST_RESET | regmap.ST_SAFE] * regmap.N_JOINT_UNITS
        self.sensor_status = regmap.ST_RESET
        self.configured = False
        self.resets_seen = 0

    def exchange(self, msg: object, timeout_s: float) -> messages.Frame:
        self.sent.append(msg)
        if not self.answer:
            raise WallTimeoutError("no reply")
        if isinstance(msg, messages.Config):
            self.configured = True
        elif isinstance(msg, messages.Setpoints) and self.configured:
            if all(j.flags & regmap.SPF_RESET_FAULTS for j in msg.units):
                self.resets_seen += 1
            if self.resets_seen >= self.up_after:
                self.status = [regmap.ST_ENABLED if i != self.stuck else self.status[i]
                               for i in range(regmap.N_JOINT_UNITS)]
            if msg.sensor.flags & regmap.SPF_RESET_FAULTS:
                self.sensor_status = 0
        joints = tuple(messages.JointTelemetry(angle=self.angles[i], status=self.status[i])
                       for i in range(regmap.N_JOINT_UNITS))
        tm = messages.Telemetry(0, 0, (0,) * regmap.N_UNITS, joints,
                                messages.SensorTelemetry(status=self.sensor_status))
        return messages.Frame(len(self.sent), tm, 0)


#: A CONFIG of default blocks.
BLANK_CONFIG = messages.Config(tuple(messages.JointConfig() for _ in range(6)))


def _stand(host: HostController) -> dict[str, object]:
    """start_up's keyword arguments for ``host``'s stand."""
    return {"stand_angles_rad": host.mechanics.joint_angles(host.trajectory.sample(0)[0]),
            "joint_names": host.mechanics.joint_names, "period_ns": host.config.period_ns}


def _stand_counts(host: HostController) -> list[int]:
    angles = host.mechanics.joint_angles(host.trajectory.sample(0)[0])
    return np.rint(angles / regmap.RAD_PER_COUNT).astype(int).tolist()


def _fake_clock():  # noqa: ANN202
    now = [0]

    def clock() -> int:
        return now[0]

    def sleep(s: float) -> None:
        now[0] += int(s * 1e9)
    return clock, sleep


def test_hold_setpoints_hold_the_initial_pose_and_clear_every_reset(plan) -> None:  # noqa: ANN001
    host = HostController(plan, NOMINAL)
    sp = hold_setpoints(host)
    assert all(j.flags & regmap.SPF_RESET_FAULTS and j.flags & regmap.SPF_ENABLE
               for j in sp.units)
    assert sp.sensor.flags & regmap.SPF_RESET_FAULTS
    assert [j.theta_des for j in sp.units] == _stand_counts(host)
    # the same pressures the controller's first period would ask for on the plan
    setpoints, _ = HostController(plan, NOMINAL).step(None, 0)
    assert [j.dp_mbar for j in sp.units] == pytest.approx([s.dp_mbar for s in setpoints],
                                                          abs=2)


def test_start_up_configures_then_waits_for_every_unit(plan) -> None:  # noqa: ANN001
    host = HostController(plan, NOMINAL)
    robot = ScriptedRobot(_stand_counts(host), up_after=3)
    config = messages.Config(tuple(messages.JointConfig(enc_offset=i) for i in range(6)))
    clock, sleep = _fake_clock()
    report = start_up(robot, host, config, **_stand(host), clock_ns=clock, sleep_s=sleep)  # type: ignore[arg-type]
    assert isinstance(robot.sent[0], messages.Config)
    assert all(isinstance(m, messages.Setpoints) for m in robot.sent[1:])
    # up at the 3rd setpoints, then READY_REPLIES clean replies in a row
    assert report.exchanges == 3 + READY_REPLIES - 1
    assert all(j.status == regmap.ST_ENABLED for j in report.telemetry.joints)
    assert host.unit_configs == list(config.units)
    assert clock() == (report.exchanges - 1) * host.config.period_ns  # paced by the period


def test_start_up_names_the_unit_that_does_not_come_up(plan) -> None:  # noqa: ANN001
    host = HostController(plan, NOMINAL)
    robot = ScriptedRobot(_stand_counts(host), stuck=2)
    clock, sleep = _fake_clock()
    with pytest.raises(LinkError) as err:
        start_up(robot, host, **_stand(host), config=BLANK_CONFIG,  # type: ignore[arg-type]
                 clock_ns=clock, sleep_s=sleep, timeout_s=0.01)
    text = str(err.value)
    assert "within 10 ms" in text and f"{host.mechanics.joint_names[2]}: reset not cleared" in text
    assert host.mechanics.joint_names[1] not in text  # the others are up


def test_start_up_reports_a_wrong_homing(plan) -> None:  # noqa: ANN001
    host = HostController(plan, NOMINAL)
    counts = _stand_counts(host)
    counts[4] += int(np.radians(5.0) / regmap.RAD_PER_COUNT)
    clock, sleep = _fake_clock()
    with pytest.raises(LinkError, match=rf"{host.mechanics.joint_names[4]}: encoder reads .* "
                                        r"\(homing offset wrong\?\)"):
        start_up(ScriptedRobot(counts), host, **_stand(host),  # type: ignore[arg-type]
                 config=BLANK_CONFIG,
                 clock_ns=clock, sleep_s=sleep, timeout_s=0.01)


def test_start_up_says_when_nothing_answers(plan) -> None:  # noqa: ANN001
    host = HostController(plan, NOMINAL)
    with pytest.raises(LinkError, match="no reply to the configuration"):
        start_up(ScriptedRobot([0] * 6, answer=False), host, **_stand(host),  # type: ignore[arg-type]
                 config=BLANK_CONFIG)


def test_start_up_resends_a_configuration_the_units_ignored(plan) -> None:  # noqa: ANN001
    """A new session's first CONFIG can carry the sequence number the units already
    took from an earlier session: they ignore it and read the wrong angle; the
    host sends it again (a new number) and the units come up."""
    host = HostController(plan, NOMINAL)
    right = _stand_counts(host)
    robot = ScriptedRobot([0] * 6)  # unhomed until a CONFIG counts
    configs = []
    exchange = robot.exchange

    def ignoring_the_first(msg: object, timeout_s: float) -> messages.Frame:
        if isinstance(msg, messages.Config):
            configs.append(msg)
            if len(configs) > 1:
                robot.angles = right
        return exchange(msg, timeout_s)
    robot.exchange = ignoring_the_first  # type: ignore[method-assign]
    clock, sleep = _fake_clock()
    report = start_up(robot, host, **_stand(host), config=BLANK_CONFIG,  # type: ignore[arg-type]
                      clock_ns=clock, sleep_s=sleep)
    assert report.config_sends == 2 == len(configs)


def test_start_up_waits_for_the_muscles_to_reach_the_held_pressures(plan) -> None:  # noqa: ANN001
    """A robot that waited with its valves closed starts off the host's pressures: the
    start-up holds until every muscle is within PRESSURE_SETTLED_MBAR."""
    from host_pc.startup import PRESSURE_SETTLED_MBAR

    host = HostController(plan, NOMINAL)
    robot = ScriptedRobot(_stand_counts(host))
    exchange = robot.exchange
    gap = [400]  # mbar below the held pressure, falling by 100 per period

    def filling(msg: object, timeout_s: float) -> messages.Frame:
        frame = exchange(msg, timeout_s)
        tm = frame.msg
        assert isinstance(tm, messages.Telemetry)
        joints = tuple(j._replace(p1_des_mbar=2900, p1_mbar=2900 - gap[0], p2_des_mbar=800,
                                  p2_mbar=800) for j in tm.joints)
        if isinstance(msg, messages.Setpoints):
            gap[0] = max(0, gap[0] - 100)
        return frame._replace(msg=tm._replace(joints=joints))
    robot.exchange = filling  # type: ignore[method-assign]
    clock, sleep = _fake_clock()
    report = start_up(robot, host, **_stand(host), config=BLANK_CONFIG,  # type: ignore[arg-type]
                      clock_ns=clock, sleep_s=sleep)
    assert all(abs(j.p1_mbar - j.p1_des_mbar) <= PRESSURE_SETTLED_MBAR
               for j in report.telemetry.joints)
    # replies 400, 300, 200, 100, 0 mbar short: settled at the 5th, then one more
    assert report.exchanges == 5 + READY_REPLIES - 1
    gap[0] = 10_000  # never settles: the error names the muscle
    with pytest.raises(LinkError, match=r"muscle 1 at -?[0-9.]+ bar gauge, holding 2\.900 bar"):
        fresh = HostController(plan, NOMINAL)
        start_up(robot, fresh, **_stand(fresh),  # type: ignore[arg-type]
                 config=BLANK_CONFIG,
                 clock_ns=clock, sleep_s=sleep, timeout_s=0.002)
