"""Every firmware number in one place: frozen dataclasses, SI units in the names.

Sources: ``reference/lucy-parameters.md`` and the paper (Verrelst et al. 2005,
§2 and §3.4). A field marked *substitute* is an engineering choice made here
because no public source gives it; a scenario may override any field (see
:func:`with_overrides`), and unknown keys are errors.

Fixed-point formats used by the firmware (two's complement, saturating). ``Qm.n``
counts all bits: m integer bits including the sign, n fractional bits, as
``bus.regmap`` writes it (``Q8.8`` is a 16-bit word with 8 fractional bits).

========================  ==========  =================================================
quantity                  format      meaning of one LSB
========================  ==========  =================================================
pressures                 Q16.0       1 mbar, gauge (``p_gauge_mbar``)
joint angle (telemetry)   Q16.0       1 encoder count = 2*pi/8000 rad (0.045 deg)
extended position         int32       1 count (firmware-internal)
``kp_q8``                 Q8.8        1/256 mbar per count                 (eq. 8)
``ki_q12``                Q4.12       1/4096 mbar per (count * period) = Ki * dt_local
PI integrator             Q20.12      1/4096 mbar, in 32 bits, clamped (anti-windup)
PI sum                    36-bit AM   the CPU16 MAC accumulator: never overflows
pressure calibration      Q2.14       1/16384 mbar per ADC code (unsigned)
========================  ==========  =================================================

"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from bus import regmap
from bus.params import DpramParams
from firmware_py.fixed import INT16_MAX, INT16_MIN
from lucy_hil.errors import ParameterError

#: Standard atmosphere, Pa (the plant's P_atm; the firmware's calibration assumes it).
P_ATM_PA = 101_325.0
#: 100 psi in Pa: the CPC100's absolute full scale (substitute range, lucy-parameters.md).
PSI100_PA = 689_475.729

#: Local control sampling time Delta t_local (paper §3.4, eq. 8).
DT_LOCAL_S = 0.5e-3


#: A torn DPRAM block (the gateway mid-write) is read again this many times, at once
#: (firmware_py.dpram.read_seqlocked_into). Two are always enough: one attempt (SEQ, the
#: data, SEQ_BEGIN; 4 setpoint words) takes the CPU 4.3 us, the gateway's whole block
#: write 1.25 us, so the attempt after a torn one can at worst read SEQ just before the
#: writer's last word, and the one after that reads the finished block.
SEQLOCK_READ_RETRIES = 2


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise ParameterError(what)


@dataclass(frozen=True)
class CpuParams:
    """The CPU16 core and its periodic interrupt timer."""

    #: CPU16 system clock (substitute: the family's rated 16.78 MHz), Hz.
    clock_hz: int = 16_780_000
    #: Periodic interrupt period: 2 kHz (paper §3), ns.
    isr_period_ns: int = 500_000
    #: Crystal error, parts per million; > 0 runs fast (shorter periods, faster CPU).
    crystal_ppm: float = 0.0
    #: Time from reset to the first periodic interrupt (substitute: C start-up,
    #: peripheral set-up, DPRAM identity block), ns.
    boot_ns: int = 1_000_000

    def __post_init__(self) -> None:
        _check(self.clock_hz > 0 and self.isr_period_ns > 0, "clock and period must be > 0")
        _check((self.clock_hz * self.isr_period_ns) % 1_000_000_000 == 0,
               "isr_period_ns must be a whole number of CPU cycles")
        _check(abs(self.crystal_ppm) < 10_000.0, "crystal_ppm must be within +/-10000")
        _check(self.boot_ns >= 0, "boot_ns must be >= 0")

    @property
    def budget_cycles(self) -> int:
        """CPU cycles per ISR period (8390 at 16.78 MHz and 500 us)."""
        return self.clock_hz * self.isr_period_ns // 1_000_000_000

    @property
    def crystal_ppb(self) -> int:
        """Crystal error in integer parts per billion (what the integer clock uses)."""
        return round(self.crystal_ppm * 1000.0)


@dataclass(frozen=True)
class CostTable:
    """CPU16 cycles charged per operation of the ISR (all *substitute* estimates).

    Figures are for compiled C on the CPU16 at zero wait states for internal
    RAM, with the DPRAM on the external bus (two wait states). They include the
    compiler's load/store overhead, so they are larger than the bare
    instruction counts of the CPU16 reference manual (e.g. EMUL is 10 cycles,
    a 16-bit extended load 6).
    """

    isr_entry: int = 40  #: interrupt acknowledge, stacking, C prologue
    isr_exit: int = 32  #: epilogue and RTI
    qspi_start: int = 48  #: load the QSPI command queue (2 transfers) and start it
    qspi_read: int = 14  #: per channel: read a receive-RAM word, mask 12 bits
    adc_scale: int = 40  #: per channel: code -> mbar (EMUL, shift, offset), rail check
    qdec_read: int = 24  #: read the TPU QDEC count, 16-bit delta, 32-bit extension
    enc_check: int = 14  #: plausibility of the count step
    dpram_read: int = 12  #: per word: external-bus read of the DPRAM
    dpram_write: int = 12  #: per word: external-bus write of the DPRAM
    seq_check: int = 12  #: compare a sequence word with the last accepted one
    setpoint_unpack: int = 30  #: copy the accepted setpoint block
    config_apply: int = 180  #: validate and copy a configuration block (rare)
    supervisor: int = 44  #: stale count, safe-state machine, status word
    pi_step: int = 100  #: eq. 8: two MACs, integrator clamp, round, saturate
    pressure_des: int = 56  #: eqs. 5-6 with the PI term, saturation, clamp 0..p_max
    bang_bang: int = 46  #: per muscle: error, |e|, level compares, action table
    interlock: int = 22  #: inlet/outlet exclusion check on the port value
    port_write: int = 8  #: store to the valve port data register
    telemetry_pack: int = 80  #: build the telemetry words
    sensor_channel: int = 60  #: sensor unit, per channel: read, scale to register LSB

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check(getattr(self, f.name) >= 0, f"cost {f.name} must be >= 0")

    def scaled(self, factor: float) -> CostTable:
        """This table with every cost multiplied by ``factor`` (for overrun tests)."""
        return CostTable(**{f.name: math.ceil(getattr(self, f.name) * factor)
                            for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class AdcParams:
    """One pressure channel: CPC100 absolute sensor, amplifier, 12-bit serial ADC."""

    #: Sensor's absolute full scale, Pa (substitute: 0-100 psi absolute).
    sensor_full_scale_pa: float = PSI100_PA
    #: Bridge output span over the full scale, V (substitute).
    sensor_span_v: float = 0.100
    #: Amplifier gain (substitute: 0-100 mV -> 0-5 V, the range over the code).
    amp_gain: float = 50.0
    #: Amplifier output offset, V (substitute).
    amp_offset_v: float = 0.0
    #: ADC reference voltage, V.
    vref_v: float = 5.0
    #: Converter resolution, bits (paper: 12-bit serial).
    bits: int = 12
    #: Gaussian noise referred to the input, Pa (substitute: 3 sigma = 20 mbar,
    #: the paper's accuracy).
    noise_sigma_pa: float = 667.0
    #: Conversion time after the sample, ns (substitute: serial 12-bit SAR).
    conversion_ns: int = 10_000
    #: QSPI serial clock period, ns (substitute: 2.1 MHz), 16 bits per channel.
    qspi_bit_ns: int = 477
    #: Consecutive samples at a rail code that latch a sensor fault ("a few").
    rail_fault_samples: int = 5

    def __post_init__(self) -> None:
        _check(self.sensor_full_scale_pa > 0 and self.sensor_span_v > 0, "sensor span > 0")
        _check(self.amp_gain > 0 and self.vref_v > 0, "amp_gain and vref_v must be > 0")
        _check(1 <= self.bits <= 16, "bits must be 1..16")
        _check(self.noise_sigma_pa >= 0, "noise_sigma_pa must be >= 0")
        _check(self.conversion_ns >= 0 and self.qspi_bit_ns >= 0, "ADC times must be >= 0")
        _check(self.rail_fault_samples >= 1, "rail_fault_samples must be >= 1")

    @property
    def max_code(self) -> int:
        return (1 << self.bits) - 1

    @property
    def codes_per_pa(self) -> float:
        """Slope of the ideal transfer function, codes per Pa absolute."""
        return (self.sensor_span_v * self.amp_gain / self.sensor_full_scale_pa
                / self.vref_v * (1 << self.bits))

    @property
    def offset_codes(self) -> float:
        """Amplifier offset in codes."""
        return self.amp_offset_v / self.vref_v * (1 << self.bits)

    @property
    def latency_ns(self) -> int:
        """From the QSPI start (sample instant) to both results in receive RAM."""
        return self.conversion_ns + 2 * 16 * self.qspi_bit_ns


@dataclass(frozen=True)
class PressureCalibration:
    """The firmware's constants turning an ADC code into gauge mbar.

    ``p_gauge_mbar = ((2*(code - offset_code) + 1) * scale_q14 + 2**14) >> 15
    - atm_mbar``: the code's mid-point, scaled by ``scale_q14`` (Q2.14 mbar per
    code), rounded, minus the atmosphere the firmware assumes. The default
    matches the nominal :class:`AdcParams`; a scenario that changes the
    hardware but not this models a calibration error.
    """

    scale_q14: int = 27_579  #: 1.68329 mbar/code = 6894.76 mbar / 4096, Q2.14
    offset_code: int = 0  #: amplifier offset, codes
    atm_mbar: int = 1013  #: atmospheric pressure assumed by the firmware, mbar

    def __post_init__(self) -> None:
        _check(0 < self.scale_q14 <= 0xFFFF, "scale_q14 must be 1..65535")


def nominal_calibration(adc: AdcParams) -> PressureCalibration:
    """The calibration an ideal factory calibration of ``adc`` would store."""
    mbar_per_code = 1.0 / adc.codes_per_pa / 100.0
    return PressureCalibration(scale_q14=round(mbar_per_code * (1 << 14)),
                               offset_code=round(adc.offset_codes),
                               atm_mbar=round(P_ATM_PA / 100.0))


@dataclass(frozen=True)
class EncoderParams:
    """HEDM-6540 incremental encoder on the TPU quadrature decoder (paper §2)."""

    #: 2000 pulses per revolution decoded 4x.
    counts_per_rev: int = regmap.ENCODER_COUNTS_PER_REV
    #: Where the disc sits within a count at joint angle 0, in counts, [0, 1)
    #: (substitute: mid-count, so that the joint zero is not on an edge).
    phase_counts: float = 0.5
    #: Largest plausible count step per ISR; a larger one latches
    #: ST_ENCODER_FAULT (substitute: 40 counts / 0.5 ms = 63 rad/s).
    max_step_counts: int = 40

    def __post_init__(self) -> None:
        _check(self.counts_per_rev > 0, "counts_per_rev must be > 0")
        _check(0.0 <= self.phase_counts < 1.0, "phase_counts must be in [0, 1)")
        _check(0 < self.max_step_counts < 0x8000, "max_step_counts must be 1..32767")


def kp_q8(kp_mbar_per_count: float) -> int:
    """Kp of eq. 8 (mbar per count) in the firmware's Q8.8 register format."""
    return _q16(kp_mbar_per_count * 256.0, "kp")


