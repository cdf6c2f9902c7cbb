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

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lucy_hil.errors import ParameterError

#: Equivalent walking speed of the paper's suspended experiment (§6): 0.5 km/h.
SUSPENDED_SPEED_M_PER_S = 0.5 / 3.6
#: Mean pressure pm of the §5 simulation in every joint: 2 bar gauge.
PM_SIMULATION_PA = 2.0e5
#: Mean pressure pm of the §6 suspended experiment: 2.5 bar gauge.
PM_SUSPENDED_PA = 2.5e5
#: ``pm = "auto"`` rounds each joint's chosen pm up to this grid, Pa (10 mbar;
#: the units take pm in whole mbar).
PM_AUTO_STEP_PA = 1.0e3
#: ``pm = "auto"``: the angle the pressure control's dead band may move a joint
#: against its passive stiffness (``host_pc.delta_p.pm_for_tracking``): 1 deg, the
#: strict end of the paper's "tracking errors within 1-2 deg" (§6).
PM_AUTO_TRACKING_RAD = math.radians(1.0)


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
    #: Hip (J3) height above the stance ankle at mid single support, m: where
    #: the §5 stance knee's perfect-tracking torque (18.6-36.6 N m of extension
    #: on the host's model) lies inside the paper's 15-40 N m (docs/control.md).
    hip_height_m: float = 0.875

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


#: The §6 suspended walking motion: the §5 step (0.15 m) and hip height at the
#: paper's 0.5 km/h. The joint geometry (plant.params, "gait_band") is designed
#: so that this hanging gait at pm = 2.5 bar stays inside every joint's band with
#: :class:`TorqueMargin` to spare.
SUSPENDED_GAIT = GaitParameters(speed_m_per_s=SUSPENDED_SPEED_M_PER_S)


@dataclass(frozen=True)
class TorqueMargin:
    """How far inside its band (eqs. 4-7) a joint's planned torque must stay.

    The planner checks the perfect-tracking torque tau of every joint, on the
    host's model, against the torques its muscles give at that joint's pm
    (:func:`host_pc.delta_p.torque_band`), narrowed on both sides by
    ``fraction * |tau| + pressure_pa * (t1 + t2)``:

    * ``fraction``: what the plan's pressures give is off by the host's model
      errors, about 5 % in the paper's §4.3 (force functions, from the 5 %
      hysteresis of §3.3; masses and centres of gravity);
    * ``pressure_pa``: each muscle's pressure may sit a bang-bang level off its
      desired value before a valve acts (§3.4: 25 mbar opens one valve), which
      moves the torque by that much times t1 + t2.

    The margin covers what the planned pressures cannot control. The feedback
    of eq. 3 and eq. 8 rides on top: a correction beyond the band saturates the
    delta-p unit for a moment (counted, ``host.saturations`` in summary.json).
    """

    fraction: float = 0.05
    pressure_pa: float = 2.5e3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fraction) and 0.0 <= self.fraction < 1.0):
            raise ParameterError(f"TorqueMargin.fraction must be in [0, 1), got {self.fraction}")
        if not (math.isfinite(self.pressure_pa) and self.pressure_pa >= 0.0):
            raise ParameterError(f"TorqueMargin.pressure_pa must be >= 0, got {self.pressure_pa}")

    def of(self, tau_nm: ArrayLike, t1: ArrayLike, t2: ArrayLike) -> NDArray[np.float64]:
        """The margin, N m, for required torques ``tau_nm`` at torque functions t1, t2
        (N m per Pa, eq. 4)."""
        return (self.fraction * np.abs(np.asarray(tau_nm, float))
                + self.pressure_pa * (np.asarray(t1, float) + np.asarray(t2, float)))


# --- walking on the ground (host_pc.walking) ------------------------------------------------
#: Steps of a walk on the ground: the first (a step length), the full ones and the
#: closing one (the swing foot lands beside the stance foot).
GROUND_STEPS = 12
#: Standing in double support before the first lift-off (the left foot takes the load), s.
GROUND_START_S = 1.0
#: Double support after the last touch-down (the weight shared equally again), s.
GROUND_END_S = 0.75
#: Preview control (Kajita 2003): the cart's grid, preview horizon, jerk weight (the ZMP
#: error's weight is 1), and the passes of the multibody correction.
PREVIEW_DT_S = 0.005
PREVIEW_HORIZON_S = 1.6
PREVIEW_R = 1e-6
PREVIEW_PASSES = 3
#: ZMP reference ahead of the stance ankle's ground point, m (0: below the ankle, as §5).
ZMP_OFFSET_M = 0.0
