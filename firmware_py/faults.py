"""Fault-injection points of the emulated hardware.

Each unit owns one instance (``unit.faults``); a fault scenario sets its
fields between ISRs. They act on the *hardware* the firmware sees (pins,
converters, counters, drivers), never on the firmware's logic, so the
firmware's own detection (status bits ST_*) is what a test observes.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(slots=True)
class JointFaults:
    """Faults of one joint unit's hardware.

    ``adc_stuck_code``: per pressure channel (muscle 1, muscle 2), a code the
    converter returns instead of the conversion (e.g. 0 or 4095: a sensor at a
    rail), or ``None``.
    ``encoder_glitch_counts``: spurious flanks the TPU counts at its next
    sample (one-shot; the count register keeps the slip).
    ``valve_stuck_open_mask``: port lines whose valves are open whatever the
    firmware writes (a shorted driver or a jammed valve); OR'ed into the
    returned pins, not into the firmware's port register, from the next port
    write (ISR) or reset on.
    ``extra_isr_cycles``: cycles added to every ISR (a slow bus, a hog).
    """

    adc_stuck_code: list[int | None] = field(default_factory=lambda: [None, None])
    encoder_glitch_counts: int = 0
    valve_stuck_open_mask: int = 0
    extra_isr_cycles: int = 0

    def stick_sensor(self, channel: int, code: int | None) -> None:
        """Force pressure channel ``channel`` (0 or 1) to ``code`` (None: release)."""
        self.adc_stuck_code[channel] = code

    def glitch_encoder(self, counts: int) -> None:
        """Add ``counts`` spurious flanks at the next decoder sample."""
        self.encoder_glitch_counts += counts

    def clear(self) -> None:
        """Remove every fault."""
        self.adc_stuck_code = [None, None]
        self.encoder_glitch_counts = 0
        self.valve_stuck_open_mask = 0
        self.extra_isr_cycles = 0


@dataclass(slots=True)
class SensorFaults:
    """Faults of the sensor unit: ``stuck_words`` maps a telemetry register
    (``SN_*`` offset) to the int16 value its channel returns instead."""

    stuck_words: dict[int, int] = field(default_factory=dict)
    extra_isr_cycles: int = 0

    def clear(self) -> None:
        self.stuck_words = {}
        self.extra_isr_cycles = 0
