"""``emu://``: the host's end of the in-process FX2 link, on a virtual clock.

``open_link("emu://")`` makes an :class:`EmuLink` and the robot side that goes
with it: :attr:`EmuLink.gateway`, an :class:`bus.fx2.Fx2Gateway` on the same
:class:`bus.fx2.Fx2Channel`. The testbench owns time: it calls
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

from collections.abc import Callable
from typing import Any

from bus import fx2, params
from bus.frame import CoreFraming
from bus.gateway import GatewayCore
from bus.link import RATE_PARAM, Link, LinkUrl, UrlParams, rate_param
from bus.load import LoadReport, max_rate
from bus.params import Fx2Timing
from lucy_hil.errors import LinkError, LucyHilError, SimTimeoutError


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

    def attach_driver(self, step: Callable[[], Any] | None) -> None:
        """Let ``recv``/``exchange`` wait: ``step()`` advances the emulated robot by
        one microframe (it must call ``gateway.microframe``); timeouts then count
        virtual time."""
        self._driver = step

    @property
    def _can_wait(self) -> bool:  # type: ignore[override]
        return self._driver is not None

    def _write_unit(self, unit: bytes) -> None:
        self.channel.host_submit(unit)

    def _read_unit(self, timeout_ns: int) -> bytes | None:
        # waiting is the base class's: it calls the driver, which moves virtual time
        item = self.channel.host_take()
        if item is None:
            return None
        self._rx_t_ns = item[1]
        return item[0]

    def _now_ns(self) -> int:
        return self.channel.now_ns

    def _unit_t_ns(self) -> int:
        return self._rx_t_ns

    def _timeout(self, what: str) -> LucyHilError:
        return SimTimeoutError(what + " (virtual time)")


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
