"""The host's start-up over a link: configure, clear the resets, wait until every unit runs.

Before its first trajectory period the host must bring the robot's units
from power-up (ST_RESET, or already in their safe state because nobody sent
setpoints for 10 ms) to running pressure control, without ever leaving them
10 ms without a fresh setpoint:

1. CONFIG: gains, bang-bang levels, safe timeout and each encoder's homing
   offset (built by the caller: the offsets come from the stand's known pose);
2. every period, :func:`hold_setpoints`: hold the initial pose's muscle
   pressures (delta-p at the initial torques, eqs. 4-7) with SPF_RESET_FAULTS,
   the sensor unit's reset cleared too;
3. until two replies in a row show every joint unit ENABLED, neither reset
   nor safe, no latched fault, its encoder reading the stand's angle within
   a tolerance and both muscles within :data:`PRESSURE_SETTLED_MBAR` of the
   pressures it holds, and the sensor unit out of reset
   (:func:`startup_problems` says what is still wrong). The pressure check
   is a safeguard: a robot that waited in its safe state (valves closed) holds
   whatever air it had, and the trajectory must not start while its muscles
   still fill towards the host's pressures. (The emulated robot starts within
   about 25 mbar of them: over the pty the start-up takes 3 exchanges, 2 ms.)

A unit takes a DPRAM block only when its sequence word differs from the last
one it took, and a new host session numbers its requests from the start again:
after an earlier session the CONFIG can carry the number the unit already
has and be ignored. A unit that runs but reads the wrong angle is therefore
sent the CONFIG again (a new number), up to :data:`CONFIG_SENDS` times in all.

:func:`start_up` does this over any :class:`bus.link.Link` paced by the wall
clock and raises :class:`lucy_hil.errors.LinkError` naming every unit that
did not come up and why. The in-process testbench runs the same two messages
on its virtual clock (``hil_tests.testbench``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bus import messages, regmap
from bus.link import Link
from host_pc.state import counts_to_rad
from lucy_hil.errors import LinkError, WallTimeoutError

if TYPE_CHECKING:
    from host_pc.delta_p import DeltaPUnit
    from host_pc.port import HostPort
    from host_pc.trajectory import TabulatedTrajectory
    from plant.mechanics import Mechanics

#: How long the whole start-up may take, s (the units answer within two periods; filling
#: a muscle by 1 bar takes tens of ms).
STARTUP_TIMEOUT_S = 1.0
#: A muscle's pressure has settled when within this of the unit's p_des, mbar (the
#: bang-bang's outer level is 25 mbar, firmware_py).
PRESSURE_SETTLED_MBAR = 50
#: Wait for one reply, s.
REPLY_TIMEOUT_S = 0.05
#: Consecutive replies with every unit up before the start-up is done.
READY_REPLIES = 2
#: How often the CONFIG may be sent (module docstring).
CONFIG_SENDS = 3
#: An encoder reading further than this from the stand's angle is a homing error, rad.
HOMING_TOLERANCE_RAD = float(np.radians(2.0))

_FAULT_NAMES = ((regmap.ST_SENSOR_FAULT_1, "pressure sensor 1 fault"),
                (regmap.ST_SENSOR_FAULT_2, "pressure sensor 2 fault"),
                (regmap.ST_ENCODER_FAULT, "encoder fault"),
                (regmap.ST_CONFIG_BAD, "configuration rejected"))


def stand_setpoints(trajectory: TabulatedTrajectory, mechanics: Mechanics,
                    delta_p: DeltaPUnit) -> messages.Setpoints:
    """Setpoints holding the trajectory's initial pose, clearing every unit's reset.

    theta_des is the initial joint angle, p1/2 from the delta-p unit (eq. 7) at the
    initial torques of ``mechanics`` (the host's model; eq. 3 with the initial
    accelerations), pm per joint; flags ENABLE | PI_ENABLE | RESET_FAULTS, and
    RESET_FAULTS for the sensor unit.
    """
    q0, w0, wd0 = trajectory.sample(0)
    angles = mechanics.joint_angles(q0)
    tau = mechanics.joint_torques(mechanics.inverse_dynamics(q0, w0, wd0))
    out = delta_p.compute(angles, tau)
    flags = regmap.SPF_ENABLE | regmap.SPF_PI_ENABLE | regmap.SPF_RESET_FAULTS
    counts = np.rint(angles / regmap.RAD_PER_COUNT).astype(int)
    return messages.Setpoints(tuple(
        messages.JointSetpoint(flags, int(counts[i]),
                               int(round(delta_p.pm_pa[i] / regmap.PA_PER_MBAR)),
                               int(round(out.dp_pa[i] / regmap.PA_PER_MBAR)))
        for i in range(regmap.N_JOINT_UNITS)),
        messages.SensorSetpoint(regmap.SPF_RESET_FAULTS))


def hold_setpoints(host: HostPort) -> messages.Setpoints:
    """The start-up setpoints of ``host`` (:meth:`host_pc.port.HostPort.hold_setpoints`)."""
    return host.hold_setpoints()


def _unhomed(telemetry: messages.Telemetry, angles0_rad: np.ndarray,
             tolerance_rad: float) -> list[int]:
    """Units out of reset whose encoder does not read the stand's angle."""
    angles = counts_to_rad([j.angle for j in telemetry.joints])
    return [i for i, j in enumerate(telemetry.joints)
            if not j.status & regmap.ST_RESET and abs(angles[i] - angles0_rad[i]) > tolerance_rad]


