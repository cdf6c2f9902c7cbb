"""The live links under abuse (issue 13): the TCP endpoint, replies a host does not read,
half frames left by a dead client, a second process on the port, the sequence rule and
COBS decoding of any buffer. Every port here is loopback or a pty of this process."""

from __future__ import annotations

import os
import select
import socket
import time
from collections.abc import Callable

import pytest

from bus import golden
from bus.cobs_framing import CobsDecoder, CobsFraming
from bus.endpoint import SeqTracker
from bus.link import open_link
from bus.load import LoadReport
from bus.messages import REQUEST_TYPES
from bus.ports import TCP_HELD_BYTES, FdPort, TcpServerPort, open_pty
from bus.stats import LinkStats
from hil_tests.conformance.harness import PairedRobot
from lucy_hil.errors import LinkError

TELEMETRY_UNIT = CobsFraming().encode(golden.TELEMETRY, 7)[0]
SETPOINTS_UNIT = CobsFraming().encode(golden.SETPOINTS, 7)[0]


def _poll_until(port: TcpServerPort, done: Callable[[], bool], timeout_s: float = 2.0) -> None:
    """Poll ``port`` as serve does (accepting, receiving) until ``done()`` or the time is up."""
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        port.in_waiting  # noqa: B018 - the poll accepts and receives


def _served(port: TcpServerPort, sock: socket.socket) -> None:
    """``sock``'s host is served: what it sends arrives whole."""
    sock.sendall(SETPOINTS_UNIT)
    _poll_until(port, lambda: len(port._buf) >= len(SETPOINTS_UNIT))
    assert port.read(1000) == SETPOINTS_UNIT


def _wait_readable(sock: socket.socket, timeout_s: float = 2.0) -> bytes:
    ready, _, _ = select.select([sock], [], [], timeout_s)
    return sock.recv(65536) if ready else b"<nothing>"


# --- item 9: COBS decoding of any buffer ------------------------------------------------------
@pytest.mark.parametrize("kind", [bytes, bytearray, memoryview])
def test_cobs_decoder_takes_any_buffer(kind: type) -> None:
    stream = SETPOINTS_UNIT * 2
    want = CobsDecoder(REQUEST_TYPES).feed(stream)
    assert len(want) == 2 and all(isinstance(r, tuple) for r in want)
    for feed in ("feed", "feed_images"):
        dec = CobsDecoder(REQUEST_TYPES)
        got = getattr(dec, feed)(kind(stream[:5])) + getattr(dec, feed)(kind(stream[5:]))
        assert len(got) == 2 and all(isinstance(r, tuple) for r in got), got


# --- item 5: the sequence rule -------------------------------------------------------------------
def test_late_frames_are_never_accepted_however_many_in_a_row() -> None:
    """seq 998, 995, 992 after 1001: all late (the third was once taken as a resync)."""
    st = LinkStats()
    rx = SeqTracker(1 << 16)
    assert rx.check(1001, st)
    assert [rx.check(s, st) for s in (998, 995, 992, 990, 987, 986)] == [False] * 6
    assert st.late_frames == 6 and st.resyncs == 0
    assert rx.check(1002, st) and st.sequence_gaps == 0
    # a jump further back than the window is a sender that restarted: accepted
    assert rx.check(100, st) and st.resyncs == 1
    # and a session start (IDENT) restarts the tracking whatever its number
    assert rx.check(97, st, sync=True) and rx.check(98, st)


def test_the_rule_is_the_same_for_messages_and_word_images() -> None:
    from bus.endpoint import Endpoint

    framing = CobsFraming()
    for feed in ("feed", "feed_images"):
        ep = Endpoint(framing, "robot")
        accepted = []
        for seq in (1001, 998, 995, 992, 1002):
            for unit in framing.encode(golden.SETPOINTS, seq):
                accepted += [f.seq for f in getattr(ep, feed)(unit, 0)]
        assert accepted == [1001, 1002], feed
        assert ep.stats.late_frames == 3 and ep.stats.resyncs == 0


