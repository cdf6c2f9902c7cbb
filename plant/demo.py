"""``lucy-hil plant-demo``: the plant alone, valves closed, from a single-support pose.

Holds every muscle at the same gauge pressure with all valves closed and lets
the robot go: the antagonistic pairs are not balanced for this pose, so the
joints move until the muscles' polytropic springs (eq. 12 with no flow) and
gravity balance. Prints joint angles, the knee pressures, the ZMP and the
ground force every 50 ms, and the energy and air-mass checks at the end.
"""

from __future__ import annotations

import time

import numpy as np

from lucy_hil.errors import ParameterError
from plant.params import PA_PER_BAR
from plant.plant import LucyPlant

#: Initial single-support pose, joint angles in degrees (unit order).
DEMO_POSE_DEG = (5.0, 20.0, -15.0, -25.0, 35.0, 0.0)
PRINT_EVERY_NS = 50_000_000


def run_demo(duration_s: float = 0.5, pressure_bar: float = 2.0) -> int:
    """Run the demo and print it; returns the exit code."""
    if not PRINT_EVERY_NS * 1e-9 <= duration_s <= 60.0:  # one printed step at least
        raise ParameterError(f"--duration must be in [{PRINT_EVERY_NS * 1e-9:g}, 60] s, "
                             f"got {duration_s}")
    if not 0.0 <= pressure_bar <= 3.5:
        raise ParameterError(f"--pressure-bar must be within 0..3.5 bar gauge, got {pressure_bar}")
    plant = LucyPlant(joint_angles_rad=np.radians(DEMO_POSE_DEG),
                      gauge_pressures_pa=pressure_bar * PA_PER_BAR)
    names = plant.mechanics.joint_names
    m0 = plant.air_masses_kg().sum()
    print(f"Lucy plant demo: single support, all 72 valves closed, every muscle at "
          f"{pressure_bar:.2f} bar gauge, {duration_s:.3f} s")
    print("joints: " + ", ".join(names))
    short = [n.split("_")[0][:2] + "." + n.split("_")[1][:3] for n in names]
    header = (f"{'t (s)':>6} | " + " ".join(f"{s:>6}" for s in short)
              + " (deg) | knee p1/p2 (bar) | ZMP (cm) | Fy (N)")
    print(header)
    print("-" * len(header))
    end_ns = int(round(duration_s * 1e9))
    start = time.perf_counter()
    t = 0
    said_fallen = False
    while True:
        out = plant.outputs()
        angles = " ".join(f"{a:6.1f}" for a in np.degrees(out.joint_angles_rad))
        p = out.gauge_pressures_pa / PA_PER_BAR
        body = plant.params.body
        off_foot = not -body.foot_heel_m <= out.cop_x_m <= body.foot_toe_m
        warn = "  ZMP off the foot: Lucy would tip" if off_foot else ""
        warn += "  foot pulled up (Fy < 0)" if out.ground_force_n[1] < 0 else ""
        if not said_fallen and np.abs(out.joint_angles_rad).max() > np.pi:
            said_fallen = True  # no joint stops in the model: what follows is no robot
            warn += "  a joint past half a turn: Lucy has fallen (the model has no joint stops)"
        print(f"{t * 1e-9:6.3f} | {angles}       | {p[2]:5.3f} / {p[3]:5.3f}    | "
              f"{out.cop_x_m * 100:7.2f}  | {out.ground_force_n[1]:6.1f}{warn}")
        if t >= end_ns:
            break
        t = min(t + PRINT_EVERY_NS, end_ns)
        plant.advance_to(t)
    wall = time.perf_counter() - start
    drift = plant.air_masses_kg().sum() - m0
    print(f"air mass change with closed valves: {drift:.3e} kg; RK4 steps: {plant.steps}; "
          f"{duration_s / wall:.1f}x real time")
    print("(the stance foot is modelled as fixed to the ground, as in the paper's model: "
          "ZMP and ground force show whether a real foot would hold)")
    return 0
