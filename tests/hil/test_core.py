"""The robot core (hil_tests/core.py): the joint units' ISRs and the plant in one
compiled span give the same bytes as an event per ISR, faults included."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import plant.plant as plant_module
from bus import regmap
from firmware_py.adc import NOISE_BLOCK
from firmware_py.cpu import C_ISR_COUNT
from hil_tests.core import RobotCore, supports
from hil_tests.robot import EmulatedRobot
from hil_tests.runner import build_bench
from hil_tests.scenario import load_scenario
from hil_tests.scheduler import PRIO_BUS, PRIO_FAULT, Scheduler
from hil_tests.spec import PREROLL_NS, BenchSpec, plan_trajectory
from hil_tests.testbench import Testbench
from lucy_hil.errors import ParameterError
from plant.plant import LucyPlant

SCENARIOS = Path(__file__).parents[2] / "hil_tests" / "scenarios"


def _state(bench: Testbench) -> dict[str, np.ndarray]:
    """Everything the robot side holds: the plant's state and inputs, every unit's
    state, clock and DPRAM, the recorded signals."""
    out = {"plant x": bench.plant.x.copy()}
    for i, a in enumerate(bench.plant._inputs):  # type: ignore[attr-defined]
        out[f"plant inputs {i}"] = a.copy()
    for unit in bench.robot.all_units:
        out[f"unit {unit.unit} state"] = unit._s.copy()
        out[f"unit {unit.unit} dpram"] = unit.dpram.mem.copy()
        out[f"unit {unit.unit} clock"] = unit.clock.state.copy()
    if bench.recording is not None:
        for name, arr in bench.recording.recorder.as_arrays().items():
            out[f"signal {name}"] = np.asarray(arr).copy()
    return out


def _differences(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not np.array_equal(a[k], b[k], equal_nan=True)]


def _both(scenario: str, until_s: float) -> tuple[Testbench, Testbench]:
    benches = []
    for core in (True, False):
        bench = build_bench(load_scenario(SCENARIOS / f"{scenario}.toml"), compiled_core=core)
        assert (bench.robot.core is not None) is core
        bench.sched.run_until(int(min(until_s * 1e9, bench.duration_ns)))
        benches.append(bench)
    return benches[0], benches[1]


@pytest.mark.parametrize("scenario", ["paper_single_support", "fault_unit_reset",
                                      "fault_valve_stuck_open", "fault_supply_drop_4bar",
                                      "fault_encoder_glitch_20", "fault_sensor_stuck_low",
                                      "fault_crystal_100ppm", "air_walk", "walk_ground"])
def test_the_span_gives_the_bytes_of_an_event_per_isr(scenario: str) -> None:
    core, events = _both(scenario, 0.4)
    assert core.sched.now_ns == events.sched.now_ns
    assert _differences(_state(core), _state(events)) == []
    # the core ran: fewer scheduler events, several ISRs per span on the whole; the
    # sensor unit in it but on the walking plant (its feet are the plant's own)
    robot = core.robot
    assert robot.core is not None
    assert (robot.core.sensor is None) is (scenario == "walk_ground")
    isrs = sum(int(u.clock.state[C_ISR_COUNT]) for u in robot.all_units)
    assert core.sched.events_run < events.sched.events_run
    assert 0 < robot.core.spans < isrs


@pytest.mark.parametrize("scenario", ["paper_single_support", "fault_usb_corrupt_1pct",
                                      "fault_link_loss_50ms", "fault_host_miss_10",
                                      "fault_unit_reset"])
def test_only_the_microframes_with_work_give_the_bytes_of_every_microframe(
        scenario: str) -> None:
    """The FX2 gateway's turns only where it has anything to do (bus.fx2's
    next_turn_ns, woken by the host's requests) against a turn every 125 us."""
    benches = []
    for each in (False, True):
        bench = build_bench(load_scenario(SCENARIOS / f"{scenario}.toml"),
                            every_microframe=each)
        bench.sched.run_until(int(min(0.3e9, bench.duration_ns)))
        benches.append(bench)
    sparse, every = benches
    assert _differences(_state(sparse), _state(every)) == []
    for a, b in ((sparse.link.stats, every.link.stats),
                 (sparse.gateway.stats, every.gateway.stats),
                 (sparse.gateway.usb_stats, every.gateway.usb_stats)):
        assert a.as_dict() == b.as_dict()
    assert sparse.pair.figures() == every.pair.figures()
    # the sparse turns ran: about two microframes in four at 2 kHz were left out
    skipped = every.sched.events_run - sparse.sched.events_run
    assert skipped > 0.4 * every.gateway.usb_stats.microframes


