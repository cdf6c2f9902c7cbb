"""The run recorder: its signal table, rows in, columns out, events and derived edges.

:func:`synthetic_recorder` fills a recorder with a made-up but plausible run
(no plant, no firmware); the summary, run-log and plot tests use it too.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_tests.recorder import (
    FAULT_EVENT,
    MUSCLE_FRONT_REAR,
    SENSOR_UNIT_NAME,
    SIGNAL_BY_NAME,
    SIGNALS,
    TIME_COLUMN,
    WIDTH,
    Recorder,
    RunEvent,
    check_arrays,
    column,
    rising_edges,
    safe_state_events,
    unit_names,
)
from hil_tests.spec import JOINT_NAMES
from lucy_hil.errors import ParameterError
from plant.params import PlantParams

PERIOD_NS = 500_000
SS = JOINT_NAMES["single_support"]


def row(i: int, n_units: int = 7, safe_window: tuple[int, int] | None = None,
        configuration: str = "single_support") -> dict[str, Any]:
    """Row ``i`` of a synthetic run: smooth motions, pressures around 2 bar, valves that
    switch, ``safe`` in the rows ``safe_window`` (joint units only)."""
    t = i * PERIOD_NS * 1e-9
    phase = np.arange(6)
    q_des = np.array([0.10, 0.60, -0.20, -0.10, 0.50, 0.05]) + 0.10 * np.sin(2 * t + phase)
    qd_des = 0.2 * np.cos(2 * t + phase)
    err = 0.01 * np.sin(30 * t + phase)
    p_des = 2e5 + 5e4 * np.sin(3 * t + np.arange(12))
    valves = np.zeros(12, np.int64)
    valves[(i // 7) % 12] = (i % 7) - 4  # -4..2, one muscle at a time
    safe = np.zeros(n_units, bool)
    if safe_window and safe_window[0] <= i < safe_window[1]:
        safe[:6] = True
    status = np.where(safe, 0x3, 0x1)
    zmp = np.nan if configuration == "suspended" else 0.01 * np.sin(5 * t)
    return dict(q_des_rad=q_des, qd_des_rad_s=qd_des, q_meas_rad=q_des + err + 2e-4,
                tau_ff_nm=20 * np.sin(t + phase), q_rad=q_des + err, qd_rad_s=qd_des,
                tau_nm=20 * np.sin(t + phase) + 1.0, p_des_pa=p_des, p_pa=p_des + 1e3,
                valves=valves, zmp_x_m=zmp, body_angle_rad=0.02 * np.sin(t),
                air_drawn_kg=1e-6 * i, unit_status=status, safe=safe,
                air_drawn_joint_kg=1e-6 * i * np.array([0.3, 0.2, 0.2, 0.1, 0.1, 0.1]),
                tau_cmd_nm=20 * np.sin(t + phase), zmp_des_x_m=0.0 if zmp == zmp else np.nan,
                p_meas_pa=p_des + 1.5e3)


def synthetic_recorder(n: int = 400, configuration: str = "single_support",
                       safe_window: tuple[int, int] | None = None) -> Recorder:
    """A recorder with ``n`` synthetic rows (one per 500 us) and one fault event."""
    rec = Recorder(JOINT_NAMES[configuration], capacity=64)
    for i in range(n):
        rec.record(i * PERIOD_NS, **row(i, safe_window=safe_window, configuration=configuration))
    rec.event(100 * PERIOD_NS, FAULT_EVENT, "link", fault="link_loss", duration_s=0.05)
    return rec


# --- the table ---------------------------------------------------------------------------------
def test_signal_table_is_consistent() -> None:
    names = [s.name for s in SIGNALS]
    assert len(names) == len(set(names)) and TIME_COLUMN not in names
    for s in SIGNALS:
        assert s.shape in WIDTH and s.group in ("host", "units", "plant")
        assert np.dtype(s.dtype)  # a valid dtype
        assert s.description
    # the brief's signals, all required
    for name in ("q_des_rad", "qd_des_rad_s", "q_rad", "qd_rad_s", "q_meas_rad", "tau_ff_nm",
                 "tau_nm", "p_des_pa", "p_pa", "valves", "zmp_x_m", "body_angle_rad",
                 "air_drawn_kg", "unit_status", "safe"):
        assert SIGNAL_BY_NAME[name].required
    assert SIGNAL_BY_NAME["p_pa"].width == 12 and SIGNAL_BY_NAME["safe"].width == 7


def test_front_rear_follows_the_joint_geometry() -> None:
    geometries = PlantParams.default().joint_geometries()
    assert len(MUSCLE_FRONT_REAR) == 6
    for k, ((front, rear), g) in enumerate(zip(MUSCLE_FRONT_REAR, geometries, strict=True)):
        assert {front, rear} == {2 * k, 2 * k + 1}
        assert front == 2 * k + g.front_muscle
    # ankle: muscle 1 in front; knee and hip: muscle 2
    assert MUSCLE_FRONT_REAR[0] == (0, 1) and MUSCLE_FRONT_REAR[1] == (3, 2)
    assert MUSCLE_FRONT_REAR[2] == (5, 4)


def test_unit_names() -> None:
    assert unit_names(SS) == (*SS, SENSOR_UNIT_NAME)


# --- rows in, columns out ------------------------------------------------------------------------
def test_round_trip_dtypes_and_growth() -> None:
    rec = synthetic_recorder(n=300)  # capacity 64 -> grows 3 times
    a = rec.as_arrays()
    assert len(rec) == 300 and check_arrays(a) == 300
    assert a[TIME_COLUMN].dtype == np.int64
    np.testing.assert_array_equal(a[TIME_COLUMN], np.arange(300) * PERIOD_NS)
    for s in SIGNALS:
        assert a[s.name].dtype == np.dtype(s.dtype), s.name
        assert a[s.name].shape == ((300, s.width) if s.width else (300,))
    r7 = row(7)
    np.testing.assert_array_equal(a["q_des_rad"][7], r7["q_des_rad"])
    np.testing.assert_array_equal(a["valves"][7], r7["valves"])
    assert a["valves"].min() == -4 and a["valves"].max() == 2


def test_values_are_copied() -> None:
    rec = Recorder(SS)
    values = row(0)
    rec.record(0, **values)
    values["q_rad"][:] = 99.0  # type: ignore[index]
    assert rec.as_arrays()["q_rad"][0, 0] != 99.0


def test_optional_signals_read_nan_when_left_out() -> None:
    rec = Recorder(SS)
    values = {k: v for k, v in row(0).items() if SIGNAL_BY_NAME[k].required}
    rec.record(0, **values)
    a = rec.as_arrays()
    assert np.isnan(a["tau_cmd_nm"]).all() and np.isnan(a["zmp_des_x_m"]).all()
    assert np.isnan(column({TIME_COLUMN: a[TIME_COLUMN]}, "p_meas_pa")).all()


def test_lists_and_scalars_are_accepted() -> None:
    rec = Recorder(SS)
    values = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in row(3).items()}
    rec.record(5, **values)
    assert rec.as_arrays()["safe"].dtype == bool


def test_unknown_missing_and_misshapen_signals_are_refused() -> None:
    rec = Recorder(SS)
    with pytest.raises(ParameterError, match="unknown signal 'q_deg'"):
        rec.record(0, **row(0), q_deg=1.0)
    values = row(0)
    del values["p_pa"]
    with pytest.raises(ParameterError, match="missing p_pa"):
        rec.record(0, **values)
    values = row(0)
    values["p_pa"] = np.zeros(6)
    with pytest.raises(ParameterError, match="signal p_pa takes 12 values"):
        rec.record(0, **values)
    assert len(rec) == 0  # nothing half-written
    rec.record(0, **row(0))
    assert np.isfinite(rec.as_arrays()["p_pa"]).all()


def test_time_must_not_go_back_but_may_start_negative() -> None:
    rec = Recorder(SS)
    rec.record(-5_000_000, **row(0))  # during the start-up hold, before the release
    rec.record(0, **row(1))
    with pytest.raises(ParameterError, match="before the previous one"):
        rec.record(-1, **row(2))


def test_integer_signals_must_hold_whole_numbers() -> None:
    rec = Recorder(SS)
    values = row(0)
    values["valves"] = np.full(12, 0.5)
    rec.record(0, **values)
    with pytest.raises(ParameterError, match="valves .* whole numbers in -128..127"):
        rec.as_arrays()


def test_bad_joint_names() -> None:
    with pytest.raises(ParameterError, match="6 distinct joint names"):
        Recorder(SS[:5])
    with pytest.raises(ParameterError, match="6 distinct joint names"):
        Recorder((*SS[:5], SS[0]))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=6, max_size=6),
       st.lists(st.integers(-4, 2), min_size=12, max_size=12),
       st.lists(st.integers(0, 0xFFFF), min_size=7, max_size=7))
def test_property_round_trip(angles: list[float], valves: list[int], status: list[int]) -> None:
    rec = Recorder(SS)
    values = row(0)
    values.update(q_rad=np.array(angles), valves=np.array(valves), unit_status=np.array(status))
    rec.record(0, **values)
    a = rec.as_arrays()
    assert a["q_rad"][0].tolist() == angles
    assert a["valves"][0].tolist() == valves
    assert a["unit_status"][0].tolist() == status


# --- events and edges ----------------------------------------------------------------------------
def test_events() -> None:
    rec = Recorder(SS)
    ev = rec.event(10, FAULT_EVENT, "stance_knee", fault="valve_stuck_open", mask=np.int64(1))
    assert rec.events == [ev] and ev.detail == {"fault": "valve_stuck_open", "mask": 1}
    assert ev.as_dict() == {"t_s": 1e-8, "kind": "fault", "source": "stance_knee",
                            "fault": "valve_stuck_open", "mask": 1}
    with pytest.raises(ParameterError, match="only str, int"):
        rec.event(10, "x", big=[1, 2])  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="may not be named"):
        rec.event(10, "x", kind="y")
    with pytest.raises(ParameterError, match="needs a kind"):
        rec.event(10, "")


def test_rising_edges() -> None:
    f = np.array([True, True, False, True, False, False, True])
    assert rising_edges(f).tolist() == [True, False, False, True, False, False, True]
    m = np.array([[False, True], [True, True], [False, False], [True, False]])
    assert rising_edges(m).sum(axis=0).tolist() == [2, 1]


def test_safe_state_events_from_the_safe_column() -> None:
    a = synthetic_recorder(n=50, safe_window=(10, 20)).as_arrays()
    events = safe_state_events(a, unit_names(SS))
    assert [e.kind for e in events] == ["safe_state_entry"] * 6 + ["safe_state_exit"] * 6
    assert {e.t_ns for e in events[:6]} == {10 * PERIOD_NS}
    assert {e.t_ns for e in events[6:]} == {20 * PERIOD_NS}
    assert [e.source for e in events[:6]] == list(SS)
    assert all(isinstance(e, RunEvent) for e in events)
