"""Feed random and mutated frames to every decoder of the wire protocol.

Each decoder must either accept a frame or reject it with a
``lucy_hil.errors.ProtocolError`` naming its counter; any other exception is
"unexpected" and a bug. For each decoder a third of the inputs are random, a
third are golden frames mutated (bit flips, byte changes, truncation,
extension, slices repeated, identifier and format changes), and a third are
mutated frames whose CRC was recomputed so that the checks behind the CRC
(version, type, length, units, reassembly) are reached. Accepted frames are
re-encoded and must decode to the same message.

Usage: ``python bench/fuzz_decoders.py [--count 100000] [--seed 1]``; exits 1
when any decoder raised an unexpected exception.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bus import frame, golden, mutate  # noqa: E402
from bus.can_framing import CanFraming  # noqa: E402
from bus.cobs_framing import CobsFraming  # noqa: E402
from bus.endpoint import Endpoint, Framing  # noqa: E402
from bus.errors import BusProtocolError  # noqa: E402
from bus.frame import CoreFraming  # noqa: E402
from bus.fx2 import TransferAssembler, packetize  # noqa: E402
from bus.messages import MsgType, spec_of  # noqa: E402


@dataclass
class Outcome:
    name: str
    inputs: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    unexpected: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def line(self) -> str:
        top = ", ".join(f"{k} {v}" for k, v in self.rejected.most_common(6))
        return (f"{self.name:<22} {self.inputs:>7} inputs  {self.accepted:>6} accepted  "
                f"{len(self.unexpected)} unexpected  {self.seconds:5.1f} s  [{top}]")


def _seed_units(framing: Framing) -> list[Any]:
    out: list[Any] = []
    for msg, seq in golden.MESSAGES.values():
        out += framing.encode(msg, seq)
    return out


def _random_can(rng: random.Random, fd: bool) -> can.Message:
    n = rng.choice((0, 1, 2, 4, 6, 8, 12, 16, 20, 24, 32, 48, 64)) if fd else rng.randrange(9)
    cid = rng.choice((rng.randrange(0x800), 0x100 + rng.randrange(0x100),
                      0x200 + rng.randrange(0xC0), 0x400 + rng.randrange(0xA0)))
    return can.Message(arbitration_id=cid, data=rng.randbytes(n), is_fd=fd,
                       is_extended_id=rng.random() < 0.02, check=False)


def _inputs(framing: Framing, rng: random.Random, count: int) -> Any:
    """``count`` units: random, mutated, and mutated with a valid CRC; on CAN also
    whole multi-frame messages with one frame damaged, to exercise reassembly."""
    seeds = _seed_units(framing)
    messages = [framing.encode(m, s) for m, s in golden.MESSAGES.values()]
    made = 0
    while made < count:
        kind = made % 3
        if kind == 0:
            if isinstance(framing, CanFraming):
                yield _random_can(rng, framing.fd)
            else:
                yield rng.randbytes(rng.randrange(0, 300))
            made += 1
        elif kind == 1:
            if isinstance(framing, CanFraming) and rng.random() < 0.2:
                units = list(rng.choice(messages))
                k = rng.randrange(len(units))
                units[k] = mutate.mutate(units[k], rng)
                yield from units[:count - made]
                made += min(len(units), count - made)
                continue
            yield mutate.mutate(rng.choice(seeds), rng)
            made += 1
        else:
            unit = rng.choice(seeds)
            if isinstance(framing, CobsFraming):
                core = mutate.core_of_serial(unit)
                yield mutate.serial_of_core(mutate.mutate_resealed(core, rng))
            else:
                yield mutate.mutate_resealed(unit, rng)
            made += 1


def _check_reencode(framing: Framing, seq: int, msg: Any) -> None:
    dec = framing.decoder(frozenset(int(t) for t in MsgType))
    got = [r for u in framing.encode(msg, seq) for r in dec.feed(u)]
    if got != [(seq % framing.seq_modulus, msg)]:
        raise AssertionError(f"re-encoding an accepted {spec_of(msg).mtype.name} differs")


def fuzz_decoder(name: str, framing: Framing, role: str, count: int,
                 rng: random.Random) -> Outcome:
    """Feed ``count`` inputs to an :class:`Endpoint` (decoder + sequence rules)."""
    out = Outcome(name)
    ep = Endpoint(framing, role)
    t0 = time.perf_counter()
    for unit in _inputs(framing, rng, count):
        out.inputs += 1
        before = ep.stats.as_dict()
        try:
            frames = ep.feed(unit, 0)
            for f in frames:
                _check_reencode(framing, f.seq, f.msg)
        except Exception:
            out.unexpected.append(traceback.format_exc(limit=4))
            ep = Endpoint(framing, role)
            continue
        out.accepted += len(frames)
        after = ep.stats.as_dict()
        for k, v in after.items():
            if k.endswith(("errors", "incomplete", "frames", "duplicates")) and \
                    v != before[k] and k not in ("wire_frames_received", "frames_received"):
                out.rejected[k] += v - before[k]
    out.seconds = time.perf_counter() - t0
    return out


def fuzz_core_decode(count: int, rng: random.Random) -> Outcome:
    """``bus.frame.decode`` alone: success or a BusProtocolError, nothing else."""
    out = Outcome("core frame decode")
    framing = CoreFraming()
    t0 = time.perf_counter()
    for data in _inputs(framing, rng, count):
        out.inputs += 1
        try:
            seq, msg = frame.decode(data)
            _check_reencode(framing, seq, msg)
            out.accepted += 1
        except BusProtocolError as exc:
            out.rejected[exc.stat] += 1
        except Exception:
            out.unexpected.append(traceback.format_exc(limit=4))
    out.seconds = time.perf_counter() - t0
    return out


def fuzz_fx2_packets(count: int, rng: random.Random) -> Outcome:
    """Packets through the FX2 transfer assembler into the gateway's endpoint."""
    out = Outcome("fx2 packets -> gateway")
    framing = CoreFraming()
    ep = Endpoint(framing, "robot")
    asm = TransferAssembler()
    t0 = time.perf_counter()
    for data in _inputs(framing, rng, count):
        out.inputs += 1
        try:
            packets = packetize(data[:2048])
            if rng.random() < 0.05:  # a lost packet
                packets.pop(rng.randrange(len(packets)))
            for p in packets:
                transfer = asm.push(p)
                if transfer is not None:
                    out.accepted += len(ep.feed(transfer, 0))
        except Exception:
            out.unexpected.append(traceback.format_exc(limit=4))
    out.rejected.update({k: v for k, v in ep.stats.as_dict().items()
                         if k.endswith("errors") and v})
    out.seconds = time.perf_counter() - t0
    return out


