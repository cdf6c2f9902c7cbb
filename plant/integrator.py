"""The hybrid right-hand side and its fixed-step RK4 (paper §4.3, Fig. 8).

State vector (SI, 62 entries):

* ``x[0:6]``   q, absolute link angles, rad (eq. 9)
* ``x[6:12]``  w = dq/dt, rad/s
* ``x[12:24]`` p, muscle gauge pressures, Pa (eq. 12), muscle 2k+i = joint k, muscle i
* ``x[24:36]`` m, muscle air masses, kg (eq. 16)
* ``x[36]``    air mass drawn from the supply, kg (integral of the inlet flows)
* ``x[37]``    air mass let out to the atmosphere, kg (integral of the outlet flows)
* ``x[38:50]`` air mass each muscle drew from the supply, kg (its inlet flow's integral)
* ``x[50:62]`` air mass each muscle let out to the atmosphere, kg (its outlet flow's integral)

The integrals are integrated by the same RK4 as the chambers, so that the mass
balances sum(m) - sum(m0) = x[36] - x[37] and m_k - m_k0 = x[38 + k] - x[50 + k]
are properties of the flows, not of a separate book-keeping. (Backflow, a
chamber above the supply or below the atmosphere, counts negative.)

Everything here is numba-compiled: the RK4 loop between two events runs in
one call (see :func:`rk4_advance`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from plant.joints import (
    G_COS1,
    G_COS2,
    G_D,
    G_R,
    G_ROD,
    G_SIN1,
    G_SIN2,
    GEOMETRY_WIDTH,
    contractions,
)
from plant.mechanics import bias_gravity_into, mass_matrix_into
from plant.muscle import (
    M_A,
    M_B,
    M_C,
    M_ELIN,
    M_EREF,
    M_EZERO,
    M_HYST_HALF,
    M_HYST_RATE,
    M_L,
    M_V5,
    f_scalar,
    hysteresis_scalar,
    w_scalar,
)
from plant.pneumatics import (
    P_ATM,
    P_B,
    P_C,
    P_N,
    P_R,
    P_RHO0,
    P_TREF,
    P_TSUP,
    P_XLAM,
    chamber_flows,
)

N_Q = 6
N_MUSCLES = 12
IX_Q = slice(0, 6)
IX_W = slice(6, 12)
IX_P = slice(12, 24)
IX_M = slice(24, 36)
IX_SUPPLY = 36
IX_EXHAUST = 37
IX_DRAWN = slice(38, 50)
IX_EXHAUSTED = slice(50, 62)
STATE_SIZE = 62

WORK_SIZE = 66

#: flags vector: [muscles attached (1/0), mechanism frozen (1/0)]
F_ATTACHED, F_FROZEN = 0, 1


@nb.njit(cache=True, inline="always")
def muscles_into(x: np.ndarray, zr: np.ndarray, zi: np.ndarray, rates: np.ndarray,
                 B: np.ndarray, rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray,
                 pv: np.ndarray, n_in: np.ndarray, n_out: np.ndarray, p_supply_abs: float,
                 flags: np.ndarray, out: np.ndarray, tau: np.ndarray) -> None:
    """The joints' muscles and chambers (eqs. 1, 4, 12, 15, 16): the pressure and
    air-mass derivatives into ``out`` (and the supply / exhaust integrals, added to
    ``out[IX_SUPPLY]``, ``out[IX_EXHAUST]``); joint torques (N m) into ``tau``.

    Joint angle k is ``sum_j B_kj q_j + rel_off_k`` over the mechanism's coordinates
    q (``zr``, ``zi`` = cos q, sin q; ``rates`` = dq/dt); each row of B has one or two
    entries +/-1, so its cosine and sine come from products of e^{i q}, not new trig
    calls. ``x`` holds the pressures and air masses at their places.
    """
    lm = mv[M_L]
    l3 = lm * lm * lm
    fa, fb, fc, v5 = mv[M_A], mv[M_B], mv[M_C], mv[M_V5]
    eref, elin, ezero = mv[M_EREF], mv[M_ELIN], mv[M_EZERO]
    h_half, h_rate = mv[M_HYST_HALF], mv[M_HYST_RATE]
    r_gas = pv[P_R]
    n_poly = pv[P_N]
    p_atm = pv[P_ATM]
    t_sup = pv[P_TSUP]
    cond, rho0, crit, x_lam, t_ref = pv[P_C], pv[P_RHO0], pv[P_B], pv[P_XLAM], pv[P_TREF]
    attached = flags[F_ATTACHED]
    frozen = flags[F_FROZEN] != 0.0
    for k in range(N_Q):
        # e^{i theta_k} = e^{i off_k} * prod_j (e^{i q_j})^{B_kj}, B_kj in {-1, 0, 1}
        off = rel_off[k]
        if off == 0.0:
            ct = 1.0
            st = 0.0
        else:
            ct = math.cos(off)
            st = math.sin(off)
        rate = 0.0
        for j in range(B.shape[1]):
            b = B[k, j]
            if b != 0.0:
                sj = zi[j] if b > 0.0 else -zi[j]
                ct, st = ct * zr[j] - st * sj, st * zr[j] + ct * sj
                rate += b * rates[j]
        if frozen:
            rate = 0.0
        e1, de1, e2, de2 = contractions(ct, st, geom[k, G_COS1], geom[k, G_SIN1],
                                        geom[k, G_COS2], geom[k, G_SIN2], geom[k, G_D],
                                        geom[k, G_R], geom[k, G_ROD], lm)
        torque = 0.0
        for i in range(2):
            mi = 2 * k + i
            eps = e1 if i == 0 else e2
            deps = de1 if i == 0 else de2
            volume = v5 + l3 * w_scalar(eps, fa, fb, fc, eref, elin, ezero)
            f = f_scalar(eps, fa, fb, fc, elin, ezero)
            dv_dtheta = l3 * f * deps
            vdot = dv_dtheta * rate
            p = x[12 + mi]
            p_abs = p_atm + p
            if n_in[mi] == 0 and n_out[mi] == 0:  # closed muscle: the common case
                out[12 + mi] = -n_poly * p_abs * vdot / volume
                out[24 + mi] = 0.0
                out[38 + mi] = 0.0
                out[50 + mi] = 0.0
            else:
                t_k = p_abs * volume / (x[24 + mi] * r_gas)
                m_in, m_ex, energy = chamber_flows(p_abs, t_k, n_in[mi], n_out[mi],
                                                   p_supply_abs, r_gas, t_sup, p_atm, cond,
                                                   rho0, crit, x_lam, t_ref)
                out[12 + mi] = n_poly / volume * (energy - p_abs * vdot)
                out[24 + mi] = m_in - m_ex
                out[38 + mi] = m_in
                out[50 + mi] = m_ex
                out[IX_SUPPLY] += m_in
                out[IX_EXHAUST] += m_ex
            if h_half == 0.0:
                torque += p * dv_dtheta
            else:
                torque += p * dv_dtheta * hysteresis_scalar(deps * rate, h_half, h_rate)
        tau[k] = attached * torque


@nb.njit(cache=True, inline="always")
def rhs(x: np.ndarray, M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float,
        B: np.ndarray, rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray, pv: np.ndarray,
        n_in: np.ndarray, n_out: np.ndarray, p_supply_abs: float, flags: np.ndarray,
        out: np.ndarray, tau: np.ndarray, work: np.ndarray) -> None:
    """dx/dt of the whole hybrid model into ``out``; joint torques (N m) into ``tau``.

    ``work`` is scratch space of :data:`WORK_SIZE` floats. The joints' muscles and
    chambers are :func:`muscles_into` (with the joint angles B q + offset), then the
    mechanics of eq. 11.
    """
    zr = work[0:6]
    zi = work[6:12]
    rhs_w = work[12:18]
    bias = work[18:24]
    grav = work[24:30]
    D = work[30:66].reshape((N_Q, N_Q))
    for j in range(N_Q):
        zr[j] = math.cos(x[j])
        zi[j] = math.sin(x[j])
    muscles_into(x, zr, zi, x[6:12], B, rel_off, geom, mv, pv, n_in, n_out, p_supply_abs,
                 flags, out, tau)
    frozen = flags[F_FROZEN] != 0.0
    # --- mechanics: D w_dot = B^T tau - C(q,w) w - G(q) (eqs. 10-11) ---------------
    if frozen:
        for j in range(N_Q):
            out[j] = 0.0
            out[6 + j] = 0.0
        return
    mass_matrix_into(M, inertia, zr, zi, D)
    bias_gravity_into(M, Kg, g, zr, zi, x[6:12], bias, grav)
    for j in range(N_Q):
        s = -bias[j] - grav[j]
        for k in range(N_Q):
            s += B[k, j] * tau[k]
        rhs_w[j] = s
    # Cholesky solve (D symmetric positive definite)
    for j in range(N_Q):
        s = D[j, j]
        for k in range(j):
            s -= D[j, k] * D[j, k]
        djj = math.sqrt(s)
        D[j, j] = djj
        for i in range(j + 1, N_Q):
            s = D[i, j]
            for k in range(j):
                s -= D[i, k] * D[j, k]
            D[i, j] = s / djj
    for i in range(N_Q):
        s = rhs_w[i]
        for k in range(i):
            s -= D[i, k] * rhs_w[k]
        rhs_w[i] = s / D[i, i]
    for i in range(N_Q - 1, -1, -1):
        s = rhs_w[i]
        for k in range(i + 1, N_Q):
            s -= D[k, i] * rhs_w[k]
        rhs_w[i] = s / D[i, i]
    for j in range(N_Q):
        out[j] = x[6 + j]
        out[6 + j] = rhs_w[j]


@nb.njit(cache=True)
def _rhs_into(x: np.ndarray, M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float,
              B: np.ndarray, rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray,
              pv: np.ndarray, n_in: np.ndarray, n_out: np.ndarray, p_supply_abs: float,
              flags: np.ndarray, out: np.ndarray, tau: np.ndarray, work: np.ndarray) -> None:
    out[IX_SUPPLY] = 0.0
    out[IX_EXHAUST] = 0.0
    rhs(x, M, inertia, Kg, g, B, rel_off, geom, mv, pv, n_in, n_out, p_supply_abs, flags,
        out, tau, work)


#: RK4 stage weights: x_stage = x + _STAGE_H[s] * h * k[s - 1]; x += h * sum(_W[s] k[s]).
_STAGE_H = (0.0, 0.5, 0.5, 1.0)
_WEIGHT = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


@nb.njit(cache=True)
def rk4_advance(x: np.ndarray, t_ns: int, t_end_ns: int, step_ns: int, M: np.ndarray,
                inertia: np.ndarray, Kg: np.ndarray, g: float, B: np.ndarray,
                rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray, pv: np.ndarray,
                n_in: np.ndarray, n_out: np.ndarray, p_supply_abs: float,
                flags: np.ndarray) -> int:
    """Integrate ``x`` in place from ``t_ns`` to ``t_end_ns`` with classic RK4.

    Steps end on the absolute grid of ``step_ns`` (50 us) and at ``t_end_ns``,
    so an off-grid start or end gives one shorter step. Inputs (valve counts,
    supply pressure) are constant over the call. Returns the number of steps.
    The right-hand side is inlined once (one call site for the four stages).
    """
    n = x.shape[0]
    k = np.empty(n)
    acc = np.empty(n)
    xt = np.empty(n)
    tau = np.empty(N_Q)
    work = np.empty(WORK_SIZE)
    steps = 0
    t = t_ns
    while t < t_end_ns:
        t_next = (t // step_ns + 1) * step_ns
        if t_next > t_end_ns:
            t_next = t_end_ns
        h = (t_next - t) * 1e-9
        for i in range(n):
            xt[i] = x[i]
            acc[i] = 0.0
        for stage in range(4):
            if stage > 0:
                c = _STAGE_H[stage] * h
                for i in range(n):
                    xt[i] = x[i] + c * k[i]
            k[IX_SUPPLY] = 0.0
            k[IX_EXHAUST] = 0.0
            rhs(xt, M, inertia, Kg, g, B, rel_off, geom, mv, pv, n_in, n_out, p_supply_abs,
                flags, k, tau, work)
            wgt = _WEIGHT[stage]
            for i in range(n):
                acc[i] += wgt * k[i]
        for i in range(n):
            x[i] += h * acc[i]
        t = t_next
        steps += 1
    return steps


# --- the packed entry: few arguments, cheap to call ------------------------------------------
# Calling a compiled function costs about 55 ns per array argument; LucyPlant calls
# the RK4 ~20 000 times per simulated second, mostly for one step or less. So the
# plant keeps its constant inputs in two packed vectors (and its valve counts in
# one 2 x 12 array) and calls :func:`rk4_advance_packed`, which takes views of them
# and runs :func:`rk4_advance` (the same compiled code, the same arithmetic).
#
# Float vector: inertias (6), g, B = rel_matrix (6 x 6), rel_offset (6), geometry
# rows (6 x GEOMETRY_WIDTH), muscle vector, pneumatic vector, flags (2).
# Complex vector: M (6 x 6), Kg (6).
MUSCLE_WIDTH = M_HYST_RATE + 1  # plant.muscle.muscle_vector
PNEUMATIC_WIDTH = P_TREF + 1  # plant.pneumatics.pneumatic_vector
PK_INERTIA = 0
PK_G = PK_INERTIA + N_Q
PK_B = PK_G + 1
PK_REL_OFF = PK_B + N_Q * N_Q
PK_GEOM = PK_REL_OFF + N_Q
PK_MV = PK_GEOM + N_Q * GEOMETRY_WIDTH
PK_PV = PK_MV + MUSCLE_WIDTH
PK_FLAGS = PK_PV + PNEUMATIC_WIDTH
PACKED_SIZE = PK_FLAGS + 2
PKC_M = 0
PKC_KG = N_Q * N_Q
PACKED_COMPLEX_SIZE = PKC_KG + N_Q


def pack_model(M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float, B: np.ndarray,
               rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray, pv: np.ndarray,
               flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (float, complex) packed vectors of :func:`rk4_advance_packed` (copies)."""
    shapes = ((M, (N_Q, N_Q)), (inertia, (N_Q,)), (Kg, (N_Q,)), (B, (N_Q, N_Q)),
              (rel_off, (N_Q,)), (geom, (N_Q, GEOMETRY_WIDTH)), (mv, (MUSCLE_WIDTH,)),
              (pv, (PNEUMATIC_WIDTH,)), (flags, (2,)))
    for a, shape in shapes:
        if np.shape(a) != shape:
            raise ValueError(f"packed model: expected shape {shape}, got {np.shape(a)}")
    packed = np.concatenate([np.asarray(inertia, np.float64), [float(g)],
                             np.asarray(B, np.float64).ravel(), np.asarray(rel_off, np.float64),
                             np.asarray(geom, np.float64).ravel(), np.asarray(mv, np.float64),
                             np.asarray(pv, np.float64), np.asarray(flags, np.float64)])
    packed_c = np.concatenate([np.asarray(M, np.complex128).ravel(),
                               np.asarray(Kg, np.complex128)])
    assert packed.shape == (PACKED_SIZE,) and packed_c.shape == (PACKED_COMPLEX_SIZE,)
    return packed, packed_c


