"""A walk on the ground, measured from the recording: steps, support polygon, slip.

From the walking plant's recorded signals (:data:`plant.walking.WALKING_SIGNALS`:
the hip's world position, each foot's ground force, the fall flag; and the
joint angles, the upper-body angle, the ZMP and the air drawn) this module
rebuilds the feet's positions (:class:`plant.floating.FloatingMechanics`, the
true geometry) and finds what summary.json's ``walk`` table reports
(docs/summary.md) and what the walking figures draw:

* a foot is **in contact** while the floor pushes it with more than
  :data:`CONTACT_FORCE_N`; a **step** is a touch-down: a foot coming into
  contact after at least :data:`MIN_AIR_S` off the floor, during which its sole
  rose at least :data:`LIFT_M` (where the feet's positions are known: a foot
  unloaded but still on the floor, as at the start's weight shift, has not
  stepped);
* per step: its time (to the next touch-down), its length (the landing ankle
  ahead of the other ankle), its double support (until the other foot leaves
  the floor), its ZMP margin (the ZMP's smallest distance inside the support
  polygon: from the rearmost heel to the foremost toe of the feet in contact,
  over the step), the air it drew, and the peak vertical force on the landing
  foot in the first :data:`IMPACT_WINDOW_S`;
* **slip**: how far a foot's sole moves along the floor while it carries more
  than :data:`SLIP_FORCE_N` (its mid-sole point, from :data:`SETTLE_S` after
  touch-down).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil_tests.recorder import TIME_COLUMN, column, finite_or_none
from plant.floating import FloatingMechanics
from plant.params import BodyParams, PlantParams

FloatArray = NDArray[np.float64]

#: A foot is in contact above this vertical force, N (the sensor's noise is 0.5 N).
CONTACT_FORCE_N = 5.0
#: A touch-down follows at least this long off the floor, s ...
MIN_AIR_S = 0.05
#: ... with the sole lifted at least this high meanwhile, m (a quarter of the gait's 2 cm).
LIFT_M = 0.005
#: The impact's peak is looked for in this long after touch-down, s.
IMPACT_WINDOW_S = 0.1
#: Slip is measured while the foot carries more than this, N (a tenth of the weight).
SLIP_FORCE_N = 35.0
#: ... from this long after its touch-down (the sole's compliance settles), s.
SETTLE_S = 0.02
FEET = ("left", "right")


@dataclass(frozen=True)
class WalkTrack:
    """The feet and the support polygon over a run, per recorded row."""

    t_s: FloatArray
    #: (n, 2, 2): per foot (left, right) the heel and toe x, world, m.
    sole_x_m: FloatArray
    #: (n, 2, 2): per foot the heel and toe height, m.
    sole_y_m: FloatArray
    #: (n, 2) vertical force per foot, N.
    fy_n: FloatArray
    contact: NDArray[np.bool_]  #: (n, 2)
    #: The support polygon (rearmost heel .. foremost toe of the feet in contact), NaN
    #: when no foot is.
    support_lo_m: FloatArray
    support_hi_m: FloatArray
    zmp_x_m: FloatArray
    #: (n, 9) the floating base's coordinates (plant.floating).
    q: FloatArray

    @property
    def ankle_x_m(self) -> FloatArray:
        """(n, 2) each ankle's x (its sole point below it), m."""
        heel, toe = self.sole_x_m[..., 0], self.sole_x_m[..., 1]
        return heel + (toe - heel) * _HEEL_SHARE

    @property
    def zmp_margin_m(self) -> FloatArray:
        """The ZMP's distance inside the support polygon per row, m (negative: outside)."""
        return np.minimum(self.zmp_x_m - self.support_lo_m, self.support_hi_m - self.zmp_x_m)


_BODY = PlantParams.default().body
#: Where the ankle sits along the sole, from the heel (0.10 of 0.30 m).
_HEEL_SHARE = _BODY.foot_heel_m / (_BODY.foot_heel_m + _BODY.foot_toe_m)


