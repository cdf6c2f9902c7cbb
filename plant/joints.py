"""Antagonistic joints: lever / pull-rod kinematics and torque functions (paper eq. 4).

Each joint has two muscles in an antagonistic set-up. Muscle i runs in a
straight line (with its pull rod) from an anchor at distance d from the joint
axis to a lever pin at distance r; the angle anchor-axis-pin is phi_i(theta)
with phi_1 = phi0 - (theta - theta_min) and phi_2 = phi0 - (theta_max - theta),
so muscle 1 contracts as theta grows and muscle 2 is its mirror image. Then

    s_i = sqrt(d^2 + r^2 - 2 d r cos phi_i),   eps_i = 1 - (s_i - rod) / l,
    r_i = l d(eps_i)/d(theta) = +/- d r sin(phi_i) / s_i   (moment arm),
    dV_i/dtheta = l^3 f(eps_i) d(eps_i)/d(theta),
    t_1 = l^2 r_1 f(eps_1) = dV_1/dtheta,   t_2 = -dV_2/dtheta,
    tau = p1 t1(theta) - p2 t2(theta)                                    (eq. 4)

with p the gauge pressures. tau is conjugate to the joint angle (tau * theta_dot
is the power into the mechanism) and equals sum_i p_i dV_i/dtheta, so the
pneumatic and mechanical energy accounts match exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from plant.muscle import force_function, hysteresis_factor, muscle_vector, volume_m3
from plant.params import JointGeometry, MuscleParams

# Indices into a packed joint row.
G_COS1, G_SIN1, G_COS2, G_SIN2, G_D, G_R, G_ROD = range(7)
GEOMETRY_WIDTH = 7


def geometry_row(g: JointGeometry, muscle: MuscleParams) -> np.ndarray:
    """Pack a :class:`JointGeometry` for the kernels (see module docstring)."""
    a1 = g.phi0_rad + g.theta_min_rad  # phi_1 = a1 - theta
    a2 = g.phi0_rad - g.theta_max_rad  # phi_2 = a2 + theta
    return np.array([math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2),
                     g.anchor_m, g.lever_m, g.rod_m(muscle.length_m)])


@nb.njit(cache=True, error_model="numpy", inline="always")
def contractions(cos_t: float, sin_t: float, c1: float, s1: float, c2: float, s2: float,
                 d: float, r: float, rod: float, length_m: float,
                 ) -> tuple[float, float, float, float]:
    """(eps1, deps1/dtheta, eps2, deps2/dtheta) from the cosine and sine of the joint angle
    and a packed geometry row (c1, s1, c2, s2, d, r, rod; see :func:`geometry_row`)."""
    cp1 = c1 * cos_t + s1 * sin_t
    sp1 = s1 * cos_t - c1 * sin_t
    cp2 = c2 * cos_t - s2 * sin_t
    sp2 = s2 * cos_t + c2 * sin_t
    dr = d * r
    dd = d * d + r * r
    span1 = math.sqrt(dd - 2.0 * dr * cp1)
    span2 = math.sqrt(dd - 2.0 * dr * cp2)
    inv_l = 1.0 / length_m
    eps1 = 1.0 - (span1 - rod) * inv_l
    eps2 = 1.0 - (span2 - rod) * inv_l
    # d r sin(phi_i) / (s_i l), with 1/s_1 = s_2 / (s_1 s_2): one division for both
    arm = dr * inv_l / (span1 * span2)
    return eps1, arm * span2 * sp1, eps2, -arm * span1 * sp2


@dataclass(frozen=True)
class AntagonisticJoint:
    """One joint's two muscles, for analysis, the host's delta-p unit and tests."""

    geometry: JointGeometry
    muscle: MuscleParams

    def __post_init__(self) -> None:
        object.__setattr__(self, "_row", geometry_row(self.geometry, self.muscle))
        object.__setattr__(self, "_mv", muscle_vector(self.muscle))

    def contractions(self, theta_rad: float) -> tuple[float, float, float, float]:
        """(eps1, deps1/dtheta, eps2, deps2/dtheta) at joint angle theta (rad)."""
        row = self._row  # type: ignore[attr-defined]
        return contractions(math.cos(theta_rad), math.sin(theta_rad), *row,  # type: ignore[call-arg]
                            self.muscle.length_m)

    def torque_functions(self, theta_rad: float) -> tuple[float, float]:
        """(t1, t2) of eq. 4 in N m per Pa of gauge pressure; both >= 0 in range."""
        e1, de1, e2, de2 = self.contractions(theta_rad)
        l3 = self.muscle.length_m ** 3
        mv = self._mv  # type: ignore[attr-defined]
        return l3 * force_function(e1, mv) * de1, -l3 * force_function(e2, mv) * de2

    def moment_arms_m(self, theta_rad: float) -> tuple[float, float]:
        """|r1|, |r2|: perpendicular distances of the muscle lines from the axis, m."""
        _, de1, _, de2 = self.contractions(theta_rad)
        return abs(de1) * self.muscle.length_m, abs(de2) * self.muscle.length_m

    def volumes_m3(self, theta_rad: float) -> tuple[float, float]:
        """(V1, V2) of the two muscles, m^3."""
        e1, _, e2, _ = self.contractions(theta_rad)
        mv = self._mv  # type: ignore[attr-defined]
        return volume_m3(e1, mv), volume_m3(e2, mv)

    def volume_derivatives_m3_per_rad(self, theta_rad: float) -> tuple[float, float]:
        """(dV1/dtheta, dV2/dtheta), m^3/rad (= t1 and -t2)."""
        t1, t2 = self.torque_functions(theta_rad)
        return t1, -t2

    def torque_nm(self, theta_rad: float, p1_gauge_pa: float, p2_gauge_pa: float,
                  theta_rate_rad_s: float = 0.0) -> float:
        """Joint torque tau = p1 t1 - p2 t2 (eq. 4), with the hysteresis option."""
        e1, de1, e2, de2 = self.contractions(theta_rad)
        mv = self._mv  # type: ignore[attr-defined]
        t1, t2 = self.torque_functions(theta_rad)
        h1 = hysteresis_factor(de1 * theta_rate_rad_s, mv)
        h2 = hysteresis_factor(de2 * theta_rate_rad_s, mv)
        return p1_gauge_pa * t1 * h1 - p2_gauge_pa * t2 * h2


def lucy_joints(params: object | None = None) -> tuple[AntagonisticJoint, ...]:
    """The six joints in unit order (ankle, knee, hip, hip, knee, ankle)."""
    from plant.params import PlantParams

    p = params if isinstance(params, PlantParams) else PlantParams.default()
    return tuple(AntagonisticJoint(g, p.muscle) for g in p.joint_geometries())
