"""A base class for users' own controllers (the host port of :mod:`host_pc.port`)."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from bus import messages, regmap
from host_pc.cycle import LATCHED_FAULTS, CycleStats, HostStats, JointSetpoint, Telemetry
from host_pc.delta_p import DeltaPUnit
from host_pc.port import HostContext
from host_pc.startup import stand_setpoints
from host_pc.state import counts_to_rad, rad_to_counts
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.mechanics import Mechanics


class Controller(ABC):
    """Base of a user's controller: everything of :class:`HostPort` but the control law.

    Write :meth:`control`; the base keeps the statistics (stale telemetry by the
    units' ISR ticks, periods without telemetry, compute time), the measured
    angles, the start-up's hold setpoints (delta-p at the stand's pose) and the
    units' reset requests (:meth:`reset_requested`). Attributes for the law:
    :attr:`trajectory`, :attr:`mechanics` (the host's model, eqs. 1-2),
    :attr:`delta_p` (eqs. 4-7 at the configured pm), :attr:`config`.
    """

    def __init__(self, context: HostContext) -> None:
        self.context = context
        self.trajectory = context.trajectory
        self.config = context.config
        self.mechanics = Mechanics(context.estimated, self.trajectory.configuration)  # type: ignore[arg-type]
        self.delta_p = DeltaPUnit(lucy_joints(context.estimated), context.config.pm_pa,
                                  context.estimated.muscle.max_gauge_pa)
        self.stats = HostStats()
        self.unit_configs: list[messages.JointConfig] | None = None
        self._angles: NDArray[np.float64] | None = None
        self._last_tick: list[int | None] = [None] * regmap.N_JOINT_UNITS

    @abstractmethod
    def control(self, telemetry: Telemetry | None, period: int) -> Sequence[JointSetpoint]:
        """The six setpoints of ``period`` from the newest telemetry (None: none came)."""

    # --- the port ------------------------------------------------------------------------
    def configure(self, config: messages.Config) -> None:
        self.unit_configs = list(config.units)

    def hold_setpoints(self) -> messages.Setpoints:
        return stand_setpoints(self.trajectory, self.mechanics, self.delta_p)

    def pending_config(self) -> messages.Config | None:
        return None

    def measured_angles_rad(self) -> NDArray[np.float64] | None:
        return self._angles

    def step(self, telemetry: Telemetry | None, period: int,
             ) -> tuple[Sequence[JointSetpoint], CycleStats | None]:
        t0 = time.perf_counter_ns()
        s = self.stats
        if telemetry is None:
            s.periods_without_telemetry += 1
        else:
            self._angles = counts_to_rad([j.angle_counts for j in telemetry.joints])
            for i, j in enumerate(telemetry.joints):
                if self._last_tick[i] == j.seq:
                    s.stale_counts[i] += 1
                self._last_tick[i] = j.seq
                s.status_seen[i] |= j.status
        setpoints = list(self.control(telemetry, period))
        if len(setpoints) != regmap.N_JOINT_UNITS:
            raise ParameterError(f"{type(self).__name__}.control returned {len(setpoints)} "
                                 f"setpoints, expected {regmap.N_JOINT_UNITS}")
        dt = time.perf_counter_ns() - t0
        s.cycles += 1
        s.compute_ns_total += dt
        s.compute_ns_max = max(s.compute_ns_max, dt)
        return setpoints, None

    # --- helpers for control laws ------------------------------------------------------------
    @staticmethod
    def reset_requested(telemetry: Telemetry | None) -> list[bool]:
        """Per joint unit, whether to ask it to clear its reset or safe state this period
        (SPF_RESET_FAULTS): after a reset, or safe for stale setpoints without a latched
        sensor/encoder fault (those need a person)."""
        if telemetry is None:
            return [False] * regmap.N_JOINT_UNITS
        return [bool(j.status & regmap.ST_RESET)
                or (bool(j.status & regmap.ST_SAFE) and not j.status & LATCHED_FAULTS)
                for j in telemetry.joints]

    def setpoint(self, joint: int, theta_des_rad: float, dp_pa: float,
                 reset: bool = False) -> JointSetpoint:
        """Joint unit ``joint``'s setpoint block: desired angle, delta-p at the configured
        pm, flags ENABLE | PI_ENABLE (if configured) | RESET_FAULTS (``reset``)."""
        flags = regmap.SPF_ENABLE | (regmap.SPF_PI_ENABLE if self.config.pi_enable else 0)
        if reset:
            flags |= regmap.SPF_RESET_FAULTS
        pm_mbar = int(round(self.delta_p.pm_pa[joint] / regmap.PA_PER_MBAR))
        return JointSetpoint(flags, int(rad_to_counts(np.array([theta_des_rad]))[0]), pm_mbar,
                             int(round(dp_pa / regmap.PA_PER_MBAR)))
