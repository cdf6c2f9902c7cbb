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
one call (:func:`rk4_advance_packed`). The equations have one source each:
the muscles and chambers :func:`muscles_into` (eqs. 1, 4, 12-16; the walking
plant's too), the mechanics :mod:`plant.mechanics`' kernels (eqs. 10-11);
:func:`rk4_advance` and :func:`evaluate_into` (the outputs, tests and the
benchmark's scipy reference) run the same inlined right-hand side.

Cheaper right-hand sides (same equations, rounding-level differences)
--------------------------------------------------------------------
* Trigonometry: cos q and sin q come from libm once per RK4 step. A stage's
  angle is q + d with d = c h k_q (|d| ~ 1e-4 rad): its cosine and sine follow
  from the angle-addition formulas with cos d, sin d from their Taylor series
  (:func:`sincos_small`, exact to rounding for |d| <= 0.1 rad, libm beyond). A
  joint angle +/-q_a (+/- q_b) (+ offset) gets its cosine and sine from products
  of these (the offset folded into the lever geometry), the mass matrix its
  cos(q_j - q_k) likewise: no other trig call.
* Logarithms: the muscle volume (W of :mod:`plant.muscle`) needs ln eps; it comes
  from libm at a step's first stage and from ln eps0 + log1p(eps/eps0 - 1) by its
  series at the other three (:func:`log_near`).
* The muscle and pneumatic constants derived once (:func:`plant.muscle.muscle_vector`,
  :func:`plant.pneumatics.pneumatic_vector`), read as tuples (registers).
* eq. 11 by an L D L^T factorisation (no square roots).
* ``error_model="numpy"``: a division by zero gives inf/nan instead of raising,
  so the compiled code needs no check per division.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from lucy_hil.argpack import borrowed
from lucy_hil.errors import ParameterError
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
from plant.mechanics import bias_gravity_flat, mass_matrix_flat
from plant.muscle import (
    M_A,
    M_B,
    M_C,
    M_ELIN,
    M_EZERO,
    M_HYST_HALF,
    M_HYST_RATE,
    M_L,
    M_V5,
    MUSCLE_WIDTH,
    f_scalar,
    hysteresis_scalar,
    muscle_constants,
    w_of_log,
)
from plant.pneumatics import (
    P_ATM,
    P_N,
    PNEUMATIC_WIDTH,
    chamber_flows,
    pneumatic_constants,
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
#: The entries the right-hand side reads (q through its cos/sin, w, p, m).
N_DYN = 36

#: flags vector: [muscles attached (1/0), mechanism frozen (1/0)]
F_ATTACHED, F_FROZEN = 0, 1

#: A joint row (:func:`joint_rows`): first coordinate, its sign, second coordinate (-1:
#: none), its sign, then the lever geometry (plant.joints) with the angle offset folded in.
J_Q1, J_B1, J_Q2, J_B2 = range(4)
J_GEOM = 4
JOINT_WIDTH = J_GEOM + GEOMETRY_WIDTH
#: :func:`muscles_into`'s scratch, per muscle: at a step's first stage eps0, 1 / eps0 and
#: ln eps0 (kept for the step's later stages, :func:`log_near`); at every stage its
#: contraction eps, d(eps)/d(theta) (1/rad), its joint's rate (rad/s) and its torque
#: term p dV/dtheta (N m).
MS_EPS0, MS_INV_EPS0, MS_LN_EPS0, MS_EPS, MS_DEPS, MS_RATE, MS_TORQUE = (
    k * N_MUSCLES for k in range(7))
MUSCLE_SCRATCH_SIZE = 7 * N_MUSCLES

#: |d| up to which :func:`sincos_small` uses its series to d^10 / d^9 (truncation
#: < 1e-19 relative), and up to which the short series to d^4 / d^5 (truncation
#: d^6 / 720 < 1e-21).
SMALL_ANGLE_RAD = 0.1
TINY_ANGLE_RAD = 2.0 ** -10
#: |x/x0 - 1| up to which :func:`log_near` uses the log1p series to the 7th power
#: (truncation (1/256)^8 / 8 < 1e-20), and up to which the one to the 4th power
#: (truncation 2^-60 / 5 < 2e-19).
LOG_SERIES_MAX = 1.0 / 256.0
LOG_SHORT_MAX = 2.0 ** -12


@nb.njit(cache=True, error_model="numpy", inline="always")
def sincos_small(d: float) -> tuple[float, float]:
    """(cos d, sin d): Taylor series for |d| <= SMALL_ANGLE_RAD (shorter ones up to
    TINY_ANGLE_RAD: the RK4 stages' typical ~1e-4 rad), libm beyond."""
    ad = abs(d)
    d2 = d * d
    if ad <= TINY_ANGLE_RAD:
        return (1.0 - d2 * (1.0 / 2.0 - d2 * (1.0 / 24.0)),
                d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0))))
    if ad > SMALL_ANGLE_RAD:
        return math.cos(d), math.sin(d)
    cd = 1.0 - d2 * (1.0 / 2.0 - d2 * (1.0 / 24.0 - d2 * (1.0 / 720.0 - d2 * (
        1.0 / 40320.0 - d2 * (1.0 / 3628800.0)))))
    sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 * (1.0 / 5040.0 - d2 * (
        1.0 / 362880.0)))))
    return cd, sd


