"""State from telemetry: encoder counts -> joint angles, and a rate filter.

Angles: a joint unit reports its encoder as counts relative to the joint's
zero (``TM_ANGLE``); ``angle = counts * RAD_PER_COUNT`` (bus.regmap: 8000
counts per revolution, 0.045 deg).

Rates: differencing quantised angles at 2 kHz would make each count step a
1.57 rad/s spike, so the host runs a critically damped alpha-beta observer
per joint (a steady-state Kalman filter for a known acceleration input u):

    predicted  x- = x + T v + T^2 u / 2,   v- = v + T u
    residual   r  = z - x-
    corrected  x  = x- + alpha r,          v  = v- + (beta / T) r

Its error dynamics have the characteristic polynomial
``z^2 - (2 - alpha - beta) z + (1 - alpha)``; putting both roots at
``rho = exp(-w_o T)`` gives ``alpha = 1 - rho^2`` and ``beta = (1 - rho)^2``.
The host feeds u = the acceleration computed torque asked for (eq. 3's
bracket, in joint coordinates): the filter then follows the commanded
motion without lag and its bandwidth only sets how fast it corrects
*unexpected* motion, so it can be low enough to keep the encoder's
quantisation out of the torques (the stance ankle multiplies a rate error
by K_d and by the whole robot's inertia about the ankle, ~25 kg m^2).
Default ``w_o = 60 rad/s`` (9.5 Hz, three times the control loop's natural
frequency; T = 0.5 ms: alpha = 0.058, beta = 0.00088). A period without
fresh telemetry only predicts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba as nb
import numpy as np
from numpy.typing import NDArray

from bus.regmap import RAD_PER_COUNT
from lucy_hil.errors import ParameterError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Default observer bandwidth, rad/s.
DEFAULT_OBSERVER_BANDWIDTH_RAD_S = 60.0


def counts_to_rad(counts: NDArray[np.integer] | FloatArray | Sequence[int]) -> FloatArray:
    """Encoder counts (relative to the joint zero) -> joint angle, rad."""
    return np.asarray(counts, float) * RAD_PER_COUNT


def rad_to_counts(angle_rad: FloatArray) -> NDArray[np.int64]:
    """Joint angle (rad) -> nearest encoder count, saturated to int16."""
    return np.clip(np.rint(np.asarray(angle_rad, float) / RAD_PER_COUNT), -32768, 32767).astype(
        np.int64)


@nb.njit(cache=True)
def _alpha_beta_kernel(angle: np.ndarray, rate: np.ndarray, measured: np.ndarray,
                       fresh: np.ndarray, acc: np.ndarray, has_acc: bool, period_s: float,
                       half_t2: float, alpha: float, beta_over_t: float, new_angle: np.ndarray,
                       new_rate: np.ndarray) -> None:
    """One predict/correct step of every joint (see the module doc) into ``new_*``.

    Element by element the same operations, in the same order, as the numpy
    expressions it replaces, so the doubles are the same:
    ``x- = (x + T v) + (T^2/2) u``, ``v- = v + T u``, ``r = z - x-`` (0 when not
    fresh), ``x = x- + alpha r``, ``v = v- + (beta/T) r``.
    """
    for i in range(angle.shape[0]):
        predicted = angle[i] + period_s * rate[i]
        v = rate[i]
        if has_acc:
            predicted = predicted + half_t2 * acc[i]
            v = v + period_s * acc[i]
        residual = measured[i] - predicted if fresh[i] else 0.0
        new_angle[i] = predicted + alpha * residual
        new_rate[i] = v + beta_over_t * residual


_ZERO = np.zeros(1)  # the acceleration argument when there is none (not read)


class AlphaBetaObserver:
    """Per-joint angle and rate estimate from quantised angle samples (see module doc)."""

    def __init__(self, n: int, period_s: float,
                 bandwidth_rad_s: float = DEFAULT_OBSERVER_BANDWIDTH_RAD_S) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ParameterError(f"AlphaBetaObserver.period_s must be > 0, got {period_s}")
        if not (math.isfinite(bandwidth_rad_s) and bandwidth_rad_s > 0):
            raise ParameterError(
                f"AlphaBetaObserver.bandwidth_rad_s must be > 0, got {bandwidth_rad_s}")
        rho = math.exp(-bandwidth_rad_s * period_s)
        self.alpha = 1.0 - rho * rho
        self.beta = (1.0 - rho) ** 2
        self.period_s = period_s
        self.angle = np.zeros(n)
        self.rate = np.zeros(n)
        self.initialised = False

    def reset(self, angle_rad: FloatArray, rate_rad_s: FloatArray | None = None) -> None:
        self.angle = np.array(angle_rad, float)
        self.rate = np.zeros_like(self.angle) if rate_rad_s is None else np.array(rate_rad_s, float)
        self.initialised = True

    def update(self, measured_rad: FloatArray, fresh: BoolArray,
               accel_rad_s2: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
        """Advance one period; joints with ``fresh`` False are only predicted.

        ``accel_rad_s2`` is the acceleration the model expects over the period
        (the plan's): the prediction then follows planned accelerations
        without lag and the filter corrects only the deviation from them.
        """
        T = self.period_s
        n = self.angle.shape[0]
        measured = np.asarray(measured_rad, float)
        fresh_b = np.asarray(fresh, np.bool_)
        acc = _ZERO if accel_rad_s2 is None else np.asarray(accel_rad_s2, float)
        if measured.shape != (n,) or fresh_b.shape != (n,) \
                or (accel_rad_s2 is not None and acc.shape != (n,)):
            measured, fresh_b = np.broadcast_to(measured, (n,)), np.broadcast_to(fresh_b, (n,))
            if accel_rad_s2 is not None:
                acc = np.broadcast_to(acc, (n,))
        angle, rate = np.empty(n), np.empty(n)
        _alpha_beta_kernel(self.angle, self.rate, measured, fresh_b, acc,
                           accel_rad_s2 is not None, T, 0.5 * T * T, self.alpha, self.beta / T,
                           angle, rate)
        self.angle, self.rate = angle, rate
        return angle, rate
