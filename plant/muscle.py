"""Pleated pneumatic artificial muscle: force (paper eq. 1) and volume.

F = p * l^2 * f(eps) with p the *gauge* pressure, l the muscle length and
f(eps) = a/eps + b + c*eps the substitute fit of lucy-parameters.md. The volume
is energy-consistent with the force: with x = eps * l the contraction
displacement, F = p dV/dx, so dV/deps = l^3 f(eps) and

    V(eps) = V5 + l^3 [a ln(eps/0.05) + b (eps - 0.05) + c/2 (eps^2 - 0.05^2)].

Outside the fit's range the model is continued so that it stays finite and
consistent: below ``eps_linear_below`` f is continued linearly (C1); beyond
the zero of f (~0.42) the muscle can no longer pull (f = 0) and its volume
stays at its maximum.

The kernels take the packed parameter vector of :func:`muscle_vector`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from plant.params import MuscleParams

# Indices into the packed muscle vector.
M_L, M_A, M_B, M_C, M_V5, M_EREF, M_ELIN, M_EZERO, M_HYST_HALF, M_HYST_RATE = range(10)


def muscle_vector(m: MuscleParams) -> np.ndarray:
    """Pack a :class:`MuscleParams` for the numba kernels."""
    half = 0.5 * m.hysteresis_band if m.hysteresis_enabled else 0.0
    return np.array([m.length_m, m.f_a, m.f_b, m.f_c, m.volume_at_5pct_m3, m.eps_ref,
                     m.eps_linear_below, m.eps_zero_force, half, m.hysteresis_rate_scale_per_s])


@nb.njit(cache=True)
def f_scalar(eps: float, a: float, b: float, c: float, elin: float, ezero: float) -> float:
    """f(eps) with scalar parameters (the form the integrator's kernel calls)."""
    if eps >= ezero:
        return 0.0
    if eps < elin:
        return a / elin + b + c * elin + (c - a / (elin * elin)) * (eps - elin)
    return a / eps + b + c * eps


@nb.njit(cache=True)
def w_scalar(eps: float, a: float, b: float, c: float, eref: float, elin: float,
             ezero: float) -> float:
    """W(eps) = integral of f from eps_ref to eps (scalar parameters), V = V5 + l^3 W."""
    if eps >= ezero:
        eps = ezero
    if eps < elin:
        w_lin = (a * math.log(elin / eref) + b * (elin - eref)
                 + 0.5 * c * (elin * elin - eref * eref))
        f_lin = a / elin + b + c * elin
        slope = c - a / (elin * elin)
        de = eps - elin
        return w_lin + f_lin * de + 0.5 * slope * de * de
    return a * math.log(eps / eref) + b * (eps - eref) + 0.5 * c * (eps * eps - eref * eref)


@nb.njit(cache=True)
def hysteresis_scalar(eps_rate_per_s: float, half_band: float, rate_scale: float) -> float:
    """Force scale 1 - (band/2) tanh(eps_dot / scale): lower while contracting (§3.3)."""
    if half_band == 0.0:
        return 1.0
    return 1.0 - half_band * math.tanh(eps_rate_per_s / rate_scale)


def force_function(eps: float, mv: np.ndarray) -> float:
    """Dimensionless force function f(eps) of eq. 1 (continued as described above)."""
    return float(f_scalar(eps, mv[M_A], mv[M_B], mv[M_C], mv[M_ELIN], mv[M_EZERO]))


def volume_m3(eps: float, mv: np.ndarray) -> float:
    """Muscle volume V(eps), m^3."""
    lm = mv[M_L]
    return float(mv[M_V5] + lm * lm * lm * w_scalar(eps, mv[M_A], mv[M_B], mv[M_C], mv[M_EREF],
                                                 mv[M_ELIN], mv[M_EZERO]))


def hysteresis_factor(eps_rate_per_s: float, mv: np.ndarray) -> float:
    """Force scale 1 -/+ band/2 from the contraction rate (1 when the option is off)."""
    return float(hysteresis_scalar(eps_rate_per_s, mv[M_HYST_HALF], mv[M_HYST_RATE]))


def force_n(p_gauge_pa: float, eps: float, muscle: MuscleParams | None = None,
            eps_rate_per_s: float = 0.0) -> float:
    """Muscle pulling force F = p l^2 f(eps) (eq. 1), N; with hysteresis if enabled."""
    m = muscle or MuscleParams()
    mv = muscle_vector(m)
    return float(p_gauge_pa * m.length_m ** 2 * force_function(eps, mv)
                 * hysteresis_factor(eps_rate_per_s, mv))
