"""The run recording's deferred signals: computed for blocks of rows when read, bit for
bit what the per-row computation gives (the true model's references, the units'
pressures), and readable mid-run."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hil_tests.recorder import SIGNALS, TIME_COLUMN, Recorder
from hil_tests.recording import (
    HostSignals,
    RunRecording,
    UnitSignals,
    inverse_dynamics_rows,
    zmp_rows,
)
from hil_tests.scenario import load_scenario, shipped_scenarios
from hil_tests.spec import BenchSpec, plan_trajectory, spec_from_scenario
from hil_tests.testbench import PERIOD_NS, Testbench
from lucy_hil.errors import ParameterError
from plant.mechanics import Mechanics
from tests.hil.test_recorder import SS, row

SCENARIOS = {p.stem: p for p in shipped_scenarios()}


def _per_row(mech: Mechanics, traj: Any, ks: np.ndarray, single: bool,
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q_des, tau_ff and ZMP of samples ``ks``, one row at a time with the plant's
    own per-row methods (the reference the batched forms must equal)."""
    q_des, tau, zmp = [], [], []
    for k in ks:
        q, w, wd = traj.sample(int(k))
        q_des.append(mech.rel_matrix @ q + mech.rel_offset)
        tau.append(mech.joint_torques(mech.inverse_dynamics(q, w, wd)))
        zmp.append(mech.zmp_x(q, w, wd) if single else np.nan)
    return np.array(q_des), np.array(tau), np.array(zmp)


@pytest.mark.parametrize("name", ["paper_single_support", "air_walk"])
def test_references_equal_the_per_row_methods_bit_for_bit(name: str) -> None:
    """Every sample of a shipped trajectory, and before its start and past its end
    (held): the batched inverse dynamics (eq. 2) and ZMP equal the per-row ones
    exactly, whatever the block the rows come in."""
    spec = spec_from_scenario(load_scenario(SCENARIOS[name]))
    traj = plan_trajectory(spec)
    host = HostSignals(traj, spec.plant, spec.configuration)
    single = spec.configuration == "single_support"
    ks = np.concatenate([[-2, -1], np.arange(len(traj) + 3)])
    q_des, tau, zmp = _per_row(host.mechanics, traj, ks, single)
    ref = host.references(ks)
    np.testing.assert_array_equal(ref["q_des_rad"], q_des)
    np.testing.assert_array_equal(ref["tau_ff_nm"], tau)
    np.testing.assert_array_equal(ref["zmp_des_x_m"], zmp)
    assert np.isfinite(zmp).all() == single  # the ZMP is compared, not only NaNs
    blocks = [host.references(ks[a:a + 37])["tau_ff_nm"] for a in range(0, len(ks), 37)]
    np.testing.assert_array_equal(np.concatenate(blocks), tau)


def test_batched_ground_reaction_of_random_states() -> None:
    """Random states (not a planned motion), both configurations: the batched forms
    equal the per-row plant methods exactly."""
    rng = np.random.default_rng(3)
    for configuration in ("single_support", "suspended"):
        mech = Mechanics(None, configuration)  # type: ignore[arg-type]
        q, w, wd = (rng.normal(0, s, (50, 6)) for s in (0.5, 2.0, 20.0))
        tau = inverse_dynamics_rows(mech, q, w, wd)
        zmp = zmp_rows(mech, q, w, wd)
        for i in range(50):
            np.testing.assert_array_equal(
                tau[i], mech.joint_torques(mech.inverse_dynamics(q[i], w[i], wd[i])))
            if configuration == "single_support":
                assert zmp[i] == mech.zmp_x(q[i], w[i], wd[i])


def _fill_plus(rows: np.ndarray, t: np.ndarray) -> None:
    from hil_tests.recorder import ROW_SLOTS
    rows[:, ROW_SLOTS["tau_ff_nm"]] = (t * 1e-9)[:, None] + np.arange(6)


