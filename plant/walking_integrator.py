"""The walking plant's right-hand side and RK4: floating base, muscles, floor contact.

State vector (SI): the first :data:`plant.integrator.STATE_SIZE` entries have
LucyPlant's layout, with the six leg links' angles measured from the upper
body (``phi = th_leg - th_b``: the joint angles are ``B phi`` with the
suspended configuration's constant matrix, :data:`plant.floating.B_PHI`):

* ``x[0:6]``   phi: left shank, left thigh, left foot, right thigh, right shank,
  right foot, rad; ``x[6:12]`` their rates, rad/s;
* ``x[12:...]`` the muscles' gauge pressures, air masses and the air integrals
  exactly as in :mod:`plant.integrator` (up to ``STATE_SIZE``);

then the walking plant's own (offsets ``WX_*``):

* ``x[WX_BASE:+3]``      hip x, hip y (m, world frame), upper-body angle th_b (rad);
* ``x[WX_BASE_RATE:+3]`` their rates, m/s and rad/s;
* ``x[WX_SHEAR:+4]``     the sole's tangential deflection at each heel and toe, m
  (:mod:`plant.ground`; order :data:`plant.floating.CONTACT_POINTS`);
* ``x[WX_DISSIPATED]``   energy the floor has taken out of the robot, J (the
  integral of :func:`plant.ground.contact_force`'s dissipated power);
* ``x[WX_EXTERNAL]``     work done on the robot by the external force, J.

One source per equation: the muscles and chambers are
:func:`plant.integrator.muscles_into` (eqs. 1, 4, 12-16; LucyPlant's own),
given the leg angles' cosines, sines and rates and the joint matrix
:data:`plant.floating.B_PHI`; the mass matrix, bias and gravity blocks are
:mod:`plant.mechanics`' kernels (eqs. 10-11), assembled and solved for the
floating base by :mod:`plant.floating`; the floor's forces are
:func:`plant.ground.contact_force`.

Trigonometry as in :mod:`plant.integrator`: cos and sin of th_b and of the six
phi from libm once per RK4 step, at the other stages by angle addition with a
small increment (:func:`plant.integrator.sincos_small`); the absolute angles
th_j = phi_j + th_b likewise (:func:`angles_into`).

Holds (``WP_HOLD``): 0 free; 1 *braced* - the joints locked at their angles (the
muscles see no motion), the robot a rigid body free on the floor; 2 *pinned* -
nothing moves. Held leg rates are kept and take effect when let go (as
LucyPlant's frozen mechanism).

Fall check, after every RK4 step: a knee, the hip or the head (the top of the
upper body) below the floor, or the upper body tilted beyond the limit; the
first is recorded in the packed vector (``WP_FALL``: code, t_ns).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from lucy_hil.argpack import borrowed
from plant.floating import (
    B7,
    B_PHI,
    CONTACT_LEG,
    N_ANGLES,
    N_DOF,
    FloatingMechanics,
    base_coupling_into,
    point_into,
    solve_floating_into,
    solve_rigid_into,
)
from plant.ground import contact_force
from plant.integrator import (
    IN_N_IN,
    IN_N_OUT,
    IN_STEP,
    IN_SUPPLY,
    INPUTS_SIZE,
    JOINT_WIDTH,
    MUSCLE_SCRATCH_SIZE,
    MUSCLE_WIDTH,
    PNEUMATIC_WIDTH,
    STATE_SIZE,
    dense_blocks,
    joint_rows,
    muscles_into,
    sincos_small,
    stage_h,
    stage_weight,
)
from plant.mechanics import bias_gravity_into, mass_matrix_into
from plant.muscle import muscle_constants
from plant.params import PlantParams
from plant.pneumatics import pneumatic_constants

N_LEG = 6
N_CONTACTS = 4
N_GROUND = 5  # k, c, mu, k_t, c_t

# --- state ------------------------------------------------------------------------------------
WX_BASE = STATE_SIZE
WX_BASE_RATE = WX_BASE + 3
WX_SHEAR = WX_BASE + 6
WX_DISSIPATED = WX_SHEAR + N_CONTACTS
WX_EXTERNAL = WX_DISSIPATED + 1
WALKING_STATE_SIZE = WX_EXTERNAL + 1

# --- holds and fall codes ---------------------------------------------------------------------
HOLD_FREE, HOLD_BRACED, HOLD_PINNED = 0, 1, 2
FALL_NONE, FALL_LEFT_KNEE, FALL_RIGHT_KNEE, FALL_HIP, FALL_HEAD, FALL_BODY_ANGLE = range(6)
FALL_WHAT: dict[int, str] = {FALL_LEFT_KNEE: "the left knee touched the floor",
                             FALL_RIGHT_KNEE: "the right knee touched the floor",
                             FALL_HIP: "the hip touched the floor",
                             FALL_HEAD: "the head (top of the upper body) touched the floor",
                             FALL_BODY_ANGLE: "the upper body tilted past the limit"}

# --- the packed model (float vector; the complex one holds M, Kg and the contact rows) -----
# The RK4's inputs lead the vector as LucyPlant's (plant.integrator.IN_*).
WP_B7 = INPUTS_SIZE
WP_JOINTS = WP_B7 + N_LEG * N_ANGLES  # plant.integrator.joint_rows of B_PHI (no offsets)
WP_MV = WP_JOINTS + N_LEG * JOINT_WIDTH
WP_PV = WP_MV + MUSCLE_WIDTH
WP_FLAGS = WP_PV + PNEUMATIC_WIDTH  # plant.integrator's flags: muscles attached, frozen
WP_INERTIA = WP_FLAGS + 2
WP_MASS = WP_INERTIA + N_ANGLES
WP_G = WP_MASS + 1
WP_GROUND = WP_G + 1  # N_GROUND: k, c, mu, k_t, c_t
WP_FALL_LEN = WP_GROUND + N_GROUND  # left thigh, right thigh, upper body
WP_FALL_ANGLE = WP_FALL_LEN + 3
WP_HOLD = WP_FALL_ANGLE + 1
WP_FORCE = WP_HOLD + 1  # f_x N, f_y N, height above the hip along the upper body m
WP_FALL = WP_FORCE + 3  # written by the kernel: code, t_ns
WP_MUSCLES = WP_FALL + 2  # plant.integrator.muscles_into's scratch (MUSCLE_SCRATCH_SIZE)
# The RK4's continuous extension (plant.integrator.dense_blocks)
WP_XG, WP_XB, WP_XV, WP_KA, WP_STAGES, WALKING_PACKED_SIZE = dense_blocks(
    WP_MUSCLES + MUSCLE_SCRATCH_SIZE, WALKING_STATE_SIZE)
WPC_M = 0
WPC_KG = WPC_M + N_ANGLES * N_ANGLES
WPC_KC = WPC_KG + N_ANGLES
WALKING_PACKED_COMPLEX_SIZE = WPC_KC + N_CONTACTS * N_ANGLES

#: Walking work space: zr, zi, w, bias, grav, cx, cy, jx, jy, px, py, then cos and sin of
#: [th_b, phi] at a stage and at the step's start (7 each), f, a (9 each).
(_WK_ZR, _WK_ZI, _WK_W, _WK_BIAS, _WK_GRAV, _WK_CX, _WK_CY, _WK_JX, _WK_JY, _WK_PX, _WK_PY,
 _WK_C, _WK_S, _WK_C0, _WK_S0) = (N_ANGLES * i for i in range(15))
_WK_F = 15 * N_ANGLES
_WK_A = _WK_F + N_DOF
WALKING_WORK_SIZE = _WK_A + N_DOF


def pack_walking_model(mech: FloatingMechanics, params: PlantParams, geom: np.ndarray,
                       mv: np.ndarray, pv: np.ndarray, muscles_attached: bool,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The (float, complex) packed vectors of :func:`walking_rk4_packed` (free, no force;
    the inputs: valves closed, supply 0 Pa absolute)."""
    gr = params.ground
    parts = ((B7, N_LEG * N_ANGLES),
             (joint_rows(B_PHI, np.zeros(N_LEG), geom), N_LEG * JOINT_WIDTH),
             (mv, MUSCLE_WIDTH), (pv, PNEUMATIC_WIDTH))
    for a, size in parts:
        if np.size(a) != size:
            raise ValueError(f"walking model: expected {size} values, got {np.size(a)}")
    inputs = np.zeros(INPUTS_SIZE)
    inputs[IN_STEP] = float(params.integrator.step_ns)
    packed = np.concatenate([
        inputs, *(np.asarray(a, np.float64).ravel() for a, _ in parts),
        [1.0 if muscles_attached else 0.0, 0.0], mech.inertias_kgm2,
        [mech.total_mass_kg, mech.gravity_mps2],
        [gr.stiffness_n_per_m, gr.dissipation_s_per_m, gr.friction_coefficient,
         gr.tangential_stiffness_n_per_m, gr.tangential_damping_n_s_per_m],
        mech.fall_lengths_m, [gr.fall_body_angle_rad], [float(HOLD_FREE)], [0.0, 0.0, 0.0],
        [float(FALL_NONE), 0.0], np.zeros(MUSCLE_SCRATCH_SIZE),
        np.zeros(WALKING_PACKED_SIZE - WP_XG)])
    packed_c = np.concatenate([mech.M.ravel(), mech.Kg, mech.K_contact.ravel()])
    assert packed.shape == (WALKING_PACKED_SIZE,)
    assert packed_c.shape == (WALKING_PACKED_COMPLEX_SIZE,)
    return packed, packed_c


