"""Thermodynamics (eqs. 12-16), ISO 6358 flow (eqs. 13-14) and the valve delay."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import regmap
from plant.params import PA_PER_BAR, PlantParams
from plant.plant import LucyPlant
from plant.pneumatics import flow_shape, pneumatic_vector, valve_mass_flow

PARAMS = PlantParams.default()
PV = pneumatic_vector(PARAMS.pneumatics, PARAMS.valves)
B = PARAMS.valves.critical_ratio
X_LAM = PARAMS.valves.laminar_ratio
POSE = np.radians([3.0, 25.0, -12.0, -18.0, 30.0, 0.0])
ONE_INLET_M1 = 0b000001  # muscle 1, one inlet
ONE_OUTLET_M1 = 0b000100


def test_flow_is_continuous_at_the_choke_ratio_and_the_laminar_end() -> None:
    for x0 in (B, X_LAM):
        lo, hi = flow_shape(x0 - 1e-12, PV), flow_shape(x0 + 1e-12, PV)
        assert abs(lo - hi) < 1e-6
    assert flow_shape(1.0, PV) == 0.0
    assert flow_shape(0.0, PV) == 1.0
    xs = np.linspace(0.0, 1.0, 20001)
    phi = np.array([flow_shape(x, PV) for x in xs])
    assert np.all(np.diff(phi) <= 1e-15)  # monotone: more back-pressure, less flow


def test_choked_flow_is_the_iso_formula() -> None:
    v = PARAMS.valves
    p_up = 7.0e5
    expected = v.conductance_m3_per_s_pa * v.rho0_kg_per_m3 * p_up  # T_up = T_ref
    assert valve_mass_flow(p_up, 0.1 * p_up, 293.15, PV) == pytest.approx(expected, rel=1e-12)
    # 180 Std.l/min (Matrix 821) at ~6 bar upstream, into the atmosphere
    std_l_per_min = valve_mass_flow(7.0e5, 1.013e5, 293.15, PV) / v.rho0_kg_per_m3 * 60e3
    assert 100 < std_l_per_min < 200


def test_valve_bit_layout_matches_the_register_map() -> None:
    plant = LucyPlant()
    for port in range(1 << 12):
        plant._apply_port(3, port)  # the compiled valve line's own counting
        n_in, n_out = plant.valve_counts_open()
        i1, o1, i2, o2 = n_in[6], n_out[6], n_in[7], n_out[7]
        g1, g2 = regmap.muscle_valve_bits(port, 0), regmap.muscle_valve_bits(port, 1)
        assert i1 == bin(g1 & regmap.INLET_MASK).count("1")
        assert o1 == bin(g1 & regmap.OUTLET_MASK).count("1")
        assert i2 == bin(g2 & regmap.INLET_MASK).count("1")
        assert o2 == bin(g2 & regmap.OUTLET_MASK).count("1")
    assert regmap.N_INLETS == PARAMS.valves.inlets_per_muscle
    assert regmap.N_OUTLETS == PARAMS.valves.outlets_per_muscle


def test_closed_chamber_follows_the_polytrope_while_the_joint_moves() -> None:
    """Valves closed: (P_atm + p) V^n is constant (eq. 12 with no flow)."""
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=np.linspace(0.5e5, 3e5, 12))
    n = PARAMS.pneumatics.polytropic_n
    atm = PARAMS.pneumatics.atmosphere_pa

    def invariant() -> np.ndarray:
        return (atm + plant.gauge_pressures_pa()) * plant.muscle_volumes_m3() ** n

    c0 = invariant()
    v0 = plant.muscle_volumes_m3()
    plant.advance_to(300_000_000)
    assert np.abs(plant.muscle_volumes_m3() / v0 - 1).max() > 0.01  # the joints really moved
    assert np.abs(invariant() / c0 - 1).max() < 1e-6


def test_mass_balance_with_switching_valves() -> None:
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.5e5)
    rng = np.random.default_rng(7)
    m0 = plant.air_masses_kg().sum()
    t = 0
    for _ in range(200):
        t += int(rng.integers(100_000, 700_000))
        plant.command_valves(t, int(rng.integers(0, 6)), int(rng.integers(0, 1 << 12)))
        plant.advance_to(t)
    plant.advance_to(t + 2_000_000)
    flows = plant.air_drawn_kg - plant.air_exhausted_kg
    change = plant.air_masses_kg().sum() - m0
    assert plant.air_drawn_kg > 1e-4  # air really flowed
    assert abs(change - flows) <= 1e-9 * (plant.air_drawn_kg + abs(plant.air_exhausted_kg))


def test_per_muscle_air_drawn_sums_to_the_total_and_balances_each_muscle() -> None:
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.5e5)
    rng = np.random.default_rng(8)
    m0 = plant.air_masses_kg()
    t = 0
    for _ in range(300):
        t += int(rng.integers(100_000, 700_000))
        plant.command_valves(t, int(rng.integers(0, 6)), int(rng.integers(0, 1 << 12)))
        plant.advance_to(t)
    plant.advance_to(t + 2_000_000)
    drawn = plant.air_drawn_muscles_kg()
    exhausted = plant.air_exhausted_muscles_kg()
    assert drawn.shape == (12,) and exhausted.shape == (12,)
    assert np.count_nonzero(drawn > 1e-6) >= 10  # nearly every muscle really drew air
    assert len(set(np.round(drawn, 9))) == 12  # and each its own amount
    scale = plant.air_drawn_kg + plant.air_exhausted_kg
    assert abs(drawn.sum() - plant.air_drawn_kg) <= 1e-12 * scale
    assert abs(exhausted.sum() - plant.air_exhausted_kg) <= 1e-12 * scale
    change = plant.air_masses_kg() - m0
    assert np.abs(change - (drawn - exhausted)).max() <= 1e-9 * scale
    # a closed muscle draws nothing: only joint 0's muscle 1 gets an inlet
    quiet = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.0e5, frozen=True)
    quiet.command_valves(0, 0, ONE_INLET_M1)
    quiet.advance_to(5_000_000)
    drawn = quiet.air_drawn_muscles_kg()
    assert drawn[0] > 0.0 and np.all(drawn[1:] == 0.0)
    assert drawn[0] == quiet.air_drawn_kg


@pytest.mark.parametrize("p0_gauge_pa", [0.0, -0.7e5])
def test_choked_filling_of_a_fixed_volume_matches_the_analytic_time(p0_gauge_pa: float) -> None:
    """One inlet into a fixed volume: while choked, dP/dt = n r T_sup m_dot* / V exactly."""
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=p0_gauge_pa, frozen=True)
    pn, v = PARAMS.pneumatics, PARAMS.valves
    p_supply_abs = pn.atmosphere_pa + pn.supply_gauge_pa
    m_dot = v.conductance_m3_per_s_pa * v.rho0_kg_per_m3 * p_supply_abs * np.sqrt(
        293.15 / pn.supply_temperature_k)
    volume = plant.muscle_volumes_m3()[0]
    rate = pn.polytropic_n * pn.gas_constant_j_per_kg_k * pn.supply_temperature_k * m_dot / volume
    p_start = pn.atmosphere_pa + p0_gauge_pa
    p_choke_end = B * p_supply_abs
    t_analytic_s = (p_choke_end - p_start) / rate
    plant.command_valves(0, 0, ONE_INLET_M1)
    delay = v.delay_ns
    # sample inside the choked phase
    for frac in (0.25, 0.5, 0.9):
        t = delay + int(frac * t_analytic_s * 1e9)
        plant.advance_to(t)
        expected = p_start + rate * (t - delay) * 1e-9
        assert plant.gauge_pressures_pa()[0] + pn.atmosphere_pa == pytest.approx(expected, rel=1e-9)
    # the end of choking, found by bisection on the simulated pressure
    lo, hi = delay, delay + int(2 * t_analytic_s * 1e9)
    while hi - lo > 1000:
        mid = (lo + hi) // 2
        trial = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=p0_gauge_pa, frozen=True)
        trial.command_valves(0, 0, ONE_INLET_M1)
        trial.advance_to(mid)
        if trial.gauge_pressures_pa()[0] + pn.atmosphere_pa < p_choke_end:
            lo = mid
        else:
            hi = mid
    assert (lo - delay) * 1e-9 == pytest.approx(t_analytic_s, abs=2e-6)
    others = plant.gauge_pressures_pa()[1:]
    assert np.all(others == p0_gauge_pa)  # the closed muscles did not change


def test_valve_command_takes_effect_exactly_one_ms_later() -> None:
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.0e5, frozen=True)
    t_cmd = 1_234_567  # off the 50 us grid
    plant.advance_to(t_cmd)
    plant.command_valves(t_cmd, 2, ONE_INLET_M1 | (ONE_OUTLET_M1 << 6))
    t_eff = t_cmd + PARAMS.valves.delay_ns
    plant.advance_to(t_eff - 1)
    assert plant.air_drawn_kg == 0.0 and plant.air_exhausted_kg == 0.0
    n_in, n_out = plant.valve_counts_open()
    assert n_in.sum() == 0 and n_out.sum() == 0
    plant.advance_to(t_eff)
    n_in, n_out = plant.valve_counts_open()
    assert n_in[4] == 1 and n_out[5] == 1 and n_in.sum() == 1 and n_out.sum() == 1
    assert plant.air_drawn_kg == 0.0  # no time has passed with the valve open
    plant.advance_to(t_eff + 1_000)
    assert plant.air_drawn_kg > 0.0 and plant.air_exhausted_kg > 0.0


def test_supply_pressure_step_changes_the_inflow() -> None:
    def drawn(supply_gauge_pa: float) -> float:
        plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.0e5, frozen=True)
        plant.set_supply_pressure(0, supply_gauge_pa)
        plant.command_valves(0, 0, ONE_INLET_M1)
        plant.advance_to(5_000_000)
        return plant.air_drawn_kg

    assert drawn(4 * PA_PER_BAR) < 0.8 * drawn(6 * PA_PER_BAR)


def test_stuck_open_valve_fault_flows_with_the_port_closed() -> None:
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.0e5, frozen=True)
    plant.set_valve_faults(1, stuck_open=ONE_INLET_M1)
    plant.advance_to(2_000_000)
    assert plant.gauge_pressures_pa()[2] > 1.0e5 and plant.valve_ports()[1] == 0


@settings(max_examples=40)
@given(ports=st.lists(st.lists(st.integers(0, 0xFFF), min_size=6, max_size=6),
                      min_size=1, max_size=12),
       pressures=st.lists(st.floats(0.0, 3.5e5), min_size=12, max_size=12),
       supply=st.floats(3e5, 6e5))
def test_no_valve_pattern_breaks_the_integrator(ports: list[list[int]], pressures: list[float],
                                                supply: float) -> None:
    plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=np.array(pressures))
    plant.set_supply_pressure(0, supply)
    atm = PARAMS.pneumatics.atmosphere_pa
    t = 0
    for pattern in ports:
        for joint, port in enumerate(pattern):
            plant.command_valves(t, joint, port)
        t += 2_500_000
        plant.advance_to(t)
        assert np.all(np.isfinite(plant.x))
        assert np.all(atm + plant.gauge_pressures_pa() > 0)
        assert np.all(plant.air_masses_kg() > 0)
        assert np.all(plant.temperatures_k() > 0)


def test_same_inputs_give_bit_identical_runs() -> None:
    def run() -> bytes:
        plant = LucyPlant(joint_angles_rad=POSE, gauge_pressures_pa=1.5e5)
        rng = np.random.default_rng(11)
        t = 0
        for _ in range(50):
            t += int(rng.integers(10_000, 900_000))
            plant.command_valves(t, int(rng.integers(0, 6)), int(rng.integers(0, 1 << 12)))
            plant.advance_to(t)
        return plant.x.tobytes()

    assert run() == run()


def test_single_joint_angle_matches_the_vector() -> None:
    for configuration in ("single_support", "suspended"):
        plant = LucyPlant(configuration=configuration, joint_angles_rad=POSE)
        plant.advance_to(20_000_000)
        angles = plant.joint_angles_rad()
        assert [plant.joint_angle_rad(k) for k in range(6)] == pytest.approx(angles, abs=1e-15)
