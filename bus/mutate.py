"""Ways to damage wire units: for the conformance suite, the tests and the fuzzer.

A unit is ``bytes`` (an FX2 transfer, a serial chunk) or a ``can.Message``.
:func:`resealed` rebuilds a damaged core frame or CAN frame with a correct CRC,
so that the checks behind the CRC (version, type, length, units) are reached.
"""

from __future__ import annotations

import random
from typing import Any

import can
from cobs import cobs

from bus.crc import crc8, crc16
from bus.frame import CRC_BYTES
from bus.frame import decode as core_decode


def n_bits(unit: Any) -> int:
    """Bits a single-bit flip can hit: every data bit (and the 11 ID bits of a CAN frame)."""
    if isinstance(unit, can.Message):
        return 11 + 8 * len(unit.data)
    return 8 * len(unit)


def flip_bit(unit: Any, bit: int) -> Any:
    """``unit`` with bit ``bit`` inverted (CAN: bits 0-10 are the identifier)."""
    if isinstance(unit, can.Message):
        if bit < 11:
            return clone(unit, arbitration_id=unit.arbitration_id ^ (1 << bit))
        data = bytearray(unit.data)
        data[(bit - 11) // 8] ^= 1 << ((bit - 11) % 8)
        return clone(unit, data=bytes(data))
    data = bytearray(unit)
    data[bit // 8] ^= 1 << (bit % 8)
    return bytes(data)


def clone(m: can.Message, **changes: Any) -> can.Message:
    """A copy of a CAN frame with some fields changed."""
    fields: dict[str, Any] = {
        "arbitration_id": m.arbitration_id, "data": bytes(m.data), "is_fd": m.is_fd,
        "is_extended_id": m.is_extended_id, "bitrate_switch": m.bitrate_switch,
        "is_remote_frame": m.is_remote_frame, "is_error_frame": m.is_error_frame}
    fields.update(changes)
    return can.Message(check=False, **fields)


def reseal_core(frame: bytes) -> bytes:
    """A core frame's bytes with its CRC recomputed."""
    body = frame[:-CRC_BYTES] if len(frame) >= CRC_BYTES else b""
    return body + crc16(body).to_bytes(2, "big")


def reseal_can(m: can.Message) -> can.Message:
    """A CAN frame with its E2E CRC recomputed over its (possibly altered) data."""
    data = bytearray(m.data)
    idb = m.arbitration_id.to_bytes(2, "big")
    if m.is_fd and len(data) >= 2:
        data[0:2] = crc16(idb + bytes(data[2:])).to_bytes(2, "big")
    elif len(data) >= 1:
        data[0] = crc8(idb + bytes(data[1:]))
    return clone(m, data=bytes(data))


def core_of_serial(unit: bytes) -> bytes:
    """The core frame inside one COBS-encoded, 0x00-terminated unit."""
    return bytes(cobs.decode(unit.rstrip(b"\x00")))


def serial_of_core(frame: bytes) -> bytes:
    return bytes(cobs.encode(frame)) + b"\x00"


def mutate(unit: Any, rng: random.Random) -> Any:
    """One random mutation: bit flips, byte changes, truncation, extension, a
    duplicated slice, random bytes; for CAN also identifier and format changes.
    The CRC is left as it was (see :func:`reseal_core`, :func:`reseal_can`)."""
    if isinstance(unit, can.Message):
        data = bytearray(unit.data)
        choice = rng.randrange(6)
        if choice == 0:
            return flip_bit(unit, rng.randrange(n_bits(unit)))
        if choice == 1 and data:
            data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
            return clone(unit, data=bytes(data))
        if choice == 2:
            return clone(unit, data=bytes(data[:rng.randrange(len(data) + 1)]))
        if choice == 3:
            extra = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
            return clone(unit, data=bytes(data + extra)[:64])
        if choice == 4:
            return clone(unit, arbitration_id=rng.randrange(0x800))
        return clone(unit, is_fd=not unit.is_fd)
    data = bytearray(unit)
    choice = rng.randrange(6)
    if choice == 0 and data:
        for _ in range(rng.randrange(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif choice == 1 and data:
        data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
    elif choice == 2:
        del data[rng.randrange(len(data) + 1):]
    elif choice == 3:
        data += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 600)))
    elif choice == 4 and data:
        a = rng.randrange(len(data))
        data[a:a] = data[a:a + rng.randrange(1, 32)]
    else:
        data = bytearray(rng.randbytes(rng.randrange(0, 600)))
    return bytes(data)


def mutate_resealed(unit: Any, rng: random.Random) -> Any:
    """A mutation with a recomputed CRC, so the checks behind the CRC are reached
    (a core frame or a CAN frame; it may well decode as a different valid frame)."""
    if isinstance(unit, can.Message):
        return reseal_can(mutate(unit, rng))
    return reseal_core(mutate(unit, rng))


def is_core_frame(data: bytes) -> bool:
    """Whether ``data`` decodes as a core frame (any type)."""
    try:
        core_decode(data)
    except Exception:
        return False
    return True
