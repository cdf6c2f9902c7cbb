"""Delta-p unit (paper §3.3, eqs. 4-7): joint torque -> muscle pressures.

Each joint's torque is ``tau = p1 t1(theta) - p2 t2(theta)`` (eq. 4) with
the torque functions t1, t2 (N m per Pa of gauge pressure) of its lever and
muscle model. The two desired pressures share a mean pm, the joint's
stiffness parameter: ``p1 = pm + dp``, ``p2 = pm - dp`` (eqs. 5-6), so

    dp = (tau + pm (t2 - t1)) / (t1 + t2)                                 (eq. 7)

The host evaluates t1, t2 from :func:`plant.joints.lucy_joints` built with
its *estimated* parameters (force functions off by the scenario's error, 5 %
in §4.3) at the measured joint angle. When the torque needs a pressure
outside ``0 .. p_max`` gauge (3.5 bar, paper §2) dp is clamped so that both
pressures stay inside, and the joint's saturation counter is incremented.

For :class:`plant.joints.AntagonisticJoint` (the host's case) the six joints
are evaluated in one compiled call: :func:`_eq7_kernel` runs the plant's own
scalar kernels (``plant.joints.contractions``, ``plant.muscle.f_scalar``) in
the order of ``AntagonisticJoint.torque_functions``, so the result is the same
to the last bit as the per-joint loop it replaces (any other joint type still
goes through that loop).

Beside the unit, the same clamp gives what a joint *can* do at a mean
pressure, for the planner: :func:`dp_limits` (the dp range that keeps both
pressures in ``0 .. p_max``, which :class:`DeltaPUnit` clamps to),
:func:`torque_band` (eq. 4 at those two ends: the torques reachable at pm),
:func:`pm_window` (the mean pressures whose band holds a required torque
interval, in closed form) and :func:`pm_for_tracking` (the pm whose passive
stiffness keeps the pressure control's dead band from moving the joint more
than a tolerance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numba as nb
import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.joints import GEOMETRY_WIDTH, AntagonisticJoint, contractions, geometry_row
from plant.muscle import M_A, M_B, M_C, M_ELIN, M_EZERO, f_scalar, muscle_vector

FloatArray = NDArray[np.float64]
#: A per-joint array, or one number for every joint (numpy broadcasts).
ArrayOrFloat = FloatArray | float
BoolArray = NDArray[np.bool_]

_SATURATION_TOLERANCE_PA = 1e-6


class TorqueFunctions(Protocol):
    """What the delta-p unit needs of a joint: eq. 4's t1, t2 at an angle."""

    def torque_functions(self, theta_rad: float) -> tuple[float, float]:
        """(t1, t2) in N m per Pa of gauge pressure."""
        ...


@dataclass(frozen=True)
class DeltaPResult:
    """One period's output for the six joints."""

    dp_pa: FloatArray
    p1_des_pa: FloatArray
    p2_des_pa: FloatArray
    saturated: BoolArray


# Columns of the packed per-joint table of _eq7_kernel: the geometry row of
# plant.joints.geometry_row, the muscle length, l**3, the f(eps) parameters.
_T_LENGTH = GEOMETRY_WIDTH  # muscle length l, m
_T_L3 = _T_LENGTH + 1  # l**3 as torque_functions computes it, m^3
_T_F = _T_L3 + 1  # a, b, c, eps_linear_below, eps_zero_force of f(eps)
_T_WIDTH = _T_F + 5


def _pack_joint(joint: AntagonisticJoint) -> list[float]:
    """One row of the kernel's table (see the _T_* columns)."""
    m = joint.muscle
    mv = muscle_vector(m)
    return [*geometry_row(joint.geometry, m).tolist(), m.length_m, m.length_m ** 3,
            *(float(mv[k]) for k in (M_A, M_B, M_C, M_ELIN, M_EZERO))]


@nb.njit(cache=True, inline="always")
def eq7_dp(tau_nm: float, pm_pa: float, t1: float, t2: float) -> float:
    """dp of eq. 7, (tau + pm (t2 - t1)) / (t1 + t2), Pa. Where the joint has no torque
    authority at its angle (t1 + t2 = 0: neither muscle can pull there, e.g. an angle
    far outside the joint's range, as a glitching encoder or a robot other than the
    plan's reports), an infinite dp toward the torque asked, which the clamp saturates
    (and counts), and 0 when the numerator is 0 too: a host never stops on it."""
    num = tau_nm + pm_pa * (t2 - t1)
    den = t1 + t2
    if den == 0.0:
        return 0.0 if num == 0.0 else math.copysign(math.inf, num)
    return num / den