def is_walk(arrays: Mapping[str, NDArray[Any]]) -> bool:
    """Whether the recording has the feet's forces (the walking plant's signals, or over
    a link the sensor unit's feet words standing in for them)."""
    fy = arrays.get("fy_left_n")
    return fy is not None and bool(np.isfinite(np.asarray(fy, float)).any())


def track(arrays: Mapping[str, NDArray[Any]],
          params: PlantParams | BodyParams | None = None) -> WalkTrack:
    """The feet, forces and support polygon of a walking-plant recording."""
    mech = FloatingMechanics(params or PlantParams.default())
    t = np.asarray(np.asarray(arrays[TIME_COLUMN], np.int64) * 1e-9, np.float64)
    joint = column(arrays, "q_rad")
    base = np.stack([column(arrays, "hip_x_m"), column(arrays, "hip_y_m"),
                     column(arrays, "body_angle_rad")], axis=-1)
    n = len(t)
    q = np.empty((n, 9))
    pts = np.full((n, 4, 2), np.nan)
    for k in range(n):
        if not (np.isfinite(joint[k]).all() and np.isfinite(base[k]).all()):
            q[k] = np.nan
            continue
        q[k] = mech.q_from_phi(mech.phi_from_joint_angles(joint[k]), base[k])
        pts[k] = mech.contact_points(q[k])
    sole_x = pts[:, :, 0].reshape(n, 2, 2)
    sole_y = pts[:, :, 1].reshape(n, 2, 2)
    fy = np.stack([column(arrays, "fy_left_n"), column(arrays, "fy_right_n")], axis=-1)
    contact = fy > CONTACT_FORCE_N
    lo = np.where(contact, sole_x[..., 0], np.inf).min(axis=1)
    hi = np.where(contact, sole_x[..., 1], -np.inf).max(axis=1)
    none = ~contact.any(axis=1)
    lo[none] = np.nan
    hi[none] = np.nan
    return WalkTrack(t, sole_x, sole_y, fy, contact, lo, hi, column(arrays, "zmp_x_m"), q)


def touchdowns(tr: WalkTrack) -> list[tuple[int, int]]:
    """(row, foot) of every touch-down, in time order (module doc)."""
    out = []
    lowest = tr.sole_y_m.min(axis=2)  # (n, 2): each sole's lowest point, NaN over a link
    for f in (0, 1):
        c = tr.contact[:, f]
        last_contact_t = -np.inf
        lifted = False
        was = bool(c[0]) if len(c) else False
        if was:
            last_contact_t = tr.t_s[0]
        for k in range(1, len(c)):
            if not c[k]:
                h = lowest[k, f]
                lifted = lifted or not np.isfinite(h) or h > LIFT_M
            elif not was and lifted and tr.t_s[k] - last_contact_t >= MIN_AIR_S:
                out.append((k, f))
            if c[k]:
                last_contact_t = tr.t_s[k]
                lifted = False
            was = bool(c[k])
    return sorted(out)


#: summary.json's ``walk`` keys (hil_tests.summary.SUMMARY_SCHEMA).
WALK_KEYS = ("fallen", "fall_time_s", "steps_completed", "distance_m", "zmp_margin_min_m",
             "max_foot_slip_m", "step_time_s", "step_length_m", "double_support_time_s",
             "step_zmp_margin_m", "air_per_step_kg", "peak_impact_force_n", "per_step")
_RANGES = ("step_time_s", "step_length_m", "double_support_time_s", "step_zmp_margin_m",
           "air_per_step_kg", "peak_impact_force_n")


def no_walk() -> dict[str, Any]:
    """The ``walk`` table of a run that did not walk on the ground (every value null)."""
    out: dict[str, Any] = {k: None for k in WALK_KEYS}
    out.update({k: {"min": None, "max": None} for k in _RANGES})
    out["per_step"] = []
    return out


