"""Every constant of the bus package, in one place.

Numbers from ``reference/lucy-parameters.md`` are cited; a line marked
**substitute** is an engineering choice made here because no public source
gives the value (docs/protocol.md lists them again). Times are integer
nanoseconds, rates in Hz, bit rates in bit/s.
"""

from __future__ import annotations

from dataclasses import dataclass

from lucy_hil.errors import ParameterError

# --- Protocol ------------------------------------------------------------------------
#: Protocol version byte: major in the high nibble, minor in the low nibble (v2.0).
#: A receiver accepts any minor of its own major; another major is a version error.
#: 2.0: TELEMETRY's sensor block grew by the feet's forces (word map 1.1), so a 1.x
#: receiver, which checks a type's exact length, could not take it: a new major.
PROTOCOL_VERSION = 0x20
PROTOCOL_MAJOR = PROTOCOL_VERSION >> 4

#: Control period of host and units (paper §3: both run at 2000 Hz).
RATE_HZ = 2000
PERIOD_NS = 1_000_000_000 // RATE_HZ

#: Sequence numbers: a frame whose sequence is at most this many behind the newest
#: accepted one is a late (reordered) frame and dropped, however many come; a jump
#: further back is taken as the peer restarting (a resync): accepted and counted. A
#: peer that restarts with numbers just behind its old ones re-syncs through IDENT
#: (docs/protocol.md §7).
REORDER_WINDOW = 16
#: IDENT_REQUESTs :meth:`bus.link.Link.identify` sends before it gives up: a first one
#: lost (say, to a line in a state nobody foresaw) does not end the session.
IDENTIFY_ATTEMPTS = 2
#: A serial host starting a session discards its input twice, this far apart, so that
#: the end of a reply the robot had queued for a host that died (written as soon as the
#: emptied buffer has room: the robot polls every 125 us) goes too.
SESSION_SETTLE_NS = 2_000_000
#: First sequence number a sender uses (never 0: a DPRAM powers up with its
#: sequence words at 0, and a unit ignores a block whose sequence it already holds).
FIRST_SEQ = 1

#: Bus load above this fraction draws a :class:`BusLoadWarning`; above 1.0 a link
#: refuses to open.
LOAD_WARN = 0.70
LOAD_LIMIT = 1.00

# --- FX2 USB (lucy-parameters.md, "USB") ---------------------------------------------
#: High-speed bulk max packet size.
HS_BULK_PACKET = 512
#: USB 2.0 high-speed microframe.
MICROFRAME_NS = 125_000
#: USB 2.0 allows at most 13 bulk packets of 512 B in one microframe.
MAX_BULK_PACKETS_PER_MICROFRAME = 13
#: EP2 (OUT) and EP6 (IN) quad-buffered: 2 x 4 x 512 B use the FX2's whole 4 KB.
FX2_FIFO_BUFFERS = 4
#: FX2 8051 core: 48 MHz, 4 clocks per machine cycle -> 83.33 ns (= 250/3 ns).
FX2_CYCLE_NS_NUM = 250
FX2_CYCLE_NS_DEN = 3
#: **substitute** FX2 firmware cost of handling one transfer (header checks,
#: dispatch, GPIF set-up), machine cycles.
FX2_CYCLES_PER_FRAME = 200
#: **substitute** table-driven CRC-16 on the 8051 with both data pointers:
#: 8 machine cycles per byte (667 ns), paid on the OUT frame and on the IN frame.
FX2_CYCLES_PER_CRC_BYTE = 8

# --- 16-bit parallel bus -------------------------------------------------------------
#: **substitute** one GPIF word cycle to a unit's DPRAM: 12 IFCLK periods at
#: 48 MHz (address set-up, chip-select decode, 55 ns DPRAM access, hold).
BUS_CYCLE_NS = 250
#: **substitute** a cycle to an unpopulated address ends by the GPIF ready
#: time-out instead of the DPRAM's ready line.
BUS_ERROR_NS = 1_000
#: Value a read of an unpopulated address returns (the data lines are pulled up).
BUS_FLOAT_WORD = 0xFFFF
#: Seqlock: times the gateway re-reads a telemetry block that changed under it.
SEQLOCK_RETRIES = 1