@nb.njit(cache=True, error_model="numpy", inline="always")
def unpack(packed: np.ndarray, packed_c: np.ndarray) -> tuple:  # type: ignore[type-arg]
    """Views of the packed model in :func:`walking_rhs`'s argument order (B ... ground)."""
    return (packed[WP_B7:WP_JOINTS].reshape((N_LEG, N_ANGLES)), packed[WP_JOINTS:WP_MV],
            muscle_constants(packed[WP_MV:WP_PV]), pneumatic_constants(packed[WP_PV:WP_FLAGS]),
            packed[WP_FLAGS:WP_INERTIA],
            packed_c[WPC_M:WPC_KG].reshape((N_ANGLES, N_ANGLES)), packed_c[WPC_KG:WPC_KC],
            packed_c[WPC_KC:WALKING_PACKED_COMPLEX_SIZE].reshape((N_CONTACTS, N_ANGLES)),
            packed[WP_INERTIA:WP_MASS], packed[WP_GROUND:WP_GROUND + N_GROUND])


@nb.njit(cache=True, error_model="numpy", inline="always")
def work_views(wk: np.ndarray) -> tuple:  # type: ignore[type-arg]
    """The scratch arrays in ``wk`` (:data:`WALKING_WORK_SIZE`): zr, zi, w, bias, grav, cx,
    cy, jx, jy, px, py, c, s (7 each), f, a (9 each)."""
    return (wk[_WK_ZR:_WK_ZR + N_ANGLES], wk[_WK_ZI:_WK_ZI + N_ANGLES],
            wk[_WK_W:_WK_W + N_ANGLES], wk[_WK_BIAS:_WK_BIAS + N_ANGLES],
            wk[_WK_GRAV:_WK_GRAV + N_ANGLES], wk[_WK_CX:_WK_CX + N_ANGLES],
            wk[_WK_CY:_WK_CY + N_ANGLES], wk[_WK_JX:_WK_JX + N_ANGLES],
            wk[_WK_JY:_WK_JY + N_ANGLES], wk[_WK_PX:_WK_PX + N_ANGLES],
            wk[_WK_PY:_WK_PY + N_ANGLES], wk[_WK_C:_WK_C + N_ANGLES],
            wk[_WK_S:_WK_S + N_ANGLES], wk[_WK_F:_WK_F + N_DOF], wk[_WK_A:_WK_A + N_DOF])