@nb.njit(cache=True)
def _eq7_kernel(theta: np.ndarray, tau: np.ndarray, table: np.ndarray, pm: np.ndarray,
                dp_lo: np.ndarray, dp_hi: np.ndarray, out: np.ndarray,
                saturated_out: np.ndarray, counts: np.ndarray) -> None:
    """Eq. 7 for every joint with its torque functions (eq. 4), the clamp and the
    count; rows of ``out``: the clamped dp, p1 = pm + dp, p2 = pm - dp (eqs. 5-6).

    The arithmetic is that of :meth:`AntagonisticJoint.torque_functions` and of
    :meth:`DeltaPUnit.compute`'s loop, operation for operation (``np.clip``'s
    max-then-min with NaN passing through included), so the doubles are the same.
    """
    for i in range(theta.shape[0]):
        row = table[i]
        th = theta[i]
        e1, de1, e2, de2 = contractions(math.cos(th), math.sin(th), row[0], row[1], row[2],
                                        row[3], row[4], row[5], row[6], row[_T_LENGTH])
        l3 = row[_T_L3]
        a = row[_T_F]
        b = row[_T_F + 1]
        c = row[_T_F + 2]
        elin = row[_T_F + 3]
        ezero = row[_T_F + 4]
        t1 = l3 * f_scalar(e1, a, b, c, elin, ezero) * de1
        t2 = -l3 * f_scalar(e2, a, b, c, elin, ezero) * de2
        dp = eq7_dp(tau[i], pm[i], t1, t2)
        x = dp if (math.isnan(dp) or dp > dp_lo[i]) else dp_lo[i]
        x = x if (math.isnan(x) or x < dp_hi[i]) else dp_hi[i]
        out[0, i] = x
        out[1, i] = pm[i] + x
        out[2, i] = pm[i] - x
        sat = abs(x - dp) > _SATURATION_TOLERANCE_PA
        saturated_out[i] = sat
        if sat:
            counts[i] += 1


def dp_limits(pm_pa: float | FloatArray, p_max_pa: float) -> tuple[FloatArray, FloatArray]:
    """(dp_lo, dp_hi), Pa: the dp of eqs. 5-6 that keeps both desired pressures
    ``pm +/- dp`` inside ``0 .. p_max`` gauge (the delta-p unit's clamp)."""
    pm = np.asarray(pm_pa, float)
    return np.maximum(-pm, pm - p_max_pa), np.minimum(pm, p_max_pa - pm)


def torque_band(t1: ArrayOrFloat, t2: ArrayOrFloat, pm_pa: ArrayOrFloat,
                p_max_pa: float) -> tuple[FloatArray, FloatArray]:
    """(lo, hi), N m: the joint torques eq. 4 reaches with eqs. 5-6 at mean pressure pm.

    ``tau = p1 t1 - p2 t2 = pm (t1 - t2) + dp (t1 + t2)`` (t1, t2 >= 0 in N m per
    Pa, :meth:`plant.joints.AntagonisticJoint.torque_functions`), with dp inside
    :func:`dp_limits`: for pm <= p_max/2 the band is ``-2 pm t2 .. 2 pm t1``; it is
    widest at pm = p_max/2 (one muscle at p_max, the other empty) and narrows
    around the centring torque ``pm (t1 - t2)`` above it. Arrays broadcast.
    """
    t1 = np.asarray(t1, float)
    t2 = np.asarray(t2, float)
    dp_lo, dp_hi = dp_limits(pm_pa, p_max_pa)
    centre = np.asarray(pm_pa, float) * (t1 - t2)
    return centre + dp_lo * (t1 + t2), centre + dp_hi * (t1 + t2)


def pm_window(t1: ArrayOrFloat, t2: ArrayOrFloat, tau_lo_nm: ArrayOrFloat,
              tau_hi_nm: ArrayOrFloat,
              p_max_pa: float) -> tuple[FloatArray, FloatArray]:
    """(pm_low, pm_high), Pa gauge: the mean pressures whose :func:`torque_band` holds
    the whole interval ``tau_lo .. tau_hi`` (a required torque with its margin).

    From the band's two branches (t1, t2 > 0, P = p_max):

    * pm <= P/2: ``2 pm t1 >= tau_hi`` and ``-2 pm t2 <= tau_lo``, so
      ``pm_low = max(tau_hi / (2 t1), -tau_lo / (2 t2), 0)``;
    * pm >= P/2: ``P t1 - (2 pm - P) t2 >= tau_hi`` and
      ``(2 pm - P) t1 - P t2 <= tau_lo``, so
      ``pm_high = P/2 + min((P t1 - tau_hi) / (2 t2), (tau_lo + P t2) / (2 t1))``.

    The bands nest around the widest one (pm = P/2), so the window is not empty
    (``pm_low <= P/2 <= pm_high``) exactly when the interval fits that widest band;
    otherwise ``pm_low > pm_high``. The lowest pm that works is ``pm_low``: the
    least air and the most compliant joint. Arrays broadcast.
    """
    t1 = np.asarray(t1, float)
    t2 = np.asarray(t2, float)
    lo = np.asarray(tau_lo_nm, float)
    hi = np.asarray(tau_hi_nm, float)
    half = 0.5 * p_max_pa
    pm_low = np.maximum(np.maximum(hi / (2.0 * t1), -lo / (2.0 * t2)), 0.0)
    pm_high = half + np.minimum((p_max_pa * t1 - hi) / (2.0 * t2),
                                (lo + p_max_pa * t2) / (2.0 * t1))
    return pm_low, pm_high


