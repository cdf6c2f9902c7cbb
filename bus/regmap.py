"""The dual-ported RAM word map: the one place both sides read it from.

Each unit on Lucy's 16-bit parallel bus owns a window of
:data:`UNIT_WINDOW_WORDS` 16-bit words in the bus address space; unit ``k``
starts at word address ``k * UNIT_WINDOW_WORDS`` (units 0-5 are the joint units,
unit 6 the sensor unit). Inside a window, word offsets are given below. All
registers are 16-bit words; a signed register holds a two's-complement int16.

Consistency (no torn reads), a seqlock in DPRAM words:

* the writer of a block writes its ``*_SEQ_BEGIN`` word first, then the data,
  then its ``*_SEQ`` word last, both with the same new sequence value;
* the reader reads ``*_SEQ``, then the data, then ``*_SEQ_BEGIN``; it accepts
  the block only when the two values are equal (and, for setpoints, differ
  from the last sequence it accepted). Any other outcome leaves the previous
  block in force.

The setpoint and configuration blocks are written by the host (through the
FX2 gateway); the telemetry and identity blocks are written by the unit.
Scaling of every register is stated beside it; :data:`JOINT_REGISTERS` and
:data:`SENSOR_REGISTERS` list them for the documentation and the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Version of this word map; a unit reports it in ``ID_REGMAP_VERSION`` and the
#: host refuses to run against a unit with another major version. 1.1 added each
#: foot's vertical ground force (SN_FY_LEFT, SN_FY_RIGHT) in words the sensor unit
#: left unused: a 1.0 reader of the sensor window sees what it always saw.
REGMAP_VERSION = 0x0101

#: Words per unit window on the parallel bus.
UNIT_WINDOW_WORDS = 256
#: Number of joint units and the bus index of the sensor unit.
N_JOINT_UNITS = 6
SENSOR_UNIT_INDEX = 6
N_UNITS = 7

#: Unit kinds reported in ``ID_KIND``.
KIND_JOINT = 1
KIND_SENSOR = 2

# --- Scaling shared by both sides -------------------------------------------------
#: Encoder: 2000 pulses/rev decoded 4x (paper §2) -> 8000 counts per revolution.
ENCODER_COUNTS_PER_REV = 8000
#: Radians per encoder count (0.045 deg).
RAD_PER_COUNT = 2.0 * math.pi / ENCODER_COUNTS_PER_REV
#: Pressure registers hold gauge pressure in mbar (1 mbar = 100 Pa).
PA_PER_MBAR = 100.0
#: Sensor-unit force registers: 0.1 N per LSB.
N_PER_FORCE_LSB = 0.1
#: Sensor-unit centre-of-pressure register: 0.1 mm per LSB.
M_PER_COP_LSB = 1e-4
#: Sensor-unit body-angle register: 1e-4 rad per LSB.
RAD_PER_BODY_ANGLE_LSB = 1e-4


# --- Identity block (unit -> host, constant after reset) -----------------------------
ID_MAGIC = 0x00  #: constant 0x4C55 ("LU")
ID_KIND = 0x01  #: KIND_JOINT or KIND_SENSOR
ID_UNIT = 0x02  #: bus index 0..6
ID_REGMAP_VERSION = 0x03  #: REGMAP_VERSION the firmware was built against
ID_FW_VERSION = 0x04  #: firmware build number
MAGIC_VALUE = 0x4C55

# --- Configuration block (host -> unit, written before enabling) -------------------
CFG_SEQ_BEGIN = 0x10
CFG_KP_Q = 0x11  #: local PI proportional gain, mbar per count, Q8.8 (signed)
CFG_KI_Q = 0x12  #: local PI integral gain, mbar per (count*s), Q4.12 of 1/s*dt (signed)
CFG_BB_CLOSE_MBAR = 0x13  #: bang-bang: |e| <= this closes the muscle (default 20)
CFG_BB_ONE_MBAR = 0x14  #: |e| > this opens one valve (default 25)
CFG_BB_ALL_MBAR = 0x15  #: |e| > this opens 2 inlets / 4 outlets (default 60)
CFG_SAFE_TIMEOUT_PERIODS = 0x16  #: stale periods before the safe state (default 20)
CFG_ENC_OFFSET = 0x17  #: encoder offset register: counts at the joint's zero (signed; 0 at reset)
CFG_P_MAX_MBAR = 0x18  #: desired-pressure clamp, gauge mbar (default 3500)
CFG_SEQ = 0x1F  #: written last

# --- Setpoint block (host -> unit, every 500 us period) -----------------------------
SP_SEQ_BEGIN = 0x20
SP_FLAGS = 0x21  #: bit field, SPF_*
SP_THETA_DES = 0x22  #: desired joint angle, counts (signed)
SP_PM_MBAR = 0x23  #: mean pressure pm, gauge mbar (signed), eqs. 5-6
SP_DP_MBAR = 0x24  #: delta-p from the host's delta-p unit, mbar (signed), eq. 7
SP_SEQ = 0x2F  #: written last

SPF_ENABLE = 1 << 0  #: run the pressure control (else all valves closed)
SPF_RESET_FAULTS = 1 << 1  #: leave the safe state / clear latched faults
SPF_PI_ENABLE = 1 << 2  #: apply the local PI correction (eq. 8)

# --- Telemetry block (unit -> host, every ISR) --------------------------------------
TM_SEQ_BEGIN = 0x40
TM_ANGLE = 0x41  #: joint angle, counts relative to the joint zero (signed)
TM_P1_CODE = 0x42  #: ADC code, muscle 1 (front / extensor), 12-bit
TM_P2_CODE = 0x43  #: ADC code, muscle 2 (rear / flexor), 12-bit
TM_P1_MBAR = 0x44  #: calibrated gauge pressure muscle 1, mbar (signed)
TM_P2_MBAR = 0x45  #: calibrated gauge pressure muscle 2, mbar (signed)
TM_P1_DES_MBAR = 0x46  #: p1_des after PI and clamp, mbar (signed)
TM_P2_DES_MBAR = 0x47  #: p2_des after PI and clamp, mbar (signed)
TM_VALVES = 0x48  #: valve port, VALVE_BIT_* layout
TM_STATUS = 0x49  #: status / fault bits, ST_*
TM_ISR_CYCLES = 0x4A  #: CPU cycles charged by the last ISR
TM_STALE_COUNT = 0x4B  #: consecutive periods without a fresh setpoint
TM_OVERRUN_COUNT = 0x4C  #: ISR overruns since reset (saturating)
TM_SEQ_ECHO = 0x4D  #: sequence of the setpoint block in force
TM_TICK = 0x4E  #: ISR tick counter (wraps)
TM_SEQ = 0x4F  #: written last

# --- Sensor unit telemetry (replaces TM_ANGLE..TM_VALVES in its window) ---------------
SN_FY = 0x41  #: vertical ground reaction force on the stance foot, 0.1 N (signed)
SN_FX = 0x42  #: horizontal ground reaction force, 0.1 N (signed)
SN_COP_X = 0x43  #: centre of pressure x, 0.1 mm from the ankle (signed)
SN_BODY_ANGLE = 0x44  #: absolute upper-body angle, 1e-4 rad (signed)
# Word map 1.1: each foot's vertical ground force (walking on the ground: touch-down).
SN_FY_LEFT = 0x45  #: vertical ground force on the left foot, 0.1 N (signed)
SN_FY_RIGHT = 0x46  #: vertical ground force on the right foot, 0.1 N (signed)

# --- Valve port bit layout (TM_VALVES and the unit's output port) -------------------
#: bits 0-1: muscle 1 inlets; bits 2-5: muscle 1 outlets;
#: bits 6-7: muscle 2 inlets; bits 8-11: muscle 2 outlets.
VALVES_PER_MUSCLE = 6
N_INLETS = 2
N_OUTLETS = 4
INLET_MASK = 0b000011  #: inlet bits within a muscle's 6-bit group
OUTLET_MASK = 0b111100  #: outlet bits within a muscle's 6-bit group

# --- Status bits (TM_STATUS) -------------------------------------------------------
ST_ENABLED = 1 << 0  #: pressure control running
ST_SAFE = 1 << 1  #: safe state (latched; all valves closed)
ST_STALE = 1 << 2  #: the setpoint in force is not fresh this period
ST_OVERRUN = 1 << 3  #: the last ISR overran its cycle budget
ST_SENSOR_FAULT_1 = 1 << 4  #: pressure sensor 1 at a rail for too long (latched)
ST_SENSOR_FAULT_2 = 1 << 5  #: pressure sensor 2 at a rail for too long (latched)
ST_ENCODER_FAULT = 1 << 6  #: encoder jump beyond plausibility (latched)
ST_CONFIG_BAD = 1 << 7  #: configuration block rejected
ST_PRESSURE_CLAMPED = 1 << 8  #: a desired pressure was clamped this period
ST_RESET = 1 << 9  #: unit reset since the last SPF_RESET_FAULTS
ST_COP_INVALID = 1 << 10  #: sensor unit: vertical force too small for a centre of pressure
#: The bits that say whether a joint unit runs: ``status & UP_STATUS_MASK == ST_ENABLED``
#: (enabled, neither reset nor safe). ``lucy-hil serve`` lets its stand go at the first
#: request it serves with every joint unit so; the host over a link reads the same.
UP_STATUS_MASK = ST_ENABLED | ST_RESET | ST_SAFE
#: The setpoint flags of a run: ``flags & RUN_SETPOINT_MASK == SPF_ENABLE`` (the control
#: enabled, no reset request). ``lucy-hil serve`` lets its stand go only after a request
#: that left every joint unit's setpoint so (and every joint unit running).
RUN_SETPOINT_MASK = SPF_ENABLE | SPF_RESET_FAULTS


def unit_up(status: int) -> bool:
    """Whether a joint unit's status word says it runs (:data:`UP_STATUS_MASK`)."""
    return status & UP_STATUS_MASK == ST_ENABLED


