"""The testbench: plant, seven units, parallel bus, a gateway, link and host on one clock.

Wiring (DESIGN.md, "Data path of one 500 us period"):

* every unit's ISR at its own phase and crystal (:meth:`JointUnit.next_isr_ns`):
  the plant is brought to the ISR's instant, the unit samples its pins
  (joint angle, muscle pressures; the sensor unit: ground force, centre of
  pressure, body angle) and its port change is handed to the plant at the
  instant the firmware writes it (the valves follow 1 ms later, in the plant);
* every 125 us the robot side of the link takes its turn (:class:`LinkWiring`):
  on ``emu://`` the FX2 gateway's microframe moves USB packets, on
  ``can://virtual/...`` and ``serial://pty`` the CAN or serial gateway serves
  every frame that has arrived; each performs the parallel-bus word cycles
  into the DPRAMs (docs/testbench.md, "Links");
* every 500 us the host cycle reads the newest telemetry, steps the
  :class:`host_pc.cycle.HostController` and sends its setpoints after a
  modelled compute/transfer latency;
* probes record every signal once per host period.

Start-up: the robot is held at the trajectory's initial state (a test stand)
while the host configures the units (gains, bang-bang levels, encoder
homing) and clears their power-on reset; at :attr:`Testbench.t_release_ns` the
plant is released and the trajectory's time starts. Times reported by the
bench are relative to the release.

Same spec and seed -> bit-identical recordings: every random stream is
spawned from one :class:`numpy.random.SeedSequence`, and nothing read from
the wall clock enters the recordings.
"""

from __future__ import annotations

import math
import os
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import TYPE_CHECKING, Any, ClassVar

import can
import numpy as np
import serial
from can.interfaces import virtual as can_virtual

from bus import messages, regmap
from bus.gateway import CanGateway, SerialGateway
from bus.link import check_url, open_link, parse_url
from bus.link_can import CanLink, open_can_bus
from bus.link_emu import EmuLink
from bus.link_serial import FdPort, SerialLink
from bus.parallel_bus import ParallelBus
from firmware_py.joint_unit import JointUnit
from firmware_py.params import JointUnitParams, SensorUnitParams
from firmware_py.qdec import homing_offset
from hil_tests.robot import PERIOD_NS, ROBOT_FAULTS, EmulatedRobot
from hil_tests.scheduler import (
    PRIO_FAULT,
    PRIO_HOST,
    Scheduler,
)
from host_pc.cycle import HostConfig, HostController
from host_pc.gait import GaitParameters
from host_pc.link_io import link_error_count, setpoints_message, telemetry_from_message
from host_pc.startup import hold_setpoints
from host_pc.trajectory import GaitPlanner
from lucy_hil.errors import LinkError, LucyHilError, ParameterError, SimTimeoutError
from plant.params import PlantParams

if TYPE_CHECKING:
    from hil_tests.scenario import Scenario

#: Start-up hold before the release (configuration, first telemetry, reset).
PREROLL_NS = 5_000_000


def _paper_estimate(plant: PlantParams) -> PlantParams:
    return plant.with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)  # §4.3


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
    host_latency_ns: int = 100_000
    #: Crystal error per unit (7 values, ppm), e.g. a unit 100 ppm off.
    crystal_ppm: tuple[float, ...] = (0.0,) * regmap.N_UNITS
    host: HostConfig | None = None


def spec_from_scenario(scenario: Scenario) -> BenchSpec:
    """The bench spec of a validated scenario (hil_tests/scenario.py)."""
    plant = scenario.plant_params()
    unit = JointUnitParams()
    unit = replace(unit, control=scenario.unit_control(unit.control))
    return BenchSpec(configuration=scenario.configuration, gait=scenario.gait,
                     cycles=scenario.cycles or 2, pm_pa=tuple(scenario.pm_pa), plant=plant,
                     estimated=scenario.estimated_params(), unit=unit, seed=scenario.seed,
                     duration_s=scenario.duration_s, link_url=scenario.link,
                     crystal_ppm=scenario.crystal_ppm(), host=scenario.host_config())


# --- links: the medium between the host's Link and the robot's gateway ----------------------
#: The bench runs the host cycle at this rate; a link opened for another rate is refused.
BENCH_RATE_HZ = 1_000_000_000 // PERIOD_NS
#: Longest wall time a pty end waits for bytes the other end has written (kernel latency).
PTY_SETTLE_S = 1.0