def walk_figures(arrays: Mapping[str, NDArray[Any]],
                 params: PlantParams | BodyParams | None = None) -> dict[str, Any]:
    """summary.json's ``walk`` table (docs/summary.md) of a walking-plant recording."""
    tr = track(arrays, params)
    t = tr.t_s
    tds = touchdowns(tr)
    air = column(arrays, "air_drawn_kg")
    margin = tr.zmp_margin_m
    ankle = tr.ankle_x_m
    steps: list[dict[str, Any]] = []
    for i, (k, f) in enumerate(tds):
        end = tds[i + 1][0] if i + 1 < len(tds) else len(t) - 1
        other = 1 - f
        off = np.flatnonzero(~tr.contact[k:end + 1, other])
        ds_time = float(t[k + off[0]] - t[k]) if len(off) else float(t[end] - t[k])
        impact = tr.fy_n[k:np.searchsorted(t, t[k] + IMPACT_WINDOW_S), f]
        m = margin[k:end]
        m = m[np.isfinite(m)]
        steps.append({
            "foot": FEET[f],
            "t_s": float(t[k]),
            "step_time_s": float(t[end] - t[k]) if i + 1 < len(tds) else None,
            "length_m": finite_or_none(ankle[k, f] - ankle[k, other]),
            "double_support_time_s": ds_time,
            "zmp_margin_m": float(m.min()) if m.size else None,
            "air_kg": finite_or_none(air[end] - air[k]),
            "peak_impact_force_n": float(impact.max()) if impact.size else None,
        })
    fallen_col = column(arrays, "fallen")
    observed = bool(np.isfinite(fallen_col).any())  # not over a link
    fell = bool(np.nansum(fallen_col) > 0) if observed else None
    fall_t = float(t[int(np.argmax(fallen_col > 0))]) if fell else None
    all_m = margin[np.isfinite(margin)]
    full = [s for s in steps if s["step_time_s"] is not None]

    def minmax(key: str, rows: list[dict[str, Any]]) -> dict[str, float | None]:
        v = [r[key] for r in rows if r[key] is not None]
        return {"min": float(min(v)), "max": float(max(v))} if v else {"min": None, "max": None}

    hip = column(arrays, "hip_x_m")
    finite_hip = hip[np.isfinite(hip)]
    return {
        "fallen": fell,
        "fall_time_s": fall_t,
        "steps_completed": len(steps),
        "distance_m": float(finite_hip[-1] - finite_hip[0]) if finite_hip.size > 1 else None,
        "zmp_margin_min_m": float(all_m.min()) if all_m.size else None,
        "max_foot_slip_m": max_slip(tr, tds),
        "step_time_s": minmax("step_time_s", full),
        "step_length_m": minmax("length_m", steps),
        "double_support_time_s": minmax("double_support_time_s", full),
        "step_zmp_margin_m": minmax("zmp_margin_m", steps),
        "air_per_step_kg": minmax("air_kg", full),
        "peak_impact_force_n": minmax("peak_impact_force_n", steps),
        "per_step": steps,
    }


def max_slip(tr: WalkTrack, tds: list[tuple[int, int]] | None = None) -> float | None:
    """The largest travel of a loaded foot's mid-sole point along the floor, m."""
    mid = tr.sole_x_m.mean(axis=2)
    t = tr.t_s
    worst = None
    for f in (0, 1):
        loaded = tr.fy_n[:, f] > SLIP_FORCE_N
        k = 0
        n = len(t)
        while k < n:
            if not loaded[k]:
                k += 1
                continue
            start = k
            while k < n and loaded[k]:
                k += 1
            seg = np.flatnonzero(t[start:k] >= t[start] + SETTLE_S) + start
            x = mid[seg, f]
            x = x[np.isfinite(x)]
            if x.size:
                travel = float(np.abs(x - x[0]).max())
                worst = travel if worst is None else max(worst, travel)
    return worst