def run_setpoint(flags: int) -> bool:
    """Whether a joint unit's setpoint flags are a run's (:data:`RUN_SETPOINT_MASK`)."""
    return flags & RUN_SETPOINT_MASK == SPF_ENABLE


def unit_base(unit: int) -> int:
    """Word address of unit ``unit``'s window on the parallel bus."""
    if not 0 <= unit < N_UNITS:
        raise ValueError(f"unit must be 0..{N_UNITS - 1}, got {unit}")
    return unit * UNIT_WINDOW_WORDS


def muscle_valve_bits(port: int, muscle: int) -> int:
    """The 6-bit valve group of ``muscle`` (0 or 1) from a 12-bit port value."""
    return (port >> (VALVES_PER_MUSCLE * muscle)) & 0x3F


def to_int16(value: int) -> int:
    """Interpret a 16-bit word as a two's-complement int16."""
    value &= 0xFFFF
    return value - 0x10000 if value & 0x8000 else value


def to_word(value: int) -> int:
    """The 16-bit word holding int16 ``value`` (wraps; callers saturate first)."""
    return value & 0xFFFF


@dataclass(frozen=True)
class Register:
    """One register's documentation row."""

    offset: int
    name: str
    writer: str  # "host" or "unit"
    signed: bool
    unit: str


