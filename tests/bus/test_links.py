"""Links by URL: errors, bus-load refusals, and each link end to end with its gateway."""

from __future__ import annotations

import os
import time
import warnings

import can
import pytest

from bus import golden, params
from bus.errors import BusLoadWarning
from bus.fake_dpram import FakeRobot
from bus.gateway import CanGateway, SerialGateway
from bus.link import Link, check_url, open_link, open_links, parse_url
from bus.link_can import CanLink
from bus.link_emu import EmuLink
from bus.link_serial import SerialLink
from bus.messages import Telemetry, setpoints
from bus.ports import FdPort
from lucy_hil.errors import LinkError, LucyHilError, SimTimeoutError, WallTimeoutError


@pytest.mark.parametrize(("url", "says"), [
    ("udp://host", "valid schemes: emu://, serial://, can://, tcp://"),
    ("tcp://host", "the TCP form is tcp://HOST:PORT"),
    ("tcp://:5555", "a host connects to tcp://HOST:PORT"),
    ("tcp://localhost:99999", "PORT must be 1..65535"),
    ("emu", "unknown link scheme"),
    ("emu://usb", "emu:// takes nothing, or 'fx2'"),
    ("emu://?buffers=9", "buffers must be 2..4"),
    ("emu://?buffer=2", "unknown parameter buffer; valid for emu://: rate_hz"),
    ("emu://?rate_hz=fast", "rate_hz must be an integer"),
    ("emu://?rate_hz=1&rate_hz=2", "given twice"),
    ("serial://", "serial:// needs a device path"),
    ("serial://loop://?baud=6000000&parityx=E", "unknown parameter parityx; valid for serial://"),
    ("can://virtual", "can:// needs INTERFACE/CHANNEL"),
    ("can://nosuch/x", "valid: canalystii"),
    ("can://virtual/x?fd=2", "fd must be 0 or 1"),
    ("can://virtual/x?data_bitrate=8000000&rate_hz=100", "data_bitrate needs fd=1"),
    ("can://virtual/x?rate_hz=100&fdx=1", "valid for can://: rate_hz"),
])
def test_bad_urls_say_what_is_valid(url: str, says: str) -> None:
    with pytest.raises(LinkError, match=says.replace("(", r"\(").replace("?", r"\?")):
        open_link(url)


def test_link_errors_are_the_projects() -> None:
    with pytest.raises(LucyHilError):
        open_link("nope://")
    assert parse_url("serial://loop://?baud=5").target == "loop://"
    assert parse_url("serial:///dev/ttyUSB0?baud=5").target == "/dev/ttyUSB0"


def test_serial_refuses_a_baud_too_slow_and_says_what_it_carries() -> None:
    with pytest.raises(LinkError) as err:
        open_link("serial://loop://?baud=115200")
    text = str(err.value)
    assert "carries at most 53 Hz" in text and "2000 Hz needs 4280000 baud" in text
    with pytest.raises(LinkError, match="at most 1401 Hz"):
        open_link("serial://loop://?baud=3000000")
    report = check_url("serial://loop://?baud=115200&rate_hz=30")
    assert report.load < 1.0


def test_can_classic_cannot_carry_2khz_and_says_what_it_can() -> None:
    with pytest.raises(LinkError) as err:
        check_url("can://virtual/x")
    assert "carries at most 162 Hz" in str(err.value)
    with pytest.raises(LinkError, match="at most 1275 Hz"):
        check_url("can://virtual/x?fd=1")
    with pytest.raises(LinkError, match="data phase of at least 9.30 Mbit/s"):
        check_url("can://virtual/x?fd=1&data_bitrate=8000000")


def test_loads_above_70_percent_warn() -> None:
    with pytest.warns(BusLoadWarning, match="95.4 %"):
        check_url("can://virtual/x?fd=1&data_bitrate=10000000")
    with pytest.warns(BusLoadWarning, match="78.4 %"):
        check_url("can://virtual/x?fd=1&rate_hz=1000")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_url("can://virtual/x?fd=1&rate_hz=800")
        check_url("serial://loop://")  # 8 Mbaud default: 53.5 %
        check_url("emu://")


def test_closed_link_refuses_and_close_is_idempotent() -> None:
    link = open_link("emu://")
    assert link in open_links()
    link.close()
    link.close()
    assert link not in open_links()
    with pytest.raises(LinkError, match="closed"):
        link.send(golden.SETPOINTS)
    with pytest.raises(TypeError, match="requests"):
        Link.send(open_link("emu://"), golden.TELEMETRY)
    for lk in open_links():
        lk.close()


def test_emu_recv_never_waits_without_a_driver_and_times_out_in_virtual_time() -> None:
    with EmuLink() as link:
        t0 = time.monotonic()
        assert link.recv(timeout_s=5.0) is None
        assert time.monotonic() - t0 < 0.5
        robot = FakeRobot(populated=())
        link.attach_driver(lambda: None)  # a driver that never runs the FX2
        with pytest.raises(SimTimeoutError):
            t = [0]

            def step() -> None:
                t[0] += params.MICROFRAME_NS
                link.channel.now_ns = t[0]  # time moves, the gateway never answers

            link.attach_driver(step)
            link.exchange(golden.SETPOINTS, timeout_s=0.002)
        del robot


