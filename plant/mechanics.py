"""Lucy's planar multibody mechanics in absolute link angles (paper §4.1, eqs. 2, 9-11).

Coordinates
-----------
``q`` holds six *absolute* link angles (eq. 9). Every angle is measured from
the upward vertical, positive when the link's upper end (the end toward the
hip, or the top of the upper body) lies forward (+X) of its lower end; the
link's unit axis pointing to that upper end is ``a(theta) = (sin theta, cos theta)``.
A foot's angle is the angle of its upward normal (flat foot: 0).

``single_support`` (Fig. 7): origin at the stance ankle J1, X forward, Y up;
q = [stance shank (J1->J2), stance thigh (J2->J3), upper body (up from J3),
swing thigh (J5->J4=J3), swing shank (J6->J5), swing foot].

``suspended`` (§6, both feet in the air): the upper body is held fixed at
``BodyParams.suspended_body_angle_rad`` with the hip at the origin; q = [left
shank, left thigh, left foot, right thigh, right shank, right foot]. The left
leg has links 1, 2 of Table 1, the right leg links 4, 5, both feet link 6.

Relative joint angles (what the encoders see), in unit order:
single support [stance ankle, stance knee, stance hip, swing hip, swing knee,
swing ankle]; suspended [left ankle, knee, hip, right hip, knee, ankle]:
ankle = shank - foot (dorsiflexion > 0), knee = shank - thigh (flexion > 0,
15..65 deg), hip = thigh - upper body (extension > 0, -35..15 deg). So
``joint = B q + offset`` with a constant matrix B, and joint torques tau
(conjugate to those angles) enter eq. 10 as generalized forces Q = B^T tau.

Method
------
Every point of the mechanism is P = P0 + sum_j K_j exp(-i theta_j) in the
complex plane (x + iy), since a(theta) = i exp(-i theta). With M = sum over
bodies of m conj(K)^T K (Hermitian), the kinetic energy gives
D_jk = Re(M_jk e^{i(theta_j - theta_k)}) + I_j delta_jk and the Lagrange
equations give the bias C(q,w)w_j = sum_k Im(M_jk e^{i(theta_j - theta_k)}) w_k^2
and gravity G_j = -g Re(sum_i m_i K_ij e^{-i theta_j}).
"""

from __future__ import annotations

from typing import Any, Literal

import numba as nb
import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.params import BodyParams, PlantParams

Configuration = Literal["single_support", "suspended"]
CONFIGURATIONS: tuple[str, ...] = ("single_support", "suspended")

JOINT_NAMES: dict[str, tuple[str, ...]] = {
    "single_support": ("stance_ankle", "stance_knee", "stance_hip",
                       "swing_hip", "swing_knee", "swing_ankle"),
    "suspended": ("left_ankle", "left_knee", "left_hip",
                  "right_hip", "right_knee", "right_ankle"),
}

FloatArray = NDArray[np.float64]


def _axis(j: int, scale: float = 1.0, phase: float = 0.0) -> NDArray[np.complex128]:
    """Coefficient row of ``scale * a(theta_j + phase)``: K_j = i*scale*e^{-i phase}."""
    row = np.zeros(6, dtype=np.complex128)
    row[j] = 1j * scale * np.exp(-1j * phase)
    return row