#: ``(direction, unit, t_ns) -> unit | None``: a fault hook on a link's medium. ``direction``
#: is ``"out"`` (host -> robot) or ``"in"``; the unit is a USB packet (``emu://``), a COBS
#: frame's bytes (``serial://``) or a ``can.Message`` (``can://``); None loses it.
MediumFault = Callable[[str, Any, int], Any]


def _flip_bit(unit: Any, bit: int) -> Any:
    """``unit`` with one bit of its payload flipped (bytes or a ``can.Message``'s data)."""
    if isinstance(unit, bytes | bytearray):
        data = bytearray(unit)
        data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    data = bytearray(unit.data)
    data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=unit.arbitration_id, data=data,
                       is_extended_id=unit.is_extended_id, is_fd=unit.is_fd,
                       bitrate_switch=unit.bitrate_switch, check=False)


def _unit_len(unit: Any) -> int:
    return len(unit) if isinstance(unit, bytes | bytearray) else len(unit.data)


def lose_all(direction: str, unit: Any, t_ns: int) -> None:
    """A :data:`MediumFault` that loses every unit (link loss)."""
    return None


def corrupter(seed: int, fraction: float, counted: Callable[[], None]) -> MediumFault:
    """A :data:`MediumFault` flipping one bit in a ``fraction`` of the units (seeded by
    ``seed``); ``counted()`` is called per corrupted unit."""
    if not 0.0 <= fraction <= 1.0:
        raise ParameterError(f"fraction must be within 0..1, got {fraction}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0DE]))

    def hook(direction: str, unit: Any, t: int) -> Any:
        n = _unit_len(unit)
        if not n or rng.random() >= fraction:
            return unit
        bit = int(rng.integers(0, 8 * n))
        counted()
        return _flip_bit(unit, bit)
    return hook


def through_medium_fault(medium: Any, direction: str, unit: Any) -> Any:
    """``unit`` after ``medium.fault`` (a :data:`MediumFault`, or None) at ``medium.clock()``;
    None when the fault drops it, counted in ``medium.lost_units``."""
    hook = medium.fault
    if hook is None:
        return unit
    out = hook(direction, unit, medium.clock())
    if out is None:
        medium.lost_units += 1
    return out


class LinkWiring:
    """The link a bench runs over: the host's :attr:`link`, the robot's :attr:`gateway`
    (which drives the bench's parallel bus), and the medium between them, on the
    bench's virtual clock.

    The scheduler calls :meth:`poll` every 125 us (``PRIO_BUS``); :attr:`fault`
    (a :data:`MediumFault`) sees every unit crossing the medium; :attr:`lost_units`
    counts the units a fault dropped.
    """

    kind: ClassVar[str]
    #: What one unit on the medium is called (in fault events).
    unit_name: ClassVar[str]

    link: Any
    gateway: Any

    def __init__(self, clock: Callable[[], int]) -> None:
        self.clock = clock
        self.fault: MediumFault | None = None
        self.lost_units = 0
        self._closed = False

    def poll(self, t_ns: int, bus: ParallelBus) -> None:
        """The robot side's turn at ``t_ns``: take what arrived, drive the bus, answer."""
        self.gateway.poll(t_ns, bus)

    def figures(self) -> dict[str, int]:
        """Counters of this medium for the summary's ``link`` table."""
        return {}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def _close(self) -> None:
        self.link.close()

    def _pass(self, direction: str, unit: Any) -> Any:
        """The unit as the medium delivers it (the fault hook's say), or None if lost."""
        return through_medium_fault(self, direction, unit)


class EmuWiring(LinkWiring):
    """``emu://``: the host's EmuLink and the FX2 gateway on one emulated USB channel."""

    kind = "usb"
    unit_name = "USB packets"

    def __init__(self, url: str, clock: Callable[[], int]) -> None:
        link = open_link(url)
        assert isinstance(link, EmuLink)
        self.link: EmuLink = link
        self.gateway = link.gateway
        super().__init__(clock)  # the FX2 channel holds the fault hook and the time

    @property  # type: ignore[override]
    def fault(self) -> MediumFault | None:
        return self.link.channel.fault

    @fault.setter
    def fault(self, hook: MediumFault | None) -> None:
        self.link.channel.fault = hook  # per USB packet, in the microframe that moves it

    @property  # type: ignore[override]
    def lost_units(self) -> int:
        return self.link.channel.stats.lost_packets

    @lost_units.setter
    def lost_units(self, value: int) -> None:
        pass  # counted by the channel

    def poll(self, t_ns: int, bus: ParallelBus) -> None:
        self.gateway.microframe(t_ns, bus)

    def figures(self) -> dict[str, int]:
        usb = self.link.channel.stats
        return {"usb_out_naks": usb.out_naks, "usb_lost_packets": usb.lost_packets}


class _VirtualClockLink:
    """Mixin for a host link inside the bench: its frames are stamped in virtual time
    and it never waits on the wall clock (a timeout is a :class:`SimTimeoutError`,
    as on ``emu://`` without a driver)."""

    _can_wait = False

    def __init__(self, *args: Any, clock: Callable[[], int], **kwargs: Any) -> None:
        self.clock = clock
        super().__init__(*args, **kwargs)

    def _now_ns(self) -> int:
        return self.clock()

    def _timeout(self, what: str) -> LucyHilError:
        return SimTimeoutError(what + " (virtual time)")

    def _read_unit(self, timeout_ns: int) -> Any:
        return super()._read_unit(0)  # type: ignore[misc]


class _BenchCanLink(_VirtualClockLink, CanLink):
    """The host's CanLink on the bench's virtual clock."""


class _BenchSerialLink(_VirtualClockLink, SerialLink):
    """The host's SerialLink on the bench's virtual clock."""


class _CanTap:
    """A python-can bus as the bench sees it: each frame sent passes the fault hook and
    is recorded in the trace with its virtual time; receiving never blocks."""

    def __init__(self, bus: Any, wiring: CanWiring, direction: str) -> None:
        self.bus = bus
        self.wiring = wiring
        self.direction = direction

    def send(self, msg: Any, timeout: float | None = None) -> None:
        w = self.wiring
        msg = w._pass(self.direction, msg)
        if msg is not None:
            w.trace.append((w.clock(), msg))
            self.bus.send(msg)

    def recv(self, timeout: float | None = None) -> Any:
        return self.bus.recv(timeout=0)

    def shutdown(self) -> None:
        self.bus.shutdown()


class CanWiring(LinkWiring):
    """``can://virtual/CHANNEL?...``: the host's CanLink and a CanGateway, each on its own
    python-can ``virtual`` bus of that channel (in-process; they see each other's
    frames, not their own). :attr:`trace` holds every frame of the run, both
    directions, as ``(t_ns, can.Message)`` in virtual time."""

    kind = "can"
    unit_name = "CAN frames"

    def __init__(self, url: str, clock: Callable[[], int]) -> None:
        super().__init__(clock)
        u = parse_url(url)
        interface, channel, fd, bitrate, data_bitrate, rate = CanLink.parse(u)
        self.channel = channel
        #: Interface name in the candump trace: the channel's, when it is one word.
        self.candump_interface = channel if channel.isprintable() and not any(
            c.isspace() for c in channel) else "can0"
        self.trace: list[tuple[int, Any]] = []
        in_use = _virtual_channel_users(channel)
        if in_use:
            raise LinkError(
                f"{url!r}: virtual CAN channel {channel!r} already has {in_use} bus"
                f"{'es' if in_use > 1 else ''} open in this process; the testbench needs a "
                f"channel of its own to stay deterministic (close the other bench with "
                f"Testbench.close(), or name another channel)")
        host_bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, url)
        try:
            robot_bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, url)
        except BaseException:
            host_bus.shutdown()
            raise
        self._robot_bus = _CanTap(robot_bus, self, "in")
        self.link = _BenchCanLink(url, _CanTap(host_bus, self, "out"), fd, bitrate,
                                  data_bitrate, rate, clock=clock)
        self.gateway = CanGateway(self._robot_bus, fd)

    def _close(self) -> None:
        self.link.close()
        self._robot_bus.shutdown()


