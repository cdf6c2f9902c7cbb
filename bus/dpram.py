"""The dual-ported RAM on each unit: 16-bit words, two ports, BUSY contention.

The one chip the parallel bus and a unit's CPU share (like the word map of
:mod:`bus.regmap`), so it lives here and the firmware imports it: the bus side
(the parallel bus, the gateway's seqlocked group access) and the unit side (the
firmware's compiled ISR, :mod:`firmware_py.dpram`) run one model.

The *host* (right) port is wired to the 16-bit parallel bus driven by the FX2
gateway; the *unit* (left) port is the CPU16's external bus. Offsets are word
offsets inside the unit's window (``0 .. bus.regmap.UNIT_WINDOW_WORDS - 1``);
the word map is :mod:`bus.regmap`.

Timing model, in integer ns of the virtual clock:

* every access occupies its word for one access cycle (``cycle_ns``);
* when a port hits a word less than one cycle after the other port's access
  to it began, this later side waits on BUSY until the other's cycle ends;
  the access then happens at ``t_ns + busy_wait_ns`` and the wait is returned
  to the caller. The emulation cannot delay an access it has already
  performed: when the later access (in virtual time) was processed first,
  neither waits (the wait missed is under one cycle);
* each word keeps the value before its latest write and the time of that
  write, so a read timestamped before a write already processed (an ISR event
  processed before a bus event but reading later, or the reverse) sees the
  old value, as the real RAM would. This one level of history is enough
  because a block is rewritten at most once per 500 us period.

The values themselves carry no meaning here: the seqlock protocol of
:mod:`bus.regmap` is the writers' and readers' business.

Representation: one ``int64`` array, :attr:`DPRAM.mem`, holds the words and
their times (rows ``VAL``, ``PREV``, ``WT``, then the last access of each
port) and, in row ``REG``, the latest access of each port, the latest write,
the cycle and the contention counters. The access model is a set of compiled
kernels on it (``read_word``, ``write_word``, ``read_block``, ``write_block``,
``read_seqlocked_into``), shared by the Python methods below and by the units'
compiled ISRs, so the 2 kHz firmware path and the bus side run one
implementation.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain

import numba as nb
import numpy as np

from bus import regmap
from bus.params import DpramParams

#: Timestamp of a word never accessed.
_NEVER = -(1 << 62)

HOST = 0  #: port index of the parallel bus side
UNIT = 1  #: port index of the CPU side

# Rows of DPRAM.mem: each word's value, its value before the latest write, the
# time of that write, the time of each port's latest access (row T_PORT + port),
# and the registers.
VAL, PREV, WT, T_PORT, REG = 0, 1, 2, 3, 5
# Registers (columns of row REG): each port's latest access (R_T_MAX + port), the
# latest write, the access cycle, and per port the accesses that waited and the
# total wait.
R_T_MAX, R_WT_MAX, R_CYCLE, R_WAITS, R_BUSY = 0, 2, 3, 4, 6
_REG_SIZE = R_BUSY + 2


# The word accesses below are written without branches (conditional expressions
# and max instead of if-statements): so compiled, the block loops that call them
# keep the arrays' reference counting out of the loop (numba's refcount pruning),
# which makes a word access a few ns instead of tens.
@nb.njit(cache=True)
def _busy(mem: np.ndarray, port: int, offset: int, t_ns: int) -> int:
    """BUSY wait of ``port`` for ``offset`` at ``t_ns`` (0: no contention), counted."""
    t_other = mem[T_PORT + 1 - port, offset]
    cyc = mem[REG, R_CYCLE]
    hit = t_other <= t_ns < t_other + cyc
    busy = t_other + cyc - t_ns if hit else 0
    mem[REG, R_WAITS + port] += 1 if hit else 0
    mem[REG, R_BUSY + port] += busy
    return busy


@nb.njit(cache=True)
def read_word(mem: np.ndarray, port: int, offset: int, t_ns: int,
              ) -> tuple[int, int]:
    """One word read of ``port``: ``(value, busy_wait_ns)``."""
    busy = _busy(mem, port, offset, t_ns)
    t = t_ns + busy
    mem[T_PORT + port, offset] = t
    mem[REG, R_T_MAX + port] = max(mem[REG, R_T_MAX + port], t)
    # Timestamped before the word's latest write (processed first): the old value.
    return (mem[VAL, offset] if t >= mem[WT, offset] else mem[PREV, offset]), busy


@nb.njit(cache=True)
def write_word(mem: np.ndarray, port: int, offset: int, value: int,
               t_ns: int) -> int:
    """One word write of ``port``; returns ``busy_wait_ns``."""
    busy = _busy(mem, port, offset, t_ns)
    t = t_ns + busy
    mem[T_PORT + port, offset] = t
    mem[REG, R_T_MAX + port] = max(mem[REG, R_T_MAX + port], t)
    newer = t >= mem[WT, offset]
    old = mem[VAL, offset]
    # Processed after a later write, it is that later write's "before" value.
    mem[PREV, offset] = old if newer else value
    mem[VAL, offset] = value if newer else old
    mem[WT, offset] = t if newer else mem[WT, offset]
    mem[REG, R_WT_MAX] = max(mem[REG, R_WT_MAX], t)  # unchanged when older: t < WT <= WT_MAX
    return busy


@nb.njit(cache=True)
def read_block(mem: np.ndarray, port: int, start: int, count: int, t_ns: int,
               step_ns: int, out: np.ndarray) -> int:
    """``count`` consecutive words into ``out``, one each ``step_ns`` from ``t_ns`` (a
    wait delays the words after it); returns the total ``busy_wait_ns``."""
    busy_total = 0
    t = t_ns
    for i in range(count):
        v, busy = read_word(mem, port, start + i, t)
        out[i] = v
        busy_total += busy
        t += busy + step_ns
    return busy_total


@nb.njit(cache=True)
def write_block(mem: np.ndarray, port: int, start: int, values: np.ndarray | tuple[int, ...],
                t_ns: int, step_ns: int) -> int:
    """``values`` (an array or a tuple of ints) to consecutive words in address
    order, one each ``step_ns``; returns the total ``busy_wait_ns``."""
    busy_total = 0
    t = t_ns
    for i in range(len(values)):
        busy = write_word(mem, port, start + i, values[i], t)
        busy_total += busy
        t += busy + step_ns
    return busy_total


class DPRAM:
    """One unit's dual-ported RAM window."""

    __slots__ = ("n_words", "mem", "_out")

    def __init__(self, params: DpramParams | None = None,
                 n_words: int = regmap.UNIT_WINDOW_WORDS) -> None:
        self.n_words = n_words
        #: Words, their times and the registers (rows VAL .. REG), int64.
        self.mem = np.full((REG + 1, max(n_words, _REG_SIZE)), _NEVER, dtype=np.int64)
        self.mem[VAL] = 0
        self.mem[PREV] = 0
        self.mem[REG] = 0
        self.mem[REG, R_T_MAX:R_T_MAX + 2] = _NEVER
        self.mem[REG, R_WT_MAX] = _NEVER
        self.mem[REG, R_CYCLE] = (params or DpramParams()).cycle_ns
        # Output buffers of the block reads, by length (the values leave as lists).
        self._out: dict[int, np.ndarray] = {}

    @property
    def cycle_ns(self) -> int:
        """Access cycle, ns."""
        return int(self.mem[REG, R_CYCLE])

    @property
    def waits(self) -> list[int]:
        """Contention statistics per port (HOST, UNIT): accesses that waited."""
        return self.mem[REG, R_WAITS:R_WAITS + 2].tolist()

    @property
    def busy_ns(self) -> list[int]:
        """Contention statistics per port (HOST, UNIT): total wait, ns."""
        return self.mem[REG, R_BUSY:R_BUSY + 2].tolist()

    # --- the host (parallel bus) port -------------------------------------------
    def host_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        """Read word ``offset`` at ``t_ns``; returns ``(value, busy_wait_ns)``."""
        if not 0 <= offset < self.n_words:
            self._check_block(offset, 1)
        return read_word(self.mem, HOST, offset, t_ns)  # type: ignore[no-any-return]

    def host_write(self, offset: int, value: int, t_ns: int) -> int:
        """Write ``value`` (0..0xFFFF) to word ``offset`` at ``t_ns``; returns
        ``busy_wait_ns``."""
        if not (0 <= offset < self.n_words and 0 <= value <= 0xFFFF):
            self._check_block(offset, 1)
            self._check_value(value)
        return write_word(self.mem, HOST, offset, value, t_ns)  # type: ignore[no-any-return]

    # The two block calls are what the gateway makes several times per unit and
    # period: their checks are inline and the read's output buffer is reused.
    def host_read_block(self, start: int, count: int, t_ns: int,
                        step_ns: int) -> tuple[list[int], int]:
        """Read ``count`` consecutive words, one each ``step_ns`` from ``t_ns``
        (a wait delays the words after it); returns ``(values, total_busy_ns)``."""
        if count < 0 or start < 0 or start + count > self.n_words:
            self._check_block(start, count)
        out = self._out.get(count)
        if out is None:
            out = self._out[count] = np.empty(count, dtype=np.int64)
        busy = read_block(self.mem, HOST, start, count, t_ns, step_ns, out)
        return out.tolist(), busy

    def host_write_block(self, start: int, values: Sequence[int], t_ns: int, step_ns: int) -> int:
        """Write consecutive words in address order, one each ``step_ns``;
        returns the total ``busy_wait_ns``."""
        n = len(values)
        if start < 0 or start + n > self.n_words:
            self._check_block(start, n)
        if not n:
            return 0
        if min(values) < 0 or max(values) > 0xFFFF:
            for v in values:
                self._check_value(v)
        return self._write_block(HOST, start, values, t_ns, step_ns)

    @staticmethod
    def host_group(ports: Sequence[object | None]) -> HostGroup | None:
        """The whole-request fast path of ``bus.parallel_bus.SeqlockGroup`` over a
        bus's ports (``ports[k]`` in window ``k``, None when unpopulated): a
        :class:`HostGroup`, or None unless every populated port is a plain DPRAM
        (a subclass may change the host methods the group bypasses)."""
        if not any(p is not None for p in ports):
            return None
        if any(p is not None and type(p) is not DPRAM for p in ports):
            return None
        return HostGroup(ports)  # type: ignore[arg-type]

    # --- the unit (CPU16) port: the firmware's own offsets ----------------------------
    def unit_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        """The CPU reads word ``offset`` at ``t_ns``; returns ``(value, busy_wait_ns)``."""
        self._check_block(offset, 1)
        return read_word(self.mem, UNIT, offset, t_ns)  # type: ignore[no-any-return]

    def unit_write(self, offset: int, value: int, t_ns: int) -> int:
        """The CPU writes word ``offset`` at ``t_ns``; returns ``busy_wait_ns``."""
        self._check_block(offset, 1)
        return write_word(self.mem, UNIT, offset, value, t_ns)  # type: ignore[no-any-return]

    def unit_read_block(self, start: int, count: int, t_ns: int,
                        step_ns: int) -> tuple[list[int], int]:
        """The CPU reads consecutive words; see :meth:`host_read_block`."""
        self._check_block(start, count)
        return self._read_block(UNIT, start, count, t_ns, step_ns)

    def unit_write_block(self, start: int, values: Sequence[int], t_ns: int, step_ns: int) -> int:
        """The CPU writes consecutive words; see :meth:`host_write_block`."""
        self._check_block(start, len(values))
        return self._write_block(UNIT, start, values, t_ns, step_ns) if len(values) else 0

    # --- untimed access for set-up, inspection and tests (no contention) ----------
    def peek(self, offset: int) -> int:
        """The word's latest value, without timing."""
        self._check_block(offset, 1)
        return int(self.mem[VAL, offset])

    def poke(self, offset: int, value: int) -> None:
        """Set a word without timing (power-on contents, test set-up)."""
        self._check_block(offset, 1)
        self._check_value(value)
        self.mem[VAL, offset] = value
        self.mem[PREV, offset] = value

    # --- the mechanism --------------------------------------------------------------
    def _check_block(self, start: int, count: int) -> None:
        if count < 0 or start < 0 or start + count > self.n_words:
            raise IndexError(f"DPRAM access {start}+{count} outside 0..{self.n_words - 1}")

    @staticmethod
    def _check_value(value: int) -> None:
        if not 0 <= value <= 0xFFFF:
            raise ValueError(f"DPRAM word value {value} outside 0..0xFFFF")

    def _read_block(self, port: int, start: int, count: int, t_ns: int,
                    step_ns: int) -> tuple[list[int], int]:
        out = self._out.get(count)
        if out is None:
            out = self._out[count] = np.empty(count, dtype=np.int64)
        busy = read_block(self.mem, port, start, count, t_ns, step_ns, out)
        return out.tolist(), busy

    def _write_block(self, port: int, start: int, values: Sequence[int], t_ns: int,
                     step_ns: int) -> int:
        # A tuple of ints (what the gateway writes) goes in as it is; anything else
        # as an int64 array.
        words: np.ndarray | tuple[int, ...]
        if type(values) is tuple and type(values[0]) is int:
            words = values
        else:
            words = np.array(values, dtype=np.int64).reshape(-1)
        return write_block(self.mem, port, start, words, t_ns,  # type: ignore[no-any-return]
                           step_ns)