def ki_q12(ki_mbar_per_count_s: float, dt_s: float = DT_LOCAL_S) -> int:
    """Ki of eq. 8 (mbar per count per second) as Ki*dt_local in Q4.12."""
    return _q16(ki_mbar_per_count_s * dt_s * 4096.0, "ki")


def _q16(x: float, name: str) -> int:
    q = round(x)
    _check(INT16_MIN <= q <= INT16_MAX, f"{name} does not fit its 16-bit Q format")
    return q


@dataclass(frozen=True)
class ControlParams:
    """Firmware defaults of the local control (paper §3.4); the host may override
    most of them through the configuration block (``CFG_*``)."""

    #: Bang-bang reaction levels, mbar (paper: 20, 25, 60; the lab site's 15/20/60
    #: is the same scheme). |e| <= close: muscle closed; |e| > one: one valve;
    #: |e| > all: 2 inlets / 4 outlets; between close and one the last action holds.
    bb_close_mbar: int = 20
    bb_one_mbar: int = 25
    bb_all_mbar: int = 60
    #: Local PI gains (eq. 8) in register format. *substitute* values. Sign: eq. 8
    #: uses (theta - theta_des) and eqs. 5-6 add the correction to p1, so a joint
    #: whose muscle 1 increases theta needs negative gains.
    kp_q8: int = -512  # -2 mbar/count
    ki_q12: int = -41  # -20 mbar/(count s) * 0.5 ms
    #: Integrator clamp (anti-windup), mbar (substitute).
    pi_i_limit_mbar: int = 500
    #: Desired-pressure clamp, gauge mbar: default and hard limit (paper: 3.5 bar).
    p_max_mbar: int = 3500
    p_max_limit_mbar: int = 3500
    #: Periods without a fresh setpoint before the safe state (10 ms).
    safe_timeout_periods: int = 20
    #: Encoder offset register default: counts at the joint's zero.
    enc_offset_counts: int = 0

    def __post_init__(self) -> None:
        _check(0 <= self.bb_close_mbar <= self.bb_one_mbar <= self.bb_all_mbar <= INT16_MAX,
               "bang-bang levels must satisfy 0 <= close <= one <= all")
        for name in ("kp_q8", "ki_q12", "enc_offset_counts"):
            _check(INT16_MIN <= getattr(self, name) <= INT16_MAX, f"{name} must fit int16")
        _check(0 <= self.pi_i_limit_mbar <= INT16_MAX, "pi_i_limit_mbar must be 0..32767")
        _check(0 < self.p_max_limit_mbar <= INT16_MAX, "p_max_limit_mbar must be 1..32767")
        _check(0 < self.p_max_mbar <= self.p_max_limit_mbar, "p_max_mbar must be 1..limit")
        _check(1 <= self.safe_timeout_periods <= 0xFFFF, "safe_timeout_periods must be 1..65535")


