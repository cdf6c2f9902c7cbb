"""Wiring the host cycle to bus messages and a link."""

from __future__ import annotations

import pytest

from bus import messages
from bus.stats import LinkStats
from host_pc.cycle import HostController
from host_pc.gait import GaitParameters
from host_pc.link_io import LinkCycle, link_error_count, setpoints_message, telemetry_from_message
from host_pc.state import rad_to_counts
from host_pc.trajectory import GaitPlanner
from plant.params import PlantParams

NOMINAL = PlantParams.default()


class LoopbackLink:
    """Stands in for a bus.link.Link: replies with telemetry at the last theta_des."""

    def __init__(self, first_counts: list[int]) -> None:
        self.stats = LinkStats()
        self.sent: list[messages.Setpoints] = []
        self._counts = first_counts
        self._tick = 0

    def recv_latest(self) -> messages.Frame | None:
        self._tick += 1
        joints = tuple(messages.JointTelemetry(angle=c, tick=self._tick) for c in self._counts)
        tm = messages.Telemetry(0, 0, (0,) * 7, joints, messages.SensorTelemetry())
        return messages.Frame(self._tick, tm, 0)

    def send(self, msg: messages.Setpoints) -> int:
        self.sent.append(msg)
        self._counts = [u.theta_des for u in msg.units]
        return len(self.sent)


def test_messages_round_trip_the_controller_interface() -> None:
    joints = tuple(messages.JointTelemetry(angle=10 * i, p1_mbar=2000 + i, p2_mbar=1000,
                                           status=i, tick=77) for i in range(6))
    tm = telemetry_from_message(messages.Telemetry(1, 0, (0,) * 7, joints,
                                                   messages.SensorTelemetry()), 4)
    assert [j.angle_counts for j in tm.joints] == [0, 10, 20, 30, 40, 50]
    assert tm.joints[3].p1_mbar == 2003 and tm.joints[5].status == 5
    assert all(j.seq == 77 for j in tm.joints) and tm.link_errors == 4
    stats = LinkStats(crc_errors=2, duplicates=1, timeouts=3)
    assert link_error_count(stats) == 6


def test_link_cycle_runs_the_controller_over_a_link() -> None:
    plan = GaitPlanner(NOMINAL).single_support(GaitParameters())
    host = HostController(plan, NOMINAL)
    q0 = host.trajectory.sample(0)[0]
    link = LoopbackLink(rad_to_counts(host.mechanics.joint_angles(q0)).tolist())
    cycle = LinkCycle(host, link)  # type: ignore[arg-type]
    for k in range(20):
        stats = cycle(k)
        assert not any(stats.stale)
    assert len(link.sent) == 20
    msg = setpoints_message(host.step(None)[0])
    assert msg.units[0] == pytest.approx(link.sent[-1].units[0], abs=2)