def test_deferred_signals_read_mid_run_and_across_blocks() -> None:
    """A deferred signal is absent from the rows given, filled when read: mid-run
    (as_arrays), across full blocks (capacity 3) and in the blocks handed out."""
    rec = Recorder(SS, capacity=3)
    rec.defer(["tau_ff_nm"], _fill_plus)
    for i in range(4):
        r = row(i)
        del r["tau_ff_nm"]
        rec.record(i * PERIOD_NS, **r)
    a = rec.as_arrays()
    np.testing.assert_array_equal(a["tau_ff_nm"],
                                  (a[TIME_COLUMN] * 1e-9)[:, None] + np.arange(6))
    for i in range(4, 8):
        r = row(i)
        del r["tau_ff_nm"]
        rec.record(i * PERIOD_NS, **r)
    blocks = rec.take_full(partial=True)
    assert sum(len(t) for _, t in blocks) == 8
    from hil_tests.recorder import block_arrays
    for buf, t in blocks:
        np.testing.assert_array_equal(block_arrays(buf, t)["tau_ff_nm"],
                                      (t * 1e-9)[:, None] + np.arange(6))


def test_defer_refuses_mistakes() -> None:
    rec = Recorder(SS)
    with pytest.raises(ParameterError, match="unknown signal"):
        rec.defer(["tau_ff"], _fill_plus)
    rec.defer(["tau_ff_nm"], _fill_plus)
    with pytest.raises(ParameterError, match="deferred already"):
        rec.defer(["tau_ff_nm"], _fill_plus)
    rec.record(0, **row(0))
    with pytest.raises(ParameterError, match="before the first row"):
        rec.defer(["zmp_des_x_m"], _fill_plus)
    with pytest.raises(ParameterError, match="no row"):
        Recorder(SS).last_row(["tau_ff_nm"])


def test_bench_recording_equals_the_per_row_groups() -> None:
    """A bench run (30 ms): every recorded host and units signal equals what the
    per-row groups (HostSignals(k, ...), UnitSignals()) give at that period, bit for
    bit; a script reading the recording mid-run sees every signal, filled."""
    bench = Testbench(BenchSpec(duration_s=0.03))
    host = HostSignals(bench.trajectory, bench.spec.plant, bench.spec.configuration)
    units = UnitSignals(bench.units, bench.sensor)
    eager: list[dict[str, Any]] = []
    mid: list[dict[str, Any]] = []

    def on_period(tb: Testbench, t_rel: int) -> None:
        if t_rel < 0:
            return
        groups = {**host(t_rel // PERIOD_NS, tb.host.measured_angles_rad(),
                         tb.last_cycle_stats), **units()}
        eager.append({k: np.array(v, copy=True) for k, v in groups.items()})  # held arrays
        if t_rel == 10 * PERIOD_NS:
            assert tb.recording is not None
            mid.append(tb.recording.recorder.as_arrays())

    bench.on_period = on_period
    bench.run()
    assert bench.recording is not None
    a = bench.recording.recorder.as_arrays()
    assert len(a[TIME_COLUMN]) == len(eager) == 61
    names = [*HostSignals.REFERENCES, "q_meas_rad", "tau_cmd_nm", *UnitSignals.SIGNALS]
    for name in names:
        dtype = next(s.dtype for s in SIGNALS if s.name == name)
        want = np.array([np.asarray(e[name]) for e in eager]).astype(dtype)
        np.testing.assert_array_equal(a[name], want, err_msg=name)
    assert np.isfinite(a["tau_ff_nm"]).all() and np.isfinite(a["p_des_pa"]).all()
    (m,) = mid
    assert len(m[TIME_COLUMN]) == 11
    for name in names:
        np.testing.assert_array_equal(m[name], a[name][:11], err_msg=name)


def test_taps_see_the_deferred_signals() -> None:
    """A tap gets every signal of the row, the deferred ones computed (the live view)."""
    bench = Testbench(BenchSpec(duration_s=0.005))
    seen: list[dict[str, Any]] = []
    assert bench.recording is not None
    bench.recording.taps.append(lambda t, r: seen.append(dict(r)))
    bench.run()
    a = bench.recording.recorder.as_arrays()
    assert len(seen) == len(a[TIME_COLUMN])
    for name in ("tau_ff_nm", "zmp_des_x_m", "p_des_pa", "safe", "q_rad"):
        np.testing.assert_array_equal(np.array([r[name] for r in seen]), a[name])


