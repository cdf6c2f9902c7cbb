"""The plant between two RK4 steps: the step's continuous extension (plant.inputs.advance).

The plant (LucyPlant; the walking plant, last test) takes its RK4 steps on the 50 us
grid, ending one early only where an input
changes; at an instant inside a step its state is the step's continuous extension of
order 3 (plant.integrator.dense_output). Checked here: looking at the plant (advancing
it to instants inside steps, as the units' ISRs and probes do) changes none of its
steps; the extension is the step's own (its error against the step ended there shrinks
16-fold per halved step, a fourth-order local error, and it keeps the air-mass balance);
an input changing inside a step ends that step exactly there, and a state set from
outside starts a step of its own.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from plant.inputs import CK_STEP_NS
from plant.integrator import (
    IN_STEP,
    IX_DRAWN,
    IX_EXHAUSTED,
    IX_M,
    IX_P,
    IX_Q,
    IX_W,
    rk4_advance_packed,
)
from plant.params import PlantParams
from plant.plant import LucyPlant

STEP_NS = 50_000


def _plant(delay_ns: int | None = None) -> LucyPlant:
    params = PlantParams.default()
    if delay_ns is not None:
        params = dataclasses.replace(params, valves=dataclasses.replace(params.valves,
                                                                        delay_ns=delay_ns))
    plant = LucyPlant(params)
    plant.release()
    return plant


def _commands(seed: int, n: int, t_end_ns: int) -> list[tuple[int, int, int]]:
    """``n`` valve commands ``(t_ns, joint, port)`` at random instants (off the grid)."""
    rng = np.random.default_rng(seed)
    times = np.sort(rng.integers(1, t_end_ns, n))
    return [(int(t), int(rng.integers(0, 6)), int(rng.integers(0, 4096))) for t in times]


def _run(commands: list[tuple[int, int, int]], looks: list[int], t_end_ns: int,
         ) -> tuple[LucyPlant, dict[int, np.ndarray]]:
    """A plant given ``commands``, advanced to each command's instant, each grid point and
    each of ``looks``; its states at the grid points and the commands' instants."""
    plant = _plant()
    due = {t: (j, port) for t, j, port in commands}
    instants = sorted(set(range(0, t_end_ns + 1, STEP_NS)) | set(due) | set(looks))
    states = {}
    for t in instants:
        plant.advance_to(t)
        if t in due:
            plant.command_valves(t, *due[t])
        if t % STEP_NS == 0 or t in due:
            states[t] = plant.x.copy()
    return plant, states


def test_looking_at_the_plant_changes_none_of_its_steps() -> None:
    t_end = 30_000_000
    commands = _commands(7, 240, t_end)
    plain, want = _run(commands, [], t_end)
    looks = [int(t) for t in np.random.default_rng(8).integers(0, t_end, 3000)]
    looked, got = _run(commands, looks, t_end)
    assert want.keys() == got.keys()
    for t in want:
        assert np.array_equal(want[t], got[t]), t
    assert looked.steps == plain.steps
    # the valves really switched off the grid: steps ended early there
    assert plain.steps > t_end // STEP_NS
    assert int(plain.valve_switches.sum()) > 100


def _extension_error(step_ns: int, frac: float) -> tuple[float, float]:
    """(max |angle error| rad, max |pressure error| Pa) of the state ``frac`` into a step
    of ``step_ns`` against the step ended there (the RK4 from the step's start)."""
    plant = _plant()
    plant._packed[IN_STEP] = float(step_ns)
    for j in range(6):
        plant.command_valves(0, j, 0b000011 << (6 * (j % 2)))  # one muscle filling per joint
    t0 = 40_000_000  # on every step's grid
    plant.advance_to(t0)
    start = plant.x.copy()
    t = t0 + int(frac * step_ns)
    plant.advance_to(t)
    ended = start.copy()
    rk4_advance_packed(ended, t0, t, plant._packed, plant._packed_c)
    d = plant.x - ended
    return float(np.abs(d[IX_Q]).max()), float(np.abs(d[IX_P]).max())


def test_the_extension_is_the_steps_own_of_fourth_order_local_error() -> None:
    for frac in (0.21, 0.5, 0.83):
        errors = [_extension_error(s, frac) for s in (200_000, 100_000, 50_000)]
        for (q_big, p_big), (q_small, p_small) in zip(errors[:-1], errors[1:], strict=True):
            assert 12.0 < q_big / q_small < 20.0, (frac, errors)
            assert 12.0 < p_big / p_small < 20.0, (frac, errors)
        q50, p50 = errors[-1]
        # at the plant's own step: far below an encoder count (0.045 deg) or an ADC step
        assert q50 < 1e-11 and p50 < 1e-6, errors