@nb.njit(cache=True)
def rk4_advance_packed(x: np.ndarray, t_ns: int, t_end_ns: int, step_ns: int,
                       packed: np.ndarray, packed_c: np.ndarray, valves: np.ndarray,
                       p_supply_abs: float) -> int:
    """:func:`rk4_advance` with the constant inputs packed (:func:`pack_model`) and
    ``valves`` = [n_in, n_out] (2 x 12): same steps, same arithmetic."""
    M = packed_c[PKC_M:PKC_KG].reshape((N_Q, N_Q))
    Kg = packed_c[PKC_KG:PACKED_COMPLEX_SIZE]
    inertia = packed[PK_INERTIA:PK_G]
    g = packed[PK_G]
    B = packed[PK_B:PK_REL_OFF].reshape((N_Q, N_Q))
    rel_off = packed[PK_REL_OFF:PK_GEOM]
    geom = packed[PK_GEOM:PK_MV].reshape((N_Q, GEOMETRY_WIDTH))
    mv = packed[PK_MV:PK_PV]
    pv = packed[PK_PV:PK_FLAGS]
    flags = packed[PK_FLAGS:PACKED_SIZE]
    return rk4_advance(x, t_ns, t_end_ns, step_ns, M, inertia, Kg, g, B, rel_off, geom, mv, pv,
                       valves[0], valves[1], p_supply_abs, flags)


def evaluate(x: np.ndarray, *args: object) -> tuple[np.ndarray, np.ndarray]:
    """dx/dt and joint torques at state ``x`` (Python entry, for outputs and tests)."""
    out = np.zeros(STATE_SIZE)
    tau = np.zeros(N_Q)
    _rhs_into(x, *args, out, tau, np.empty(WORK_SIZE))  # type: ignore[call-arg, arg-type]
    return out, tau
