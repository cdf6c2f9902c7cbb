"""The walking plant against an independent engine: MuJoCo's floating robot (planar joints:
slide x, slide z, hinge at the hip; the same masses and inertias) on MuJoCo's soft contact
chosen to match ours (tests/plant/walking_cases.py: stiffness k / (m/4), a linear damper
with our law's restitution at a 3 cm drop's speed, the same mu), RK4 at 50 us; the muscles,
which MuJoCo lacks, closed and applied there as the springs they are (polytropic chambers).

What differs, and so the tolerances: the contact laws. Ours sinks the standing robot
0.1-0.2 mm into its soles (k per point), MuJoCo's mass-normalised contact ~2 um; our normal
damping grows with depth (Hunt-Crossley), MuJoCo's is constant (matched in restitution at
one speed only); our soles stick elastically, MuJoCo's friction is a soft velocity
constraint. Rigid-body motion is the same to 1e-14 (test_walking_mechanics). So where the
feet stay planted (push, the passive fall until the body nears the floor) the hips agree to
a few sinkages (1 mm) and the angles to the angle such a difference subtends over the foot
(0.5 deg); through an impact, where the laws themselves act, to a few mm and degrees over
the first impact, and the floor's vertical impulse (the robot's momentum change) to 3 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.plant import walking_cases as wc

pytestmark = pytest.mark.slow


def _max_diff(ours: wc.Run, ref: wc.Run, t_end_s: float) -> tuple[float, float, float]:
    """(hip mm, upper body deg, leg links deg): largest differences up to ``t_end_s``."""
    assert np.allclose(ours.t_s, ref.t_s)
    s = ours.t_s <= t_end_s + 1e-9
    d = np.abs(ours.q[s] - ref.q[s])
    return (float(d[:, 0:2].max()) * 1e3, float(np.degrees(d[:, 2].max())),
            float(np.degrees(d[:, 3:].max())))


def _first(t: np.ndarray, condition: np.ndarray) -> float:
    assert condition.any()
    return float(t[np.argmax(condition)])


def test_passive_fall_agrees() -> None:
    """Muscles detached, let go standing: the legs fold and the robot sits down onto the
    floor. Until the hip is 0.25 m above the floor the feet stay planted: hip within 1 mm,
    angles within 0.5 deg; the hip reaches the floor within 5 ms of MuJoCo's."""
    plant, ours, ref = wc.passive_fall()
    t_low = _first(ours.t_s, ours.q[:, 1] < 0.25)
    hip_mm, body_deg, legs_deg = _max_diff(ours, ref, t_low)
    assert hip_mm < 1.0 and body_deg < 0.5 and legs_deg < 0.5, (hip_mm, body_deg, legs_deg)
    assert plant.fallen is not None and "hip" in plant.fallen
    t_floor = _first(ref.t_s, ref.q[:, 1] < 0.0)  # MuJoCo's hip reaches the floor
    assert plant.fall_time_ns is not None
    assert abs(plant.fall_time_ns * 1e-9 - t_floor) < 5e-3


def test_drop_onto_both_feet_agrees() -> None:
    """Closed muscles, dropped from 3 cm flat onto both feet: the same touch-down (to 1 ms:
    the flight is exact); over the first 0.2 s (the impact and the knees' give) the hip within
    3 mm - the contacts' deflection under the impact, F_peak / 4k ~ 2.5 mm, is where the laws
    act - the angles within 2 deg (the light feet hit first and bounce off differently: the
    first contact phase's impulse differs by ~20 % between the laws), and the floor's vertical
    impulse over those 0.2 s, m dv_G + m g t, within 3 % (m 3 mm / 50 ms ~ 2 N s). Peak forces
    depend on the laws: reported in docs/model.md, not compared."""
    _, ours, ref = wc.drop()
    touch = [_first(r.t_s, r.force_n[:, 1] > 1.0) for r in (ours, ref)]
    assert abs(touch[0] - touch[1]) <= 1e-3
    hip_mm, body_deg, legs_deg = _max_diff(ours, ref, 0.2)
    assert hip_mm < 3.0 and body_deg < 2.0 and legs_deg < 2.0, (hip_mm, body_deg, legs_deg)
    window = ours.t_s <= 0.2 + 1e-9
    impulse = [np.trapezoid(r.force_n[window, 1], r.t_s[window]) for r in (ours, ref)]
    assert impulse[0] == pytest.approx(impulse[1], rel=0.03)
    assert min(ours.force_n[:, 1].max(), ref.force_n[:, 1].max()) > 5 * 340  # real impacts


def test_push_on_a_standing_robot_agrees() -> None:
    """Closed muscles at the standing pressures, 40 N on the upper body for 0.2 s: the robot
    rocks onto its toes and tips forward; over 0.8 s the hip within 1 mm and the angles
    within 0.5 deg."""
    plant, ours, ref = wc.push()
    hip_mm, body_deg, legs_deg = _max_diff(ours, ref, 0.8)
    assert hip_mm < 1.0 and body_deg < 0.5 and legs_deg < 0.5, (hip_mm, body_deg, legs_deg)
    assert np.degrees(ours.q[-1, 2]) > 10.0  # it really moved: the body tips forward
    assert abs(ours.force_n[-1, 0]) > 5.0  # the floor holds the feet back


def test_mujoco_contact_matches_ours_by_construction() -> None:
    """The MuJoCo contact's parameters follow from ours (not fitted): stiffness k / (m / 4),
    and a damping ratio whose restitution is our law's at the reference impact speed."""
    plant = wc.WalkingPlant()
    c = wc.matching_contact(plant)
    g = plant.params.ground
    assert c.stiffness_per_s2 == pytest.approx(
        g.stiffness_n_per_m / (plant.mechanics.total_mass_kg / 4))
    zeta = c.damping_per_s / (2 * np.sqrt(c.stiffness_per_s2))
    restitution = np.exp(-zeta * np.pi / np.sqrt(1 - zeta ** 2))
    assert restitution == pytest.approx(c.restitution, rel=1e-9)
    assert c.restitution == pytest.approx(
        wc.hunt_crossley_restitution(g.dissipation_s_per_m * wc.V_IMPACT_M_S))