def _virtual_channel_users(channel: str) -> int:
    with can_virtual.channels_lock:
        return len(can_virtual.channels.get(channel, ()))


class _PtyEnd:
    """One end of the bench's pty pair, with pyserial's ``read``/``write``/``in_waiting``.

    The kernel moves pty bytes asynchronously (a flush work item), so a reader
    polled right after the writer might see none, or part, of what was written;
    that would make the run depend on the wall clock. Each end therefore counts
    what it wrote and what it read, and ``in_waiting`` first waits (wall clock, at
    most :data:`PTY_SETTLE_S`) until every byte its peer has written is readable:
    a poll sees exactly what was sent before it in virtual time. Writes pass the
    wiring's fault hook (one unit = one COBS frame).
    """

    def __init__(self, port: Any, wiring: PtyWiring, direction: str) -> None:
        self.port = port
        self.wiring = wiring
        self.direction = direction
        self.written = 0
        self.consumed = 0
        self.peer: _PtyEnd | None = None

    @property
    def timeout(self) -> float | None:
        return getattr(self.port, "timeout", 0.0)

    def fileno(self) -> int:
        return int(self.port.fileno())

    def write(self, data: bytes) -> int:
        out = self.wiring._pass(self.direction, bytes(data))
        if out:
            self.written += self.port.write(out) or 0
        return len(data)

    @property
    def in_waiting(self) -> int:
        assert self.peer is not None
        expected = self.peer.written - self.consumed
        n = int(self.port.in_waiting)
        if n < expected:
            deadline = time.monotonic() + PTY_SETTLE_S
            while n < expected:
                if time.monotonic() > deadline:
                    raise LinkError(f"{self.wiring.url}: {expected - n} of {expected} bytes "
                                    f"written to the pty did not arrive within "
                                    f"{PTY_SETTLE_S:g} s")
                time.sleep(20e-6)
                n = int(self.port.in_waiting)
        return n

    def read(self, n: int) -> bytes:
        data = bytes(self.port.read(n))
        self.consumed += len(data)
        return data

    def close(self) -> None:
        self.port.close()


