"""Telemetry to state: counts -> angles and the alpha-beta rate observer."""

from __future__ import annotations

import numpy as np
import pytest

from bus.regmap import RAD_PER_COUNT
from host_pc.state import AlphaBetaObserver, counts_to_rad, rad_to_counts
from lucy_hil.errors import ParameterError


def test_counts_round_trip_and_saturate() -> None:
    assert counts_to_rad(np.array([8000]))[0] == pytest.approx(2 * np.pi)
    angles = np.array([0.0, 0.5, -0.3, 1e-4])
    np.testing.assert_allclose(counts_to_rad(rad_to_counts(angles)), angles,
                               atol=RAD_PER_COUNT / 2)
    assert rad_to_counts(np.array([1e6, -1e6])).tolist() == [32767, -32768]


def test_gains_put_both_poles_at_the_bandwidth() -> None:
    obs = AlphaBetaObserver(1, 5e-4, 60.0)
    poles = np.roots([1.0, -(2 - obs.alpha - obs.beta), 1 - obs.alpha])
    np.testing.assert_allclose(poles, np.exp(-60.0 * 5e-4), rtol=1e-5)
    with pytest.raises(ParameterError):
        AlphaBetaObserver(1, 5e-4, 0.0)


def test_follows_a_quantised_ramp_and_an_accelerating_motion() -> None:
    T = 5e-4
    obs = AlphaBetaObserver(2, T, 60.0)
    t = np.arange(4000) * T
    truth = np.stack([0.3 * t, 0.2 + 0.5 * 4.0 * t**2], axis=1)  # 0.3 rad/s; 4 rad/s^2
    rate = np.stack([np.full_like(t, 0.3), 4.0 * t], axis=1)
    meas = counts_to_rad(rad_to_counts(truth))
    obs.reset(meas[0], rate[0])
    for k in range(1, len(t)):
        obs.update(meas[k], np.ones(2, bool), np.array([0.0, 4.0]))  # known acceleration
    assert obs.rate == pytest.approx(rate[-1], abs=0.01)
    assert obs.angle == pytest.approx(truth[-1], abs=RAD_PER_COUNT)


def test_stale_samples_are_only_predicted() -> None:
    obs = AlphaBetaObserver(2, 1e-3, 60.0)
    obs.reset(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    obs.update(np.array([5.0, 5.0]), np.array([False, True]))
    assert obs.angle[0] == pytest.approx(1e-3)  # prediction only, the 5.0 is ignored
    assert obs.rate[0] == pytest.approx(1.0)
    assert obs.angle[1] > 1e-3 and obs.rate[1] > 1.0
