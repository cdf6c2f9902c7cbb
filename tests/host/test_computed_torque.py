"""Computed torque (eq. 3) on the plant's own rigid-body mechanics, no pneumatics.

The plant here is Mechanics' equations of motion (eq. 11) integrated by the
test's own fixed-step RK4; the controller is evaluated at every RK4 stage
(continuous-time feedback) so that, with a perfect model, the closed loop is
exactly the linear, critically damped error dynamics of §3.2.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from host_pc.computed_torque import ComputedTorque, Gains
from host_pc.cycle import HostConfig, HostController, telemetry_from_angles
from host_pc.gait import GaitParameters
from host_pc.trajectory import GaitPlanner, SingleSupportPlan
from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics
from plant.params import PlantParams

NOMINAL = PlantParams.default()
H_S = 0.00025  # RK4 step


@pytest.fixture(scope="module")
def plan() -> SingleSupportPlan:
    return GaitPlanner(NOMINAL).single_support(GaitParameters())


def _rk4(mech: Mechanics, forces: Callable[[int, np.ndarray, np.ndarray], np.ndarray],
         q: np.ndarray, w: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Integrate eq. 11; ``forces(i, q, w)`` is evaluated at half-step index i."""
    qs, ws = [q.copy()], [w.copy()]

    def f(i: int, q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w, mech.accelerations(q, w, forces(i, q, w))

    for k in range(n_steps):
        i = 2 * k
        k1q, k1w = f(i, q, w)
        k2q, k2w = f(i + 1, q + H_S / 2 * k1q, w + H_S / 2 * k1w)
        k3q, k3w = f(i + 1, q + H_S / 2 * k2q, w + H_S / 2 * k2w)
        k4q, k4w = f(i + 2, q + H_S * k3q, w + H_S * k3w)
        q = q + H_S / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        w = w + H_S / 6 * (k1w + 2 * k2w + 2 * k3w + k4w)
        qs.append(q)
        ws.append(w)
    return np.array(qs), np.array(ws)


def _closed_loop(plan: SingleSupportPlan, duration_s: float, dq0: np.ndarray,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mech = Mechanics(NOMINAL)
    ct = ComputedTorque(mech, Gains(20.0))  # perfect model: the plant's own mechanics
    n = int(round(duration_s / H_S))
    qd, wd, ad = plan.states(np.arange(2 * n + 1) * (H_S / 2))

    def forces(i: int, q: np.ndarray, w: np.ndarray) -> np.ndarray:
        return ct.generalized_forces(q, w, qd[i], wd[i], ad[i])

    q, w = _rk4(mech, forces, qd[0] + dq0, wd[0].copy(), n)
    return q - qd[::2], w - wd[::2], np.arange(n + 1) * H_S


def test_perfect_model_tracks_to_numerical_precision(plan: SingleSupportPlan) -> None:
    e, edot, _ = _closed_loop(plan, plan.duration_s, np.zeros(6))
    assert np.max(np.abs(e)) < 1e-9
    assert np.max(np.abs(edot)) < 1e-7


def test_error_decays_critically_damped(plan: SingleSupportPlan) -> None:
    wn = Gains(20.0).natural_frequency_rad_s
    e0 = np.array([0.02, -0.01, 0.015, 0.01, -0.02, 0.005])
    e, _, t = _closed_loop(plan, 0.3, e0)
    expected = np.outer((1 + wn * t) * np.exp(-wn * t), e0)  # e(0)=e0, e_dot(0)=0
    np.testing.assert_allclose(e, expected, atol=1e-8)
    # No overshoot: each error keeps its sign while it decays.
    assert np.all(e * e0 >= -1e-12)


def test_gains_are_critically_damped() -> None:
    g = Gains(20.0)
    assert g.kp_per_s2 == 400.0 and g.kd_per_s == 40.0
    assert g.kd_per_s**2 == pytest.approx(4 * g.kp_per_s2)  # double root at -w_n
    with pytest.raises(ParameterError):
        Gains(0.0)


@pytest.mark.parametrize(("errors", "bound_deg"), [
    ({}, 0.05),  # perfect model: only the encoder's 0.045 deg quantisation is left
    ({"mass": 0.05, "com": 0.05, "inertia": 0.10}, 2.0),  # §4.3 errors; §6 reports 1-2 deg
])
def test_host_cycle_tracks_a_rigid_robot_from_quantised_encoders(
        plan: SingleSupportPlan, errors: dict[str, float], bound_deg: float) -> None:
    """The whole host cycle (counts -> observer -> eq. 3 -> tau) at 2 kHz with a
    zero-order hold, on the nominal rigid robot (joint torques applied exactly)."""
    host = HostController(plan, NOMINAL.with_errors(**errors), HostConfig())
    mech = Mechanics(NOMINAL)
    q, w, _ = (x[0] for x in plan.states(np.array([0.0])))
    worst = np.zeros(6)
    for k in range(len(host.trajectory)):
        _, stats = host.step(telemetry_from_angles(mech.joint_angles(q), seq=k))
        true_error = mech.joint_angles(q) - mech.joint_angles(host.trajectory.sample(k)[0])
        worst = np.maximum(worst, np.abs(true_error))
        Q = mech.generalized_forces(np.array(stats.tau_nm))
        qs, ws = _rk4(mech, lambda i, q, w: Q, q, w, 2)  # noqa: B023 - Q held this period
        q, w = qs[-1], ws[-1]
    assert np.max(np.degrees(worst)) < bound_deg
