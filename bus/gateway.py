"""Robot side: what a gateway does with a request, whatever link it came by.

:class:`GatewayCore` turns one accepted request into parallel-bus word cycles
and a reply: SETPOINTS blocks (the sensor unit's: SP_FLAGS only) and CONFIG
blocks are written into each unit's DPRAM as seqlock writers do
(``*_SEQ_BEGIN``, data, ``*_SEQ`` last, all with the request's sequence
number, which the unit echoes in ``TM_SEQ_ECHO``), then every unit's
telemetry block is read as seqlock readers do (``TM_SEQ``, data,
``TM_SEQ_BEGIN``; retried once when they differ). IDENT_REQUEST reads the
identity blocks. The FX2 gateway (:mod:`bus.fx2`) and the serial and CAN
gateways below share it, so everything behind a gateway is the same.

Reply block status per unit (``BS_*``): PRESENT when the window answers;
FRESH when ``TM_SEQ`` moved since the previous read (else the unit did not
write: stale); TORN when the seqlock never held (the last good copy is sent);
BUS_ERROR; WRITTEN when this request's block reached the unit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numba as nb
import numpy as np
from numba.experimental import structref
from numpy.typing import NDArray

from bus import params, regmap
from bus.dpram import HostGroup, WordBlocks, host_exchange_seqlocked
from bus.endpoint import Endpoint, Framing
from bus.messages import (
    BS_BUS_ERROR,
    BS_FRESH,
    BS_PRESENT,
    BS_TORN,
    BS_WRITTEN,
    CFG_REGS,
    GW_BUS_ERROR,
    GW_RX_ERROR,
    GW_SEQ_GAP,
    ID_REGS,
    JOINT_TM_REGS,
    SENSOR_TM_REGS,
    SP_REGS,
    SPECS,
    Frame,
    MsgType,
    spec_of,
)
from bus.parallel_bus import ParallelBus
from bus.ports import BytePort, FramePort
from lucy_hil.argpack import ArgPackType, define

if TYPE_CHECKING:  # python-can is imported only by the CAN link and gateway
    import can


def _runs(regs: Sequence[int]) -> tuple[tuple[int, int], ...]:
    """Contiguous ``(offset, count)`` runs of a register list (in order)."""
    runs: list[list[int]] = []
    for r in regs:
        if runs and runs[-1][0] + runs[-1][1] == r:
            runs[-1][1] += 1
        else:
            runs.append([r, 1])
    return tuple((a, n) for a, n in runs)


_SP_RUN = _runs(SP_REGS)
_CFG_RUN = _runs(CFG_REGS)
_ID_RUN = _runs(ID_REGS)
assert len(_SP_RUN) == 1 and len(_CFG_RUN) == 1 and len(_ID_RUN) == 1
_TM_RUNS = tuple(_runs(SENSOR_TM_REGS) if u == regmap.SENSOR_UNIT_INDEX else _runs(JOINT_TM_REGS)
                 for u in range(regmap.N_UNITS))
_TM_LEN = tuple(sum(n for _, n in r) for r in _TM_RUNS)
_SP_BEGIN = regmap.SP_SEQ_BEGIN
_SP_DATA = _SP_RUN[0][0]
_SP_END = regmap.SP_SEQ
_CFG_DATA = _CFG_RUN[0][0]
assert regmap.SENSOR_UNIT_INDEX == regmap.N_JOINT_UNITS  # the sensor's block comes last
#: The words of a TELEMETRY reply's image (ack, flags, per unit its head and words).
_TM_IMAGE_LEN = SPECS[MsgType.TELEMETRY].image_len
assert _TM_IMAGE_LEN == 2 + sum(1 + n for n in _TM_LEN)


def _image_words(mtype: MsgType) -> tuple[NDArray[np.intp], NDArray[np.int64]]:
    """A request's words in its image (the blocks' words, without ack, flags and the
    block heads) and the words per block: what the gateway writes, from the image."""
    sl = SPECS[mtype].image_slices
    return (np.concatenate([np.arange(a, b) for _, a, b in sl]).astype(np.intp),
            np.array([b - a for _, a, b in sl], np.int64))


#: Per request type that writes the units' windows: its words in the image, the words
#: per block, and the seqlock's begin word, first data word and end word.
_WRITES = {MsgType.SETPOINTS: (*_image_words(MsgType.SETPOINTS), _SP_BEGIN, _SP_DATA, _SP_END),
           MsgType.CONFIG: (*_image_words(MsgType.CONFIG), regmap.CFG_SEQ_BEGIN, _CFG_DATA,
                            regmap.CFG_SEQ)}
# telemetry_reply's inputs, passed as arrays (bus.frame's kernels compile their tables in
# instead: numba's cache does not see module constants, lucy_hil.kernel_cache does)
_TM_LEN_ARRAY = np.array(_TM_LEN, np.int64)
_BS = np.array([BS_WRITTEN, BS_BUS_ERROR, BS_PRESENT, BS_FRESH, BS_TORN], np.int64)


@nb.njit(cache=True)
def telemetry_reply(passes: np.ndarray, answered: np.ndarray, oks: np.ndarray,
                    tm_len: np.ndarray, bs: np.ndarray, tm_seq: np.ndarray,
                    tm_last: np.ndarray, image: np.ndarray) -> int:
    """The unit blocks of a TELEMETRY reply into ``image[2:]`` from one seqlocked read
    of every unit (module doc): per unit ``u`` (``tm_len[u]`` telemetry words), its
    block head ``u | status << 8`` and its words.

    ``passes[u]``: the last pass (``TM_SEQ``, the words, ``TM_SEQ_BEGIN``), valid
    where ``answered[u]``; ``oks[u]``: whether this request's block reached window
    ``u`` (units past ``len(oks)`` were not written). ``bs``: the bits WRITTEN,
    BUS_ERROR, PRESENT, FRESH, TORN. State, updated: ``tm_seq[u]`` the ``TM_SEQ`` of
    the newest good read (-1: none yet), ``tm_last[u]`` its words (sent again when
    the seqlock never held). Returns the number of torn reads."""
    written, bus_error, present, fresh, torn_bit = bs[0], bs[1], bs[2], bs[3], bs[4]
    n_oks = oks.shape[0]
    torn = 0
    pos = 2
    for u in range(tm_len.shape[0]):
        n = tm_len[u]
        st = 0
        if u < n_oks:
            st = written if oks[u] else bus_error
        if not answered[u]:
            image[pos] = u | (st | bus_error) << 8
            for i in range(n):
                image[pos + 1 + i] = 0
        elif passes[u, 0] == passes[u, n + 1]:
            seq = passes[u, 0]
            st |= present | fresh if seq != tm_seq[u] else present
            tm_seq[u] = seq
            image[pos] = u | st << 8
            for i in range(n):
                w = passes[u, 1 + i]
                image[pos + 1 + i] = w
                tm_last[u, i] = w
        else:  # the seqlock never held: the last good copy
            torn += 1
            image[pos] = u | (st | present | torn_bit) << 8
            for i in range(n):
                image[pos + 1 + i] = tm_last[u, i]
        pos += 1 + n
    return torn


#: What :func:`serve_seqlocked` takes of a bus and of one request type, as one argument.
REQUEST_FIELDS = ("mems", "present", "n_words_max", "oks", "words", "values", "widths",
                  "seq_begin", "data", "seq_end", "runs", "n_runs", "passes", "tm_len", "bs",
                  "tm_seq", "tm_last")


@structref.register
class _RequestArgsType(ArgPackType):
    pass


class RequestArgs(structref.StructRefProxy):
    """:func:`serve_seqlocked`'s arrays (:data:`REQUEST_FIELDS`) for one bus and one
    request type that writes the units' windows (:mod:`lucy_hil.argpack`)."""

    def __new__(cls, *values: Any) -> RequestArgs:
        return _new_request_args(*values)  # type: ignore[no-any-return]


