"""The 16-bit parallel bus from the FX2 to the seven units' dual-ported RAMs.

Word-addressed: unit ``k`` answers at word addresses ``k * UNIT_WINDOW_WORDS``
to ``(k + 1) * UNIT_WINDOW_WORDS - 1`` (address decode: ``unit = address //
UNIT_WINDOW_WORDS``). A cycle to an address no unit answers ends by the ready
time-out (:data:`bus.params.BUS_ERROR_NS`), reads the pulled-up data lines
(0xFFFF) and counts a bus error.

Each unit's DPRAM is reached through a :class:`WordPort` (its host-side port):
``host_read(offset, t_ns) -> (value, busy_wait_ns)`` and ``host_write(offset,
value, t_ns) -> busy_wait_ns``, offsets within the unit's window. A busy wait
is the time the DPRAM's BUSY line held the cycle because the unit's side hit
the same word (contention); a word cycle lasts ``cycle_ns + busy_wait_ns`` and
the next cycle starts when it ends. This module never imports the firmware: any
object with those two methods is a port.

All times are virtual ns. :meth:`ParallelBus.begin` / :meth:`ParallelBus.end`
bracket one period's transfers; :class:`BusStats` keeps the longest one and
its margin against the period.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol, runtime_checkable

from bus import params, regmap
from bus.params import BusTiming
from lucy_hil.errors import ParameterError


@runtime_checkable
class WordPort(Protocol):
    """The host-side port of one unit's DPRAM (word offsets within its window)."""

    def host_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        """Read the word at ``offset`` in a cycle starting at ``t_ns``:
        ``(value, busy_wait_ns)``."""
        ...

    def host_write(self, offset: int, value: int, t_ns: int) -> int:
        """Write ``value`` (uint16) at ``offset`` in a cycle starting at ``t_ns``;
        return ``busy_wait_ns``."""
        ...


@runtime_checkable
class BlockWordPort(WordPort, Protocol):
    """Optional fast path a port may offer: a run of consecutive word cycles in
    one call. It must give exactly what the word-by-word loop gives: word ``i``
    starts at ``t_ns + i * cycle_ns + (busy waits of words 0..i-1)``."""

    def host_read_block(self, offset: int, count: int, t_ns: int,
                        cycle_ns: int) -> tuple[list[int], int]:
        """Words ``offset .. offset + count - 1`` and the sum of their busy waits."""
        ...

    def host_write_block(self, offset: int, values: Sequence[int], t_ns: int,
                         cycle_ns: int) -> int:
        """Write ``values`` from ``offset`` on; return the sum of the busy waits."""
        ...


