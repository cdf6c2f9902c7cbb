"""Every number of Lucy's physics, as frozen dataclasses: one home per number.

Sources are ../shared/reference/lucy-parameters.md (``paper`` = Verrelst et al.,
Mechatronics 15 (2005), Table 1 and §4). Values that no public source gives
are marked *substitute* in their docstring; a scenario may override any of
them with :func:`dataclasses.replace`. SI units inside; pressures say whether
they are gauge or absolute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from lucy_hil.errors import ParameterError

#: ISO 6358 / ISO 8778 reference temperature of the "Std.l" unit, K.
ISO_T_REF_K = 293.15
#: Pa per bar.
PA_PER_BAR = 1.0e5


@dataclass(frozen=True)
class LinkParams:
    """One rigid link of Table 1.

    ``com_m`` is the distance J_iG_i from the link's joint J_i (the joint named
    with the same index in Fig. 7) to its centre of gravity G_i.
    """

    length_m: float
    com_m: float
    mass_kg: float
    inertia_kgm2: float  # about G_i, out of the sagittal plane


#: Paper Table 1, links 1..6 (stance lower leg, stance upper leg, upper body,
#: swing upper leg, swing lower leg, swing foot).
TABLE1_LINKS: tuple[LinkParams, ...] = (
    LinkParams(0.45, 0.260, 3.61, 0.060),
    LinkParams(0.45, 0.261, 3.69, 0.062),
    LinkParams(0.45, 0.2, 18.0, 0.6),
    LinkParams(0.45, 0.262, 3.66, 0.06),
    LinkParams(0.45, 0.258, 3.53, 0.058),
    LinkParams(0.3, 0.056, 1.13, 0.005),
)


@dataclass(frozen=True)
class BodyParams:
    """The mechanism: Table 1 links, the feet and gravity (paper §4.1)."""

    links: tuple[LinkParams, ...] = TABLE1_LINKS
    gravity_mps2: float = 9.81
    #: Foot length ankle -> toe and ankle -> heel (paper §5: 20 cm and 10 cm).
    foot_toe_m: float = 0.20
    foot_heel_m: float = 0.10
    #: *substitute*: height of the ankle axis above the sole, m.
    ankle_height_m: float = 0.05
    #: *substitute*: direction of J6->G6 measured from the foot's upward normal,
    #: positive toward the toe: G6 lies 0.05 m forward of and 0.025 m below the
    #: ankle (|J6G6| = 0.056 m from Table 1).
    foot_com_angle_rad: float = math.atan2(0.05, -0.025)
    #: Suspended configuration (§6): the upper body's fixed absolute angle, rad.
    suspended_body_angle_rad: float = 0.0

    def __post_init__(self) -> None:
        if len(self.links) != 6:
            raise ParameterError(f"BodyParams.links needs 6 links (Table 1), got {len(self.links)}")
        for i, link in enumerate(self.links, start=1):
            if min(link.length_m, link.mass_kg, link.inertia_kgm2) <= 0 or link.com_m < 0:
                raise ParameterError(f"link {i}: length, mass and inertia must be > 0, got {link}")


@dataclass(frozen=True)
class MuscleParams:
    """Pleated pneumatic artificial muscle (paper eq. 1, §2).

    Force F = p * l^2 * f(eps), f(eps) = a/eps + b + c*eps (*substitute* fit,
    valid 0.05 <= eps <= 0.42); volume V(eps) = V5 + l^3 * integral of f from
    0.05, so that F = p * dV/dx with x = eps * l (energy-consistent).
    """

    length_m: float = 0.110
    radius_m: float = 0.016
    f_a: float = 0.0621
    f_b: float = 0.1726
    f_c: float = -0.763
    #: *substitute*: volume at 5 % contraction, m^3 (gives V(35 %) ~ 400 ml).
    volume_at_5pct_m3: float = 230e-6
    #: Reference contraction of the volume formula.
    eps_ref: float = 0.05
    #: Below this contraction f is continued linearly (C1) so that the model
    #: stays finite far outside the working range (5..35 %).
    eps_linear_below: float = 0.02
    #: Force hysteresis band (paper §3.3: "up to 5 %"); the force is scaled by
    #: 1 -/+ band/2 while contracting / extending. Off unless enabled.
    hysteresis_band: float = 0.05
    hysteresis_enabled: bool = False
    #: Contraction rate (1/s) over which the hysteresis sign is smoothed (tanh).
    hysteresis_rate_scale_per_s: float = 0.05
    #: Working limits (paper §2).
    max_gauge_pa: float = 3.5 * PA_PER_BAR
    eps_min: float = 0.05
    eps_max: float = 0.35

    @property
    def eps_zero_force(self) -> float:
        """Contraction where f(eps) = 0 (~0.42): no force beyond it."""
        a, b, c = self.f_a, self.f_b, self.f_c
        return (-b - math.sqrt(b * b - 4 * a * c)) / (2 * c)


@dataclass(frozen=True)
class JointGeometry:
    """Lever / pull-rod geometry of one antagonistic joint (*substitute*).

    Each muscle runs in a straight line (muscle plus pull rod, of fixed length
    ``rod_m``) from an anchor at ``anchor_m`` from the joint axis to a lever
    pin at ``lever_m``; ``phi0_rad`` is the angle anchor-axis-pin at the joint
    angle where that muscle is longest. Muscle 1 shortens as the joint angle
    grows (it makes positive joint torque), muscle 2 is its mirror image over
    the range. ``rod_m`` is fixed by ``eps_at_end`` = contraction of a muscle
    at the far end of the range. Designed by scripts/design_joint_geometry.py
    to keep both muscles within 5..35 % contraction (docs/model.md).
    """

    name: str
    theta_min_rad: float
    theta_max_rad: float
    anchor_m: float
    lever_m: float
    phi0_rad: float
    eps_at_end: float
    #: Which muscle (0 = muscle 1, 1 = muscle 2) sits at the front of the leg.
    front_muscle: int

    def __post_init__(self) -> None:
        if not self.theta_min_rad < self.theta_max_rad:
            raise ParameterError(f"joint {self.name}: theta_min must be < theta_max")
        if self.front_muscle not in (0, 1):
            raise ParameterError(f"joint {self.name}: front_muscle must be 0 or 1")

    def span_distance_m(self, phi_rad: float) -> float:
        """Anchor-to-pin distance s at lever angle ``phi_rad`` (law of cosines)."""
        d, r = self.anchor_m, self.lever_m
        return math.sqrt(d * d + r * r - 2.0 * d * r * math.cos(phi_rad))

    def rod_m(self, muscle_length_m: float) -> float:
        """Pull-rod length that puts a muscle at ``eps_at_end`` at the far end."""
        span = self.theta_max_rad - self.theta_min_rad
        longest = self.span_distance_m(self.phi0_rad - span)
        return longest - (1.0 - self.eps_at_end) * muscle_length_m


_DEG = math.pi / 180.0
# Joint ranges (paper §2) and which muscle is in front. Ankle: positive =
# dorsiflexion, muscle 1 in front. Knee: positive torque flexes, muscle 1 is the
# rear (flexor) muscle, muscle 2 the front (extensor). Hip: positive = thigh
# backward (extension), muscle 1 the rear muscle.

#: ``fig4_line`` set (the first substitute): each muscle's torque at 3 bar on a
#: line from 70 N m (longest) to 25 N m (most contracted), the shape of Fig. 4.
ANKLE_FIG4_LINE = JointGeometry("ankle", -30 * _DEG, 30 * _DEG, 0.1967, 0.0399, 154.7 * _DEG,
                                0.3243, 0)
KNEE_FIG4_LINE = JointGeometry("knee", 15 * _DEG, 65 * _DEG, 0.1500, 0.0368, 147.0 * _DEG,
                               0.2709, 1)
HIP_FIG4_LINE = JointGeometry("hip", -35 * _DEG, 15 * _DEG, 0.1977, 0.0362, 148.2 * _DEG,
                              0.2711, 1)

#: ``gait_band`` set (the default, *substitute*): the band each joint's muscles
#: give at the gait's pm (eqs. 4-7) holds the §5 single-support gait at 2 bar and
#: the §6 hanging gait with the §5 step at 2.5 bar with the planner's margin to
#: spare, both muscles within 5..35 % (scripts/design_joint_geometry.py, docs/model.md).
ANKLE = JointGeometry("ankle", -30 * _DEG, 30 * _DEG, 0.0891, 0.0283, 149.7 * _DEG, 0.2423, 0)
KNEE = JointGeometry("knee", 15 * _DEG, 65 * _DEG, 0.0616, 0.0616, 154.5 * _DEG, 0.2574, 1)
HIP = JointGeometry("hip", -35 * _DEG, 15 * _DEG, 0.0587, 0.0587, 153.9 * _DEG, 0.2500, 1)

#: The named joint-geometry sets (ankle, knee, hip), so that a result obtained with
#: an earlier substitute can be reproduced (``PlantParams.with_joint_geometry``, the
#: scenario's ``[plant] joint_geometry``).
JOINT_GEOMETRY_SETS: dict[str, tuple[JointGeometry, JointGeometry, JointGeometry]] = {
    "gait_band": (ANKLE, KNEE, HIP),
    "fig4_line": (ANKLE_FIG4_LINE, KNEE_FIG4_LINE, HIP_FIG4_LINE),
}
DEFAULT_JOINT_GEOMETRY = "gait_band"


@dataclass(frozen=True)
class PneumaticParams:
    """Chamber thermodynamics and supply (paper §4.2, eqs. 12-16)."""

    gas_constant_j_per_kg_k: float = 287.0
    #: *substitute* polytropic exponent n of eq. 12.
    polytropic_n: float = 1.2
    #: *substitute* supply air temperature (also the atmosphere's), K.
    supply_temperature_k: float = 293.15
    #: *substitute* atmospheric pressure, Pa absolute.
    atmosphere_pa: float = 101_325.0
    #: *substitute* supply pressure, Pa gauge (inlets see 3-6 bar).
    supply_gauge_pa: float = 6.0 * PA_PER_BAR


@dataclass(frozen=True)
class ValveParams:
    """Matrix 821 2/2 NC valves and their ISO 6358 flow (paper eqs. 13-14)."""

    #: Sonic conductance C: 22 Std.l/(min bar) = 3.667e-9 m^3/(s Pa).
    conductance_m3_per_s_pa: float = 22e-3 / 60.0 / PA_PER_BAR
    #: Critical pressure ratio b.
    critical_ratio: float = 0.16
    #: Air density at ISO 8778 reference conditions, kg/m^3.
    rho0_kg_per_m3: float = 1.185
    #: Above this downstream/upstream ratio the flow is continued linearly to
    #: zero at ratio 1 (laminar end; eq. 13 has an infinite slope there).
    laminar_ratio: float = 0.999
    #: Command-to-flow delay of every valve (paper §4.3: 1 ms), ns.
    delay_ns: int = 1_000_000
    inlets_per_muscle: int = 2
    outlets_per_muscle: int = 4


@dataclass(frozen=True)
class IntegratorParams:
    """Fixed-step RK4 (paper §4.3)."""

    step_ns: int = 50_000


@dataclass(frozen=True)
class GroundParams:
    """The walking plant's floor (:mod:`plant.walking`): contact, friction, fall limit.

    Each foot touches the floor (flat, at height 0) at its heel and its toe, the
    two ends of the sole (``BodyParams.foot_heel_m`` behind and
    ``BodyParams.foot_toe_m`` ahead of the ankle, ``ankle_height_m`` below it).
    All values are *substitutes* (no public source gives Lucy's sole or floor);
    docs/model.md, "Walking plant", gives the reasoning and the RK4 stability
    figures that bound them.

    Normal force per point (Hunt-Crossley with exponent 1), penetration d > 0:
    F_n = max(0, k d (1 + c dd/dt)). Friction: Coulomb (mu), the stick state
    regularised by the sole's tangential spring k_t and damper c_t in series with
    the Coulomb slider (:mod:`plant.ground`).
    """

    #: k: normal stiffness of one contact point (heel or toe), N/m.
    stiffness_n_per_m: float = 5.0e5
    #: c: Hunt-Crossley dissipation, s/m.
    dissipation_s_per_m: float = 5.0
    #: mu: Coulomb friction coefficient (rubber sole on a hard floor).
    friction_coefficient: float = 0.8
    #: k_t: tangential (shear) stiffness of the sole at one contact point, N/m.
    tangential_stiffness_n_per_m: float = 1.0e5
    #: c_t: tangential damping of the sole at one contact point, N s/m.
    tangential_damping_n_s_per_m: float = 500.0
    #: A fall: the upper body tilted beyond this angle from the vertical, rad.
    fall_body_angle_rad: float = math.radians(45.0)

    def __post_init__(self) -> None:
        for name in ("stiffness_n_per_m", "friction_coefficient", "tangential_stiffness_n_per_m",
                     "tangential_damping_n_s_per_m", "fall_body_angle_rad"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"GroundParams.{name} must be > 0, got {getattr(self, name)}")
        if self.dissipation_s_per_m < 0:
            raise ParameterError(
                f"GroundParams.dissipation_s_per_m must be >= 0, got {self.dissipation_s_per_m}")


@dataclass(frozen=True)
class PlantParams:
    """All of the plant's parameters."""

    body: BodyParams = field(default_factory=BodyParams)
    muscle: MuscleParams = field(default_factory=MuscleParams)
    ankle: JointGeometry = ANKLE
    knee: JointGeometry = KNEE
    hip: JointGeometry = HIP
    pneumatics: PneumaticParams = field(default_factory=PneumaticParams)
    valves: ValveParams = field(default_factory=ValveParams)
    integrator: IntegratorParams = field(default_factory=IntegratorParams)
    ground: GroundParams = field(default_factory=GroundParams)

    @classmethod
    def default(cls) -> PlantParams:
        """Table 1 and the reference values of lucy-parameters.md."""
        return cls()

    def with_joint_geometry(self, name: str) -> PlantParams:
        """These parameters with the joint geometries of the named set
        (:data:`JOINT_GEOMETRY_SETS`)."""
        try:
            ankle, knee, hip = JOINT_GEOMETRY_SETS[name]
        except KeyError:
            raise ParameterError(f"unknown joint geometry {name!r}; valid: "
                                 f"{', '.join(JOINT_GEOMETRY_SETS)}") from None
        return replace(self, ankle=ankle, knee=knee, hip=hip)

    def joint_geometry_name(self) -> str | None:
        """The name of the set these joint geometries are (None: none of them)."""
        return next((name for name, geoms in JOINT_GEOMETRY_SETS.items()
                     if geoms == (self.ankle, self.knee, self.hip)), None)

    def joint_geometries(self) -> tuple[JointGeometry, ...]:
        """Geometry of the six joints in unit order: ankle, knee, hip, hip, knee, ankle."""
        return (self.ankle, self.knee, self.hip, self.hip, self.knee, self.ankle)

    def with_errors(self, mass: float = 0.0, com: float = 0.0, inertia: float = 0.0,
                    force: float = 0.0) -> PlantParams:
        """An *estimated* parameter set, as the controller of §4.3 believes it.

        Every link's mass, centre-of-gravity distance and inertia are scaled by
        ``1 + mass``, ``1 + com`` and ``1 + inertia`` (the paper uses 5 %, 5 %
        and 10 %), and the muscle force function by ``1 + force`` (5 %, the
        hysteresis of §3.3). Fractions, not percent; negative values allowed.
        """
        for name, value in (("mass", mass), ("com", com), ("inertia", inertia), ("force", force)):
            if not -0.5 < value < 0.5:
                raise ParameterError(
                    f"with_errors: {name} is a fraction in (-0.5, 0.5), got {value}")
        links = tuple(LinkParams(link.length_m, link.com_m * (1 + com), link.mass_kg * (1 + mass),
                                 link.inertia_kgm2 * (1 + inertia)) for link in self.body.links)
        m = self.muscle
        muscle = replace(m, f_a=m.f_a * (1 + force), f_b=m.f_b * (1 + force),
                         f_c=m.f_c * (1 + force))
        return replace(self, body=replace(self.body, links=links), muscle=muscle)