def test_the_extension_keeps_the_air_mass_balance() -> None:
    plant = _plant()
    for t, j, port in _commands(3, 60, 20_000_000):
        plant.advance_to(t)
        plant.command_valves(t, j, port)
    m0 = plant.x[IX_M] - plant.x[IX_DRAWN] + plant.x[IX_EXHAUSTED]
    for t in np.sort(np.random.default_rng(4).integers(20_000_001, 40_000_000, 400)):
        plant.advance_to(int(t))
        assert plant._clock[CK_STEP_NS] <= t
        balance = plant.x[IX_M] - plant.x[IX_DRAWN] + plant.x[IX_EXHAUSTED]
        assert np.allclose(balance, m0, rtol=1e-12, atol=0.0)
    assert np.abs(plant.x[IX_DRAWN]).max() > 1e-5  # air did move


def test_an_input_due_inside_a_step_ends_the_step_there() -> None:
    plant = _plant(delay_ns=0)  # a command takes effect at its own instant
    plant.advance_to(10_000_000)
    t = 10_000_000 + 17_321  # inside the step 10.00..10.05 ms
    plant.advance_to(t)
    assert plant._clock[CK_STEP_NS] == 10_000_000
    seen = plant.x.copy()
    plant.command_valves(t, 2, 0b000011)
    plant.advance_to(10_050_000)
    # the state seen at t starts a step to the grid point, with the new inputs
    want = seen.copy()
    rk4_advance_packed(want, t, 10_050_000, plant._packed, plant._packed_c)
    assert np.array_equal(plant.x, want)
    assert plant.valve_ports()[2] == 0b000011


def test_a_state_set_inside_a_step_starts_a_step_of_its_own() -> None:
    plant = _plant()
    plant.advance_to(5_000_000)
    plant.advance_to(5_031_000)  # inside a step
    plant.x[IX_W] += 0.2
    set_state = plant.x.copy()
    plant.advance_to(6_000_000)
    other = _plant()
    other.advance_to(5_000_000)
    other.t_ns = 5_031_000
    other.x[:] = set_state
    other.advance_to(6_000_000)
    assert np.array_equal(plant.x, other.x)
    # and not the step finished from before the state was set
    finished = _plant()
    finished.advance_to(5_000_000)
    finished.advance_to(5_031_000)
    finished.advance_to(6_000_000)
    assert not np.allclose(finished.x[IX_W], plant.x[IX_W], rtol=0, atol=1e-3)


def test_another_rk4_call_on_the_plants_vectors_leaves_its_step_alone() -> None:
    """A step taken elsewhere on the plant's packed vectors (a benchmark's, a test's)
    between two looks inside one step changes nothing of the plant's."""
    def run(meddle: bool) -> np.ndarray:
        plant = _plant()
        for j in range(6):
            plant.command_valves(0, j, 0b000011 << (6 * (j % 2)))
        plant.advance_to(3_000_000)
        plant.advance_to(3_012_345)  # inside a step: the step taken, its stages kept
        if meddle:
            other = plant.x + 0.01
            rk4_advance_packed(other, 0, 50_000, plant._packed, plant._packed_c)
        plant.advance_to(3_031_000)  # the same step's extension again
        seen = plant.x.copy()
        plant.advance_to(4_000_000)
        return np.concatenate([seen, plant.x])

    assert np.array_equal(run(False), run(True))


def test_the_walking_plant_too_is_not_changed_by_looking_at_it() -> None:
    """The walking plant's steps on the floor (contacts, the fall check at each step's
    end) are the same whether or not it is looked at inside its steps."""
    from plant.walking import WalkingPlant

    def run(looks: list[int]) -> tuple[dict[int, np.ndarray], int, str | None, int | None]:
        plant = WalkingPlant()
        plant.release()
        due = {t: (j, port) for t, j, port in _commands(11, 80, 200_000_000)}
        states = {}
        for t in sorted(set(range(0, 200_000_001, STEP_NS)) | set(due) | set(looks)):
            plant.advance_to(t)
            if t in due:
                plant.command_valves(t, *due[t])
            if t % STEP_NS == 0:
                states[t] = plant.x.copy()
        return states, plant.steps, plant.fallen, plant.fall_time_ns

    want, steps, fallen, fall_t = run([])
    got, steps2, fallen2, fall_t2 = run([int(t) for t in np.random.default_rng(12).integers(
        0, 200_000_000, 2000)])
    assert all(np.array_equal(want[t], got[t]) for t in want)
    assert (steps2, fallen2, fall_t2) == (steps, fallen, fall_t)
    assert steps > 200_000_000 // STEP_NS  # valves switched off the grid
