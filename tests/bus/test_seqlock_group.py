"""The whole-request fast path (:class:`bus.parallel_bus.SeqlockGroup`, the
DPRAM chip's :class:`bus.dpram.HostGroup`) against the run-by-run
reference path: the same values, end times, bus counters and DPRAM state
(values, timestamps, contention counters), over randomised requests with the
unit side contending for the words (BUSY waits), writing telemetry during the
read (a pass that does not hold, then one that does) and leaving it half
written (torn after the retries), and with unpopulated windows."""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np
import pytest

from bus import regmap
from bus.dpram import DPRAM, HostGroup, WordBlocks
from bus.endpoint import Endpoint
from bus.frame import CoreFraming
from bus.gateway import _TM_READ_RUNS, GatewayCore
from bus.messages import (
    BS_TORN,
    SPECS,
    Config,
    Frame,
    IdentRequest,
    JointConfig,
    MsgType,
    Setpoints,
    setpoints,
)
from bus.parallel_bus import ParallelBus

_PERIOD = 500_000


class _LoggingDpram(DPRAM):
    """A DPRAM that logs the start of each host run (a subclass: no group)."""

    __slots__ = ("log",)

    def __init__(self) -> None:
        super().__init__()
        self.log: list[tuple[int, int, int]] = []

    def host_read_block(self, start: int, count: int, t_ns: int,
                        step_ns: int) -> tuple[list[int], int]:
        self.log.append((start, count, t_ns))
        return super().host_read_block(start, count, t_ns, step_ns)

    def host_write_block(self, start: int, values: Sequence[int], t_ns: int,
                         step_ns: int) -> int:
        self.log.append((start, len(values), t_ns))
        return super().host_write_block(start, values, t_ns, step_ns)


def _windows(populated: Sequence[int], cls: type[DPRAM] = DPRAM) -> list[DPRAM | None]:
    return [cls() if k in populated else None for k in range(regmap.N_UNITS)]


def _copy_into(dst: Sequence[DPRAM | None], src: Sequence[DPRAM | None]) -> None:
    for d, s in zip(dst, src, strict=True):
        if d is not None and s is not None:
            d.mem[:] = s.mem


def _host_times(drams: Sequence[DPRAM | None], request: object, t0: int,
                retries: int) -> list[tuple[int, int, int]]:
    """``(window, offset, t_ns)`` of each host word access the request would make
    (dry run on copies, contention ignored)."""
    scratch = [_LoggingDpram() if d is not None else None for d in drams]
    _copy_into(scratch, drams)
    bus = ParallelBus(scratch)
    assert bus.group is None
    _run(bus, GatewayCore(retries), request, t0)
    out = []
    for k, d in enumerate(scratch):
        if d is not None:
            for start, count, t in d.log:
                out += [(k, start + i, t + i * bus.timing.cycle_ns) for i in range(count)]
    return out


def _unit_ops(rng: random.Random, accesses: list[tuple[int, int, int]]) -> list[tuple]:
    """Unit-side accesses for one request, timed against the host's: reads and
    writes on words the host touches, just before the host does (BUSY), and
    telemetry blocks rewritten while the host reads them (SEQ_BEGIN, data and
    SEQ in order, or SEQ_BEGIN alone: torn)."""
    ops: list[tuple] = []
    cyc = DPRAM().cycle_ns
    for k, off, t in rng.sample(accesses, min(len(accesses), rng.randrange(0, 12))):
        t_u = t - rng.randrange(0, cyc + 40)
        if rng.random() < 0.5:
            ops.append(("r", k, off, 0, t_u))
        else:
            ops.append(("w", k, off, rng.randrange(0x10000), t_u))
    tm = [(k, t) for k, off, t in accesses if off == regmap.TM_SEQ]
    for k, t in rng.sample(tm, min(len(tm), rng.randrange(0, 4))):
        seq = rng.randrange(1, 0x10000)
        t_w = t + rng.randrange(-2_000, 6_000)  # during (or around) the host's pass
        ops.append(("w", k, regmap.TM_SEQ_BEGIN, seq, t_w))
        if rng.random() < 0.7:  # else left half written: torn until the next write
            for i in range(14):
                ops.append(("w", k, regmap.TM_ANGLE + i, rng.randrange(0x10000),
                            t_w + 120 * (i + 1)))
            ops.append(("w", k, regmap.TM_SEQ, seq, t_w + 120 * 15))
    rng.shuffle(ops)  # processing order need not be time order
    return ops


def _apply(drams: Sequence[DPRAM | None], ops: list[tuple]) -> None:
    for kind, k, off, value, t in ops:
        d = drams[k]
        if d is None:
            continue
        if kind == "r":
            d.unit_read(off, t)
        else:
            d.unit_write(off, value, t)


