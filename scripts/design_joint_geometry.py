"""Design (and check) the lever / pull-rod geometry of Lucy's joints (*substitute*).

No public source gives Lucy's pull-rod geometry, so plant/params.py carries a
substitute designed here: for a joint range of span S, find anchor distance d,
lever radius r, the lever angle phi0 where the muscle is longest and the
contraction at the far end, so that

* both muscles stay within 5..35 % contraction over the whole range, and
* each muscle's torque at 3 bar follows a line from 70 N m (muscle longest)
  down to 25 N m (muscle most contracted): the shape of the paper's Fig. 4,
  inside its 20..75 N m band and falling as the muscle contracts.

    .venv/bin/python scripts/design_joint_geometry.py          # check the shipped geometry
    .venv/bin/python scripts/design_joint_geometry.py --design # re-run the optimisation

The check prints the Fig.-4-style table (per-muscle torque at 1, 2, 3 bar)
that docs/model.md shows.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import minimize

from plant.joints import AntagonisticJoint
from plant.params import PA_PER_BAR, PlantParams

TORQUE_START_NM, TORQUE_END_NM = 70.0, 25.0
P_DESIGN_PA = 3 * PA_PER_BAR


def _curves(x: np.ndarray, span: float, muscle_length_m: float, f) -> tuple[np.ndarray, ...]:  # noqa: ANN001
    d, r, phi0, eps_end = x
    th = np.linspace(0.0, span, 201)
    phi = phi0 - th
    s = np.sqrt(d * d + r * r - 2 * d * r * np.cos(phi))
    rod = s[-1] - (1 - eps_end) * muscle_length_m
    eps = 1 - (s - rod) / muscle_length_m
    arm = d * r * np.sin(phi) / s
    return eps, P_DESIGN_PA * muscle_length_m ** 2 * arm * f(eps)


def design(span_rad: float, params: PlantParams) -> np.ndarray:
    m = params.muscle

    def f(e: np.ndarray) -> np.ndarray:
        return m.f_a / e + m.f_b + m.f_c * e

    target = np.linspace(TORQUE_START_NM, TORQUE_END_NM, 201)

    def cost(x: np.ndarray) -> float:
        eps, tq = _curves(x, span_rad, m.length_m, f)
        pen = 1e5 * (np.sum(np.clip(0.06 - eps, 0, None) ** 2)
                     + np.sum(np.clip(eps - 0.34, 0, None) ** 2))
        pen += 100 * np.sum(np.clip(np.diff(tq), 0, None) ** 2)
        return float(pen + np.mean((tq - target) ** 2))

    best = None
    for d0 in (0.2, 0.25, 0.3):
        for r0 in (0.03, 0.04, 0.06, 0.08):
            for p0 in (2.4, 2.6, 2.8):
                res = minimize(cost, [d0, r0, p0, 0.33], method="Powell",
                               bounds=[(0.15, 0.35), (0.02, 0.10), (1.6, 3.1), (0.2, 0.34)],
                               options={"maxiter": 20000, "xtol": 1e-8, "ftol": 1e-12})
                d, r, phi0, e_end = res.x
                eps, _ = _curves(res.x, span_rad, m.length_m, f)
                if (0.10 <= d <= 0.35 and 0.02 <= r <= 0.1 and 0.0 < phi0 < np.pi
                        and 0.05 <= eps.min() and eps.max() <= 0.35
                        and (best is None or res.fun < best.fun)):
                    best = res
    assert best is not None
    return best.x


def table(joint: AntagonisticJoint, n: int = 6) -> str:
    g = joint.geometry
    names = ("front", "rear") if g.front_muscle == 0 else ("rear", "front")
    lines = [f"| {g.name} angle (deg) | eps1 | eps2 | "
             + " | ".join(f"t{i + 1} {names[i]} @{p} bar (N m)"
                          for i in range(2) for p in (1, 2, 3))
             + " |", "|---" * 9 + "|"]
    for th in np.linspace(g.theta_min_rad, g.theta_max_rad, n):
        e1, _, e2, _ = joint.contractions(th)
        t1, t2 = joint.torque_functions(th)
        cells = [f"{t * p * PA_PER_BAR:.1f}" for t in (t1, t2) for p in (1, 2, 3)]
        lines.append(f"| {np.degrees(th):.0f} | {e1:.3f} | {e2:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--design", action="store_true", help="re-run the optimisation")
    args = parser.parse_args()
    params = PlantParams.default()
    for g in (params.ankle, params.knee, params.hip):
        joint = AntagonisticJoint(g, params.muscle)
        if args.design:
            d, r, phi0, e_end = design(g.theta_max_rad - g.theta_min_rad, params)
            print(f"{g.name}: anchor {d:.4f} m, lever {r:.4f} m, phi0 {np.degrees(phi0):.1f} deg, "
                  f"eps at far end {e_end:.4f}")
        print(table(joint))
        print()


if __name__ == "__main__":
    main()
