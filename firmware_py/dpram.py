"""The unit's side of its dual-ported RAM: the firmware's seqlock reader and its boot code.

The chip itself (the words, their timing and BUSY contention, the host port the
parallel bus drives) is :mod:`bus.dpram`; this module holds what the unit's
firmware does with it: read a host block under the ``bus.regmap`` seqlock
(:func:`read_seqlocked_into`, compiled into the ISR) and write its identity
block at boot (:func:`write_identity`).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from bus import regmap
from bus.dpram import DPRAM, UNIT, read_block, read_word

__all__ = ["DPRAM", "SEQ_FRESH", "SEQ_SAME", "SEQ_TORN", "UNIT", "read_seqlocked",
           "read_seqlocked_into", "write_identity"]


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
                        data: np.ndarray, retries: int = 0) -> tuple[int, int, int, int]:
    """:func:`read_seqlocked` on a DPRAM's arrays, the data words into ``data``
    (meaningful only when the outcome is SEQ_FRESH); returns ``(outcome, seq,
    busy_ns, words_read)`` (``words_read`` over every attempt).

    A torn block (the writer between its ``*_SEQ_BEGIN`` and its ``*_SEQ``) is read
    again from ``*_SEQ``, right after, at most ``retries`` times: a block write takes
    a few word cycles, so the next attempt usually finds it done. Without the retry a
    unit whose ISR phase locks onto the gateway's write (both run at 2 kHz) would find
    every block torn and go safe."""
    busy_total = 0
    words = 0
    t = t_ns
    seq = last_seq
    for _attempt in range(retries + 1):
        seq, busy = read_word(mem, UNIT, seq_off, t)
        busy_total += busy
        words += 1
        if seq == last_seq:
            return SEQ_SAME, seq, busy_total, words
        t_data = t + busy + step_ns
        busy2 = read_block(mem, UNIT, data_start, count, t_data, step_ns, data)
        t_begin = t_data + busy2 + count * step_ns
        begin, busy3 = read_word(mem, UNIT, begin_off, t_begin)
        busy_total += busy2 + busy3
        words += count + 1
        if begin == seq:
            return SEQ_FRESH, seq, busy_total, words
        t = t_begin + busy3 + step_ns
    return SEQ_TORN, seq, busy_total, words


def read_seqlocked(dpram: DPRAM, seq_off: int, begin_off: int, data_start: int, count: int,
                   last_seq: int, t_ns: int, step_ns: int, retries: int = 0,
                   ) -> tuple[int, int, list[int], int, int]:
    """The unit's reader side of the ``bus.regmap`` seqlock: read ``*_SEQ``; if it
    differs from ``last_seq``, read the ``count`` data words from ``data_start``,
    then ``*_SEQ_BEGIN``, one word each ``step_ns`` from ``t_ns``. Returns
    ``(outcome, seq, data, busy_ns, words_read)``; ``data`` is meaningful only
    when the outcome is :data:`SEQ_FRESH`."""
    data = np.empty(count, dtype=np.int64)
    outcome, seq, busy, n_read = read_seqlocked_into(dpram.mem, seq_off, begin_off, data_start,
                                                     count, last_seq, t_ns, step_ns, data,
                                                     retries)
    return outcome, seq, (data.tolist() if n_read > 1 else []), busy, n_read