def test_identify_says_what_is_missing() -> None:
    with EmuLink() as link:
        robot = FakeRobot(populated=(0, 1, 2, 4, 5, 6))
        t = [0]

        def step() -> None:
            t[0] += params.MICROFRAME_NS
            link.gateway.microframe(t[0], robot.bus)

        link.attach_driver(step)
        with pytest.raises(LinkError, match="unit 3 does not answer on the parallel bus"):
            link.identify()


def test_serial_loop_own_frames_are_dropped_not_raised() -> None:
    """On loop:// the host hears its own requests: wrong direction, counted."""
    with open_link("serial://loop://") as link:
        assert isinstance(link, SerialLink)
        link.send(golden.SETPOINTS)
        assert link.recv(timeout_s=0.05) is None
        assert link.stats.type_errors == 1
        link.send_raw(bytes.fromhex(golden.SERIAL["TELEMETRY"]))
        frame = link.recv(timeout_s=0.05)
        assert frame is not None and frame.msg == golden.TELEMETRY
        with pytest.raises(WallTimeoutError):
            link.exchange(golden.SETPOINTS, timeout_s=0.01)


def _pty_pair() -> tuple[str, FdPort]:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.close(slave)
    return path, FdPort(master)


def test_serial_over_a_pty_with_the_serial_gateway() -> None:
    path, master = _pty_pair()
    robot = FakeRobot()
    gw = SerialGateway(master)
    try:
        with open_link(f"serial://{path}?baud=6000000") as link:
            def serve() -> None:
                gw.poll(time.monotonic_ns(), robot.bus)
                robot.isr_all()

            link.attach_driver(serve)
            ident = link.identify()
            assert ident.units[6].kind == 2
            for k in range(50):
                reply = link.exchange(setpoints([(1, k, 2000, 0)] * 6), timeout_s=0.5)
                assert isinstance(reply.msg, Telemetry)
            assert isinstance(reply.msg, Telemetry)
            assert reply.msg.joints[0].angle == 48  # the fake units ran setpoint 48
            assert link.stats.decode_errors == 0 and gw.stats.decode_errors == 0
            assert gw.requests_served == 51
    finally:
        master.close()


def test_a_serial_device_whose_other_end_closes_is_a_lost_link() -> None:
    """A host on a pyserial device reads and writes its descriptor directly (pyserial's
    own read and write cost ~10 us each a call); nothing waiting reads as nothing, and
    the robot's end closing (a pty's master: EIO) is "link lost", reading or writing."""
    path, master = _pty_pair()
    with open_link(f"serial://{path}?baud=6000000") as link:
        assert isinstance(link, SerialLink) and link._raw_fd is not None  # the direct path
        assert link.recv_all_images() == [] and link.recv(0.01) is None
        gw = SerialGateway(master)
        robot = FakeRobot()

        def serve() -> None:
            gw.poll(time.monotonic_ns(), robot.bus)
            robot.isr_all()

        link.attach_driver(serve)
        assert link.identify().units[6].kind == 2  # a whole exchange on the direct path
        link.attach_driver(None)
        master.close()
        with pytest.raises(LinkError, match="link lost"):
            link.recv(0.05)
        with pytest.raises(LinkError, match="link lost"):
            link.send(setpoints([(1, 0, 2000, 0)] * 6))