define(RequestArgs, _RequestArgsType, REQUEST_FIELDS)


@nb.njit(cache=True)
def _new_request_args(*values: Any) -> Any:
    """A :class:`RequestArgs`, compiled once and cached (lucy_hil.argpack)."""
    return RequestArgs(*values)


@nb.njit(cache=True)
def serve_seqlocked(a: Any, request: np.ndarray, seq: int, retries: int, t_ns: int,
                    cycle_ns: int, error_ns: int, image: np.ndarray,
                    ) -> tuple[int, int, int, int, int, int, int]:
    """A SETPOINTS or CONFIG request given as its word image ``request`` carried out
    on the DPRAMs of one bus (:class:`bus.dpram.HostGroup`) in one call, with the
    kernels :meth:`GatewayCore.serve_image` calls one by one otherwise: the words
    ``request[a.words]`` written seqlocked (:func:`bus.dpram.host_exchange_seqlocked`),
    every unit's telemetry read, the reply's unit blocks into ``image[2:]``
    (:func:`telemetry_reply`) and ``seq`` into ``image[0]``. ``a``: a
    :class:`RequestArgs`. Returns the exchange's ``(t_end_ns, words_written,
    words_read, bus_errors, runs_that_waited, busy_wait_ns)`` and the torn reads."""
    words, values = a.words, a.values
    for i in range(words.shape[0]):
        values[i] = request[words[i]]
    t, n_w, n_r, err, waited, busy = host_exchange_seqlocked(
        a.mems, a.present, seq, values, a.widths, a.seq_begin, a.data, a.seq_end, a.runs,
        a.n_runs, retries, t_ns, cycle_ns, error_ns, a.n_words_max, a.passes)
    image[0] = seq
    torn = telemetry_reply(a.passes, a.present, a.oks, a.tm_len, a.bs, a.tm_seq, a.tm_last,
                           image)
    return t, n_w, n_r, err, waited, busy, torn


