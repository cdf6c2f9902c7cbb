"""Benchmark: emulated ISR calls per wall-clock second.

Runs six joint units and the sensor unit on the virtual clock for a few
simulated seconds: each period a stand-in for the gateway writes a fresh
setpoint block into every joint unit's DPRAM (block writes on the host port)
and reads each telemetry block back, then every unit's ISR runs with pins
from a slow sine "plant". Prints ISR calls per wall second (the ISR alone,
best of several repeats), the cost of one joint-unit and one sensor-unit ISR,
the firmware-only real-time factor for the 7-unit robot at 2 kHz, and the
emulated CPU load per unit.

    .venv/bin/python bench/bench_firmware.py [--seconds S] [--repeats N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from bus import regmap
from firmware_py.joint_unit import JointPins, JointUnit
from firmware_py.params import JointUnitParams, SensorUnitParams
from firmware_py.sensor_unit import SensorPins, SensorUnit

_WORD_NS = 100  # stand-in gateway: one parallel-bus word per 100 ns


def run(seconds: float, seed: int,
        ) -> tuple[float, float, int, list[JointUnit], SensorUnit, float, float]:
    """Simulate ``seconds``; returns (ISR wall s, total wall s, ISR calls, units,
    wall s in joint-unit ISRs, wall s in sensor-unit ISRs)."""
    seeds = np.random.SeedSequence(seed).spawn(regmap.N_UNITS)
    period_ns = 500_000
    joints = [JointUnit(JointUnitParams(), k, np.random.default_rng(seeds[k]),
                        first_isr_ns=37_000 * k + 100_000) for k in range(regmap.N_JOINT_UNITS)]
    sensor = SensorUnit(SensorUnitParams(), np.random.default_rng(seeds[-1]),
                        first_isr_ns=260_000)
    jpins = [JointPins() for _ in joints]
    spins = SensorPins(fx_n=3.0, fy_n=290.0, cop_x_m=0.02, body_angle_rad=0.05)
    n_periods = int(seconds * 2000)
    flags = regmap.SPF_ENABLE | regmap.SPF_PI_ENABLE | regmap.SPF_RESET_FAULTS
    t_isr = 0.0
    t_sensor = 0.0
    n_isr = 0
    perf = time.perf_counter
    start = perf()
    for k in range(n_periods):
        t0 = k * period_ns
        seq = (k + 1) & 0xFFFF
        theta_des = round(300 * math.sin(2 * math.pi * 0.5 * t0 * 1e-9))
        for j, u in enumerate(joints):
            tw = t0 + 5_000 + 2_000 * j
            u.dpram.host_write_block(regmap.SP_SEQ_BEGIN, [
                seq, flags, theta_des & 0xFFFF, 2000, 150], tw, _WORD_NS)
            u.dpram.host_write(regmap.SP_SEQ, seq, tw + 6 * _WORD_NS)
            u.dpram.host_read_block(regmap.TM_SEQ_BEGIN, 16, tw + 1_000, _WORD_NS)
            p = jpins[j]
            p.angle_rad = 0.04 * math.sin(2 * math.pi * 0.5 * t0 * 1e-9)
            p.p1_abs_pa = 101_325.0 + 2.0e5 + 1.0e4 * math.sin(t0 * 1e-7)
            p.p2_abs_pa = 101_325.0 + 1.8e5
        a = perf()
        for j, u in enumerate(joints):
            while u.next_isr_ns() < t0 + period_ns:
                u.isr(u.next_isr_ns(), jpins[j])
                n_isr += 1
        b = perf()
        while sensor.next_isr_ns() < t0 + period_ns:
            sensor.isr(sensor.next_isr_ns(), spins)
            n_isr += 1
        c = perf()
        t_isr += c - a
        t_sensor += c - b
    return t_isr, perf() - start, n_isr, joints, sensor, t_isr - t_sensor, t_sensor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    best = None
    for _ in range(args.repeats):
        result = run(args.seconds, args.seed)
        if best is None or result[0] < best[0]:
            best = result
    assert best is not None
    t_isr, t_total, n_isr, joints, sensor, t_joint, t_sensor = best
    rate = n_isr / t_isr
    needed = regmap.N_UNITS * 2000
    n_sensor = sensor.stats().isr_count
    print(f"ISR calls: {n_isr} in {t_isr:.3f} s wall (ISR only), best of {args.repeats}")
    print(f"ISR calls per wall second: {rate:,.0f}  ({1e6 / rate:.2f} us per call)")
    print(f"joint-unit ISR {1e6 * t_joint / (n_isr - n_sensor):.2f} us, "
          f"sensor-unit ISR {1e6 * t_sensor / n_sensor:.2f} us (with the driving loop)")
    print(f"firmware-only real-time factor, 7 units at 2 kHz: {rate / needed:.1f}x")
    print(f"with the stand-in gateway's DPRAM traffic: "
          f"{args.seconds / t_total:.1f}x real time ({t_total:.3f} s wall)")
    for u in joints:
        s = u.stats()
        print(f"joint unit {u.unit}: CPU load mean {100 * s.cpu_load_mean:.1f} %, "
              f"max {100 * s.cpu_load_max:.1f} %, overruns {s.overruns}, "
              f"stale {s.stale_periods}, status 0x{u.status:04x}")
    s = sensor.stats()
    print(f"sensor unit: CPU load mean {100 * s.cpu_load_mean:.1f} %, overruns {s.overruns}")


if __name__ == "__main__":
    main()