@nb.njit(cache=True, error_model="numpy", inline="always")
def log_near(x: float, x0: float, inv_x0: float, ln_x0: float) -> float:
    """ln x from ln x0 (and 1/x0) of a nearby x0 > 0: ln x0 + log1p(x/x0 - 1) by its series
    to the 4th power when |x/x0 - 1| <= LOG_SHORT_MAX (an RK4 step's typical change), to
    the 7th when <= LOG_SERIES_MAX, libm otherwise."""
    d = (x - x0) * inv_x0
    ad = abs(d)
    if x0 > 0.0 and ad <= LOG_SHORT_MAX:
        return ln_x0 + d * (1.0 - d * (1.0 / 2.0 - d * (1.0 / 3.0 - d * (1.0 / 4.0))))
    if not (x0 > 0.0 and ad <= LOG_SERIES_MAX):
        return math.log(x)
    return ln_x0 + d * (1.0 - d * (1.0 / 2.0 - d * (1.0 / 3.0 - d * (1.0 / 4.0 - d * (
        1.0 / 5.0 - d * (1.0 / 6.0 - d * (1.0 / 7.0)))))))


@nb.njit(cache=True, error_model="numpy", inline="always")
def chamber(eps: float, ln_eps: float, deps: float, rate: float, p: float, m: float,
            n_in: float, n_out: float, p_supply_abs: float, mv: tuple[float, ...],
            pv: tuple[float, ...]) -> tuple[float, float, float, float, float]:
    """One muscle (eqs. 1, 4, 12-16): (dp/dt, dm/dt, m_dot in, m_dot out, its torque term
    p dV/dtheta (with hysteresis)) at contraction ``eps`` (ln eps given), d(eps)/d(theta)
    ``deps``, joint rate ``rate`` (rad/s), gauge pressure ``p`` (Pa), air mass ``m`` (kg)
    and valve counts; ``mv``, ``pv``: :func:`plant.muscle.muscle_constants`,
    :func:`plant.pneumatics.pneumatic_constants`.

    V = V5 + l^3 W(eps), dV/dtheta = l^3 f(eps) d(eps)/d(theta) (eq. 1 and plant.muscle).
    """
    lm = mv[M_L]
    l3 = lm * lm * lm
    volume = mv[M_V5] + l3 * w_of_log(eps, ln_eps, mv)
    f = f_scalar(eps, mv[M_A], mv[M_B], mv[M_C], mv[M_ELIN], mv[M_EZERO])
    dv_dtheta = l3 * f * deps
    vdot = dv_dtheta * rate
    p_abs = pv[P_ATM] + p
    if n_in == 0.0 and n_out == 0.0:  # closed muscle: the common case
        dp = -pv[P_N] * p_abs * vdot / volume
        dm = 0.0
        m_in = 0.0
        m_ex = 0.0
    else:
        m_in, m_ex, energy = chamber_flows(p_abs, volume, m, n_in, n_out, p_supply_abs, pv)
        dp = pv[P_N] / volume * (energy - p_abs * vdot)  # eq. 12
        dm = m_in - m_ex  # eq. 16
    h_half = mv[M_HYST_HALF]
    if h_half == 0.0:
        torque = p * dv_dtheta
    else:
        torque = p * dv_dtheta * hysteresis_scalar(deps * rate, h_half, mv[M_HYST_RATE])
    return dp, dm, m_in, m_ex, torque