class GatewayCore:
    """Request -> word cycles -> reply image, timed on the parallel bus."""

    def __init__(self, seqlock_retries: int = params.SEQLOCK_RETRIES) -> None:
        self.seqlock_retries = seqlock_retries
        # per unit: TM_SEQ of the newest good telemetry read (-1: none yet), its words
        self._tm_seq = np.full(regmap.N_UNITS, -1, np.int64)
        self._tm_last = np.zeros((regmap.N_UNITS, max(_TM_LEN)), np.int64)
        self._seen_errors = 0
        self._seen_gaps = 0
        #: Duration of the newest transaction on the bus, ns.
        self.last_bus_ns = 0
        self.torn_reads = 0
        # serve_seqlocked's arguments per request type, for the bus they were built on
        self._fast_bus: ParallelBus | None = None
        self._fast: dict[int, RequestArgs] = {}
        #: Called with ``(request type, request image, reply image)`` after each request
        #: served (None: nobody asks): ``lucy-hil serve`` judges its stand by the reply
        #: it sends, as the host will.
        self.on_reply: Callable[[int, Any, Any], None] | None = None

    def handle(self, frame: Frame, bus: ParallelBus, t_ns: int,
               endpoint: Endpoint) -> tuple[MsgType, list[int], int]:
        """Carry out one request at ``t_ns``: ``(reply type, reply image, t_end_ns)``
        (:meth:`serve` with the image as a list)."""
        rtype, image, t = self.serve(frame, bus, t_ns, endpoint)
        return rtype, image if isinstance(image, list) else image.tolist(), t

    def serve(self, frame: Frame, bus: ParallelBus, t_ns: int, endpoint: Endpoint,
              ) -> tuple[MsgType, list[int] | NDArray[np.uint16], int]:
        """:meth:`handle` with a TELEMETRY reply's image as a new uint16 array: the
        message's word image served (:meth:`serve_image`)."""
        spec = spec_of(frame.msg)
        return self.serve_image(spec.mtype, np.array(spec.image(frame.msg), np.uint16),
                                frame.seq, bus, t_ns, endpoint)

    def serve_image(self, mtype: int, request: NDArray[np.uint16], seq: int, bus: ParallelBus,
                    t_ns: int, endpoint: Endpoint,
                    ) -> tuple[MsgType, list[int] | NDArray[np.uint16], int]:
        """Carry out the request of type ``mtype`` given as its word image (an
        :class:`bus.messages.ImageFrame`'s: what the gateways decode) with sequence
        number ``seq``: ``(reply type, reply image, t_end_ns)``, a TELEMETRY reply's
        image a new uint16 array (what the framings encode without a Python int per
        word).

        Written for speed: it runs every period of the closed loop. On the
        firmware's DPRAMs (the bus's ports one :class:`bus.dpram.HostGroup`) a
        SETPOINTS or CONFIG request is one compiled call, :func:`serve_seqlocked`:
        all the seqlocked writes of the image's words, every unit's telemetry read,
        the reply's blocks built. On any other ports it is the same steps one by one:
        :meth:`ParallelBus.exchange_seqlocked_array`, then :func:`telemetry_reply`
        (``tests/bus/test_seqlock_group.py`` holds the two to the same bytes)."""
        seq &= 0xFFFF
        errors0 = bus.stats.bus_errors
        bus.begin(t_ns)
        t = t_ns
        image: list[int] | NDArray[np.uint16]
        writes = _WRITES.get(mtype)  # type: ignore[call-overload]
        fast = self._request_args(bus, mtype) if writes is not None else None
        if fast is not None:  # the firmware's DPRAMs: the whole request in one call
            rtype = MsgType.TELEMETRY
            image = np.empty(_TM_IMAGE_LEN, np.uint16)
            timing = bus.timing
            t, n_w, n_r, err, waited, busy, torn = serve_seqlocked(
                fast, request, seq, self.seqlock_retries, t, timing.cycle_ns, timing.error_ns,
                image)
            t = bus.count_exchange((t, n_w, n_r, err, waited, busy))
            self.torn_reads += torn
        elif writes is not None:  # SETPOINTS (the sensor unit, last, takes its flags only)
            words, widths, seq_begin, data, seq_end = writes  # or CONFIG
            blocks = WordBlocks(request[words].astype(np.int64), widths)
            oks, passes, answered, t = bus.exchange_seqlocked_array(
                blocks, seq, seq_begin, data, seq_end, _TM_READ_RUNS, self.seqlock_retries, t)
            rtype = MsgType.TELEMETRY
            image = np.empty(_TM_IMAGE_LEN, np.uint16)
            image[0] = seq
            self.torn_reads += telemetry_reply(passes, answered, oks, _TM_LEN_ARRAY, _BS,
                                               self._tm_seq, self._tm_last, image)
        else:
            rtype = MsgType.IDENTITY
            off, n = _ID_RUN[0]
            status = [0] * regmap.N_UNITS
            image = [seq, 0]
            for u in range(regmap.N_UNITS):
                ident, t = bus.read_words(u, off, n, t)
                if ident is None:
                    status[u] |= BS_BUS_ERROR
                    ident = [0] * n
                else:
                    status[u] |= BS_PRESENT
                image.append(u | status[u] << 8)
                image += ident
        self.last_bus_ns = bus.end(t)
        ep_stats = endpoint.stats
        flags = 0
        if ep_stats.decode_errors != self._seen_errors:
            flags |= GW_RX_ERROR
            self._seen_errors = ep_stats.decode_errors
        if ep_stats.sequence_gaps != self._seen_gaps:
            flags |= GW_SEQ_GAP
            self._seen_gaps = ep_stats.sequence_gaps
        if bus.stats.bus_errors != errors0:
            flags |= GW_BUS_ERROR
        image[1] = flags
        if self.on_reply is not None:
            self.on_reply(mtype, request, image)
        return rtype, image, t

    def _request_args(self, bus: ParallelBus, mtype: int) -> RequestArgs | None:
        """:func:`serve_seqlocked`'s arguments for requests of ``mtype`` on ``bus`` (built
        once per bus and type), or None when the bus's ports are not one
        :class:`bus.dpram.HostGroup` (then the request runs step by step)."""
        if bus is not self._fast_bus:
            self._fast_bus, self._fast = bus, {}
        args = self._fast.get(mtype)
        if args is None:
            group = bus.group
            if not isinstance(group, HostGroup):
                return None
            words, widths, seq_begin, data, seq_end = _WRITES[MsgType(mtype)]
            windows = bus.windows_present
            if len(widths) > len(windows) or len(_TM_READ_RUNS) > len(windows):
                return None  # a bus with fewer windows: the step-by-step path's errors
            mems, present, n_words, plan = group.request_arrays(_TM_READ_RUNS)
            args = self._fast[mtype] = RequestArgs(
                mems, present, n_words, np.array(windows[:len(widths)], np.bool_),
                words.astype(np.int64), np.zeros(len(words), np.int64), widths, seq_begin,
                data, seq_end, plan.rows, plan.n_runs, plan.out, _TM_LEN_ARRAY, _BS,
                self._tm_seq, self._tm_last)
        return args


