"""Pressure ADC: the transfer function at both rails and mid-scale, the
firmware calibration, seeded noise, and the rail (sensor-fault) detection."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fw_helpers import gauge_pa, quiet_params, step, tm
from hypothesis import given
from hypothesis import strategies as st

from bus import regmap
from firmware_py.adc import PressureAdc, calibration_table, code_to_mbar
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import AdcParams, JointUnitParams, PressureCalibration

FS_PA = AdcParams().sensor_full_scale_pa


def quiet_adc(**kw: Any) -> PressureAdc:
    return PressureAdc(AdcParams(noise_sigma_pa=0.0, **kw), np.random.default_rng(0))


@pytest.mark.parametrize("p_abs_pa, code", [
    (-1e5, 0), (0.0, 0),  # bottom rail
    (FS_PA / 4096 * 0.99, 0), (FS_PA / 4096 * 1.01, 1),  # first transition at 1 LSB
    (FS_PA / 2, 2048),  # mid-scale
    (FS_PA / 2 - FS_PA / 4096 * 0.01, 2047),
    (FS_PA * 4095 / 4096 * 1.0001, 4095), (FS_PA, 4095), (2 * FS_PA, 4095),  # top rail
])
def test_transfer_function(p_abs_pa: float, code: int) -> None:
    assert quiet_adc().convert(p_abs_pa) == code


def test_open_input_reads_the_bottom_rail() -> None:
    assert quiet_adc().convert(float("nan")) == 0
    assert quiet_adc().convert(float("inf")) == 4095


def test_lsb_is_about_1_7_mbar() -> None:
    assert quiet_adc().lsb_pa == pytest.approx(FS_PA / 4096)
    assert 168.0 < quiet_adc().lsb_pa < 169.0


def test_amplifier_gain_and_offset() -> None:
    # 20 % more gain: mid-scale pressure reads 20 % higher; a 0.1 V offset adds 82 codes.
    assert quiet_adc(amp_gain=60.0).convert(FS_PA / 2) == int(2048 * 1.2)
    assert quiet_adc(amp_offset_v=0.1).convert(FS_PA / 2) == 2048 + int(0.1 / 5.0 * 4096)
    assert quiet_adc(amp_offset_v=0.1).convert(0.0) == int(0.1 / 5.0 * 4096)


@given(st.floats(-2e5, 1.5e6), st.floats(-2e5, 1.5e6))
def test_transfer_is_monotonic_and_bounded(a: float, b: float) -> None:
    adc = quiet_adc()
    lo, hi = sorted((a, b))
    assert 0 <= adc.convert(lo) <= adc.convert(hi) <= 4095


def test_calibration_within_one_mbar_of_float_for_every_code() -> None:
    adc = AdcParams()
    cal = PressureCalibration()
    mbar_per_code = 1.0 / adc.codes_per_pa / 100.0
    table = calibration_table(cal, adc.max_code)
    assert len(table) == 4096
    for code in range(4096):
        expected = (code + 0.5) * mbar_per_code - 1013.25
        assert abs(table[code] - expected) <= 1.0, code
        assert table[code] == code_to_mbar(code, cal)


def test_round_trip_gauge_pressure() -> None:
    adc = quiet_adc()
    cal = PressureCalibration()
    for mbar in (0, 500, 2000, 3500):
        measured = code_to_mbar(adc.convert(gauge_pa(mbar)), cal)
        assert abs(measured - mbar) <= 2  # half an LSB of quantisation + 1 mbar


def test_noise_is_seeded_and_within_accuracy() -> None:
    p = AdcParams()
    a = PressureAdc(p, np.random.default_rng(42))
    b = PressureAdc(p, np.random.default_rng(42))
    c = PressureAdc(p, np.random.default_rng(43))
    xs = [a.convert(FS_PA / 2) for _ in range(5000)]  # crosses a noise-block refill
    assert xs == [b.convert(FS_PA / 2) for _ in range(5000)]
    assert xs != [c.convert(FS_PA / 2) for _ in range(5000)]
    sigma_mbar = float(np.std(xs)) * a.lsb_pa / 100.0
    assert 5.5 < sigma_mbar < 8.0  # 6.67 mbar configured, plus quantisation
    # Floor quantisation: at the 2047|2048 transition the mean code is 2047.5.
    assert abs(float(np.mean(xs)) - 2047.5) < 0.2


def _unit_at(p1_abs_pa: float, p2_abs_pa: float, n: int) -> JointUnit:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    pins = JointPins(0.0, p1_abs_pa, p2_abs_pa)
    for _ in range(n):
        step(unit, pins)
    return unit


def test_register_level_codes_in_telemetry() -> None:
    unit = _unit_at(FS_PA / 2, gauge_pa(2000.0), 1)
    assert tm(unit, regmap.TM_P1_CODE) == 2048
    assert tm(unit, regmap.TM_P1_MBAR, signed=True) == code_to_mbar(2048, PressureCalibration())
    assert abs(tm(unit, regmap.TM_P2_MBAR, signed=True) - 2000) <= 2
    assert not unit.status & (regmap.ST_SENSOR_FAULT_1 | regmap.ST_SENSOR_FAULT_2)


@pytest.mark.parametrize("p_abs_pa, code", [(0.0, 0), (FS_PA * 1.2, 4095)])
def test_rail_latches_sensor_fault_after_a_few_samples(p_abs_pa: float, code: int) -> None:
    n = AdcParams().rail_fault_samples
    unit = _unit_at(p_abs_pa, gauge_pa(1000.0), n - 1)
    assert tm(unit, regmap.TM_P1_CODE) == code
    assert not unit.status & regmap.ST_SENSOR_FAULT_1  # a few samples are tolerated
    step(unit, JointPins(0.0, p_abs_pa, gauge_pa(1000.0)))
    assert unit.status & regmap.ST_SENSOR_FAULT_1
    assert not unit.status & regmap.ST_SENSOR_FAULT_2
    assert unit.status & regmap.ST_SAFE


def test_stuck_code_fault_injection() -> None:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    pins = JointPins(0.0, gauge_pa(1000.0), gauge_pa(1000.0))
    unit.faults.stick_sensor(1, 4095)
    for _ in range(JointUnitParams().adc.rail_fault_samples):
        step(unit, pins)
    assert tm(unit, regmap.TM_P2_CODE) == 4095
    assert unit.status & regmap.ST_SENSOR_FAULT_2
    assert not unit.status & regmap.ST_SENSOR_FAULT_1


def test_unit_converts_like_the_reference_adc_with_the_same_noise_stream() -> None:
    """The joint unit's compiled ISR samples its pressures with PressureAdc's
    transfer and noise stream (same seed: same codes, across block refills)."""
    params = JointUnitParams()
    unit = JointUnit(params, 0, np.random.default_rng(7))
    ref = PressureAdc(params.adc, np.random.default_rng(7))
    rng = np.random.default_rng(1)
    for _ in range(2100):  # 4200 draws: crosses a block of NOISE_BLOCK
        p1, p2 = rng.uniform(0.9e5, 5e5, 2)
        pins = JointPins(0.0, float(p1), float(p2))
        step(unit, pins)
        assert (tm(unit, regmap.TM_P1_CODE), tm(unit, regmap.TM_P2_CODE)) == (
            ref.convert(float(p1)), ref.convert(float(p2)))