@dataclass(slots=True)
class BusStats:
    """Counters of the parallel bus; times in ns."""

    word_reads: int = 0
    word_writes: int = 0
    bus_errors: int = 0
    #: port calls that returned a busy wait (a block call counts once)
    busy_waits: int = 0
    busy_wait_ns: int = 0
    transactions: int = 0
    last_transaction_ns: int = 0
    max_transaction_ns: int = 0
    total_transaction_ns: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ParallelBus:
    """The bus master's view: word cycles to the DPRAM ports, timed in virtual ns.

    ``ports`` maps a unit index (0..6) to its port; a missing index is an
    unpopulated window. ``timing`` sets the word cycle, the bus-error cycle and
    the period the margin is reported against.
    """

    def __init__(self, ports: Mapping[int, WordPort] | Sequence[WordPort | None],
                 timing: BusTiming | None = None) -> None:
        self.timing = timing or BusTiming()
        items = ports.items() if isinstance(ports, Mapping) else enumerate(ports)
        self._ports: list[WordPort | None] = [None] * regmap.N_UNITS
        self._block: list[bool] = [False] * regmap.N_UNITS
        for unit, port in items:
            if not 0 <= unit < regmap.N_UNITS:
                raise ParameterError(f"unit index must be 0..{regmap.N_UNITS - 1}, got {unit}")
            if port is None:
                continue
            if not isinstance(port, WordPort):
                raise ParameterError(f"unit {unit}: {type(port).__name__} has no "
                                     "host_read/host_write word port")
            self._ports[unit] = port
            self._block[unit] = isinstance(port, BlockWordPort)
        self.stats = BusStats()
        self._t_begin: int | None = None

    # --- decode -------------------------------------------------------------------------
    def present(self, unit: int) -> bool:
        """Whether a unit answers in window ``unit``."""
        return 0 <= unit < regmap.N_UNITS and self._ports[unit] is not None

    def port(self, unit: int) -> WordPort | None:
        return self._ports[unit] if 0 <= unit < regmap.N_UNITS else None

    @staticmethod
    def decode(address: int) -> tuple[int, int]:
        """``(unit, offset)`` of a bus word address."""
        return divmod(address, regmap.UNIT_WINDOW_WORDS)

    # --- word cycles -------------------------------------------------------------------------
    def read(self, address: int, t_ns: int) -> tuple[int, int]:
        """One read cycle at ``t_ns``: ``(value, t_end_ns)``."""
        unit, offset = divmod(address, regmap.UNIT_WINDOW_WORDS)
        port = self._ports[unit] if 0 <= unit < regmap.N_UNITS else None
        st = self.stats
        if port is None:
            st.bus_errors += 1
            return params.BUS_FLOAT_WORD, t_ns + self.timing.error_ns
        value, busy = port.host_read(offset, t_ns)
        st.word_reads += 1
        if busy:
            st.busy_waits += 1
            st.busy_wait_ns += busy
        return value, t_ns + self.timing.cycle_ns + busy

    def write(self, address: int, value: int, t_ns: int) -> int:
        """One write cycle at ``t_ns``; returns ``t_end_ns``."""
        unit, offset = divmod(address, regmap.UNIT_WINDOW_WORDS)
        port = self._ports[unit] if 0 <= unit < regmap.N_UNITS else None
        st = self.stats
        if port is None:
            st.bus_errors += 1
            return t_ns + self.timing.error_ns
        busy = port.host_write(offset, value & 0xFFFF, t_ns)
        st.word_writes += 1
        if busy:
            st.busy_waits += 1
            st.busy_wait_ns += busy
        return t_ns + self.timing.cycle_ns + busy

    def read_words(self, unit: int, offset: int, count: int,
                   t_ns: int) -> tuple[list[int] | None, int]:
        """``count`` consecutive reads in window ``unit`` from ``offset``:
        ``(values, t_end_ns)``; ``(None, t_end_ns)`` after the first cycle when
        the window is unpopulated (the bus master stops at a bus error)."""
        _check_run(offset, count)
        return self.read_runs(unit, ((offset, count),), t_ns)

    def write_words(self, unit: int, offset: int, values: Sequence[int],
                    t_ns: int) -> tuple[bool, int]:
        """Consecutive writes of uint16 ``values`` in window ``unit`` from
        ``offset``: ``(ok, t_end_ns)``; ``ok`` is False (after one error cycle)
        when the window is unpopulated."""
        _check_run(offset, len(values))
        return self.write_runs(unit, ((offset, values),), t_ns)

    def read_runs(self, unit: int, runs: Sequence[tuple[int, int]],
                  t_ns: int) -> tuple[list[int] | None, int]:
        """Runs of consecutive reads in window ``unit``, one after another:
        ``runs`` are ``(offset, count)`` inside the window (not checked here: the
        per-period fast path); returns all values in order and the end time
        (``None`` after one error cycle on an unpopulated window)."""
        port = self._ports[unit] if 0 <= unit < regmap.N_UNITS else None
        st = self.stats
        if port is None:
            st.bus_errors += 1
            return None, t_ns + self.timing.error_ns
        cycle = self.timing.cycle_ns
        t = t_ns
        values: list[int] = []
        waited = 0
        n = 0
        if self._block[unit]:
            rd_block = port.host_read_block  # type: ignore[attr-defined]
            for offset, count in runs:
                vals, busy = rd_block(offset, count, t, cycle)
                values += vals
                t += count * cycle + busy
                n += count
                if busy:
                    waited += 1
                    st.busy_wait_ns += busy
        else:
            rd = port.host_read
            for offset, count in runs:
                for off in range(offset, offset + count):
                    v, busy = rd(off, t)
                    values.append(v)
                    t += cycle + busy
                    if busy:
                        waited += 1
                        st.busy_wait_ns += busy
                n += count
        st.word_reads += n
        st.busy_waits += waited
        return values, t

    def write_runs(self, unit: int, runs: Sequence[tuple[int, Sequence[int]]],
                   t_ns: int) -> tuple[bool, int]:
        """Runs of consecutive writes in window ``unit``, one after another:
        ``runs`` are ``(offset, uint16 values)`` inside the window (not checked
        here); returns ``(ok, t_end_ns)``."""
        port = self._ports[unit] if 0 <= unit < regmap.N_UNITS else None
        st = self.stats
        if port is None:
            st.bus_errors += 1
            return False, t_ns + self.timing.error_ns
        cycle = self.timing.cycle_ns
        t = t_ns
        waited = 0
        n = 0
        if self._block[unit]:
            wr_block = port.host_write_block  # type: ignore[attr-defined]
            for offset, values in runs:
                count = len(values)
                busy = wr_block(offset, values, t, cycle)
                t += count * cycle + busy
                n += count
                if busy:
                    waited += 1
                    st.busy_wait_ns += busy
        else:
            wr = port.host_write
            for offset, values in runs:
                off = offset
                for v in values:
                    busy = wr(off, v, t)
                    off += 1
                    t += cycle + busy
                    if busy:
                        waited += 1
                        st.busy_wait_ns += busy
                n += len(values)
        st.word_writes += n
        st.busy_waits += waited
        return True, t

    # --- period accounting -----------------------------------------------------------------
    def begin(self, t_ns: int) -> None:
        """Start one period's transfers at ``t_ns``."""
        self._t_begin = t_ns

    def end(self, t_end_ns: int) -> int:
        """End the transfers begun by :meth:`begin`; returns their duration, ns."""
        if self._t_begin is None:
            raise RuntimeError("ParallelBus.end() without begin()")
        duration = t_end_ns - self._t_begin
        self._t_begin = None
        st = self.stats
        st.transactions += 1
        st.last_transaction_ns = duration
        st.total_transaction_ns += duration
        if duration > st.max_transaction_ns:
            st.max_transaction_ns = duration
        return duration

    @property
    def margin_ns(self) -> int:
        """Period minus the longest transaction so far, ns (negative: it overran)."""
        return self.timing.period_ns - self.stats.max_transaction_ns


def _check_run(offset: int, count: int) -> None:
    if offset < 0 or offset + count > regmap.UNIT_WINDOW_WORDS:
        raise ValueError(f"words {offset}..{offset + count - 1} leave the unit window")
