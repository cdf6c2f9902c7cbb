"""URL options the libraries own: pyserial's and python-can's pass through, python-can's
configuration is honoured, a name neither knows is refused naming both lists, and every
check opens nothing."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import can
import pytest

from bus.errors import BusLoadWarning
from bus.link import check_url
from bus.link import open_link as _open_link
from bus.link_can import CanLink, python_can_options
from bus.link_serial import SerialLink
from bus.scheme import parse_url
from lucy_hil.errors import LinkError


def open_link(url: str) -> Any:
    """The link (its port or bus is read here)."""
    return _open_link(url)


@pytest.fixture
def can_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """python-can's configuration files replaced by one file of this test's (empty until
    written), its environment variables cleared."""
    path = tmp_path / "can.conf"
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(path)])
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(can, "rc", {})
    return path


# --- serial: pyserial's names --------------------------------------------------------------
def test_baudrate_is_pyserials_name_and_baud_its_alias() -> None:
    a = SerialLink.settings(parse_url("serial://loop://?baudrate=12000000"))
    b = SerialLink.settings(parse_url("serial://loop://?baud=12000000"))
    assert a == b and a.baudrate == 12_000_000
    with pytest.raises(LinkError, match="baud and baudrate are the same parameter"):
        check_url("serial://loop://?baud=6000000&baudrate=6000000")
    with open_link("serial://loop://?baudrate=12000000") as link:
        assert link.port.baudrate == 12_000_000


def test_pyserial_settings_reach_the_port() -> None:
    url = "serial://loop://?baudrate=12000000&parity=e&stopbits=1&rtscts=1&xonxoff=0"
    with open_link(url) as link:
        assert (link.port.parity, link.port.stopbits) == ("E", 1)
        assert link.port.rtscts is True and link.port.xonxoff is False
        assert link.port.timeout == 0  # the link's own, whatever the URL says


def test_a_parity_bit_and_stop_bits_count_in_the_load() -> None:
    # 8N1 at 4.28 Mbaud carries 2 kHz exactly; a parity bit makes it 11 bits a byte
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        assert check_url("serial://loop://?baudrate=4280000").load == pytest.approx(1.0)
    with pytest.raises(LinkError, match="11 bits a byte.*4708000 baud"):
        check_url("serial://loop://?baudrate=4280000&parity=E")
    with pytest.warns(BusLoadWarning, match="85.6 %"):
        report = check_url("serial://loop://?baudrate=6000000&parity=O&stopbits=2")
    assert report.load == pytest.approx(12 / 10 * 4.28 / 6)
    assert "12 bits a byte" in report.detail


def test_the_url_handlers_options_go_into_its_own_url() -> None:
    s = SerialLink.settings(parse_url("serial://socket://127.0.0.1:5555?logging=debug"))
    assert s.port == "socket://127.0.0.1:5555?logging=debug"
    with open_link("serial://loop://?logging=debug&baudrate=6000000") as link:
        assert link.port.portstr == "loop://?logging=debug"
        assert link.port.logger is not None  # pyserial's loop:// handler took the option
    # rfc2217's timeout is its negotiation's; a valueless option stays one
    s = SerialLink.settings(parse_url("serial://rfc2217://h:5?timeout=3&poll_modem"))
    assert s.port == "rfc2217://h:5?timeout=3&poll_modem="


@pytest.mark.parametrize(("url", "says"), [
    ("serial://loop://?loging=debug",
     r"unknown parameter loging; valid for serial://: rate_hz .*baudrate .*; passed to "
     r"pyserial \(its loop:// URL: logging\): bytesize, .*parity"),
    ("serial:///dev/ttyUSB0?logging=debug", r"unknown parameter logging; .*passed to "
     r"pyserial: bytesize"),
    ("serial:///dev/ttyUSB0?parity=X", "pyserial refuses the settings: Not a valid parity"),
    ("serial:///dev/ttyUSB0?stopbits=3", "pyserial refuses the settings"),
    ("serial:///dev/ttyUSB0?bytesize=7", "bytesize must be 8: COBS frames"),
    ("serial:///dev/ttyUSB0?timeout=1", "timeout is the link's own"),
    ("serial:///dev/ttyUSB0?rtscts=maybe", "rtscts must be 0 or 1"),
])
def test_serial_options_neither_knows_are_refused(url: str, says: str) -> None:
    with pytest.raises(LinkError, match=says):
        check_url(url)


def test_serial_checks_open_nothing() -> None:
    # no such device: the settings and the load are still checked, nothing is opened
    report = check_url("serial:///dev/lucy-hil-no-such-tty?baudrate=12000000&parity=E")
    assert report.load < 0.5
    with pytest.raises(LinkError, match="cannot open"):
        open_link("serial:///dev/lucy-hil-no-such-tty?baudrate=12000000&parity=E")


# --- CAN: python-can's names and configuration ---------------------------------------------
FD = "fd=1&data_bitrate=10000000"


def test_python_can_interface_options_pass_through(can_config: Path) -> None:
    # pcan reads f_clock_mhz from **kwargs; its documentation names it; no driver needed
    s = CanLink.settings(parse_url(f"can://pcan/PCAN_USBBUS1?{FD}&f_clock_mhz=80"))
    assert s.options == {"f_clock_mhz": 80} and s.fd and s.data_bitrate == 10_000_000
    assert "f_clock_mhz" in python_can_options("pcan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        check_url(f"can://pcan/PCAN_USBBUS1?{FD}&f_clock_mhz=80")  # opens nothing
        with open_link(f"can://virtual/opt-{id(s)}?{FD}&rx_queue_size=7") as link:
            assert link.bus.queue.maxsize == 7  # VirtualBus got it


def test_python_can_bit_timing_registers_build_the_timing(can_config: Path) -> None:
    s = CanLink.settings(parse_url(
        f"can://pcan/PCAN_USBBUS1?{FD}&f_clock=80000000&nom_brp=1&nom_tseg1=119&"
        f"nom_tseg2=40&nom_sjw=40&data_brp=1&data_tseg1=5&data_tseg2=2&data_sjw=2"))
    assert isinstance(s.options["timing"], can.BitTimingFd)
    assert s.options["timing"].nom_bitrate == 500_000


@pytest.mark.parametrize(("url", "says"), [
    ("can://virtual/x?rate_hz=100&fdx=1",
     r"unknown parameter fdx; valid for can://: rate_hz .*fd .*bitrate .*data_bitrate .*; "
     r"passed to python-can's virtual interface: .*preserve_timestamps, .*rx_queue_size"),
    ("can://pcan/PCAN_USBBUS1?f_clock_mz=80", r"unknown parameter f_clock_mz.*passed to "
     r"python-can's pcan interface: .*f_clock_mhz"),
    ("can://virtual/x?receive_own_messages=1", "receive_own_messages is the link's own"),
    ("can://virtual/x?channel=y", "the channel is the URL's target"),
])
def test_can_options_neither_knows_are_refused(can_config: Path, url: str, says: str) -> None:
    with pytest.raises(LinkError, match=says):
        check_url(url)


def test_python_can_config_file_is_honoured(can_config: Path) -> None:
    can_config.write_text("[default]\ninterface = socketcan\nchannel = can9\nfd = True\n"
                          "data_bitrate = 16000000\nrx_queue_size = 3\n"
                          "[lucy]\nbitrate = 500000\nfd = True\ndata_bitrate = 12000000\n")
    s = CanLink.settings(parse_url("can://virtual/x"))
    # the URL's interface and channel win; the rest comes from the file
    assert (s.interface, s.channel, s.fd, s.data_bitrate) == ("virtual", "x", True,
                                                              16_000_000)
    assert s.options == {"rx_queue_size": 3}
    with pytest.warns(BusLoadWarning, match="CAN FD 1/16 Mbit/s"):  # FD from the file
        assert CanLink.check(parse_url("can://virtual/x")).load < 1.0
    lucy = CanLink.settings(parse_url("can://virtual/x?config_context=lucy"))
    assert (lucy.bitrate, lucy.data_bitrate) == (500_000, 12_000_000)
    ignored = CanLink.settings(parse_url("can://virtual/x?ignore_config=1"))
    assert (ignored.fd, ignored.options) == (False, {})
    url = CanLink.settings(parse_url("can://virtual/x?fd=0"))
    assert not url.fd  # the URL wins over the file


def test_python_can_environment_is_honoured(can_config: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_BITRATE", "125000")
    monkeypatch.setenv("CAN_CONFIG", '{"fd": true, "data_bitrate": 8000000}')
    s = CanLink.settings(parse_url("can://virtual/x"))
    assert (s.interface, s.bitrate, s.fd, s.data_bitrate) == ("virtual", 125_000, True,
                                                              8_000_000)
    # the load check uses the configured bus: 125 kbit/s arbitration does not carry 2 kHz
    with pytest.raises(LinkError, match="refused"):
        check_url("can://virtual/x")
    monkeypatch.setenv("CAN_BITRATE", "fast")
    with pytest.raises(LinkError, match="bitrate .from python-can's configuration. must be"):
        check_url("can://virtual/x")
