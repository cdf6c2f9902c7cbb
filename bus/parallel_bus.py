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

A gateway request's seqlocked block writes and reads over all windows go
through :meth:`ParallelBus.write_seqlocked` and :meth:`ParallelBus.read_seqlocked`:
run by run through the ports (the reference path), or, when the ports offer it
(:class:`SeqlockGroupPort`, the firmware's DPRAM), in one call for all units
with the same cycles, times and counters.

All times are virtual ns. :meth:`ParallelBus.begin` / :meth:`ParallelBus.end`
bracket one period's transfers; :class:`BusStats` keeps the longest one and
its margin against the period.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol, runtime_checkable

import numpy as np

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


class SeqlockGroup(Protocol):
    """Optional whole-request fast path over all of a bus's ports at once (see
    :class:`SeqlockGroupPort`)."""

    def exchange_seqlocked(self, blocks: Sequence[Sequence[int]], seq: int, seq_begin: int,
                           data: int, seq_end: int, runs: Sequence[Sequence[tuple[int, int]]],
                           retries: int, t_ns: int, cycle_ns: int, error_ns: int,
                           ) -> tuple[list[list[int] | None],
                                      tuple[int, int, int, int, int, int]]:
        """Exactly what :meth:`ParallelBus.write_seqlocked` of ``blocks`` and then
        :meth:`ParallelBus.read_seqlocked` of ``runs`` give run by run on block
        ports (:class:`BlockWordPort`: a run with any busy wait counts one wait;
        an unpopulated window costs one bus-error cycle of ``error_ns``): the
        passes read, and the counters ``(t_end_ns, words_written, words_read,
        bus_errors, runs_that_waited, busy_wait_ns)``. Either part may be empty."""
        ...


@runtime_checkable
class SeqlockGroupPort(BlockWordPort, Protocol):
    """A block port whose kind can serve all windows of a bus in one call."""

    @staticmethod
    def host_group(ports: Sequence[object | None]) -> SeqlockGroup | None:
        """The group over ``ports`` (index = window, None = unpopulated), or None
        when it cannot serve them all (e.g. another kind of port among them)."""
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
    the period the margin is reported against. ``group=False`` keeps the
    seqlocked block transfers on the run-by-run path even when the ports offer
    a :class:`SeqlockGroup` (for tests that compare the two).
    """

    def __init__(self, ports: Mapping[int, WordPort] | Sequence[WordPort | None],
                 timing: BusTiming | None = None, *, group: bool = True) -> None:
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
        self._present = [p is not None for p in self._ports]
        #: The whole-request fast path, when the ports offer one.
        self.group: SeqlockGroup | None = None
        first = next((p for p in self._ports if p is not None), None)
        if group and isinstance(first, SeqlockGroupPort):
            self.group = first.host_group(self._ports)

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

    # --- seqlocked blocks on every unit: what a gateway request does ---------------------------
    def exchange_seqlocked(self, blocks: Sequence[Sequence[int]], seq: int, seq_begin: int,
                           data: int, seq_end: int, runs: Sequence[Sequence[tuple[int, int]]],
                           retries: int, t_ns: int,
                           ) -> tuple[list[bool], list[list[int] | None], int]:
        """:meth:`write_seqlocked` of ``blocks``, then :meth:`read_seqlocked` of
        ``runs`` from its end (a SETPOINTS or CONFIG request): ``(ok per written
        window, last pass per read window, t_end_ns)``.

        With a :class:`SeqlockGroup` this is one call for all windows (the
        firmware's DPRAMs: one compiled kernel); else the two methods run by run
        (the reference: same cycles, times, values and counters)."""
        group = self.group
        if group is None:
            oks, t = self.write_seqlocked(blocks, seq, seq_begin, data, seq_end, t_ns)
            passes, t = self.read_seqlocked(runs, retries, t)
            return oks, passes, t
        _check_windows(len(blocks), len(runs))
        timing = self.timing
        passes, counters = group.exchange_seqlocked(
            blocks, seq, seq_begin, data, seq_end, runs, retries, t_ns, timing.cycle_ns,
            timing.error_ns)
        return self._present[:len(blocks)], passes, self.count_exchange(counters)

    def exchange_seqlocked_array(self, blocks: Sequence[Sequence[int]], seq: int,
                                 seq_begin: int, data: int, seq_end: int,
                                 runs: Sequence[Sequence[tuple[int, int]]], retries: int,
                                 t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """:meth:`exchange_seqlocked` with its results as arrays: ``(ok per written
        window, passes, answered, t_end_ns)``, row ``u`` of the int64 ``passes`` the
        last pass of window ``u`` from column 0, and ``answered[u]`` whether window
        ``u`` answered (else its row means nothing). The same cycles, times and
        counters. (A gateway on the firmware's DPRAMs carries out its whole request
        in one compiled call instead: :func:`bus.gateway.serve_seqlocked`.)"""
        oks, passes, t = self.exchange_seqlocked(blocks, seq, seq_begin, data, seq_end,
                                                 runs, retries, t_ns)
        width = max((len(p) for p in passes if p is not None), default=0)
        out = np.zeros((len(passes), max(width, 1)), np.int64)
        answered = np.zeros(len(passes), np.bool_)
        for u, p in enumerate(passes):
            if p is not None:
                out[u, :len(p)] = p
                answered[u] = True
        return np.array(oks, np.bool_), out, answered, t

    @property
    def windows_present(self) -> tuple[bool, ...]:
        """:meth:`present` of every window, in window order."""
        return tuple(self._present)

    def count_exchange(self, counters: tuple[int, int, int, int, int, int]) -> int:
        """Add the counters of a compiled exchange (``(t_end_ns, words_written,
        words_read, bus_errors, runs_that_waited, busy_wait_ns)``, what
        :func:`bus.dpram.host_exchange_seqlocked` returns) to :attr:`stats`; its end
        time."""
        t, written, read, errors, waited, busy_ns = counters
        st = self.stats
        st.word_writes += written
        st.word_reads += read
        st.bus_errors += errors
        st.busy_waits += waited
        st.busy_wait_ns += busy_ns
        return t

    def write_seqlocked(self, blocks: Sequence[Sequence[int]], seq: int, seq_begin: int,
                        data: int, seq_end: int, t_ns: int) -> tuple[list[bool], int]:
        """Seqlock writer on windows ``0 .. len(blocks) - 1``, one after another:
        in window ``u``, ``seq`` at ``seq_begin``, the words ``blocks[u]`` from
        ``data``, ``seq`` at ``seq_end`` last (values taken mod 2**16). The runs
        are ``(seq_begin, [seq, *words])`` and ``(seq_end, [seq])`` when the data
        follow ``seq_begin``, else ``seq_begin``, the data and ``seq_end`` as three
        runs. Returns ``(ok per window, t_end_ns)`` (not ok: unpopulated, one
        bus-error cycle).

        One :meth:`write_runs` per window (the reference path), or the
        :class:`SeqlockGroup` when the ports offer one."""
        if self.group is not None:
            group_oks, _, t = self.exchange_seqlocked(blocks, seq, seq_begin, data, seq_end,
                                                      (), 0, t_ns)
            return group_oks, t
        _check_windows(len(blocks), 0)
        seq &= 0xFFFF
        adjacent = data == seq_begin + 1
        oks: list[bool] = []
        t = t_ns
        for u, block in enumerate(blocks):
            words = [v & 0xFFFF for v in block]
            runs = (((seq_begin, [seq, *words]), (seq_end, (seq,))) if adjacent else
                    ((seq_begin, (seq,)), (data, words), (seq_end, (seq,))))
            ok, t = self.write_runs(u, runs, t)
            oks.append(ok)
        return oks, t

    def read_seqlocked(self, runs: Sequence[Sequence[tuple[int, int]]], retries: int,
                       t_ns: int) -> tuple[list[list[int] | None], int]:
        """Seqlock reader on windows ``0 .. len(runs) - 1``, one after another: a
        pass of window ``u`` is ``read_runs(u, runs[u])``; it holds when its
        first word equals its last (the runs start with ``*_SEQ`` and end with
        ``*_SEQ_BEGIN``), else it is repeated at once, at most ``retries``
        times. Returns ``(last pass per window, t_end_ns)``: a pass is the list
        of all its words, None for an unpopulated window (one bus-error cycle).
        Whether the last pass held is the caller's check.

        :meth:`read_runs` pass by pass (the reference path), or the
        :class:`SeqlockGroup` when the ports offer one."""
        if self.group is not None:
            _, passes, t = self.exchange_seqlocked((), 0, 0, 0, 0, runs, retries, t_ns)
            return passes, t
        _check_windows(0, len(runs))
        out: list[list[int] | None] = []
        t = t_ns
        for u, unit_runs in enumerate(runs):
            values, t = self.read_runs(u, unit_runs, t)
            if values is not None:
                for _attempt in range(retries):
                    if not values or values[0] == values[-1]:
                        break
                    values, t = self.read_runs(u, unit_runs, t)
            out.append(values)
        return out, t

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


def _check_windows(n_blocks: int, n_runs: int) -> None:
    if n_blocks > regmap.N_UNITS or n_runs > regmap.N_UNITS:
        raise ValueError(f"seqlocked blocks for {max(n_blocks, n_runs)} windows; the bus has "
                         f"{regmap.N_UNITS}")


def _check_run(offset: int, count: int) -> None:
    if offset < 0 or offset + count > regmap.UNIT_WINDOW_WORDS:
        raise ValueError(f"words {offset}..{offset + count - 1} leave the unit window")