# --- The host ports of all units as one: the gateway's seqlocked exchange ------------
# The parallel bus (bus.parallel_bus) reaches each DPRAM through host_read_block /
# host_write_block, one call per run of consecutive words: a gateway request is
# some 40 such calls over the seven DPRAMs. The kernels below carry out all of a
# request's seqlocked writes and then all of its seqlocked reads (with the
# retries) in one call, with the same word cycles in the same order at the same
# times (they call write_word and read_word exactly as write_block and read_block
# do) and the same counters. HostGroup is the object the bus calls
# (ParallelBus.exchange_seqlocked, write_seqlocked, read_seqlocked); the
# run-by-run path stays the reference (tests/bus/test_seqlock_group.py).

@nb.njit(cache=True)
def host_write_seqlocked(mems: tuple[np.ndarray, ...], present: np.ndarray, seq: int,
                         values: np.ndarray, widths: np.ndarray, seq_begin: int, data: int,
                         seq_end: int, t_ns: int, cycle_ns: int, error_ns: int,
                         n_words_max: int) -> tuple[int, int, int, int, int]:
    """Seqlock writer on units ``0 .. len(widths) - 1``: unit ``u`` takes the next
    ``widths[u]`` words of ``values`` (each mod 2**16); per unit ``seq`` at
    ``seq_begin``, the words from ``data``, ``seq`` at ``seq_end``, as runs of
    consecutive cycles (``seq_begin`` and the data are one run when adjacent).

    Equivalent to one ``ParallelBus.write_runs`` per unit on DPRAM block ports
    (a run with any busy wait counts one wait); an absent unit (``present[u]``
    False) costs one bus-error cycle of ``error_ns``. Every offset must be below
    ``n_words_max`` (IndexError before any cycle otherwise). Returns ``(t_end_ns,
    words_written, bus_errors, runs_that_waited, busy_wait_ns)``."""
    w_max = 0
    for u in range(widths.shape[0]):
        w_max = max(w_max, widths[u])
    if (widths.shape[0] > len(mems) or min(seq_begin, seq_end, data) < 0
            or max(seq_begin, seq_end, data + w_max - 1) >= n_words_max):
        raise IndexError("seqlocked write outside the DPRAM windows")
    t = t_ns
    pos = 0
    n_words = 0
    n_err = 0
    waited = 0
    busy_ns = 0
    seq = seq & 0xFFFF
    adjacent = data == seq_begin + 1
    for u in range(widths.shape[0]):
        w = widths[u]
        if not present[u]:
            n_err += 1
            t += error_ns
            pos += w
            continue
        mem = mems[u]
        b = write_word(mem, HOST, seq_begin, seq, t)
        t += cycle_ns + b
        run_busy = b
        if not adjacent:  # SEQ_BEGIN is a run of its own
            waited += 1 if run_busy else 0
            busy_ns += run_busy
            run_busy = 0
        for i in range(w):
            b = write_word(mem, HOST, data + i, values[pos + i] & 0xFFFF, t)
            t += cycle_ns + b
            run_busy += b
        waited += 1 if run_busy else 0
        busy_ns += run_busy
        b = write_word(mem, HOST, seq_end, seq, t)  # SEQ last, a run of its own
        t += cycle_ns + b
        waited += 1 if b else 0
        busy_ns += b
        n_words += w + 2
        pos += w
    return t, n_words, n_err, waited, busy_ns


