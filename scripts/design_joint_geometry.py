"""Design (and check) the lever / pull-rod geometry of Lucy's joints (*substitute*).

No public source gives Lucy's pull-rod geometry, so plant/params.py carries
substitutes designed here. The paper (§2) says the leverage mechanism of each
joint "is dimensioned to meet the needs of a specific joint"; the design
criterion of the ``gait_band`` set (the default) is that need, measured:

* **demand**: the perfect-tracking torques of the gaits the joint must carry,
  planned on the host's model (the §4.3 errors) by ``host_pc.trajectory``: the
  §5 single-support phase at pm 2 bar (stance and swing legs) and the §6 hanging
  gait with the §5 step at pm 2.5 bar;
* **capacity**: at each sample's angle, the band of torques the two muscles
  give at that gait's pm, eqs. 4-7 with both pressures in 0..3.5 bar
  (``host_pc.delta_p.torque_band``);
* **margin**: the planner's ``host_pc.gait.TorqueMargin`` (5 % of the torque
  plus a 25 mbar pressure error on each muscle);
* **compliance**: each muscle's torque falls as it contracts (the shape of
  Fig. 4), so the pair has a positive passive stiffness ``pm * kappa`` at every
  pm, and at each sample's angle that stiffness at the gait's pm keeps the
  pressure control's 25 mbar dead band from moving the joint more than 1 deg
  (``host_pc.delta_p.pm_for_tracking``, the rule ``pm = "auto"`` follows);
* **limits**: both muscles within 5..35 % contraction over the whole range
  (paper §2; 0.05 % kept clear for rounding), each muscle's torque still falling
  1 deg beyond each end of the range, a pull rod of at least 1 cm, a lever of at
  most 8 cm, an anchor 5..35 cm from the axis, and each muscle's torque at 3 bar
  inside the 20..75 N m of the paper's Fig. 4 (lucy-parameters.md).

Among the geometries inside the limits, the design takes the one whose smallest
excess over the margin, over every sample of both gaits, is largest
(``scipy.optimize.differential_evolution``, seed 1: the same result every run).
One muscle's geometry is the mirror image of the other's (plant.joints), so one
set of four numbers per joint: anchor d, lever r, the lever angle phi0 where a
muscle is longest and the contraction at the far end of the range.

The earlier set, ``fig4_line``, followed the reference's shape alone: each
muscle's torque at 3 bar on a line from 70 N m (longest) to 25 N m (most
contracted). It cannot hold the §5 stance knee at pm 2 bar at a hip height
where that torque is the paper's 15-40 N m (docs/model.md).

    .venv/bin/python scripts/design_joint_geometry.py            # check the shipped sets
    .venv/bin/python scripts/design_joint_geometry.py --design   # re-run the optimisation

The check prints, per set, the Fig.-4-style table (per-muscle torque at 1, 2,
3 bar) and each joint's smallest excess over the margin in each gait, which
docs/model.md shows.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numba as nb
import numpy as np
from scipy.optimize import differential_evolution

from host_pc.delta_p import pm_for_tracking, torque_band
from host_pc.gait import (
    PM_AUTO_TRACKING_RAD,
    PM_SIMULATION_PA,
    PM_SUSPENDED_PA,
    SUSPENDED_GAIT,
    GaitParameters,
    TorqueMargin,
)
from host_pc.trajectory import GaitPlanner, SuspendedGait, TorqueDemand
from plant.joints import AntagonisticJoint, contractions, geometry_row
from plant.mechanics import Mechanics
from plant.muscle import M_A, M_B, M_C, M_ELIN, M_EZERO, f_scalar, muscle_vector
from plant.params import JOINT_GEOMETRY_SETS, PA_PER_BAR, JointGeometry, MuscleParams, PlantParams

#: Limits of the design (module docstring); 0.05 % of contraction kept clear so that
#: the geometry rounded to 0.1 mm and 0.1 deg stays inside.
EPS_LOW, EPS_HIGH = 0.0505, 0.3495
ROD_MIN_M = 0.01
#: Each muscle's torque must fall over the range and this far beyond each end, rad,
#: so that its peak lies outside the range.
FALL_BEYOND_RAD = math.radians(1.0)
TORQUE_3BAR_MIN_NM, TORQUE_3BAR_MAX_NM = 20.0, 75.0
P_TABLE_BAR = (1, 2, 3)
#: Search bounds: anchor d (m), lever r (m), phi0 (rad), contraction at the far end.
BOUNDS = ((0.05, 0.35), (0.02, 0.08), (1.6, 3.1), (0.15, 0.35))
#: Angles at which the limits are checked over each range.
N_RANGE = 201
#: Joint types in unit order (ankle, knee, hip, hip, knee, ankle).
JOINT_TYPE = (0, 1, 2, 2, 1, 0)
#: Angle step of the central differences (stiffness), rad.
H_RAD = 1e-6


@nb.njit(cache=True)
def _torque_functions(theta: np.ndarray, row: np.ndarray, length_m: float,
                      mv: np.ndarray) -> np.ndarray:
    """(eps1, eps2, t1, t2) at each angle: plant.joints' own kernels (eq. 4)."""
    out = np.empty((4, theta.shape[0]))
    l3 = length_m ** 3
    for i in range(theta.shape[0]):
        e1, de1, e2, de2 = contractions(math.cos(theta[i]), math.sin(theta[i]), row[0], row[1],
                                        row[2], row[3], row[4], row[5], row[6], length_m)
        out[0, i] = e1
        out[1, i] = e2
        out[2, i] = l3 * f_scalar(e1, mv[M_A], mv[M_B], mv[M_C], mv[M_ELIN], mv[M_EZERO]) * de1
        out[3, i] = -l3 * f_scalar(e2, mv[M_A], mv[M_B], mv[M_C], mv[M_ELIN], mv[M_EZERO]) * de2
    return out


