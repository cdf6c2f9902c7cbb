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
"""

from __future__ import annotations

from collections.abc import Sequence

from bus import regmap
from firmware_py.params import DpramParams

#: Timestamp of a word never accessed.
_NEVER = -(1 << 62)

HOST = 0  #: port index of the parallel bus side
UNIT = 1  #: port index of the CPU side


class DPRAM:
    """One unit's dual-ported RAM window."""

    __slots__ = ("cycle_ns", "n_words", "_val", "_prev", "_wt", "_wt_max", "_t", "_t_max",
                 "waits", "busy_ns")

    def __init__(self, params: DpramParams | None = None,
                 n_words: int = regmap.UNIT_WINDOW_WORDS) -> None:
        self.cycle_ns = (params or DpramParams()).cycle_ns
        self.n_words = n_words
        self._val = [0] * n_words
        self._prev = [0] * n_words
        self._wt = [_NEVER] * n_words  # time of each word's latest write
        self._wt_max = _NEVER
        self._t = ([_NEVER] * n_words, [_NEVER] * n_words)  # last access, per port
        self._t_max = [_NEVER, _NEVER]
        #: Contention statistics per port (HOST, UNIT): accesses that waited, total wait.
        self.waits = [0, 0]
        self.busy_ns = [0, 0]

    # --- the host (parallel bus) port -------------------------------------------
    def host_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        """Read word ``offset`` at ``t_ns``; returns ``(value, busy_wait_ns)``."""
        if not 0 <= offset < self.n_words:
            self._check_block(offset, 1)
        return self._read(HOST, offset, t_ns)

    def host_write(self, offset: int, value: int, t_ns: int) -> int:
        """Write ``value`` (0..0xFFFF) to word ``offset`` at ``t_ns``; returns
        ``busy_wait_ns``."""
        if not (0 <= offset < self.n_words and 0 <= value <= 0xFFFF):
            self._check_block(offset, 1)
            self._check_value(value)
        return self._write(HOST, offset, value, t_ns)

    def host_read_block(self, start: int, count: int, t_ns: int,
                        step_ns: int) -> tuple[list[int], int]:
        """Read ``count`` consecutive words, one each ``step_ns`` from ``t_ns``
        (a wait delays the words after it); returns ``(values, total_busy_ns)``."""
        self._check_block(start, count)
        return self._read_block(HOST, start, count, t_ns, step_ns)

    def host_write_block(self, start: int, values: Sequence[int], t_ns: int, step_ns: int) -> int:
        """Write consecutive words in address order, one each ``step_ns``;
        returns the total ``busy_wait_ns``."""
        self._check_block(start, len(values))
        for v in values:
            self._check_value(v)
        return self._write_block(HOST, start, values, t_ns, step_ns)

    # --- the unit (CPU16) port: the firmware's own offsets are trusted -------------
    def unit_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        """The CPU reads word ``offset`` at ``t_ns``; returns ``(value, busy_wait_ns)``."""
        return self._read(UNIT, offset, t_ns)

    def unit_write(self, offset: int, value: int, t_ns: int) -> int:
        """The CPU writes word ``offset`` at ``t_ns``; returns ``busy_wait_ns``."""
        return self._write(UNIT, offset, value, t_ns)

    def unit_read_block(self, start: int, count: int, t_ns: int,
                        step_ns: int) -> tuple[list[int], int]:
        """The CPU reads consecutive words; see :meth:`host_read_block`."""
        return self._read_block(UNIT, start, count, t_ns, step_ns)

    def unit_write_block(self, start: int, values: Sequence[int], t_ns: int, step_ns: int) -> int:
        """The CPU writes consecutive words; see :meth:`host_write_block`."""
        return self._write_block(UNIT, start, values, t_ns, step_ns)

    # --- untimed access for set-up, inspection and tests (no contention) ----------
    def peek(self, offset: int) -> int:
        """The word's latest value, without timing."""
        self._check_block(offset, 1)
        return self._val[offset]

    def poke(self, offset: int, value: int) -> None:
        """Set a word without timing (power-on contents, test set-up)."""
        self._check_block(offset, 1)
        self._check_value(value)
        self._val[offset] = value
        self._prev[offset] = value

    # --- the mechanism --------------------------------------------------------------
    def _check_block(self, start: int, count: int) -> None:
        if count < 0 or start < 0 or start + count > self.n_words:
            raise IndexError(f"DPRAM access {start}+{count} outside 0..{self.n_words - 1}")

    @staticmethod
    def _check_value(value: int) -> None:
        if not 0 <= value <= 0xFFFF:
            raise ValueError(f"DPRAM word value {value} outside 0..0xFFFF")

    def _busy(self, port: int, offset: int, t_ns: int) -> int:
        """BUSY wait of ``port`` for ``offset`` at ``t_ns`` (0: no contention)."""
        t_other = self._t[1 - port][offset]
        cyc = self.cycle_ns
        if t_other <= t_ns < t_other + cyc:
            busy = t_other + cyc - t_ns
            self.waits[port] += 1
            self.busy_ns[port] += busy
            return busy
        return 0

    def _read(self, port: int, offset: int, t_ns: int) -> tuple[int, int]:
        busy = self._busy(port, offset, t_ns) if self._t_max[1 - port] + self.cycle_ns > t_ns \
            else 0
        t = t_ns + busy
        self._t[port][offset] = t
        if t > self._t_max[port]:
            self._t_max[port] = t
        if t >= self._wt[offset]:
            return self._val[offset], busy
        return self._prev[offset], busy

    def _write(self, port: int, offset: int, value: int, t_ns: int) -> int:
        busy = self._busy(port, offset, t_ns) if self._t_max[1 - port] + self.cycle_ns > t_ns \
            else 0
        t = t_ns + busy
        self._t[port][offset] = t
        if t > self._t_max[port]:
            self._t_max[port] = t
        if t >= self._wt[offset]:
            self._prev[offset] = self._val[offset]
            self._val[offset] = value
            self._wt[offset] = t
            if t > self._wt_max:
                self._wt_max = t
        else:
            # Processed after a later write: it is that later write's "before" value.
            self._prev[offset] = value
        return busy

    def _quiet(self, port: int, t_ns: int) -> bool:
        """No access of the other port within a cycle of ``t_ns`` or later, and no
        write after ``t_ns``: a block from ``t_ns`` on needs no per-word care."""
        return self._t_max[1 - port] + self.cycle_ns <= t_ns and self._wt_max <= t_ns

    def _read_block(self, port: int, start: int, count: int, t_ns: int,
                    step_ns: int) -> tuple[list[int], int]:
        end = start + count
        if count and step_ns > 0 and self._quiet(port, t_ns):
            times = list(range(t_ns, t_ns + count * step_ns, step_ns))
            self._t[port][start:end] = times
            if times[-1] > self._t_max[port]:
                self._t_max[port] = times[-1]
            return self._val[start:end], 0
        values = []
        busy_total = 0
        t = t_ns
        for off in range(start, end):
            v, busy = self._read(port, off, t)
            values.append(v)
            busy_total += busy
            t += busy + step_ns
        return values, busy_total

    def _write_block(self, port: int, start: int, values: Sequence[int], t_ns: int,
                     step_ns: int) -> int:
        count = len(values)
        end = start + count
        if count and step_ns > 0 and self._t_max[1 - port] + self.cycle_ns <= t_ns \
                and self._wt_max <= t_ns:
            # Quiet (see _quiet): store the block at once.
            times = list(range(t_ns, t_ns + count * step_ns, step_ns))
            val = self._val
            self._prev[start:end] = val[start:end]
            val[start:end] = values
            self._wt[start:end] = times
            self._t[port][start:end] = times
            t_last = times[-1]
            if t_last > self._t_max[port]:
                self._t_max[port] = t_last
            self._wt_max = t_last  # > every earlier write: the block is quiet
            return 0
        busy_total = 0
        t = t_ns
        for i in range(count):
            busy = self._write(port, start + i, values[i], t)
            busy_total += busy
            t += busy + step_ns
        return busy_total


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