@nb.njit(cache=True, error_model="numpy", inline="always")
def own_angles_into(x: np.ndarray, c: np.ndarray, s: np.ndarray) -> None:
    """cos and sin of the state's own angles [th_b, phi (6)] at state ``x`` (libm)."""
    th_b = x[WX_BASE + 2]
    c[0] = math.cos(th_b)
    s[0] = math.sin(th_b)
    for j in range(N_LEG):
        c[1 + j] = math.cos(x[j])
        s[1 + j] = math.sin(x[j])


@nb.njit(cache=True, error_model="numpy", inline="always")
def angles_into(x: np.ndarray, hold: float, c: np.ndarray, s: np.ndarray, zr: np.ndarray,
                zi: np.ndarray, w: np.ndarray) -> None:
    """cos, sin and rates of the seven absolute angles (upper body first) at state ``x``,
    from the cosines and sines ``c``, ``s`` of [th_b, phi] (:func:`own_angles_into`):
    th_j = phi_j + th_b by angle addition.

    Braced: every angle turns with the upper body; pinned: nothing turns.
    """
    w_b = 0.0 if hold == HOLD_PINNED else x[WX_BASE_RATE + 2]
    cb = c[0]
    sb = s[0]
    zr[0] = cb
    zi[0] = sb
    w[0] = w_b
    for j in range(N_LEG):
        zr[1 + j] = c[1 + j] * cb - s[1 + j] * sb
        zi[1 + j] = s[1 + j] * cb + c[1 + j] * sb
        w[1 + j] = w_b if hold != HOLD_FREE else x[6 + j] + w_b