@nb.njit(cache=True)
def host_read_seqlocked(mems: tuple[np.ndarray, ...], present: np.ndarray, runs: np.ndarray,
                        n_runs: np.ndarray, retries: int, t_ns: int, cycle_ns: int,
                        error_ns: int, out: np.ndarray) -> tuple[int, int, int, int, int]:
    """Seqlock reader on units ``0 .. len(n_runs) - 1``: one pass of unit ``u`` reads
    its runs ``runs[u, :n_runs[u]]`` (``(offset, count)`` rows) into ``out[u]``;
    the pass holds when its first word equals its last; a pass that does not
    is repeated, at most ``retries`` times. ``out[u]`` keeps unit ``u``'s last
    pass.

    Equivalent to ``ParallelBus.read_runs`` per pass on DPRAM block ports (a
    run with any busy wait counts one wait); an absent unit costs one bus-error
    cycle and is not read. Returns ``(t_end_ns, words_read, bus_errors,
    runs_that_waited, busy_wait_ns)``."""
    t = t_ns
    n_words = 0
    n_err = 0
    waited = 0
    busy_ns = 0
    for u in range(n_runs.shape[0]):
        if not present[u]:
            n_err += 1
            t += error_ns
            continue
        mem = mems[u]
        for _attempt in range(retries + 1):
            pos = 0
            for k in range(n_runs[u]):
                off = runs[u, k, 0]
                count = runs[u, k, 1]
                run_busy = 0
                for i in range(count):
                    v, b = read_word(mem, HOST, off + i, t)
                    out[u, pos + i] = v
                    t += cycle_ns + b
                    run_busy += b
                pos += count
                n_words += count
                waited += 1 if run_busy else 0
                busy_ns += run_busy
            if pos == 0 or out[u, 0] == out[u, pos - 1]:
                break
    return t, n_words, n_err, waited, busy_ns