def read_seqlocked(dpram: DPRAM, seq_off: int, begin_off: int, data_start: int, count: int,
                   last_seq: int, t_ns: int, step_ns: int) -> tuple[int, int, list[int], int, int]:
    """The unit's reader side of the ``bus.regmap`` seqlock: read ``*_SEQ``; if it
    differs from ``last_seq``, read the ``count`` data words from ``data_start``,
    then ``*_SEQ_BEGIN``, one word each ``step_ns`` from ``t_ns``. Returns
    ``(outcome, seq, data, busy_ns, words_read)``; ``data`` is meaningful only
    when the outcome is :data:`SEQ_FRESH`."""
    if dpram._t_max[HOST] + dpram.cycle_ns <= t_ns and dpram._wt_max <= t_ns:
        # Quiet: no host access near or after t_ns, no write after it. Every
        # word reads its latest value without a wait; only the stamps matter.
        val = dpram._val
        t_unit = dpram._t[UNIT]
        seq = val[seq_off]
        if seq == last_seq:
            t_unit[seq_off] = t_ns
            if t_ns > dpram._t_max[UNIT]:
                dpram._t_max[UNIT] = t_ns
            return SEQ_SAME, seq, [], 0, 1
        t_begin = t_ns + (count + 1) * step_ns
        t_unit[seq_off] = t_ns
        t_unit[data_start:data_start + count] = range(t_ns + step_ns, t_begin, step_ns)
        t_unit[begin_off] = t_begin
        if t_begin > dpram._t_max[UNIT]:
            dpram._t_max[UNIT] = t_begin
        outcome = SEQ_FRESH if val[begin_off] == seq else SEQ_TORN
        return outcome, seq, val[data_start:data_start + count], 0, count + 2
    seq, busy = dpram.unit_read(seq_off, t_ns)
    if seq == last_seq:
        return SEQ_SAME, seq, [], busy, 1
    t = t_ns + busy + step_ns
    data, busy2 = dpram.unit_read_block(data_start, count, t, step_ns)
    begin, busy3 = dpram.unit_read(begin_off, t + busy2 + count * step_ns)
    outcome = SEQ_FRESH if begin == seq else SEQ_TORN
    return outcome, seq, data, busy + busy2 + busy3, count + 2