@nb.njit(cache=True, error_model="numpy", inline="always")
def muscles_into(first: bool, c: np.ndarray, s: np.ndarray, rates: np.ndarray, moving: bool,
                 joints: np.ndarray, mv: tuple[float, ...], pv: tuple[float, ...],
                 n_in: np.ndarray, n_out: np.ndarray, p_supply_abs: float, attached: float,
                 x: np.ndarray, out: np.ndarray, tau: np.ndarray, scratch: np.ndarray) -> None:
    """The six joints' muscles and chambers (eqs. 1, 4, 12-16): pressure and air-mass
    derivatives, the per-muscle and total supply / exhaust flows into ``out`` (at their
    state indices), joint torques (N m) into ``tau``.

    ``c``, ``s``, ``rates``: cos, sin and rates of the coordinates the joint rows
    (:func:`joint_rows`, flat in ``joints``) refer to; ``moving`` False holds the
    joints still (their rates count as 0). ``x`` holds the pressures and air masses at
    their state indices. ``scratch``: :data:`MUSCLE_SCRATCH_SIZE` values (``MS_*``);
    ``first``: ln eps from libm, kept there for the later stages of the step, which
    find it from there (:func:`log_near`).

    Two passes: every joint's contractions (their square roots and divisions do not
    wait for one another), then every muscle's chamber; the same operations on the
    same values as one pass joint by joint (the sums in the same order), and the RK4
    1.24-1.29x faster (``bench/bench_same_time.py --workload rk4`` against the one
    pass, commit 534a967).
    """
    lm = mv[M_L]
    for kj in range(N_Q):
        row = JOINT_WIDTH * kj
        # e^{i theta} = e^{i b1 q_j1} (e^{i b2 q_j2}); the offset is in the geometry
        j1 = int(joints[row + J_Q1])
        b1 = joints[row + J_B1]
        ct = c[j1]
        st = b1 * s[j1]
        rate = b1 * rates[j1]
        j2 = int(joints[row + J_Q2])
        if j2 >= 0:
            b2 = joints[row + J_B2]
            s2 = b2 * s[j2]
            ct, st = ct * c[j2] - st * s2, st * c[j2] + ct * s2
            rate += b2 * rates[j2]
        if not moving:
            rate = 0.0
        gi = row + J_GEOM
        e1, de1, e2, de2 = contractions(ct, st, joints[gi + G_COS1], joints[gi + G_SIN1],
                                        joints[gi + G_COS2], joints[gi + G_SIN2],
                                        joints[gi + G_D], joints[gi + G_R], joints[gi + G_ROD],
                                        lm)
        m1 = 2 * kj
        scratch[MS_EPS + m1] = e1
        scratch[MS_EPS + m1 + 1] = e2
        scratch[MS_DEPS + m1] = de1
        scratch[MS_DEPS + m1 + 1] = de2
        scratch[MS_RATE + m1] = rate
        scratch[MS_RATE + m1 + 1] = rate
    supply = 0.0
    exhaust = 0.0
    for mi in range(N_MUSCLES):  # muscle 2k + i: joint k, muscle i
        eps = scratch[MS_EPS + mi]
        if first:
            ln_eps = math.log(eps)
            scratch[MS_EPS0 + mi] = eps
            scratch[MS_INV_EPS0 + mi] = 1.0 / eps
            scratch[MS_LN_EPS0 + mi] = ln_eps
        else:
            ln_eps = log_near(eps, scratch[MS_EPS0 + mi], scratch[MS_INV_EPS0 + mi],
                              scratch[MS_LN_EPS0 + mi])
        dp, dm, m_in, m_ex, t_i = chamber(eps, ln_eps, scratch[MS_DEPS + mi],
                                          scratch[MS_RATE + mi], x[12 + mi], x[24 + mi],
                                          n_in[mi], n_out[mi], p_supply_abs, mv, pv)
        out[12 + mi] = dp
        out[24 + mi] = dm
        out[38 + mi] = m_in
        out[50 + mi] = m_ex
        supply += m_in
        exhaust += m_ex
        scratch[MS_TORQUE + mi] = t_i
    for kj in range(N_Q):
        torque = 0.0
        torque += scratch[MS_TORQUE + 2 * kj]
        torque += scratch[MS_TORQUE + 2 * kj + 1]
        tau[kj] = attached * torque
    out[IX_SUPPLY] = supply
    out[IX_EXHAUST] = exhaust


