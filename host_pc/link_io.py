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
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bus import messages
from bus.link import Link
from bus.stats import LinkStats
from host_pc.cycle import CycleStats, JointSetpoint, JointTelemetry, Telemetry
from host_pc.port import HostPort

TELEMETRY = messages.MsgType.TELEMETRY
SETPOINTS = messages.MsgType.SETPOINTS


def link_error_count(stats: LinkStats) -> int:
    """Running count of the link's errors: dropped frames and receive timeouts."""
    return stats.dropped + stats.timeouts


def telemetry_from_message(msg: messages.Telemetry, link_errors: int = 0) -> Telemetry:
    """The controller's :class:`Telemetry` from a protocol TELEMETRY reply."""
    return Telemetry(tuple(JointTelemetry(j.angle, j.p1_mbar, j.p2_mbar, j.status, j.tick)
                           for j in msg.joints), link_errors, msg.sensor)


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

    controller: HostPort
    link: Link
    last: CycleStats | None = None
    _pending: tuple[messages.Config | None, messages.Setpoints | NDArray[np.uint16]] | None = \
        field(default=None, repr=False)

    def __call__(self, period: int) -> CycleStats | None:
        stats = self.compute(period)
        self.send_pending()
        return stats

    def compute(self, period: int) -> CycleStats | None:
        """The period up to its requests: the newest reply in, the controller run;
        the re-homing CONFIG (if any) and the SETPOINTS wait for :meth:`send_pending`
        (a testbench sends them after its modelled host latency)."""
        link = self.link
        recv_image = getattr(link, "recv_latest_image", None)
        step_image = getattr(self.controller, "step_image", None)
        if recv_image is None or step_image is None:  # messages only (a stand-in, a
            # user's controller behind the host port)
            frame = link.recv_latest()
            telemetry = None
            if frame is not None and isinstance(frame.msg, messages.Telemetry):
                telemetry = telemetry_from_message(frame.msg, link_error_count(link.stats))
            setpoints, stats = self.controller.step(telemetry, period)
            out: messages.Setpoints | NDArray[np.uint16] = setpoints_message(setpoints)
        else:
            reply = recv_image()
            image = reply.image if reply is not None and reply.mtype == TELEMETRY else None
            out, stats = step_image(image, period, link_error_count(link.stats))
        self._pending = (self.controller.pending_config(), out)
        self.last = stats
        return stats

    def send_pending(self) -> None:
        """Send what the last :meth:`compute` left: the CONFIG first (the unit
        re-homes, then runs on), then the SETPOINTS."""
        if self._pending is None:
            return
        config, out = self._pending
        self._pending = None
        if config is not None:
            self.link.send(config)
        if isinstance(out, np.ndarray):
            self.link.send_image(SETPOINTS, out)
        else:
            self.link.send(out)