@nb.njit(cache=True, error_model="numpy", inline="always")
def contacts_into(x: np.ndarray, Kc: np.ndarray, ground: np.ndarray, moving: bool,
                  zr: np.ndarray, zi: np.ndarray, w: np.ndarray, jx: np.ndarray,
                  jy: np.ndarray, f: np.ndarray, contacts: np.ndarray,
                  shear_rate: np.ndarray) -> float:
    """The floor's force at each heel and toe (:func:`plant.ground.contact_force`).

    ``Kc`` the points' coefficient rows (4 x 7), ``ground`` = (k, c, mu, k_t, c_t),
    ``moving`` False while pinned (no velocities). ``contacts[i]`` = (F_x N, F_y N,
    x m, y m) of point i (world frame), ``shear_rate[i]`` its sole deflection's
    rate (m/s); the forces' generalized forces are added to ``f`` (9: x, y, the
    seven angles). Returns the power the floor dissipates, W.
    """
    k_n = ground[0]
    c_n = ground[1]
    mu = ground[2]
    k_t = ground[3]
    c_t = ground[4]
    x_h = x[WX_BASE]
    y_h = x[WX_BASE + 1]
    vx_h = x[WX_BASE_RATE] if moving else 0.0
    vy_h = x[WX_BASE_RATE + 1] if moving else 0.0
    dissipated = 0.0
    for i in range(N_CONTACTS):
        lo = CONTACT_LEG[i]  # the point moves with its leg's three angles only
        hi = lo + 3
        sx, sy = point_into(Kc[i], zr, zi, jx, jy, lo, hi)
        shear = x[WX_SHEAR + i]
        contacts[i, 0] = 0.0
        contacts[i, 1] = 0.0
        contacts[i, 2] = x_h + sx
        contacts[i, 3] = y_h + sy
        depth = -(y_h + sy)
        if depth <= 0.0:  # no force; the sole's deflection relaxes (c_t / k_t)
            rate = -k_t * shear / c_t
            shear_rate[i] = rate
            dissipated -= k_t * shear * rate
            continue
        vx = vx_h
        vy = vy_h
        for j in range(lo, hi):
            vx += jx[j] * w[j]
            vy += jy[j] * w[j]
        fn, ft, rate, p_diss = contact_force(depth, -vy, vx, shear, k_n, c_n, mu, k_t, c_t)
        contacts[i, 0] = ft
        contacts[i, 1] = fn
        shear_rate[i] = rate
        dissipated += p_diss
        f[0] += ft
        f[1] += fn
        for j in range(lo, hi):
            f[2 + j] += ft * jx[j] + fn * jy[j]
    return dissipated