@nb.njit(cache=True, error_model="numpy", inline="always")
def ldl_factor(n: int, D: np.ndarray) -> None:
    """Factor a symmetric positive definite n x n ``D`` (flat, row-major) as L diag(d) L^T
    in place, for :func:`ldl_solve` (eq. 11): below the diagonal L, on it 1/d, above it
    L d. No square roots, one division per column."""
    for j in range(n):
        d = D[(n + 1) * j]
        for k in range(j):
            d -= D[n * j + k] * D[n * k + j]  # L_jk (L_jk d_k)
        inv = 1.0 / d
        D[(n + 1) * j] = inv
        for i in range(j + 1, n):
            u = D[n * i + j]
            for k in range(j):
                u -= D[n * i + k] * D[n * k + j]
            D[n * j + i] = u  # L_ij d_j
            D[n * i + j] = u * inv  # L_ij


@nb.njit(cache=True, error_model="numpy", inline="always")
def ldl_solve(n: int, D: np.ndarray, b: np.ndarray) -> None:
    """``b`` := D^-1 b for ``D`` factored by :func:`ldl_factor`."""
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= D[n * i + k] * b[k]
        b[i] = t
    for i in range(n):
        b[i] *= D[(n + 1) * i]
    for ii in range(n):
        i = n - 1 - ii
        t = b[i]
        for k in range(i + 1, n):
            t -= D[n * k + i] * b[k]
        b[i] = t


