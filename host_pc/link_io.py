"""Wiring the host cycle to a ``bus`` link: messages in and out, one period at a time.

:class:`HostController` speaks its own small interface
(:class:`host_pc.cycle.Telemetry` in, :class:`host_pc.cycle.JointSetpoint`
out); this module converts to and from the link's protocol messages
(:mod:`bus.messages`) and runs one period over a :class:`bus.link.Link`:
take the newest telemetry reply that arrived, step the controller, send the
configuration the controller asks for (re-homing a unit that reset,
:meth:`HostController.pending_config`) and then the setpoints. Over a
:class:`bus.link.Link` the period moves word images
(:meth:`bus.link.Link.recv_latest_image`, :meth:`HostController.step_image`,
:meth:`bus.link.Link.send_image`): no message objects are built. Freshness
of a joint's telemetry is its ISR tick (TM_TICK): a block whose tick did not
advance is stale. The link's errors are the frames
it dropped plus its receive timeouts (:class:`bus.stats.LinkStats`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from bus import messages
from bus.link import Link
from bus.stats import LinkStats
from host_pc.cycle import CycleStats, HostController, JointSetpoint, JointTelemetry, Telemetry

TELEMETRY = messages.MsgType.TELEMETRY
SETPOINTS = messages.MsgType.SETPOINTS


def link_error_count(stats: LinkStats) -> int:
    """Running count of the link's errors: dropped frames and receive timeouts."""
    return stats.dropped + stats.timeouts


def telemetry_from_message(msg: messages.Telemetry, link_errors: int = 0) -> Telemetry:
    """The controller's :class:`Telemetry` from a protocol TELEMETRY reply."""
    return Telemetry(tuple(JointTelemetry(j.angle, j.p1_mbar, j.p2_mbar, j.status, j.tick)
                           for j in msg.joints), link_errors)


def setpoints_message(setpoints: Sequence[JointSetpoint]) -> messages.Setpoints:
    """The protocol SETPOINTS request carrying the controller's setpoints."""
    return messages.Setpoints(tuple(messages.JointSetpoint(s.flags, s.theta_des_counts,
                                                           s.pm_mbar, s.dp_mbar)
                                    for s in setpoints))


@dataclass
class LinkCycle:
    """One host period over a link: newest telemetry -> controller -> setpoints.

    Callable with the period index, so a :class:`host_pc.realtime.RealTimeLoop`
    can pace it (``loop.run(LinkCycle(controller, link), duration_ns)``).
    """

    controller: HostController
    link: Link
    last: CycleStats | None = None

    def __call__(self, period: int) -> CycleStats:
        link = self.link
        recv_image = getattr(link, "recv_latest_image", None)
        if recv_image is None:  # a stand-in that speaks messages only
            frame = link.recv_latest()
            telemetry = None
            if frame is not None and isinstance(frame.msg, messages.Telemetry):
                telemetry = telemetry_from_message(frame.msg, link_error_count(link.stats))
            setpoints, stats = self.controller.step(telemetry, period)
            self._send_config()
            link.send(setpoints_message(setpoints))
        else:
            reply = recv_image()
            image = reply.image if reply is not None and reply.mtype == TELEMETRY else None
            words, stats = self.controller.step_image(image, period,
                                                      link_error_count(link.stats))
            self._send_config()
            link.send_image(SETPOINTS, words)
        self.last = stats
        return stats

    def _send_config(self) -> None:
        config = self.controller.pending_config()
        if config is not None:  # before the setpoints: the unit re-homes, then runs on
            self.link.send(config)
