"""``emu://``: the host's end of the in-process FX2 link, on a virtual clock.

``open_link("emu://")`` makes an :class:`EmuLink` and the robot side that goes
with it: :attr:`EmuLink.gateway`, an :class:`bus.fx2.Fx2Gateway` on the same
:class:`bus.fx2.Fx2Channel` (:data:`SCHEME`'s pairing hands both out as a
:class:`bus.scheme.LinkPair`). The testbench owns time: it calls
``link.gateway.microframe(t_ns, parallel_bus)`` every 125 us of virtual time,
runs the units' ISRs and the host cycle at their own times, and nothing moves
in between. ``send`` queues an OUT transfer in the host controller; the reply
appears for ``recv`` after the microframe that delivers it. Without a driver
``recv`` never waits (there is nobody to move time); with one
(:meth:`EmuLink.attach_driver`, as the conformance harness does) waiting runs
the driver, and timeouts are in virtual time (:class:`SimTimeoutError`).

URL parameters: ``buffers`` (EP2/EP6 buffers, 2-4) and ``rate_hz``.
"""

from __future__ import annotations

from bus import fx2, params
from bus.frame import CoreFraming
from bus.gateway import GatewayCore
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport, max_rate
from bus.medium import Clock, Medium, MediumFault
from bus.params import Fx2Timing
from bus.scheme import LinkPair, LinkScheme, RobotEnd
from lucy_hil.errors import LinkError


class EmuLink(Link):
    """Host end of ``emu://``; :attr:`gateway` is the robot end."""

    scheme = "emu"
    URL_PARAMS = {**RATE_PARAM,
                  "buffers": f"FX2 EP2/EP6 buffers of 512 B, 2..4 (default "
                             f"{params.FX2_FIFO_BUFFERS})"}
    TARGET_HELP = "nothing, or 'fx2'"

    def __init__(self, url: str = "emu://", timing: Fx2Timing | None = None,
                 core: GatewayCore | None = None, rate_hz: int = params.RATE_HZ) -> None:
        super().__init__(url, CoreFraming(), rate_hz)
        self.channel = fx2.Fx2Channel(timing)
        self.gateway = fx2.Fx2Gateway(self.channel, core)
        self._rx_t_ns = 0
        channel = self.channel
        self.use_clock(lambda: channel.now_ns)  # time moves only with the microframes

    @classmethod
    def _parse(cls, u: LinkUrl) -> tuple[Fx2Timing, int]:
        if u.target not in ("", "fx2"):
            raise LinkError(f"{u.url!r}: emu:// takes {cls.TARGET_HELP}, got {u.target!r}")
        p = UrlParams(u, cls.URL_PARAMS)
        timing = Fx2Timing(fifo_buffers=p.int("buffers", params.FX2_FIFO_BUFFERS, 2, 4))
        return timing, rate_param(p)

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        timing, rate = cls._parse(u)
        report = fx2_load_report(timing, rate)
        report.check(u.url)
        return report

    @classmethod
    def from_url(cls, u: LinkUrl) -> EmuLink:
        cls.check(u)
        timing, rate = cls._parse(u)
        return cls(u.url, timing, rate_hz=rate)

    def load(self) -> LoadReport:
        return fx2_load_report(self.channel.timing, self.rate_hz)

    def _write_unit(self, unit: bytes) -> None:
        self.channel.host_submit(unit)

    def _read_unit(self, timeout_ns: int) -> bytes | None:
        # waiting is the base class's: it calls the driver, which moves virtual time
        item = self.channel.host_take()
        if item is None:
            return None
        self._rx_t_ns = item[1]
        return item[0]

    def _unit_t_ns(self) -> int:
        return self._rx_t_ns


def fx2_load_report(timing: Fx2Timing, rate_hz: int) -> LoadReport:
    """FX2 busy time per period (8051 checks and builds, parallel-bus word cycles)
    against the period: the FX2 handles one request at a time."""
    b = fx2.budget_ns(timing)
    cost_s = b["turnaround_ns"] / 1e9
    return LoadReport(
        "FX2 USB + parallel bus", rate_hz, cost_s * rate_hz, max_rate(cost_s),
        f"{b['turnaround_ns'] / 1e3:.1f} us of FX2 time in each {1e6 / rate_hz:.0f} us period",
        f"8051 {b['fx2_cpu_ns']} ns + {b['bus_words']} word cycles {b['bus_ns']} ns; the "
        f"reply reaches the host {b['round_trip_ns']} ns after the request reached the FX2")


class UsbMedium(Medium):
    """The medium of ``emu://``: the FX2 channel's cable, whose fault hook sees each
    USB packet in the microframe that moves it (:class:`bus.fx2.Fx2Channel`)."""

    def __init__(self, channel: fx2.Fx2Channel, clock: Clock) -> None:
        self.channel = channel
        super().__init__(clock, "usb", "USB packets")

    @property  # type: ignore[override]
    def fault(self) -> MediumFault | None:
        return self.channel.fault

    @fault.setter
    def fault(self, hook: MediumFault | None) -> None:
        self.channel.fault = hook

    @property  # type: ignore[override]
    def lost_units(self) -> int:
        return self.channel.stats.lost_packets

    @lost_units.setter
    def lost_units(self, value: int) -> None:
        pass  # counted by the channel

    def figures(self) -> dict[str, int]:
        usb = self.channel.stats
        return {**super().figures(), "usb_out_naks": usb.out_naks,
                "usb_lost_packets": usb.lost_packets}


def _pair(u: LinkUrl, clock: Clock | None, deterministic: bool) -> LinkPair:
    """The host's EmuLink and the FX2 gateway on one emulated USB channel; the channel's
    time is the microframes' (``clock`` only stamps the medium's events)."""
    link = EmuLink.from_url(u)
    medium = UsbMedium(link.channel, clock or (lambda: link.channel.now_ns))
    robot = RobotEnd("usb", "emulated FX2 (in process)", u.url, link.gateway, medium)
    return LinkPair(link, robot)


SCHEME = LinkScheme("emu", EmuLink, "emu://", pair=_pair)
