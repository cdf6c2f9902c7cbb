"""What the bus path costs per 500 us period, in wall time on this machine.

Measures, with ``time.perf_counter``:

* encode + decode rates of the core frame (SETPOINTS, TELEMETRY), of the
  serial (COBS) framing and of the CAN FD layout;
* serve's look at its port when nothing arrived: a pty, and the TCP endpoint;
* one whole emulated period on ``emu://``: the host encodes SETPOINTS, four
  FX2 microframes move it, the FX2 gateway checks it, writes six setpoint
  blocks and reads seven telemetry blocks over the parallel bus (fake DPRAMs),
  builds the reply, and the host decodes TELEMETRY — the part of the closed
  loop's per-period cost that is the bus's;

and prints the virtual-time figures of the same period (FX2 turnaround,
parallel-bus time and margin) and each link's bus load at 2 kHz.

Usage: ``python bench/bench_bus.py [--seconds 1.0]``. The last line reads
``bus per-period cost: X us (...)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bus import can_framing, cobs_framing, frame, fx2, golden, params  # noqa: E402
from bus.crc import USING_C_EXTENSION  # noqa: E402
from bus.endpoint import Endpoint  # noqa: E402
from bus.fake_dpram import FakeRobot  # noqa: E402
from bus.link_emu import EmuLink, fx2_load_report  # noqa: E402
from bus.messages import REPLY_TYPES, REQUEST_TYPES, SPECS, MsgType  # noqa: E402


def rate(fn: Callable[[], object], seconds: float) -> float:
    """Calls per second of ``fn``: the best of batches of 200 calls over about
    ``seconds`` (the best batch is the least disturbed by other processes), after one
    call outside them (the compiled kernels it calls loaded)."""
    fn()
    batch = 200
    best = float("inf")
    t_end = time.perf_counter() + seconds
    while True:
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        dt = time.perf_counter() - t0
        best = min(best, dt)
        if t0 + dt >= t_end:
            return batch / best


def codec_rates(seconds: float) -> list[tuple[str, float]]:
    sp, sp_seq = golden.SETPOINTS, golden.SETPOINTS_SEQ
    tm, tm_seq = golden.TELEMETRY, golden.TELEMETRY_SEQ
    tm_image = SPECS[MsgType.TELEMETRY].image(tm)
    tm_array = np.array(tm_image, np.uint16)
    sp_b = frame.encode(sp, sp_seq)
    tm_b = frame.encode(tm, tm_seq)
    req = frozenset(REQUEST_TYPES)
    rep = frozenset(REPLY_TYPES)
    cobs = cobs_framing.CobsFraming()
    cobs_dec = cobs.decoder(rep)
    tm_serial = cobs.encode(tm, tm_seq)[0]
    fd = can_framing.CanFraming(True)
    fd_dec = fd.decoder(rep)
    tm_fd = fd.encode(tm, tm_seq)

    def fd_round() -> None:
        for m in fd.encode_image(MsgType.TELEMETRY, tm_seq, tm_image):
            fd_dec.feed(m)

    return [
        ("core SETPOINTS encode+decode", rate(lambda: frame.decode(frame.encode(sp, sp_seq), req),
                                              seconds)),
        ("core TELEMETRY encode(raw)+decode",
         rate(lambda: frame.decode(frame.encode_image(MsgType.TELEMETRY, tm_seq, tm_image), rep),
              seconds)),
        ("core TELEMETRY decode", rate(lambda: frame.decode(tm_b, rep), seconds)),
        ("core SETPOINTS decode", rate(lambda: frame.decode(sp_b, req), seconds)),
        # the image paths the host, the FX2 and the gateways run (one compiled call each)
        ("core TELEMETRY decode_image", rate(lambda: frame.decode_image(tm_b, rep), seconds)),
        ("core SETPOINTS decode_image", rate(lambda: frame.decode_image(sp_b, req), seconds)),
        ("core TELEMETRY encode_image (array)",
         rate(lambda: frame.encode_image(MsgType.TELEMETRY, tm_seq, tm_array), seconds)),
        ("serial TELEMETRY encode+decode",
         rate(lambda: cobs_dec.feed(cobs.encode_image(MsgType.TELEMETRY, tm_seq, tm_image)[0]),
              seconds)),
        ("serial TELEMETRY decode", rate(lambda: cobs_dec.feed(tm_serial), seconds)),
        ("CAN FD TELEMETRY encode+decode", rate(fd_round, seconds)),
        ("CAN FD TELEMETRY decode", rate(lambda: [fd_dec.feed(m) for m in tm_fd], seconds)),
    ]


def idle_polls(seconds: float) -> list[tuple[str, float]]:
    """Calls per second of serve's look at its robot port when nothing arrived (its
    gateway looks every 125 us and at every arrival: ~10 000 looks a second): the
    master of a pty (``FdPort``, ``FIONREAD``), and the TCP endpoint with a quiet host
    connected, looking for a newcomer at every poll (``TCP_ACCEPT_EVERY_NS`` 0, as
    before 2026-12-25) and as shipped."""
    import os
    import socket

    from bus.ports import FdPort, TcpServerPort

    master, slave = os.openpty()
    pty = FdPort(master)
    server = TcpServerPort("127.0.0.1", 0)
    host = socket.create_connection(server.address, timeout=2.0)
    shipped = params.TCP_ACCEPT_EVERY_NS
    try:
        t_end = time.monotonic() + 2.0
        while server.conn is None and time.monotonic() < t_end:
            server.in_waiting  # noqa: B018 - takes the host in
        if server.conn is None:
            raise RuntimeError("the TCP endpoint took no host in within 2 s")
        out = [("idle look, pty (FdPort)", rate(lambda: pty.in_waiting, seconds))]
        params.TCP_ACCEPT_EVERY_NS = 0
        out.append(("idle look, TCP, accept every poll",
                    rate(lambda: server.in_waiting, seconds)))
        params.TCP_ACCEPT_EVERY_NS = shipped
        out.append(("idle look, TCP (TcpServerPort)", rate(lambda: server.in_waiting, seconds)))
        return out
    finally:
        params.TCP_ACCEPT_EVERY_NS = shipped
        host.close()
        server.close()
        pty.close()
        os.close(slave)


def emu_period(seconds: float, block_ports: bool) -> tuple[float, float, float]:
    """Wall us per emulated period: total, host side alone, robot side alone."""
    link = EmuLink()
    robot = FakeRobot(block_ports=block_ports)
    gw = link.gateway
    sp = golden.SETPOINTS
    t = [0]
    mf = params.MICROFRAME_NS

    def period() -> None:
        link.send(sp)
        for _ in range(4):
            t[0] += mf
            gw.microframe(t[0], robot.bus)
        link.recv_latest()

    try:
        for _ in range(50):
            period()
        total = 1e6 / rate(period, seconds)
        ep = Endpoint(frame.CoreFraming(), "host")
        replies = [frame.encode(golden.TELEMETRY._replace(ack=k), k) for k in range(1, 4097)]
        k = [0]

        def host_only() -> None:
            ep.encode(sp)
            ep.feed(replies[k[0] & 4095], 0)
            k[0] += 1

        host = 1e6 / rate(host_only, seconds / 2)
    finally:
        link.close()
    return total, host, total - host


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    args = ap.parse_args(argv)
    print(f"crcmod C extension: {USING_C_EXTENSION}")
    for name, per_s in codec_rates(args.seconds / 4):
        print(f"{name:<36} {per_s:>10,.0f} frames/s  {1e6 / per_s:6.1f} us")
    for name, per_s in idle_polls(args.seconds / 4):
        print(f"{name:<36} {per_s:>10,.0f} looks/s   {1e6 / per_s:6.1f} us")
    word_total, _, _ = emu_period(args.seconds, block_ports=False)
    total, host, robot = emu_period(args.seconds, block_ports=True)
    print(f"emu period, word-by-word DPRAM ports   {word_total:6.1f} us")
    print(f"emu period, block DPRAM ports          {total:6.1f} us "
          f"(host endpoint {host:.1f} us; link, FX2, gateway, bus, fake DPRAMs {robot:.1f} us)")
    b = fx2.budget_ns()
    print(f"virtual time: FX2 turnaround {b['turnaround_ns'] / 1e3:.1f} us, parallel bus "
          f"{b['bus_ns'] / 1e3:.1f} us ({b['bus_words']} words), reply "
          f"{b['round_trip_ns'] / 1e3:.0f} us after the request, margin "
          f"{b['margin_ns'] / 1e3:.0f} us of {params.PERIOD_NS / 1e3:.0f} us")
    loads = [fx2_load_report(params.Fx2Timing(), params.RATE_HZ),
             cobs_framing.load_report(params.SERIAL_DEFAULT_BAUD, params.RATE_HZ),
             can_framing.load_report(False, params.CAN_DEFAULT_BITRATE,
                                     params.CAN_DEFAULT_BITRATE, params.RATE_HZ),
             can_framing.load_report(True, params.CAN_DEFAULT_BITRATE,
                                     params.CAN_DEFAULT_DATA_BITRATE, params.RATE_HZ)]
    for r in loads:
        print(f"load at {params.RATE_HZ} Hz: {r.medium:<26} {r.percent:7.1f} %  "
              f"(at most {r.max_rate_hz} Hz)")
    budget_us = params.PERIOD_NS / 1e3
    print(f"bus per-period cost: {total:.1f} us (host encode+decode {host:.1f} us; link, FX2 "
          f"model, gateway, parallel bus, fake DPRAMs {robot:.1f} us) = "
          f"{100 * total / budget_us:.1f} % of a real-time period; alone "
          f"{budget_us / total:.0f}x faster than real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
