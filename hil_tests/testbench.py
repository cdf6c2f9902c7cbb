"""The testbench: plant, seven units, parallel bus, FX2 gateway, link and host on one clock.

Wiring (DESIGN.md, "Data path of one 500 us period"):

* every unit's ISR at its own phase and crystal (:meth:`JointUnit.next_isr_ns`):
  the plant is brought to the ISR's instant, the unit samples its pins
  (joint angle, muscle pressures; the sensor unit: ground force, centre of
  pressure, body angle) and its port change is handed to the plant at the
  instant the firmware writes it (the valves follow 1 ms later, in the plant);
* every 125 us the FX2 gateway's microframe moves USB packets and performs the
  parallel-bus word cycles into the DPRAMs;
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
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from bus import messages, regmap
from bus.link import open_link
from bus.link_emu import EmuLink
from bus.parallel_bus import ParallelBus
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import JointUnitParams, SensorUnitParams
from firmware_py.qdec import homing_offset
from firmware_py.sensor_unit import SensorPins, SensorUnit
from hil_tests.scheduler import (
    PRIO_BUS,
    PRIO_FAULT,
    PRIO_HOST,
    PRIO_UNIT_ISR,
    Scheduler,
)
from host_pc.cycle import HostConfig, HostController
from host_pc.delta_p import DeltaPUnit
from host_pc.gait import GaitParameters
from host_pc.link_io import link_error_count, setpoints_message, telemetry_from_message
from host_pc.trajectory import GaitPlanner
from lucy_hil.errors import ParameterError
from plant.joints import lucy_joints
from plant.params import PlantParams
from plant.plant import LucyPlant

if TYPE_CHECKING:
    from hil_tests.scenario import Scenario

PERIOD_NS = 500_000
MICROFRAME_NS = 125_000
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


@dataclass
class Probe:
    """Signals of one host period (the recorder's row)."""

    t_ns: int
    values: dict[str, Any]


class Testbench:
    """One wired, deterministic emulated robot + host; drive it with :meth:`run_for`."""

    __test__ = False  # not a pytest test class despite its name

    def __init__(self, spec: BenchSpec | None = None,
                 on_period: Callable[[Testbench, int], None] | None = None) -> None:
        self.spec = spec = spec or BenchSpec()
        if spec.configuration not in ("single_support", "suspended"):
            raise ParameterError(f"configuration must be single_support or suspended, "
                                 f"got {spec.configuration!r}")
        if not isinstance(self._open_link(spec.link_url), EmuLink):
            raise ParameterError(f"the in-process testbench needs an emu:// link, got "
                                 f"{spec.link_url!r} (real links: lucy-hil serve / run --link)")
        seeds = np.random.SeedSequence(spec.seed).spawn(regmap.N_UNITS + 2)
        self.sched = Scheduler()
        self.t_release_ns = PREROLL_NS
        self.estimated = spec.estimated or _paper_estimate(spec.plant)
        planner = GaitPlanner(self.estimated)
        if spec.configuration == "single_support":
            self.trajectory: Any = planner.single_support(spec.gait)
        else:
            pm = spec.pm_pa if isinstance(spec.pm_pa, float) else min(spec.pm_pa)
            self.trajectory = planner.suspended(spec.gait, spec.cycles, pm)
        host_cfg = spec.host or HostConfig(pm_pa=spec.pm_pa)
        self.host = HostController(self.trajectory, self.estimated, host_cfg)
        self.duration_ns = int(round((spec.duration_s if spec.duration_s is not None
                                      else self.trajectory.duration_s) * 1e9))
        # --- plant, held at the trajectory's initial state ----------------------------
        q0, w0, wd0 = self.host.trajectory.sample(0)
        self.plant = LucyPlant(spec.plant, spec.configuration)  # type: ignore[arg-type]
        mech = self.plant.mechanics
        angles0 = mech.joint_angles(q0)
        tau0 = mech.joint_torques(mech.inverse_dynamics(q0, w0, wd0))
        pre = DeltaPUnit(lucy_joints(spec.plant), spec.pm_pa,
                         spec.plant.muscle.max_gauge_pa).compute(angles0, tau0)
        p0 = np.empty(12)
        p0[0::2], p0[1::2] = pre.p1_des_pa, pre.p2_des_pa
        self.plant.reset(angles0, p0, mech.joint_rates(w0))
        self.plant._flags[1] = 1.0  # held (frozen mechanics) until the release
        # --- units and bus ------------------------------------------------------------
        phase_rng = np.random.default_rng(seeds[-1])
        self.units: list[JointUnit] = []
        for k in range(regmap.N_JOINT_UNITS):
            params = replace(spec.unit, cpu=replace(spec.unit.cpu,
                                                    crystal_ppm=spec.crystal_ppm[k]))
            self.units.append(JointUnit(params, k, np.random.default_rng(seeds[k]),
                                        first_isr_ns=int(phase_rng.integers(0, PERIOD_NS))))
        sparams = replace(spec.sensor, cpu=replace(spec.sensor.cpu,
                                                   crystal_ppm=spec.crystal_ppm[6]))
        self.sensor = SensorUnit(sparams, np.random.default_rng(seeds[6]),
                                 first_isr_ns=int(phase_rng.integers(0, PERIOD_NS)))
        self.bus = ParallelBus([u.dpram for u in self.units] + [self.sensor.dpram])
        self.link: EmuLink = self._open_link(spec.link_url)  # type: ignore[assignment]
        self.gateway = self.link.gateway
        self._pins = [JointPins() for _ in self.units]
        self._atm = spec.plant.pneumatics.atmosphere_pa
        self.on_period = on_period
        # --- host-side state ---------------------------------------------------------------
        self.host_skip_periods = 0  # fault: periods the host misses from now on
        self.host_missed = 0
        self.last_cycle_stats: Any = None
        self.pending_setpoints: Any = None
        self.probes: list[Probe] = []
        self.events: list[tuple[int, str]] = []
        self.wall_s = 0.0
        self.corrupted_packets = 0
        self._schedule(angles0)

    @staticmethod
    def _open_link(url: str) -> Any:
        return open_link(url)

    # --- wiring ----------------------------------------------------------------------------
    def _schedule(self, angles0: np.ndarray) -> None:
        s = self.sched
        for unit, pins in zip(self.units, self._pins, strict=True):
            s.at(unit.next_isr_ns(), self._make_isr(unit, pins), PRIO_UNIT_ISR)
        s.at(self.sensor.next_isr_ns(), self._sensor_isr, PRIO_UNIT_ISR)
        s.every(0, MICROFRAME_NS, lambda t: self.gateway.microframe(t, self.bus), PRIO_BUS)
        # Start-up: configuration with the homing offsets, then setpoints that clear reset.
        enc = self.spec.unit.encoder
        ctrl = self.spec.unit.control
        cfg = tuple(messages.JointConfig(ctrl.kp_q8, ctrl.ki_q12, ctrl.bb_close_mbar,
                                         ctrl.bb_one_mbar, ctrl.bb_all_mbar,
                                         ctrl.safe_timeout_periods,
                                         homing_offset(float(a), enc), ctrl.p_max_mbar)
                    for a in angles0)
        self.host.unit_configs = list(cfg)
        s.at(0, lambda t: self.link.send(messages.Config(cfg)), PRIO_HOST)
        s.at(2 * PERIOD_NS, self._startup_setpoints, PRIO_HOST)
        s.at(self.t_release_ns, self._release, PRIO_FAULT)
        s.every(self.t_release_ns, PERIOD_NS, self._host_cycle, PRIO_HOST)

    def _make_isr(self, unit: JointUnit, pins: JointPins) -> Callable[[int], None]:
        plant = self.plant
        k = unit.unit
        atm = self._atm

        def isr(t: int) -> None:
            plant.advance_to(t)
            pins.angle_rad = plant.joint_angle_rad(k)
            p = plant.x[12 + 2 * k: 14 + 2 * k]
            pins.p1_abs_pa = float(p[0]) + atm
            pins.p2_abs_pa = float(p[1]) + atm
            port, t_port = unit.isr(t, pins)
            plant.command_valves(max(t_port, plant.t_ns), k, port)
            self.sched.at(unit.next_isr_ns(), isr, PRIO_UNIT_ISR)

        return isr

    def _sensor_isr(self, t: int) -> None:
        self.plant.advance_to(t)
        self.sensor.isr(t, SensorPins(*self.plant.sensor_values()))
        self.sched.at(self.sensor.next_isr_ns(), self._sensor_isr, PRIO_UNIT_ISR)

    def _startup_setpoints(self, t: int) -> None:
        """The host's start-up: hold the initial pose's pressures and clear the reset."""
        host = self.host
        q0, w0, wd0 = host.trajectory.sample(0)
        mech = host.mechanics
        angles = mech.joint_angles(q0)
        tau = mech.joint_torques(mech.inverse_dynamics(q0, w0, wd0))
        out = host.delta_p.compute(angles, tau)
        flags = regmap.SPF_ENABLE | regmap.SPF_PI_ENABLE | regmap.SPF_RESET_FAULTS
        counts = np.rint(angles / regmap.RAD_PER_COUNT).astype(int)
        sp = messages.Setpoints(tuple(
            messages.JointSetpoint(flags, int(counts[i]),
                                   int(round(host.delta_p.pm_pa[i] / regmap.PA_PER_MBAR)),
                                   int(round(out.dp_pa[i] / regmap.PA_PER_MBAR)))
            for i in range(regmap.N_JOINT_UNITS)))
        self.link.send(sp)

    def _release(self, t: int) -> None:
        self.plant.advance_to(t)
        self.plant._flags[1] = 0.0
        self.events.append((t - self.t_release_ns, "release"))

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
        self.sched.at(t_ns + self.t_release_ns, lambda t: action(t - self.t_release_ns),
                      PRIO_FAULT)

    def _event(self, t_ns: int, text: str) -> None:
        self.events.append((t_ns, text))

    def joint_index(self, joint: str | int) -> int:
        """Unit index of a joint named as in the reports (or an index 0..5)."""
        names = self.plant.mechanics.joint_names
        if isinstance(joint, int) and 0 <= joint < len(names):
            return joint
        if joint in names:
            return names.index(joint)  # type: ignore[arg-type]
        raise ParameterError(f"unknown joint {joint!r}; valid: {', '.join(names)}")

    def host_miss(self, t_ns: int, periods: int) -> None:
        """The host misses ``periods`` consecutive periods (sends nothing)."""
        def act(t: int) -> None:
            self.host_skip_periods += periods
            self._event(t, f"host misses {periods} periods")
        self.at(t_ns, act)

    def _set_usb_fault(self, t_ns: int, duration_ns: int, hook: Callable[..., bytes | None],
                       text: str) -> None:
        def start(t: int) -> None:
            self.link.channel.fault = hook
            self._event(t, text)

        def stop(t: int) -> None:
            self.link.channel.fault = None
            self._event(t, text + ": over")
        self.at(t_ns, start)
        self.at(t_ns + duration_ns, stop)

    def link_loss(self, t_ns: int, duration_ns: int) -> None:
        """Every USB packet lost (both directions) for ``duration_ns``."""
        self._set_usb_fault(t_ns, duration_ns, lambda d, pkt, t: None,
                            f"link lost for {duration_ns / 1e6:g} ms")

    def usb_corrupt(self, t_ns: int, duration_ns: int, fraction: float) -> None:
        """A ``fraction`` of USB packets get one bit flipped (seeded)."""
        if not 0.0 <= fraction <= 1.0:
            raise ParameterError(f"fraction must be within 0..1, got {fraction}")
        rng = np.random.default_rng(np.random.SeedSequence([self.spec.seed, 0xC0DE]))

        def hook(direction: str, pkt: bytes, t: int) -> bytes | None:
            if not pkt or rng.random() >= fraction:
                return pkt
            data = bytearray(pkt)
            bit = int(rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
            self.corrupted_packets += 1
            return bytes(data)
        self.corrupted_packets = 0
        self._set_usb_fault(t_ns, duration_ns, hook,
                            f"{fraction:.1%} of USB packets corrupted")

    def valve_stuck_open(self, t_ns: int, joint: str | int, port_mask: int,
                         duration_ns: int | None = None) -> None:
        """Valves of a joint unit's port (``port_mask``, bus.regmap layout) stuck open."""
        k = self.joint_index(joint)
        name = self.plant.mechanics.joint_names[k]

        def act(t: int) -> None:
            self.units[k].faults.valve_stuck_open_mask |= port_mask
            self._event(t, f"{name} valves 0x{port_mask:03x} stuck open")

        def release(t: int) -> None:
            self.units[k].faults.valve_stuck_open_mask &= ~port_mask
            self._event(t, f"{name} valves 0x{port_mask:03x} free again")
        self.at(t_ns, act)
        if duration_ns is not None:
            self.at(t_ns + duration_ns, release)

    def sensor_stuck(self, t_ns: int, joint: str | int, channel: int, code: int,
                     duration_ns: int | None = None) -> None:
        """Pressure channel ``channel`` (0: muscle 1, 1: muscle 2) stuck at ADC ``code``."""
        k = self.joint_index(joint)
        name = self.plant.mechanics.joint_names[k]

        def act(t: int) -> None:
            self.units[k].faults.stick_sensor(channel, code)
            self._event(t, f"{name} pressure sensor {channel + 1} stuck at code {code}")

        def release(t: int) -> None:
            self.units[k].faults.stick_sensor(channel, None)
            self._event(t, f"{name} pressure sensor {channel + 1} released")
        self.at(t_ns, act)
        if duration_ns is not None:
            self.at(t_ns + duration_ns, release)

    def supply_drop(self, t_ns: int, to_pa: float, ramp_ns: int = 0) -> None:
        """The supply pressure falls to ``to_pa`` gauge (linearly over ``ramp_ns``, 1 ms steps)."""
        def act(t: int) -> None:
            start = self.plant.supply_gauge_pa
            steps = max(1, ramp_ns // 1_000_000)
            for i in range(1, steps + 1):
                when = self.sched.now_ns + (ramp_ns * i) // steps
                self.plant.set_supply_pressure(when, start + (to_pa - start) * i / steps)
            self._event(t, f"supply falls to {to_pa / 1e5:.2f} bar")
        self.at(t_ns, act)

    def encoder_glitch(self, t_ns: int, joint: str | int, counts: int) -> None:
        """``counts`` spurious encoder flanks on a joint."""
        k = self.joint_index(joint)

        def act(t: int) -> None:
            self.units[k].faults.glitch_encoder(counts)
            self._event(t, f"{self.plant.mechanics.joint_names[k]} encoder glitch {counts:+d}")
        self.at(t_ns, act)

    def unit_reset(self, t_ns: int, unit: str | int) -> None:
        """A unit resets (hardware reset, reboot, ST_RESET); ``unit``: joint or "sensor"."""
        target: JointUnit | SensorUnit
        if unit in ("sensor", regmap.SENSOR_UNIT_INDEX):
            target, name = self.sensor, "sensor"
        else:
            k = self.joint_index(unit)
            target, name = self.units[k], self.plant.mechanics.joint_names[k]

        def act(t: int) -> None:
            target.reset(self.sched.now_ns)
            self._event(t, f"{name} unit reset")
        self.at(t_ns, act)

    def apply(self, fault: Any) -> None:
        """Schedule a scenario fault (:mod:`hil_tests.scenario` dataclasses)."""
        kind = fault.kind
        if kind == "host_miss":
            self.host_miss(fault.at_ns, fault.periods)
        elif kind == "usb_corrupt":
            self.usb_corrupt(fault.at_ns, fault.duration_ns, fault.fraction)
        elif kind == "link_loss":
            self.link_loss(fault.at_ns, fault.duration_ns)
        elif kind == "valve_stuck_open":
            self.valve_stuck_open(fault.at_ns, fault.joint_index, fault.port_mask,
                                  fault.duration_ns)
        elif kind == "sensor_stuck":
            self.sensor_stuck(fault.at_ns, fault.joint_index, fault.muscle_channel,
                              fault.adc_code(self.spec.unit.adc), fault.duration_ns)
        elif kind == "supply_drop":
            self.supply_drop(fault.at_ns, fault.to_gauge_pa, fault.ramp_ns)
        elif kind == "encoder_glitch":
            self.encoder_glitch(fault.at_ns, fault.joint_index, fault.counts)
        elif kind == "unit_reset":
            self.unit_reset(fault.at_ns, fault.unit_index)
        elif kind == "crystal_error":
            pass  # built into the unit's clock (BenchSpec.crystal_ppm)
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
