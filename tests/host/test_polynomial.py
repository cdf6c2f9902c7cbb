"""Polynomial segments: boundary conditions, shape functions, piecewise continuity."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from host_pc.polynomial import (
    Condition,
    PiecewisePolynomial,
    Polynomial,
    add,
    bump,
    fit,
    quintic,
    septic,
)
from lucy_hil.errors import ParameterError

finite = st.floats(-5.0, 5.0, allow_nan=False)
state3 = st.tuples(finite, finite, finite)


@given(state3, state3, st.floats(0.05, 3.0), st.floats(-2.0, 2.0))
def test_quintic_meets_its_boundary_conditions(start: tuple[float, float, float],
                                               end: tuple[float, float, float],
                                               duration: float, t0: float) -> None:
    p = quintic(t0, t0 + duration, start, end)
    assert p.degree == 5
    for k in range(3):
        assert p(t0, k) == pytest.approx(start[k], abs=1e-9 * (1 + duration**-k))
        assert p(t0 + duration, k) == pytest.approx(end[k], abs=1e-8 * (1 + duration**-k))


def test_septic_meets_end_and_extra_conditions() -> None:
    T = 0.58125
    p = septic(0.0, T, (0.0, 0.0, 0.0), (0.05, 0.0, 0.0),
               [Condition(T / 2, 0, 0.07), Condition(T / 2, 1, 0.0)])
    assert p.degree == 7
    assert p.state(0.0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert p.state(T) == pytest.approx((0.05, 0.0, 0.0), abs=1e-10)
    assert float(p(T / 2)) == pytest.approx(0.07, abs=1e-12)
    assert float(p(T / 2, 1)) == pytest.approx(0.0, abs=1e-10)


def test_symmetric_lift_is_the_closed_form() -> None:
    # Zero ends and apex h at mid-phase with zero slope: 64 h u^3 (1-u)^3.
    T, h = 0.6, 0.02
    p = septic(0.0, T, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
               [Condition(T / 2, 0, h), Condition(T / 2, 1, 0.0)])
    u = np.linspace(0, 1, 41)
    np.testing.assert_allclose(p(u * T), 64 * h * u**3 * (1 - u) ** 3, atol=1e-12)
    assert np.all(p(u * T) >= -1e-15)  # the flat foot never dips below the ground


def test_derivatives_match_finite_differences() -> None:
    p = quintic(0.2, 0.9, (0.1, -0.4, 2.0), (0.3, 0.5, -1.0))
    t = np.linspace(0.25, 0.85, 7)
    h = 1e-6
    np.testing.assert_allclose(p(t, 1), (p(t + h) - p(t - h)) / (2 * h), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(p(t, 2), (p(t + h, 1) - p(t - h, 1)) / (2 * h), rtol=1e-6,
                               atol=1e-6)


@pytest.mark.parametrize("shape", [0, 1])
def test_bump_leaves_boundary_conditions_untouched(shape: int) -> None:
    base = quintic(0.0, 0.5, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    moved = add((1.0, base), (0.3, bump(0.0, 0.5, shape)))
    for t in (0.0, 0.5):
        assert moved.state(t) == pytest.approx(base.state(t), abs=1e-10)
    assert float(moved(0.2)) != pytest.approx(float(base(0.2)))
    assert float(bump(0.0, 1.0, 0)(0.5)) == pytest.approx(1.0)


def test_fit_rejects_underdetermined_conditions() -> None:
    with pytest.raises(ParameterError):
        fit(0.0, 1.0, [Condition(0.0, 0, 1.0), Condition(0.0, 0, 2.0)])
    with pytest.raises(ParameterError):
        Polynomial(1.0, 1.0, (0.0,))


def test_piecewise_continuity_and_evaluation() -> None:
    a = quintic(0.0, 1.0, (0.0, 0.0, 0.0), (1.0, 0.5, 0.1))
    b = quintic(1.0, 1.5, a.state(1.0), (2.0, 0.0, 0.0))
    pw = PiecewisePolynomial([a, b])
    np.testing.assert_allclose(pw.continuity_jumps(2), 0.0, atol=1e-9)
    t = np.array([0.3, 1.2])
    np.testing.assert_allclose(pw(t), [float(a(0.3)), float(b(1.2))])
    # A segment that does not start where its neighbour ends is refused.
    with pytest.raises(ParameterError):
        PiecewisePolynomial([a, quintic(1.1, 2.0, (0, 0, 0), (0, 0, 0))])
    # A jump in acceleration is seen.
    c = quintic(1.0, 1.5, (a.state(1.0)[0], a.state(1.0)[1], 7.0), (2.0, 0.0, 0.0))
    jumps = PiecewisePolynomial([a, c]).continuity_jumps(2)
    assert jumps[0] < 1e-12 and jumps[1] < 1e-12 and jumps[2] == pytest.approx(6.9)