def fuzz_serial_stream(count: int, rng: random.Random) -> Outcome:
    """A continuous byte stream cut at random points into the COBS decoder."""
    out = Outcome("serial byte stream")
    framing = CobsFraming()
    ep = Endpoint(framing, "host")
    t0 = time.perf_counter()
    pending = b""
    for unit in _inputs(framing, rng, count):
        out.inputs += 1
        pending += unit
        while pending and (rng.random() < 0.7 or len(pending) > 2000):
            cut = rng.randrange(len(pending) + 1)
            chunk, pending = pending[:cut], pending[cut:]
            try:
                out.accepted += len(ep.feed(chunk, 0))
            except Exception:
                out.unexpected.append(traceback.format_exc(limit=4))
    out.rejected.update({k: v for k, v in ep.stats.as_dict().items()
                         if k.endswith("errors") and v})
    out.seconds = time.perf_counter() - t0
    return out


def run(count: int, seed: int) -> list[Outcome]:
    rng = random.Random(seed)
    jobs: list[Callable[[], Outcome]] = [
        lambda: fuzz_core_decode(count, rng),
        lambda: fuzz_decoder("fx2 host endpoint", CoreFraming(), "host", count, rng),
        lambda: fuzz_fx2_packets(count, rng),
        lambda: fuzz_decoder("serial robot endpoint", CobsFraming(), "robot", count, rng),
        lambda: fuzz_serial_stream(count, rng),
        lambda: fuzz_decoder("can classic host", CanFraming(False), "host", count, rng),
        lambda: fuzz_decoder("can classic robot", CanFraming(False), "robot", count, rng),
        lambda: fuzz_decoder("can fd host", CanFraming(True), "host", count, rng),
        lambda: fuzz_decoder("can fd robot", CanFraming(True), "robot", count, rng),
    ]
    return [job() for job in jobs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=100_000, help="inputs per decoder")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    outcomes = run(args.count, args.seed)
    for o in outcomes:
        print(o.line())
        for tb in o.unexpected[:3]:
            print(tb)
    total = sum(o.inputs for o in outcomes)
    bad = sum(len(o.unexpected) for o in outcomes)
    print(f"fuzz: {total} inputs to {len(outcomes)} decoders, {bad} unexpected exceptions")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