def test_run_recording_without_sources_records_as_given() -> None:
    """serve's way: every group given per row, nothing deferred."""
    rec = RunRecording(SS, capacity=4)
    assert rec.recorder.deferred == frozenset()
    r = row(0)
    host = {k: r.pop(k) for k in ("q_des_rad", "qd_des_rad_s", "q_meas_rad", "tau_ff_nm")}
    rec.row(0, host, {}, r)
    np.testing.assert_array_equal(rec.recorder.as_arrays()["tau_ff_nm"][0], host["tau_ff_nm"])


def test_units_capture_compiled_and_in_numpy_write_the_same_row() -> None:
    """UnitSignals.capture's compiled form (the units' arrays of one type) against its
    numpy form, at every period of a run whose units reset and go safe (their status
    words change): the same columns, bit for bit."""
    from hil_tests.recorder import ROW_WIDTH
    from hil_tests.runner import build_bench

    bench = build_bench(load_scenario("fault_unit_reset"))
    units = UnitSignals(bench.units, bench.sensor)
    assert units._compiled is not None
    numpy_form = UnitSignals(bench.units, bench.sensor)
    numpy_form._compiled = None
    statuses = set()

    def on_period(tb: Testbench, t_rel: int) -> None:
        a, b = np.full(ROW_WIDTH, np.nan), np.full(ROW_WIDTH, np.nan)
        units.capture(a)
        numpy_form.capture(b)
        assert a.tobytes() == b.tobytes()
        statuses.add(tuple(u.status for u in tb.robot.all_units))

    bench.on_period = on_period
    bench.run_until(int(0.3e9))
    assert len(statuses) > 3  # the status words did change along the run


def test_the_compiled_fill_is_the_numpy_formulas_bit_for_bit() -> None:
    """UnitSignals.fill (one compiled pass, hil_tests.recording._fill_rows) against the
    formulas it replaced, numpy on the whole block: every 16-bit pressure word (negative
    ones, the int16 edges), statuses with and without ST_SAFE, in all of a block's rows;
    the columns fill does not own untouched."""
    from bus import regmap
    from hil_tests.recorder import ROW_SLOTS, ROW_WIDTH

    rng = np.random.default_rng(11)
    n = 700
    rows = rng.normal(size=(n, ROW_WIDTH))
    des, meas = ROW_SLOTS["p_des_pa"], ROW_SLOTS["p_meas_pa"]
    status, safe = ROW_SLOTS["unit_status"], ROW_SLOTS["safe"]
    assert isinstance(des, slice) and isinstance(status, slice)
    lo = des.start
    words = rng.integers(0, 1 << 16, size=(n, 24))
    words[:4, :] = [0, 0x7FFF, 0x8000, 0xFFFF] * 6  # the int16 edges
    rows[:, lo:lo + 24] = words
    rows[:, status] = rng.integers(0, 1 << 16, size=(n, status.stop - status.start))
    want = rows.copy()
    w = want[:, lo:lo + 24].astype(np.int64).reshape(n, -1, 4)
    pa = ((((w + 0x8000) & 0xFFFF) - 0x8000).astype(np.float64) * regmap.PA_PER_MBAR)
    want[:, des], want[:, meas] = pa[..., 2:].reshape(n, -1), pa[..., :2].reshape(n, -1)
    want[:, safe] = (want[:, status].astype(np.int64) & regmap.ST_SAFE) != 0
    bench = Testbench(BenchSpec(duration_s=0.001), record=False)
    UnitSignals(bench.units, bench.sensor).fill(rows, np.zeros(n, np.int64))
    assert rows.tobytes() == want.tobytes()
    assert 0 < want[:, safe].sum() < want[:, safe].size  # both kinds of status seen
