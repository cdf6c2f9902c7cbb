"""Bus-load budgets: what a link's schedule asks of its medium, and the verdict.

A schedule is one SETPOINTS request and its TELEMETRY reply every period
(CONFIG and IDENT_REQUEST run before enabling and are not in the budget). Each
link computes a :class:`LoadReport`; :meth:`LoadReport.check` refuses a load
above :data:`bus.params.LOAD_LIMIT` (100 %) with a message giving the highest
rate the medium carries and what the asked rate needs, and warns
(:class:`bus.errors.BusLoadWarning`) above :data:`bus.params.LOAD_WARN` (70 %).
"""

from __future__ import annotations

from dataclasses import dataclass

from bus import params
from bus.errors import warn_load
from lucy_hil.errors import LinkError


@dataclass(frozen=True)
class LoadReport:
    """``load`` is the busiest direction's (or the shared medium's) fraction of
    the period; ``max_rate_hz`` the highest schedule rate with load <= 100 %."""

    medium: str
    rate_hz: int
    load: float
    max_rate_hz: int
    need: str
    detail: str

    @property
    def percent(self) -> float:
        return 100.0 * self.load

    def summary(self) -> str:
        return (f"{self.medium}: {self.rate_hz} Hz loads it to {self.percent:.1f} % "
                f"({self.detail}); it carries at most {self.max_rate_hz} Hz; "
                f"{self.rate_hz} Hz needs {self.need}")

    def check(self, url: str) -> None:
        """Refuse above 100 %, warn above 70 %."""
        if self.load > params.LOAD_LIMIT:
            raise LinkError(f"{url}: refused: {self.summary()}")
        if self.load > params.LOAD_WARN:
            warn_load(f"{url}: {self.summary()} (above {params.LOAD_WARN:.0%})")


def max_rate(period_cost_s: float) -> int:
    """Highest integer rate (Hz) at which a schedule costing ``period_cost_s``
    seconds per period fits."""
    return int(1.0 / period_cost_s) if period_cost_s > 0 else 10**9