@dataclass(frozen=True)
class Samples:
    """The demand on one joint type: angles, torques and the gait's pm per sample."""

    theta_rad: np.ndarray
    tau_nm: np.ndarray
    pm_pa: np.ndarray
    gait: np.ndarray  #: 0 = §5 single support, 1 = §6 hanging


def gait_demands(params: PlantParams) -> list[tuple[str, float, TorqueDemand]]:
    """The shipped gaits' demands on the host's model: (name, pm, demand)."""
    est = params.with_errors(mass=0.05, com=0.05, inertia=0.10, force=0.05)  # §4.3
    planner = GaitPlanner(est)
    plan = planner._single_support_motion(GaitParameters())  # the torques: checked below
    susp = SuspendedGait(planner.walking_pattern(SUSPENDED_GAIT, 2), Mechanics(est, "suspended"))
    return [("§5 single support", PM_SIMULATION_PA,
             planner.torque_demand(plan, np.linspace(0.0, plan.duration_s, 301))),
            ("§6 hanging, 0.15 m step", PM_SUSPENDED_PA,
             planner.torque_demand(susp, np.linspace(0.0, susp.duration_s, 401)))]


def samples_by_type(demands: list[tuple[str, float, TorqueDemand]]) -> list[Samples]:
    out = []
    for typ in range(3):
        th, tau, pm, which = [], [], [], []
        for gi, (_, p, d) in enumerate(demands):
            for j in range(6):
                if JOINT_TYPE[j] == typ:
                    th.append(d.theta_rad[:, j])
                    tau.append(d.tau_nm[:, j])
                    pm.append(np.full(len(d.t_s), p))
                    which.append(np.full(len(d.t_s), gi))
        out.append(Samples(*(np.concatenate(x) for x in (th, tau, pm, which))))
    return out


def _geometry(base: JointGeometry, x: np.ndarray) -> JointGeometry:
    return replace(base, anchor_m=float(x[0]), lever_m=float(x[1]), phi0_rad=float(x[2]),
                   eps_at_end=float(x[3]))


