"""A user's own controller: joint-space PD with feed-forward, at a fixed pm (the host port).

In virtual time against the emulated robot, and unchanged in real time over a
link against ``lucy-hil serve`` (or the robot)::

    lucy-hil run hil_tests/scenarios/paper_single_support.toml \\
        --controller hil_tests.examples.pd_controller:make
    lucy-hil serve --link serial://pty                    # prints the host URL
    lucy-hil run hil_tests/scenarios/paper_single_support.toml --link serial:///dev/pts/N \\
        --controller hil_tests.examples.pd_controller:make

Per period: the desired joint angles and rates from the trajectory (eq. 9), the
feed-forward torques of the host's model for the desired motion (eq. 2), a PD
on the measured angles (rates: a low-passed difference of the encoder angles),
then the delta-p unit (eqs. 4-7) at the scenario's pm per joint; the units add
their local PI (eq. 8) and bang-bang. No computed torque (eq. 3): the
comparison shows what the paper's feedback linearisation buys.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from host_pc.controller import Controller
from host_pc.cycle import JointSetpoint, Telemetry
from host_pc.port import HostContext

#: The PD's natural frequency (rad/s) and damping ratio: each joint's gains are these
#: times its inertia at the stand's pose (the diagonal of the joint-space mass matrix).
#: At 0.5 Hz the paper scenario passes its criteria (tracking within 1.1 deg, ZMP within
#: 1.3 cm); at 1 Hz the ZMP swings to -7 cm, at 2 Hz the stance knee lags 9 deg and the
#: robot tips: the valve delay and the units' local PI (eq. 8) leave a PD little room.
NATURAL_FREQUENCY_RAD_S = 2 * np.pi * 0.5
DAMPING_RATIO = 0.7
#: Cut-off of the low pass on the encoder angles' difference (the rate estimate), Hz.
RATE_CUTOFF_HZ = 40.0


class PdController(Controller):
    """tau = tau_ff(desired motion) + Kp (theta_des - theta) + Kd (omega_des - omega),
    the gains scaled by each joint's inertia (:data:`NATURAL_FREQUENCY_RAD_S`)."""

    def __init__(self, context: HostContext) -> None:
        super().__init__(context)
        dt = context.config.period_ns * 1e-9
        self._dt = dt
        self._alpha = dt / (dt + 1.0 / (2 * np.pi * RATE_CUTOFF_HZ))  # first-order low pass
        self._theta: np.ndarray | None = None
        self._omega = np.zeros(6)
        mech = self.mechanics
        b_inv = np.linalg.inv(mech.rel_matrix)  # joint angles = B q + offset (eq. 9)
        inertia = np.diag(b_inv.T @ mech.mass_matrix(self.trajectory.sample(0)[0]) @ b_inv)
        w = NATURAL_FREQUENCY_RAD_S
        self.kp_nm_per_rad = w * w * inertia
        self.kd_nm_s_per_rad = 2 * DAMPING_RATIO * w * inertia

    def control(self, telemetry: Telemetry | None, period: int) -> Sequence[JointSetpoint]:
        mech = self.mechanics
        q, w, wdot = self.trajectory.sample(period)
        theta_des, omega_des = mech.joint_angles(q), mech.joint_rates(w)
        tau_ff = mech.joint_torques(mech.inverse_dynamics(q, w, wdot))
        theta = self.measured_angles_rad()
        if theta is None:  # nothing heard yet: feed-forward on the plan
            theta = theta_des
            self._omega = omega_des.copy()
        elif self._theta is not None:
            raw = (theta - self._theta) / self._dt
            self._omega += self._alpha * (raw - self._omega)
        self._theta = theta.copy()
        tau = (tau_ff + self.kp_nm_per_rad * (theta_des - theta)
               + self.kd_nm_s_per_rad * (omega_des - self._omega))
        dp = self.delta_p.compute(theta, tau).dp_pa
        reset = self.reset_requested(telemetry)
        return [self.setpoint(k, theta_des[k], dp[k], reset[k]) for k in range(6)]


def make(context: HostContext) -> PdController:
    """The controller factory (``--controller hil_tests.examples.pd_controller:make``)."""
    return PdController(context)