# --- Serial --------------------------------------------------------------------------
#: 8N1: start bit, 8 data bits, stop bit.
SERIAL_BITS_PER_BYTE = 10
#: **substitute** default baud of ``serial://``: 8 Mbaud, which FTDI high-speed
#: bridges (FT232H, FT2232H: 12 MHz / 1.5) run; the full 2 kHz schedule needs
#: 4.28 Mbaud (protocol 2.0). It was 6 Mbaud (exactly 70 % of protocol 1.0's
#: schedule, the warning limit): the feet's forces in TELEMETRY would have pushed it
#: past the limit. A link refuses a baud too slow for its schedule and says what it needs.
SERIAL_DEFAULT_BAUD = 8_000_000

# --- TCP -----------------------------------------------------------------------------
#: A connected host that sent nothing for this long is taken for gone when another
#: connects (a half-open connection whose machine vanished); within it the newcomer is
#: refused (one host at a time). 2000 periods: a running host sends every 0.5 ms.
TCP_HOST_SILENT_NS = 1_000_000_000
#: While a host is connected, the endpoint looks for a newcomer (to refuse it, or to
#: take it in for a silent host) at most this often rather than at every poll: an
#: ``accept`` that finds nobody costs a system call and an exception, and serve polls
#: ~10 000 times a second. With no host connected it looks at every poll.
TCP_ACCEPT_EVERY_NS = 1_000_000

# --- CAN -----------------------------------------------------------------------------
#: Classic CAN and the CAN FD arbitration phase (ISO 11898-1 maximum).
CAN_DEFAULT_BITRATE = 1_000_000
#: **substitute** CAN FD data phase: 5 Mbit/s, what ISO 11898-2:2016 transceivers
#: are specified for (8 Mbit/s needs SIC transceivers).
CAN_DEFAULT_DATA_BITRATE = 5_000_000


def fx2_cycles_ns(cycles: int) -> int:
    """Duration of ``cycles`` FX2 machine cycles, ns (rounded down)."""
    return cycles * FX2_CYCLE_NS_NUM // FX2_CYCLE_NS_DEN


@dataclass(frozen=True)
class Fx2Timing:
    """Timing of the emulated FX2 (see docs/protocol.md, "FX2 timing").

    ``fifo_buffers``: 512-byte buffers of EP2 (OUT) and of EP6 (IN), 2-4.
    ``packets_per_microframe``: bulk packets the host controller moves per
    direction per microframe. The CPU costs are FX2 machine cycles.
    """

    fifo_buffers: int = FX2_FIFO_BUFFERS
    packets_per_microframe: int = MAX_BULK_PACKETS_PER_MICROFRAME
    cycles_per_frame: int = FX2_CYCLES_PER_FRAME
    cycles_per_crc_byte: int = FX2_CYCLES_PER_CRC_BYTE

    def __post_init__(self) -> None:
        if not 2 <= self.fifo_buffers <= 4:
            raise ParameterError(f"FX2 fifo_buffers must be 2..4, got {self.fifo_buffers}")
        if not 1 <= self.packets_per_microframe <= MAX_BULK_PACKETS_PER_MICROFRAME:
            raise ParameterError(
                f"packets_per_microframe must be 1..{MAX_BULK_PACKETS_PER_MICROFRAME}, "
                f"got {self.packets_per_microframe}")
        if self.cycles_per_frame < 0 or self.cycles_per_crc_byte < 0:
            raise ParameterError("FX2 cycle costs must be >= 0")

    def frame_cost_ns(self, n_bytes: int) -> int:
        """FX2 CPU time to check (or build) a frame of ``n_bytes``, ns."""
        return fx2_cycles_ns(self.cycles_per_frame + self.cycles_per_crc_byte * n_bytes)


@dataclass(frozen=True)
class BusTiming:
    """Timing of the 16-bit parallel bus: word cycle and bus-error cycle, ns."""

    cycle_ns: int = BUS_CYCLE_NS
    error_ns: int = BUS_ERROR_NS
    period_ns: int = PERIOD_NS

    def __post_init__(self) -> None:
        if self.cycle_ns <= 0 or self.error_ns <= 0 or self.period_ns <= 0:
            raise ParameterError(
                f"bus timing must be positive: cycle_ns={self.cycle_ns}, "
                f"error_ns={self.error_ns}, period_ns={self.period_ns}")


@dataclass(frozen=True)
class DpramParams:
    """The dual-ported RAM between a unit and the parallel bus (:mod:`bus.dpram`)."""

    #: One access cycle, ns: two accesses to the same word closer than this
    #: contend and the later side waits on BUSY (substitute: a 120 ns cycle).
    cycle_ns: int = 120

    def __post_init__(self) -> None:
        if self.cycle_ns < 1:
            raise ParameterError(f"DpramParams.cycle_ns must be >= 1, got {self.cycle_ns}")
