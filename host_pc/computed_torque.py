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

Both halves of eq. 3 run as compiled kernels (the host evaluates them 2000
times a second): the bracket element by element in numpy's order, and D_e,
C_e w, G_e through the plant's own kernels (``plant.mechanics.mass_matrix_into``,
``bias_gravity_into``), so the results are the doubles the numpy expressions
give. The product D_e(q) * bracket stays numpy's (its BLAS summation order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics, bias_gravity_into, mass_matrix_into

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


@nb.njit(cache=True)
def _bracket(q: np.ndarray, w: np.ndarray, q_des: np.ndarray, w_des: np.ndarray,
             wdot_des: np.ndarray, kd: np.ndarray, kp: np.ndarray, out: np.ndarray) -> None:
    """w_dot_des - K_d (w - w_des) - K_p (q - q_des), element by element, into ``out``."""
    for i in range(out.shape[0]):
        out[i] = wdot_des[i] - kd[i] * (w[i] - w_des[i]) - kp[i] * (q[i] - q_des[i])


@nb.njit(cache=True)
def _model_terms(M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float, q: np.ndarray,
                 w: np.ndarray, D: np.ndarray, bias: np.ndarray, grav: np.ndarray) -> None:
    """D(q), C(q, w) w and G(q) into ``D``, ``bias``, ``grav`` (one cos/sin of q)."""
    zr = np.cos(q)
    zi = np.sin(q)
    mass_matrix_into(M, inertia, zr, zi, D)
    bias_gravity_into(M, Kg, g, zr, zi, w, bias, grav)


class ComputedTorque:
    """Eq. 3 on a :class:`Mechanics` (the host's estimated model)."""

    def __init__(self, mechanics: Mechanics, gains: Gains | None = None) -> None:
        self.mechanics = mechanics
        self.gains = gains or Gains()
        self._kp = np.full(6, self.gains.kp_per_s2)
        self._kd = np.full(6, self.gains.kd_per_s)
        # Work arrays of forces_for (the model terms never leave it).
        self._D = np.empty((6, 6))
        self._bias = np.empty(6)
        self._grav = np.empty(6)

    def reference_acceleration(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                               w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """The bracket of eq. 3: w_dot_des - K_d (w - w_des) - K_p (q - q_des), rad/s^2.

        With a perfect model this is the acceleration the robot will have.
        """
        q, w = np.asarray(q, float), np.asarray(w, float)
        q_des, w_des = np.asarray(q_des, float), np.asarray(w_des, float)
        wdot_des = np.asarray(wdot_des, float)
        kd, kp = self._kd, self._kp
        if q.shape == w.shape == q_des.shape == w_des.shape == wdot_des.shape == kd.shape:
            out = np.empty(kd.shape)
            _bracket(q, w, q_des, w_des, wdot_des, kd, kp, out)
            return out
        # Other shapes broadcast as numpy would, element by element the same.
        b = [np.ascontiguousarray(a).ravel()
             for a in np.broadcast_arrays(q, w, q_des, w_des, wdot_des, kd, kp)]
        out = np.empty(np.broadcast_shapes(q.shape, w.shape, q_des.shape, w_des.shape,
                                           wdot_des.shape, kd.shape))
        _bracket(b[0], b[1], b[2], b[3], b[4], b[5], b[6], out.reshape(-1))
        return out

    def forces_for(self, q: FloatArray, w: FloatArray, reference: FloatArray) -> FloatArray:
        """Q = D_e(q) reference + C_e(q, w) w + G_e(q) (eq. 3), N m."""
        m = self.mechanics
        D, bias, grav = self._D, self._bias, self._grav
        _model_terms(m.M, m.inertias_kgm2, m.Kg, float(m.gravity_mps2), np.asarray(q, float),
                     np.asarray(w, float), D, bias, grav)
        return D @ reference + bias + grav

    def generalized_forces(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                           w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """Q of eq. 3 (N m, conjugate to the absolute angles)."""
        return self.forces_for(q, w, self.reference_acceleration(q, w, q_des, w_des, wdot_des))

    def joint_torques(self, q: FloatArray, w: FloatArray, q_des: FloatArray,
                      w_des: FloatArray, wdot_des: FloatArray) -> FloatArray:
        """The six joint torques (N m, unit order) realising eq. 3: tau = B^-T Q."""
        return self.mechanics.joint_torques(self.generalized_forces(q, w, q_des, w_des, wdot_des))
