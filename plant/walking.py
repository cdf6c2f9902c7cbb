"""WalkingPlant: Lucy on the floor - floating base, two feet in contact, the same pneumatics.

The planar seven-link robot (Table 1; both feet with the foot geometry of
:class:`plant.params.BodyParams`) with a floating base (9 DOF,
:mod:`plant.floating`) and unilateral contact at each heel and toe against a
flat floor (:mod:`plant.ground`: Hunt-Crossley normal force, regularised
Coulomb friction), driven by the same twelve muscles, 72 valves with their
1 ms delay line and the same supply as :class:`plant.plant.LucyPlant` - which
it extends: valves, supply, faults, time and the joint pins are LucyPlant's;
the mechanism, the stand, the sensor pins and the fall check are its own.
Impacts, double support, rocking on heel or toe, slipping and falling emerge
from the model; nothing switches between phases. RK4 on LucyPlant's 50 us
grid (docs/model.md, "Walking plant", says why that step resolves the
contact).

Joint units drive physical legs: unit order ``left_ankle, left_knee,
left_hip, right_hip, right_knee, right_ankle`` (:data:`JOINT_NAMES`), each
with the unit's joint geometry (``PlantParams.joint_geometries()``: ankle,
knee, hip, hip, knee, ankle); the host maps stance and swing roles onto them.

World frame: X forward, Y up, the floor at y = 0; the stand puts the hip at
x = 0 unless told otherwise. A fall (a knee, the hip or the head below the
floor, or the upper body tilted past ``GroundParams.fall_body_angle_rad``) is
recorded at the step it happens (:attr:`WalkingPlant.fallen`); the model is
not meant to go on after one (only the feet touch the floor).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError
from plant.floating import CONTACT_POINTS, JOINT_NAMES, N_DOF, FloatingMechanics
from plant.ground import elastic_energy
from plant.inputs import KIND_WALKING
from plant.integrator import F_FROZEN, IX_M, IX_P, IX_W
from plant.joints import AntagonisticJoint, geometry_row
from plant.mechanics import Mechanics
from plant.muscle import muscle_vector
from plant.params import PlantParams
from plant.plant import LucyPlant, PlantOutputs
from plant.pneumatics import pneumatic_vector
from plant.walking_integrator import (
    FALL_NONE,
    FALL_WHAT,
    HOLD_BRACED,
    HOLD_FREE,
    HOLD_PINNED,
    N_CONTACTS,
    WALKING_STATE_SIZE,
    WP_FALL,
    WP_FLAGS,
    WP_FORCE,
    WP_HOLD,
    WX_BASE,
    WX_BASE_RATE,
    WX_DISSIPATED,
    WX_EXTERNAL,
    WX_SHEAR,
    contact_state_into,
    pack_walking_model,
    walking_evaluate_into,
)

FloatArray = NDArray[np.float64]

#: Configurations of the walking plant (``PlantPort.configuration``).
WALKING_CONFIGURATIONS: tuple[str, ...] = ("ground",)
#: What :meth:`WalkingPlant.put_on_stand` does: "floor" - the robot stands on the
#: floor, joints braced, until the release; "pinned" - it is held with its lowest
#: foot point just touching the floor, nothing moves, until the release (a drop).
STANDS: tuple[str, ...] = ("floor", "pinned")
_HOLDS = {None: HOLD_FREE, "braced": HOLD_BRACED, "pinned": HOLD_PINNED}
#: The walking plant's signals beyond plant.port.PLANT_SIGNALS (hil_tests.recorder):
#: the hip's world position, each foot's ground force (heel + toe), the fall flag.
WALKING_SIGNALS: tuple[str, ...] = ("hip_x_m", "hip_y_m", "fx_left_n", "fy_left_n",
                                    "fx_right_n", "fy_right_n", "fallen")
#: A standing pose (joint angles, deg, unit order): feet flat side by side, knees
#: bent 20 deg, upper body upright; the default of the constructor.
STANDING_POSE_DEG = (10.0, 20.0, -10.0, -10.0, 20.0, 10.0)
#: Points of the sole closer than this to the lowest one touch the floor first (m).
_SUPPORT_TOLERANCE_M = 1e-6


class WalkingPlant(LucyPlant):
    """Lucy on the floor: :class:`plant.port.PlantPort` member ``"walking"``.

    ``stand``: what :meth:`put_on_stand` does (:data:`STANDS`). The robot starts
    standing on the floor in ``joint_angles_rad`` (default
    :data:`STANDING_POSE_DEG`) at rest and free, muscles at ``gauge_pressures_pa``.
    """

    _rk4_kind = KIND_WALKING

    mechanics: FloatingMechanics  # type: ignore[assignment]  # the 9-DOF model

    def __init__(self, params: PlantParams | None = None, configuration: str = "ground",
                 joint_angles_rad: FloatArray | None = None,
                 gauge_pressures_pa: FloatArray | float = 2.0e5, *,
                 stand: str = "floor", muscles_attached: bool = True) -> None:
        if configuration not in WALKING_CONFIGURATIONS:
            raise ParameterError(f"unknown walking-plant configuration {configuration!r}; "
                                 f"valid: {', '.join(WALKING_CONFIGURATIONS)}")
        if stand not in STANDS:
            raise ParameterError(f"unknown stand {stand!r}; valid: {', '.join(STANDS)}")
        self.params = params or PlantParams.default()
        p = self.params
        self.mechanics = FloatingMechanics(p)
        self.configuration = configuration
        self.joint_names = JOINT_NAMES
        self.stand = stand
        self.joints = tuple(AntagonisticJoint(g, p.muscle) for g in p.joint_geometries())
        self._geom = np.array([geometry_row(g, p.muscle) for g in p.joint_geometries()])
        self._mv = muscle_vector(p.muscle)
        self._pv = pneumatic_vector(p.pneumatics, p.valves)
        mech = self.mechanics
        self._packed, self._packed_c = pack_walking_model(mech, p, self._geom, self._mv,
                                                          self._pv, muscles_attached)
        self._flags = self._packed[WP_FLAGS:WP_FLAGS + 2]
        self._rel_rows = [tuple((j, float(b)) for j, b in enumerate(row) if b != 0.0)
                          for row in mech.rel_matrix]
        self._rel_off = [0.0] * 6
        self._contacts = np.zeros((N_CONTACTS, 4))
        self.x = np.zeros(WALKING_STATE_SIZE)
        self._init_inputs()
        if joint_angles_rad is None:
            joint_angles_rad = np.radians(STANDING_POSE_DEG)
        self.reset(joint_angles_rad, gauge_pressures_pa)

    # --- placing the robot ------------------------------------------------------------------
    def place(self, joint_angles_rad: FloatArray,
              gauge_pressures_pa: FloatArray | float = 2.0e5,
              joint_rates_rad_s: FloatArray | None = None, *, hold: str | None = None,
              body_angle_rad: float | None = None, hip_x_m: float = 0.0,
              clearance_m: float | None = None,
              base_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Put the robot in a pose, pressures and rates; clear the fall record.

        * ``body_angle_rad``: the upper body's absolute angle; None puts the lower
          foot flat (both, when the pose has them level).
        * ``clearance_m``: None stands the robot on the floor in static equilibrium
          (the rigid pose sunk into the contacts so that they carry its weight; a
          ParameterError if its centre of mass is outside the support); a number
          puts the lowest heel or toe that high above the floor (m).
        * ``hold``: None (free), "braced" (joints locked, base free: it rests on
          the floor as a rigid body) or "pinned" (nothing moves) until :meth:`release`.
        * ``base_velocity``: hip (vx, vy) m/s and upper-body rate rad/s.
        Air masses follow from the gas law (eq. 15) at the supply temperature.
        """
        if hold not in _HOLDS:
            raise ParameterError(f"unknown hold {hold!r}; valid: braced, pinned or None")
        mech = self.mechanics
        joint = np.asarray(joint_angles_rad, float)
        if joint.shape != (6,):
            raise ParameterError(f"joint angles need shape (6,), got {joint.shape}")
        pressures = np.broadcast_to(np.asarray(gauge_pressures_pa, float), (12,)).copy()
        pn = self.params.pneumatics
        if np.any(pn.atmosphere_pa + pressures <= 0):
            raise ParameterError("absolute muscle pressure must be > 0")
        self._rebase()
        phi = mech.phi_from_joint_angles(joint)
        th_b = _flat_foot_body_angle(mech, phi) if body_angle_rad is None else body_angle_rad
        x = self.x
        x[:] = 0.0
        x[0:6] = phi
        if joint_rates_rad_s is not None:
            x[IX_W] = np.linalg.solve(mech.rel_matrix, np.asarray(joint_rates_rad_s, float))
        x[IX_P] = pressures
        volumes = self.muscle_volumes_m3()
        x[IX_M] = (pn.atmosphere_pa + pressures) * volumes / (
            pn.gas_constant_j_per_kg_k * pn.supply_temperature_k)
        self._packed[WP_FALL:WP_FALL + 2] = (FALL_NONE, 0.0)
        q = mech.q_from_phi(phi, np.array([hip_x_m, 0.0, th_b]))
        lowest = float(mech.contact_points(q)[:, 1].min())
        if clearance_m is None:
            x[WX_BASE:WX_BASE + 3] = self._stand_on_floor(phi, hip_x_m, -lowest, th_b)
        else:
            x[WX_BASE:WX_BASE + 3] = (hip_x_m, float(clearance_m) - lowest, th_b)
        x[WX_BASE_RATE:WX_BASE_RATE + 3] = base_velocity
        self._set_hold(_HOLDS[hold])

    def _stand_on_floor(self, phi: FloatArray, hip_x_m: float, y0_m: float,
                        th_b0: float) -> tuple[float, float, float]:
        """(x_H, y_H, th_b) of the rigid pose ``phi`` at rest on the floor: the contact
        forces carry the weight and have no moment about the centre of mass (Newton's
        method on hip height and body angle, starting from the lowest point touching)."""
        mech = self.mechanics
        weight = mech.total_mass_kg * mech.gravity_mps2
        q = mech.q_from_phi(phi, np.array([hip_x_m, y0_m, th_b0]))
        points = mech.contact_points(q)
        support = points[points[:, 1] < points[:, 1].min() + _SUPPORT_TOLERANCE_M, 0]
        com_x = float(mech.centre_of_mass(q)[0])
        if not support.min() <= com_x <= support.max():
            raise ParameterError(
                f"this pose cannot stand on the floor: its centre of mass (x = {com_x:.3f} m) "
                f"lies outside its support [{support.min():.3f}, {support.max():.3f}] m; "
                f"place it with a clearance (a drop) or change the pose")
        saved_x = self.x.copy()
        saved_hold = self._packed[WP_HOLD]
        self._packed[WP_HOLD] = HOLD_PINNED  # forces at rest
        k = self.params.ground.stiffness_n_per_m
        unknown = np.array([y0_m - weight / (k * len(support)), th_b0])

        def residual(u: FloatArray) -> FloatArray:
            self.x[WX_BASE:WX_BASE + 3] = (hip_x_m, u[0], u[1])
            fx, fy, cop = contact_state_into(self.x, self._packed, self._packed_c,
                                             self._contacts)
            com = mech.centre_of_mass(mech.q_from_phi(phi, np.array([hip_x_m, u[0], u[1]])))
            moment = 0.0 if not fy > 0 else fy * (cop - com[0]) + fx * com[1]
            return np.array([(fy - weight) / weight, moment / weight])

        try:
            for _ in range(50):
                r = residual(unknown)
                if np.abs(r).max() < 1e-12:
                    break
                J = np.empty((2, 2))
                for i, du in enumerate((1e-7, 1e-7)):
                    step = np.zeros(2)
                    step[i] = du
                    J[:, i] = (residual(unknown + step) - r) / du
                unknown = unknown - np.linalg.solve(J, r)
            else:
                raise ParameterError("the robot found no rest on the floor in this pose")
        finally:
            self.x[:] = saved_x
            self._packed[WP_HOLD] = saved_hold
        return hip_x_m, float(unknown[0]), float(unknown[1])

    def _set_hold(self, hold: int) -> None:
        self._rebase()
        self._packed[WP_HOLD] = float(hold)
        self._flags[F_FROZEN] = 0.0 if hold == HOLD_FREE else 1.0

    # --- the plant port: stand --------------------------------------------------------------
    def reset(self, joint_angles_rad: FloatArray | None = None,
              gauge_pressures_pa: FloatArray | float = 2.0e5,
              joint_rates_rad_s: FloatArray | None = None) -> None:
        """Stand the robot on the floor in this pose (:meth:`place`), free."""
        if joint_angles_rad is None:
            joint_angles_rad = np.radians(STANDING_POSE_DEG)
        self.place(joint_angles_rad, gauge_pressures_pa, joint_rates_rad_s)

    def stand_pose(self, q: FloatArray, w: FloatArray, wdot: FloatArray,
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For a sample of the host's walk (configuration ``"ground"``: the single-support
        coordinates of :mod:`plant.mechanics` with the left foot standing, eq. 9, both
        feet flat): the joint angles ``B q`` and rates ``B w`` in unit order, and the
        joint torques that hold the robot at rest on the stand (:attr:`stand`): "floor" -
        the statics (virtual work) of the braced pose against the floor's forces where it
        comes to rest (:meth:`place`), so that the muscles carry what the floor does not;
        "pinned" - the same (the robot is dropped from there: its muscles hold the
        pose it will land in).
        The accelerations ``wdot`` are not used: a stand holds the robot at rest (a
        walk starts standing, at rest)."""
        B = _GROUND_B
        angles = B @ np.asarray(q, float)
        rates = B @ np.asarray(w, float)
        saved_x, saved_packed, saved_clock = self.x.copy(), self._packed.copy(), \
            self._clock.copy()
        try:
            self.place(angles, hold="braced")
            tau, _ = self.mechanics.static_joint_torques(self.q, self.foot_forces())
        finally:
            self.x[:] = saved_x
            self._packed[:] = saved_packed
            self._clock[:] = saved_clock
        return angles, rates, tau

    def put_on_stand(self, joint_angles_rad: FloatArray, gauge_pressures_pa: FloatArray,
                     joint_rates_rad_s: FloatArray) -> None:
        """Hold the robot in this pose until :meth:`release` (:attr:`stand` says how):
        "floor" - standing on the floor, lower foot flat, joints braced, in static
        equilibrium; "pinned" - lowest heel or toe just touching, nothing moving.
        The joint rates take effect at the release."""
        if self.stand == "floor":
            self.place(joint_angles_rad, gauge_pressures_pa, joint_rates_rad_s, hold="braced")
        else:
            self.place(joint_angles_rad, gauge_pressures_pa, joint_rates_rad_s, hold="pinned",
                       clearance_m=0.0)

    def release(self) -> None:
        """The stand lets go: joints and base move from now on."""
        self._set_hold(HOLD_FREE)

    @property
    def held(self) -> bool:
        """Whether the stand holds the robot (braced or pinned)."""
        return self._packed[WP_HOLD] != HOLD_FREE

    # --- external force ---------------------------------------------------------------------
    def apply_force(self, force_x_n: float, force_y_n: float = 0.0,
                    height_m: float | None = None) -> None:
        """From now on, an external force (world frame, N) on the upper body at
        ``height_m`` above the hip along its axis (default: its centre of gravity),
        e.g. a push; ``apply_force(0)`` ends it. Its work is :meth:`external_work_j`."""
        if height_m is None:
            height_m = self.params.body.links[2].com_m
        self._rebase()  # the right-hand side changes now: a step ends here
        self._packed[WP_FORCE:WP_FORCE + 3] = (force_x_n, force_y_n, height_m)

    # --- outputs ----------------------------------------------------------------------------
    def derivatives(self) -> tuple[FloatArray, FloatArray]:
        """(dx/dt, joint torques in N m) at the current state and inputs."""
        out = np.zeros(WALKING_STATE_SIZE)
        tau = np.zeros(6)
        walking_evaluate_into(self.x, self._packed, self._packed_c, out, tau,
                              np.zeros((N_CONTACTS, 4)))
        return out, tau

    @property
    def q(self) -> FloatArray:
        """Generalized coordinates (:mod:`plant.floating`): hip x, y (m), upper-body
        angle and the six leg links' absolute angles (rad)."""
        x = self.x
        return self.mechanics.q_from_phi(x[0:6], x[WX_BASE:WX_BASE + 3])

    @property
    def w(self) -> FloatArray:
        """d q / dt (9): m/s and rad/s (zero while pinned; braced: the base only)."""
        x = self.x
        hold = self._packed[WP_HOLD]
        if hold == HOLD_PINNED:
            return np.zeros(N_DOF)
        legs = np.zeros(6) if hold == HOLD_BRACED else x[6:12]
        return self.mechanics.q_from_phi(legs, x[WX_BASE_RATE:WX_BASE_RATE + 3])

    def base_pose(self) -> tuple[float, float, float]:
        """(hip x m, hip y m, upper-body angle rad), world frame."""
        x = self.x
        return float(x[WX_BASE]), float(x[WX_BASE + 1]), float(x[WX_BASE + 2])

    def base_velocity(self) -> tuple[float, float, float]:
        """(hip vx m/s, hip vy m/s, upper-body rate rad/s)."""
        w = self.w
        return float(w[0]), float(w[1]), float(w[2])

    def foot_forces(self) -> FloatArray:
        """The floor's force on each heel and toe now, (4, 2): rows
        :data:`plant.floating.CONTACT_POINTS` (left heel, left toe, right heel, right
        toe), columns (F_x, F_y) in N, world frame (F_y >= 0; zero without contact)."""
        contact_state_into(self.x, self._packed, self._packed_c, self._contacts)
        return self._contacts[:, 0:2].copy()

    def contact_points_m(self) -> FloatArray:
        """World XY (m) of the heels and toes now, (4, 2), rows as :meth:`foot_forces`."""
        return self.mechanics.contact_points(self.q)

    def sensor_pins(self) -> tuple[float, float, float, float]:
        """The sensor unit's pins now: total ground force (F_x, F_y) in N, the centre of
        pressure x (m, world frame; nan without contact) and the upper-body angle (rad)."""
        fx, fy, cop = contact_state_into(self.x, self._packed, self._packed_c, self._contacts)
        return fx, fy, cop, float(self.x[WX_BASE + 2])

    def sensor_values(self) -> tuple[float, float, float, float]:
        """:meth:`sensor_pins` (LucyPlant's name)."""
        return self.sensor_pins()

    def sensor_body_angle(self) -> float:
        """Absolute upper-body angle th_b, rad."""
        return float(self.x[WX_BASE + 2])

    def outputs(self) -> PlantOutputs:
        """Sensor values and bench figures now (one evaluation of the right-hand side)."""
        _, tau = self.derivatives()
        fx, fy, cop, body = self.sensor_pins()
        mech = self.mechanics
        return PlantOutputs(self.t_ns, mech.joint_angles(self.x[0:6]),
                            mech.joint_rates(self.x[6:12]), self.x[IX_P].copy(), tau,
                            (fx, fy), cop, body, self.air_drawn_kg)

    def signals(self) -> dict[str, Any]:
        """The recorder's plant signals now (:data:`plant.port.PLANT_SIGNALS`, and
        :data:`WALKING_SIGNALS`); zmp_x_m is the centre of pressure of the contact forces
        (world x, nan without contact)."""
        mech = self.mechanics
        _, tau = self.derivatives()
        _, _, cop, body = self.sensor_pins()
        f = self._contacts  # sensor_pins evaluated the contacts now
        x = self.x
        return {"q_rad": mech.joint_angles(x[0:6]), "qd_rad_s": mech.joint_rates(x[6:12]),
                "tau_nm": tau, "p_pa": x[IX_P].copy(),
                "valves": (self._n_in - self._n_out).astype(np.int64),
                "zmp_x_m": cop, "body_angle_rad": body, "air_drawn_kg": self.air_drawn_kg,
                "air_drawn_joint_kg": self.air_drawn_joints_kg(),
                "hip_x_m": float(x[WX_BASE]), "hip_y_m": float(x[WX_BASE + 1]),
                "fx_left_n": float(f[0, 0] + f[1, 0]), "fy_left_n": float(f[0, 1] + f[1, 1]),
                "fx_right_n": float(f[2, 0] + f[3, 0]), "fy_right_n": float(f[2, 1] + f[3, 1]),
                "fallen": 0.0 if self._packed[WP_FALL] == FALL_NONE else 1.0}

    # --- fall -------------------------------------------------------------------------------
    @property
    def fall_time_ns(self) -> int | None:
        """When the robot fell (virtual ns, end of the RK4 step), None if it has not."""
        if self._packed[WP_FALL] == FALL_NONE:
            return None
        return int(self._packed[WP_FALL + 1])

    @property
    def fallen(self) -> str | None:
        """What made the robot fall, with when (None while it has not): a knee, the hip
        or the head touched the floor, or the upper body tilted past the limit."""
        code = int(self._packed[WP_FALL])
        if code == FALL_NONE:
            return None
        t_ns = self.fall_time_ns
        assert t_ns is not None
        limit = math.degrees(self.params.ground.fall_body_angle_rad)
        what = FALL_WHAT[code] + (f" of {limit:g} deg" if "limit" in FALL_WHAT[code] else "")
        return f"{what} at t = {t_ns * 1e-9:.4f} s"

    # --- energy -----------------------------------------------------------------------------
    def mechanical_energy_j(self) -> float:
        """Kinetic + gravitational potential energy of the robot (J, zero at the floor)."""
        q, w = self.q, self.w
        return self.mechanics.kinetic_energy(q, w) + self.mechanics.potential_energy(q)

    def elastic_energy_j(self) -> float:
        """Energy stored in the contacts' normal and tangential springs (J)."""
        g = self.params.ground
        shear = self.x[WX_SHEAR:WX_SHEAR + N_CONTACTS]
        depth = -self.contact_points_m()[:, 1]
        return float(sum(elastic_energy(d, z, g.stiffness_n_per_m,
                                        g.tangential_stiffness_n_per_m)
                         for d, z in zip(depth, shear, strict=True)))

    def pneumatic_energy_j(self) -> float:
        """sum over muscles of P V / (n - 1) + P_atm V (J): the energy the closed
        chambers give the mechanism as they expand (eq. 12 without flow:
        d/dt = -p_gauge dV/dt)."""
        pn = self.params.pneumatics
        p_abs = pn.atmosphere_pa + self.x[IX_P]
        volumes = self.muscle_volumes_m3()
        return float((p_abs * volumes / (pn.polytropic_n - 1.0)
                      + pn.atmosphere_pa * volumes).sum())

    @property
    def dissipated_energy_j(self) -> float:
        """Energy the floor has taken out of the robot since :meth:`place` (J)."""
        return float(self.x[WX_DISSIPATED])

    @property
    def external_work_j(self) -> float:
        """Work done on the robot by :meth:`apply_force` since :meth:`place` (J)."""
        return float(self.x[WX_EXTERNAL])


#: Joint angles (unit order) of the ground configuration's coordinates, ``joint = B q``:
#: the single-support matrix of plant.mechanics with the left foot standing flat.
_GROUND_B = Mechanics(PlantParams.default(), "single_support").rel_matrix.copy()


def _flat_foot_body_angle(mech: FloatingMechanics, phi: FloatArray) -> float:
    """The upper-body angle that puts the lower foot flat on a floor below it.

    Either foot flat gives a candidate (th_b = -phi_foot); the one whose other foot
    does not reach below the flat sole wins (both agree when the feet are level).
    """
    best = None
    for foot in (2, 5):  # phi indices of the left and right foot
        th_b = -float(phi[foot])
        points = mech.contact_points(mech.q_from_phi(phi, np.array([0.0, 0.0, th_b])))
        own = slice(0, 2) if foot == 2 else slice(2, 4)
        other = slice(2, 4) if foot == 2 else slice(0, 2)
        reach = float(points[other, 1].min() - points[own, 1].min())
        if best is None or reach > best[0]:
            best = (reach, th_b)
    assert best is not None
    return best[1]


__all__ = ["CONTACT_POINTS", "JOINT_NAMES", "STANDING_POSE_DEG", "STANDS", "WalkingPlant"]
