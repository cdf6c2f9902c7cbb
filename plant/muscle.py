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

# Indices into the packed muscle vector: the parameters, then values derived from them
# once (so that the kernels need one log and no constant arithmetic per call).
(M_L, M_A, M_B, M_C, M_V5, M_EREF, M_ELIN, M_EZERO, M_HYST_HALF, M_HYST_RATE,
 M_LN_EREF, M_W_LIN, M_F_LIN, M_SLOPE_LIN, M_W_ZERO) = range(15)
MUSCLE_WIDTH = 15


def muscle_vector(m: MuscleParams) -> np.ndarray:
    """Pack a :class:`MuscleParams` for the numba kernels (with the derived values)."""
    half = 0.5 * m.hysteresis_band if m.hysteresis_enabled else 0.0
    a, b, c, eref = m.f_a, m.f_b, m.f_c, m.eps_ref
    elin, ezero = m.eps_linear_below, m.eps_zero_force
    ln_eref = math.log(eref)
    return np.array([m.length_m, a, b, c, m.volume_at_5pct_m3, eref, elin, ezero, half,
                     m.hysteresis_rate_scale_per_s, ln_eref,
                     w_fit(elin, math.log(elin), a, b, c, eref, ln_eref),
                     f_scalar(elin, a, b, c, elin, ezero), c - a / (elin * elin),
                     w_fit(ezero, math.log(ezero), a, b, c, eref, ln_eref)])


@nb.njit(cache=True, error_model="numpy", inline="always")
def w_fit(eps: float, ln_eps: float, a: float, b: float, c: float, eref: float,
          ln_eref: float) -> float:
    """The fit's W(eps) = integral of f = a/eps + b + c eps from eps_ref to eps (eq. 1's f):
    a (ln eps - ln eps_ref) + (eps - eps_ref) (b + c/2 (eps + eps_ref)), ln eps given."""
    return a * (ln_eps - ln_eref) + (eps - eref) * (b + 0.5 * c * (eps + eref))


@nb.njit(cache=True, error_model="numpy", inline="always")
def f_scalar(eps: float, a: float, b: float, c: float, elin: float, ezero: float) -> float:
    """f(eps) with scalar parameters (the form the integrator's kernel calls)."""
    if eps >= ezero:
        return 0.0
    if eps < elin:
        return a / elin + b + c * elin + (c - a / (elin * elin)) * (eps - elin)
    return a / eps + b + c * eps


@nb.njit(cache=True, error_model="numpy", inline="always")
def w_of_log(eps: float, ln_eps: float, mv: np.ndarray | tuple[float, ...]) -> float:
    """W(eps) = integral of f from eps_ref to eps, V = V5 + l^3 W, given ``ln_eps`` = ln eps
    (packed vector ``mv`` or :func:`muscle_constants`; the integrator finds ln eps
    incrementally within an RK4 step).

    :func:`w_fit` on the fit's range, continued with the linear f below eps_linear_below
    and constant beyond eps_zero_force (where ``ln_eps`` is not used).
    """
    if eps >= mv[M_EZERO]:
        return mv[M_W_ZERO]
    if eps < mv[M_ELIN]:
        de = eps - mv[M_ELIN]
        return mv[M_W_LIN] + de * (mv[M_F_LIN] + 0.5 * mv[M_SLOPE_LIN] * de)
    return w_fit(eps, ln_eps, mv[M_A], mv[M_B], mv[M_C], mv[M_EREF], mv[M_LN_EREF])


@nb.njit(cache=True, error_model="numpy")
def muscle_constants(mv: np.ndarray) -> tuple[float, ...]:
    """The packed vector as a tuple (indexed as ``mv``): compiled loops read it without a
    reference count per use."""
    return (mv[0], mv[1], mv[2], mv[3], mv[4], mv[5], mv[6], mv[7], mv[8], mv[9], mv[10],
            mv[11], mv[12], mv[13], mv[14])


@nb.njit(cache=True, error_model="numpy")
def w_scalar(eps: float, mv: np.ndarray) -> float:
    """W(eps) (:func:`w_of_log` with ln eps from libm)."""
    return w_of_log(eps, math.log(eps), mv)


@nb.njit(cache=True, error_model="numpy", inline="always")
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
    return float(mv[M_V5] + lm * lm * lm * w_scalar(eps, mv))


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
