"""The dual-ported RAM: both ports, BUSY contention, time-ordered values, blocks."""

from __future__ import annotations

import pytest

from bus import regmap
from bus.params import DpramParams
from firmware_py.dpram import DPRAM, SEQ_FRESH, SEQ_SAME, SEQ_TORN, read_seqlocked

CYC = 120


def ram() -> DPRAM:
    return DPRAM(DpramParams(cycle_ns=CYC))


def test_words_pass_between_the_ports() -> None:
    d = ram()
    assert d.host_write(0x21, 0xBEEF, 1_000) == 0
    assert d.unit_read(0x21, 2_000) == (0xBEEF, 0)
    assert d.unit_write(0x41, 0x1234, 3_000) == 0
    assert d.host_read(0x41, 4_000) == (0x1234, 0)


def test_contention_on_the_same_word_makes_the_late_side_wait() -> None:
    d = ram()
    d.unit_write(0x41, 7, 10_000)
    # The host hits the same word 50 ns later: it waits until the unit's cycle ends.
    value, busy = d.host_read(0x41, 10_050)
    assert busy == CYC - 50 and value == 7
    assert d.waits == [1, 0] and d.busy_ns == [CYC - 50, 0]
    # ... and the unit, hitting it during the host's (delayed) access, waits in turn.
    busy = d.unit_write(0x41, 8, 10_000 + CYC + 10)
    assert busy == CYC - 10
    assert d.waits == [1, 1]


def test_no_contention_on_another_word_or_a_cycle_later() -> None:
    d = ram()
    d.unit_write(0x41, 7, 10_000)
    assert d.host_read(0x42, 10_000)[1] == 0  # another word: no BUSY
    assert d.host_read(0x41, 10_000 + CYC)[1] == 0  # a full cycle later
    assert d.waits == [0, 0]


def test_host_write_waits_for_the_unit_read() -> None:
    d = ram()
    d.unit_read(regmap.SP_SEQ, 5_000)
    assert d.host_write(regmap.SP_SEQ, 3, 5_001) == CYC - 1


def test_a_read_timestamped_before_a_write_sees_the_old_value() -> None:
    d = ram()
    d.host_write(0x22, 1, 1_000)
    d.host_write(0x22, 2, 50_000)  # processed first, but later in virtual time
    assert d.unit_read(0x22, 20_000) == (1, 0)
    assert d.unit_read(0x22, 60_000) == (2, 0)


def test_blocks_and_their_timing() -> None:
    d = ram()
    assert d.host_write_block(0x20, [1, 2, 3, 4, 5], 1_000, 100) == 0
    assert d.unit_read_block(0x20, 5, 2_000, 200) == ([1, 2, 3, 4, 5], 0)
    # A host read during the unit's block write sees the words written so far.
    d.unit_write_block(0x40, [9] * 16, 10_000, 700)
    values, busy = d.host_read_block(0x40, 16, 10_000 + 700 * 8 + 300, 1)
    assert values == [9] * 9 + [0] * 7
    assert busy == 0


def test_block_contention_delays_the_rest_of_the_block() -> None:
    d = ram()
    d.host_write(0x43, 5, 10_280)  # word 3 of the block below is due at 10_300
    busy = d.unit_write_block(0x40, [1] * 5, 10_000, 100)
    assert busy == 10_280 + CYC - 10_300
    assert d.waits == [0, 1]
    # The words after the wait moved by it: the last one is written at 10_400 + busy.
    assert d.host_read(0x44, 10_400 + busy - 1)[0] == 0
    assert d.host_read(0x44, 10_400 + busy + CYC)[0] == 1


def test_the_earlier_access_never_waits() -> None:
    d = ram()
    d.host_write(0x41, 5, 10_050)  # processed first, but 50 ns after the unit's read
    value, busy = d.unit_read(0x41, 10_000)
    assert busy == 0 and value == 0  # the unit was first: old value, no wait


