"""Planar two-link leg inverse kinematics with exact rates and accelerations.

A leg is a lower link (shank, length ``l_lower_m``, from the ankle up to the
knee) and an upper link (thigh, ``l_upper_m``, from the knee up to the hip).
Angles are the project's absolute link angles (plant/mechanics.py): measured
from the upward vertical, positive when the link's upper end (toward the hip)
is forward (+X) of its lower end. With the knee in front of the ankle-hip
line (knee flexion positive) the leg is

    hip - ankle = l_lower * s(theta_lower) + l_upper * s(theta_upper),
    s(theta) = (sin theta, cos theta),    knee = theta_lower - theta_upper > 0.

Positions come from the law of cosines; rates and accelerations from the
Jacobian ``J = [l_lower c(theta_lower), l_upper c(theta_upper)]``,
``c = ds/dtheta``, whose determinant is ``l_lower l_upper sin(knee)``:

    theta_dot  = J^-1 P_dot
    theta_ddot = J^-1 (P_ddot + l_lower theta_dot_lower^2 s_lower
                       + l_upper theta_dot_upper^2 s_upper)

so the trajectory generator hands computed torque the exact q, q_dot, q_ddot
of its task-space polynomials. Works on scalars and on numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Motion2:
    """A planar point's position, velocity and acceleration (each an (x, y) pair of arrays)."""

    x: FloatArray
    y: FloatArray
    xd: FloatArray
    yd: FloatArray
    xdd: FloatArray
    ydd: FloatArray

    def __sub__(self, other: Motion2) -> Motion2:
        return Motion2(self.x - other.x, self.y - other.y, self.xd - other.xd,
                       self.yd - other.yd, self.xdd - other.xdd, self.ydd - other.ydd)


@dataclass(frozen=True)
class AngleMotion:
    """An angle, its rate and acceleration (rad, rad/s, rad/s^2)."""

    angle: FloatArray
    rate: FloatArray
    accel: FloatArray


def leg_ik(rel: Motion2, l_lower_m: float, l_upper_m: float) -> tuple[AngleMotion, AngleMotion]:
    """(lower, upper) link angle motions for ``rel = hip - ankle``, knee forward.

    Where the hip is out of reach (too far or too close) the angles are NaN;
    the caller turns that into an error naming its parameter.
    """
    x, y = np.asarray(rel.x, float), np.asarray(rel.y, float)
    length = np.hypot(x, y)
    phi = np.arctan2(x, y)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_a = (l_lower_m**2 + length**2 - l_upper_m**2) / (2.0 * l_lower_m * length)
        cos_b = (l_upper_m**2 + length**2 - l_lower_m**2) / (2.0 * l_upper_m * length)
        alpha = np.arccos(np.where(np.abs(cos_a) <= 1.0, cos_a, np.nan))
        beta = np.arccos(np.where(np.abs(cos_b) <= 1.0, cos_b, np.nan))
    th_lo = phi + alpha
    th_up = phi - beta
    s_lo, c_lo = np.sin(th_lo), np.cos(th_lo)
    s_up, c_up = np.sin(th_up), np.cos(th_up)
    # J = [[a, b], [c, d]] with rows x, y and columns lower, upper.
    a, b = l_lower_m * c_lo, l_upper_m * c_up
    c, d = -l_lower_m * s_lo, -l_upper_m * s_up
    det = a * d - b * c

    def solve(rx: FloatArray, ry: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (d * rx - b * ry) / det, (a * ry - c * rx) / det

    w_lo, w_up = solve(np.asarray(rel.xd, float), np.asarray(rel.yd, float))
    rx = rel.xdd + l_lower_m * w_lo**2 * s_lo + l_upper_m * w_up**2 * s_up
    ry = rel.ydd + l_lower_m * w_lo**2 * c_lo + l_upper_m * w_up**2 * c_up
    acc_lo, acc_up = solve(np.asarray(rx, float), np.asarray(ry, float))
    return AngleMotion(th_lo, w_lo, acc_lo), AngleMotion(th_up, w_up, acc_up)


def leg_fk(theta_lower: FloatArray, theta_upper: FloatArray, l_lower_m: float,
           l_upper_m: float) -> tuple[FloatArray, FloatArray]:
    """``hip - ankle`` for the given link angles (the inverse of :func:`leg_ik`)."""
    x = l_lower_m * np.sin(theta_lower) + l_upper_m * np.sin(theta_upper)
    y = l_lower_m * np.cos(theta_lower) + l_upper_m * np.cos(theta_upper)
    return x, y