def startup_problems(telemetry: messages.Telemetry, angles0_rad: np.ndarray,
                     names: tuple[str, ...],
                     tolerance_rad: float = HOMING_TOLERANCE_RAD) -> list[str]:
    """What still keeps each unit from running (empty: all are up)."""
    problems: list[str] = []
    angles = counts_to_rad([j.angle for j in telemetry.joints])
    unhomed = _unhomed(telemetry, angles0_rad, tolerance_rad)
    for i, j in enumerate(telemetry.joints):
        st = j.status
        what = []
        if st & regmap.ST_RESET:
            what.append("reset not cleared")
        if st & regmap.ST_SAFE:
            what.append("in its safe state")
        if not st & regmap.ST_ENABLED:
            what.append("pressure control not enabled")
        what += [text for bit, text in _FAULT_NAMES if st & bit]
        for m, (p, p_des) in enumerate(((j.p1_mbar, j.p1_des_mbar),
                                        (j.p2_mbar, j.p2_des_mbar)), 1):
            if st & regmap.ST_ENABLED and abs(p - p_des) > PRESSURE_SETTLED_MBAR:
                what.append(f"muscle {m} at {p / 1e3:.3f} bar gauge, holding "
                            f"{p_des / 1e3:.3f} bar")
        if i in unhomed:
            what.append(f"encoder reads {np.degrees(angles[i]):.2f} deg at the stand's "
                        f"{np.degrees(angles0_rad[i]):.2f} deg (homing offset wrong?)")
        if what:
            problems.append(f"{names[i]}: " + ", ".join(what) + f" (status 0x{st:04x})")
    if telemetry.sensor.status & regmap.ST_RESET:
        problems.append(f"sensor: reset not cleared (status 0x{telemetry.sensor.status:04x})")
    return problems


@dataclass(frozen=True)
class StartupReport:
    """What :func:`start_up` saw."""

    #: The last reply, every unit up: the telemetry in force at period 0.
    reply: messages.Frame
    #: Setpoint exchanges it took.
    exchanges: int
    wall_ns: int
    #: CONFIG messages sent (more than one: a unit ignored the first, module docstring).
    config_sends: int = 1

    @property
    def telemetry(self) -> messages.Telemetry:
        assert isinstance(self.reply.msg, messages.Telemetry)
        return self.reply.msg


def start_up(link: Link, host: HostPort, config: messages.Config, *,
             stand_angles_rad: np.ndarray, joint_names: Sequence[str], period_ns: int,
             timeout_s: float = STARTUP_TIMEOUT_S,
             reply_timeout_s: float = REPLY_TIMEOUT_S,
             tolerance_rad: float = HOMING_TOLERANCE_RAD,
             clock_ns: Callable[[], int] = time.monotonic_ns,
             sleep_s: Callable[[float], None] = time.sleep) -> StartupReport:
    """Configure the units and bring them up (module docstring): the host is told
    the CONFIG (:meth:`HostPort.configure`, for re-homing) and holds the stand's pose
    (:meth:`HostPort.hold_setpoints`, angles ``stand_angles_rad`` of the joints
    ``joint_names``) once every ``period_ns`` until every unit runs.

    Raises :class:`LinkError` when a reply does not come within
    ``reply_timeout_s`` or the units are not all up within ``timeout_s``.
    """
    period = period_ns
    host.configure(config)
    names = tuple(joint_names)
    angles0 = np.asarray(stand_angles_rad, float)
    hold = host.hold_setpoints()
    t0 = clock_ns()
    deadline = t0 + int(timeout_s * 1e9)

    def exchange(msg: messages.Setpoints | messages.Config, what: str) -> messages.Frame:
        try:
            frame = link.exchange(msg, reply_timeout_s)
        except WallTimeoutError:
            raise LinkError(f"{link.url}: start-up: no reply to the {what} within "
                            f"{reply_timeout_s * 1e3:g} ms") from None
        if not isinstance(frame.msg, messages.Telemetry):
            raise LinkError(f"{link.url}: start-up: {what} answered by "
                            f"{type(frame.msg).__name__}, not TELEMETRY")
        return frame

    exchange(config, "configuration")
    config_sends = 1
    ready = exchanges = 0
    t_next = clock_ns()
    while True:
        reply = exchange(hold, "start-up setpoints")
        exchanges += 1
        telemetry: messages.Telemetry = reply.msg  # type: ignore[assignment]
        problems = startup_problems(telemetry, angles0, names, tolerance_rad)
        ready = 0 if problems else ready + 1
        if ready >= READY_REPLIES:
            return StartupReport(reply, exchanges, clock_ns() - t0, config_sends)
        if config_sends < CONFIG_SENDS and _unhomed(telemetry, angles0, tolerance_rad):
            exchange(config, "configuration")  # under a new sequence number
            config_sends += 1
        if clock_ns() > deadline:
            raise LinkError(f"{link.url}: the units did not come up within "
                            f"{timeout_s * 1e3:g} ms of start-up: " + "; ".join(problems))
        t_next += period
        wait = t_next - clock_ns()
        if wait > 0:
            sleep_s(wait * 1e-9)
