"""What a run is built from: :class:`BenchSpec`, and the builders every side shares.

The in-process testbench (:mod:`hil_tests.testbench`), the served robot
(:mod:`hil_tests.serve`) and the host over a link (:mod:`hil_tests.host_run`)
build their parts from one spec with these functions, so the three agree on
the trajectory, the host's model of the robot, the start-up configuration and
the run's length: :func:`plan_trajectory`, :func:`estimated_params`,
:func:`build_host` (the controller behind the host port, :mod:`host_pc.port`),
:func:`startup_config`, :func:`duration_ns_of`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from bus import messages, regmap
from firmware_py.params import JointUnitParams, SensorUnitParams
from firmware_py.qdec import homing_offset
from host_pc.cycle import HostConfig
from host_pc.gait import GROUND_STEPS, GaitParameters
from host_pc.port import DEFAULT_CONTROLLER, HostContext, HostPort, make_controller
from host_pc.trajectory import GaitPlanner, TabulatedTrajectory, Trajectory
from host_pc.walking import GROUND_JOINT_NAMES, GroundPlanner
from host_pc.walking_control import WalkingTrajectory
from lucy_hil.errors import ParameterError
from plant.mechanics import CONFIGURATIONS as MODEL_CONFIGURATIONS
from plant.mechanics import JOINT_NAMES as MODEL_JOINT_NAMES
from plant.mechanics import Mechanics
from plant.params import PlantParams
from plant.port import DEFAULT_PLANT

if TYPE_CHECKING:
    from hil_tests.scenario import Scenario

#: A run's configurations: the paper's two (plant.mechanics) and walking on the ground
#: (the walking plant; the host's coordinates are host_pc.walking's).
CONFIGURATIONS: tuple[str, ...] = (*MODEL_CONFIGURATIONS, "ground")
#: The six joints of each configuration, in unit order.
JOINT_NAMES: dict[str, tuple[str, ...]] = {**MODEL_JOINT_NAMES, "ground": GROUND_JOINT_NAMES}
#: The plant model a configuration needs (others take any, the paper's by default).
PLANT_OF: dict[str, str] = {"ground": "walking"}
#: The controller of a ground run when the scenario names none.
WALKING_CONTROLLER = "host_pc.walking_control:WalkingController.from_context"


def model_configuration(configuration: str) -> str:
    """The :class:`plant.mechanics.Mechanics` configuration of a run's trajectory
    coordinates: a ground run's are the single-support ones with the left foot standing
    (host_pc.walking), so ``joint = B q`` is the single-support B."""
    return "single_support" if configuration == "ground" else configuration


#: The host period and the units' ISR period, ns (2 kHz, paper §3).
PERIOD_NS = 500_000
#: The in-process bench's host latency by default (scenario ``[host] latency_us``): from
#: the start of a host period (its telemetry read) to its setpoints leaving, ns.
HOST_LATENCY_NS = 100_000
#: Start-up hold before the release (configuration, first telemetry, reset).
PREROLL_NS = 5_000_000


@dataclass(frozen=True)
class BenchSpec:
    """Everything a run is built from (:func:`spec_from_scenario` fills it from a file)."""

    configuration: str = "single_support"
    gait: GaitParameters = field(default_factory=GaitParameters)
    cycles: int = 2  # suspended gait cycles
    pm_pa: float | tuple[float, ...] = 2.0e5
    plant: PlantParams = field(default_factory=PlantParams)
    #: The host's model of the robot; default: the paper's errors on ``plant`` (§4.3).
    estimated: PlantParams | None = None
    unit: JointUnitParams = field(default_factory=JointUnitParams)
    sensor: SensorUnitParams = field(default_factory=SensorUnitParams)
    seed: int = 1
    duration_s: float | None = None  # default: the trajectory's duration
    link_url: str = "emu://"
    #: Host compute + transfer latency modelled between its read and its send, ns.
    host_latency_ns: int = HOST_LATENCY_NS
    #: Crystal error per unit (7 values, ppm), e.g. a unit 100 ppm off.
    crystal_ppm: tuple[float, ...] = (0.0,) * regmap.N_UNITS
    host: HostConfig | None = None
    #: The plant model (plant.port.PLANTS).
    plant_model: str = DEFAULT_PLANT
    #: The host's controller factory (host_pc.port.load_controller).
    controller: str = DEFAULT_CONTROLLER
    #: Steps of a walk on the ground (configuration "ground").
    steps: int = GROUND_STEPS


def spec_from_scenario(scenario: Scenario, controller: str | None = None) -> BenchSpec:
    """The bench spec of a validated scenario (hil_tests/scenario.py); ``controller``
    overrides the scenario's (the command line's ``--controller``)."""
    plant = scenario.plant_params()
    unit = JointUnitParams()
    unit = replace(unit, control=scenario.unit_control(unit.control))
    return BenchSpec(configuration=scenario.configuration, gait=scenario.gait,
                     cycles=scenario.cycles or 2, pm_pa=tuple(scenario.pm_pa), plant=plant,
                     estimated=scenario.estimated_params(), unit=unit, seed=scenario.seed,
                     duration_s=scenario.duration_s, link_url=scenario.link,
                     crystal_ppm=scenario.crystal_ppm(), host=scenario.host_config(),
                     plant_model=scenario.plant_model,
                     controller=controller or scenario.controller,
                     steps=scenario.steps or GROUND_STEPS,
                     host_latency_ns=scenario.host_latency_ns)


def estimated_params(spec: BenchSpec) -> PlantParams:
    """The host's model of the robot: the spec's, or the paper's errors on the plant (§4.3)."""
    return spec.estimated or spec.plant.with_errors(mass=0.05, com=0.05, inertia=0.10,
                                                    force=0.05)