def pm_for_tracking(t1: ArrayOrFloat, t2: ArrayOrFloat, dt1: ArrayOrFloat, dt2: ArrayOrFloat,
                    dp_pa: float, tolerance_rad: float) -> FloatArray:
    """The lowest pm, Pa gauge, at which a pressure error of ``dp_pa`` in each muscle
    moves the joint by at most ``tolerance_rad`` (inf where the pair has no stiffness).

    At p1 = p2 = pm, eq. 4 gives the pair a passive stiffness
    ``K = -d tau / d theta = pm kappa``, ``kappa = -(dt1/dtheta - dt2/dtheta)``
    (positive when each muscle's torque falls as it contracts); errors of ``+/- dp``
    in the two pressures make ``dp (t1 + t2)`` of torque, so the static angle error
    ``dp (t1 + t2) / (pm kappa)`` stays within the tolerance for
    ``pm >= dp (t1 + t2) / (kappa tolerance)``. (The gas in closed muscles adds
    stiffness, eq. 12; this is the bound without it.) ``dt1``, ``dt2`` in N m per Pa
    per rad; arrays broadcast.
    """
    t1 = np.asarray(t1, float)
    t2 = np.asarray(t2, float)
    kappa = -(np.asarray(dt1, float) - np.asarray(dt2, float))
    with np.errstate(divide="ignore"):
        return np.where(kappa > 0, dp_pa * (t1 + t2) / (np.maximum(kappa, 0.0) * tolerance_rad),
                        np.inf)


class DeltaPUnit:
    """Eq. 7 per joint, with per-joint mean pressure and saturation counting."""

    def __init__(self, joints: Sequence[TorqueFunctions],
                 pm_pa: float | Sequence[float] | FloatArray, p_max_pa: float) -> None:
        self.joints = tuple(joints)
        n = len(self.joints)
        pm = np.broadcast_to(np.asarray(pm_pa, float), (n,)).copy()
        if not (math.isfinite(p_max_pa) and p_max_pa > 0):
            raise ParameterError(f"DeltaPUnit.p_max_pa must be > 0, got {p_max_pa}")
        for i, value in enumerate(pm):
            if not (0.0 < value < p_max_pa):
                raise ParameterError(
                    f"DeltaPUnit.pm_pa[{i}] = {value} Pa must lie in (0, {p_max_pa}) Pa gauge")
        self.pm_pa = pm
        self.p_max_pa = float(p_max_pa)
        # Both pressures inside [0, p_max]  <=>  dp inside [dp_lo, dp_hi].
        self._dp_lo, self._dp_hi = dp_limits(pm, p_max_pa)
        self.saturation_counts = np.zeros(n, dtype=np.int64)
        # The compiled path, for the joints it was packed from.
        self._table: FloatArray | None = None
        if n and all(type(j) is AntagonisticJoint for j in self.joints):
            self._table = np.array([_pack_joint(j) for j in self.joints])  # type: ignore[arg-type]
        self._table_joints = self.joints

    def reset_counts(self) -> None:
        self.saturation_counts[:] = 0

    def compute(self, theta_rad: FloatArray, tau_nm: FloatArray) -> DeltaPResult:
        """dp (eq. 7) and p1/p2 (eqs. 5-6) for the joint angles and torques given."""
        n = len(self.joints)
        if self._table is not None and self.joints is self._table_joints:
            theta = np.asarray(theta_rad, float)
            tau = np.asarray(tau_nm, float)
            if theta.shape == (n,) and tau.shape == (n,):
                out = np.empty((3, n))
                saturated = np.empty(n, dtype=np.bool_)
                _eq7_kernel(theta, tau, self._table, self.pm_pa, self._dp_lo, self._dp_hi, out,
                            saturated, self.saturation_counts)
                return DeltaPResult(out[0], out[1], out[2], saturated)
        dp = np.empty(n)
        for i, joint in enumerate(self.joints):
            t1, t2 = joint.torque_functions(float(theta_rad[i]))
            dp[i] = eq7_dp(float(tau_nm[i]), float(self.pm_pa[i]), t1, t2)
        clamped = np.clip(dp, self._dp_lo, self._dp_hi)
        # A clamp by rounding error alone (a torque exactly at the limit) is no saturation.
        saturated = np.abs(clamped - dp) > _SATURATION_TOLERANCE_PA
        self.saturation_counts += saturated
        return DeltaPResult(clamped, self.pm_pa + clamped, self.pm_pa - clamped, saturated)
