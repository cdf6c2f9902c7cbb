"""Objective locomotion parameters and the step timing derived from them (§3.1).

The paper's trajectory generator takes four objective parameters: step
length, step height, intermediate foot lift and mean forward speed. Here they
are :class:`GaitParameters`, with the few design choices of our generator
beside them (double-support fraction, hip height), each a parameter a
scenario may override.

Timing (our rule; the paper reports the result, 0.58 s, not the rule):
one step (a single- plus a double-support phase) advances the robot by one
step length, so it lasts ``T_step = step_length / speed``; a fixed fraction
``f_ds`` of it is double support, so ``T_ss = (1 - f_ds) * T_step``. For the
§5 parameters (0.15 m, 0.2 m/s) ``T_step = 0.75 s`` and the default
``f_ds = 0.225`` gives ``T_ss = 0.581 s``, the paper's "about 0.58 s".
The hip advances at the mean speed on average in both phases, so it travels
``speed * T_ss`` during single support, symmetric about the stance ankle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from lucy_hil.errors import ParameterError

#: Equivalent walking speed of the paper's suspended experiment (§6): 0.5 km/h.
SUSPENDED_SPEED_M_PER_S = 0.5 / 3.6
#: Mean pressure pm of the §5 simulation in every joint: 2 bar gauge.
PM_SIMULATION_PA = 2.0e5
#: Mean pressure pm of the §6 suspended experiment: 2.5 bar gauge.
PM_SUSPENDED_PA = 2.5e5


@dataclass(frozen=True)
class GaitParameters:
    """Objective locomotion parameters (paper §3.1) and generator choices.

    Defaults are the paper's §5 simulation: step length 0.15 m, step height 0,
    foot lift 0.02 m, mean speed 0.2 m/s.
    """

    #: Distance between consecutive footholds (swing ankle moves 2x this), m.
    step_length_m: float = 0.15
    #: Height of the next foothold above the stance foot, m.
    step_height_m: float = 0.0
    #: Intermediate foot lift: apex of the swing ankle above the higher of its
    #: two footholds, reached at mid single support, m.
    foot_lift_m: float = 0.02
    #: Mean forward speed over a step, m/s.
    speed_m_per_s: float = 0.2
    #: Share of a step spent in double support (design choice, see module doc).
    double_support_fraction: float = 0.225
    #: Hip (J3) height above the stance ankle at mid single support, m.
    hip_height_m: float = 0.84

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ParameterError(
                    f"GaitParameters.{f.name} must be a finite number, got {value!r}")
        _check_range("step_length_m", self.step_length_m, 0.0, 0.6, low_open=True)
        _check_range("step_height_m", self.step_height_m, -0.15, 0.15)
        _check_range("foot_lift_m", self.foot_lift_m, 0.0, 0.2)
        _check_range("speed_m_per_s", self.speed_m_per_s, 0.0, 2.0, low_open=True)
        _check_range("double_support_fraction", self.double_support_fraction, 0.0, 0.9)
        _check_range("hip_height_m", self.hip_height_m, 0.3, 1.0)

    @property
    def step_time_s(self) -> float:
        """One single plus one double support phase: ``step_length / speed``."""
        return self.step_length_m / self.speed_m_per_s

    @property
    def single_support_time_s(self) -> float:
        """``(1 - f_ds) * step_length / speed`` (0.581 s for the §5 parameters)."""
        return (1.0 - self.double_support_fraction) * self.step_time_s

    @property
    def double_support_time_s(self) -> float:
        return self.double_support_fraction * self.step_time_s

    @property
    def hip_travel_single_support_m(self) -> float:
        """Forward hip travel during single support: ``speed * T_ss``."""
        return self.speed_m_per_s * self.single_support_time_s


def _check_range(name: str, value: float, low: float, high: float,
                 low_open: bool = False) -> None:
    ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ParameterError(
            f"GaitParameters.{name} = {value} is outside {bracket}{low}, {high}]")


#: The §6 suspended walking motion: 0.5 km/h. At pm = 2.5 bar the substitute
#: joint geometry leaves only a band of torques around a strong centring torque
#: (the antagonistic spring), narrowing toward the range ends, and the hanging
#: legs must hold their own weight: a 0.10 m step at a 0.8775 m hip height keeps
#: every joint's perfect-tracking torque at least 3 N m inside that band (the
#: §5 step, 0.15 m at 0.84 m, would need 18 N m more flexion at the hips).
SUSPENDED_GAIT = GaitParameters(step_length_m=0.10, hip_height_m=0.8775,
                                speed_m_per_s=SUSPENDED_SPEED_M_PER_S)
