"""Polynomial trajectory segments and piecewise polynomials (paper §3.1).

The trajectory generator describes every planned motion (hip, swing foot,
upper body) as polynomials in time whose coefficients follow from boundary
conditions: a quintic from position, velocity and acceleration at both ends,
a septic when two more conditions (e.g. an intermediate foot lift and its
zero vertical velocity) are imposed. Consecutive segments of a
:class:`PiecewisePolynomial` that share their boundary values are C2: the
position, velocity and acceleration are continuous at the phase boundaries.

Coefficients are stored in the normalised time ``u = (t - t0) / T`` of the
segment (better conditioned than raw seconds for degree 7); derivatives with
respect to time follow by the chain rule, ``d^k/dt^k = T^-k d^k/du^k``.
Times in seconds (float), the unit of the value is the caller's (m or rad).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lucy_hil.errors import ParameterError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Condition:
    """One boundary condition: the ``order``-th time derivative equals ``value`` at ``t_s``."""

    t_s: float
    order: int
    value: float


#: (position, velocity, acceleration) at one end of a segment.
State3 = tuple[float, float, float]


@dataclass(frozen=True)
class Polynomial:
    """A polynomial segment on ``[t0_s, t1_s]``.

    ``coeffs[k]`` multiplies ``u**k`` with ``u = (t - t0_s) / (t1_s - t0_s)``.
    It may be evaluated outside its interval (it is then extrapolated).
    """

    t0_s: float
    t1_s: float
    coeffs: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.t1_s > self.t0_s:
            raise ParameterError(
                f"polynomial segment needs t1 > t0, got [{self.t0_s}, {self.t1_s}]")

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s

    @property
    def degree(self) -> int:
        return len(self.coeffs) - 1

    def __call__(self, t_s: ArrayLike, order: int = 0) -> FloatArray:
        """The ``order``-th time derivative at ``t_s`` (scalar or array)."""
        if order < 0:
            raise ValueError("derivative order must be >= 0")
        u = (np.asarray(t_s, dtype=float) - self.t0_s) / self.duration_s
        c = np.asarray(self.coeffs, dtype=float)
        for _ in range(order):
            c = c[1:] * np.arange(1, len(c))
        acc = np.zeros_like(u)
        for ck in c[::-1]:  # Horner
            acc = acc * u + ck
        return acc / self.duration_s**order

    def state(self, t_s: float) -> State3:
        """(value, first, second derivative) at ``t_s``."""
        return (float(self(t_s)), float(self(t_s, 1)), float(self(t_s, 2)))

    def shifted(self, dt_s: float) -> Polynomial:
        """The same motion delayed by ``dt_s``."""
        return Polynomial(self.t0_s + dt_s, self.t1_s + dt_s, self.coeffs)

    def plus_constant(self, offset: float) -> Polynomial:
        """The motion offset by a constant."""
        return Polynomial(self.t0_s, self.t1_s, (self.coeffs[0] + offset, *self.coeffs[1:]))


def fit(t0_s: float, t1_s: float, conditions: Sequence[Condition]) -> Polynomial:
    """The polynomial of degree ``len(conditions) - 1`` meeting every condition.

    Raises :class:`ParameterError` when the conditions do not determine a
    unique polynomial (e.g. the same condition twice).
    """
    duration = t1_s - t0_s
    n = len(conditions)
    if n == 0:
        raise ParameterError("a polynomial needs at least one condition")
    a = np.zeros((n, n))
    b = np.zeros(n)
    for row, cond in enumerate(conditions):
        u = (cond.t_s - t0_s) / duration
        for k in range(cond.order, n):
            # d^m/du^m u^k = k!/(k-m)! u^(k-m), then scaled to time.
            a[row, k] = math.perm(k, cond.order) * u ** (k - cond.order)
        a[row] /= duration**cond.order
        b[row] = cond.value
    if np.linalg.matrix_rank(a) < n:
        raise ParameterError(f"conditions {list(conditions)} do not determine a polynomial")
    return Polynomial(t0_s, t1_s, tuple(float(x) for x in np.linalg.solve(a, b)))


def quintic(t0_s: float, t1_s: float, start: State3, end: State3) -> Polynomial:
    """Quintic with position, velocity and acceleration given at both ends."""
    conds = [Condition(t0_s, k, start[k]) for k in range(3)]
    conds += [Condition(t1_s, k, end[k]) for k in range(3)]
    return fit(t0_s, t1_s, conds)


def septic(t0_s: float, t1_s: float, start: State3, end: State3,
           extra: Sequence[Condition]) -> Polynomial:
    """Septic: the six end conditions of :func:`quintic` plus two more (``extra``)."""
    if len(extra) != 2:
        raise ParameterError(f"a septic takes exactly 2 extra conditions, got {len(extra)}")
    conds = [Condition(t0_s, k, start[k]) for k in range(3)]
    conds += [Condition(t1_s, k, end[k]) for k in range(3)]
    return fit(t0_s, t1_s, [*conds, *extra])


def bump(t0_s: float, t1_s: float, shape: int) -> Polynomial:
    """A shape function that vanishes with its first two derivatives at both ends.

    ``u^3 (1-u)^3 (u - 1/2)^shape``, scaled to a maximum of 1 for shape 0:
    adding any multiple of it to a segment leaves its boundary conditions
    (and so the C2 continuity with its neighbours) untouched. Shape 0 is
    symmetric about the middle, shape 1 antisymmetric.
    """
    base = np.polynomial.polynomial.polypow([0.0, 1.0], 3)
    base = np.polynomial.polynomial.polymul(base, np.polynomial.polynomial.polypow([1.0, -1.0], 3))
    base = np.polynomial.polynomial.polymul(
        base, np.polynomial.polynomial.polypow([-0.5, 1.0], shape))
    return Polynomial(t0_s, t1_s, tuple(float(x) * 64.0 * 2.0**shape for x in base))


def add(*parts: tuple[float, Polynomial]) -> Polynomial:
    """Linear combination ``sum(weight * poly)`` of segments on the same interval."""
    t0, t1 = parts[0][1].t0_s, parts[0][1].t1_s
    degree = max(p.degree for _, p in parts)
    c = np.zeros(degree + 1)
    for weight, p in parts:
        if (p.t0_s, p.t1_s) != (t0, t1):
            raise ParameterError("add: segments must share their interval")
        c[: p.degree + 1] += weight * np.asarray(p.coeffs)
    return Polynomial(t0, t1, tuple(float(x) for x in c))


class PiecewisePolynomial:
    """Contiguous segments; evaluation picks the segment containing ``t``.

    Before the first segment the first one is used, after the last one the
    last one (so a caller may sample slightly past the end without a gap).
    """

    def __init__(self, segments: Sequence[Polynomial]) -> None:
        if not segments:
            raise ParameterError("a piecewise polynomial needs at least one segment")
        for left, right in zip(segments, segments[1:], strict=False):
            if not math.isclose(left.t1_s, right.t0_s, rel_tol=0.0, abs_tol=1e-12):
                raise ParameterError(
                    f"segments are not contiguous: {left.t1_s} s then {right.t0_s} s")
        self.segments: tuple[Polynomial, ...] = tuple(segments)
        self._breaks = np.array([s.t0_s for s in segments[1:]])

    @property
    def t0_s(self) -> float:
        return self.segments[0].t0_s

    @property
    def t1_s(self) -> float:
        return self.segments[-1].t1_s

    def __call__(self, t_s: ArrayLike, order: int = 0) -> FloatArray:
        t = np.asarray(t_s, dtype=float)
        index = np.searchsorted(self._breaks, t, side="right")
        if t.ndim == 0:
            return self.segments[int(index)](t, order)
        out = np.empty_like(t)
        for i, seg in enumerate(self.segments):
            mask = index == i
            if mask.any():
                out[mask] = seg(t[mask], order)
        return out

    def continuity_jumps(self, max_order: int = 2) -> FloatArray:
        """Largest jump of each derivative 0..max_order over all breakpoints."""
        jumps = np.zeros(max_order + 1)
        for left, right in zip(self.segments, self.segments[1:], strict=False):
            for k in range(max_order + 1):
                jump = abs(float(left(left.t1_s, k)) - float(right(right.t0_s, k)))
                jumps[k] = max(jumps[k], jump)
        return jumps