class Mechanics:
    """Mass matrix, bias, gravity, kinematics and ZMP of one configuration.

    Built from a :class:`PlantParams` (or :class:`BodyParams`) so that the
    plant (true parameters) and the host's computed torque (estimated
    parameters) share one implementation.
    """

    def __init__(self, params: PlantParams | BodyParams | None = None,
                 configuration: Configuration = "single_support") -> None:
        if configuration not in CONFIGURATIONS:
            raise ParameterError(
                f"unknown configuration {configuration!r}; valid: {', '.join(CONFIGURATIONS)}")
        body = params.body if isinstance(params, PlantParams) else (params or BodyParams())
        self.body = body
        self.configuration: str = configuration
        self.joint_names = JOINT_NAMES[configuration]
        L = body.links
        phi_f = body.foot_com_angle_rad
        if configuration == "single_support":
            j2 = _axis(0, L[0].length_m)
            j3 = j2 + _axis(1, L[1].length_m)
            j5 = j3 - _axis(3, L[3].length_m)
            j6 = j5 - _axis(4, L[4].length_m)
            joints = [np.zeros(6, np.complex128), j2, j3, j3, j5, j6]
            coms = [_axis(0, L[0].com_m), j2 + _axis(1, L[1].com_m), j3 + _axis(2, L[2].com_m),
                    j3 - _axis(3, L[3].com_m), j5 - _axis(4, L[4].com_m),
                    j6 + _axis(5, L[5].com_m, phi_f)]
            bodies = (0, 1, 2, 3, 4, 5)  # Table 1 link of each coordinate's body
            # joint = B q: ankle=q0, knee=q0-q1, hip=q1-q2, hip_sw=q3-q2, knee_sw=q4-q3, ankle=q4-q5
            B = np.array([[1, 0, 0, 0, 0, 0], [1, -1, 0, 0, 0, 0], [0, 1, -1, 0, 0, 0],
                          [0, 0, -1, 1, 0, 0], [0, 0, 0, -1, 1, 0], [0, 0, 0, 0, 1, -1]], float)
            offset = np.zeros(6)
        else:
            knee_l = -_axis(1, L[1].length_m)
            ankle_l = knee_l - _axis(0, L[0].length_m)
            knee_r = -_axis(3, L[3].length_m)
            ankle_r = knee_r - _axis(4, L[4].length_m)
            hip = np.zeros(6, np.complex128)
            joints = [ankle_l, knee_l, hip, hip, knee_r, ankle_r]
            coms = [ankle_l + _axis(0, L[0].com_m), knee_l + _axis(1, L[1].com_m),
                    ankle_l + _axis(2, L[5].com_m, phi_f), -_axis(3, L[3].com_m),
                    knee_r - _axis(4, L[4].com_m), ankle_r + _axis(5, L[5].com_m, phi_f)]
            bodies = (0, 1, 5, 3, 4, 5)
            B = np.array([[1, 0, -1, 0, 0, 0], [1, -1, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0],
                          [0, 0, 0, 1, 0, 0], [0, 0, 0, -1, 1, 0], [0, 0, 0, 0, 1, -1]], float)
            tb = body.suspended_body_angle_rad
            offset = np.array([0.0, 0.0, -tb, -tb, 0.0, 0.0])
        self.masses_kg = np.array([L[b].mass_kg for b in bodies])
        self.inertias_kgm2 = np.array([L[b].inertia_kgm2 for b in bodies])
        self.K_com = np.array(coms)  # (6 bodies, 6 coords)
        self.K_joint = np.array(joints)
        self.M = (self.masses_kg[:, None, None] * np.conj(self.K_com)[:, :, None]
                  * self.K_com[:, None, :]).sum(axis=0)
        self.Kg = (self.masses_kg[:, None] * self.K_com).sum(axis=0)
        self.gravity_mps2 = body.gravity_mps2
        self.rel_matrix: FloatArray = B
        self.rel_offset: FloatArray = offset
        self._B_inv_T = np.linalg.inv(B).T
        self.total_mass_kg = float(self.masses_kg.sum())
        # Stance foot (single support): static weight at its COM, for ZMP and ground force.
        if configuration == "single_support":
            self.stance_foot_mass_kg = L[5].mass_kg
            self.stance_foot_com = L[5].com_m * np.array([np.sin(phi_f), np.cos(phi_f)])
        else:
            self.stance_foot_mass_kg = 0.0
            self.stance_foot_com = np.zeros(2)

    # --- eq. 2 / 10 terms -------------------------------------------------------------
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """Inertia matrix D(q) of eq. 10, kg m^2 (symmetric positive definite)."""
        out = np.empty((6, 6))
        _mass_matrix(self.M, self.inertias_kgm2, np.asarray(q, float), out)
        return out

    def bias(self, q: FloatArray, w: FloatArray) -> FloatArray:
        """Centrifugal/Coriolis term C(q, w) w of eq. 10, N m."""
        return self.bias_and_gravity(q, w)[0]

    def gravity(self, q: FloatArray) -> FloatArray:
        """Gravity term G(q) of eq. 10, N m."""
        return self.bias_and_gravity(q, np.zeros(6))[1]

    def bias_and_gravity(self, q: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(C(q, w) w, G(q)) in one evaluation."""
        bias, grav = np.empty(6), np.empty(6)
        _bias_gravity(self.M, self.Kg, float(self.gravity_mps2), np.asarray(q, float),
                      np.asarray(w, float), bias, grav)
        return bias, grav

    def accelerations(self, q: FloatArray, w: FloatArray, Q: FloatArray) -> FloatArray:
        """Forward dynamics eq. 11: w_dot = D^-1 (Q - C w - G) for generalized forces Q."""
        return np.asarray(np.linalg.solve(self.mass_matrix(q), np.asarray(Q, float)
                                          - self.bias(q, w) - self.gravity(q)), np.float64)

    def inverse_dynamics(self, q: FloatArray, w: FloatArray, wdot: FloatArray) -> FloatArray:
        """Generalized forces D wdot + C w + G (eq. 2) for a given motion."""
        return self.mass_matrix(q) @ np.asarray(wdot, float) + self.bias(q, w) + self.gravity(q)

    # --- kinematics ---------------------------------------------------------------------
    def _points(self, K: NDArray[np.complex128], q: FloatArray) -> FloatArray:
        z = K @ np.exp(-1j * np.asarray(q, float))
        return np.stack([z.real, z.imag], axis=-1)

    def joint_positions(self, q: FloatArray) -> FloatArray:
        """XY (m) of J1..J6 (single support; J3 = J4 is the hip), shape (6, 2).

        Suspended: [left ankle, left knee, hip, hip, right knee, right ankle].
        """
        return self._points(self.K_joint, q)

    def com_positions(self, q: FloatArray) -> FloatArray:
        """XY (m) of G1..G6 (suspended: the bodies in coordinate order), shape (6, 2)."""
        return self._points(self.K_com, q)

    def com_velocities(self, q: FloatArray, w: FloatArray) -> FloatArray:
        """d/dt of :meth:`com_positions`, m/s."""
        z = self.K_com @ (-1j * np.asarray(w, float) * np.exp(-1j * np.asarray(q, float)))
        return np.stack([z.real, z.imag], axis=-1)

    def com_accelerations(self, q: FloatArray, w: FloatArray, wdot: FloatArray) -> FloatArray:
        """d^2/dt^2 of :meth:`com_positions`, m/s^2."""
        w = np.asarray(w, float)
        e = np.exp(-1j * np.asarray(q, float))
        z = self.K_com @ ((-1j * np.asarray(wdot, float) - w * w) * e)
        return np.stack([z.real, z.imag], axis=-1)

    def joint_angles(self, q: FloatArray) -> FloatArray:
        """The six relative joint angles (rad) the encoders see, unit order."""
        return self.rel_matrix @ np.asarray(q, float) + self.rel_offset

    def joint_rates(self, w: FloatArray) -> FloatArray:
        """Relative joint rates, rad/s."""
        return self.rel_matrix @ np.asarray(w, float)

    def absolute_from_joint_angles(self, joint: FloatArray) -> FloatArray:
        """Absolute angles q from the six joint angles (inverse of :meth:`joint_angles`).

        Single support: the stance foot is the ground, so the joint angles fix q.
        Suspended: the upper body's angle is the parameter ``suspended_body_angle_rad``.
        """
        return np.asarray(np.linalg.solve(self.rel_matrix,
                                          np.asarray(joint, float) - self.rel_offset), np.float64)

    def generalized_forces(self, tau_joint: FloatArray) -> FloatArray:
        """Q = B^T tau: generalized forces of the absolute coordinates from joint torques."""
        return self.rel_matrix.T @ np.asarray(tau_joint, float)

    def joint_torques(self, Q: FloatArray) -> FloatArray:
        """tau = B^-T Q: the joint torques that produce generalized forces Q."""
        return self._B_inv_T @ np.asarray(Q, float)

    # --- energy, contact and ZMP -------------------------------------------------------------
    def kinetic_energy(self, q: FloatArray, w: FloatArray) -> float:
        """T = 1/2 w^T D w, J."""
        w = np.asarray(w, float)
        return 0.5 * float(w @ self.mass_matrix(q) @ w)

    def potential_energy(self, q: FloatArray) -> float:
        """Gravity potential sum m g y_G (J), zero at the origin's height."""
        y = self.com_positions(q)[:, 1]
        return float(self.gravity_mps2 * (self.masses_kg * y).sum())

    def ground_reaction(self, q: FloatArray, w: FloatArray, wdot: FloatArray,
                        ) -> tuple[float, float, float]:
        """Ground force on the stance foot (Fx, Fy in N) and centre of pressure x (m).

        Newton-Euler on the whole robot with the stance foot flat on the ground at
        y = -ankle_height: the centre of pressure equals the ZMP on flat ground.
        Suspended: no contact, (0, 0, nan).
        """
        if self.configuration != "single_support":
            return 0.0, 0.0, float("nan")
        g = self.gravity_mps2
        m = self.masses_kg
        pos = self.com_positions(q)
        acc = self.com_accelerations(q, w, wdot)
        fx = float((m * acc[:, 0]).sum())
        fy = float((m * (acc[:, 1] + g)).sum() + self.stance_foot_mass_kg * g)
        y0 = -self.body.ankle_height_m
        # Moment balance about the ground point (x, y0): sum of the rates of change of
        # angular momentum equals the moment of gravity and of the ground force.
        moment = (m * ((acc[:, 1] + g) * pos[:, 0] - acc[:, 0] * (pos[:, 1] - y0))).sum()
        moment += (self.inertias_kgm2 * np.asarray(wdot, float)).sum() * -1.0
        moment += self.stance_foot_mass_kg * g * self.stance_foot_com[0]
        return fx, fy, float(moment / fy) if fy != 0.0 else float("nan")

    def ground_reaction_args(self) -> tuple[Any, FloatArray, FloatArray, float, float, float,
                                            float]:
        """The constants :func:`ground_reaction_kernel` takes besides q, w, w_dot: the
        bodies' centre-of-mass map, masses, inertias, gravity, the ground's height
        below the ankle, the stance foot's mass and its centre of mass's x."""
        return (self.K_com, self.masses_kg, self.inertias_kgm2, float(self.gravity_mps2),
                -float(self.body.ankle_height_m), float(self.stance_foot_mass_kg),
                float(self.stance_foot_com[0]))

    def ground_reaction_fast(self, q: FloatArray, w: FloatArray, wdot: FloatArray,
                             ) -> tuple[float, float, float]:
        """:meth:`ground_reaction` in one compiled call (the sensor unit's 2 kHz path)."""
        if self.configuration != "single_support":
            return 0.0, 0.0, float("nan")
        K, m, inertia, g, y0, m_foot, x_foot = self.ground_reaction_args()
        return ground_reaction_kernel(K, m, inertia, q, w, wdot, g, y0, m_foot, x_foot)

    def zmp_x(self, q: FloatArray, w: FloatArray, wdot: FloatArray) -> float:
        """X of the zero-moment point on the ground (m), origin below the ankle."""
        return self.ground_reaction(q, w, wdot)[2]


# --- kernels shared with the integrators and the host (numba) --------------------------------
# One implementation of D, C w and G (eq. 10) serves this class, the RK4 kernels of
# plant.integrator and plant.walking_integrator (where they are inlined) and the host's
# computed torque. z = e^{i q} is given as (c, s) = (cos q, sin q). The flat forms take M
# and Kg as real and imaginary parts, row-major and flat (m_re[n j + k] = Re M_jk), D flat
# too, and the size n: with n a constant at an inlined call site LLVM unrolls the loops and
# keeps the values in registers. The 2-D complex forms (mass_matrix_into,
# bias_gravity_into) are views onto the flat ones.
@nb.njit(cache=True, error_model="numpy", inline="always")
def mass_matrix_flat(n: int, m_re: np.ndarray, m_im: np.ndarray, inertia: np.ndarray,
                     c: np.ndarray, s: np.ndarray, D: np.ndarray) -> None:
    """D_jk = Re(M_jk e^{i(q_j - q_k)}) + I_j delta_jk (eq. 10), row-major into ``D``;
    e^{i(q_j - q_k)} = (c_j c_k + s_j s_k) + i (s_j c_k - c_j s_k): no trig here."""
    for j in range(n):
        for k in range(j, n):
            cr = c[j] * c[k] + s[j] * s[k]
            ci = s[j] * c[k] - c[j] * s[k]
            v = m_re[n * j + k] * cr - m_im[n * j + k] * ci
            D[n * j + k] = v
            D[n * k + j] = v
        D[(n + 1) * j] += inertia[j]


@nb.njit(cache=True, error_model="numpy", inline="always")
def bias_gravity_flat(n: int, m_re: np.ndarray, m_im: np.ndarray, kg_re: np.ndarray,
                      kg_im: np.ndarray, g: float, c: np.ndarray, s: np.ndarray, w: np.ndarray,
                      bias: np.ndarray, grav: np.ndarray) -> None:
    """(C(q,w) w)_j = sum_k Im(M_jk e^{i(q_j - q_k)}) w_k^2 and G_j = -g Re(Kg_j e^{-i q_j})
    (eq. 10) into ``bias`` and ``grav``."""
    for j in range(n):
        bias[j] = 0.0
        grav[j] = -g * (kg_re[j] * c[j] + kg_im[j] * s[j])
    for j in range(n):
        for k in range(j + 1, n):
            cr = c[j] * c[k] + s[j] * s[k]
            ci = s[j] * c[k] - c[j] * s[k]
            im_jk = m_re[n * j + k] * ci + m_im[n * j + k] * cr  # Im(M_jk e^{i(qj-qk)})
            bias[j] += im_jk * w[k] * w[k]
            bias[k] -= im_jk * w[j] * w[j]  # Im(M_kj e^{i(qk-qj)}) = -im_jk


@nb.njit(cache=True, error_model="numpy", inline="always")
def mass_matrix_into(M: np.ndarray, inertia: np.ndarray, zr: np.ndarray, zi: np.ndarray,
                     D: np.ndarray) -> None:
    """:func:`mass_matrix_flat` for a complex n x n ``M`` into an n x n ``D`` (C order)."""
    n = zr.shape[0]
    mf = M.reshape(n * n)
    mass_matrix_flat(n, mf.real, mf.imag, inertia, zr, zi, D.reshape(n * n))


@nb.njit(cache=True, error_model="numpy", inline="always")
def bias_gravity_into(M: np.ndarray, Kg: np.ndarray, g: float, zr: np.ndarray, zi: np.ndarray,
                      w: np.ndarray, bias: np.ndarray, grav: np.ndarray) -> None:
    """:func:`bias_gravity_flat` for a complex n x n ``M`` and complex ``Kg``."""
    n = zr.shape[0]
    mf = M.reshape(n * n)
    bias_gravity_flat(n, mf.real, mf.imag, Kg.real, Kg.imag, g, zr, zi, w, bias, grav)


@nb.njit(cache=True)
def _mass_matrix(M: np.ndarray, inertia: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    mass_matrix_into(M, inertia, np.cos(q), np.sin(q), out)


@nb.njit(cache=True)
def _bias_gravity(M: np.ndarray, Kg: np.ndarray, g: float, q: np.ndarray, w: np.ndarray,
                  bias: np.ndarray, grav: np.ndarray) -> None:
    bias_gravity_into(M, Kg, g, np.cos(q), np.sin(q), w, bias, grav)


@nb.njit(cache=True)
def ground_reaction_kernel(K: np.ndarray, m: np.ndarray, inertia: np.ndarray, q: np.ndarray,
                           w: np.ndarray, wdot: np.ndarray, g: float, y0: float,
                           m_foot: float, x_foot: float) -> tuple[float, float, float]:
    """Fx, Fy and the ZMP x of :meth:`Mechanics.ground_reaction` (same equations), with
    :meth:`Mechanics.ground_reaction_fast`'s arguments (:meth:`ground_reaction_args`)."""
    n = q.shape[0]
    e = np.exp(-1j * q)
    acc_c = (-1j * wdot - w * w) * e
    fx = 0.0
    fy = m_foot * g
    moment = m_foot * g * x_foot
    for i in range(K.shape[0]):
        p = 0j
        a = 0j
        for j in range(n):
            p += K[i, j] * e[j]
            a += K[i, j] * acc_c[j]
        fx += m[i] * a.real
        fy += m[i] * (a.imag + g)
        moment += m[i] * ((a.imag + g) * p.real - a.real * (p.imag - y0))
        moment -= inertia[i] * wdot[i]
    return fx, fy, moment / fy if fy != 0.0 else np.nan