class PtyWiring(LinkWiring):
    """``serial://pty?...``: a pseudo-terminal pair made with ``os.openpty``; the host's
    SerialLink opens the slave device with pyserial (raw 8N1 at ``baud``), a
    SerialGateway serves the master side."""

    kind = "serial"
    unit_name = "serial frames"

    def __init__(self, url: str, clock: Callable[[], int]) -> None:
        super().__init__(clock)
        self.url = url
        u = parse_url(url)
        baud, rate = SerialLink._parse(u)
        master, slave = os.openpty()
        try:
            path = os.ttyname(slave)
            port = serial.serial_for_url(path, baudrate=baud, timeout=0, write_timeout=0.5)
        except (serial.SerialException, OSError) as exc:
            os.close(master)
            raise LinkError(f"{url!r}: cannot open a pty pair: {exc}") from None
        finally:
            os.close(slave)  # pyserial holds its own descriptor
        self._robot_end = _PtyEnd(FdPort(master), self, "in")
        host_end = _PtyEnd(port, self, "out")
        host_end.peer, self._robot_end.peer = self._robot_end, host_end
        self.device = path
        self.link = _BenchSerialLink(url, host_end, baud, rate, clock=clock)
        self.gateway = SerialGateway(self._robot_end)

    def _close(self) -> None:
        self.link.close()
        self._robot_end.close()


def check_bench_url(url: str) -> type[LinkWiring]:
    """The :class:`LinkWiring` class the bench uses for ``url``, after checking the URL,
    its bus load and that the bench can run it in-process (:class:`LinkError`)."""
    u = parse_url(url)
    check_url(url)  # parameters and bus load (refused above 100 %, warned above 70 %)
    rate = int(u.params.get("rate_hz", BENCH_RATE_HZ))
    if rate != BENCH_RATE_HZ:
        hint = (" (raise the data phase instead: can://virtual/CHANNEL?fd=1&"
                "data_bitrate=10000000 carries it)" if u.scheme == "can" else "")
        raise LinkError(f"{url!r}: the testbench runs the host cycle at {BENCH_RATE_HZ} Hz, "
                        f"so its link must carry {BENCH_RATE_HZ} Hz, not rate_hz={rate}{hint}")
    if u.scheme == "emu":
        return EmuWiring
    if u.scheme == "can":
        interface = u.target.partition("/")[0]
        if interface != "virtual":
            raise LinkError(f"{url!r}: the in-process testbench runs CAN on python-can's "
                            f"virtual interface: can://virtual/CHANNEL[?fd=1&data_bitrate=N]; "
                            f"a {interface} bus needs a robot on that bus")
        return CanWiring
    if u.target == "pty":
        return PtyWiring
    if u.target.startswith("loop://"):
        raise LinkError(f"{url!r}: loop:// sends the host's bytes back to the host, so no "
                        f"robot can answer; the in-process testbench needs serial://pty "
                        f"(a pty pair, the robot's gateway on the other end)")
    raise LinkError(f"{url!r}: the in-process testbench makes its own serial line: use "
                    f"serial://pty[?baud=N]; {u.target!r} needs a robot on that port")


