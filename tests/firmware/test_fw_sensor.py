"""The sensor unit: ground force, centre of pressure and body angle at 2 kHz."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus import regmap
from firmware_py.params import SensorNoise, SensorUnitParams, with_overrides
from firmware_py.sensor_unit import SensorPins, SensorUnit

QUIET = SensorUnitParams(noise=SensorNoise(0.0, 0.0, 0.0))


def run(unit: SensorUnit, pins: SensorPins, n: int = 1) -> None:
    for _ in range(n):
        unit.isr(unit.next_isr_ns(), pins)


def word(unit: SensorUnit, off: int) -> int:
    return regmap.to_int16(unit.dpram.peek(off))


def test_registers_and_scaling() -> None:
    unit = SensorUnit(QUIET, np.random.default_rng(0))
    run(unit, SensorPins(fx_n=-12.34, fy_n=294.3, cop_x_m=0.0321, body_angle_rad=-0.1234))
    assert word(unit, regmap.SN_FX) == -123
    assert word(unit, regmap.SN_FY) == 2943
    assert word(unit, regmap.SN_COP_X) == 321
    assert word(unit, regmap.SN_BODY_ANGLE) == -1234
    assert unit.dpram.peek(regmap.TM_SEQ_BEGIN) == unit.dpram.peek(regmap.TM_SEQ) == 1
    assert unit.dpram.peek(regmap.ID_KIND) == regmap.KIND_SENSOR
    assert unit.dpram.peek(regmap.ID_UNIT) == regmap.SENSOR_UNIT_INDEX


def test_saturation_and_invalid_cop() -> None:
    unit = SensorUnit(QUIET, np.random.default_rng(0))
    run(unit, SensorPins(fx_n=1e6, fy_n=2.0, cop_x_m=0.1, body_angle_rad=-10.0))
    assert word(unit, regmap.SN_FX) == 32767
    assert word(unit, regmap.SN_BODY_ANGLE) == -32768
    assert word(unit, regmap.SN_COP_X) == 0  # foot unloaded: no centre of pressure
    assert unit.status & regmap.ST_COP_INVALID
    run(unit, SensorPins(fy_n=300.0, cop_x_m=math.nan))
    assert unit.status & regmap.ST_COP_INVALID
    run(unit, SensorPins(fy_n=300.0, cop_x_m=0.05))
    assert not unit.status & regmap.ST_COP_INVALID


def test_samples_at_2_khz_with_its_own_phase() -> None:
    unit = SensorUnit(QUIET, np.random.default_rng(0), first_isr_ns=77_000)
    times = []
    for _ in range(2000):
        times.append(unit.next_isr_ns())
        run(unit, SensorPins(fy_n=290.0))
    assert times[0] == 77_000 and times[-1] == 77_000 + 1999 * 500_000
    assert unit.dpram.peek(regmap.TM_TICK) == 2000
    s = unit.stats()
    assert s.overruns == 0 and 0.0 < s.cpu_load_mean < 0.3


def test_seeded_noise() -> None:
    def trace(seed: int) -> list[int]:
        unit = SensorUnit(SensorUnitParams(), np.random.default_rng(seed))
        out = []
        for _ in range(300):
            run(unit, SensorPins(fy_n=290.0, cop_x_m=0.02, body_angle_rad=0.1))
            out.append(word(unit, regmap.SN_FY))
        return out

    a = trace(3)
    assert a == trace(3) and a != trace(4)
    sigma_n = float(np.std(a)) * regmap.N_PER_FORCE_LSB
    assert sigma_n == pytest.approx(SensorNoise().force_sigma_n, rel=0.2)


def test_reset_flag_until_acknowledged_and_stuck_channel() -> None:
    unit = SensorUnit(QUIET, np.random.default_rng(0))
    run(unit, SensorPins(fy_n=290.0), 3)
    assert unit.status & regmap.ST_RESET
    d = unit.dpram
    t = unit.next_isr_ns() - 10_000
    d.host_write(regmap.SP_SEQ_BEGIN, 1, t)
    d.host_write(regmap.SP_FLAGS, regmap.SPF_RESET_FAULTS, t + 100)
    d.host_write(regmap.SP_SEQ, 1, t + 200)
    run(unit, SensorPins(fy_n=290.0))
    assert not unit.status & regmap.ST_RESET
    unit.faults.stuck_words[regmap.SN_FY] = -5
    run(unit, SensorPins(fy_n=290.0, cop_x_m=0.01))
    assert word(unit, regmap.SN_FY) == -5 and unit.status & regmap.ST_COP_INVALID
    unit.reset(unit.next_isr_ns())
    run(unit, SensorPins(fy_n=290.0))
    assert unit.status & regmap.ST_RESET and unit.dpram.peek(regmap.TM_TICK) == 1


def test_inflated_costs_overrun() -> None:
    params = with_overrides(QUIET, {"cost": {"sensor_channel": 3000}})
    unit = SensorUnit(params, np.random.default_rng(0))
    run(unit, SensorPins(), 2)
    assert unit.stats().overruns == 2 and unit.status & regmap.ST_OVERRUN


def test_non_finite_pins_do_not_crash() -> None:
    unit = SensorUnit(QUIET, np.random.default_rng(0))
    run(unit, SensorPins(fx_n=math.inf, fy_n=-math.inf, cop_x_m=math.nan,
                         body_angle_rad=math.nan))
    assert word(unit, regmap.SN_FX) == 32767 and word(unit, regmap.SN_FY) == -32768
    assert word(unit, regmap.SN_BODY_ANGLE) == 0 and unit.status & regmap.ST_COP_INVALID
