"""An independent rigid-body model of Lucy in MuJoCo, built from the same Table 1.

MuJoCo uses relative hinge coordinates h in a kinematic tree; with the hinge
axis along +y (MuJoCo's x is our X, its z our Y) a link's absolute angle about
+y has the same sense as ours, and h = T q is linear. So D_abs = T^T D_h T and
the bias and gravity forces transform as Q_abs = T^T Q_h.
"""

from __future__ import annotations

import math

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


def build(configuration: str, body: BodyParams | None = None) -> tuple[mujoco.MjModel, np.ndarray]:
    """(model, T) with h = T q for our absolute coordinates q."""
    b = body or BodyParams()
    L = b.links
    phi = b.foot_com_angle_rad

    def foot(name: str, pos_z: float) -> str:
        return _body(name, pos_z, (L[5].com_m * math.sin(phi),
                                                  L[5].com_m * math.cos(phi)), L[5])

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
        left = _body("thigh_l", 0.0, (0.0, -L[1].length_m + L[1].com_m), L[1],
                     _body("shank_l", -L[1].length_m, (0.0, -L[0].length_m + L[0].com_m), L[0],
                           foot("foot_l", -L[0].length_m)))
        right = _body("thigh_r", 0.0, (0.0, -L[3].com_m), L[3],
                      _body("shank_r", -L[3].length_m, (0.0, -L[4].com_m), L[4],
                            foot("foot_r", -L[4].length_m)))
        tree = left + right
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