def open_bench_link(url: str, clock: Callable[[], int]) -> LinkWiring:
    """The host link, the robot's gateway and the medium between them for ``url``."""
    return check_bench_url(url)(url, clock)


def plan_trajectory(spec: BenchSpec, estimated: PlantParams) -> Any:
    """The host's trajectory for ``spec``, planned on its model of the robot."""
    planner = GaitPlanner(estimated)
    if spec.configuration == "single_support":
        return planner.single_support(spec.gait, spec.pm_pa)
    return planner.suspended(spec.gait, spec.cycles, spec.pm_pa)


def estimated_params(spec: BenchSpec) -> PlantParams:
    """The host's model of the robot: the spec's, or the paper's errors on the plant (§4.3)."""
    return spec.estimated or _paper_estimate(spec.plant)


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


def build_host(spec: BenchSpec) -> tuple[PlantParams, Any, HostController]:
    """The host of ``spec``: its model of the robot, its trajectory, its controller."""
    estimated = estimated_params(spec)
    trajectory = plan_trajectory(spec, estimated)
    host = HostController(trajectory, estimated, spec.host or HostConfig(pm_pa=spec.pm_pa))
    return estimated, trajectory, host


def duration_ns_of(spec: BenchSpec, trajectory: Any) -> int:
    """A run's length after the release: the spec's, or the trajectory's."""
    return int(round((spec.duration_s if spec.duration_s is not None
                      else trajectory.duration_s) * 1e9))