@nb.njit(cache=True)
def host_exchange_seqlocked(mems: tuple[np.ndarray, ...], present: np.ndarray, seq: int,
                            values: np.ndarray, widths: np.ndarray, seq_begin: int, data: int,
                            seq_end: int, runs: np.ndarray, n_runs: np.ndarray,
                            retries: int, t_ns: int, cycle_ns: int,
                            error_ns: int, n_words_max: int,
                            out: np.ndarray) -> tuple[int, int, int, int, int, int]:
    """:func:`host_write_seqlocked`, then from its end :func:`host_read_seqlocked`
    (a gateway request: the blocks to every unit, then every unit's telemetry).
    Returns ``(t_end_ns, words_written, words_read, bus_errors, runs_that_waited,
    busy_wait_ns)``."""
    t, n_w, err_w, waited_w, busy_w = host_write_seqlocked(
        mems, present, seq, values, widths, seq_begin, data, seq_end, t_ns, cycle_ns,
        error_ns, n_words_max)
    t, n_r, err_r, waited_r, busy_r = host_read_seqlocked(
        mems, present, runs, n_runs, retries, t, cycle_ns, error_ns, out)
    return t, n_w, n_r, err_w + err_r, waited_w + waited_r, busy_w + busy_r


class _ReadPlan:
    """The arrays of one read plan (``runs[u]``: the ``(offset, count)`` runs of one
    pass of unit ``u``) for :func:`host_read_seqlocked`: the runs, their number
    per unit, and the output buffer (a row per unit, as wide as the longest
    pass); ``short`` lists the units whose pass is shorter than a row."""

    __slots__ = ("runs", "rows", "n_runs", "out", "short")

    def __init__(self, runs: Sequence[Sequence[tuple[int, int]]], n_units: int,
                 n_words: int) -> None:
        n = len(runs)
        if n > n_units:
            raise IndexError(f"a read plan for {n} units on {n_units} windows")
        for unit_runs in runs:
            for off, count in unit_runs:
                if count < 0 or off < 0 or off + count > n_words:
                    raise IndexError(f"DPRAM access {off}+{count} outside 0..{n_words - 1}")
        self.runs = runs  # held: the plan is found by the identity of this object
        self.rows = np.zeros((n, max(max((len(r) for r in runs), default=0), 1), 2),
                             dtype=np.int64)
        for u, unit_runs in enumerate(runs):
            for k, (off, count) in enumerate(unit_runs):
                self.rows[u, k] = off, count
        self.n_runs = np.array([len(r) for r in runs], dtype=np.int64)
        sizes = [sum(count for _, count in unit_runs) for unit_runs in runs]
        width = max(sizes, default=0)
        self.out = np.zeros((n, width), dtype=np.int64)
        self.short = tuple((u, size) for u, size in enumerate(sizes) if size < width)


