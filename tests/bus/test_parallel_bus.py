"""The 16-bit parallel bus: decode, bus errors, busy waits, the block fast path,
period accounting."""

from __future__ import annotations

import pytest

from bus import params, regmap
from bus.fake_dpram import FakeBlockDpram, FakeDpram
from bus.parallel_bus import BlockWordPort, ParallelBus, WordPort
from bus.params import BusTiming
from lucy_hil.errors import ParameterError


class RecordingPort:
    """A word port that logs every cycle and makes word 0x30 busy for 40 ns."""

    def __init__(self) -> None:
        self.words = [0] * regmap.UNIT_WINDOW_WORDS
        self.log: list[tuple[str, int, int, int]] = []

    def host_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        self.log.append(("r", offset, self.words[offset], t_ns))
        return self.words[offset], 40 if offset == 0x30 else 0

    def host_write(self, offset: int, value: int, t_ns: int) -> int:
        self.log.append(("w", offset, value, t_ns))
        self.words[offset] = value
        return 40 if offset == 0x30 else 0


def test_ports_are_duck_typed() -> None:
    assert isinstance(RecordingPort(), WordPort)
    assert not isinstance(RecordingPort(), BlockWordPort)
    assert isinstance(FakeBlockDpram(), BlockWordPort)
    with pytest.raises(ParameterError, match="word port"):
        ParallelBus({0: object()})  # type: ignore[dict-item]
    with pytest.raises(ParameterError, match="unit index"):
        ParallelBus({9: FakeDpram()})


def test_address_decode_and_cycle_times() -> None:
    p3 = RecordingPort()
    bus = ParallelBus({3: p3}, BusTiming(cycle_ns=200))
    t = bus.write(3 * regmap.UNIT_WINDOW_WORDS + 0x21, 0x1234, 1000)
    assert t == 1200
    value, t2 = bus.read(3 * regmap.UNIT_WINDOW_WORDS + 0x21, t)
    assert value == 0x1234 and t2 == 1400
    assert p3.log == [("w", 0x21, 0x1234, 1000), ("r", 0x21, 0x1234, 1200)]
    assert ParallelBus.decode(3 * 256 + 0x4F) == (3, 0x4F)


def test_unpopulated_address_is_a_bus_error() -> None:
    bus = ParallelBus({0: FakeDpram()}, BusTiming(cycle_ns=250, error_ns=900))
    value, t = bus.read(5 * regmap.UNIT_WINDOW_WORDS, 0)
    assert value == params.BUS_FLOAT_WORD and t == 900
    assert bus.write(6 * regmap.UNIT_WINDOW_WORDS + 1, 7, t) == 1800
    assert bus.read(7 * regmap.UNIT_WINDOW_WORDS, 0)[0] == params.BUS_FLOAT_WORD  # no window 7
    words, t = bus.read_words(4, 0x41, 14, 0)
    assert words is None and t == 900  # the master stops at the first error
    ok, _ = bus.write_words(4, 0x21, [1, 2], 0)
    assert not ok
    assert bus.stats.bus_errors == 5
    assert bus.stats.word_reads == bus.stats.word_writes == 0


def test_busy_waits_stretch_the_cycle_and_accumulate() -> None:
    port = RecordingPort()
    bus = ParallelBus({0: port}, BusTiming(cycle_ns=100))
    ok, t = bus.write_words(0, 0x2E, [1, 2, 3], 0)  # 0x2E, 0x2F, 0x30 (busy)
    assert ok and t == 340
    _, t = bus.read_words(0, 0x2F, 3, t)  # 0x2F, 0x30 (busy), 0x31
    assert [e[3] for e in port.log[3:]] == [340, 440, 580]
    assert t == 680
    assert bus.stats.busy_waits == 2 and bus.stats.busy_wait_ns == 80


def test_block_fast_path_equals_word_by_word() -> None:
    """A BlockWordPort must give exactly what the word loop gives, contention included."""
    results = []
    for cls in (FakeDpram, FakeBlockDpram):
        d = cls(unit_cycle_ns=300)
        for k in range(0x40, 0x50):
            d.unit_write(k, 0x100 + k)
        d.unit_write(0x45, 0x145, t_ns=1000)  # held until 1300
        d.unit_write(0x48, 0x148, t_ns=1500)  # held until 1800
        bus = ParallelBus({0: d}, BusTiming(cycle_ns=250))
        words, t = bus.read_words(0, 0x41, 14, 0)
        _, t2 = bus.write_words(0, 0x44, [9] * 6, 1100)
        results.append((words, t, t2, bus.stats.busy_wait_ns, d.words[0x44:0x4A]))
    assert results[0] == results[1]
    assert results[0][3] > 0


def test_transactions_and_margin() -> None:
    bus = ParallelBus({0: FakeDpram()}, BusTiming(cycle_ns=250, period_ns=500_000))
    bus.begin(10_000)
    _, t = bus.read_words(0, 0x40, 16, 10_000)
    assert bus.end(t) == 4000
    bus.begin(20_000)
    assert bus.end(20_000 + 1000) == 1000
    assert bus.stats.transactions == 2 and bus.stats.max_transaction_ns == 4000
    assert bus.margin_ns == 496_000
    with pytest.raises(RuntimeError):
        bus.end(0)
    with pytest.raises(ValueError, match="window"):
        bus.read_words(0, 250, 10, 0)