def _estimated(muscle: MuscleParams, force_error: float = 0.05) -> MuscleParams:
    """The host's force functions (§4.3: 5 % off), which the planner checks with."""
    return replace(muscle, f_a=muscle.f_a * (1 + force_error), f_b=muscle.f_b * (1 + force_error),
                   f_c=muscle.f_c * (1 + force_error))


def excess_nm(geometry: JointGeometry, muscle: MuscleParams, s: Samples) -> np.ndarray:
    """Per sample: how far (N m) the torque with its margin lies inside the band at the
    gait's pm (negative: outside), with the host's estimated force functions."""
    est = _estimated(muscle)
    tf = _torque_functions(s.theta_rad, geometry_row(geometry, est), est.length_m,
                           muscle_vector(est))
    lo, hi = torque_band(tf[2], tf[3], s.pm_pa, muscle.max_gauge_pa)
    m = TorqueMargin().of(s.tau_nm, tf[2], tf[3])
    return np.minimum(hi - s.tau_nm, s.tau_nm - lo) - m


def tracking_pm_pa(geometry: JointGeometry, muscle: MuscleParams, theta: np.ndarray) -> np.ndarray:
    """Per angle: the pm whose passive stiffness holds the dead band within 1 deg."""
    est = _estimated(muscle)
    row, mv = geometry_row(geometry, est), muscle_vector(est)
    tf = _torque_functions(theta, row, est.length_m, mv)
    d = (_torque_functions(theta + H_RAD, row, est.length_m, mv)
         - _torque_functions(theta - H_RAD, row, est.length_m, mv)) / (2 * H_RAD)
    return pm_for_tracking(tf[2], tf[3], d[2], d[3], TorqueMargin().pressure_pa,
                           PM_AUTO_TRACKING_RAD)


def limit_violation(geometry: JointGeometry, muscle: MuscleParams) -> float:
    """How far the geometry leaves the design's limits (0 inside them)."""
    theta = np.linspace(geometry.theta_min_rad, geometry.theta_max_rad, N_RANGE)
    row, mv = geometry_row(geometry, muscle), muscle_vector(muscle)
    tf = _torque_functions(theta, row, muscle.length_m, mv)
    eps, t3 = tf[0], tf[2] * 3 * PA_PER_BAR  # muscle 2 is muscle 1's mirror image
    wide = np.linspace(geometry.theta_min_rad - FALL_BEYOND_RAD,
                       geometry.theta_max_rad + FALL_BEYOND_RAD, N_RANGE)
    t_wide = _torque_functions(wide, row, muscle.length_m, mv)[2] * 3 * PA_PER_BAR
    return float(np.sum(np.clip(EPS_LOW - eps, 0, None)) + np.sum(np.clip(eps - EPS_HIGH, 0, None))
                 + 10 * max(ROD_MIN_M - geometry.rod_m(muscle.length_m), 0.0)
                 + 1e-2 * np.sum(np.clip(np.diff(t_wide), 0, None))  # muscle 1 contracts
                 + 1e-2 * np.sum(np.clip(TORQUE_3BAR_MIN_NM - t3, 0, None))
                 + 1e-2 * np.sum(np.clip(t3 - TORQUE_3BAR_MAX_NM, 0, None)))


def design(base: JointGeometry, muscle: MuscleParams, s: Samples) -> JointGeometry:
    """The geometry inside the limits with the largest smallest excess over the margin."""
    def cost(x: np.ndarray) -> float:
        g = _geometry(base, x)
        soft = np.clip(tracking_pm_pa(g, muscle, s.theta_rad) - s.pm_pa, 0, None) / PA_PER_BAR
        return (1e3 * (limit_violation(g, muscle) + float(soft.sum()))
                - float(excess_nm(g, muscle, s).min()))

    res = differential_evolution(cost, BOUNDS, seed=1, tol=1e-10, maxiter=3000, popsize=40,
                                 polish=True)
    return _geometry(base, res.x)