def test_range_and_value_checks_on_the_host_port() -> None:
    d = ram()
    with pytest.raises(IndexError):
        d.host_read(regmap.UNIT_WINDOW_WORDS, 0)
    with pytest.raises(IndexError):
        d.host_write(-1, 0, 0)
    with pytest.raises(ValueError):
        d.host_write(0x20, 0x10000, 0)
    with pytest.raises(IndexError):
        d.host_read_block(250, 10, 0, 100)


def test_seqlock_reader_outcomes() -> None:
    d = ram()
    # Nothing new.
    assert read_seqlocked(d, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, 4, 0,
                          1_000, 100)[0] == SEQ_SAME
    # Writer mid-update: SEQ_BEGIN is new, SEQ still the old one the reader took.
    d.host_write(regmap.SP_SEQ_BEGIN, 5, 2_000)
    d.host_write(regmap.SP_FLAGS, 1, 2_100)
    assert read_seqlocked(d, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, 4, 0,
                          3_000, 100)[0] == SEQ_SAME
    # SEQ is new but not SEQ_BEGIN (the writer started again): torn.
    d.host_write(regmap.SP_SEQ, 5, 3_500)
    d.host_write(regmap.SP_SEQ_BEGIN, 6, 3_600)
    assert read_seqlocked(d, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, 4, 0,
                          4_000, 100)[0] == SEQ_TORN
    d.host_write(regmap.SP_SEQ, 6, 4_500)
    outcome, seq, data, busy, n = read_seqlocked(d, regmap.SP_SEQ, regmap.SP_SEQ_BEGIN,
                                                 regmap.SP_FLAGS, 4, 0, 5_000, 100)
    assert (outcome, seq, data[0], busy, n) == (SEQ_FRESH, 6, 1, 0, 6)


def test_a_torn_read_is_read_again_and_takes_the_finished_block() -> None:
    """A block the unit has not taken yet (SEQ 8) is being overwritten (SEQ 9): the writer's
    SEQ_BEGIN lands inside the reader's first attempt and its SEQ after that attempt's SEQ
    read (the phase-locked case: unit and gateway both at 2 kHz). The first attempt is
    torn, a retry reads the finished block; without retries it stays torn, and a writer
    that never finishes is torn on every attempt."""
    step = 700  # the unit's word read, ns

    def write_block(d: DPRAM, t: int, seq: int, end: bool = True) -> None:
        d.host_write(regmap.SP_SEQ_BEGIN, seq, t)
        for i, off in enumerate((regmap.SP_FLAGS, regmap.SP_THETA_DES, regmap.SP_PM_MBAR,
                                 regmap.SP_DP_MBAR)):
            d.host_write(off, 7 + i, t + 250 * (i + 1))
        if end:
            d.host_write(regmap.SP_SEQ, seq, t + 1_250)

    args = (regmap.SP_SEQ, regmap.SP_SEQ_BEGIN, regmap.SP_FLAGS, 4, 0, 10_000, step)
    for retries, want in ((0, SEQ_TORN), (2, SEQ_FRESH)):
        d = ram()
        write_block(d, 1_000, 8)  # the block the unit missed
        write_block(d, 10_500, 9)  # SEQ_BEGIN at 10.5 us, SEQ at 11.75 us
        outcome, seq, data, _busy, n = read_seqlocked(d, *args, retries=retries)
        assert outcome == want, retries
        assert n == 6 * (1 + (retries > 0))  # SEQ, 4 data words, SEQ_BEGIN per attempt
        if want == SEQ_FRESH:
            assert seq == 9 and data == [7, 8, 9, 10]
    d = ram()
    write_block(d, 1_000, 8)
    write_block(d, 10_500, 9, end=False)  # the writer stopped after its data
    outcome, _seq, _data, _busy, n = read_seqlocked(d, *args, retries=2)
    assert outcome == SEQ_TORN and n == 18  # three attempts, all torn