# --- the packed model ----------------------------------------------------------------------
# A compiled call costs some 100 ns per argument (more per array), and the plant calls the
# RK4 ~20 000 times per simulated second, mostly for one step or less: so the inputs, the
# constants and the scratch space live in one float vector and one complex vector
# (:func:`pack_model`), and the RK4 takes five arguments (x, t, t_end and the two).
#
# Float vector: the inputs (written by the plant between calls; the same block leads the
# walking plant's vector): RK4 grid step ns, absolute supply pressure Pa, inlets open and
# outlets open per muscle (12 + 12); then inertias (6), g, joint rows (6 x JOINT_WIDTH),
# muscle vector, pneumatic vector, flags (2); then scratch (written before it is read in
# every call). Complex: M (6 x 6), Kg (6).
IN_STEP = 0
IN_SUPPLY = 1
IN_N_IN = 2
IN_N_OUT = IN_N_IN + N_MUSCLES
INPUTS_SIZE = IN_N_OUT + N_MUSCLES
PK_INERTIA = INPUTS_SIZE
PK_G = PK_INERTIA + N_Q
PK_JOINTS = PK_G + 1
PK_MV = PK_JOINTS + N_Q * JOINT_WIDTH
PK_PV = PK_MV + MUSCLE_WIDTH
PK_FLAGS = PK_PV + PNEUMATIC_WIDTH
PK_K = PK_FLAGS + 2  # a stage's dx/dt
PK_ACC = PK_K + STATE_SIZE  # the stages' weighted sum
PK_XT = PK_ACC + STATE_SIZE  # a stage's state (its first N_DYN entries)
PK_C0 = PK_XT + N_DYN  # cos q at the step's start
PK_S0 = PK_C0 + N_Q
PK_C = PK_S0 + N_Q  # cos q at a stage
PK_S = PK_C + N_Q
PK_TAU = PK_S + N_Q  # joint torques, N m
PK_D = PK_TAU + N_Q  # D(q), then its factors
PK_RW = PK_D + N_Q * N_Q  # B^T tau - C w - G, then w_dot
PK_BIAS = PK_RW + N_Q
PK_GRAV = PK_BIAS + N_Q
PK_MUSCLES = PK_GRAV + N_Q  # muscles_into's scratch


def dense_blocks(start: int, n: int) -> tuple[int, int, int, int, int, int]:
    """Where a packed vector keeps the RK4's continuous extension (plant.inputs.advance)
    for a state of ``n`` values, from ``start``: the state at the start of the step the
    plant's time lies in (XG), its end (XB), the state last written by the extension
    (XV), that step's four stages (KA); then scratch, the stages of the last step any
    call took (STAGES); and the vector's end."""
    return start, start + n, start + 2 * n, start + 3 * n, start + 7 * n, start + 11 * n


PK_XG, PK_XB, PK_XV, PK_KA, PK_STAGES, PACKED_SIZE = dense_blocks(PK_MUSCLES + MUSCLE_SCRATCH_SIZE,
                                                                  STATE_SIZE)
PKC_M = 0
PKC_KG = N_Q * N_Q
PACKED_COMPLEX_SIZE = PKC_KG + N_Q


def joint_rows(B: np.ndarray, offset: np.ndarray, geom: np.ndarray) -> np.ndarray:
    """Per joint k (rows of B: theta_k = sum_j B_kj q_j + offset_k) the row of
    :func:`muscles_into`: [j1, b1, j2, b2, geometry row with the offset folded in]
    (6 x JOINT_WIDTH). A joint angle must be +/-q_a or +/-q_a +/- q_b."""
    rows = np.zeros((N_Q, JOINT_WIDTH))
    for k in range(N_Q):
        (cols,) = np.nonzero(B[k])
        if not 1 <= cols.size <= 2 or np.any(np.abs(B[k, cols]) != 1.0):
            raise ParameterError(f"joint {k}: a joint angle must be +/-q_a or +/-q_a +/- q_b, "
                                 f"got the row {B[k].tolist()}")
        rows[k, J_Q1], rows[k, J_B1] = cols[0], B[k, cols[0]]
        rows[k, J_Q2], rows[k, J_B2] = (cols[1], B[k, cols[1]]) if cols.size == 2 else (-1, 0.0)
        # theta = off + theta': phi_1 = a1 - theta and phi_2 = a2 + theta (plant.joints) are
        # (a1 - off) - theta' and (a2 + off) + theta'.
        row = np.array(geom[k], dtype=float)
        if offset[k] != 0.0:
            co, so = math.cos(offset[k]), math.sin(offset[k])
            c1, s1, c2, s2 = row[G_COS1], row[G_SIN1], row[G_COS2], row[G_SIN2]
            row[G_COS1], row[G_SIN1] = c1 * co + s1 * so, s1 * co - c1 * so
            row[G_COS2], row[G_SIN2] = c2 * co - s2 * so, s2 * co + c2 * so
        rows[k, J_GEOM:] = row
    return rows


