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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError

FloatArray = NDArray[np.float64]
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
        self._dp_lo = np.maximum(-pm, pm - p_max_pa)
        self._dp_hi = np.minimum(pm, p_max_pa - pm)
        self.saturation_counts = np.zeros(n, dtype=np.int64)

    def reset_counts(self) -> None:
        self.saturation_counts[:] = 0

    def compute(self, theta_rad: FloatArray, tau_nm: FloatArray) -> DeltaPResult:
        """dp (eq. 7) and p1/p2 (eqs. 5-6) for the joint angles and torques given."""
        n = len(self.joints)
        dp = np.empty(n)
        for i, joint in enumerate(self.joints):
            t1, t2 = joint.torque_functions(float(theta_rad[i]))
            dp[i] = (tau_nm[i] + self.pm_pa[i] * (t2 - t1)) / (t1 + t2)
        clamped = np.clip(dp, self._dp_lo, self._dp_hi)
        # A clamp by rounding error alone (a torque exactly at the limit) is no saturation.
        saturated = np.abs(clamped - dp) > _SATURATION_TOLERANCE_PA
        self.saturation_counts += saturated
        return DeltaPResult(clamped, self.pm_pa + clamped, self.pm_pa - clamped, saturated)