class WordBlocks(Sequence[Sequence[int]]):
    """Per-window blocks of words held as one int64 array: block ``u`` is the
    ``widths[u]`` words of ``values`` after those of the blocks before it. What a
    gateway takes from a request's word image (:meth:`bus.gateway.GatewayCore.serve_image`)
    without a list per block; :class:`HostGroup` writes ``values`` as they are, and as
    a sequence of lists it serves every other path."""

    __slots__ = ("values", "widths", "_starts")

    def __init__(self, values: np.ndarray, widths: np.ndarray) -> None:
        self.values = values  # int64, as many as the int64 widths add up to
        self.widths = widths
        self._starts: list[int] | None = None

    def __len__(self) -> int:
        return len(self.widths)

    def __getitem__(self, u):  # type: ignore[no-untyped-def, override]
        if isinstance(u, slice):
            return [self[i] for i in range(*u.indices(len(self)))]
        if not -len(self) <= u < len(self):
            raise IndexError(u)
        if self._starts is None:
            self._starts = [0, *np.cumsum(self.widths).tolist()]
        u %= len(self)
        return self.values[self._starts[u]:self._starts[u + 1]].tolist()


class HostGroup:
    """The host ports of the DPRAMs behind one parallel bus, as one object: the
    ``bus.parallel_bus.SeqlockGroup`` fast path (one compiled call per request).

    ``drams[k]`` is the DPRAM in bus window ``k`` (None: unpopulated).
    :meth:`DPRAM.host_group` builds one when every populated port is a plain
    :class:`DPRAM`."""

    __slots__ = ("_mems", "_present", "_absent", "_n_words", "_plans", "_shapes")

    def __init__(self, drams: Sequence[DPRAM | None]) -> None:
        n_words = min(d.n_words for d in drams if d is not None)
        # an unpopulated window's slot: never accessed (present False), as wide as the others
        spare = np.zeros((REG + 1, max(n_words, _REG_SIZE)), dtype=np.int64)
        self._mems = tuple(d.mem if d is not None else spare for d in drams)
        self._present = np.array([d is not None for d in drams], dtype=np.bool_)
        self._absent = tuple(k for k, d in enumerate(drams) if d is None)
        self._n_words = n_words
        # read plans by the identity of their runs object (a gateway passes a constant)
        self._plans: dict[int, _ReadPlan] = {}
        # the widths array and the total of each shape of write seen (by block lengths)
        self._shapes: dict[tuple[int, ...], tuple[np.ndarray, int]] = {}

    def exchange_seqlocked(self, blocks: Sequence[Sequence[int]], seq: int, seq_begin: int,
                           data: int, seq_end: int, runs: Sequence[Sequence[tuple[int, int]]],
                           retries: int, t_ns: int, cycle_ns: int, error_ns: int,
                           ) -> tuple[list[list[int] | None],
                                      tuple[int, int, int, int, int, int]]:
        """:func:`host_exchange_seqlocked` with ``blocks[u]`` the words written to unit
        ``u`` and ``runs[u]`` the runs of one read pass of unit ``u`` (either may
        be empty): ``(passes, counters)``, ``passes[u]`` the words of unit ``u``'s
        last pass as a list (None when it is absent)."""
        plan, counters = self._exchange(blocks, seq, seq_begin, data, seq_end, runs, retries,
                                        t_ns, cycle_ns, error_ns)
        passes: list[list[int] | None] = list(plan.out.tolist())
        for u, size in plan.short:
            passes[u] = passes[u][:size]  # type: ignore[index]
        for u in self._absent:
            if u < len(passes):
                passes[u] = None
        return passes, counters

    def request_arrays(self, runs: Sequence[Sequence[tuple[int, int]]],
                       ) -> tuple[tuple[np.ndarray, ...], np.ndarray, int, _ReadPlan]:
        """What :func:`host_exchange_seqlocked` takes of the group for reads of ``runs``
        (held by the caller for as long as it passes them): ``(mems, present,
        n_words_max, plan)``, the plan's ``out`` the buffer its passes land in. For a
        kernel that carries out whole requests in one call (the gateway's,
        :func:`bus.gateway.serve_seqlocked`)."""
        return self._mems, self._present, self._n_words, _ReadPlan(runs, len(self._mems),
                                                                   self._n_words)

    def _exchange(self, blocks: Sequence[Sequence[int]], seq: int, seq_begin: int,
                  data: int, seq_end: int, runs: Sequence[Sequence[tuple[int, int]]],
                  retries: int, t_ns: int, cycle_ns: int, error_ns: int,
                  ) -> tuple[_ReadPlan, tuple[int, int, int, int, int, int]]:
        if type(blocks) is WordBlocks:  # the words in one array already
            values, widths = blocks.values, blocks.widths
        else:
            lens = tuple(map(len, blocks))
            shape = self._shapes.get(lens)
            if shape is None:
                shape = self._shapes[lens] = np.array(lens, dtype=np.int64), sum(lens)
            widths, total = shape
            values = np.fromiter(chain.from_iterable(blocks), np.int64, total)
        plan = self._plans.get(id(runs))
        if plan is None or plan.runs is not runs:
            if len(self._plans) >= 16:  # plans made afresh per call: keep the cache small
                self._plans.clear()
            plan = self._plans[id(runs)] = _ReadPlan(runs, len(self._mems), self._n_words)
        counters = host_exchange_seqlocked(
            self._mems, self._present, seq, values, widths, seq_begin, data, seq_end,
            plan.rows, plan.n_runs, retries, t_ns, cycle_ns, error_ns, self._n_words, plan.out)
        return plan, counters