#: Per unit, the read runs of one seqlocked telemetry pass: TM_SEQ, data, TM_SEQ_BEGIN.
_TM_READ_RUNS = tuple(((regmap.TM_SEQ, 1), *runs, (regmap.TM_SEQ_BEGIN, 1)) for runs in _TM_RUNS)


class Gateway(Protocol):
    """What the robot end of any link is: served every 125 us by :meth:`poll`."""

    endpoint: Endpoint
    core: GatewayCore
    requests_served: int

    @property
    def stats(self) -> Any:
        """The robot side's :class:`bus.stats.LinkStats`."""

    def poll(self, t_ns: int, bus: ParallelBus) -> int:
        """Serve every request that has arrived by ``t_ns``; returns how many."""

    def send_unit(self, unit: Any) -> None:
        """Put one raw unit on the medium towards the host (fault injection, tests)."""


@runtime_checkable
class SparseTurns(Protocol):
    """A gateway that knows which of its turns have anything to do (the FX2's:
    :meth:`bus.fx2.Fx2Gateway.next_turn_ns`): a testbench runs only those."""

    def next_turn_ns(self, t_ns: int) -> int | None:
        """After the turn at ``t_ns``: the next turn with anything to do unless input
        arrives first (None: none until then)."""

    def on_input(self, hook: Callable[[], None] | None) -> None:
        """Call ``hook()`` when input arrives (the host queued a request)."""

    def lazy_turns(self, past: Callable[[int], bool] | None) -> None:
        """Leave out the turns whose only work the host's next look can do, given
        ``past(t)``: whether the turn at ``t`` has passed for whoever looks now."""


