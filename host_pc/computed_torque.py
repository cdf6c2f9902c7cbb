"""Computed-torque controller (paper §3.2, eq. 3).

    Q = D_e(q) [q_ddot_des - K_d (q_dot - q_dot_des) - K_p (q - q_des)]
        + C_e(q, q_dot) q_dot + G_e(q)                                    (eq. 3)

in the absolute coordinates q of eq. 9, with D_e, C_e, G_e from
:class:`plant.mechanics.Mechanics` built with the host's *estimated*
parameters. Q are generalized forces; the six joint torques the delta-p unit
needs are ``tau = B^-T Q`` (``Mechanics.joint_torques``).

With a perfect model the closed loop is ``e_ddot + K_d e_dot + K_p e = 0``
for ``e = q - q_des``, decoupled per coordinate. K_p = w_n^2 and
K_d = 2 zeta w_n with zeta = 1 make it critically damped (§3.2): an error
decays as ``(e0 + (e0_dot + w_n e0) t) exp(-w_n t)`` without overshoot. The
default natural frequency w_n = 20 rad/s (3.2 Hz) keeps the feedback share
of the torque well inside what the pneumatic drive can follow (valve delay
1 ms, pressure settling within tens of ms at 2 kHz) while halving an error
in about 0.08 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics

FloatArray = NDArray[np.float64]

#: Default natural frequency of the error dynamics, rad/s.
DEFAULT_NATURAL_FREQUENCY_RAD_S = 20.0


@dataclass(frozen=True)
class Gains:
    """Diagonal K_p (1/s^2) and K_d (1/s) of eq. 3, the same for all six coordinates."""

    natural_frequency_rad_s: float = DEFAULT_NATURAL_FREQUENCY_RAD_S
    damping_ratio: float = 1.0  # 1 = critically damped

    def __post_init__(self) -> None:
        if not (math.isfinite(self.natural_frequency_rad_s) and self.natural_frequency_rad_s > 0):
            raise ParameterError(
                f"Gains.natural_frequency_rad_s must be > 0, got {self.natural_frequency_rad_s}")
        if not (math.isfinite(self.damping_ratio) and self.damping_ratio > 0):
            raise ParameterError(f"Gains.damping_ratio must be > 0, got {self.damping_ratio}")

    @property
    def kp_per_s2(self) -> float:
        return self.natural_frequency_rad_s**2

    @property
    def kd_per_s(self) -> float:
        return 2.0 * self.damping_ratio * self.natural_frequency_rad_s


class ComputedTorque:
    """Eq. 3 on a :class:`Mechanics` (the host's estimated model)."""

    def __init__(self, mechanics: Mechanics, gains: Gains | None = None) -> None:
        self.mechanics = mechanics
        self.gains = gains or Gains()
        self._kp = np.full(6, self.gains.kp_per_s2)
        self._kd = np.full(6, self.gains.kd_per_s)

    def reference_acceleration(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                               w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """The bracket of eq. 3: w_dot_des - K_d (w - w_des) - K_p (q - q_des), rad/s^2.

        With a perfect model this is the acceleration the robot will have.
        """
        return wdot_des - self._kd * (w - w_des) - self._kp * (q - q_des)

    def forces_for(self, q: FloatArray, w: FloatArray, reference: FloatArray) -> FloatArray:
        """Q = D_e(q) reference + C_e(q, w) w + G_e(q) (eq. 3), N m."""
        m = self.mechanics
        return m.mass_matrix(q) @ reference + m.bias(q, w) + m.gravity(q)

    def generalized_forces(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                           w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """Q of eq. 3 (N m, conjugate to the absolute angles)."""
        return self.forces_for(q, w, self.reference_acceleration(q, w, q_des, w_des, wdot_des))

    def joint_torques(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                      w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """The six joint torques (N m, unit order) realising eq. 3: tau = B^-T Q."""
        return self.mechanics.joint_torques(self.generalized_forces(q, w, q_des, w_des, wdot_des))
