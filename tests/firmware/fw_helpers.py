"""Shared helpers for the firmware tests: a minimal host side that writes blocks
with the regmap seqlock (BEGIN, data, SEQ), telemetry access, quiet parameters.
A plain module rather than a conftest, so its name cannot clash with another
test directory's conftest."""

from __future__ import annotations

from bus import regmap
from firmware_py.dpram import DPRAM
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import JointUnitParams, with_overrides

WORD_NS = 100  # host-side word spacing used by the helpers
RUN = regmap.SPF_ENABLE | regmap.SPF_RESET_FAULTS


class Host:
    """Writes setpoint/config blocks into one DPRAM with the seqlock order."""

    def __init__(self, dpram: DPRAM) -> None:
        self.dpram = dpram
        self.sp_seq = dpram.peek(regmap.SP_SEQ)
        self.cfg_seq = dpram.peek(regmap.CFG_SEQ)

    def _block(self, begin: int, data: list[tuple[int, int]], end: int, seq: int,
               t_ns: int) -> None:
        t = t_ns
        self.dpram.host_write(begin, seq, t)
        for off, value in data:
            t += WORD_NS
            self.dpram.host_write(off, value & 0xFFFF, t)
        self.dpram.host_write(end, seq, t + WORD_NS)

    def setpoint(self, t_ns: int, *, flags: int = RUN, theta_des: int = 0, pm_mbar: int = 2000,
                 dp_mbar: int = 0) -> int:
        self.sp_seq = (self.sp_seq + 1) & 0xFFFF
        self._block(regmap.SP_SEQ_BEGIN, [
            (regmap.SP_FLAGS, flags), (regmap.SP_THETA_DES, theta_des),
            (regmap.SP_PM_MBAR, pm_mbar), (regmap.SP_DP_MBAR, dp_mbar)],
            regmap.SP_SEQ, self.sp_seq, t_ns)
        return self.sp_seq

    def config(self, t_ns: int, *, kp_q8: int = 0, ki_q12: int = 0, close: int = 20,
               one: int = 25, all_: int = 60, timeout: int = 20, enc_offset: int = 0,
               p_max: int = 3500) -> int:
        self.cfg_seq = (self.cfg_seq + 1) & 0xFFFF
        self._block(regmap.CFG_SEQ_BEGIN, [
            (regmap.CFG_KP_Q, kp_q8), (regmap.CFG_KI_Q, ki_q12),
            (regmap.CFG_BB_CLOSE_MBAR, close), (regmap.CFG_BB_ONE_MBAR, one),
            (regmap.CFG_BB_ALL_MBAR, all_), (regmap.CFG_SAFE_TIMEOUT_PERIODS, timeout),
            (regmap.CFG_ENC_OFFSET, enc_offset), (regmap.CFG_P_MAX_MBAR, p_max)],
            regmap.CFG_SEQ, self.cfg_seq, t_ns)
        return self.cfg_seq


def tm(unit: JointUnit, offset: int, signed: bool = False) -> int:
    """A telemetry word as the host would see it now."""
    v = unit.dpram.peek(offset)
    return regmap.to_int16(v) if signed else v


def quiet_params(**control: int) -> JointUnitParams:
    """Default parameters without pressure noise (exact codes), control overrides."""
    return with_overrides(JointUnitParams(), {"adc": {"noise_sigma_pa": 0.0},
                                               "control": control})


def gauge_pa(mbar: float) -> float:
    """Absolute Pa at the sensor for a gauge pressure in mbar."""
    return 101_325.0 + 100.0 * mbar


def step(unit: JointUnit, pins: JointPins) -> tuple[int, int, int]:
    """Run the next ISR; returns (start time, valve pins, port time)."""
    t = unit.next_isr_ns()
    valves, t_port = unit.isr(t, pins)
    return t, valves, t_port
