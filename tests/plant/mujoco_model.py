"""An independent rigid-body model of Lucy in MuJoCo, built from the same Table 1.

MuJoCo uses relative hinge coordinates h in a kinematic tree; with the hinge
axis along +y (MuJoCo's x is our X, its z our Y) a link's absolute angle about
+y has the same sense as ours, and h = T q is linear. So D_abs = T^T D_h T and
the bias and gravity forces transform as Q_abs = T^T Q_h.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from plant.params import BodyParams


def _body(name: str, pos_z: float, com: tuple[float, float], link, children: str = "") -> str:
    cx, cz = com
    i = link.inertia_kgm2
    return (f'<body name="{name}" pos="0 0 {pos_z!r}">'
            f'<joint name="{name}" type="hinge" axis="0 1 0" pos="0 0 0"/>'
            f'<inertial pos="{cx!r} 0 {cz!r}" mass="{link.mass_kg!r}" '
            f'diaginertia="{i!r} {i!r} {i!r}"/>{children}</body>')


def _foot(b: BodyParams, name: str, pos_z: float, geoms: str = "") -> str:
    """A foot (Table 1 link 6) hinged at its ankle ``pos_z`` below its parent."""
    phi = b.foot_com_angle_rad
    L6 = b.links[5]
    return _body(name, pos_z, (L6.com_m * math.sin(phi), L6.com_m * math.cos(phi)), L6, geoms)


def _legs(b: BodyParams, foot: Callable[[str, float], str]) -> str:
    """Both legs hung from the hip: left = Table 1 links 2, 1, right = links 4, 5 (thigh,
    shank), each with ``foot(name, pos_z)``."""
    L = b.links
    left = _body("thigh_l", 0.0, (0.0, -L[1].length_m + L[1].com_m), L[1],
                 _body("shank_l", -L[1].length_m, (0.0, -L[0].length_m + L[0].com_m), L[0],
                       foot("foot_l", -L[0].length_m)))
    right = _body("thigh_r", 0.0, (0.0, -L[3].com_m), L[3],
                  _body("shank_r", -L[3].length_m, (0.0, -L[4].com_m), L[4],
                        foot("foot_r", -L[4].length_m)))
    return left + right


def build(configuration: str, body: BodyParams | None = None) -> tuple[mujoco.MjModel, np.ndarray]:
    """(model, T) with h = T q for our absolute coordinates q."""
    b = body or BodyParams()
    L = b.links

    def foot(name: str, pos_z: float) -> str:
        return _foot(b, name, pos_z)

    if configuration == "single_support":
        swing = _body("thigh_sw", L[1].length_m, (0.0, -L[3].com_m), L[3],
                      _body("shank_sw", -L[3].length_m, (0.0, -L[4].com_m), L[4],
                            foot("foot_sw", -L[4].length_m)))
        tree = _body("shank_st", 0.0, (0.0, L[0].com_m), L[0],
                     _body("thigh_st", L[0].length_m, (0.0, L[1].com_m), L[1],
                           _body("body", L[1].length_m, (0.0, L[2].com_m), L[2]) + swing))
        # h = [q0, q1-q0, q2-q1, q3-q1, q4-q3, q5-q4]
        T = np.array([[1, 0, 0, 0, 0, 0], [-1, 1, 0, 0, 0, 0], [0, -1, 1, 0, 0, 0],
                      [0, -1, 0, 1, 0, 0], [0, 0, 0, -1, 1, 0], [0, 0, 0, 0, -1, 1]], float)
    else:
        tree = _legs(b, foot)
        # q = [shank_l, thigh_l, foot_l, thigh_r, shank_r, foot_r]; h in MuJoCo's joint
        # order [thigh_l, shank_l - thigh_l, foot_l - shank_l, thigh_r, shank_r - thigh_r,
        # foot_r - shank_r]
        T = np.array([[0, 1, 0, 0, 0, 0], [1, -1, 0, 0, 0, 0], [-1, 0, 1, 0, 0, 0],
                      [0, 0, 0, 1, 0, 0], [0, 0, 0, -1, 1, 0], [0, 0, 0, 0, -1, 1]], float)
    xml = (f'<mujoco><option gravity="0 0 {-b.gravity_mps2!r}"/>'
           f'<worldbody>{tree}</worldbody></mujoco>')
    return mujoco.MjModel.from_xml_string(xml), T


def dynamics(model: mujoco.MjModel, T: np.ndarray, q: np.ndarray, w: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(D, C w, G) in our absolute coordinates, computed by MuJoCo."""
    data = mujoco.MjData(model)
    data.qpos[:] = T @ q
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    gravity = T.T @ data.qfrc_bias.copy()
    Dh = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, Dh)
    data.qvel[:] = T @ w
    mujoco.mj_forward(model, data)
    bias = T.T @ data.qfrc_bias.copy() - gravity
    return T.T @ Dh @ T, bias, gravity


