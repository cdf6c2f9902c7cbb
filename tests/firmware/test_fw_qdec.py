"""Quadrature decoder: A/B Gray code, direction, sub-count motion, 16-bit wrap
and the firmware's extension over several revolutions, the offset register,
glitches."""

from __future__ import annotations

import math

import numpy as np
from fw_helpers import Host, quiet_params, step, tm
from hypothesis import given
from hypothesis import strategies as st

from bus import regmap
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import EncoderParams
from firmware_py.qdec import (
    AB_OF_STATE,
    STEP_OF_TRANSITION,
    QuadratureDecoder,
    extend,
    homing_offset,
)

RPC = regmap.RAD_PER_COUNT
ENC = EncoderParams()


def reference_count(angles: list[float], substeps: int = 16) -> int:
    """Count flanks the way a decoder chip does: sample A/B finely along the
    path (linear between the given angles) and decode each state transition."""
    dec = QuadratureDecoder(ENC)
    state = AB_OF_STATE.index(dec.ab(angles[0]))
    count = 0
    for a, b in zip(angles, angles[1:], strict=False):
        for i in range(1, substeps + 1):
            s = AB_OF_STATE.index(dec.ab(a + (b - a) * i / substeps))
            d = STEP_OF_TRANSITION[(state, s)]
            assert d is not None, "path too fast for the fine sampling"
            count += d
            state = s
    return count


def test_ab_is_gray_code_forward_and_backward() -> None:
    dec = QuadratureDecoder(ENC)
    seq = [dec.ab((n + 0.5 - ENC.phase_counts) * RPC) for n in range(8)]
    assert seq == [(0, 0), (1, 0), (1, 1), (0, 1)] * 2
    # Each step changes exactly one line: never two flanks at once.
    for (a1, b1), (a2, b2) in zip(seq, seq[1:], strict=False):
        assert (a1 != a2) + (b1 != b2) == 1
    assert [dec.ab((n + 0.5 - ENC.phase_counts) * RPC) for n in range(3, -1, -1)] == \
        [(0, 1), (1, 1), (1, 0), (0, 0)]


def test_direction_counts_up_and_down() -> None:
    dec = QuadratureDecoder(ENC)
    dec.track(0.0)
    assert dec.track(100 * RPC) == 100
    assert dec.track(40 * RPC) == 40
    assert dec.track(-3 * RPC) == (-3) & 0xFFFF


def test_sub_count_motion_and_reversal_at_an_edge() -> None:
    dec = QuadratureDecoder(ENC)  # phase 0.5: angle 0 is mid-count, edges at +/-0.5 count
    dec.track(0.0)
    for frac in (0.2, 0.49, -0.49, 0.0):  # inside the count: nothing
        assert dec.track(frac * RPC) == 0
    assert dec.track(0.51 * RPC) == 1  # crosses the edge forward
    assert dec.track(0.49 * RPC) == 0  # and back: the reversal is counted down
    assert dec.track(0.51 * RPC) == 1
    assert dec.track(0.500001 * RPC) == 1  # dithering beyond the edge: no count


@given(st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=12))
def test_count_equals_flank_decoding_of_the_path(moves: list[float]) -> None:
    # Random back-and-forth path (in counts); the TPU count matches a decoder
    # that sees every A/B transition along it.
    angles = [0.0]
    for m in moves:
        angles.append(angles[-1] + m * RPC)
    dec = QuadratureDecoder(ENC)
    for a in angles:
        count = dec.track(a)
    assert regmap.to_int16(count) == reference_count(angles)


def test_wrap_and_extension_over_several_revolutions() -> None:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    pins = JointPins()
    step(unit, pins)  # counting starts here
    wrapped = False
    # 10 revolutions forward (80000 counts: the 16-bit register wraps), 25 counts
    # per period (31 rad/s), polled by the ISR.
    for k in range(1, 3201):
        pins.angle_rad = 25 * k * RPC
        step(unit, pins)
        wrapped |= unit.tpu_count < 25 * k - 65536 + 25
        assert unit.position_counts == 25 * k
    assert wrapped and unit.tpu_count == 80_000 - 65_536
    assert not unit.status & regmap.ST_ENCODER_FAULT
    # 20 revolutions back: the register wraps below 0, the position goes negative.
    for k in range(1, 6401):
        pins.angle_rad = (80_000 - 25 * k) * RPC
        step(unit, pins)
    assert unit.position_counts == -80_000
    assert unit.tpu_count == (-80_000) & 0xFFFF
    # The telemetry angle is int16: it saturates beyond +/-4 revolutions.
    assert tm(unit, regmap.TM_ANGLE, signed=True) == -32768
    for k in range(1, 3300):  # come back at 25 counts per period
        pins.angle_rad = min(-80_000 + 25 * k, 1234) * RPC
        step(unit, pins)
    assert tm(unit, regmap.TM_ANGLE, signed=True) == 1234


def test_extend_helper_wraps_both_ways() -> None:
    assert extend(100, 0xFFF0, 0x0010) == (132, 32)
    assert extend(100, 0x0010, 0xFFF0) == (68, -32)


def test_offset_register_and_homing() -> None:
    angle0 = math.radians(30.0)
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    host = Host(unit.dpram)
    pins = JointPins(angle_rad=angle0)
    step(unit, pins)  # counting starts at 30 deg
    host.config(unit.next_isr_ns() - 5_000, enc_offset=homing_offset(angle0, ENC))
    step(unit, pins)
    assert tm(unit, regmap.TM_ANGLE, signed=True) == round(angle0 / RPC)
    pins.angle_rad = math.radians(29.0)
    step(unit, pins)
    assert abs(tm(unit, regmap.TM_ANGLE, signed=True) * RPC - pins.angle_rad) <= RPC


def test_small_glitch_slips_the_count_large_one_latches_a_fault() -> None:
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    pins = JointPins()
    step(unit, pins)
    unit.faults.glitch_encoder(7)
    step(unit, pins)
    assert tm(unit, regmap.TM_ANGLE, signed=True) == 7  # the slip persists: incremental
    step(unit, pins)
    assert tm(unit, regmap.TM_ANGLE, signed=True) == 7
    assert not unit.status & regmap.ST_ENCODER_FAULT
    unit.faults.glitch_encoder(ENC.max_step_counts + 1)
    step(unit, pins)
    assert unit.status & regmap.ST_ENCODER_FAULT
    assert unit.status & regmap.ST_SAFE


@given(st.lists(st.floats(-20.0, 20.0), min_size=1, max_size=40))
def test_unit_tpu_counts_like_the_reference_decoder(angles: list[float]) -> None:
    """The compiled ISR's TPU register follows QuadratureDecoder.track."""
    unit = JointUnit(quiet_params(), 0, np.random.default_rng(0))
    dec = QuadratureDecoder(ENC)
    pins = JointPins()
    for a in angles:
        pins.angle_rad = a
        step(unit, pins)
        assert unit.tpu_count == dec.track(a)