class RobotGateway:
    """A gateway on a byte or frame transport: an :class:`Endpoint` (role robot)
    and a :class:`GatewayCore`. Subclasses move units; :meth:`poll` serves every
    request that has arrived."""

    def __init__(self, framing: Framing, core: GatewayCore | None = None) -> None:
        self.endpoint = Endpoint(framing, "robot")
        self.core = core or GatewayCore()
        self.requests_served = 0

    @property
    def stats(self) -> Any:
        return self.endpoint.stats

    def serve_unit(self, unit: Any, bus: ParallelBus, t_ns: int) -> list[Any]:
        """Feed one received unit; return the units of the replies, in order."""
        out: list[Any] = []
        for frame in self.endpoint.feed_images(unit, t_ns):
            rtype, image, _t_end = self.core.serve_image(frame.mtype, frame.image, frame.seq,
                                                         bus, t_ns, self.endpoint)
            _, units = self.endpoint.encode_image(rtype, image)
            out += units
            self.requests_served += 1
        return out

    #: Most units one :meth:`poll` reads: a peer flooding the medium cannot hold the
    #: robot's clock (what is left waits for the next poll, a period's traffic is a few
    #: units).
    POLL_UNITS = 16

    def poll(self, t_ns: int, bus: ParallelBus) -> int:
        """Serve what was received so far, at most :data:`POLL_UNITS` units; returns the
        number of requests served."""
        served0 = self.requests_served
        for _ in range(self.POLL_UNITS):
            unit = self._read_unit()
            if unit is None:
                break
            for reply in self.serve_unit(unit, bus, t_ns):
                self._write_unit(reply)
        return self.requests_served - served0

    def send_unit(self, unit: Any) -> None:
        """Put one raw unit on the medium towards the host (fault injection, tests)."""
        self._write_unit(unit)

    def _read_unit(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def _write_unit(self, unit: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        """Release the transport (the gateway does not own a serial port or CAN bus
        it was given)."""


class SerialGateway(RobotGateway):
    """Robot side of ``serial://``: COBS frames on a byte stream.

    ``port`` is a :class:`bus.ports.BytePort` (a :class:`serial.Serial`, the master
    side of a pty, a TCP server, or one of these behind a :class:`bus.medium.Medium`).
    """

    def __init__(self, port: BytePort, core: GatewayCore | None = None) -> None:
        from bus.cobs_framing import CobsFraming

        super().__init__(CobsFraming(), core)
        self.port = port
        self._connections = getattr(port, "connections", None)

    #: Most bytes one unit read from the stream holds (:data:`RobotGateway.POLL_UNITS` of
    #: them a poll; a period's requests are a few hundred bytes).
    UNIT_BYTES = 4096

    def _read_unit(self) -> bytes | None:
        port = self.port
        n = port.in_waiting
        connections = getattr(port, "connections", None)
        if connections != self._connections:  # a new host (TCP): the last one's
            self._connections = connections  # unfinished frame is not the start of its own
            self.endpoint.reset_decoder()
        if not n:
            return None
        data: bytes = port.read(min(n, self.UNIT_BYTES))
        return data or None

    def _write_unit(self, unit: bytes) -> None:
        self.port.write(unit)


class CanGateway(RobotGateway):
    """Robot side of ``can://``: the CAN layout (classic or FD) on a python-can bus."""

    def __init__(self, can_bus: FramePort, fd: bool, core: GatewayCore | None = None) -> None:
        from bus.can_framing import CanFraming

        super().__init__(CanFraming(fd=fd), core)
        self.can_bus = can_bus

    def _read_unit(self) -> can.Message | None:
        msg = self.can_bus.recv(timeout=0)
        return msg

    def _write_unit(self, unit: can.Message) -> None:
        self.can_bus.send(unit)