def test_the_loop_s_look_at_a_serial_device_reads_only_what_waits(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The host's look each period (no timeout) asks the line discipline what it holds
    (FIONREAD) and reads only then: a read of an empty tty first waits for the kernel's
    worker moving in what the other side wrote (ms on a busy machine). Bytes waiting are
    read; the other end closing is still "link lost"."""
    import bus.link_serial as link_serial

    path, master = _pty_pair()
    with open_link(f"serial://{path}?baud=6000000") as link:
        assert isinstance(link, SerialLink) and link._raw_fd is not None
        raw, real_read, reads = link._raw_fd, os.read, []

        def counted(fd: int, n: int) -> bytes:
            if fd == raw:
                reads.append(n)
            return real_read(fd, n)

        monkeypatch.setattr(link_serial.os, "read", counted)
        for _ in range(5):
            assert link.recv_all_images() == []
        assert reads == []  # nothing waited: never a read
        master.write(b"\x03\x01\x02\x00")  # a frame too short: read, then refused
        deadline = time.monotonic() + 2.0
        while not reads and time.monotonic() < deadline:
            assert link.recv_all_images() == []
        assert reads and link.stats.decode_errors == 1
        master.close()
        with pytest.raises(LinkError, match="link lost"):
            link.recv_all_images()


def _can_link(channel: str, fd: bool) -> tuple[CanLink, can.BusABC, CanGateway]:
    rate = 1000 if fd else 100
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        link = open_link(f"can://{channel}?fd={int(fd)}&rate_hz={rate}")
    assert isinstance(link, CanLink)
    interface, _, ch = channel.partition("/")
    robot_bus = can.Bus(interface=interface, channel=ch, fd=fd)
    return link, robot_bus, CanGateway(robot_bus, fd)


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_can_with_the_can_gateway(can_channel: str, fd: bool) -> None:
    link, robot_bus, gw = _can_link(can_channel, fd)
    robot = FakeRobot()
    try:
        def serve() -> None:
            gw.poll(0, robot.bus)
            robot.isr_all()

        link.attach_driver(serve)
        link.identify()
        for k in range(20):
            reply = link.exchange(setpoints([(1, k, 2000, -k)] * 6), timeout_s=0.5)
        assert isinstance(reply.msg, Telemetry)
        assert reply.msg.joints[5].angle == 18
        telemetry, identity = (4, 2) if fd else (35, 15)
        assert link.stats.wire_frames_received == 20 * telemetry + identity
        assert link.stats.decode_errors == 0 and gw.stats.decode_errors == 0
    finally:
        link.close()
        robot_bus.shutdown()


def test_can_foreign_traffic_is_counted_not_taken(can_channel: str) -> None:
    link, robot_bus, gw = _can_link(can_channel, True)
    try:
        robot_bus.send(can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False))
        robot_bus.send(can.Message(arbitration_id=0x1234567, data=b"", is_extended_id=True))
        assert link.recv(timeout_s=0.05) is None
        assert link.recv(timeout_s=0.05) is None
        assert link.stats.foreign_frames == 2 and link.stats.decode_errors == 0
    finally:
        link.close()
        robot_bus.shutdown()


def test_the_leak_check_catches_links_and_threads() -> None:
    import threading

    from bus.link import no_leaks

    with pytest.raises(AssertionError, match="left open"), no_leaks():
        leaked = open_link("emu://")
    assert leaked.closed  # closed by the check
    stop = threading.Event()
    with pytest.raises(AssertionError, match="left running"), no_leaks(grace_s=0.05):
        t = threading.Thread(target=stop.wait, daemon=True)
        t.start()
    stop.set()
    t.join()


def _ipv6_loopback() -> bool:
    import socket

    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback (::1) on this machine")
def test_the_tcp_endpoint_listens_on_ipv6_and_a_host_reaches_it() -> None:
    """``serve --link tcp://:0 --bind ::1``: the endpoint listens on IPv6, says so in
    brackets, and a host opening the URL it prints is served."""
    from bus.scheme import open_robot_end

    end = open_robot_end("tcp://:0", time.monotonic_ns, bind="::1")
    try:
        assert end.host_url.startswith("tcp://[::1]:"), end.host_url
        assert "TCP [::1]:" in end.description
        robot = FakeRobot()

        def serve() -> None:
            end.poll(time.monotonic_ns(), robot.bus)
            robot.isr_all()

        with open_link(end.host_url) as link:
            link.attach_driver(serve)
            assert link.identify().units[6].kind == 2
    finally:
        end.close()


def test_an_ipv6_host_without_brackets_is_one_line() -> None:
    with pytest.raises(LinkError, match=r"in brackets: tcp://\[::1\]:5555"):
        open_link("tcp://::1:5555")


def test_the_tcp_host_sends_at_once_and_sees_the_robot_hang_up() -> None:
    """The host end of ``tcp://`` turns Nagle off (a request written while the last
    one's acknowledgement is out is sent at once, not held for it) and reads its
    socket directly: what the robot sent is read in the period's look, and the robot
    closing the connection is the link lost, in one line."""
    import socket

    from bus.ports import TcpServerPort

    server = TcpServerPort("127.0.0.1", 0)
    try:
        link = open_link(f"tcp://127.0.0.1:{server.address[1]}")
        assert isinstance(link, SerialLink)
        try:
            sock = link.port._socket
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            assert link._raw_fd == sock.fileno()
            deadline = time.monotonic() + 5
            while server.conn is None and time.monotonic() < deadline:
                server.in_waiting  # noqa: B018 - takes the connection in
                time.sleep(0.001)
            assert server.conn is not None
            assert link._read_unit(0) is None  # nothing sent yet: no wait, no error
            link._write_unit(b"\x00ping\x00")
            got = b""
            while len(got) < 6 and time.monotonic() < deadline:
                if server.in_waiting:
                    got += server.read(64)
            assert got == b"\x00ping\x00"
            server.write(b"pong")
            got = b""
            while len(got) < 4 and time.monotonic() < deadline:
                got += link._read_unit(0) or b""
            assert got == b"pong"
            server._drop()  # the robot hangs up
            with pytest.raises(LinkError, match="link lost: the connection was closed"):
                while time.monotonic() < deadline:
                    link._read_unit(0)
        finally:
            link.close()
    finally:
        server.close()