# --- item 1: the TCP endpoint ---------------------------------------------------------------
def test_tcp_endpoint_keeps_a_quiet_host_and_carries_its_bytes() -> None:
    """An idle poll neither blocks nor drops the connection (it once waited 50 ms and
    then hung up on the host)."""
    port = TcpServerPort("127.0.0.1", 0)
    client = socket.create_connection(port.address, timeout=2.0)
    try:
        _poll_until(port, lambda: port.conn is not None)
        assert port.conn is not None
        for _ in range(5):  # nothing sent: the host stays connected
            assert port.in_waiting == 0
        assert port.conn is not None and port.connections == 1
        _served(port, client)
        assert port.write(TELEMETRY_UNIT) == len(TELEMETRY_UNIT)
        assert _wait_readable(client) == TELEMETRY_UNIT
    finally:
        client.close()
        port.close()


def test_tcp_endpoint_refuses_a_second_host_and_says_so() -> None:
    port = TcpServerPort("127.0.0.1", 0)
    first = socket.create_connection(port.address, timeout=2.0)
    second = None
    try:
        _poll_until(port, lambda: port.conn is not None)
        second = socket.create_connection(port.address, timeout=2.0)
        _poll_until(port, lambda: port.refused > 0)
        assert port.refused == 1 and port.connections == 1
        assert _wait_readable(second) == b""  # closed at once: not starved silently
        _served(port, first)  # the first host is still served
    finally:
        first.close()
        if second is not None:
            second.close()
        port.close()