def _run(bus: ParallelBus, core: GatewayCore, request: object, t0: int) -> tuple:
    ep = Endpoint(CoreFraming(), "robot")
    seq = 0x1234
    return core.handle(Frame(seq, request, t0), bus, t0, ep)  # type: ignore[arg-type]


def _random_request(rng: random.Random) -> object:
    r = rng.random()
    if r < 0.75:
        return setpoints([(rng.randrange(0x10000), rng.randrange(-0x8000, 0x8000),
                           rng.randrange(-0x8000, 0x8000), rng.randrange(-0x8000, 0x8000))
                          for _ in range(6)], rng.randrange(0x10000))
    if r < 0.95:
        return Config(tuple(JointConfig(*(rng.randrange(-0x8000, 0x8000) for _ in range(8)))
                            for _ in range(6)))
    return IdentRequest()


def _assert_same_state(fast: Sequence[DPRAM | None], slow: Sequence[DPRAM | None]) -> None:
    for d_fast, d_slow in zip(fast, slow, strict=True):
        if d_fast is not None:
            assert d_slow is not None
            assert np.array_equal(d_fast.mem, d_slow.mem)


@pytest.mark.parametrize("populated", [tuple(range(7)), (0, 1, 2, 3, 5, 6), (1, 6), (0,)])
@pytest.mark.parametrize("retries", [1, 0, 2])
def test_gateway_requests_fast_path_equals_run_by_run(populated: tuple[int, ...],
                                                      retries: int) -> None:
    rng = random.Random(hash((populated, retries)) & 0xFFFF)
    fast, slow = _windows(populated), _windows(populated)
    bus_fast, bus_slow = ParallelBus(fast), ParallelBus(slow, group=False)
    assert isinstance(bus_fast.group, HostGroup) and bus_slow.group is None
    core_fast, core_slow = GatewayCore(retries), GatewayCore(retries)
    # the requests that write the windows run as one compiled call (serve_seqlocked) on
    # the group's DPRAMs, step by step on the others: the two compared below
    for mtype in (MsgType.SETPOINTS, MsgType.CONFIG):
        assert core_fast._request_args(bus_fast, mtype) is not None
        assert core_slow._request_args(bus_slow, mtype) is None
    torn = 0
    single_pass_reads = 0  # the words read if no pass were ever repeated
    for n in range(150):
        t0 = n * _PERIOD + rng.randrange(100_000)
        request = _random_request(rng)
        ops = _unit_ops(rng, _host_times(fast, request, t0, retries))
        _apply(fast, ops)
        _apply(slow, ops)
        got = _run(bus_fast, core_fast, request, t0)
        want = _run(bus_slow, core_slow, request, t0)
        assert got == want
        assert bus_fast.stats == bus_slow.stats
        assert core_fast.torn_reads == core_slow.torn_reads
        _assert_same_state(fast, slow)
        single_pass_reads += 6 * 16 + 10 if got[0] == MsgType.TELEMETRY else 7 * 5
        if got[0] == MsgType.TELEMETRY:
            heads = [got[1][s] for s, _, _ in SPECS[MsgType.TELEMETRY].image_slices]
            torn += sum(1 for h in heads if h >> 8 & BS_TORN)
    if len(populated) == 7:  # the randomised unit side did contend and tear
        assert bus_fast.stats.busy_waits > 50
        assert torn > 0 and core_fast.torn_reads == torn
        if retries:  # some passes did not hold and were read again
            assert bus_fast.stats.word_reads > single_pass_reads


