"""Counters of one side of a link (host link or robot gateway)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

#: Counters that each count one dropped frame (a decoder's ``stat`` names one).
ERROR_COUNTERS = ("crc_errors", "length_errors", "framing_errors", "version_errors",
                  "type_errors", "unit_errors", "incomplete", "protocol_errors")


@dataclass(slots=True)
class LinkStats:
    """What one side of a link saw. Frames are protocol messages; wire frames are
    what the medium carries (USB transfers, COBS frames, CAN frames).

    Dropped on receive: each of :data:`ERROR_COUNTERS`, ``duplicates`` (same
    sequence as the newest accepted) and ``late_frames`` (older than the newest
    accepted: reordered or delayed). Counted but kept: ``sequence_gaps`` (frames
    missing before the one accepted), ``resyncs`` (a sequence jump too far back
    to be a late frame: the peer restarted), ``stale_replies`` (a reply to an
    older request than the newest one sent), ``stale_blocks`` (reply blocks of a
    present unit whose data did not change since the previous read).
    """

    frames_sent: int = 0
    frames_received: int = 0
    wire_frames_sent: int = 0
    wire_frames_received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    framing_errors: int = 0
    version_errors: int = 0
    type_errors: int = 0
    unit_errors: int = 0
    incomplete: int = 0
    protocol_errors: int = 0
    sequence_gaps: int = 0
    duplicates: int = 0
    late_frames: int = 0
    resyncs: int = 0
    stale_replies: int = 0
    stale_blocks: int = 0
    foreign_frames: int = 0
    timeouts: int = 0
    naks: int = 0

    @property
    def decode_errors(self) -> int:
        """Frames dropped because they broke the wire format."""
        # spelled out: the gateway reads this every period
        return (self.crc_errors + self.length_errors + self.framing_errors
                + self.version_errors + self.type_errors + self.unit_errors + self.incomplete
                + self.protocol_errors)

    @property
    def dropped(self) -> int:
        """All frames dropped on receive."""
        return self.decode_errors + self.duplicates + self.late_frames

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def reset(self) -> None:
        for f in fields(self):
            setattr(self, f.name, 0)
