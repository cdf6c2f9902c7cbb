"""A stand-in for the units behind the parallel bus, for tests, benches and the
conformance suite on ``emu://`` (bus/ never imports the firmware).

:class:`FakeDpram` is a dual-ported RAM of 256 words with the host-side
:class:`bus.parallel_bus.WordPort` methods and a simple BUSY model: a unit-side
access holds its word for ``unit_cycle_ns``; a host cycle to that word inside
that time waits until it ends. :class:`FakeJointUnit` and :class:`FakeSensorUnit`
run a trivial "ISR" that follows the seqlock rules of :mod:`bus.regmap` (reader
and writer) and reports telemetry derived from the setpoints, so that every
value the host sends is visible in what it gets back.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from bus import regmap
from bus.messages import JOINT_TM_REGS, SENSOR_TM_REGS, SP_REGS
from bus.parallel_bus import ParallelBus
from bus.params import BusTiming

FW_VERSION = 0x0001


class FakeDpram:
    """256 words; host side by :class:`WordPort`, unit side by :meth:`unit_read` /
    :meth:`unit_write`."""

    def __init__(self, unit_cycle_ns: int = 120) -> None:
        self.words = [0] * regmap.UNIT_WINDOW_WORDS
        self.unit_cycle_ns = unit_cycle_ns
        self._held: dict[int, int] = {}  # offset -> t_ns the unit side releases it
        self.host_reads = 0
        self.host_writes = 0

    def _busy(self, offset: int, t_ns: int) -> int:
        until = self._held.get(offset)
        if until is None:
            return 0
        if t_ns >= until:
            del self._held[offset]
            return 0
        return until - t_ns

    # host side (WordPort)
    def host_read(self, offset: int, t_ns: int) -> tuple[int, int]:
        self.host_reads += 1
        return self.words[offset], (self._busy(offset, t_ns) if self._held else 0)

    def host_write(self, offset: int, value: int, t_ns: int) -> int:
        self.host_writes += 1
        busy = self._busy(offset, t_ns) if self._held else 0
        self.words[offset] = value & 0xFFFF
        return busy

    # unit side
    def unit_read(self, offset: int) -> int:
        return self.words[offset]

    def unit_write(self, offset: int, value: int, t_ns: int | None = None) -> None:
        """Write from the unit's side; with ``t_ns`` the word is held (BUSY) for
        ``unit_cycle_ns`` from then."""
        self.words[offset] = value & 0xFFFF
        if t_ns is not None:
            self._held[offset] = t_ns + self.unit_cycle_ns


class FakeBlockDpram(FakeDpram):
    """:class:`FakeDpram` with the optional block fast path of
    :class:`bus.parallel_bus.BlockWordPort` (same results as word by word)."""

    def host_read_block(self, offset: int, count: int, t_ns: int,
                        cycle_ns: int) -> tuple[list[int], int]:
        self.host_reads += count
        if not self._held:
            return self.words[offset:offset + count], 0
        busy_total = 0
        t = t_ns
        for off in range(offset, offset + count):
            b = self._busy(off, t)
            busy_total += b
            t += cycle_ns + b
        return self.words[offset:offset + count], busy_total

    def host_write_block(self, offset: int, values: Sequence[int], t_ns: int,
                         cycle_ns: int) -> int:
        self.host_writes += len(values)
        busy_total = 0
        if self._held:
            t = t_ns
            for off in range(offset, offset + len(values)):
                b = self._busy(off, t)
                busy_total += b
                t += cycle_ns + b
        self.words[offset:offset + len(values)] = values
        return busy_total


class _FakeUnit:
    kind = 0

    def __init__(self, unit: int, dpram: FakeDpram) -> None:
        self.unit = unit
        self.dpram = dpram
        self.tick = 0
        self.tm_seq = 0
        #: Stop updating telemetry (a hung unit): the gateway then reports it stale.
        self.frozen = False
        w = dpram.words
        w[regmap.ID_MAGIC] = regmap.MAGIC_VALUE
        w[regmap.ID_KIND] = self.kind
        w[regmap.ID_UNIT] = unit
        w[regmap.ID_REGMAP_VERSION] = regmap.REGMAP_VERSION
        w[regmap.ID_FW_VERSION] = FW_VERSION

    def _write_telemetry(self, regs: Sequence[int], values: Sequence[int],
                         t_ns: int | None) -> None:
        d = self.dpram
        self.tm_seq = (self.tm_seq + 1) & 0xFFFF or 1
        d.unit_write(regmap.TM_SEQ_BEGIN, self.tm_seq, t_ns)
        for r, v in zip(regs, values, strict=True):
            d.unit_write(r, v)
        d.unit_write(regmap.TM_SEQ, self.tm_seq, t_ns)

    def begin_torn_write(self) -> None:
        """Leave the telemetry block half written (SEQ_BEGIN new, SEQ old), as a
        unit interrupted mid-write would; the next :meth:`isr` completes it."""
        self.dpram.unit_write(regmap.TM_SEQ_BEGIN, (self.tm_seq + 1) & 0xFFFF or 1)


class FakeJointUnit(_FakeUnit):
    """A joint unit that tracks its setpoint perfectly (angle = theta_des)."""

    kind = regmap.KIND_JOINT

    def __init__(self, unit: int, dpram: FakeDpram) -> None:
        super().__init__(unit, dpram)
        self.sp_seq_accepted = 0
        self.setpoint: tuple[int, ...] = (0, 0, 0, 0)
        self.stale = 0

    def isr(self, t_ns: int | None = None) -> None:
        """One 500 us interrupt: take a fresh setpoint (seqlock reader), write
        telemetry (seqlock writer)."""
        if self.frozen:
            return
        d = self.dpram
        seq = d.unit_read(regmap.SP_SEQ)
        block = tuple(d.unit_read(r) for r in SP_REGS)
        if seq == d.unit_read(regmap.SP_SEQ_BEGIN) and seq != self.sp_seq_accepted:
            self.sp_seq_accepted = seq
            self.setpoint = block
            self.stale = 0
        else:
            self.stale = min(self.stale + 1, 0xFFFF)
        self.tick = (self.tick + 1) & 0xFFFF
        flags, theta, pm, dp = (regmap.to_int16(v) if i else v
                                for i, v in enumerate(self.setpoint))
        p1 = max(0, min(3500, pm + dp))
        p2 = max(0, min(3500, pm - dp))
        status = (regmap.ST_ENABLED if flags & regmap.SPF_ENABLE else 0) | (
            regmap.ST_STALE if self.stale else 0)
        values = (theta, 1000 + p1 // 2, 1000 + p2 // 2, p1, p2, p1, p2, 0, status,
                  4000 + self.unit, self.stale, 0, self.sp_seq_accepted, self.tick)
        self._write_telemetry(JOINT_TM_REGS, values, t_ns)


class FakeSensorUnit(_FakeUnit):
    """The sensor unit: a deterministic ground force (and its share on each foot) and body
    angle from its tick."""

    kind = regmap.KIND_SENSOR

    def isr(self, t_ns: int | None = None) -> None:
        if self.frozen:
            return
        self.tick = (self.tick + 1) & 0xFFFF
        k = self.tick
        left = 1900 + k % 5  # the feet's share of the 2900 (word map 1.1)
        values = (2900 + k % 7, -(k % 11), 150 + k % 13, -(k % 17), regmap.ST_ENABLED, 3000,
                  0, k, left, 2900 + k % 7 - left)
        self._write_telemetry(SENSOR_TM_REGS, values, t_ns)


class FakeRobot:
    """Fake units on a :class:`ParallelBus`: ``units[k]`` is None when window ``k``
    is unpopulated."""

    def __init__(self, populated: Iterable[int] = range(regmap.N_UNITS), *,
                 block_ports: bool = True, timing: BusTiming | None = None,
                 unit_cycle_ns: int = 120) -> None:
        cls = FakeBlockDpram if block_ports else FakeDpram
        self.units: list[FakeJointUnit | FakeSensorUnit | None] = [None] * regmap.N_UNITS
        for k in populated:
            d = cls(unit_cycle_ns)
            self.units[k] = (FakeSensorUnit(k, d) if k == regmap.SENSOR_UNIT_INDEX
                             else FakeJointUnit(k, d))
        self.bus = ParallelBus({k: u.dpram for k, u in enumerate(self.units) if u is not None},
                               timing)

    def isr_all(self, t_ns: int | None = None) -> None:
        """Run every unit's ISR (the same instant; ``t_ns`` marks BUSY words)."""
        for u in self.units:
            if u is not None:
                u.isr(t_ns)