@pytest.mark.parametrize("seed", range(4))
def test_write_and_read_seqlocked_fast_path_equals_run_by_run(seed: int) -> None:
    """The bus methods on their own, with plans the gateway does not use: data
    not adjacent to SEQ_BEGIN (three runs), blocks of any width, fewer units."""
    rng = random.Random(seed)
    populated = rng.sample(range(7), rng.randrange(1, 8))
    fast, slow = _windows(populated), _windows(populated)
    bus_fast, bus_slow = ParallelBus(fast), ParallelBus(slow, group=False)
    assert bus_fast.group is not None
    runs = tuple(((0x4F, 1), (0x41, rng.randrange(0, 9)), (0x60, rng.randrange(1, 5)),
                  (0x40, 1)) for _ in range(rng.randrange(1, 8)))
    for n in range(100):
        t0 = n * 50_000
        n_units = rng.randrange(0, 8)
        blocks = [[rng.randrange(-0x8000, 0x10000) for _ in range(rng.randrange(0, 6))]
                  for _ in range(n_units)]
        seq_begin, data, seq_end = rng.choice([(0x10, 0x11, 0x1F), (0x10, 0x13, 0x1F),
                                               (0x20, 0x21, 0x2F)])
        accesses = [(k, off, t0 + rng.randrange(0, 30_000)) for k in populated
                    for off in (seq_begin, data, seq_end, 0x40, 0x41, 0x4F, 0x60)]
        ops = _unit_ops(rng, accesses)
        _apply(fast, ops)
        _apply(slow, ops)
        seq = rng.randrange(0x20000)
        if rng.random() < 0.5:
            wrote = bus_fast.write_seqlocked(blocks, seq, seq_begin, data, seq_end, t0)
            assert wrote == bus_slow.write_seqlocked(blocks, seq, seq_begin, data, seq_end, t0)
            t = wrote[1]
            got: object = bus_fast.read_seqlocked(runs, 1, t)
            want: object = bus_slow.read_seqlocked(runs, 1, t)
        elif rng.random() < 0.5:
            retries = rng.randrange(3)
            got = bus_fast.exchange_seqlocked(blocks, seq, seq_begin, data, seq_end, runs,
                                              retries, t0)
            want = bus_slow.exchange_seqlocked(blocks, seq, seq_begin, data, seq_end, runs,
                                               retries, t0)
        else:  # the array form (the gateway's) on both paths, as lists; the fast one
            # given the words in one array (WordBlocks, as the gateway gives them)
            retries = rng.randrange(3)
            flat = WordBlocks(np.array([v for b in blocks for v in b], np.int64),
                              np.array([len(b) for b in blocks], np.int64))
            assert [list(b) for b in flat] == blocks and len(flat) == len(blocks)
            got = _as_lists(bus_fast.exchange_seqlocked_array(
                flat, seq, seq_begin, data, seq_end, runs, retries, t0), runs)
            want = _as_lists(bus_slow.exchange_seqlocked_array(
                blocks, seq, seq_begin, data, seq_end, runs, retries, t0), runs)
            if n % 7 == 0:  # and the same as the list form would have said
                assert got[1] == [None if k not in populated else got[1][k]
                                  for k in range(len(runs))]
        assert got == want
        assert bus_fast.stats == bus_slow.stats
        _assert_same_state(fast, slow)


def _as_lists(result: tuple, runs: tuple) -> tuple:
    """``exchange_seqlocked_array``'s result in ``exchange_seqlocked``'s form."""
    oks, out, answered, t = result
    passes = [out[u, :sum(c for _, c in r)].tolist() if answered[u] else None
              for u, r in enumerate(runs)]
    return [bool(v) for v in oks], passes, t


def test_the_group_is_offered_only_over_plain_dprams() -> None:
    assert ParallelBus(_windows(range(7))).group is not None
    assert ParallelBus(_windows(range(7)), group=False).group is None
    mixed = _windows(range(6))[:6] + [_LoggingDpram()]
    assert ParallelBus(mixed).group is None
    assert DPRAM.host_group([None] * 7) is None


def test_the_fast_path_checks_its_offsets() -> None:
    bus = ParallelBus(_windows(range(7)))
    with pytest.raises(IndexError):
        bus.read_seqlocked((((0x4F, 1), (250, 10)),), 1, 0)
    with pytest.raises(IndexError):
        bus.write_seqlocked([[1, 2, 3]], 1, 0x10, 0xFE, 0x1F, 0)
    assert bus.stats.word_reads == bus.stats.word_writes == 0


def test_gateway_fast_path_matches_on_the_standard_plan() -> None:
    """A plain request on idle units: one call, the expected words and times."""
    bus = ParallelBus(_windows(range(7)))
    sp: Setpoints = setpoints([(1, -2, 3, 4)] * 6, 5)
    oks, passes, t = bus.exchange_seqlocked((*sp.units, sp.sensor), 9, regmap.SP_SEQ_BEGIN,
                                            regmap.SP_FLAGS, regmap.SP_SEQ, _TM_READ_RUNS, 1, 0)
    assert oks == [True] * 7
    assert [len(p) for p in passes if p is not None] == [16] * 6 + [12]
    words = 6 * (6 + 16) + (3 + 12)
    assert t == words * bus.timing.cycle_ns
    assert bus.stats.word_writes == 6 * 6 + 3 and bus.stats.word_reads == 6 * 16 + 12


@pytest.mark.parametrize("group", [True, False])
def test_more_blocks_than_windows_is_an_error_on_both_paths(group: bool) -> None:
    bus = ParallelBus(_windows(range(7)), group=group)
    with pytest.raises(ValueError, match="windows"):
        bus.write_seqlocked([[1]] * 8, 1, 0x10, 0x11, 0x1F, 0)
    with pytest.raises(ValueError, match="windows"):
        bus.read_seqlocked(_TM_READ_RUNS * 2, 1, 0)
