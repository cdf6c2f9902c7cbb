"""The dual-ported RAM on each unit: 16-bit words, two ports, BUSY contention.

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

import numba as nb
import numpy as np

from bus import regmap
from firmware_py.params import DpramParams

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


def write_identity(dpram: DPRAM, words: list[int], t_ns: int, boot_ns: int | None,
                   step_ns: int) -> None:
    """The boot code's identity block (``ID_*``): at power-on (``boot_ns`` None)
    the words are simply there; after a reset at ``t_ns`` they are written
    half-way through the boot."""
    if boot_ns is None:
        for i, w in enumerate(words):
            dpram.poke(regmap.ID_MAGIC + i, w)
    else:
        dpram.unit_write_block(regmap.ID_MAGIC, words, t_ns + boot_ns // 2, max(step_ns, 1))


#: Outcomes of :func:`read_seqlocked`.
SEQ_SAME = 0  #: the sequence word equals the last accepted one: nothing new
SEQ_FRESH = 1  #: a new, consistent block
SEQ_TORN = 2  #: a new sequence word but SEQ_BEGIN differs: the writer was mid-update


@nb.njit(cache=True)
def read_seqlocked_into(mem: np.ndarray, seq_off: int, begin_off: int,
                        data_start: int, count: int, last_seq: int, t_ns: int, step_ns: int,
                        data: np.ndarray) -> tuple[int, int, int, int]:
    """:func:`read_seqlocked` on a DPRAM's arrays, the data words into ``data``
    (meaningful only when the outcome is SEQ_FRESH); returns ``(outcome, seq,
    busy_ns, words_read)``."""
    seq, busy = read_word(mem, UNIT, seq_off, t_ns)
    if seq == last_seq:
        return SEQ_SAME, seq, busy, 1
    t = t_ns + busy + step_ns
    busy2 = read_block(mem, UNIT, data_start, count, t, step_ns, data)
    begin, busy3 = read_word(mem, UNIT, begin_off, t + busy2 + count * step_ns)
    outcome = SEQ_FRESH if begin == seq else SEQ_TORN
    return outcome, seq, busy + busy2 + busy3, count + 2


def read_seqlocked(dpram: DPRAM, seq_off: int, begin_off: int, data_start: int, count: int,
                   last_seq: int, t_ns: int, step_ns: int) -> tuple[int, int, list[int], int, int]:
    """The unit's reader side of the ``bus.regmap`` seqlock: read ``*_SEQ``; if it
    differs from ``last_seq``, read the ``count`` data words from ``data_start``,
    then ``*_SEQ_BEGIN``, one word each ``step_ns`` from ``t_ns``. Returns
    ``(outcome, seq, data, busy_ns, words_read)``; ``data`` is meaningful only
    when the outcome is :data:`SEQ_FRESH`."""
    data = np.empty(count, dtype=np.int64)
    outcome, seq, busy, n_read = read_seqlocked_into(dpram.mem, seq_off, begin_off, data_start,
                                                     count, last_seq, t_ns, step_ns, data)
    return outcome, seq, (data.tolist() if n_read > 1 else []), busy, n_read
