"""The FX2 model: packets, ZLPs, microframes, FIFO NAKs, the turnaround timing."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from bus import fx2, golden, params
from bus.fake_dpram import FakeRobot
from bus.frame import FRAME_BYTES
from bus.link import open_link
from bus.link_emu import EmuLink
from bus.messages import MsgType, Telemetry, setpoints
from bus.params import Fx2Timing

MF = params.MICROFRAME_NS


def test_packetize_short_packet_and_zlp() -> None:
    assert fx2.packetize(b"x" * 70) == [b"x" * 70]
    assert fx2.packetize(b"x" * 512) == [b"x" * 512, b""]
    assert fx2.packetize(b"x" * 700) == [b"x" * 512, b"x" * 188]
    assert fx2.packetize(b"x" * 1024) == [b"x" * 512, b"x" * 512, b""]
    assert fx2.packetize(b"") == [b""]


def test_assembler_ends_a_transfer_at_a_short_packet() -> None:
    asm = fx2.TransferAssembler()
    assert asm.push(b"a" * 512) is None and asm.pending == 512
    assert asm.push(b"b" * 10) == b"a" * 512 + b"b" * 10
    assert asm.push(b"a" * 512) is None
    assert asm.push(b"") == b"a" * 512
    assert asm.push(b"") == b""
    for _ in range(7):
        assert asm.push(b"c" * 512) is None
    assert asm.push(b"c" * 512) == b"c" * fx2.MAX_TRANSFER  # given up on: handed on
    with pytest.raises(ValueError):
        asm.push(b"x" * 513)


_made: list[EmuLink] = []


def _emu(timing: Fx2Timing | None = None) -> tuple[EmuLink, FakeRobot]:
    link = EmuLink(timing=timing)
    _made.append(link)
    return link, FakeRobot()


@pytest.fixture(autouse=True)
def _close_links() -> Iterator[None]:
    yield
    while _made:
        _made.pop().close()


def test_reply_timing_follows_the_microframes() -> None:
    link, robot = _emu()
    sp = setpoints([(1, 0, 2000, 0)] * 6)
    link.send(sp)
    assert link.recv() is None  # nothing moves until a microframe
    link.gateway.microframe(MF, robot.bus)  # OUT packet in; the 8051 starts at once
    st = link.channel.stats
    budget = fx2.budget_ns()
    assert st.last_turnaround_ns == budget["turnaround_ns"]
    assert st.last_turnaround_ns == (
        Fx2Timing().frame_cost_ns(FRAME_BYTES[MsgType.SETPOINTS])
        + Fx2Timing().frame_cost_ns(FRAME_BYTES[MsgType.TELEMETRY])
        + robot.bus.stats.last_transaction_ns)
    t = MF
    while link.recv() is None:
        assert t < 10 * MF, "no reply"
        t += MF
        link.gateway.microframe(t, robot.bus)
    assert t - MF == budget["round_trip_ns"] == st.last_round_trip_ns
    assert budget["margin_ns"] > 0


def test_out_fifo_full_is_nak_and_nothing_is_lost() -> None:
    link, robot = _emu(Fx2Timing(fifo_buffers=2))
    for k in range(6):
        link.send(setpoints([(1, k, 2000, 0)] * 6))
    t = 0
    for _ in range(40):
        t += MF
        link.gateway.microframe(t, robot.bus)
    frames = link.recv_all()
    assert [f.msg.ack for f in frames] == [1, 2, 3, 4, 5, 6]  # type: ignore[union-attr]
    st = link.channel.stats
    assert st.out_naks > 0 and st.lost_packets == 0
    assert link.gateway.stats.sequence_gaps == 0


def test_fault_hook_corrupts_and_loses_packets() -> None:
    link, robot = _emu()

    def hook(direction: str, packet: bytes, t_ns: int) -> bytes | None:
        if direction == "out" and t_ns == 5 * MF:  # the second request
            return packet[:5] + bytes([packet[5] ^ 1]) + packet[6:]
        if direction == "in" and 10 * MF <= t_ns < 14 * MF:
            return None
        return packet

    link.channel.fault = hook
    t = 0
    for k in range(8):
        link.send(setpoints([(1, k, 2000, 0)] * 6))
        for _ in range(4):
            t += MF
            link.gateway.microframe(t, robot.bus)
    acks = [f.msg.ack for f in link.recv_all()]  # type: ignore[union-attr]
    assert link.gateway.stats.crc_errors == 1
    assert 2 not in acks  # corrupted on the way out: dropped by the FX2, never applied
    assert link.channel.stats.lost_packets >= 1
    assert link.stats.sequence_gaps >= 1  # the host saw a reply missing


def test_in_fifo_overflow_drops_the_reply() -> None:
    link, robot = _emu(Fx2Timing(fifo_buffers=2, packets_per_microframe=1))
    link.channel.ep_in.extend([(b"", 10**12, 0)] * 2)  # a host that stopped reading IN
    link.send(setpoints([(1, 0, 2000, 0)] * 6))
    link.gateway.microframe(MF, robot.bus)
    assert link.channel.stats.in_overflows == 1
    link.close()


def test_same_calls_same_bytes_and_times() -> None:
    runs = []
    for _ in range(2):
        link, robot = _emu()
        out = []
        t = 0
        for k in range(20):
            if k % 4 == 0:
                link.send(setpoints([(1, k, 2000, k)] * 6))
            t += MF
            link.gateway.microframe(t, robot.bus)
            if t % 500_000 == 250_000:
                robot.isr_all(t)
            out += [(f.t_ns, f.msg) for f in link.recv_all()]
        runs.append(out)
        link.close()
    assert runs[0] == runs[1] and len(runs[0]) == 5


def test_open_link_emu_and_its_gateway() -> None:
    with open_link("emu://fx2?buffers=2") as link:
        assert isinstance(link, EmuLink)
        assert link.channel.timing.fifo_buffers == 2
        robot = FakeRobot()
        t = 0

        def step() -> None:
            nonlocal t
            t += MF
            link.gateway.microframe(t, robot.bus)

        link.attach_driver(step)
        reply = link.exchange(golden.SETPOINTS, timeout_s=0.01)
        assert isinstance(reply.msg, Telemetry)
        assert reply.t_ns == MF + fx2.budget_ns()["round_trip_ns"]


# --- lazy turns: the IN microframe nobody runs, done by whoever looks next ---------------------
class _Clock:
    """``past(t)`` for the lazy turns: microframes up to ``now`` have passed."""

    def __init__(self) -> None:
        self.now = 0

    def past(self, t: int) -> bool:
        return t <= self.now


def _served_once(lazy: bool) -> tuple[EmuLink, FakeRobot, _Clock, int | None]:
    """One request through the FX2 at the first microframe; the next turn it names."""
    link, robot = _emu()
    clock = _Clock()
    if lazy:
        link.gateway.lazy_turns(clock.past)
    link.send(setpoints([(1, 0, 2000, 0)] * 6))
    link.gateway.microframe(MF, robot.bus)
    clock.now = MF
    return link, robot, clock, link.gateway.next_turn_ns(MF)


def test_a_lazy_reply_reaches_the_host_at_its_microframe_when_it_looks() -> None:
    """With lazy turns the IN microframe is not named; a look once it has passed takes
    the reply stamped at that microframe, with the counters of the turn that ran."""
    eager, eager_robot, _, t_in = _served_once(lazy=False)
    assert t_in is not None and t_in > MF
    assert eager.channel.host_take() is None  # not before its microframe
    eager.gateway.microframe(t_in, eager_robot.bus)
    want = eager.channel.host_take()
    assert want is not None and want[1] == t_in
    link, _robot, clock, t_next = _served_once(lazy=True)
    assert t_next is None  # nothing for a turn to do but hand the host the reply
    clock.now = t_in - 1
    assert link.channel.host_take() is None  # its microframe has not passed
    assert link.channel.stats.transfers_to_host == 0
    clock.now = t_in
    assert link.channel.stats.as_dict() == eager.channel.stats.as_dict()  # settled
    assert link.channel.now_ns == t_in
    assert link.channel.host_take() == want


def test_a_microframe_settles_the_lazy_in_turns_before_it() -> None:
    """The next OUT turn first hands over what the lazy IN turns before it would have:
    the reply keeps its own microframe's stamp."""
    _eager, _, _, t_in = _served_once(lazy=False)
    link, robot, clock, t_next = _served_once(lazy=True)
    assert t_next is None and t_in is not None
    link.send(setpoints([(1, 1, 2000, 0)] * 6))
    t_out = t_in + 4 * MF
    clock.now = t_out - 1  # nobody looked since; the IN microframe passed long ago
    link.gateway.microframe(t_out, robot.bus)
    assert [t for _, t in link.channel.host_in] == [t_in]


def test_a_fault_hook_set_while_a_lazy_reply_waits_sees_it_at_its_turn() -> None:
    """A hook set before a lazy reply's microframe sees the packet there: the setter asks
    for a turn (``on_submit``), and with a hook the IN turns are named again."""
    link, robot, clock, _ = _served_once(lazy=True)
    asked: list[int] = []
    link.channel.on_submit = lambda: asked.append(clock.now)
    seen: list[tuple[str, int]] = []

    def hook(direction: str, packet: bytes, t_ns: int) -> bytes | None:
        seen.append((direction, t_ns))
        return None  # lost

    link.channel.fault = hook
    assert asked == [MF]
    t_in = link.gateway.next_turn_ns(MF)
    assert t_in is not None and t_in > MF
    link.gateway.microframe(t_in, robot.bus)
    clock.now = t_in
    assert seen == [("in", t_in)]
    assert link.channel.host_take() is None and link.channel.stats.lost_packets == 1
