"""Fault-injection points of the emulated hardware.

Each unit owns one instance (``unit.faults``); a fault scenario sets its
fields between ISRs. They act on the *hardware* the firmware sees (pins,
converters, counters, drivers), never on the firmware's logic, so the
firmware's own detection (status bits ST_*) is what a test observes.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field

import numpy as np

from lucy_hil.errors import ParameterError

#: Fields of :attr:`JointFaults.array` (``int64``): the stuck code of each pressure
#: channel (or :data:`NOT_STUCK`), the one-shot encoder glitch, the stuck-open
#: valve lines, the extra ISR cycles.
F_STUCK_1, F_STUCK_2, F_GLITCH, F_OPEN_MASK, F_EXTRA_CYCLES = range(5)
F_WIDTH = 5
#: The stuck-code field of a channel without a stuck code.
NOT_STUCK = -(1 << 62)


class JointFaults:
    """Faults of one joint unit's hardware.

    ``adc_stuck_code``: per pressure channel (muscle 1, muscle 2), a code the
    converter returns instead of the conversion (e.g. 0 or 4095: a sensor at a
    rail), or ``None`` (a pair; set it whole, or one channel with
    :meth:`stick_sensor`).
    ``encoder_glitch_counts``: spurious flanks the TPU counts at its next
    sample (one-shot; the count register keeps the slip).
    ``valve_stuck_open_mask``: port lines whose valves are open whatever the
    firmware writes (a shorted driver or a jammed valve); OR'ed into the
    returned pins, not into the firmware's port register, from the next port
    write (ISR) or reset on.
    ``extra_isr_cycles``: cycles added to every ISR (a slow bus, a hog).

    The fields live in one ``int64`` array (:attr:`array`, fields ``F_*``) that
    the compiled ISR reads (and where it clears the one-shot glitch); the
    attributes read and write it.
    """

    __slots__ = ("array",)

    def __init__(self) -> None:
        self.array = np.zeros(F_WIDTH, dtype=np.int64)
        self.clear()

    @property
    def adc_stuck_code(self) -> tuple[int | None, int | None]:
        a = self.array
        return (None if a[F_STUCK_1] == NOT_STUCK else int(a[F_STUCK_1]),
                None if a[F_STUCK_2] == NOT_STUCK else int(a[F_STUCK_2]))

    @adc_stuck_code.setter
    def adc_stuck_code(self, codes: tuple[int | None, int | None]) -> None:
        c1, c2 = codes
        self.stick_sensor(0, c1)
        self.stick_sensor(1, c2)

    @property
    def encoder_glitch_counts(self) -> int:
        return int(self.array[F_GLITCH])

    @encoder_glitch_counts.setter
    def encoder_glitch_counts(self, counts: int) -> None:
        self.array[F_GLITCH] = operator.index(counts)

    @property
    def valve_stuck_open_mask(self) -> int:
        return int(self.array[F_OPEN_MASK])

    @valve_stuck_open_mask.setter
    def valve_stuck_open_mask(self, mask: int) -> None:
        self.array[F_OPEN_MASK] = operator.index(mask)

    @property
    def extra_isr_cycles(self) -> int:
        return int(self.array[F_EXTRA_CYCLES])

    @extra_isr_cycles.setter
    def extra_isr_cycles(self, cycles: int) -> None:
        self.array[F_EXTRA_CYCLES] = operator.index(cycles)

    def stick_sensor(self, channel: int, code: int | None) -> None:
        """Force pressure channel ``channel`` (0 or 1) to ``code`` (None: release)."""
        if channel not in (0, 1):
            raise ParameterError(f"pressure channel must be 0 or 1, got {channel!r}")
        self.array[F_STUCK_1 + channel] = NOT_STUCK if code is None else operator.index(code)

    def glitch_encoder(self, counts: int) -> None:
        """Add ``counts`` spurious flanks at the next decoder sample."""
        self.array[F_GLITCH] += operator.index(counts)

    def clear(self) -> None:
        """Remove every fault."""
        self.array[:] = 0
        self.array[F_STUCK_1] = self.array[F_STUCK_2] = NOT_STUCK

    def __repr__(self) -> str:
        return (f"JointFaults(adc_stuck_code={self.adc_stuck_code}, "
                f"encoder_glitch_counts={self.encoder_glitch_counts}, "
                f"valve_stuck_open_mask={self.valve_stuck_open_mask}, "
                f"extra_isr_cycles={self.extra_isr_cycles})")


@dataclass(slots=True)
class SensorFaults:
    """Faults of the sensor unit: ``stuck_words`` maps a telemetry register
    (``SN_*`` offset) to the int16 value its channel returns instead."""

    stuck_words: dict[int, int] = field(default_factory=dict)
    extra_isr_cycles: int = 0

    def clear(self) -> None:
        self.stuck_words = {}
        self.extra_isr_cycles = 0