def _rows(prefixes: tuple[str, ...], writer_of: dict[str, str]) -> tuple[Register, ...]:
    rows = []
    for name, value in globals().items():
        if isinstance(value, int) and name.startswith(prefixes) and not name.startswith("SPF_"):
            prefix = name.split("_", 1)[0] + "_"
            doc_signed = name in _SIGNED
            rows.append(Register(value, name, writer_of[prefix], doc_signed, _UNITS.get(name, "")))
    return tuple(sorted(rows, key=lambda r: r.offset))


_SIGNED = {
    "CFG_KP_Q", "CFG_KI_Q", "CFG_ENC_OFFSET", "SP_THETA_DES", "SP_PM_MBAR", "SP_DP_MBAR",
    "TM_ANGLE", "TM_P1_MBAR", "TM_P2_MBAR", "TM_P1_DES_MBAR", "TM_P2_DES_MBAR",
    "SN_FY", "SN_FX", "SN_COP_X", "SN_BODY_ANGLE", "SN_FY_LEFT", "SN_FY_RIGHT",
}
_UNITS = {
    "CFG_KP_Q": "Q8.8 mbar/count", "CFG_KI_Q": "Q4.12", "CFG_BB_CLOSE_MBAR": "mbar",
    "CFG_BB_ONE_MBAR": "mbar", "CFG_BB_ALL_MBAR": "mbar", "CFG_SAFE_TIMEOUT_PERIODS": "periods",
    "CFG_ENC_OFFSET": "counts", "CFG_P_MAX_MBAR": "mbar", "SP_THETA_DES": "counts",
    "SP_PM_MBAR": "mbar", "SP_DP_MBAR": "mbar", "TM_ANGLE": "counts", "TM_P1_CODE": "code",
    "TM_P2_CODE": "code", "TM_P1_MBAR": "mbar", "TM_P2_MBAR": "mbar", "TM_P1_DES_MBAR": "mbar",
    "TM_P2_DES_MBAR": "mbar", "TM_ISR_CYCLES": "cycles", "TM_STALE_COUNT": "periods",
    "SN_FY": "0.1 N", "SN_FX": "0.1 N", "SN_COP_X": "0.1 mm", "SN_BODY_ANGLE": "1e-4 rad",
    "SN_FY_LEFT": "0.1 N", "SN_FY_RIGHT": "0.1 N",
}

#: Documentation rows for a joint unit's window.
JOINT_REGISTERS = _rows(("ID_", "CFG_", "SP_", "TM_"), {
    "ID_": "unit", "CFG_": "host", "SP_": "host", "TM_": "unit"})
#: Documentation rows for the sensor unit's window (identity, its telemetry).
SENSOR_REGISTERS = _rows(("ID_", "SN_"), {"ID_": "unit", "SN_": "unit"})
