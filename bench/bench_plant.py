"""Benchmark: the plant's real-time factor, and the same model through scipy's solve_ivp.

Runs ``--duration`` s (default 1 s) of single support with all twelve muscles
active: every 500 us a simple bang-bang law (1 or all inlets / outlets, the
multi-level scheme of paper §3.4) drives each muscle toward its own sinusoidal
pressure target, so valves switch at control rate and every chamber sees flow.
Only the plant's own calls are timed (not the bench's valve law). Then it
integrates the first ``--scipy-duration`` s of the *same* right-hand side with
``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6, per-state atol), segment by
segment with the same valve schedule, twice: once calling the plant's compiled
kernel, once its plain-Python source (the same code with numba disabled, in a
child process: the reference "a plain scipy integration" means). It prints the
real-time factors (simulated s per wall s), the ratios and how far the
solutions differ.

    .venv/bin/python bench/bench_plant.py [--duration 1.0] [--scipy-duration 0.02]

Last line: ``plant real-time factor: X; vs scipy reference: Y``.

``--model walking`` benchmarks the walking plant (:class:`plant.walking.WalkingPlant`)
instead: ``--duration`` s of the robot on the floor in double support, squatting
at 1 Hz (ankles +/-5, knees +/-10, hips -/+5 deg about ``STANDING_POSE_DEG``,
upper body upright) under a torque law of the host's kind - static torques of
the pose (``FloatingMechanics.static_joint_torques``) + PD, through the host's
delta-p unit (eq. 7, pm = 2 bar) - and the same multi-level bang-bang valve
law, every 500 us: all four contact points loaded, valves switching at control
rate, every chamber seeing flow. Only the plant's calls are timed, in wall time
and in the CPU time the process got (the same on a quiet core; on a shared one
the CPU-time figure is what a free core would give). It runs LucyPlant's
workload in the same process too, for the ratio.
Last line: ``walking plant real-time factor: X (Z on CPU time; LucyPlant in the same
run: Y)``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

from host_pc.delta_p import DeltaPUnit
from plant.integrator import IX_P, STATE_SIZE, evaluate_into
from plant.params import PA_PER_BAR
from plant.plant import LucyPlant
from plant.walking import STANDING_POSE_DEG, WalkingPlant

PERIOD_NS = 500_000
POSE_RAD = np.radians([3.0, 25.0, -12.0, -18.0, 30.0, 0.0])
MBAR_PA = 100.0


def valve_port(p_gauge_pa: np.ndarray, p_des_pa: np.ndarray) -> list[int]:
    """Per joint 12-bit ports of a multi-level bang-bang (25 / 60 mbar levels)."""
    ports = []
    for k in range(6):
        port = 0
        for i in range(2):
            e = p_des_pa[2 * k + i] - p_gauge_pa[2 * k + i]
            if e > 60 * MBAR_PA:
                bits = 0b000011
            elif e > 25 * MBAR_PA:
                bits = 0b000001
            elif e < -60 * MBAR_PA:
                bits = 0b111100
            elif e < -25 * MBAR_PA:
                bits = 0b000100
            else:
                bits = 0
            port |= bits << (6 * i)
        ports.append(port)
    return ports


def targets(t_s: float) -> np.ndarray:
    phase = np.arange(12) * 0.5
    return (2.0 + 0.6 * np.sin(2 * np.pi * 3.0 * t_s + phase)) * PA_PER_BAR


def warm_up(plant: LucyPlant) -> None:
    """Every entry point the timed loop calls, called on ``plant``: the kernels compiled
    (or loaded from numba's cache) outside the timed loop. A valve command, the RK4
    to it, to its effect (the inputs due at the end), past the next one (a split)."""
    plant.command_valves(0, 0, 0b000011)
    plant.advance_to(PERIOD_NS)
    plant.command_valves(PERIOD_NS + 1, 1, 0b000011)
    plant.advance_to(2 * PERIOD_NS)
    plant.advance_to(4 * PERIOD_NS)


def run_plant(duration_s: float,
              ) -> tuple[LucyPlant, float, float, list[tuple[np.ndarray, np.ndarray]]]:
    """The timed run: (plant at the end, wall s and CPU s of its calls, the valve counts
    in force during each period)."""
    plant = LucyPlant(joint_angles_rad=POSE_RAD, gauge_pressures_pa=2.0 * PA_PER_BAR)
    warm_up(plant)
    plant = LucyPlant(joint_angles_rad=POSE_RAD, gauge_pressures_pa=2.0 * PA_PER_BAR)
    schedule = []
    n = int(round(duration_s * 1e9 / PERIOD_NS))
    wall = cpu = 0.0  # only the plant's own calls are timed, not the bench's valve law
    for k in range(n):
        t = k * PERIOD_NS
        ports = valve_port(plant.x[IX_P], targets(t * 1e-9))
        start, start_cpu = time.perf_counter(), time.process_time()
        for joint, port in enumerate(ports):
            plant.command_valves(t, joint, port)
        plant.advance_to(t + PERIOD_NS)
        wall += time.perf_counter() - start
        cpu += time.process_time() - start_cpu
        schedule.append(plant.valve_counts_open())
    return plant, wall, cpu, schedule


def run_scipy(duration_s: float, schedule: list[tuple[np.ndarray, np.ndarray]],
              ) -> tuple[np.ndarray, float, float]:
    """The same model with solve_ivp; valve counts per 500 us segment from ``schedule``.

    The delayed commands take effect on period boundaries here (they are issued
    on them), so replaying the counts in force at each segment start is exact.
    Returns the end state, wall s and CPU s.
    """
    ref = LucyPlant(joint_angles_rad=POSE_RAD, gauge_pressures_pa=2.0 * PA_PER_BAR)
    x = ref.x.copy()
    kernel = evaluate_into  # the plant's own right-hand side
    atol = np.concatenate([np.full(6, 1e-9), np.full(6, 1e-7), np.full(12, 1e-2),
                           np.full(12, 1e-12), np.full(STATE_SIZE - 36, 1e-12)])
    assert atol.size == STATE_SIZE
    n = int(round(duration_s * 1e9 / PERIOD_NS))
    kernel(x, ref._packed, ref._packed_c, np.zeros(STATE_SIZE))  # compile outside the timing
    start, start_cpu = time.perf_counter(), time.process_time()
    for k in range(n):
        ref._n_in[:], ref._n_out[:] = schedule[k]  # the valve counts in force

        def f(_t: float, y: np.ndarray) -> np.ndarray:
            out = np.zeros(STATE_SIZE)
            kernel(y, ref._packed, ref._packed_c, out)
            return out

        sol = solve_ivp(f, (0.0, PERIOD_NS * 1e-9), x, method="RK45", rtol=1e-6, atol=atol)
        x = sol.y[:, -1]
    return x, time.perf_counter() - start, time.process_time() - start_cpu


def _plain_reference(duration_s: float, schedule: list[tuple[np.ndarray, np.ndarray]],
                     ) -> tuple[np.ndarray, float, float]:
    """Run :func:`run_scipy` in a child process with numba disabled (plain Python)."""
    payload = json.dumps({"duration": duration_s,
                          "schedule": [[a.tolist(), b.tolist()] for a, b in schedule]})
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    res = subprocess.run([sys.executable, __file__, "--reference-child"], input=payload,
                         capture_output=True, text=True, env=env, check=True)
    out = json.loads(res.stdout)
    return np.array(out["x"]), float(out["wall"]), float(out["cpu"])


def _reference_child() -> None:
    data = json.loads(sys.stdin.read())
    schedule = [(np.array(a, dtype=np.int64), np.array(b, dtype=np.int64))
                for a, b in data["schedule"]]
    x, wall, cpu = run_scipy(data["duration"], schedule)
    print(json.dumps({"x": x.tolist(), "wall": wall, "cpu": cpu}))


#: Walking workload: squat amplitudes (deg, unit order), frequency, PD gains, pm.
SQUAT_AMPLITUDE_DEG = (5.0, 10.0, -5.0, -5.0, 10.0, 5.0)
SQUAT_HZ = 1.0
KP_NM_PER_RAD = 150.0
KD_NM_S_PER_RAD = 5.0
PM_PA = 2.0 * PA_PER_BAR


def _interleave(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    out = np.empty(12)
    out[0::2], out[1::2] = p1, p2
    return out


def run_walking(duration_s: float) -> tuple[WalkingPlant, float, float, float]:
    """The walking workload (module docstring); (plant, wall s and CPU s of its calls,
    worst tracking error deg)."""
    pose = np.radians(STANDING_POSE_DEG)
    amplitude = np.radians(SQUAT_AMPLITUDE_DEG)
    warm_up(WalkingPlant())
    plant = WalkingPlant()
    delta_p = DeltaPUnit(plant.joints, PM_PA, plant.params.muscle.max_gauge_pa)
    plant.put_on_stand(pose, np.full(12, PM_PA), np.zeros(6))  # braced, at rest
    tau0, _ = plant.mechanics.static_joint_torques(plant.q, plant.foot_forces())
    start = delta_p.compute(pose, tau0)
    plant.put_on_stand(pose, _interleave(start.p1_des_pa, start.p2_des_pa), np.zeros(6))
    plant.release()
    wall = cpu = 0.0
    worst_deg = 0.0
    for k in range(int(round(duration_s * 1e9 / PERIOD_NS))):
        t = k * PERIOD_NS
        ref = pose + amplitude * np.sin(2 * np.pi * SQUAT_HZ * t * 1e-9)
        theta, rate = plant.joint_angles_rad(), plant.joint_rates_rad_s()
        worst_deg = max(worst_deg, float(np.degrees(np.abs(ref - theta)).max()))
        out = delta_p.compute(theta, tau0 + KP_NM_PER_RAD * (ref - theta) - KD_NM_S_PER_RAD * rate)
        ports = valve_port(plant.x[IX_P], _interleave(out.p1_des_pa, out.p2_des_pa))
        start_s, start_cpu_s = time.perf_counter(), time.process_time()
        for joint, port in enumerate(ports):
            plant.command_valves(t, joint, port)
        plant.advance_to(t + PERIOD_NS)
        wall += time.perf_counter() - start_s
        cpu += time.process_time() - start_cpu_s
    return plant, wall, cpu, worst_deg


def main_walking(duration_s: float) -> None:
    """``--model walking``: the walking plant's real-time factor (and LucyPlant's, same run)."""
    plant, wall, cpu, worst_deg = run_walking(duration_s)
    rtf = duration_s / wall
    forces = plant.foot_forces()[:, 1]
    print(f"walking plant: {duration_s:.3f} s simulated in {wall:.3f} s wall, {cpu:.3f} s CPU "
          f"({plant.steps} RK4 steps, {int(plant.valve_switches.sum())} valve switches, "
          f"air drawn {plant.air_drawn_kg * 1e3:.2f} g); squat tracked within "
          f"{worst_deg:.1f} deg; end: heel/toe forces {np.round(forces).tolist()} N, "
          f"fallen: {plant.fallen or 'no'}")
    lucy, lucy_wall, _, _ = run_plant(duration_s)
    print(f"walking plant real-time factor: {rtf:.1f} ({duration_s / cpu:.1f} on CPU time; "
          f"LucyPlant in the same run: {duration_s / lucy_wall:.1f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=1.0, help="plant run, s")
    parser.add_argument("--scipy-duration", type=float, default=0.02, help="scipy runs, s")
    parser.add_argument("--model", choices=("lucy", "walking"), default="lucy",
                        help="plant to benchmark (default: lucy, the paper's model)")
    parser.add_argument("--reference-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.reference_child:
        _reference_child()
        return
    if args.model == "walking":
        main_walking(args.duration)
        return

    plant, wall, cpu, schedule = run_plant(args.duration)
    rtf = args.duration / wall
    print(f"plant: {args.duration:.3f} s simulated in {wall:.3f} s wall, {cpu:.3f} s CPU "
          f"({plant.steps} RK4 steps, {int(plant.valve_switches.sum())} valve switches, "
          f"air drawn {plant.air_drawn_kg * 1e3:.2f} g)")

    # The references replay the valve counts in force during each period (recorded above).
    n_ref = int(round(args.scipy_duration * 1e9 / PERIOD_NS))
    replay = LucyPlant(joint_angles_rad=POSE_RAD, gauge_pressures_pa=2.0 * PA_PER_BAR)
    for k in range(n_ref):
        replay._n_in[:], replay._n_out[:] = schedule[k]
        replay.advance_to((k + 1) * PERIOD_NS)
    ratios = {}
    cpu_ratio = 0.0
    for compiled in (True, False):
        if compiled:
            x_ref, wall_ref, cpu_ref = run_scipy(args.scipy_duration, schedule)
        else:
            x_ref, wall_ref, cpu_ref = _plain_reference(args.scipy_duration, schedule[:n_ref])
            cpu_ratio = (args.duration / cpu) / (args.scipy_duration / cpu_ref)
        rtf_ref = args.scipy_duration / wall_ref
        ratios[compiled] = rtf / rtf_ref
        diff_deg = np.degrees(np.abs(replay.x[:6] - x_ref[:6]).max())
        diff_bar = np.abs(replay.x[12:24] - x_ref[12:24]).max() / PA_PER_BAR
        label = ("compiled (numba) RHS" if compiled
                 else "plain-Python RHS (same source, NUMBA_DISABLE_JIT=1)")
        print(f"scipy solve_ivp RK45 rtol 1e-6, {label}: {args.scipy_duration:.3f} s simulated "
              f"in {wall_ref:.3f} s wall (real-time factor {rtf_ref:.3g}, plant is "
              f"{ratios[compiled]:.1f}x faster); solutions differ by {diff_deg:.1e} deg, "
              f"{diff_bar:.1e} bar")
    # On a shared machine the CPU time each process got is what a free core would give.
    print(f"on CPU time: plant real-time factor {args.duration / cpu:.1f}; vs scipy reference "
          f"{cpu_ratio:.0f}")
    print(f"plant real-time factor: {rtf:.1f}; vs scipy reference: {ratios[False]:.0f}")


if __name__ == "__main__":
    main()
