"""Muscle chamber thermodynamics and valve flow (paper §4.2, eqs. 12-16).

Per muscle the states are the gauge pressure p and the air mass m. With
P = P_atm + p the absolute pressure:

    dp/dt = n / V * (r T_sup m_in_dot - r T m_ex_dot - P dV/dt)      (eq. 12)
    T = P V / (m r)                                                  (eq. 15)
    dm/dt = m_in_dot - m_ex_dot                                      (eq. 16)

Valve flows follow ISO 6358 (eqs. 13-14), absolute pressures, upstream u,
downstream d, x = P_d / P_u:

    m_dot = C rho0 P_u sqrt(T_ref / T_u) * phi(x),
    phi = 1 (choked, x <= b), sqrt(1 - ((x - b)/(1 - b))^2) (b < x <= x_lam),
    phi = phi(x_lam) (1 - x)/(1 - x_lam) above x_lam (laminar end, linear to 0).

The inlets connect the supply (at T_sup) and the outlets the atmosphere (at
T_sup too, *substitute*). If a pressure difference reverses, the flow
reverses and carries the upstream side's temperature: eq. 12 generalised as
dp/dt = n/V (r sum(T_source * m_dot_in_stream) - r T sum(m_dot_out_stream) - P dV/dt).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from plant.params import ISO_T_REF_K, PneumaticParams, ValveParams

# Indices into the packed pneumatic vector: the parameters, then values derived once.
(P_R, P_N, P_TSUP, P_ATM, P_C, P_RHO0, P_B, P_XLAM, P_TREF,
 P_C_RHO0, P_ROOT_SUP, P_INV_SPAN, P_LAM_SLOPE) = range(13)
PNEUMATIC_WIDTH = 13


def pneumatic_vector(pn: PneumaticParams, v: ValveParams) -> np.ndarray:
    """Pack the thermodynamic and valve parameters for the kernels, with values derived
    once: C rho0 and sqrt(T_ref / T_sup) (eq. 13), 1 / (1 - b) and the laminar end's
    slope phi(x_lam) / (1 - x_lam) (eq. 14)."""
    pv = np.array([pn.gas_constant_j_per_kg_k, pn.polytropic_n, pn.supply_temperature_k,
                   pn.atmosphere_pa, v.conductance_m3_per_s_pa, v.rho0_kg_per_m3,
                   v.critical_ratio, v.laminar_ratio, ISO_T_REF_K,
                   v.conductance_m3_per_s_pa * v.rho0_kg_per_m3,
                   math.sqrt(ISO_T_REF_K / pn.supply_temperature_k),
                   1.0 / (1.0 - v.critical_ratio), 0.0])
    pv[P_LAM_SLOPE] = flow_shape(v.laminar_ratio, pv) / (1.0 - v.laminar_ratio)
    return pv


@nb.njit(cache=True, error_model="numpy")
def pneumatic_constants(pv: np.ndarray) -> tuple[float, ...]:
    """The packed vector as a tuple (indexed as ``pv``), for compiled loops."""
    return (pv[0], pv[1], pv[2], pv[3], pv[4], pv[5], pv[6], pv[7], pv[8], pv[9], pv[10],
            pv[11], pv[12])


@nb.njit(cache=True, error_model="numpy", inline="always")
def flow_shape(x: float, pv: np.ndarray | tuple[float, ...]) -> float:
    """phi(x) of ISO 6358 (eq. 14) with a linear laminar end (x = P_d / P_u in [0, 1]):
    1 up to the critical ratio b, sqrt(1 - ((x - b)/(1 - b))^2) up to x_lam, then linear
    to 0 at x = 1 (``pv``: :func:`pneumatic_vector` or :func:`pneumatic_constants`)."""
    b = pv[P_B]
    if x <= b:
        return 1.0
    if x <= pv[P_XLAM]:
        u = (x - b) * pv[P_INV_SPAN]
        return math.sqrt(1.0 - u * u)
    return pv[P_LAM_SLOPE] * (1.0 - x)


@nb.njit(cache=True, error_model="numpy", inline="always")
def mass_flow_scalar(p_up_pa: float, p_down_pa: float, root_t: float,
                     pv: np.ndarray | tuple[float, ...]) -> float:
    """Mass flow (kg/s) through one open valve, eqs. 13-14, for p_up >= p_down (absolute):
    C rho0 P_u sqrt(T_ref / T_u) phi(P_d / P_u), with ``root_t`` = sqrt(T_ref / T_u)."""
    if p_up_pa <= 0.0:
        return 0.0
    x = p_down_pa / p_up_pa
    if x >= 1.0:
        return 0.0
    return pv[P_C_RHO0] * p_up_pa * root_t * flow_shape(x, pv)


def valve_mass_flow(p_up_pa: float, p_down_pa: float, t_up_k: float, pv: np.ndarray) -> float:
    """Mass flow (kg/s) through one open valve for packed parameters ``pv``."""
    return float(mass_flow_scalar(p_up_pa, p_down_pa, math.sqrt(pv[P_TREF] / t_up_k), pv))


@nb.njit(cache=True, error_model="numpy", inline="always")
def chamber_flows(p_abs: float, volume: float, m: float, n_in: float, n_out: float,
                  p_supply_abs: float, pv: np.ndarray | tuple[float, ...],
                  ) -> tuple[float, float, float]:
    """(m_dot_from_supply, m_dot_to_atmosphere, r*enthalpy_in) for one muscle at absolute
    pressure ``p_abs`` (Pa), volume (m^3) and air mass ``m`` (kg).

    ``m_dot_from_supply`` > 0 fills the muscle; ``m_dot_to_atmosphere`` > 0 empties
    it; the third value is r * sum(T_source m_dot) - r * T * sum(m_dot_out), the
    bracket of eq. 12 without the P dV/dt term, with T = P V / (m r) (eq. 15) where the
    chamber's own air flows. ``pv``: :func:`pneumatic_vector` (or
    :func:`pneumatic_constants`).
    """
    r, t_sup, p_atm = pv[P_R], pv[P_TSUP], pv[P_ATM]
    root_sup = pv[P_ROOT_SUP]
    m_in = 0.0
    m_ex = 0.0
    energy = 0.0
    t_k = -1.0  # eq. 15 and sqrt(T_ref / T_k), once needed
    root_k = 0.0
    if n_in > 0:
        if p_supply_abs >= p_abs:
            m_in = n_in * mass_flow_scalar(p_supply_abs, p_abs, root_sup, pv)
            energy += r * t_sup * m_in
        else:
            t_k = p_abs * volume / (m * r)
            root_k = math.sqrt(pv[P_TREF] / t_k)
            m_in = -n_in * mass_flow_scalar(p_abs, p_supply_abs, root_k, pv)
            energy += r * t_k * m_in
    if n_out > 0:
        if p_abs >= p_atm:
            if t_k < 0.0:
                t_k = p_abs * volume / (m * r)
                root_k = math.sqrt(pv[P_TREF] / t_k)
            m_ex = n_out * mass_flow_scalar(p_abs, p_atm, root_k, pv)
            energy -= r * t_k * m_ex
        else:
            m_ex = -n_out * mass_flow_scalar(p_atm, p_abs, root_sup, pv)
            energy -= r * t_sup * m_ex
    return m_in, m_ex, energy
