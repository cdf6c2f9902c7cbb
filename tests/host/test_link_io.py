"""Wiring the host cycle to bus messages and a link."""

from __future__ import annotations

import pytest

from bus import messages
from bus.cobs_framing import CobsFraming
from bus.endpoint import Endpoint
from bus.frame import CoreFraming
from bus.link import Link
from bus.stats import LinkStats
from host_pc.cycle import HostController
from host_pc.gait import GaitParameters
from host_pc.link_io import LinkCycle, link_error_count, setpoints_message, telemetry_from_message
from host_pc.state import rad_to_counts
from host_pc.trajectory import GaitPlanner
from plant.params import PlantParams
from tests.bus.test_images import QueueLink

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
        assert stats is not None and not any(stats.stale)
    assert len(link.sent) == 20
    msg = setpoints_message(host.step(None)[0])
    assert msg.units[0] == pytest.approx(link.sent[-1].units[0], abs=2)



class MessagesOnly:
    """A link seen through its message interface only (as a stand-in offers it)."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.stats = link.stats

    def recv_latest(self) -> messages.Frame | None:
        return self.link.recv_latest()

    def send(self, msg: messages.Message) -> int:
        return self.link.send(msg)


@pytest.mark.parametrize("framing", [CoreFraming, CobsFraming])
def test_link_cycle_over_word_images_sends_what_the_message_path_sends(framing: type) -> None:
    plan = GaitPlanner(NOMINAL).single_support(GaitParameters())
    hosts = [HostController(plan, NOMINAL) for _ in range(2)]
    links = [QueueLink(framing()) for _ in range(2)]
    cycles = [LinkCycle(hosts[0], links[0]),
              LinkCycle(hosts[1], MessagesOnly(links[1]))]  # type: ignore[arg-type]
    robot = Endpoint(framing(), "robot")
    q0 = hosts[0].trajectory.sample(0)[0]
    counts = rad_to_counts(hosts[0].mechanics.joint_angles(q0)).tolist()
    for k in range(60):
        joints = tuple(messages.JointTelemetry(angle=c - 3, tick=k) for c in counts)
        _seq, units = robot.encode(messages.Telemetry(k, 0, (3,) * 7, joints,
                                                      messages.SensorTelemetry()))
        if k % 9 != 4:  # now and then nothing arrives
            for link in links:
                link.inbox.extend(units)
        stats = [c(k) for c in cycles]
        assert stats[0] is not None and stats[1] is not None
        assert stats[0].tau_nm == stats[1].tau_nm and stats[0].stale == stats[1].stale
    assert links[0].sent == links[1].sent and len(links[0].sent) == 60
    assert links[0].stats.as_dict() == links[1].stats.as_dict()
    assert hosts[0].stats.stale_counts == hosts[1].stats.stale_counts == [7] * 6
    for link in links:
        link.close()


def test_compute_leaves_the_requests_for_send_pending() -> None:
    plan = GaitPlanner(NOMINAL).single_support(GaitParameters())
    host = HostController(plan, NOMINAL)
    link = QueueLink(CoreFraming())
    cycle = LinkCycle(host, link)
    stats = cycle.compute(0)
    assert stats is not None
    assert link.sent == [] and cycle.last is stats and all(stats.stale)
    cycle.send_pending()
    assert len(link.sent) == 1
    cycle.send_pending()  # nothing left
    assert len(link.sent) == 1 and link.stats.frames_sent == 1
    link.close()