def pack_model(M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, g: float, B: np.ndarray,
               rel_off: np.ndarray, geom: np.ndarray, mv: np.ndarray, pv: np.ndarray,
               flags: np.ndarray, step_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """The (float, complex) packed vectors of :func:`rk4_advance_packed` (copies); the
    inputs start as: valves closed, supply 0 Pa absolute."""
    shapes = ((M, (N_Q, N_Q)), (inertia, (N_Q,)), (Kg, (N_Q,)), (B, (N_Q, N_Q)),
              (rel_off, (N_Q,)), (geom, (N_Q, GEOMETRY_WIDTH)), (mv, (MUSCLE_WIDTH,)),
              (pv, (PNEUMATIC_WIDTH,)), (flags, (2,)))
    for a, shape in shapes:
        if np.shape(a) != shape:
            raise ValueError(f"packed model: expected shape {shape}, got {np.shape(a)}")
    packed = np.zeros(PACKED_SIZE)
    packed[IN_STEP] = float(step_ns)
    packed[PK_INERTIA:PK_G] = inertia
    packed[PK_G] = float(g)
    packed[PK_JOINTS:PK_MV] = joint_rows(np.asarray(B, float), np.asarray(rel_off, float),
                                         np.asarray(geom, float)).ravel()
    packed[PK_MV:PK_PV] = mv
    packed[PK_PV:PK_FLAGS] = pv
    packed[PK_FLAGS:PK_K] = flags
    packed_c = np.concatenate([np.asarray(M, np.complex128).ravel(),
                               np.asarray(Kg, np.complex128)])
    assert packed_c.shape == (PACKED_COMPLEX_SIZE,)
    return packed, packed_c


#: RK4 stage weights: x_stage = x + _STAGE_H[s] * h * k[s - 1]; x += h * sum(_W[s] k[s]).
_STAGE_H = (0.0, 0.5, 0.5, 1.0)
_WEIGHT = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


@nb.njit(cache=True, inline="always")
def stage_h(stage: int) -> float:
    """``_STAGE_H[stage]`` for stage 1..3, and :func:`stage_weight` ``_WEIGHT[stage]``,
    chosen by comparisons: indexing a tuple by a variable gives a kernel a raise path
    (IndexError), past which LLVM keeps the reference counts of all its views."""
    return _STAGE_H[1] if stage < 3 else _STAGE_H[3]


@nb.njit(cache=True, inline="always")
def stage_weight(stage: int) -> float:
    """``_WEIGHT[stage]`` (:func:`stage_h`)."""
    return _WEIGHT[0] if stage == 0 or stage == 3 else _WEIGHT[1]


@nb.njit(cache=True, error_model="numpy", inline="always")
def rk4_advance(x: np.ndarray, t_ns: int, t_end_ns: int, packed: np.ndarray,
                packed_c: np.ndarray, out: np.ndarray) -> int:
    """Integrate ``x`` in place from ``t_ns`` to ``t_end_ns`` with classic RK4; returns
    the number of steps.

    Steps end on the absolute grid of packed[IN_STEP] (50 us) and at ``t_end_ns``, so an
    off-grid start or end gives one shorter step. The inputs (valve counts, supply
    pressure, the flags: all in ``packed``) are constant over the call. With ``t_end_ns == t_ns`` it
    integrates nothing and evaluates the right-hand side at ``x`` instead: dx/dt into
    ``out``, the joint torques (N m) into packed[PK_TAU:] (:func:`evaluate_into`). This
    one body is the right-hand side (eqs. 1, 4, 9-16) for both.
    """
    packed = borrowed(packed)  # the views below count no references (lucy_hil.argpack)
    packed_c = borrowed(packed_c)
    step_ns = int(packed[IN_STEP])
    p_supply_abs = packed[IN_SUPPLY]
    n_in = packed[IN_N_IN:IN_N_OUT]
    n_out = packed[IN_N_OUT:INPUTS_SIZE]
    mv = muscle_constants(packed[PK_MV:PK_PV])
    pv = pneumatic_constants(packed[PK_PV:PK_FLAGS])
    joints = packed[PK_JOINTS:PK_MV]
    inertia = packed[PK_INERTIA:PK_G]
    g = packed[PK_G]
    attached = packed[PK_FLAGS + F_ATTACHED]
    frozen = packed[PK_FLAGS + F_FROZEN] != 0.0
    m_flat = packed_c[PKC_M:PKC_KG]
    m_re = m_flat.real
    m_im = m_flat.imag
    kg = packed_c[PKC_KG:PACKED_COMPLEX_SIZE]
    kg_re = kg.real
    kg_im = kg.imag
    evaluate = t_end_ns == t_ns
    k = out if evaluate else packed[PK_K:PK_K + STATE_SIZE]
    acc = packed[PK_ACC:PK_ACC + STATE_SIZE]
    xt = packed[PK_XT:PK_XT + N_DYN]
    wt = xt[6:12]
    c0 = packed[PK_C0:PK_S0]
    s0 = packed[PK_S0:PK_C]
    c = packed[PK_C:PK_S]
    s = packed[PK_S:PK_TAU]
    tau = packed[PK_TAU:PK_D]
    D = packed[PK_D:PK_RW]
    rw = packed[PK_RW:PK_BIAS]
    bias = packed[PK_BIAS:PK_GRAV]
    grav = packed[PK_GRAV:PK_MUSCLES]
    muscle_scratch = packed[PK_MUSCLES:PK_XG]
    stages = packed[PK_STAGES:PACKED_SIZE]
    steps = 0
    t = t_ns
    while evaluate or t < t_end_ns:
        t_next = (t // step_ns + 1) * step_ns
        if t_next > t_end_ns:
            t_next = t_end_ns
        h = (t_next - t) * 1e-9
        for j in range(N_Q):
            c0[j] = math.cos(x[j])
            s0[j] = math.sin(x[j])
            c[j] = c0[j]
            s[j] = s0[j]
        for i in range(N_DYN):
            xt[i] = x[i]
        for stage in range(4):
            if stage > 0:
                ch = stage_h(stage) * h
                for j in range(N_Q):  # cos, sin of q + ch k_q by angle addition
                    cd, sd = sincos_small(ch * k[j])
                    c[j] = c0[j] * cd - s0[j] * sd
                    s[j] = s0[j] * cd + c0[j] * sd
                for i in range(N_Q, N_DYN):
                    xt[i] = x[i] + ch * k[i]
            # ===== the right-hand side at (xt; c, s = cos q, sin q) into k ==============
            # D(q) factored, C(q,w) w and G(q) first (eq. 10): none of it waits for the
            # muscles, so the factorisation's divisions overlap with them
            if not frozen:
                mass_matrix_flat(N_Q, m_re, m_im, inertia, c, s, D)
                ldl_factor(N_Q, D)
                bias_gravity_flat(N_Q, m_re, m_im, kg_re, kg_im, g, c, s, wt, bias, grav)
            muscles_into(stage == 0, c, s, wt, not frozen, joints, mv, pv, n_in, n_out,
                         p_supply_abs, attached, xt, k, tau, muscle_scratch)
            if frozen:
                for j in range(N_Q):
                    k[j] = 0.0
                    k[6 + j] = 0.0
            else:
                # D w_dot = B^T tau - C(q,w) w - G(q) (eq. 11)
                for j in range(N_Q):
                    rw[j] = -bias[j] - grav[j]
                for kj in range(N_Q):  # B^T tau, row by row of B
                    row = PK_JOINTS + JOINT_WIDTH * kj
                    tq = tau[kj]
                    rw[int(packed[row + J_Q1])] += packed[row + J_B1] * tq
                    j2 = int(packed[row + J_Q2])
                    if j2 >= 0:
                        rw[j2] += packed[row + J_B2] * tq
                ldl_solve(N_Q, D, rw)
                for j in range(N_Q):
                    k[j] = wt[j]
                    k[6 + j] = rw[j]
            # ===== end of the right-hand side =========================================
            if evaluate:
                return 0
            wgt = stage_weight(stage)
            rec = stage * STATE_SIZE
            if stage == 0:
                for i in range(STATE_SIZE):
                    acc[i] = wgt * k[i]
                    stages[i] = k[i]
            else:
                for i in range(STATE_SIZE):
                    acc[i] += wgt * k[i]
                    stages[rec + i] = k[i]
        for i in range(STATE_SIZE):
            x[i] += h * acc[i]
        t = t_next
        steps += 1
    return steps


@nb.njit(cache=True, error_model="numpy")
def rk4_advance_packed(x: np.ndarray, t_ns: int, t_end_ns: int, packed: np.ndarray,
                       packed_c: np.ndarray) -> int:
    """:func:`rk4_advance` for the packed model (:func:`pack_model`); nothing happens
    unless ``t_end_ns > t_ns``."""
    if t_end_ns <= t_ns:
        return 0
    return rk4_advance(x, t_ns, t_end_ns, packed, packed_c, x)


@nb.njit(cache=True, error_model="numpy")
def dense_output(xg: np.ndarray, stages: np.ndarray, h: float, theta: float,
                 out: np.ndarray) -> None:
    """The state a fraction ``theta`` (0 < theta < 1) into the RK4 step of ``h`` s from
    ``xg`` whose stages are ``stages`` (4 x the state's size, flat: the step's k1..k4,
    as :func:`rk4_advance` leaves them in packed[PK_STAGES:], the walking RK4 in its
    own vector's) into ``out``:
    classic RK4's continuous extension of order 3 (Hairer, Norsett & Wanner, Solving
    ODEs I, II.6),

        x(t0 + theta h) = x0 + h (b1 k1 + b2 k2 + b3 k3 + b4 k4),
        b1 = theta - 3 theta^2/2 + 2 theta^3/3,  b2 = b3 = theta^2 - 2 theta^3/3,
        b4 = -theta^2/2 + 2 theta^3/3,

    which is the step's own end at theta = 1 (the weights 1/6, 1/3, 1/3, 1/6) and, being
    linear in the stages, keeps every linear invariant the step keeps (a muscle's air
    mass against the air it drew and let out)."""
    t2 = theta * theta
    t3 = t2 * theta
    b1 = h * (theta - 1.5 * t2 + t3 * (2.0 / 3.0))
    b23 = h * (t2 - t3 * (2.0 / 3.0))
    b4 = h * (t3 * (2.0 / 3.0) - 0.5 * t2)
    n = out.shape[0]
    for i in range(n):
        out[i] = xg[i] + (b1 * stages[i] + b23 * (stages[n + i] + stages[2 * n + i])
                          + b4 * stages[3 * n + i])


@nb.njit(cache=True, error_model="numpy")
def evaluate_into(x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
                  out: np.ndarray) -> None:
    """dx/dt at state ``x`` into ``out`` (:data:`STATE_SIZE`), joint torques (N m) into
    packed[PK_TAU:PK_TAU + 6]: :func:`rk4_advance`'s right-hand side."""
    rk4_advance(x, 0, 0, packed, packed_c, out)


def evaluate(x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
    """(dx/dt, joint torques N m) at state ``x`` (the Python entry: outputs and tests)."""
    out = np.zeros(STATE_SIZE)
    evaluate_into(np.ascontiguousarray(x, dtype=np.float64), packed, packed_c, out)
    return out, packed[PK_TAU:PK_TAU + N_Q].copy()