@nb.njit(cache=True, error_model="numpy", inline="always")
def walking_rhs(first: bool, x: np.ndarray, packed: np.ndarray, B: np.ndarray,
                joints: np.ndarray, mv: tuple[float, ...], pv: tuple[float, ...],
                flags: np.ndarray, M: np.ndarray, Kg: np.ndarray, Kc: np.ndarray,
                inertia: np.ndarray, ground: np.ndarray, n_in: np.ndarray, n_out: np.ndarray,
                p_supply_abs: float, out: np.ndarray, tau: np.ndarray, wk: np.ndarray,
                D: np.ndarray, contacts: np.ndarray) -> None:
    """dx/dt of the walking plant into ``out``; joint torques into ``tau`` (N m, unit
    order); each contact point's (F_x N, F_y N, x m, y m) into ``contacts`` (4 x 4).

    The arrays B ... ground are views of the packed model (:func:`unpack`); ``wk``
    (:data:`WALKING_WORK_SIZE`) and ``D`` (7 x 7) are scratch space, but for the cosines
    and sines of [th_b, phi] at ``x`` it holds (its ``c``, ``s``; :func:`own_angles_into`
    or by angle addition within an RK4 step); ``first``: the first stage of an RK4 step
    (or a lone evaluation; see :func:`plant.integrator.muscles_into`).
    """
    hold = packed[WP_HOLD]
    zr, zi, w, bias, grav, cx, cy, jx, jy, px, py, c, s, f, a = work_views(wk)
    angles_into(x, hold, c, s, zr, zi, w)
    # --- muscles and chambers (plant.integrator.muscles_into, LucyPlant's): the joint
    # angles are B_PHI phi, still unless the robot is free (braced: locked)
    muscles_into(first, c[1:], s[1:], x[6:12], flags[1] == 0.0 and hold == HOLD_FREE, joints,
                 mv, pv, n_in, n_out, p_supply_abs, flags[0], x, out, tau,
                 packed[WP_MUSCLES:WP_XG])
    shear_rate = out[WX_SHEAR:WX_SHEAR + N_CONTACTS]
    out[WX_EXTERNAL] = 0.0
    if hold == HOLD_PINNED:  # nothing moves
        for j in range(12):
            out[j] = 0.0
        for j in range(6):
            out[WX_BASE + j] = 0.0
        for i in range(N_CONTACTS):
            shear_rate[i] = 0.0
        out[WX_DISSIPATED] = 0.0
        return
    # --- the floating mechanism (plant.floating) ------------------------------------------
    mass = packed[WP_MASS]
    g = packed[WP_G]
    mass_matrix_into(M, inertia, zr, zi, D)  # block-diagonal: M is 0 across the blocks
    bias_gravity_into(M, Kg, g, zr, zi, w, bias, grav)
    base_coupling_into(Kg, zr, zi, cx, cy)
    bx = 0.0
    by = 0.0
    for j in range(N_ANGLES):
        bx += cy[j] * w[j] * w[j]
        by -= cx[j] * w[j] * w[j]
        s = -bias[j] - grav[j]
        for k in range(N_LEG):
            s += B[k, j] * tau[k]
        f[2 + j] = s
    f[0] = -bx
    f[1] = -by - mass * g
    # --- floor contact at the heels and toes, an external force on the upper body ---------
    out[WX_DISSIPATED] = contacts_into(x, Kc, ground, True, zr, zi, w, jx, jy, f, contacts,
                                       shear_rate)
    vx_h = x[WX_BASE_RATE]
    vy_h = x[WX_BASE_RATE + 1]
    w_b = w[0]
    fx_ext = packed[WP_FORCE]
    fy_ext = packed[WP_FORCE + 1]
    if fx_ext != 0.0 or fy_ext != 0.0:
        h = packed[WP_FORCE + 2]
        jxb = h * zr[0]  # d(point)/d th_b for the point h a(th_b) above the hip
        jyb = -h * zi[0]
        f[0] += fx_ext
        f[1] += fy_ext
        f[2] += fx_ext * jxb + fy_ext * jyb
        out[WX_EXTERNAL] = fx_ext * (vx_h + jxb * w_b) + fy_ext * (vy_h + jyb * w_b)
    # --- accelerations (eq. 11 for the floating base) ----------------------------------------
    if hold == HOLD_BRACED:
        solve_rigid_into(D, cx, cy, mass, f, a)
        for j in range(12):
            out[j] = 0.0
    else:
        solve_floating_into(D, cx, cy, mass, f, a, px, py)
        for j in range(N_LEG):
            out[j] = x[6 + j]
            out[6 + j] = a[3 + j] - a[2]
    out[WX_BASE] = vx_h
    out[WX_BASE + 1] = vy_h
    out[WX_BASE + 2] = w_b
    out[WX_BASE_RATE] = a[0]
    out[WX_BASE_RATE + 1] = a[1]
    out[WX_BASE_RATE + 2] = a[2]


