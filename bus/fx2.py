"""The Cypress EZ-USB FX2 between the host's USB and the 16-bit parallel bus.

Modelled as the FX2 sees it (docs/protocol.md, "FX2 timing"):

* **Transfers and packets.** One core frame (:mod:`bus.frame`) is one bulk
  transfer. High-speed bulk packets carry at most 512 bytes; a packet shorter
  than 512 bytes ends a transfer, and a transfer whose length is a multiple of
  512 (or empty) is ended by a zero-length packet (ZLP). :func:`packetize` and
  :class:`TransferAssembler` are the two directions of that rule.
* **Microframes.** The host controller moves bulk packets only at 125 us
  microframes, at most ``packets_per_microframe`` per direction.
* **Endpoint FIFOs.** EP2 (OUT) and EP6 (IN) have ``fifo_buffers`` buffers of
  512 bytes. A host OUT packet finding no free EP2 buffer is NAKed (counted in
  ``out_naks``) and retried at the next microframe; nothing is lost. A reply
  that does not fit the free EP6 buffers is dropped (``in_overflows``).
* **The 8051.** Checking a frame, and building the reply, cost FX2 machine
  cycles (:class:`bus.params.Fx2Timing`); the parallel-bus transaction runs in
  between, timed by :class:`bus.parallel_bus.ParallelBus`. The CPU handles one
  transfer at a time; the reply's packets are ready when it is done and go to
  the host at the first microframe from then.

:class:`Fx2Channel` is the cable, the host controller and the endpoint FIFOs;
:class:`Fx2Gateway` is the FX2 firmware. A testbench calls
:meth:`Fx2Gateway.microframe` every 125 us of virtual time with the parallel
bus (or only those :meth:`Fx2Gateway.next_turn_ns` names; with
:meth:`Fx2Gateway.lazy_turns` not those that only hand the host a reply, which
:meth:`Fx2Channel.settle` does when someone looks); the host's
:class:`bus.link_emu.EmuLink` submits and collects transfers through the same
channel. No threads, no wall clock: the same calls give the same bytes at the
same virtual times.

The parallel-bus word cycles of one request are carried out during the
microframe call that starts them, stamped with their virtual times (which run
ahead of the call's ``t_ns`` by the FX2 check time); a DPRAM that honours each
access's ``t_ns`` sees them when they happen.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

from bus import params
from bus.endpoint import Endpoint
from bus.frame import CoreFraming
from bus.gateway import GatewayCore
from bus.parallel_bus import ParallelBus
from bus.params import Fx2Timing
from bus.stats import LinkStats

#: A fault hook sees each packet as it crosses the cable: ``(direction, packet,
#: t_ns)`` with direction ``"out"`` (host -> FX2) or ``"in"``; it returns the
#: packet to deliver (possibly altered) or None to lose it.
FaultHook = Callable[[str, bytes, int], bytes | None]

#: A transfer assembler gives up on a transfer this long without a short packet.
MAX_TRANSFER = 8 * params.HS_BULK_PACKET


def packetize(transfer: bytes, max_packet: int = params.HS_BULK_PACKET) -> list[bytes]:
    """The bulk packets of one transfer: full packets, then a short packet, or a
    zero-length packet when the length is a multiple of ``max_packet``."""
    if 0 < len(transfer) < max_packet:
        return [transfer]  # the usual case (every frame fits one packet): one short packet
    packets = [transfer[i:i + max_packet] for i in range(0, len(transfer), max_packet)]
    if len(transfer) % max_packet == 0:
        packets.append(b"")
    return packets


class TransferAssembler:
    """Joins bulk packets into transfers: a short (or zero-length) packet ends one."""

    __slots__ = ("max_packet", "_parts", "_n")

    def __init__(self, max_packet: int = params.HS_BULK_PACKET) -> None:
        self.max_packet = max_packet
        self._parts: list[bytes] = []
        self._n = 0

    def push(self, packet: bytes) -> bytes | None:
        """Add a packet; return the transfer it completes, if any. A run of full
        packets longer than :data:`MAX_TRANSFER` is handed on as one (oversized)
        transfer, for the decoder to reject."""
        if len(packet) > self.max_packet:
            raise ValueError(f"bulk packet of {len(packet)} B exceeds {self.max_packet}")
        if len(packet) < self.max_packet:
            if not self._parts:
                return packet
            self._parts.append(packet)
        else:
            self._parts.append(packet)
            self._n += len(packet)
            if self._n < MAX_TRANSFER:
                return None
        out = b"".join(self._parts)
        self._parts.clear()
        self._n = 0
        return out

    @property
    def pending(self) -> int:
        """Bytes of an unfinished transfer."""
        return self._n


@dataclass(slots=True)
class Fx2Stats:
    """Counters of the USB side; times in virtual ns."""

    microframes: int = 0
    out_packets: int = 0
    in_packets: int = 0
    out_zlps: int = 0
    in_zlps: int = 0
    out_naks: int = 0
    in_overflows: int = 0
    lost_packets: int = 0
    transfers_to_fx2: int = 0
    transfers_to_host: int = 0
    last_turnaround_ns: int = 0
    max_turnaround_ns: int = 0
    last_round_trip_ns: int = 0
    max_round_trip_ns: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Fx2Channel:
    """USB cable, host controller and the FX2's endpoint FIFOs (both ends' queues)."""

    def __init__(self, timing: Fx2Timing | None = None) -> None:
        self.timing = timing or Fx2Timing()
        self._stats = Fx2Stats()
        #: Whether the microframe at a time has passed for whoever looks now (None: every
        #: microframe runs as a turn). Given (:meth:`Fx2Gateway.lazy_turns`), a turn
        #: whose only work is handing the host a ready IN packet need not run: whoever
        #: looks next (:meth:`host_take`, :attr:`stats`, the next microframe, a fault
        #: hook being set) has it done first, at its microframe (:meth:`settle`).
        self.past: Callable[[int], bool] | None = None
        #: Virtual time of the newest microframe the gateway ran (a testbench runs only
        #: those with something to do: :meth:`Fx2Gateway.next_turn_ns`).
        self.now_ns = 0
        #: Virtual time of the first microframe (None before it): ``stats.microframes``
        #: counts every microframe from it, the idle ones nobody ran included.
        self.first_ns: int | None = None
        self._fault: FaultHook | None = None
        #: Called after the host queues a transfer (:meth:`host_submit`): a testbench
        #: that runs only the microframes with something to do schedules the next one.
        self.on_submit: Callable[[], None] | None = None
        self.host_out: deque[bytes] = deque()  # packets queued in the host controller
        self.host_in: deque[tuple[bytes, int]] = deque()  # IN transfers completed at the host
        self.ep_out: deque[tuple[bytes, int]] = deque()  # EP2: (packet, arrival t_ns)
        self.ep_in: deque[tuple[bytes, int, int]] = deque()  # EP6: (packet, ready, t_request)
        self._host_asm = TransferAssembler()

    @property
    def stats(self) -> Fx2Stats:
        """The USB counters, with every IN packet due by now moved (:meth:`settle`)."""
        self.settle()
        return self._stats

    @property
    def fault(self) -> FaultHook | None:
        return self._fault

    @fault.setter
    def fault(self, hook: FaultHook | None) -> None:
        """A new hook sees the packets from now on: those due before went without it
        (:meth:`settle`); with one, every IN microframe runs as a turn again (the hook
        sees each packet at its turn, in time order with the rest of the run)."""
        self.settle()
        self._fault = hook
        if hook is not None and self.ep_in and self.past is not None and self.on_submit:
            self.on_submit()  # a turn for the IN packet nobody scheduled

    def settle(self, before_ns: int | None = None) -> None:
        """Move the IN packets whose microframes have passed (:attr:`past`; or those
        before ``before_ns``) to the host, each at its microframe, as the turns nobody
        ran would have: the same packets at the same times, the same counters."""
        past, ep_in = self.past, self.ep_in
        if past is None:
            return
        mf = params.MICROFRAME_NS
        while ep_in:
            t = self.now_ns + max(1, -(-(ep_in[0][1] - self.now_ns) // mf)) * mf
            if (t >= before_ns) if before_ns is not None else not past(t):
                return
            self._tick(t)
            self._move_in(t)

    def _tick(self, t_ns: int) -> None:
        """The clock and the microframe count at the microframe at ``t_ns``."""
        self.now_ns = t_ns
        if self.first_ns is None:
            self.first_ns = t_ns
        self._stats.microframes = (t_ns - self.first_ns) // params.MICROFRAME_NS + 1

    def _cross(self, fault: FaultHook, direction: str, pkt: bytes, t_ns: int) -> bytes | None:
        """A packet through the fault hook: what arrives, or None (counted as lost)."""
        altered = fault(direction, pkt, t_ns)
        if altered is None:
            self._stats.lost_packets += 1
        return altered

    def _move_in(self, t_ns: int) -> None:
        """The IN half of the microframe at ``t_ns``: the ready EP6 packets, as many as
        a microframe moves, through the fault hook to the host."""
        ep_in, st, fault = self.ep_in, self._stats, self._fault
        budget = self.timing.packets_per_microframe
        while ep_in and budget and ep_in[0][1] <= t_ns:
            pkt, _ready, t_req = ep_in.popleft()
            budget -= 1
            if fault is not None:
                got = self._cross(fault, "in", pkt, t_ns)
                if got is None:
                    continue
                pkt = got
            st.in_packets += 1
            if not pkt:
                st.in_zlps += 1
            done = self._host_asm.push(pkt)
            if done is not None:
                self.host_in.append((done, t_ns))
                st.transfers_to_host += 1
                rt = t_ns - t_req
                st.last_round_trip_ns = rt
                if rt > st.max_round_trip_ns:
                    st.max_round_trip_ns = rt

    # --- host side ------------------------------------------------------------------------
    def host_submit(self, transfer: bytes) -> None:
        """Queue one OUT transfer (it moves at the next microframes)."""
        self.host_out.extend(packetize(transfer))
        if self.on_submit is not None:
            self.on_submit()

    def host_take(self) -> tuple[bytes, int] | None:
        """The oldest IN transfer the host has received, with its arrival time."""
        if self.ep_in:
            self.settle()
        return self.host_in.popleft() if self.host_in else None

    # --- FX2 side -------------------------------------------------------------------------
    def _take_out_transfer(self) -> tuple[bytes, int] | None:
        """Remove the first complete transfer from EP2: ``(bytes, t of its end)``."""
        ep = self.ep_out
        if ep and len(ep[0][0]) < params.HS_BULK_PACKET:
            return ep.popleft()  # the usual case: a transfer of one short packet
        full = self.timing.fifo_buffers
        for i, (pkt, _t) in enumerate(ep):
            if len(pkt) < params.HS_BULK_PACKET or i + 1 == full:
                parts = [ep.popleft() for _ in range(i + 1)]
                return b"".join(p for p, _ in parts), parts[-1][1]
        return None


class Fx2Gateway:
    """The FX2 firmware: takes OUT transfers, drives the parallel bus, answers IN."""

    def __init__(self, channel: Fx2Channel, core: GatewayCore | None = None) -> None:
        self.channel = channel
        self.endpoint = Endpoint(CoreFraming(), "robot")
        self.core = core or GatewayCore()
        self._busy_until = 0
        self.requests_served = 0

    @property
    def stats(self) -> LinkStats:
        return self.endpoint.stats

    @property
    def usb_stats(self) -> Fx2Stats:
        return self.channel.stats

    def microframe(self, t_ns: int, bus: ParallelBus) -> None:
        """One 125 us microframe at virtual time ``t_ns``: move IN and OUT packets,
        and let the CPU take the next complete OUT transfer."""
        ch = self.channel
        ep_in = ch.ep_in
        if ep_in and ch.past is not None:
            ch.settle(t_ns)  # the IN turns before this one nobody ran
        ch._tick(t_ns)
        if not ch.host_out and not ch.ep_out and (not ep_in or ep_in[0][1] > t_ns):
            # nothing due: no OUT packet to move or take, no IN packet ready yet (two
            # microframes in four at 2 kHz: those while a reply waits for the 8051)
            return
        if ep_in:
            ch._move_in(t_ns)
        st = ch._stats
        tm = ch.timing
        fault = ch._fault
        budget = tm.packets_per_microframe
        host_out = ch.host_out
        while host_out and budget:
            if len(ch.ep_out) >= tm.fifo_buffers:
                st.out_naks += 1
                break
            pkt = host_out.popleft()
            budget -= 1
            if fault is not None:
                got = ch._cross(fault, "out", pkt, t_ns)
                if got is None:
                    continue
                pkt = got
            st.out_packets += 1
            if not pkt:
                st.out_zlps += 1
            ch.ep_out.append((pkt, t_ns))
        if t_ns >= self._busy_until and ch.ep_out:
            taken = ch._take_out_transfer()
            if taken is not None:
                self._process(taken[0], taken[1], t_ns, bus)

    def next_turn_ns(self, t_ns: int) -> int | None:
        """After the microframe at ``t_ns``: the next microframe that has anything to
        do (move a packet, take a transfer) unless the host queues a transfer first,
        or None when none has (then the next is the first after
        :attr:`Fx2Channel.on_submit`). The microframes in between return at once
        (:meth:`microframe`'s first test): a testbench need not run them, and the
        spans of the robot core between two of them join (half the microframes at
        2 kHz; :class:`hil_tests.robot.EmulatedRobot`)."""
        ch = self.channel
        mf = params.MICROFRAME_NS
        if ch.host_out or ch.ep_out:
            return t_ns + mf
        if ch.ep_in and (ch.past is None or ch._fault is not None):
            # the first microframe at or after the reply is ready (with lazy_turns and no
            # fault hook, whoever looks next moves it: Fx2Channel.settle)
            return t_ns + max(1, -(-(ch.ep_in[0][1] - t_ns) // mf)) * mf
        return None

    def on_input(self, hook: Callable[[], None] | None) -> None:
        """Call ``hook()`` whenever the host queues a transfer (None: stop)."""
        self.channel.on_submit = hook

    def lazy_turns(self, past: Callable[[int], bool] | None) -> None:
        """Leave out the turns that only hand the host a ready IN packet: ``past(t)``
        says whether the microframe at ``t`` has passed for whoever looks now (the
        testbench: before the scheduler's instant, or at it with the gateway's turns
        there run), and :meth:`next_turn_ns` no longer names such turns
        (:meth:`Fx2Channel.settle`). None: every turn with work runs."""
        self.channel.settle()
        self.channel.past = past

    def poll(self, t_ns: int, bus: ParallelBus) -> int:
        """The gateway's turn (:class:`bus.gateway.Gateway`): one :meth:`microframe`;
        returns the requests it served."""
        served0 = self.requests_served
        self.microframe(t_ns, bus)
        return self.requests_served - served0

    def send_unit(self, transfer: bytes) -> None:
        """Put a raw IN transfer at the host as if it had just crossed the cable
        (conformance tests of the host's decoder)."""
        self.channel.settle()
        self.channel.host_in.append((transfer, self.channel.now_ns))

    def _process(self, transfer: bytes, t_request: int, t_ns: int, bus: ParallelBus) -> None:
        ch = self.channel
        tm = ch.timing
        st = ch._stats
        st.transfers_to_fx2 += 1
        t = t_ns + tm.frame_cost_ns(len(transfer))
        for frame in self.endpoint.feed_images(transfer, t):
            rtype, image, t = self.core.serve_image(frame.mtype, frame.image, frame.seq, bus, t,
                                                    self.endpoint)
            _seq, units = self.endpoint.encode_image(rtype, image)
            reply = units[0]
            t += tm.frame_cost_ns(len(reply))
            packets = packetize(reply)
            self.requests_served += 1
            if len(ch.ep_in) + len(packets) > tm.fifo_buffers:
                st.in_overflows += 1
                continue
            for p in packets:
                ch.ep_in.append((p, t, t_request))
        self._busy_until = t
        turnaround = t - t_ns
        st.last_turnaround_ns = turnaround
        if turnaround > st.max_turnaround_ns:
            st.max_turnaround_ns = turnaround


def budget_ns(timing: Fx2Timing | None = None,
              bus_timing: params.BusTiming | None = None) -> dict[str, int]:
    """Static per-period budget of the FX2 path (no contention, all units present):
    FX2 CPU time on the SETPOINTS and TELEMETRY frames, bus word cycles, and the
    worst microframe alignment; see docs/protocol.md."""
    from bus.frame import FRAME_BYTES
    from bus.messages import SPECS, MsgType

    timing = timing or Fx2Timing()
    bus_timing = bus_timing or params.BusTiming()
    # each block costs its words and the two seqlock words
    writes = sum(len(r) + 2 for r in SPECS[MsgType.SETPOINTS].regs)
    reads = sum(len(r) + 2 for r in SPECS[MsgType.TELEMETRY].regs)
    cpu = (timing.frame_cost_ns(FRAME_BYTES[MsgType.SETPOINTS])
           + timing.frame_cost_ns(FRAME_BYTES[MsgType.TELEMETRY]))
    bus_ns = (writes + reads) * bus_timing.cycle_ns
    turnaround = cpu + bus_ns
    # the reply waits for the next microframe boundary after it is ready
    round_trip = -(-turnaround // params.MICROFRAME_NS) * params.MICROFRAME_NS
    return {"fx2_cpu_ns": cpu, "bus_words": writes + reads, "bus_ns": bus_ns,
            "turnaround_ns": turnaround, "round_trip_ns": round_trip,
            "period_ns": bus_timing.period_ns,
            "margin_ns": bus_timing.period_ns - round_trip}