class Testbench:
    """One wired, deterministic emulated robot + host; drive it with :meth:`run_for`.

    The robot side is an :class:`hil_tests.robot.EmulatedRobot` (:attr:`robot`;
    :attr:`plant`, :attr:`units`, :attr:`sensor`, :attr:`bus` are its parts),
    the link's medium a :class:`LinkWiring` (:attr:`wiring`), the host a
    :class:`host_pc.cycle.HostController` (:attr:`host`).
    """

    __test__ = False  # not a pytest test class despite its name

    def __init__(self, spec: BenchSpec | None = None,
                 on_period: Callable[[Testbench, int], None] | None = None) -> None:
        self.spec = spec = spec or BenchSpec()
        if spec.configuration not in ("single_support", "suspended"):
            raise ParameterError(f"configuration must be single_support or suspended, "
                                 f"got {spec.configuration!r}")
        self._wiring_class = check_bench_url(spec.link_url)  # before anything is built
        self.sched = Scheduler()
        self.t_release_ns = PREROLL_NS
        self.estimated, self.trajectory, self.host = build_host(spec)
        self.duration_ns = duration_ns_of(spec, self.trajectory)
        # --- the robot: plant on its stand, units, bus; the wiring's turn every 125 us ---
        self.robot = EmulatedRobot(spec, self.sched, self.host.trajectory.sample(0),
                                   lambda t, bus: self.wiring.poll(t, bus))
        self.plant = self.robot.plant
        self.units = self.robot.units
        self.sensor = self.robot.sensor
        self.bus = self.robot.bus
        #: The link wiring (:class:`LinkWiring`): host link, gateway, medium, faults.
        sched = weakref.ref(self.sched)  # the finalizer below must not keep the bench alive
        self.wiring = self._wiring_class(spec.link_url, lambda: sched().now_ns)  # type: ignore[union-attr]
        self._finalizer = weakref.finalize(self, self.wiring.close)
        self.link: Any = self.wiring.link
        self.gateway: Any = self.wiring.gateway
        self.on_period = on_period
        # --- host-side state ---------------------------------------------------------------
        self.host_skip_periods = 0  # fault: periods the host misses from now on
        self.host_missed = 0
        self.last_cycle_stats: Any = None
        self.events: list[tuple[int, str]] = self.robot.events
        self.wall_s = 0.0
        self.corrupted_packets = 0
        self._schedule(self.robot.angles0)

    def close(self) -> None:
        """Release the link's medium (virtual CAN buses, the pty pair); the bench's
        figures stay readable. Also done when the bench is garbage-collected."""
        self._finalizer()

    def __enter__(self) -> Testbench:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- wiring ----------------------------------------------------------------------------
    def _schedule(self, angles0: np.ndarray) -> None:
        s = self.sched
        # Start-up: configuration with the homing offsets, then setpoints that clear reset.
        cfg = startup_config(self.spec, angles0)
        self.host.unit_configs = list(cfg.units)
        s.at(0, lambda t: self.link.send(cfg), PRIO_HOST)
        s.at(2 * PERIOD_NS, lambda t: self.link.send(hold_setpoints(self.host)), PRIO_HOST)
        s.at(self.t_release_ns, self.robot.release, PRIO_FAULT)
        s.every(self.t_release_ns, PERIOD_NS, self._host_cycle, PRIO_HOST)

    def _host_cycle(self, t: int) -> None:
        if self.host_skip_periods > 0:
            self.host_skip_periods -= 1
            self.host_missed += 1
            self._probe(t)
            return
        frame = self.link.recv_latest()
        telemetry = None
        if frame is not None and isinstance(frame.msg, messages.Telemetry):
            telemetry = telemetry_from_message(frame.msg, link_error_count(self.link.stats))
        k = (t - self.t_release_ns) // PERIOD_NS
        setpoints, stats = self.host.step(telemetry, k)
        self.last_cycle_stats = stats
        config = self.host.pending_config()  # re-homing a unit that reset
        msg = setpoints_message(setpoints)

        def send(_t: int) -> None:
            if config is not None:
                self.link.send(config)
            self.link.send(msg)
        self.sched.at(t + self.spec.host_latency_ns, send, PRIO_HOST)
        self._probe(t)

    def _probe(self, t: int) -> None:
        self.plant.advance_to(t)
        if self.on_period is not None:
            self.on_period(self, t - self.t_release_ns)

    # --- running -------------------------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """Virtual time since the release (negative during start-up)."""
        return self.sched.now_ns - self.t_release_ns

    def run_until(self, t_ns: int) -> None:
        """Run to ``t_ns`` after the release."""
        start = time.perf_counter()
        self.sched.run_until(t_ns + self.t_release_ns)
        self.plant.advance_to(self.sched.now_ns)
        self.wall_s += time.perf_counter() - start

    def run_for(self, duration_ns: int) -> None:
        self.run_until(self.t_ns + duration_ns)

    def run(self) -> None:
        """Run the whole spec (its duration after the release)."""
        self.run_until(self.duration_ns)

    # --- faults (any moment; times relative to the release) -------------------------------
    def at(self, t_ns: int, action: Callable[[int], None]) -> None:
        """Run ``action(t)`` at ``t_ns`` after the release (before anyone samples)."""
        self.robot.at(t_ns, action)

    def _event(self, t_ns: int, text: str) -> None:
        self.events.append((t_ns, text))

    def joint_index(self, joint: str | int) -> int:
        """Unit index of a joint named as in the reports (or an index 0..5)."""
        return self.robot.joint_index(joint)

    def host_miss(self, t_ns: int, periods: int) -> None:
        """The host misses ``periods`` consecutive periods (sends nothing)."""
        def act(t: int) -> None:
            self.host_skip_periods += periods
            self._event(t, f"host misses {periods} periods")
        self.at(t_ns, act)

    def _set_link_fault(self, t_ns: int, duration_ns: int, hook: MediumFault,
                        text: str) -> None:
        def start(t: int) -> None:
            self.wiring.fault = hook
            self._event(t, text)

        def stop(t: int) -> None:
            self.wiring.fault = None
            self._event(t, text + ": over")
        self.at(t_ns, start)
        self.at(t_ns + duration_ns, stop)

    def link_loss(self, t_ns: int, duration_ns: int) -> None:
        """Every unit on the link's medium lost, both directions, for ``duration_ns``
        (USB packets on ``emu://``, CAN frames on ``can://``, COBS frames on
        ``serial://``)."""
        self._set_link_fault(t_ns, duration_ns, lose_all,
                             f"link lost for {duration_ns / 1e6:g} ms")

    def usb_corrupt(self, t_ns: int, duration_ns: int, fraction: float) -> None:
        """A ``fraction`` of the units on the link's medium (USB packets, CAN frames,
        COBS frames; both directions) get one bit flipped (seeded)."""
        hook = corrupter(self.spec.seed, fraction, self._count_corrupted)
        self.corrupted_packets = 0
        self._set_link_fault(t_ns, duration_ns, hook,
                             f"{fraction:.1%} of {self.wiring.unit_name} corrupted")

    def _count_corrupted(self) -> None:
        self.corrupted_packets += 1

    def valve_stuck_open(self, t_ns: int, joint: str | int, port_mask: int,
                         duration_ns: int | None = None) -> None:
        """Valves of a joint unit's port (``port_mask``, bus.regmap layout) stuck open."""
        self.robot.valve_stuck_open(t_ns, joint, port_mask, duration_ns)

    def sensor_stuck(self, t_ns: int, joint: str | int, channel: int, code: int,
                     duration_ns: int | None = None) -> None:
        """Pressure channel ``channel`` (0: muscle 1, 1: muscle 2) stuck at ADC ``code``."""
        self.robot.sensor_stuck(t_ns, joint, channel, code, duration_ns)

    def supply_drop(self, t_ns: int, to_pa: float, ramp_ns: int = 0) -> None:
        """The supply pressure falls to ``to_pa`` gauge (linearly over ``ramp_ns``, 1 ms steps)."""
        self.robot.supply_drop(t_ns, to_pa, ramp_ns)

    def encoder_glitch(self, t_ns: int, joint: str | int, counts: int) -> None:
        """``counts`` spurious encoder flanks on a joint."""
        self.robot.encoder_glitch(t_ns, joint, counts)

    def unit_reset(self, t_ns: int, unit: str | int) -> None:
        """A unit resets (hardware reset, reboot, ST_RESET); ``unit``: joint or "sensor"."""
        self.robot.unit_reset(t_ns, unit)

    def apply(self, fault: Any) -> None:
        """Schedule a scenario fault (:mod:`hil_tests.scenario` dataclasses)."""
        kind = fault.kind
        if kind == "host_miss":
            self.host_miss(fault.at_ns, fault.periods)
        elif kind == "usb_corrupt":
            self.usb_corrupt(fault.at_ns, fault.duration_ns, fault.fraction)
        elif kind == "link_loss":
            self.link_loss(fault.at_ns, fault.duration_ns)
        elif kind in ROBOT_FAULTS:
            self.robot.apply(fault)
        else:
            raise ParameterError(f"unknown fault kind {kind!r}")

    # --- scripting API (virtual time) ------------------------------------------------------------
    def run_until_s(self, t_s: float) -> None:
        """Run to ``t_s`` seconds after the release (virtual time)."""
        self.run_until(int(round(t_s * 1e9)))

    def run_for_s(self, duration_s: float) -> None:
        """Run ``duration_s`` seconds of virtual time."""
        self.run_for(int(round(duration_s * 1e9)))

    def wait_for(self, predicate: Callable[[Testbench], bool], timeout_s: float,
                 check_every_s: float = 0.0005) -> float:
        """Run until ``predicate(bench)`` holds; return the virtual time (s since release).

        Raises :class:`lucy_hil.errors.SimTimeoutError` (virtual time, distinct from a
        wall-clock timeout) when it does not hold within ``timeout_s``.
        """
        start = time.perf_counter()
        t = self.sched.run_until_true(lambda: predicate(self), int(round(timeout_s * 1e9)),
                                      int(round(check_every_s * 1e9)))
        self.plant.advance_to(self.sched.now_ns)
        self.wall_s += time.perf_counter() - start
        return (t - self.t_release_ns) * 1e-9

    def unit(self, joint: str | int) -> JointUnit:
        """The joint unit driving ``joint`` (name or index)."""
        return self.units[self.joint_index(joint)]

    def in_safe_state(self, joint: str | int) -> bool:
        """Whether that joint's unit is in its safe state (ST_SAFE)."""
        return bool(self.unit(joint).status & regmap.ST_SAFE)

    def joint_angle_deg(self, joint: str | int) -> float:
        """The plant's true joint angle, degrees."""
        return math.degrees(self.plant.joint_angle_rad(self.joint_index(joint)))

    def tracking_error_deg(self, joint: str | int) -> float:
        """True joint angle minus the trajectory's, degrees, now."""
        k = self.joint_index(joint)
        q_des = self.host.trajectory.sample(max(0, self.t_ns) // PERIOD_NS)[0]
        des = self.plant.mechanics.joint_angles(q_des)[k]
        return math.degrees(self.plant.joint_angle_rad(k) - des)
