"""The firmware parameters: the numbers of lucy-parameters.md, validation, overrides."""

from __future__ import annotations

import dataclasses

import pytest

from bus import regmap
from firmware_py.params import (
    AdcParams,
    ControlParams,
    CostTable,
    CpuParams,
    JointUnitParams,
    ki_q12,
    kp_q8,
    nominal_calibration,
    with_overrides,
)
from lucy_hil.errors import ParameterError


def test_budget_is_8390_cycles_per_500_us() -> None:
    cpu = CpuParams()
    assert cpu.clock_hz == 16_780_000
    assert cpu.isr_period_ns == 500_000
    assert cpu.budget_cycles == 8390


def test_reference_numbers() -> None:
    p = JointUnitParams()
    assert (p.control.bb_close_mbar, p.control.bb_one_mbar, p.control.bb_all_mbar) == (20, 25, 60)
    assert p.control.safe_timeout_periods == 20  # 10 ms at 2 kHz
    assert p.control.p_max_mbar == 3500
    assert p.encoder.counts_per_rev == regmap.ENCODER_COUNTS_PER_REV == 8000
    assert p.adc.bits == 12 and p.adc.max_code == 4095
    assert p.adc.sensor_full_scale_pa == pytest.approx(100 * 6894.757, rel=1e-6)
    # Noise: 3 sigma within the paper's ~20 mbar accuracy.
    assert 3 * p.adc.noise_sigma_pa <= 2000.0 + 1.0


def test_default_calibration_is_the_nominal_one() -> None:
    assert JointUnitParams().calibration == nominal_calibration(AdcParams())


def test_gain_conversions() -> None:
    assert kp_q8(-2.0) == -512
    assert ki_q12(1000.0) == round(1000.0 * 0.5e-3 * 4096)
    with pytest.raises(ParameterError):
        kp_q8(200.0)  # beyond Q8.8


@pytest.mark.parametrize("bad", [
    {"bb_close_mbar": 30},  # close > one
    {"bb_all_mbar": 24},  # all < one
    {"p_max_mbar": 4000},  # beyond the 3.5 bar limit
    {"safe_timeout_periods": 0},
    {"kp_q8": 40000},
])
def test_control_params_are_validated(bad: dict[str, int]) -> None:
    with pytest.raises(ParameterError):
        dataclasses.replace(ControlParams(), **bad)


def test_cpu_params_are_validated() -> None:
    with pytest.raises(ParameterError):
        CpuParams(isr_period_ns=500_001)  # not a whole number of cycles


def test_overrides_nested_and_unknown_keys() -> None:
    p = with_overrides(JointUnitParams(), {"control": {"bb_close_mbar": 15, "bb_one_mbar": 20},
                                           "cpu": {"crystal_ppm": 50.0}})
    assert p.control.bb_close_mbar == 15 and p.control.bb_one_mbar == 20
    assert p.cpu.crystal_ppm == 50.0 and p.cpu.crystal_ppb == 50_000
    with pytest.raises(ParameterError, match="bb_close_mbar"):
        with_overrides(JointUnitParams(), {"control": {"bb_closed": 15}})


def test_cost_table_scaling() -> None:
    c = CostTable().scaled(10.0)
    assert c.pi_step == 10 * CostTable().pi_step
