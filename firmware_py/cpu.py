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

from firmware_py.params import CpuParams

_GIGA = 1_000_000_000


class CpuClock:
    """PIT grid and cycle <-> ns conversion for one unit."""

    __slots__ = ("budget_cycles", "_period_num", "_den", "_origin_ns", "_k", "_t_k",
                 "next_isr_ns", "missed_ticks", "ns_per_cycle_q32", "_cycles_per_ns_q32",
                 "isr_count", "cycles_sum", "cycles_max", "cycles_last", "overruns")

    def __init__(self, cpu: CpuParams, origin_ns: int) -> None:
        ppb = cpu.crystal_ppb
        self.budget_cycles = cpu.budget_cycles
        self._period_num = cpu.isr_period_ns * _GIGA
        self._den = _GIGA + ppb
        actual_hz_times_giga = cpu.clock_hz * (_GIGA + ppb)  # Hz * 1e9
        #: ns per cycle, Q32: ``ns = (cycles * ns_per_cycle_q32) >> 32``.
        self.ns_per_cycle_q32 = (_GIGA * _GIGA << 32) // actual_hz_times_giga
        self._cycles_per_ns_q32 = (actual_hz_times_giga << 32) // (_GIGA * _GIGA)
        #: Statistics over the unit's life (not cleared by a reset).
        self.missed_ticks = 0
        self.isr_count = 0
        self.cycles_sum = 0
        self.cycles_max = 0
        self.cycles_last = 0
        self.overruns = 0
        self._origin_ns = origin_ns
        self._k = 0
        self._t_k = origin_ns
        self.next_isr_ns = origin_ns

    def restart(self, origin_ns: int) -> None:
        """Start the PIT afresh (reset): its first interrupt falls at ``origin_ns``."""
        self._origin_ns = origin_ns
        self._k = 0
        self._t_k = origin_ns
        self.next_isr_ns = origin_ns

    def tick_ns(self, k: int) -> int:
        """Virtual time of PIT tick ``k`` (tick 0 at the origin)."""
        return self._origin_ns + (k * self._period_num) // self._den

    def ns(self, cycles: int) -> int:
        """Duration of ``cycles`` CPU cycles, ns (floor)."""
        return (cycles * self.ns_per_cycle_q32) >> 32

    def cycles_for_ns(self, ns: int) -> int:
        """CPU cycles spent waiting ``ns`` (ceiling: a wait ends on a clock edge)."""
        if ns <= 0:
            return 0
        return ((ns * self._cycles_per_ns_q32) >> 32) + 1

    def isr_done(self, start_ns: int, cycles: int) -> bool:
        """Account for an ISR that started at ``start_ns`` and charged ``cycles``;
        set :attr:`next_isr_ns` to when the next interrupt is serviced. Returns
        whether the ISR overran its budget."""
        self.isr_count += 1
        self.cycles_sum += cycles
        self.cycles_last = cycles
        if cycles > self.cycles_max:
            self.cycles_max = cycles
        overrun = cycles > self.budget_cycles
        if overrun:
            self.overruns += 1
        end_ns = start_ns + ((cycles * self.ns_per_cycle_q32) >> 32)
        k = self._k
        t = self._t_k
        tick = self.tick_ns
        while t <= start_ns:
            k += 1
            t = tick(k)
        # Tick k is the first after the start; if it fell inside the ISR it is
        # pending and served at the ISR's end, and later ones inside are lost.
        if t <= end_ns:
            while tick(k + 1) <= end_ns:
                k += 1
                self.missed_ticks += 1
            t = tick(k)
            self.next_isr_ns = end_ns
        else:
            self.next_isr_ns = t
        self._k = k
        self._t_k = t
        return overrun

    @property
    def load_mean(self) -> float:
        """Mean charged cycles over the budget."""
        return self.cycles_sum / self.isr_count / self.budget_cycles if self.isr_count else 0.0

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
