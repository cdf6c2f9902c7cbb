"""The host port: what the testbench and a host running over a link need of a controller.

The shipped :class:`host_pc.cycle.HostController` (trajectory -> computed torque
eq. 3 -> delta-p eqs. 4-7) is the first member of :class:`HostPort`; a user's
own controller is another. A controller is made by a factory taking a
:class:`HostContext` (the planned trajectory, the host's model of the robot,
the host settings), named as ``"package.module:factory"`` or
``"path/to/file.py:factory"`` in a scenario (``[host] controller = "..."``) or on
the command line (``lucy-hil run ... --controller ...``); :func:`load_controller`
finds it. Subclassing :class:`Controller` leaves one method to write,
:meth:`host_pc.controller.Controller.control` (see
``hil_tests/examples/pd_controller.py``).

Per period the caller hands :meth:`HostPort.step` the newest telemetry (None when
nothing arrived) and the period index, and sends the setpoints it returns. Before
the first period the start-up (:mod:`host_pc.startup`, or the testbench's on its
virtual clock) sends the units' CONFIG, tells the controller with
:meth:`HostPort.configure`, and holds the stand's pose with
:meth:`HostPort.hold_setpoints` until every unit runs.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError

if TYPE_CHECKING:
    from bus import messages
    from host_pc.cycle import CycleStats, HostConfig, HostStats, JointSetpoint, Telemetry
    from host_pc.trajectory import TabulatedTrajectory
    from plant.params import PlantParams

#: The shipped controller, as a factory name.
DEFAULT_CONTROLLER = "host_pc.cycle:HostController.from_context"


@dataclass(frozen=True)
class HostContext:
    """What a controller factory is given."""

    #: The planned motion, one sample ``(q, w, wdot)`` per period (absolute angles, eq. 9).
    trajectory: TabulatedTrajectory
    #: The host's model of the robot (the true parameters with the scenario's errors, §4.3).
    estimated: PlantParams
    #: Period, pm per joint, gains (eq. 3), observer bandwidth, local PI on/off.
    config: HostConfig


@runtime_checkable
class HostPort(Protocol):
    """What the testbench and a host over a link need of a controller (module docstring)."""

    #: Running totals (summary: saturations, stale telemetry, compute time).
    stats: HostStats

    def configure(self, config: messages.Config) -> None:
        """The CONFIG the start-up sent (gains, bang-bang levels, homing offsets)."""

    def hold_setpoints(self) -> messages.Setpoints:
        """The start-up's setpoints: hold the stand's pose, clear every unit's reset."""

    def step(self, telemetry: Telemetry | None, period: int,
             ) -> tuple[Sequence[JointSetpoint], CycleStats | None]:
        """One period: the newest telemetry (None: nothing arrived) -> six setpoints
        and, optionally, the period's :class:`CycleStats` (torques asked, ...)."""

    def pending_config(self) -> messages.Config | None:
        """A CONFIG to send before this period's setpoints (re-homing), or None."""

    def measured_angles_rad(self) -> NDArray[np.float64] | None:
        """The controller's joint angles now (None before it heard the robot)."""


ControllerFactory = Callable[[HostContext], HostPort]


def load_controller(name: str) -> ControllerFactory:
    """The factory ``name`` names: ``"package.module:attribute"`` (importable) or
    ``"path/to/file.py:attribute"``; the attribute may be dotted (``Class.from_context``).

    :class:`ParameterError` saying what is wrong: no ``:``, a module or file that cannot
    be imported (and why), a missing attribute, or one that is not callable.
    """
    return load_factory(name)  # type: ignore[return-value]


def _names_a_file(module_name: str) -> bool:
    """``path/to/file.py`` rather than ``package.module`` (:func:`load_factory`'s rule)."""
    return module_name.endswith(".py") or "/" in module_name


def factory_file(name: str) -> Path | None:
    """The source file the factory ``name`` (:func:`load_factory`'s forms) comes from,
    found without importing anything; None when it cannot be found (load_factory then
    says why)."""
    module_name = name.rpartition(":")[0]
    if _names_a_file(module_name):
        return Path(module_name)
    try:
        spec = importlib.util.find_spec(module_name)
    except (ImportError, ValueError):
        return None
    if spec is None or spec.origin is None or not spec.has_location:
        return None
    return Path(spec.origin)


def load_factory(name: str, what: str = "controller",
                 takes: str = "a factory taking a host_pc.port.HostContext") -> Callable[..., Any]:
    """A callable named ``"package.module:attribute"`` or ``"path/to/file.py:attribute"``
    (:func:`load_controller`'s rules); ``what`` names it in messages, ``takes`` says what
    it should be."""
    module_name, sep, attr = name.rpartition(":")
    if not sep or not module_name or not attr:
        raise ParameterError(f"{what} {name!r}: give it as package.module:factory or "
                             f"path/to/file.py:factory")
    if _names_a_file(module_name):
        path = Path(module_name)
        if not path.is_file():
            raise ParameterError(f"{what} {name!r}: no such file {path}")
        spec = importlib.util.spec_from_file_location(f"lucy_hil_{what}_{path.stem}", path)
        if spec is None or spec.loader is None:
            raise ParameterError(f"{what} {name!r}: cannot load {path}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # the user's module failed: say how, in one line
            del sys.modules[spec.name]
            raise ParameterError(f"{what} {name!r}: {path} fails to import: "
                                 f"{type(exc).__name__}: {exc}") from None
    else:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            raise ParameterError(f"{what} {name!r}: no module {exc.name!r} (is it on "
                                 f"the Python path? a file can be named as path/to/file.py:"
                                 f"factory)") from None
        except Exception as exc:
            raise ParameterError(f"{what} {name!r}: module {module_name} fails to "
                                 f"import: {type(exc).__name__}: {exc}") from None
    obj: object = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ParameterError(f"{what} {name!r}: {module_name} has no {attr!r}") from None
    if not callable(obj):
        raise ParameterError(f"{what} {name!r}: {attr} is not callable ({takes})")
    return obj


def make_controller(name: str, context: HostContext) -> HostPort:
    """The controller ``name`` makes for ``context``, checked against :class:`HostPort`."""
    factory = load_controller(name)
    try:
        host = factory(context)
    except Exception as exc:  # noqa: BLE001 - the user's code: said where, as one line
        tb = exc.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        where = f" at {tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}" if tb is not None else ""
        raise ParameterError(f"controller {name!r}: the factory raised {type(exc).__name__}"
                             f"{where}: {exc}") from None
    missing = [m for m in ("configure", "hold_setpoints", "step", "pending_config",
                           "measured_angles_rad", "stats") if not hasattr(host, m)]
    if missing:
        raise ParameterError(f"controller {name!r} made a {type(host).__name__} without "
                             f"{', '.join(missing)} (subclass host_pc.port.Controller)")
    return host