def test_a_request_between_two_runs_moves_at_the_next_microframe() -> None:
    """A request queued between two ``run_until`` calls (a script's) at a microframe's
    instant: that microframe ran, so the request moves at the next one, as with a
    turn every microframe (before the release: nothing else is sent then)."""
    mf = 125_000
    seen = []
    for each in (False, True):
        bench = Testbench(BenchSpec(), record=False, every_microframe=each)
        usb = bench.gateway.usb_stats
        bench.sched.run_until(3 * mf)
        n0 = usb.transfers_to_fx2
        bench.link.send(bench.host.hold_setpoints())
        bench.sched.run_until(4 * mf - 1)
        early = usb.transfers_to_fx2 - n0
        bench.sched.run_until(4 * mf)
        seen.append((early, usb.transfers_to_fx2 - n0, usb.microframes))
    assert seen[0] == seen[1] == (0, 1, 5)


def test_a_new_noise_block_inside_a_span() -> None:
    """Past 2048 ISRs a unit draws its second noise block (the first at its first ISR)."""
    t_s = (NOISE_BLOCK // 2 + 10) * 500e-6
    benches = []
    for core in (True, False):
        bench = Testbench(BenchSpec(), record=False, compiled_core=core)
        bench.sched.run_until(int(t_s * 1e9))
        benches.append(bench)
    assert all(int(u.clock.state[C_ISR_COUNT]) > NOISE_BLOCK // 2 for u in benches[0].units)
    assert _differences(_state(benches[0]), _state(benches[1])) == []


def test_a_full_valve_queue_grows_inside_a_span(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(plant_module, "QUEUE_CAPACITY", 1)
    core, events = _both("paper_single_support", 0.15)
    assert core.plant._queue.shape[1] > 1  # type: ignore[attr-defined]
    assert _differences(_state(core), _state(events)) == []


def _robot(core: bool) -> tuple[EmulatedRobot, Scheduler]:
    spec = BenchSpec()
    sched = Scheduler()
    robot = EmulatedRobot(spec, sched, plan_trajectory(spec).sample(0), lambda t, bus: None,
                          t_release_ns=PREROLL_NS, compiled_core=core)
    return robot, sched


@pytest.mark.parametrize("core", [True, False])
def test_a_fault_at_an_isr_instant_acts_before_the_isr(core: bool) -> None:
    robot, sched = _robot(core)
    unit = robot.units[2]
    sched.run_until(PREROLL_NS)
    t_isr = unit.next_isr_ns()
    codes = []
    sched.at(t_isr, lambda t: unit.faults.stick_sensor(0, 17), PRIO_FAULT)
    sched.at(t_isr, lambda t: codes.append(unit.dpram.peek(regmap.TM_P1_CODE)), PRIO_BUS)
    sched.run_until(t_isr + 1000)
    assert codes == [17]  # the ISR at the fault's instant converted with the fault


@pytest.mark.parametrize("core", [True, False])
def test_a_reset_re_arms_the_span_at_the_units_boot(core: bool) -> None:
    robot, sched = _robot(core)
    unit = robot.units[4]
    sched.run_until(PREROLL_NS + 5_000_000)
    before = int(unit.clock.state[C_ISR_COUNT])
    t_reset = sched.now_ns + 1
    sched.at(t_reset, unit.reset, PRIO_FAULT)
    boot = unit.params.cpu.boot_ns
    sched.run_until(t_reset + boot - 1)
    assert int(unit.clock.state[C_ISR_COUNT]) == before  # nothing runs while the unit boots
    sched.run_until(t_reset + boot)
    assert unit.status & regmap.ST_RESET and int(unit.clock.state[C_ISR_COUNT]) == before + 1


def test_run_until_stops_the_span_at_its_end() -> None:
    """A span never runs an ISR past the end of the scheduler's run: a script may
    change a fault between two run_until calls."""
    robot, sched = _robot(True)
    unit = robot.units[0]
    sched.run_until(PREROLL_NS)
    t_isr = unit.next_isr_ns()
    sched.run_until(t_isr - 1)
    assert unit.next_isr_ns() == t_isr  # not run yet
    unit.faults.stick_sensor(1, 4000)
    sched.run_until(t_isr)
    assert unit.dpram.peek(regmap.TM_P2_CODE) == 4000


def test_only_a_plant_with_lucys_pins_and_valves_joins_the_span() -> None:
    class OtherPins(LucyPlant):
        def joint_pins(self, joint: int) -> tuple[float, float, float]:
            return super().joint_pins(joint)

    robot, _ = _robot(True)
    assert robot.core is not None and supports(robot.plant, robot.units)
    assert not supports(OtherPins(), robot.units)
    assert not supports(robot.plant, robot.units[::-1])
    with pytest.raises(ParameterError, match="compiled core"):
        RobotCore(robot.units, OtherPins(), Scheduler())


def test_a_span_refuses_to_take_the_plant_back_in_time() -> None:
    robot, sched = _robot(True)
    sched.run_until(PREROLL_NS)
    robot.plant.advance_to(robot.units[0].next_isr_ns() + 50_000)  # the plant ahead
    with pytest.raises(ParameterError, match="back in time"):
        sched.run_until(PREROLL_NS + 1_000_000)
