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

# Indices into the packed pneumatic vector.
P_R, P_N, P_TSUP, P_ATM, P_C, P_RHO0, P_B, P_XLAM, P_TREF = range(9)


def pneumatic_vector(pn: PneumaticParams, v: ValveParams) -> np.ndarray:
    """Pack the thermodynamic and valve parameters for the kernels."""
    return np.array([pn.gas_constant_j_per_kg_k, pn.polytropic_n, pn.supply_temperature_k,
                     pn.atmosphere_pa, v.conductance_m3_per_s_pa, v.rho0_kg_per_m3,
                     v.critical_ratio, v.laminar_ratio, ISO_T_REF_K])


@nb.njit(cache=True)
def flow_shape(x: float, b: float, x_lam: float) -> float:
    """phi(x) of ISO 6358 with a linear laminar end (x = P_d / P_u in [0, 1])."""
    if x <= b:
        return 1.0
    if x <= x_lam:
        u = (x - b) / (1.0 - b)
        return math.sqrt(1.0 - u * u)
    u = (x_lam - b) / (1.0 - b)
    return math.sqrt(1.0 - u * u) * (1.0 - x) / (1.0 - x_lam)


@nb.njit(cache=True)
def mass_flow_scalar(p_up_pa: float, p_down_pa: float, t_up_k: float, conductance: float,
                     rho0: float, b: float, x_lam: float, t_ref: float) -> float:
    """Mass flow (kg/s) through one open valve, eqs. 13-14, for p_up >= p_down (absolute)."""
    if p_up_pa <= 0.0:
        return 0.0
    x = p_down_pa / p_up_pa
    if x >= 1.0:
        return 0.0
    return conductance * rho0 * p_up_pa * math.sqrt(t_ref / t_up_k) * flow_shape(x, b, x_lam)


def valve_mass_flow(p_up_pa: float, p_down_pa: float, t_up_k: float, pv: np.ndarray) -> float:
    """Mass flow (kg/s) through one open valve for packed parameters ``pv``."""
    return float(mass_flow_scalar(p_up_pa, p_down_pa, t_up_k, pv[P_C], pv[P_RHO0], pv[P_B],
                                  pv[P_XLAM], pv[P_TREF]))


@nb.njit(cache=True)
def chamber_flows(p_abs: float, t_k: float, n_in: int, n_out: int, p_supply_abs: float,
                  r: float, t_sup: float, p_atm: float, conductance: float, rho0: float,
                  b: float, x_lam: float, t_ref: float) -> tuple[float, float, float]:
    """(m_dot_from_supply, m_dot_to_atmosphere, r*enthalpy_in) for one muscle.

    ``m_dot_from_supply`` > 0 fills the muscle; ``m_dot_to_atmosphere`` > 0 empties
    it; the third value is r * sum(T_source m_dot) - r * T * sum(m_dot_out), the
    bracket of eq. 12 without the P dV/dt term.
    """
    m_in = 0.0
    m_ex = 0.0
    energy = 0.0
    if n_in > 0:
        if p_supply_abs >= p_abs:
            m_in = n_in * mass_flow_scalar(p_supply_abs, p_abs, t_sup, conductance, rho0, b,
                                           x_lam, t_ref)
            energy += r * t_sup * m_in
        else:
            m_in = -n_in * mass_flow_scalar(p_abs, p_supply_abs, t_k, conductance, rho0, b,
                                            x_lam, t_ref)
            energy += r * t_k * m_in
    if n_out > 0:
        if p_abs >= p_atm:
            m_ex = n_out * mass_flow_scalar(p_abs, p_atm, t_k, conductance, rho0, b, x_lam, t_ref)
            energy -= r * t_k * m_ex
        else:
            m_ex = -n_out * mass_flow_scalar(p_atm, p_abs, t_sup, conductance, rho0, b, x_lam,
                                             t_ref)
            energy -= r * t_sup * m_ex
    return m_in, m_ex, energy