def test_a_tcp_host_silent_for_long_gives_way_to_a_new_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A connection whose host went silent (a machine that vanished leaves it half
    open) does not lock the robot away from the next host."""
    from bus import params

    monkeypatch.setattr(params, "TCP_HOST_SILENT_NS", 50_000_000)
    port = TcpServerPort("127.0.0.1", 0)
    first = socket.create_connection(port.address, timeout=2.0)
    second = None
    try:
        _poll_until(port, lambda: port.conn is not None)
        time.sleep(0.1)  # silent for longer than TCP_HOST_SILENT_NS
        second = socket.create_connection(port.address, timeout=2.0)
        _poll_until(port, lambda: port.connections == 2)
        assert port.connections == 2 and port.refused == 0
        assert _wait_readable(first) == b""  # the old connection was closed
        _served(port, second)
    finally:
        first.close()
        if second is not None:
            second.close()
        port.close()


def test_tcp_reply_to_a_host_that_does_not_read_is_dropped_whole_and_counted() -> None:
    port = TcpServerPort("127.0.0.1", 0)
    client = socket.create_connection(port.address, timeout=2.0)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        _poll_until(port, lambda: port.conn is not None)
        assert port.conn is not None
        port.conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # fill it soon
        n = 3000
        for _ in range(n):
            port.write(TELEMETRY_UNIT)
        assert port.dropped_writes > 0
        _drain_and_check(client.fileno(), n, port, sock=client)
    finally:
        client.close()
        port.close()


# --- item 2: a pty whose host stopped reading -----------------------------------------------
def _drain_and_check(fd: int, n: int, port: FdPort | TcpServerPort,
                     sock: socket.socket | None = None) -> None:
    """Read everything the reader side holds while the port flushes what it queued:
    every reply arrives whole, and arrived + dropped = written."""
    from bus.messages import REPLY_TYPES

    dec = CobsDecoder(REPLY_TYPES)
    frames = errors = 0
    idle_since = time.monotonic()
    while time.monotonic() - idle_since < 0.3:
        port.in_waiting  # noqa: B018 - serve's poll: flushes the queued rest
        if select.select([fd], [], [], 0.01)[0]:
            data = sock.recv(65536) if sock is not None else os.read(fd, 65536)
            if not data:
                break
            for r in dec.feed(data):
                if isinstance(r, tuple):
                    frames += 1
                else:
                    errors += 1
            idle_since = time.monotonic()
    assert errors == 0, "a reply was cut: the host would see a damaged frame"
    assert frames + port.dropped_writes == n, (frames, port.dropped_writes)
    assert port.dropped_bytes == port.dropped_writes * len(TELEMETRY_UNIT)


def test_pty_replies_nobody_reads_are_dropped_whole_and_counted() -> None:
    pty = open_pty("serial://pty", keep_slave=True)
    try:
        slave = os.open(pty.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            n = 2000  # far more than the pty holds
            for _ in range(n):
                pty.master.write(TELEMETRY_UNIT)
            assert pty.master.dropped_writes > 0
            _drain_and_check(slave, n, pty.master)
        finally:
            os.close(slave)
    finally:
        pty.close()


# --- item 3: a half frame left by a client that died ---------------------------------------
def test_identify_after_a_half_frame_left_on_the_line() -> None:
    robot = PairedRobot("serial://pty")
    try:
        robot.link.identify(robot.reply_timeout_s)
        half = CobsFraming().encode(golden.SETPOINTS, 99)[0][:20]
        robot.link.send_raw(half)  # a client died mid-frame
        robot.settle()
        ident = robot.link.identify(robot.reply_timeout_s)  # first try, no retry needed
        assert len(ident.units) == 7
        assert robot.link.identify_attempts == 1
    finally:
        robot.close()


# --- item 4: one host per port -----------------------------------------------------------------
def test_a_second_host_on_the_same_serial_device_is_refused() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        with open_link(f"serial://{path}"):
            with pytest.raises(LinkError, match="another process"):
                open_link(f"serial://{path}")
        with open_link(f"serial://{path}"):  # released when the first host closed
            pass
    finally:
        os.close(master)
        os.close(slave)


def test_socket_url_with_a_bad_port_is_one_line() -> None:
    with pytest.raises(LinkError, match="PORT must be 1..65535"):
        open_link("serial://socket://127.0.0.1:99999")


# --- a flooding or departing peer --------------------------------------------------------------
def test_a_half_frame_of_a_departed_tcp_host_is_not_the_next_one_s() -> None:
    """A TCP client that sends half a frame and disconnects: the next host's first frame
    is served (the gateway forgets the partial frame when a new connection comes; other
    tools than lucy-hil's host send no leading delimiter)."""
    from bus import regmap
    from bus.dpram import DPRAM
    from bus.gateway import SerialGateway
    from bus.parallel_bus import ParallelBus

    port = TcpServerPort("127.0.0.1", 0)
    gateway = SerialGateway(port)
    bus = ParallelBus([DPRAM() for _ in range(regmap.N_UNITS)])
    first = socket.create_connection(port.address, timeout=2.0)
    try:
        first.sendall(SETPOINTS_UNIT[:9])  # no delimiter: a frame cut short
        _poll_until(port, lambda: len(port._buf) >= 9)
        gateway.poll(0, bus)
        first.close()
        _poll_until(port, lambda: port.conn is None)
        second = socket.create_connection(port.address, timeout=2.0)
        try:
            ident = CobsFraming().encode(golden.IDENT_REQUEST, 1)[0]
            second.sendall(ident)  # its frame as a bare COBS frame, no leading 0x00
            _poll_until(port, lambda: port.connections == 2 and len(port._buf) >= len(ident))
            assert gateway.poll(0, bus) == 1
            assert gateway.stats.crc_errors == 0
        finally:
            second.close()
    finally:
        port.close()


def test_a_flood_cannot_hold_the_gateway() -> None:
    """Bytes arriving faster than they are decoded: one poll reads a bounded amount
    (the robot's clock runs on; the rest waits in the kernel, which slows the sender),
    and the port holds a bounded amount in memory."""
    from bus import regmap
    from bus.gateway import RobotGateway, SerialGateway
    from bus.parallel_bus import ParallelBus

    port = TcpServerPort("127.0.0.1", 0)
    gateway = SerialGateway(port)
    read = port.read
    taken: list[int] = []

    def counted(n: int) -> bytes:
        data = read(n)
        taken.append(len(data))
        return data

    port.read = counted  # type: ignore[method-assign]
    sock = socket.create_connection(port.address, timeout=2.0)
    try:
        sock.setblocking(False)
        try:
            for _ in range(256):  # until the kernel's buffers are full
                sock.send(b"\x01\x02" * 32768)  # no delimiter: never a frame
        except BlockingIOError:
            pass
        _poll_until(port, lambda: len(port._buf) > 0)
        for _ in range(3):
            taken.clear()
            gateway.poll(0, ParallelBus([None] * regmap.N_UNITS))
            assert 0 < sum(taken) <= RobotGateway.POLL_UNITS * SerialGateway.UNIT_BYTES
            assert len(port._buf) <= 2 * TCP_HELD_BYTES
        assert port.in_waiting > 0  # the flood is still there, for the next polls
    finally:
        sock.close()
        port.close()


def test_a_receive_times_out_while_bytes_keep_coming() -> None:
    """A peer that floods idle fill (0x00) or garbage: ``recv``'s deadline holds (it
    used to return only when a read came back empty)."""
    from bus.link import Link
    from bus.stats import LinkStats

    class Flooding(Link):
        def __init__(self) -> None:
            super().__init__("flood://", CobsFraming())

        def _write_unit(self, unit: object) -> None:
            pass

        reads = 0

        def _read_unit(self, timeout_ns: int) -> bytes:
            self.reads += 1  # a receive that never returns fails here, not hangs
            assert self.reads < 1_000_000, "recv kept reading past its deadline"
            return b"\x00" * 4096  # always something, never a frame

        @classmethod
        def from_url(cls, u: object) -> Flooding:  # pragma: no cover - not opened by URL
            raise NotImplementedError

        @classmethod
        def check(cls, u: object) -> LoadReport:  # pragma: no cover
            raise NotImplementedError

    link = Flooding()
    t0 = time.monotonic()
    assert link.recv(0.05) is None
    assert time.monotonic() - t0 < 2.0
    assert link.stats.timeouts == 1
    assert isinstance(link.stats, LinkStats)


def test_a_served_tcp_endpoint_looks_for_newcomers_now_and_then(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """While a host is served, a poll looks for a second host only once per
    ``TCP_ACCEPT_EVERY_NS`` (an empty ``accept`` is a system call and an exception at
    every one of serve's ~10 000 polls a second); the second is still refused."""
    from bus import params

    class Counting:
        def __init__(self, sock: socket.socket) -> None:
            self.sock, self.accepts = sock, 0

        def accept(self) -> tuple[socket.socket, object]:
            self.accepts += 1
            return self.sock.accept()

        def __getattr__(self, name: str) -> object:
            return getattr(self.sock, name)

    port = TcpServerPort("127.0.0.1", 0)
    listener = Counting(port.listener)
    port.listener = listener  # type: ignore[assignment]
    first = socket.create_connection(port.address, timeout=2.0)
    second = None
    try:
        _poll_until(port, lambda: port.conn is not None)  # no host yet: every poll looks
        monkeypatch.setattr(params, "TCP_ACCEPT_EVERY_NS", 3_600_000_000_000)
        port.in_waiting  # noqa: B018 - the first look while served
        looked = listener.accepts
        second = socket.create_connection(port.address, timeout=2.0)
        for _ in range(200):
            port.in_waiting  # noqa: B018
        assert listener.accepts == looked and port.refused == 0  # not looked again
        monkeypatch.setattr(params, "TCP_ACCEPT_EVERY_NS", 0)
        _poll_until(port, lambda: port.refused > 0)
        assert port.refused == 1 and port.connections == 1
        assert _wait_readable(second) == b""
        _served(port, first)
    finally:
        first.close()
        if second is not None:
            second.close()
        port.close()