def table(joint: AntagonisticJoint, n: int = 6) -> str:
    """Fig.-4-style: contractions and each muscle's torque at 1, 2, 3 bar over the range."""
    g = joint.geometry
    names = ("front", "rear") if g.front_muscle == 0 else ("rear", "front")
    lines = [f"| {g.name} angle (deg) | eps1 | eps2 | "
             + " | ".join(f"t{i + 1} {names[i]} @{p} bar (N m)"
                          for i in range(2) for p in P_TABLE_BAR)
             + " |", "|---" * 9 + "|"]
    for th in np.linspace(g.theta_min_rad, g.theta_max_rad, n):
        e1, _, e2, _ = joint.contractions(th)
        t1, t2 = joint.torque_functions(th)
        cells = [f"{t * p * PA_PER_BAR:.1f}" for t in (t1, t2) for p in P_TABLE_BAR]
        lines.append(f"| {np.degrees(th):.0f} | {e1:.3f} | {e2:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def margins_table(params: PlantParams, demands: list[tuple[str, float, TorqueDemand]]) -> str:
    """Per joint type and gait: the demand's torque range, its smallest excess over the
    margin and the highest pm the 1 deg dead-band rule asks at its angles."""
    lines = ["| joint | gait (pm) | torque needed (N m) | smallest excess over the margin (N m) "
             "| pm the 1 deg rule asks (bar) |", "|---|---|---|---|---|"]
    types = samples_by_type(demands)
    for typ, g in enumerate((params.ankle, params.knee, params.hip)):
        ex = excess_nm(g, params.muscle, types[typ])
        track = tracking_pm_pa(g, params.muscle, types[typ].theta_rad)
        for gi, (name, pm, _) in enumerate(demands):
            sel = types[typ].gait == gi
            tau = types[typ].tau_nm[sel]
            lines.append(f"| {g.name} | {name} ({pm / PA_PER_BAR:g} bar) | "
                         f"{tau.min():.1f}..{tau.max():.1f} | {ex[sel].min():.1f} | "
                         f"{track[sel].max() / PA_PER_BAR:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--design", action="store_true", help="re-run the optimisation")
    args = parser.parse_args()
    default = PlantParams.default()
    demands = gait_demands(default)
    if args.design:
        types = samples_by_type(demands)
        for typ, g in enumerate((default.ankle, default.knee, default.hip)):
            best = design(g, default.muscle, types[typ])
            print(f"{g.name}: anchor {best.anchor_m:.4f} m, lever {best.lever_m:.4f} m, "
                  f"phi0 {np.degrees(best.phi0_rad):.1f} deg, eps at far end "
                  f"{best.eps_at_end:.4f}, rod {best.rod_m(default.muscle.length_m):.4f} m, "
                  f"smallest excess {excess_nm(best, default.muscle, types[typ]).min():.2f} N m")
        print()
    for name in JOINT_GEOMETRY_SETS:
        params = default.with_joint_geometry(name)
        print(f"## {name}\n")
        print("| joint | range (deg) | anchor d (m) | lever r (m) | phi0 (deg) | eps at the far "
              "end | rod (m) |\n|---|---|---|---|---|---|---|")
        for g in (params.ankle, params.knee, params.hip):
            print(f"| {g.name} | {np.degrees(g.theta_min_rad):.0f}…"
                  f"{np.degrees(g.theta_max_rad):.0f} | {g.anchor_m:.4f} | {g.lever_m:.4f} | "
                  f"{np.degrees(g.phi0_rad):.1f} | {g.eps_at_end:.4f} | "
                  f"{g.rod_m(params.muscle.length_m):.4f} |")
        print()
        for g in (params.ankle, params.knee, params.hip):
            print(table(AntagonisticJoint(g, params.muscle)))
            print()
        print(margins_table(params, demands))
        print()


if __name__ == "__main__":
    main()
