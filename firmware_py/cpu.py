"""The unit's time base: crystal, periodic interrupt grid, cycle budget.

Everything is integer nanoseconds. The periodic interrupt timer (PIT) and the
CPU clock come from the same crystal, so a crystal error ``ppb`` (parts per
billion) scales both: tick ``k`` of the PIT falls at
``origin + k * period_ns * 10**9 // (10**9 + ppb)``, computed from ``k`` each
time, so the drift against the virtual clock accumulates exactly and never
by summed rounding. An ISR's elapsed time is its charged cycle count times
the actual cycle time (a Q32 fixed-point factor, deterministic).

One pending-interrupt flag: when an ISR runs past the next tick, that tick's
interrupt is serviced as soon as the ISR returns (late); ticks beyond it are
lost and counted in :attr:`CpuClock.missed_ticks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from firmware_py.params import CpuParams

_GIGA = 1_000_000_000

# Fields of CpuClock.state (int64). Tick k falls at ORIGIN + k * PERIOD_Q +
# (k * PERIOD_R) // DEN, with PERIOD_Q, PERIOD_R = divmod(period_ns * 10**9, DEN):
# exactly origin + k * period_ns * 10**9 // (10**9 + ppb), without a product
# beyond 64 bits for any k a run reaches (k * PERIOD_R < k * DEN).
(C_ORIGIN, C_K, C_T_K, C_NEXT_ISR, C_MISSED, C_ISR_COUNT, C_CYCLES_SUM, C_CYCLES_MAX,
 C_CYCLES_LAST, C_OVERRUNS, C_BUDGET, C_PERIOD_Q, C_PERIOD_R, C_DEN, C_NSQ_HI, C_NSQ_LO,
 C_CPQ) = range(17)
_STATE_SIZE = C_CPQ + 1


@nb.njit(cache=True)
def tick_ns(c: np.ndarray, k: int) -> int:
    """Virtual time of PIT tick ``k`` of the clock state ``c``."""
    return c[C_ORIGIN] + k * c[C_PERIOD_Q] + (k * c[C_PERIOD_R]) // c[C_DEN]


@nb.njit(cache=True)
def cycles_to_ns(c: np.ndarray, cycles: int) -> int:
    """``(cycles * ns_per_cycle_q32) >> 32``, the Q32 factor split in two 32-bit
    halves so that the product stays inside 64 bits (exact for |cycles| < 2**31)."""
    return cycles * c[C_NSQ_HI] + ((cycles * c[C_NSQ_LO]) >> 32)


@nb.njit(cache=True)
def wait_cycles(c: np.ndarray, ns: int) -> int:
    """CPU cycles spent waiting ``ns`` (ceiling: a wait ends on a clock edge)."""
    if ns <= 0:
        return 0
    return ((ns * c[C_CPQ]) >> 32) + 1


@nb.njit(cache=True)
def isr_done(c: np.ndarray, start_ns: int, cycles: int) -> bool:
    """:meth:`CpuClock.isr_done` on the clock state ``c``."""
    c[C_ISR_COUNT] += 1
    c[C_CYCLES_SUM] += cycles
    c[C_CYCLES_LAST] = cycles
    if cycles > c[C_CYCLES_MAX]:
        c[C_CYCLES_MAX] = cycles
    overrun = cycles > c[C_BUDGET]
    if overrun:
        c[C_OVERRUNS] += 1
    end_ns = start_ns + cycles_to_ns(c, cycles)
    k = c[C_K]
    t = c[C_T_K]
    while t <= start_ns:
        k += 1
        t = tick_ns(c, k)
    # Tick k is the first after the start; if it fell inside the ISR it is
    # pending and served at the ISR's end, and later ones inside are lost.
    if t <= end_ns:
        while tick_ns(c, k + 1) <= end_ns:
            k += 1
            c[C_MISSED] += 1
        t = tick_ns(c, k)
        c[C_NEXT_ISR] = end_ns
    else:
        c[C_NEXT_ISR] = t
    c[C_K] = k
    c[C_T_K] = t
    return overrun


class CpuClock:
    """PIT grid and cycle <-> ns conversion for one unit.

    Its state is the ``int64`` array :attr:`state` (fields ``C_*``), so that a
    compiled ISR advances it with the same kernels (:func:`isr_done`) as
    :meth:`isr_done` here.
    """

    __slots__ = ("state",)

    def __init__(self, cpu: CpuParams, origin_ns: int) -> None:
        ppb = cpu.crystal_ppb
        den = _GIGA + ppb
        actual_hz_times_giga = cpu.clock_hz * (_GIGA + ppb)  # Hz * 1e9
        # ns per cycle, Q32: ``ns = (cycles * ns_per_cycle_q32) >> 32``.
        nsq = (_GIGA * _GIGA << 32) // actual_hz_times_giga
        c = np.zeros(_STATE_SIZE, dtype=np.int64)
        c[C_BUDGET] = cpu.budget_cycles
        c[C_PERIOD_Q], c[C_PERIOD_R] = divmod(cpu.isr_period_ns * _GIGA, den)
        c[C_DEN] = den
        c[C_NSQ_HI], c[C_NSQ_LO] = nsq >> 32, nsq & 0xFFFF_FFFF
        c[C_CPQ] = (actual_hz_times_giga << 32) // (_GIGA * _GIGA)
        #: The clock's state: PIT position, statistics over the unit's life (not
        #: cleared by a reset) and constants; int64, fields ``C_*``.
        self.state = c
        self.restart(origin_ns)

    def restart(self, origin_ns: int) -> None:
        """Start the PIT afresh (reset): its first interrupt falls at ``origin_ns``."""
        c = self.state
        c[C_ORIGIN] = origin_ns
        c[C_K] = 0
        c[C_T_K] = origin_ns
        c[C_NEXT_ISR] = origin_ns

    def tick_ns(self, k: int) -> int:
        """Virtual time of PIT tick ``k`` (tick 0 at the origin)."""
        return tick_ns(self.state, k)  # type: ignore[no-any-return]

    def ns(self, cycles: int) -> int:
        """Duration of ``cycles`` CPU cycles, ns (floor)."""
        return cycles_to_ns(self.state, cycles)  # type: ignore[no-any-return]

    def cycles_for_ns(self, ns: int) -> int:
        """CPU cycles spent waiting ``ns`` (ceiling: a wait ends on a clock edge)."""
        return wait_cycles(self.state, ns)  # type: ignore[no-any-return]

    def isr_done(self, start_ns: int, cycles: int) -> bool:
        """Account for an ISR that started at ``start_ns`` and charged ``cycles``;
        set :attr:`next_isr_ns` to when the next interrupt is serviced. Returns
        whether the ISR overran its budget."""
        return isr_done(self.state, start_ns, cycles)  # type: ignore[no-any-return]

    @property
    def next_isr_ns(self) -> int:
        """When the next periodic interrupt is serviced, ns."""
        return int(self.state[C_NEXT_ISR])

    @property
    def budget_cycles(self) -> int:
        return int(self.state[C_BUDGET])

    @property
    def ns_per_cycle_q32(self) -> int:
        """ns per cycle, Q32: ``ns = (cycles * ns_per_cycle_q32) >> 32``."""
        c = self.state
        return int(c[C_NSQ_HI]) << 32 | int(c[C_NSQ_LO])

    @property
    def missed_ticks(self) -> int:
        """Periodic interrupts lost to overruns."""
        return int(self.state[C_MISSED])

    @property
    def isr_count(self) -> int:
        return int(self.state[C_ISR_COUNT])

    @property
    def cycles_sum(self) -> int:
        return int(self.state[C_CYCLES_SUM])

    @property
    def cycles_max(self) -> int:
        return int(self.state[C_CYCLES_MAX])

    @property
    def cycles_last(self) -> int:
        return int(self.state[C_CYCLES_LAST])

    @property
    def overruns(self) -> int:
        return int(self.state[C_OVERRUNS])

    @property
    def load_mean(self) -> float:
        """Mean charged cycles over the budget."""
        n = self.isr_count
        return self.cycles_sum / n / self.budget_cycles if n else 0.0

    @property
    def load_max(self) -> float:
        return self.cycles_max / self.budget_cycles


@dataclass(frozen=True, slots=True)
class UnitStats:
    """Emulator-side statistics of one unit (cumulative over resets)."""

    isr_count: int
    cycles_last: int
    cycles_max: int
    cpu_load_mean: float  #: mean charged cycles / budget
    cpu_load_max: float
    overruns: int
    missed_ticks: int  #: periodic interrupts lost to overruns
    stale_periods: int  #: periods without a fresh setpoint, in total
    stale_now: int  #: consecutive stale periods now
    torn_rejects: int  #: setpoint blocks refused by the seqlock check
    safe_entries: int
    resets: int

    @staticmethod
    def of(clock: CpuClock, *, stale_periods: int = 0, stale_now: int = 0,
           torn_rejects: int = 0, safe_entries: int = 0, resets: int = 0) -> UnitStats:
        return UnitStats(clock.isr_count, clock.cycles_last, clock.cycles_max, clock.load_mean,
                         clock.load_max, clock.overruns, clock.missed_ticks, stale_periods,
                         stale_now, torn_rejects, safe_entries, resets)