@dataclass(frozen=True)
class JointUnitParams:
    """Everything one joint unit needs."""

    cpu: CpuParams = field(default_factory=CpuParams)
    cost: CostTable = field(default_factory=CostTable)
    adc: AdcParams = field(default_factory=AdcParams)
    calibration: PressureCalibration = field(
        default_factory=lambda: nominal_calibration(AdcParams()))
    encoder: EncoderParams = field(default_factory=EncoderParams)
    control: ControlParams = field(default_factory=ControlParams)
    dpram: DpramParams = field(default_factory=DpramParams)
    #: Firmware build number reported in ID_FW_VERSION.
    fw_version: int = 1


@dataclass(frozen=True)
class SensorNoise:
    """Seeded Gaussian noise of the sensor unit's channels (all *substitute*)."""

    force_sigma_n: float = 0.5
    cop_sigma_m: float = 0.5e-3
    body_angle_sigma_rad: float = 2e-4

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check(getattr(self, f.name) >= 0, f"{f.name} must be >= 0")


@dataclass(frozen=True)
class SensorUnitParams:
    """Lucy's seventh controller: ground force, centre of pressure, body angle."""

    cpu: CpuParams = field(default_factory=CpuParams)
    cost: CostTable = field(default_factory=CostTable)
    dpram: DpramParams = field(default_factory=DpramParams)
    noise: SensorNoise = field(default_factory=SensorNoise)
    #: Below this vertical force the centre of pressure is undefined (substitute), N.
    cop_min_fy_n: float = 5.0
    fw_version: int = 1

    def __post_init__(self) -> None:
        _check(self.cop_min_fy_n >= 0, "cop_min_fy_n must be >= 0")


P = TypeVar("P")


def with_overrides(params: P, overrides: Mapping[str, Any]) -> P:
    """A copy of the frozen dataclass ``params`` with ``overrides`` applied.

    Nested dataclasses take nested mappings. An unknown key raises
    :class:`~lucy_hil.errors.ParameterError` naming the valid ones.
    """
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        raise ParameterError(f"not a parameter dataclass: {params!r}")
    names = {f.name for f in dataclasses.fields(params)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            raise ParameterError(
                f"unknown key {key!r} for {type(params).__name__}; valid: {sorted(names)}")
        current = getattr(params, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            changes[key] = with_overrides(current, value)
        else:
            changes[key] = value
    return dataclasses.replace(params, **changes)  # type: ignore[type-var]