@nb.njit(cache=True, error_model="numpy", inline="always")
def fall_check(x: np.ndarray, packed: np.ndarray) -> int:
    """The fall code of state ``x`` (:data:`FALL_WHAT`), FALL_NONE when standing."""
    th_b = x[WX_BASE + 2]
    y_h = x[WX_BASE + 1]
    if y_h < 0.0:
        return FALL_HIP
    if y_h - packed[WP_FALL_LEN] * math.cos(x[1] + th_b) < 0.0:
        return FALL_LEFT_KNEE
    if y_h - packed[WP_FALL_LEN + 1] * math.cos(x[3] + th_b) < 0.0:
        return FALL_RIGHT_KNEE
    if y_h + packed[WP_FALL_LEN + 2] * math.cos(th_b) < 0.0:
        return FALL_HEAD
    if abs(th_b) > packed[WP_FALL_ANGLE]:
        return FALL_BODY_ANGLE
    return FALL_NONE


@nb.njit(cache=True, error_model="numpy")
def walking_rk4_packed(x: np.ndarray, t_ns: int, t_end_ns: int, packed: np.ndarray,
                       packed_c: np.ndarray) -> int:
    """Integrate ``x`` in place from ``t_ns`` to ``t_end_ns`` with classic RK4 on the
    absolute grid of packed[IN_STEP] (as :func:`plant.integrator.rk4_advance`: an
    off-grid start or end gives one shorter step); the fall check after every step. Same
    arguments as :func:`plant.integrator.rk4_advance_packed`. Returns the steps."""
    return walking_rk4(x, t_ns, t_end_ns, packed, packed_c, True)


@nb.njit(cache=True)
def note_fall(x: np.ndarray, packed: np.ndarray, t_ns: int) -> None:
    """The fall check of a step that ended at ``t_ns`` in state ``x``: the first fall's
    code and time into packed[WP_FALL:]."""
    if packed[WP_FALL] == FALL_NONE:
        code = fall_check(x, packed)
        if code != FALL_NONE:
            packed[WP_FALL] = code
            packed[WP_FALL + 1] = t_ns