# --- the floating robot on the floor (the walking plant's independent twin) ---------------------
#: Our floating coordinates q = [x_H, y_H, th_b, th_ls, th_lt, th_lf, th_rt, th_rs, th_rf]
#: (plant.floating) -> MuJoCo's qpos [x, z, pitch, thigh_l, shank_l, foot_l, thigh_r, shank_r,
#: foot_r] (relative hinges): h = T_FLOATING q.
T_FLOATING = np.array([[1, 0, 0, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0, 0, 0],
                       [0, 0, 1, 0, 0, 0, 0, 0, 0], [0, 0, -1, 0, 1, 0, 0, 0, 0],
                       [0, 0, 0, 1, -1, 0, 0, 0, 0], [0, 0, 0, -1, 0, 1, 0, 0, 0],
                       [0, 0, -1, 0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 0, 0, -1, 1, 0],
                       [0, 0, 0, 0, 0, 0, 0, -1, 1]], float)
#: Radius of the contact spheres at heel and toe (their lowest point is the sole point), m.
SPHERE_M = 0.001


def build_floating(body: BodyParams | None = None, *, stiffness_per_s2: float = 0.0,
                   damping_per_s: float = 0.0, friction: float = 0.8,
                   timestep_s: float = 5e-5) -> mujoco.MjModel:
    """The seven-link robot with a planar floating base (slide x, slide z, hinge about y at
    the hip) and, when ``stiffness_per_s2`` > 0, spheres at the heels and toes against a
    floor plane with MuJoCo's soft contact: ``solref = (-stiffness, -damping)`` (direct,
    mass-normalised: the penetration r obeys r'' = -stiffness r - damping r' with the
    impedance held at 0.99 by ``solimp``), elliptic friction cone, RK4 at ``timestep_s``.
    The spheres collide with the floor only (the feet side by side overlap in the plane)."""
    b = body or BodyParams()
    L = b.links

    def foot(name: str, pos_z: float) -> str:
        z = -b.ankle_height_m + SPHERE_M
        spheres = "" if stiffness_per_s2 <= 0 else (
            f'<geom name="{name}_heel" type="sphere" size="{SPHERE_M!r}" '
            f'pos="{-b.foot_heel_m!r} 0 {z!r}" contype="1" conaffinity="0"/>'
            f'<geom name="{name}_toe" type="sphere" size="{SPHERE_M!r}" '
            f'pos="{b.foot_toe_m!r} 0 {z!r}" contype="1" conaffinity="0"/>')
        return _foot(b, name, pos_z, spheres)

    i3 = L[2].inertia_kgm2
    root = ('<body name="upper_body" pos="0 0 0">'
            '<joint name="x" type="slide" axis="1 0 0"/>'
            '<joint name="z" type="slide" axis="0 0 1"/>'
            '<joint name="pitch" type="hinge" axis="0 1 0"/>'
            f'<inertial pos="0 0 {L[2].com_m!r}" mass="{L[2].mass_kg!r}" '
            f'diaginertia="{i3!r} {i3!r} {i3!r}"/>{_legs(b, foot)}</body>')
    floor = ""
    defaults = ""
    if stiffness_per_s2 > 0:
        floor = '<geom name="floor" type="plane" size="10 10 0.1" contype="0" conaffinity="1"/>'
        defaults = (f'<default><geom solref="{-stiffness_per_s2!r} {-damping_per_s!r}" '
                    f'solimp="0.99 0.99 0.001 0.5 2" friction="{friction!r} 0 0" '
                    f'condim="3"/></default>')
    xml = (f'<mujoco><option gravity="0 0 {-b.gravity_mps2!r}" timestep="{timestep_s!r}" '
           f'integrator="RK4" cone="elliptic"/>{defaults}'
           f'<worldbody>{floor}{root}</worldbody></mujoco>')
    return mujoco.MjModel.from_xml_string(xml)


def ground_force(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The floor's total force on the robot (F_x, F_y) in N, world frame (our X, Y)."""
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(data.ncon):
        mujoco.mj_contactForce(model, data, i, f6)
        frame = data.contact[i].frame.reshape(3, 3)
        force = frame.T @ f6[:3]  # contact frame -> world, force on geom2 (the robot)
        if data.contact[i].geom1 != 0:  # the floor (geom 0) is geom1: else flip
            force = -force
        total += force
    return total[[0, 2]]