def host_config(spec: BenchSpec) -> HostConfig:
    """The host's settings: the spec's, or the defaults with the spec's pm."""
    return spec.host or HostConfig(pm_pa=spec.pm_pa)


def plan_trajectory(spec: BenchSpec, estimated: PlantParams | None = None,
                    ) -> TabulatedTrajectory:
    """The host's trajectory for ``spec``, planned on its model of the robot and
    sampled once per host period."""
    params = estimated or estimated_params(spec)
    if spec.configuration == "ground":
        period = host_config(spec).period_ns
        walk = GroundPlanner(params).plan(spec.gait, spec.steps, spec.pm_pa, period)
        return WalkingTrajectory(walk, period)
    planner = GaitPlanner(params)
    plan: Trajectory
    if spec.configuration == "single_support":
        plan = planner.single_support(spec.gait, spec.pm_pa)
    else:
        plan = planner.suspended(spec.gait, spec.cycles, spec.pm_pa)
    return TabulatedTrajectory(plan, host_config(spec).period_ns)


def build_host(spec: BenchSpec) -> tuple[HostContext, HostPort]:
    """The host of ``spec``: what its controller is given, and the controller."""
    estimated = estimated_params(spec)
    context = HostContext(plan_trajectory(spec, estimated), estimated, host_config(spec))
    return context, make_controller(controller_of(spec), context)


def controller_of(spec: BenchSpec) -> str:
    """The controller factory of ``spec``: its own, or the walking controller for a
    ground run that names none (the paper's controller is single support's)."""
    if spec.configuration == "ground" and spec.controller == DEFAULT_CONTROLLER:
        return WALKING_CONTROLLER
    return spec.controller


def check_plant(spec: BenchSpec) -> None:
    """A configuration that needs its plant model has it (ParameterError otherwise)."""
    need = PLANT_OF.get(spec.configuration)
    if need is not None and spec.plant_model != need:
        raise ParameterError(f"configuration {spec.configuration!r} needs [plant] model = "
                             f"{need!r}, not {spec.plant_model!r}")


def stand_angles_rad(trajectory: TabulatedTrajectory, plant: PlantParams) -> np.ndarray:
    """The joint angles of the trajectory's first sample: where the stand holds the robot."""
    return Mechanics(plant, model_configuration(  # type: ignore[arg-type]
        trajectory.configuration)).joint_angles(trajectory.sample(0)[0])


def startup_config(spec: BenchSpec, angles0: np.ndarray) -> messages.Config:
    """The host's start-up CONFIG: the spec's gains and bang-bang levels, and the
    homing offset of each encoder at the stand's initial angles."""
    enc = spec.unit.encoder
    ctrl = spec.unit.control
    return messages.Config(tuple(
        messages.JointConfig(ctrl.kp_q8, ctrl.ki_q12, ctrl.bb_close_mbar, ctrl.bb_one_mbar,
                             ctrl.bb_all_mbar, ctrl.safe_timeout_periods,
                             homing_offset(float(a), enc), ctrl.p_max_mbar)
        for a in angles0))


def duration_ns_of(spec: BenchSpec, trajectory: TabulatedTrajectory) -> int:
    """A run's length after the release: the spec's, or the trajectory's."""
    return int(round((spec.duration_s if spec.duration_s is not None
                      else trajectory.duration_s) * 1e9))
