"""The plant port: what the robot side needs of any plant (docs/architecture.md, "Ports").

A plant is the physics behind the seven units' pins. The robot side
(:class:`hil_tests.robot.EmulatedRobot`) drives it only through
:class:`PlantPort`; nobody touches a plant's private state. :class:`LucyPlant`
(:mod:`plant.plant`, the paper's hybrid model, stance foot bolted or both
feet in the air) is the first member; a walking plant with ground contact is
another. Plants are chosen by name (:data:`PLANTS`, the scenario's
``[plant] model = "..."``): one module plus one registry line.

Time is integer virtual nanoseconds; values are SI, gauge pressures named
gauge and absolute ones absolute.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError

if TYPE_CHECKING:
    from plant.params import PlantParams

FloatArray = NDArray[np.float64]

#: The signals (hil_tests.recorder names, group "plant") every plant gives in :meth:`signals`.
PLANT_SIGNALS: tuple[str, ...] = ("q_rad", "qd_rad_s", "tau_nm", "p_pa", "valves", "zmp_x_m",
                                  "body_angle_rad", "air_drawn_kg", "air_drawn_joint_kg")


@runtime_checkable
class PlantPort(Protocol):
    """What the robot side needs of a plant.

    * time: :meth:`advance_to` integrates up to an instant (never backwards);
    * inputs: :meth:`command_valves` (a joint unit's 12-bit port at an instant; the
      valves follow after their delay), :meth:`set_supply_pressure`;
    * the pins: :meth:`joint_pins` (what joint unit ``k``'s encoder and pressure
      converters see), :meth:`sensor_pins` (the sensor unit's);
    * the test stand: :meth:`stand_pose` (joint angles, rates and torques of a state of
      the host's trajectory), :meth:`put_on_stand` (a pose, pressures and rates, held),
      :meth:`release`, :attr:`held`;
    * recording: :meth:`signals` (the recorder's plant signals, :data:`PLANT_SIGNALS`).
    """

    #: The configuration this plant models ("single_support", "suspended", ...).
    configuration: str
    #: The six joints in unit order (joint unit k drives joint_names[k]).
    joint_names: tuple[str, ...]
    #: The plant's own time, virtual ns.
    t_ns: int

    def advance_to(self, t_ns: int) -> None:
        """Integrate to ``t_ns``; inputs due on the way take effect at their instants."""

    def command_valves(self, t_ns: int, joint: int, port: int) -> None:
        """Joint unit ``joint``'s valve lines (bus.regmap port layout) change at ``t_ns``."""

    def set_supply_pressure(self, t_ns: int, gauge_pa: float) -> None:
        """The supply steps to ``gauge_pa`` (gauge) at ``t_ns``."""

    @property
    def supply_gauge_pa(self) -> float:
        """The supply pressure in force now, gauge Pa."""

    def joint_pins(self, joint: int) -> tuple[float, float, float]:
        """Joint unit ``joint``'s pins now: (joint angle rad, muscle 1 absolute Pa,
        muscle 2 absolute Pa)."""

    def sensor_pins(self) -> tuple[float, float, float, float]:
        """The sensor unit's pins now: (ground force x N, ground force y N, centre of
        pressure x m (nan when undefined), upper-body angle rad)."""

    def stand_pose(self, q: FloatArray, w: FloatArray, wdot: FloatArray,
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For a state of the host's trajectory (this configuration's coordinates,
        absolute angles eq. 9): the joint angles (rad), joint rates (rad/s) and the joint
        torques the motion needs there (N m, inverse dynamics): what a stand holding the
        robot in that state sets, and fills the muscles for."""

    def put_on_stand(self, joint_angles_rad: FloatArray, gauge_pressures_pa: FloatArray,
                     joint_rates_rad_s: FloatArray) -> None:
        """Set the pose, the muscles' gauge pressures and the joint rates, and hold the
        mechanism there (a test stand) until :meth:`release`."""

    def release(self) -> None:
        """The stand lets go: the mechanism moves from now on."""

    @property
    def held(self) -> bool:
        """Whether the stand holds the mechanism."""

    def signals(self) -> Mapping[str, Any]:
        """The recorder's plant signals now (:data:`PLANT_SIGNALS`, SI units)."""


@runtime_checkable
class SignalRows(Protocol):
    """A plant that writes its recorder signals straight into a row (LucyPlant's, one
    compiled call): what a recording binds instead of taking :meth:`PlantPort.signals`'
    mapping each period (``hil_tests.recording.RunRecording``'s ``plant``)."""

    def signals_into(self, row: NDArray[np.float64], cols: NDArray[np.int64]) -> None:
        """:meth:`PlantPort.signals` into ``row``: signal ``i`` of :data:`PLANT_SIGNALS`
        from column ``cols[i]`` on, its values side by side (float64)."""


def signal_rows(plant: object) -> SignalRows | None:
    """``plant`` when it writes its recorder signals, exactly :data:`PLANT_SIGNALS`,
    into a row itself (:class:`SignalRows` and its ``writes_signal_rows``: LucyPlant's
    own signals), else None: a plant with other or more signals (the walking plant)
    gives its :meth:`PlantPort.signals` mapping each period."""
    if getattr(plant, "writes_signal_rows", False) and isinstance(plant, SignalRows):
        return plant
    return None


def foot_force_source(plant: PlantPort) -> Callable[[float], tuple[float, float]]:
    """What the sensor unit's feet channels see (word map 1.1): a function of the
    ground force's F_y just sampled (:meth:`PlantPort.sensor_pins`, N) giving each
    foot's vertical ground force ``(fy_left, fy_right)`` in N now. A plant with
    ``foot_forces()`` (rows left heel, left toe, right heel, right toe; columns F_x, F_y:
    the walking plant) sums each foot's heel and toe; otherwise the whole ground force
    is on the stance foot, the left one (units 0-2, ``single_support``), and none in
    the air."""
    forces = getattr(plant, "foot_forces", None)
    if forces is not None:
        def feet(fy_n: float) -> tuple[float, float]:
            f = forces()
            return (float(f[0, 1] + f[1, 1]), float(f[2, 1] + f[3, 1]))
        return feet

    def stance(fy_n: float) -> tuple[float, float]:
        return (fy_n, 0.0)
    return stance


#: Plant model name -> (module, factory); the factory takes ``(params, configuration)``.
PLANTS: dict[str, tuple[str, str]] = {
    "lucy": ("plant.plant", "LucyPlant"),
    "walking": ("plant.walking", "WalkingPlant"),
}
DEFAULT_PLANT = "lucy"


def plant_factory(model: str) -> Any:
    """The factory of a plant model named in :data:`PLANTS` (imported on first use)."""
    try:
        module, name = PLANTS[model]
    except KeyError:
        raise ParameterError(f"unknown plant model {model!r}; valid: "
                             f"{', '.join(sorted(PLANTS))}") from None
    return getattr(importlib.import_module(module), name)


def make_plant(model: str, params: PlantParams, configuration: str) -> PlantPort:
    """A new plant of ``model`` with ``params`` in ``configuration``."""
    plant: PlantPort = plant_factory(model)(params, configuration)
    return plant
