"""Lucy's seven links with a floating base (9 DOF): the walking plant's mechanism.

Coordinates
-----------
``q = [x_H, y_H, th_b, th_ls, th_lt, th_lf, th_rt, th_rs, th_rf]``: the hip H in
the world frame (X forward, Y up, the floor at y = 0), the upper body's absolute
angle, and the six leg links' absolute angles, all with the conventions of
:mod:`plant.mechanics` (eq. 9: from the upward vertical, positive when the
link's upper end lies forward; a foot's angle is its upward normal's, 0 flat).
The legs follow the suspended configuration: left shank, left thigh, left foot,
right thigh, right shank, right foot = Table 1 links 1, 2, 6, 4, 5, 6; the
upper body is link 3. The seven angles ``th = q[2:9]`` are the *angle
coordinates* below (index 0 the upper body).

Joint angles, unit order (``JOINT_NAMES``): left ankle th_ls - th_lf, left knee
th_ls - th_lt, left hip th_lt - th_b, right hip th_rt - th_b, right knee
th_rs - th_rt, right ankle th_rs - th_rf (the suspended configuration's, with
the upper body a coordinate instead of a fixed angle). With the leg angles
measured from the upper body, ``phi = th_leg - th_b``, they are
``B phi`` with the suspended configuration's matrix B: that is how the walking
plant stores them (:mod:`plant.walking_integrator`).

Method
------
Every point is ``z = z_H + sum_j K_j exp(-i th_j)`` in the complex plane
(z = x + iy), as in :mod:`plant.mechanics` with the hip as the moving origin.
With ``Kg = sum_bodies m K`` and ``c_j = -i Kg_j exp(-i th_j)`` the kinetic
energy is ``T = 1/2 m |dz_H/dt|^2 + Re(conj(dz_H/dt) sum_j c_j w_j) + 1/2 w^T D_th w``
(m the total mass), so the mass matrix of eq. 10 is::

    D = [[m, 0, Re c], [0, m, Im c], [Re c^T, Im c^T, D_th]]

with ``D_th`` the angle block of :func:`plant.mechanics.mass_matrix_into`
(n = 7). The bias is ``(C w)_x + i (C w)_y = -sum_j Kg_j exp(-i th_j) w_j^2``
on the base; the moving origin adds no velocity term to the angle rows, which
are :func:`plant.mechanics.bias_gravity_into`'s, as is their gravity; the
base's gravity is ``G_y = m g``. The accelerations solve ``D a = Q - C w - G``
by block elimination: ``D_th`` is block-diagonal over the upper body, the left
leg and the right leg (no body's position depends on angles of two of them),
so each block is solved on its own (1 x 1 and 3 x 3, the latter's inverse
from its adjugate) and a 2 x 2
system remains for the hip (:func:`solve_floating_into`).

A point ``z = z_H + sum_j K_j e_j`` has ``dz/dth_j = -i K_j e_j``: its Jacobian
row on the base is the identity and a force F there adds ``J^T F`` to Q.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray

from plant.mechanics import JOINT_NAMES as _CONFIG_JOINT_NAMES
from plant.mechanics import bias_gravity_into, mass_matrix_into
from plant.params import BodyParams, PlantParams

FloatArray = NDArray[np.float64]

N_ANGLES = 7
N_DOF = 9
#: The bodies, one per angle coordinate.
BODY_NAMES: tuple[str, ...] = ("upper_body", "left_shank", "left_thigh", "left_foot",
                               "right_thigh", "right_shank", "right_foot")
#: Table 1 link (0-based) of each body.
BODY_LINKS: tuple[int, ...] = (2, 0, 1, 5, 3, 4, 5)
#: The six joints in unit order (the suspended configuration's names: physical legs).
JOINT_NAMES: tuple[str, ...] = _CONFIG_JOINT_NAMES["suspended"]
#: The floor contact points, in the order of every per-point array.
CONTACT_POINTS: tuple[str, ...] = ("left_heel", "left_toe", "right_heel", "right_toe")
#: Joint matrix over the seven angles: joint = B7 th (unit order x angle coordinates).
B7 = np.array([[0, 1, 0, -1, 0, 0, 0],    # left ankle  = shank - foot
               [0, 1, -1, 0, 0, 0, 0],    # left knee   = shank - thigh
               [-1, 0, 1, 0, 0, 0, 0],    # left hip    = thigh - upper body
               [-1, 0, 0, 0, 1, 0, 0],    # right hip   = thigh - upper body
               [0, 0, 0, 0, -1, 1, 0],    # right knee  = shank - thigh
               [0, 0, 0, 0, 0, 1, -1]],   # right ankle = shank - foot
              dtype=np.float64)
#: Joint matrix over the body-relative leg angles phi = th_leg - th_b (= the suspended B).
B_PHI = np.ascontiguousarray(B7[:, 1:])


def _axis(j: int, scale: float = 1.0, phase: float = 0.0) -> NDArray[np.complex128]:
    """Coefficient row of ``scale * a(th_j + phase)``: K_j = i scale e^{-i phase}."""
    row = np.zeros(N_ANGLES, dtype=np.complex128)
    row[j] = 1j * scale * np.exp(-1j * phase)
    return row


def _along_sole(j: int, forward_m: float, below_m: float) -> NDArray[np.complex128]:
    """Coefficient row of the sole point ``forward_m`` ahead of and ``below_m`` below the
    ankle of foot ``j``: forward axis e^{-i th}, upward normal i e^{-i th}."""
    row = np.zeros(N_ANGLES, dtype=np.complex128)
    row[j] = forward_m - 1j * below_m
    return row


# --- kernels (numba, inlined into plant.walking_integrator) ----------------------------------
@nb.njit(cache=True, inline="always")
def base_coupling_into(Kg: np.ndarray, zr: np.ndarray, zi: np.ndarray, cx: np.ndarray,
                       cy: np.ndarray) -> None:
    """The base rows of D: cx_j = Re c_j, cy_j = Im c_j, c_j = -i Kg_j e^{-i th_j}."""
    for j in range(zr.shape[0]):
        gr = Kg[j].real
        gi = Kg[j].imag
        cx[j] = gi * zr[j] - gr * zi[j]
        cy[j] = -(gr * zr[j] + gi * zi[j])


@nb.njit(cache=True, inline="always")
def point_into(K: np.ndarray, zr: np.ndarray, zi: np.ndarray, jx: np.ndarray,
               jy: np.ndarray, lo: int, hi: int) -> tuple[float, float]:
    """A point's offset from the hip, sum_j K_j e^{-i th_j} as (x, y) in m, and its
    Jacobian rows on the angles, jx_j + i jy_j = -i K_j e^{-i th_j} (m/rad), for a point
    that moves with angles ``lo`` to ``hi - 1`` only (K_j = 0 elsewhere; jx, jy are
    written there only)."""
    sx = 0.0
    sy = 0.0
    for j in range(lo, hi):
        pr = K[j].real
        pi = K[j].imag
        re = pr * zr[j] + pi * zi[j]
        im = pi * zr[j] - pr * zi[j]
        sx += re
        sy += im
        jx[j] = im
        jy[j] = -re
    return sx, sy


#: The angle block of D is block-diagonal: no body's position depends on angles of two
#: of the upper body (angle 0), the left leg (1-3) and the right leg (4-6), with the hip
#: as the origin, so M_jk = 0 across them. The blocks as (first angle, size):
ANGLE_BLOCKS = ((0, 1), (1, 3), (4, 3))
#: First angle coordinate of each leg block.
LEG_BLOCKS = (1, 4)
#: The leg block (first angle) each contact point (CONTACT_POINTS order) moves with.
CONTACT_LEG = (1, 1, 4, 4)


@nb.njit(cache=True, inline="always")
def _eliminate_leg(D: np.ndarray, s0: int, f: np.ndarray, cx: np.ndarray, cy: np.ndarray,
                   a: np.ndarray, px: np.ndarray, py: np.ndarray) -> None:
    """a_k = D_k^-1 f_k, px_k = D_k^-1 cx_k, py_k = D_k^-1 cy_k for the 3 x 3 leg block at
    angle ``s0`` (symmetric positive definite; its inverse from the adjugate)."""
    d00 = D[s0, s0]
    d01 = D[s0, s0 + 1]
    d02 = D[s0, s0 + 2]
    d11 = D[s0 + 1, s0 + 1]
    d12 = D[s0 + 1, s0 + 2]
    d22 = D[s0 + 2, s0 + 2]
    c00 = d11 * d22 - d12 * d12
    c01 = d02 * d12 - d01 * d22
    c02 = d01 * d12 - d02 * d11
    c11 = d00 * d22 - d02 * d02
    c12 = d01 * d02 - d00 * d12
    c22 = d00 * d11 - d01 * d01
    inv_det = 1.0 / (d00 * c00 + d01 * c01 + d02 * c02)
    for vec, dst, off in ((f, a, 2), (cx, px, 0), (cy, py, 0)):
        v0 = vec[off + s0]
        v1 = vec[off + s0 + 1]
        v2 = vec[off + s0 + 2]
        dst[off + s0] = (c00 * v0 + c01 * v1 + c02 * v2) * inv_det
        dst[off + s0 + 1] = (c01 * v0 + c11 * v1 + c12 * v2) * inv_det
        dst[off + s0 + 2] = (c02 * v0 + c12 * v1 + c22 * v2) * inv_det


@nb.njit(cache=True, inline="always")
def solve_floating_into(D: np.ndarray, cx: np.ndarray, cy: np.ndarray, mass: float,
                        f: np.ndarray, a: np.ndarray, px: np.ndarray, py: np.ndarray) -> None:
    """Solve D9 a = f for the floating base (see the module docstring).

    ``D`` holds the 7 x 7 angle block (block-diagonal: upper body, :data:`LEG_BLOCKS`),
    ``cx``, ``cy`` the base rows; ``f`` = [f_x, f_y, f_th (7)]; ``a`` (9) receives
    [a_x, a_y, a_th]; ``px``, ``py`` (7) are scratch. Each angle block k is
    eliminated, a_k = D_k^-1 (f_k - cx_k a_x - cy_k a_y), which leaves the 2 x 2
    system (m I - sum_k C_k D_k^-1 C_k^T) a_xy = f_xy - sum_k C_k D_k^-1 f_k.
    """
    inv_b = 1.0 / D[0, 0]
    a[2] = f[2] * inv_b
    px[0] = cx[0] * inv_b
    py[0] = cy[0] * inv_b
    for s0 in LEG_BLOCKS:
        _eliminate_leg(D, s0, f, cx, cy, a, px, py)
    axx = 0.0
    axy = 0.0
    ayy = 0.0
    bx = 0.0
    by = 0.0
    for i in range(cx.shape[0]):
        axx += cx[i] * px[i]
        axy += cx[i] * py[i]
        ayy += cy[i] * py[i]
        bx += cx[i] * a[2 + i]
        by += cy[i] * a[2 + i]
    kxx = mass - axx
    kyy = mass - ayy
    rx = f[0] - bx
    ry = f[1] - by
    inv_det = 1.0 / (kxx * kyy - axy * axy)
    ax = (rx * kyy + axy * ry) * inv_det
    ay = (kxx * ry + axy * rx) * inv_det
    a[0] = ax
    a[1] = ay
    for i in range(cx.shape[0]):
        a[2 + i] -= px[i] * ax + py[i] * ay


@nb.njit(cache=True, inline="always")
def solve_rigid_into(D: np.ndarray, cx: np.ndarray, cy: np.ndarray, mass: float,
                     f: np.ndarray, a: np.ndarray) -> None:
    """Solve the floating base with every joint locked (all angles turn together).

    The motion is a = S b with b = (a_x, a_y, a_rot) and S = [e_x, e_y, (0, 0, 1...1)]:
    S^T D S b = S^T f, solved by the same Schur complement (a scalar here).
    """
    n = cx.shape[0]
    sx = 0.0
    sy = 0.0
    inertia = 0.0
    torque = 0.0
    for j in range(n):
        sx += cx[j]
        sy += cy[j]
        torque += f[2 + j]
        for k in range(n):
            inertia += D[j, k]
    inv_m = 1.0 / mass
    rot = ((torque - (sx * f[0] + sy * f[1]) * inv_m)
           / (inertia - (sx * sx + sy * sy) * inv_m))
    a[0] = (f[0] - sx * rot) * inv_m
    a[1] = (f[1] - sy * rot) * inv_m
    for j in range(n):
        a[2 + j] = rot


@nb.njit(cache=True)
def _dynamics(M: np.ndarray, inertia: np.ndarray, Kg: np.ndarray, mass: float, g: float,
              q: np.ndarray, v: np.ndarray, D9: np.ndarray, bias9: np.ndarray,
              grav9: np.ndarray) -> None:
    """D, C w and G of the floating base in the coordinates q (the Python entry)."""
    th = q[2:]
    w = v[2:]
    zr = np.cos(th)
    zi = np.sin(th)
    D = np.empty((N_ANGLES, N_ANGLES))
    bias = np.empty(N_ANGLES)
    grav = np.empty(N_ANGLES)
    cx = np.empty(N_ANGLES)
    cy = np.empty(N_ANGLES)
    mass_matrix_into(M, inertia, zr, zi, D)
    bias_gravity_into(M, Kg, g, zr, zi, w, bias, grav)
    base_coupling_into(Kg, zr, zi, cx, cy)
    D9[:, :] = 0.0
    D9[0, 0] = mass
    D9[1, 1] = mass
    bx = 0.0
    by = 0.0
    for j in range(N_ANGLES):
        D9[0, 2 + j] = cx[j]
        D9[2 + j, 0] = cx[j]
        D9[1, 2 + j] = cy[j]
        D9[2 + j, 1] = cy[j]
        bx += cy[j] * w[j] * w[j]
        by -= cx[j] * w[j] * w[j]
        for k in range(N_ANGLES):
            D9[2 + j, 2 + k] = D[j, k]
        bias9[2 + j] = bias[j]
        grav9[2 + j] = grav[j]
    bias9[0] = bx
    bias9[1] = by
    grav9[0] = 0.0
    grav9[1] = mass * g


class FloatingMechanics:
    """Mass matrix, bias, gravity and kinematics of the floating seven-link robot.

    The Python face of the walking plant's mechanics (tests, the stand, the
    recorder); the plant's RK4 kernel uses the same coefficients and kernels.
    """

    def __init__(self, params: PlantParams | BodyParams | None = None) -> None:
        body = params.body if isinstance(params, PlantParams) else (params or BodyParams())
        self.body = body
        L = body.links
        phi_f = body.foot_com_angle_rad
        knee_l = -_axis(2, L[1].length_m)
        ankle_l = knee_l - _axis(1, L[0].length_m)
        knee_r = -_axis(4, L[3].length_m)
        ankle_r = knee_r - _axis(5, L[4].length_m)
        hip = np.zeros(N_ANGLES, np.complex128)
        #: COM coefficient rows (bodies in coordinate order), relative to the hip.
        self.K_com = np.array([
            _axis(0, L[2].com_m), ankle_l + _axis(1, L[0].com_m), knee_l + _axis(2, L[1].com_m),
            ankle_l + _axis(3, L[5].com_m, phi_f), -_axis(4, L[3].com_m),
            knee_r - _axis(5, L[4].com_m), ankle_r + _axis(6, L[5].com_m, phi_f)])
        #: Named points of the stick figure (coefficient rows relative to the hip).
        self.K_points: dict[str, NDArray[np.complex128]] = {
            "head": _axis(0, L[2].length_m), "hip": hip,
            "left_knee": knee_l, "left_ankle": ankle_l,
            "right_knee": knee_r, "right_ankle": ankle_r,
        }
        h = body.ankle_height_m
        self.K_contact = np.array([ankle_l + _along_sole(3, -body.foot_heel_m, h),
                                   ankle_l + _along_sole(3, body.foot_toe_m, h),
                                   ankle_r + _along_sole(6, -body.foot_heel_m, h),
                                   ankle_r + _along_sole(6, body.foot_toe_m, h)])
        for name, row in zip(CONTACT_POINTS, self.K_contact, strict=True):
            self.K_points[name] = row
        self.masses_kg = np.array([L[b].mass_kg for b in BODY_LINKS])
        self.inertias_kgm2 = np.array([L[b].inertia_kgm2 for b in BODY_LINKS])
        self.M = (self.masses_kg[:, None, None] * np.conj(self.K_com)[:, :, None]
                  * self.K_com[:, None, :]).sum(axis=0)
        self.Kg = (self.masses_kg[:, None] * self.K_com).sum(axis=0)
        self.total_mass_kg = float(self.masses_kg.sum())
        self.gravity_mps2 = float(body.gravity_mps2)
        self.joint_names = JOINT_NAMES
        #: joint = rel_matrix phi (+ rel_offset): phi the body-relative leg angles.
        self.rel_matrix: FloatArray = B_PHI.copy()
        self.rel_offset: FloatArray = np.zeros(6)
        #: Lengths for the fall check: left thigh, right thigh, upper body (hip -> head).
        self.fall_lengths_m = np.array([L[1].length_m, L[3].length_m, L[2].length_m])

    # --- coordinates ------------------------------------------------------------------------
    @staticmethod
    def q_from_phi(phi: FloatArray, base: FloatArray) -> FloatArray:
        """q from the body-relative leg angles phi (6) and the base (x_H, y_H, th_b)."""
        base = np.asarray(base, float)
        return np.concatenate([base, np.asarray(phi, float) + base[2]])

    @staticmethod
    def phi_from_q(q: FloatArray) -> FloatArray:
        """The body-relative leg angles phi = th_leg - th_b from q."""
        q = np.asarray(q, float)
        return q[3:] - q[2]

    def joint_angles(self, phi: FloatArray) -> FloatArray:
        """The six joint angles (rad, unit order) from the body-relative leg angles."""
        return self.rel_matrix @ np.asarray(phi, float)

    def joint_rates(self, phi_rate: FloatArray) -> FloatArray:
        """The six joint rates (rad/s) from the body-relative leg rates."""
        return self.rel_matrix @ np.asarray(phi_rate, float)

    def phi_from_joint_angles(self, joint: FloatArray) -> FloatArray:
        """Body-relative leg angles from the six joint angles (inverse of joint_angles)."""
        return np.linalg.solve(self.rel_matrix, np.asarray(joint, float))

    def generalized_forces(self, tau_joint: FloatArray) -> FloatArray:
        """Q (9) of the joint torques (unit order): Q_th = B7^T tau, nothing on x, y."""
        Q = np.zeros(N_DOF)
        Q[2:] = B7.T @ np.asarray(tau_joint, float)
        return Q

    # --- dynamics (eq. 10 for the floating base) --------------------------------------------
    def dynamics(self, q: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(D, C(q, v) v, G(q)) in the coordinates q, SI units."""
        D, bias, grav = np.empty((N_DOF, N_DOF)), np.empty(N_DOF), np.empty(N_DOF)
        _dynamics(self.M, self.inertias_kgm2, self.Kg, self.total_mass_kg, self.gravity_mps2,
                  np.asarray(q, float), np.asarray(v, float), D, bias, grav)
        return D, bias, grav

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """D(q), 9 x 9, symmetric positive definite."""
        return self.dynamics(q, np.zeros(N_DOF))[0]

    def accelerations(self, q: FloatArray, v: FloatArray, Q: FloatArray) -> FloatArray:
        """dv/dt = D^-1 (Q - C v - G) for generalized forces Q (9)."""
        D, bias, grav = self.dynamics(q, v)
        return np.asarray(np.linalg.solve(D, np.asarray(Q, float) - bias - grav), np.float64)

    def static_joint_torques(self, q: FloatArray, contact_forces_n: FloatArray,
                             ) -> tuple[FloatArray, float]:
        """Joint torques (N m, unit order) that hold pose ``q`` at rest against gravity with
        the floor's forces ``contact_forces_n`` ((4, 2), rows :data:`CONTACT_POINTS`).

        Statics (virtual work) of the angle rows, ``B7^T tau = G_th - sum_i J_i,th^T F_i``:
        seven equations for six torques (the seventh is the whole robot's moment
        balance); solved in the least-squares sense. Returns (tau, the residual's norm
        in N m): zero when the forces balance the robot.
        """
        _, _, grav = self.dynamics(q, np.zeros(N_DOF))
        J = self.contact_jacobians(q)
        rhs = grav[2:] - np.einsum("ikj,ik->j", J[:, :, 2:], np.asarray(contact_forces_n, float))
        tau, *_ = np.linalg.lstsq(B7.T, rhs, rcond=None)
        return tau, float(np.linalg.norm(B7.T @ tau - rhs))

    # --- kinematics -------------------------------------------------------------------------
    def _rows(self, K: NDArray[np.complex128], q: FloatArray) -> FloatArray:
        q = np.asarray(q, float)
        z = (q[0] + 1j * q[1]) + K @ np.exp(-1j * q[2:])
        return np.stack([z.real, z.imag], axis=-1)

    def point(self, name: str, q: FloatArray) -> FloatArray:
        """World XY (m) of a named point (``K_points``: head, hip, knees, ankles, heels, toes)."""
        return self._rows(self.K_points[name][None, :], q)[0]

    def contact_points(self, q: FloatArray) -> FloatArray:
        """World XY (m) of the heels and toes (:data:`CONTACT_POINTS`), shape (4, 2)."""
        return self._rows(self.K_contact, q)

    def contact_jacobians(self, q: FloatArray) -> FloatArray:
        """d(contact point XY)/dq, shape (4, 2, 9)."""
        q = np.asarray(q, float)
        d = -1j * self.K_contact * np.exp(-1j * q[2:])[None, :]
        J = np.zeros((len(CONTACT_POINTS), 2, N_DOF))
        J[:, 0, 0] = 1.0
        J[:, 1, 1] = 1.0
        J[:, 0, 2:] = d.real
        J[:, 1, 2:] = d.imag
        return J

    def com_positions(self, q: FloatArray) -> FloatArray:
        """World XY (m) of the seven bodies' centres of gravity (:data:`BODY_NAMES`)."""
        return self._rows(self.K_com, q)

    def centre_of_mass(self, q: FloatArray) -> FloatArray:
        """World XY (m) of the whole robot's centre of mass."""
        return (self.masses_kg[:, None] * self.com_positions(q)).sum(axis=0) / self.total_mass_kg

    # --- energy -----------------------------------------------------------------------------
    def kinetic_energy(self, q: FloatArray, v: FloatArray) -> float:
        """T = 1/2 v^T D v, J."""
        v = np.asarray(v, float)
        return 0.5 * float(v @ self.mass_matrix(q) @ v)

    def potential_energy(self, q: FloatArray) -> float:
        """Gravity potential sum m g y_G (J), zero at the floor."""
        return float(self.gravity_mps2 * (self.masses_kg * self.com_positions(q)[:, 1]).sum())