@nb.njit(cache=True, error_model="numpy")
def walking_rk4(x: np.ndarray, t_ns: int, t_end_ns: int, packed: np.ndarray,
                packed_c: np.ndarray, check_fall: bool) -> int:
    """:func:`walking_rk4_packed`, the fall check after each step only when
    ``check_fall`` (a step taken ahead, :func:`plant.inputs.advance`, is checked when the
    plant reaches its end); every step's stages into packed[WP_STAGES:]."""
    packed = borrowed(packed)  # the views below count no references (lucy_hil.argpack)
    packed_c = borrowed(packed_c)
    step_ns = int(packed[IN_STEP])
    p_supply_abs = packed[IN_SUPPLY]
    n = x.shape[0]
    k = np.empty(n)
    acc = np.empty(n)
    xt = np.empty(n)
    tau = np.empty(N_LEG)
    wk = np.empty(WALKING_WORK_SIZE)
    D = np.empty((N_ANGLES, N_ANGLES))
    contacts = np.empty((N_CONTACTS, 4))
    B, joints, mv, pv, flags, M, Kg, Kc, inertia, ground = unpack(packed, packed_c)
    c = wk[_WK_C:_WK_C + N_ANGLES]
    s = wk[_WK_S:_WK_S + N_ANGLES]
    c0 = wk[_WK_C0:_WK_C0 + N_ANGLES]
    s0 = wk[_WK_S0:_WK_S0 + N_ANGLES]
    n_in = packed[IN_N_IN:IN_N_OUT]
    n_out = packed[IN_N_OUT:INPUTS_SIZE]
    stages = packed[WP_STAGES:WP_STAGES + 4 * n]
    steps = 0
    t = t_ns
    while t < t_end_ns:
        t_next = (t // step_ns + 1) * step_ns
        if t_next > t_end_ns:
            t_next = t_end_ns
        h = (t_next - t) * 1e-9
        own_angles_into(x, c0, s0)  # libm once per step, angle addition at the stages
        for j in range(N_ANGLES):
            c[j] = c0[j]
            s[j] = s0[j]
        for i in range(n):
            xt[i] = x[i]
            acc[i] = 0.0
        for stage in range(4):
            if stage > 0:
                ch = stage_h(stage) * h
                for i in range(n):
                    xt[i] = x[i] + ch * k[i]
                for j in range(N_ANGLES):  # [th_b, phi] + ch k by angle addition
                    cd, sd = sincos_small(ch * (k[WX_BASE + 2] if j == 0 else k[j - 1]))
                    c[j] = c0[j] * cd - s0[j] * sd
                    s[j] = s0[j] * cd + c0[j] * sd
            walking_rhs(stage == 0, xt, packed, B, joints, mv, pv, flags, M, Kg, Kc, inertia,
                        ground, n_in, n_out, p_supply_abs, k, tau, wk, D, contacts)
            wgt = stage_weight(stage)
            rec = stage * n
            for i in range(n):
                acc[i] += wgt * k[i]
                stages[rec + i] = k[i]
        for i in range(n):
            x[i] += h * acc[i]
        t = t_next
        steps += 1
        if check_fall:
            note_fall(x, packed, t)
    return steps


@nb.njit(cache=True, error_model="numpy")
def walking_evaluate_into(x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
                          out: np.ndarray, tau: np.ndarray, contacts: np.ndarray) -> None:
    """dx/dt, joint torques and contact forces at state ``x`` (the Python entry)."""
    B, joints, mv, pv, flags, M, Kg, Kc, inertia, ground = unpack(packed, packed_c)
    wk = np.empty(WALKING_WORK_SIZE)
    own_angles_into(x, wk[_WK_C:_WK_C + N_ANGLES], wk[_WK_S:_WK_S + N_ANGLES])
    walking_rhs(True, x, packed, B, joints, mv, pv, flags, M, Kg, Kc, inertia, ground,
                packed[IN_N_IN:IN_N_OUT], packed[IN_N_OUT:INPUTS_SIZE], packed[IN_SUPPLY], out,
                tau, wk,
                np.empty((N_ANGLES, N_ANGLES)), contacts)


@nb.njit(cache=True, error_model="numpy")
def contact_state_into(x: np.ndarray, packed: np.ndarray, packed_c: np.ndarray,
                       contacts: np.ndarray) -> tuple[float, float, float]:
    """Each point's (F_x, F_y, x, y) into ``contacts`` (4 x 4, N and m, world frame) and
    the floor's total force on the robot (F_x, F_y, N) with the centre of pressure x
    (m; nan without contact) at state ``x``: what the sensor unit samples.

    The contact forces depend on positions and velocities only: no evaluation of
    the muscles. The centre of pressure is where the moment of the contact
    forces about the floor line vanishes: x_cop = sum(x_i F_yi - y_i F_xi) / sum(F_yi).
    """
    zr, zi, w, _, _, _, _, jx, jy, _, _, c, s, f, _ = work_views(np.empty(WALKING_WORK_SIZE))
    hold = packed[WP_HOLD]
    own_angles_into(x, c, s)
    angles_into(x, hold, c, s, zr, zi, w)
    contacts_into(x, packed_c[WPC_KC:WALKING_PACKED_COMPLEX_SIZE].reshape((N_CONTACTS, N_ANGLES)),
                  packed[WP_GROUND:WP_GROUND + N_GROUND], hold != HOLD_PINNED, zr, zi, w, jx, jy,
                  f, contacts, np.empty(N_CONTACTS))
    fx = 0.0
    fy = 0.0
    moment = 0.0
    for i in range(N_CONTACTS):
        fx += contacts[i, 0]
        fy += contacts[i, 1]
        moment += contacts[i, 2] * contacts[i, 1] - contacts[i, 3] * contacts[i, 0]
    return fx, fy, moment / fy if fy > 0.0 else np.nan

