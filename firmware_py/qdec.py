"""The TPU quadrature decoder (QDEC) and the firmware's 16 -> 32-bit extension.

The HEDM-6540 gives 2000 pulses per revolution on channels A and B, 90 degrees
apart (paper §2); decoding every flank of both gives 8000 counts per
revolution. The disc position in counts is ``x = angle_rad * 8000 / 2 pi +
phase``; the A/B levels are the Gray code of ``floor(x) mod 4``:

======  ===  ===
state    A    B
======  ===  ===
0        0    0
1        1    0
2        1    1
3        0    1
======  ===  ===

The TPU samples A/B far faster than a joint moves (microseconds versus 4 us
per count at 200 rad/s), so it sees every edge: its count changes by +1 per
forward edge and -1 per backward edge, which sums to ``floor(x_now) -
floor(x_before)`` whatever the path in between. Motion inside a count
changes nothing; crossing an edge forth and back gives +1 then -1. The
count register is 16 bits and wraps silently (no overflow interrupt): the
firmware polls it each ISR and extends it (:func:`extend`).
"""

from __future__ import annotations

import math

import numba as nb

from firmware_py.params import EncoderParams

#: (A, B) levels of each quadrature state.
AB_OF_STATE = ((0, 0), (1, 0), (1, 1), (0, 1))
#: Count step for a transition (old state, new state); ``None``: two flanks at once.
STEP_OF_TRANSITION: dict[tuple[int, int], int | None] = {
    (s, (s + d) % 4): (d if d < 2 else (None if d == 2 else -1))
    for s in range(4) for d in range(4)
}


def counts_per_rad(encoder: EncoderParams) -> float:
    """Decoder counts per radian of the joint (all four flanks of A and B)."""
    return encoder.counts_per_rev / (2.0 * math.pi)


class QuadratureDecoder:
    """The TPU QDEC channel pair of one joint: A/B from the shaft, a 16-bit count."""

    __slots__ = ("_counts_per_rad", "_phase", "_edge", "count")

    def __init__(self, encoder: EncoderParams) -> None:
        self._counts_per_rad = counts_per_rad(encoder)
        self._phase = encoder.phase_counts
        self._edge: int | None = None
        #: The TPU position-count register, 16 bits.
        self.count = 0

    def reset(self) -> None:
        """TPU reset: the count register clears; the disc stays where it is, and
        the next :meth:`track` only learns its position (counts from there)."""
        self._edge = None
        self.count = 0

    def disc_position(self, angle_rad: float) -> int:
        """``floor(x)``: the number of the count the disc is in at ``angle_rad``."""
        return disc_position(angle_rad, self._counts_per_rad, self._phase)

    def ab(self, angle_rad: float) -> tuple[int, int]:
        """The A and B line levels at ``angle_rad``."""
        return AB_OF_STATE[self.disc_position(angle_rad) & 3]

    def track(self, angle_rad: float) -> int:
        """Follow the shaft to ``angle_rad``, counting every A/B flank on the way;
        returns the 16-bit count register."""
        n = disc_position(angle_rad, self._counts_per_rad, self._phase)
        edge = self._edge
        if edge is not None:
            self.count = (self.count + n - edge) & 0xFFFF
        self._edge = n
        return self.count

    def glitch(self, counts: int) -> None:
        """Spurious (or missed, if negative) flanks: the count register slips."""
        self.count = (self.count + counts) & 0xFFFF


def disc_position(angle_rad: float, counts_per_rad: float, phase_counts: float) -> int:
    """``floor(x)`` with ``x = angle_rad * counts_per_rad + phase_counts``: the number
    of the count the disc is in (module doc)."""
    return math.floor(angle_rad * counts_per_rad + phase_counts)


#: :func:`disc_position` compiled (numba) from the same source, for the compiled ISR.
disc_position_jit = nb.njit(cache=True)(disc_position)


def extend(position: int, last_count: int, count: int) -> tuple[int, int]:
    """The firmware's poll: add the signed 16-bit step from ``last_count`` to
    ``count`` to the 32-bit ``position``; returns ``(position, step)``. Correct
    while the joint moves less than 32767 counts (4 revolutions) per poll."""
    step = (count - last_count) & 0xFFFF
    if step & 0x8000:
        step -= 0x10000
    return position + step, step


#: :func:`extend` compiled (numba) from the same source, for the compiled ISR.
extend_jit = nb.njit(cache=True)(extend)


def homing_offset(angle_at_start_rad: float, encoder: EncoderParams) -> int:
    """The ``CFG_ENC_OFFSET`` a homing at a known joint angle yields: the
    extended count the joint's zero has when counting started at
    ``angle_at_start_rad`` (for the testbench's start-up; the firmware never
    learns the plant's angle)."""
    k = encoder.counts_per_rev / (2.0 * math.pi)
    return (math.floor(encoder.phase_counts)
            - math.floor(angle_at_start_rad * k + encoder.phase_counts))
