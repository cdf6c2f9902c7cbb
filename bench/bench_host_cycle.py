"""Benchmark: the host cycle, telemetry in -> setpoints out, per 500 us period.

Records the telemetry stream of an emulated run of a scenario (default
``hil_tests/scenarios/paper_single_support.toml``): every FX2 transfer the
host read, period by period, and the SETPOINTS it sent. Then replays that
stream into a fresh host (the scenario's :class:`host_pc.cycle.HostController`
behind a :class:`host_pc.link_io.LinkCycle`) over a link whose medium is a
queue, once per framing: ``fx2`` (core frames, as ``emu://`` carries them),
``serial`` (COBS) and CAN FD and classic CAN (the replies re-encoded in that
framing, their ``ack`` renumbered to the replaying host's requests). One timed
period (``time.perf_counter_ns`` around ``LinkCycle(period)``) is what the host
does each period: take the newest reply off the link (framing, CRC, sequence
checks, decode), the alpha-beta observer, computed torque (eq. 3), delta-p
(eqs. 4-7), and the SETPOINTS request out (image, framing, CRC). The garbage
collector is off while timing, as in the real-time loop
(:mod:`host_pc.realtime`). Each repeat is a new host over every period of the
run; p50/p99 are over all repeats' periods; the ranges are over the repeats.
The replayed setpoints are checked against the recorded run's (the same
host on the same telemetry sends the same words).

    .venv/bin/python bench/bench_host_cycle.py [--repeats N] [--scenario FILE]

Last line (the FX2 framing): ``host cycle p50: X us; p99: Y us``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bus import params  # noqa: E402
from bus.can_framing import CanFraming  # noqa: E402
from bus.cobs_framing import CobsFraming  # noqa: E402
from bus.endpoint import Framing  # noqa: E402
from bus.frame import CoreFraming, decode  # noqa: E402
from bus.link import Link, LinkUrl  # noqa: E402
from bus.load import LoadReport  # noqa: E402
from bus.messages import SPECS, MsgType, spec_of  # noqa: E402
from hil_tests.scenario import load_scenario  # noqa: E402
from hil_tests.spec import BenchSpec, build_host, spec_from_scenario  # noqa: E402
from hil_tests.testbench import Testbench  # noqa: E402
from host_pc.cycle import HostController  # noqa: E402
from host_pc.link_io import LinkCycle  # noqa: E402

DEFAULT_SCENARIO = "hil_tests/scenarios/paper_single_support.toml"
FRAMINGS: dict[str, Any] = {"fx2": CoreFraming, "serial": CobsFraming,
                            "can-fd": lambda: CanFraming(True),
                            "can-classic": lambda: CanFraming(False)}


class ReplayLink(Link):
    """A host link whose medium is a queue the bench fills (``inbox``); what the
    host sends collects in ``sent``."""

    scheme = "replay"

    def __init__(self, framing: Framing) -> None:
        super().__init__("replay://", framing)
        self.inbox: deque[Any] = deque()
        self.sent: list[Any] = []

    @classmethod
    def from_url(cls, u: LinkUrl) -> Link:  # pragma: no cover - not opened by URL
        raise NotImplementedError

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:  # pragma: no cover
        raise NotImplementedError

    def _write_unit(self, unit: Any) -> None:
        self.sent.append(unit)

    def _read_unit(self, timeout_ns: int) -> Any | None:
        return self.inbox.popleft() if self.inbox else None


def _image(transfer: bytes) -> tuple[int, MsgType, list[int]]:
    """(seq, type, word image) of a core frame."""
    seq, msg = decode(transfer)
    spec = spec_of(msg)
    return seq, spec.mtype, list(spec.image(msg))


def record(scenario: str) -> tuple[BenchSpec, list[list[bytes]], list[list[int]]]:
    """Run the scenario on ``emu://``: per host period the FX2 transfers the host
    read, and the SETPOINTS images it sent after the release."""
    spec = spec_from_scenario(load_scenario(scenario))
    spec = dataclasses.replace(spec, link_url="emu://")
    tb = Testbench(spec)
    channel = tb.link.channel
    per_period: list[list[bytes]] = []
    pending: list[bytes] = []
    sent: list[list[int]] = []
    host = tb.host
    assert isinstance(host, HostController)
    take, submit, step = channel.host_take, channel.host_submit, host.step_image

    def host_take() -> tuple[bytes, int] | None:
        item = take()
        if item is not None:
            pending.append(item[0])
        return item

    def host_submit(transfer: bytes) -> None:
        if per_period:  # after the release: the periods' requests
            _seq, mtype, image = _image(transfer)
            if mtype == MsgType.SETPOINTS:
                sent.append(image)
        submit(transfer)

    def host_step(*args: Any, **kwargs: Any) -> Any:
        per_period.append(pending.copy())
        pending.clear()
        return step(*args, **kwargs)

    channel.host_take, channel.host_submit = host_take, host_submit  # type: ignore[method-assign]
    host.step_image = host_step  # type: ignore[method-assign]
    tb.run()
    tb.close()
    return spec, per_period, sent


def replay_units(per_period: list[list[bytes]], framing: Framing) -> list[list[Any]]:
    """The recorded replies in ``framing``'s units, acking the replaying host's
    requests (one SETPOINTS per period from ``params.FIRST_SEQ``)."""
    out: list[list[Any]] = []
    for k, transfers in enumerate(per_period):
        units: list[Any] = []
        for t in transfers:
            seq, mtype, image = _image(t)
            image[0] = (params.FIRST_SEQ + k - 1) & 0xFFFF  # the previous period's request
            units += framing.encode_image(mtype, seq, image)
        out.append(units)
    return out


def run_once(spec: BenchSpec, framing: Framing, units: list[list[Any]],
             ) -> tuple[np.ndarray, list[Any]]:
    """One replay with a new host: per-period ns, and the units it sent."""
    _context, host = build_host(spec)
    link = ReplayLink(framing)
    cycle = LinkCycle(host, link)
    times = np.empty(len(units), np.int64)
    perf = time.perf_counter_ns
    inbox = link.inbox
    gc.collect()
    gc.disable()
    try:
        for k, arrived in enumerate(units):
            inbox.extend(arrived)
            t0 = perf()
            cycle(k)
            times[k] = perf() - t0
    finally:
        gc.enable()
    link.close()
    return times, link.sent


def sent_images(framing: Framing, sent: list[Any]) -> list[list[int]]:
    """The SETPOINTS images in what the replaying host sent."""
    decoder = framing.decoder({int(MsgType.SETPOINTS), int(MsgType.CONFIG)})
    out = []
    for unit in sent:
        for r in decoder.feed(unit):
            assert not isinstance(r, Exception), r
            if spec_of(r[1]).mtype == MsgType.SETPOINTS:
                out.append(list(SPECS[MsgType.SETPOINTS].image(r[1])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO)
    ap.add_argument("--framings", default=",".join(FRAMINGS),
                    help=f"comma-separated, of {', '.join(FRAMINGS)}; fx2 is reported last")
    args = ap.parse_args()
    t = time.perf_counter()
    spec, per_period, recorded = record(args.scenario)
    print(f"recorded {len(per_period)} host periods of {args.scenario} on emu:// "
          f"({time.perf_counter() - t:.1f} s); replaying {args.repeats} times per framing")
    names = [n for n in args.framings.split(",") if n != "fx2"]
    if "fx2" in args.framings.split(","):
        names.append("fx2")
    result = ""
    for name in names:
        framing = FRAMINGS[name]()
        units = replay_units(per_period, framing)
        run_once(spec, framing, units[:50])  # warm-up: kernels loaded, caches filled
        runs = [run_once(spec, framing, units) for _ in range(args.repeats)]
        same = all(sent_images(framing, s) == recorded for _, s in runs)
        us = np.concatenate([r[0] for r in runs]) / 1e3
        p50s = [np.percentile(r[0], 50) / 1e3 for r in runs]
        p99s = [np.percentile(r[0], 99) / 1e3 for r in runs]
        p50, p99 = np.percentile(us, 50), np.percentile(us, 99)
        print(f"{name:12s} p50 {p50:6.1f} us (repeats {min(p50s):.1f}-{max(p50s):.1f}), "
              f"p99 {p99:6.1f} us ({min(p99s):.1f}-{max(p99s):.1f}), max {us.max():7.1f} us, "
              f"mean {us.mean():5.1f} us; setpoints as recorded: {'yes' if same else 'NO'}")
        result = f"host cycle p50: {p50:.1f} us; p99: {p99:.1f} us"
    print(result)


if __name__ == "__main__":
    main()
