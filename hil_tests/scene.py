"""Lucy in 3D: the run log's ``/scene`` channel, ``foxglove.SceneUpdate`` messages.

Every :data:`SCENE_PERIOD_NS` of the recording, one ``SceneUpdate`` (JSON, with the
JSON schema :data:`SCENE_UPDATE_SCHEMA`) draws the robot as Foxglove's 3D panel
shows it, in frame :data:`FRAME_ID` (x forward, y to the left, z up; the sole of
the stance foot on the ground, z = 0):

* ``robot``: each link a box from joint to joint (lower legs, upper legs, the
  upper body; eq. 9's absolute angles from the recorded joint angles,
  :meth:`plant.mechanics.Mechanics.absolute_from_joint_angles`, positions from
  :meth:`~plant.mechanics.Mechanics.joint_positions`), the feet as boxes from heel
  to toe (paper §5: 10 cm and 20 cm), a sphere per joint and at the centre of mass;
* ``desired``: the trajectory's pose (``q_des_rad``) as a thin line, when the run
  has a host;
* ``ground``: the floor, and in single support the ZMP (``zmp_x_m``) as a sphere
  with the ground force on the stance foot as an arrow from it (Newton-Euler,
  :meth:`~plant.mechanics.Mechanics.ground_reaction`, on the recorded rates and
  their difference since the previous row).

Lucy is planar (the sagittal plane); her two legs are drawn :data:`LEG_GAP_M` apart
for the view only. Colours and sizes here are the view's, not the robot's.
Every number comes from the recorded rows, so the scene is as deterministic as
they are (rounded to the micrometre).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from plant.mechanics import Mechanics
from plant.params import BodyParams

#: Topic and schema of the scene channel.
SCENE_TOPIC = "/scene"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
#: One scene every this much of the recording (100 Hz), ns.
SCENE_PERIOD_NS = 10_000_000
#: The scene's frame of reference.
FRAME_ID = "world"
#: View only: the lateral distance between the legs, the links' and feet's thickness, m.
LEG_GAP_M = 0.20
LINK_THICKNESS_M = 0.05
FOOT_THICKNESS_M = 0.02
JOINT_DIAMETER_M = 0.07
#: View only: the ground force arrow's length per newton, m/N (Lucy's weight ~ 0.35 m).
FORCE_M_PER_N = 0.001
_DECIMALS = 6

_RGBA = tuple[float, float, float, float]
_STANCE: _RGBA = (0.20, 0.45, 0.85, 1.0)
_SWING: _RGBA = (0.95, 0.55, 0.15, 1.0)
_BODY: _RGBA = (0.55, 0.55, 0.60, 1.0)
_FOOT: _RGBA = (0.25, 0.25, 0.30, 1.0)
_JOINT: _RGBA = (0.10, 0.10, 0.10, 1.0)
_COM: _RGBA = (0.90, 0.90, 0.20, 1.0)
_DESIRED: _RGBA = (1.0, 1.0, 1.0, 0.6)
_GROUND: _RGBA = (0.80, 0.80, 0.78, 1.0)
_ZMP: _RGBA = (0.90, 0.15, 0.15, 1.0)
_FORCE: _RGBA = (0.15, 0.75, 0.30, 1.0)


def _r(x: float) -> float:
    return round(float(x), _DECIMALS) + 0.0  # no -0.0


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": _r(x), "y": _r(y), "z": _r(z)}


def _color(c: _RGBA) -> dict[str, float]:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _pose(x: float, y: float, z: float, pitch: float = 0.0) -> dict[str, Any]:
    """A pose at (x, y, z) rotated by ``pitch`` (rad) about the +y axis (which turns +z
    toward +x and +x toward -z)."""
    return {"position": _vec(x, y, z),
            "orientation": {"x": 0.0, "y": _r(math.sin(pitch / 2)), "z": 0.0,
                            "w": _r(math.cos(pitch / 2))}}


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _entity(t_ns: int, ident: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"timestamp": _time(t_ns), "frame_id": FRAME_ID, "id": ident,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                           "metadata": []}
    for kind in _PRIMITIVES:
        out[kind] = primitives.get(kind, [])
    return out


class RobotScene:
    """Builds the ``/scene`` messages of one robot (module docstring) from recorded rows.

    ``body``: the robot's mechanism (Table 1 links, feet); ``configuration``:
    ``single_support`` or ``suspended``. Stateful only in the previous row's rates
    (the ground force's accelerations), so rows may come in chunks.
    """

    def __init__(self, body: BodyParams, configuration: str) -> None:
        if configuration == "ground":  # its coordinates (hil_tests.spec.model_configuration)
            configuration = "single_support"
        self.mechanics = Mechanics(body, configuration)  # type: ignore[arg-type]
        self.body = body
        self.single = configuration == "single_support"
        #: Height of the mechanism's origin above the ground, m: the stance ankle's
        #: (single support), the hip's at full leg length (suspended: feet just clear).
        L = body.links
        self.z0 = body.ankle_height_m + (0.0 if self.single
                                         else L[0].length_m + L[1].length_m)
        self._prev: tuple[int, NDArray[np.float64]] | None = None  # (t_ns, joint rad/s)

    def due(self, t_ns: int) -> bool:
        """Whether a row at ``t_ns`` gets a scene."""
        return t_ns % SCENE_PERIOD_NS == 0

    # --- geometry ---------------------------------------------------------------------------
    def _point(self, p: Sequence[float] | NDArray[np.float64],
               lateral: float) -> tuple[float, float, float]:
        return float(p[0]), lateral, float(p[1]) + self.z0

    def _box(self, a: Sequence[float] | NDArray[np.float64],
             b: Sequence[float] | NDArray[np.float64], lateral: float,
             color: _RGBA, width: float = LINK_THICKNESS_M) -> dict[str, Any]:
        """A box from plane point ``a`` to ``b``: its z axis along the link."""
        ax, _, az = self._point(a, lateral)
        bx, _, bz = self._point(b, lateral)
        length = math.hypot(bx - ax, bz - az)
        return {"pose": _pose((ax + bx) / 2, lateral, (az + bz) / 2,
                              math.atan2(bx - ax, bz - az)),
                "size": _vec(LINK_THICKNESS_M, width, length), "color": _color(color)}

    def _foot(self, ankle: Sequence[float], angle: float, lateral: float) -> dict[str, Any]:
        """A foot: the sole from heel to toe, ``ankle_height`` below the ankle, turned
        with the foot's normal ``angle`` (eq. 9's convention: 0 is flat)."""
        b = self.body
        up = np.array([math.sin(angle), math.cos(angle)])
        fwd = np.array([math.cos(angle), -math.sin(angle)])
        centre = (np.asarray(ankle, float) - (b.ankle_height_m - FOOT_THICKNESS_M / 2) * up
                  + (b.foot_toe_m - b.foot_heel_m) / 2 * fwd)
        x, _, z = self._point(centre, lateral)
        return {"pose": _pose(x, lateral, z, angle),
                "size": _vec(b.foot_toe_m + b.foot_heel_m, LINK_THICKNESS_M,
                             FOOT_THICKNESS_M), "color": _color(_FOOT)}

    def _sphere(self, p: tuple[float, float, float], diameter: float,
                color: _RGBA) -> dict[str, Any]:
        return {"pose": _pose(*p), "size": _vec(diameter, diameter, diameter),
                "color": _color(color)}

    def _skeleton(self, q: NDArray[np.float64]) -> tuple[list[tuple[Any, Any, float, _RGBA]],
                                                        list[tuple[Any, float, float]],
                                                        tuple[Any, float]]:
        """Segments (a, b, lateral, colour), feet (ankle, angle, lateral) and the upper body
        (hip, angle) of absolute angles ``q``."""
        p = self.mechanics.joint_positions(q)
        half = LEG_GAP_M / 2
        segments = [(p[0], p[1], half, _STANCE), (p[1], p[2], half, _STANCE),
                    (p[3], p[4], -half, _SWING), (p[4], p[5], -half, _SWING)]
        if self.single:
            feet = [(p[0], 0.0, half), (p[5], float(q[5]), -half)]
            body_angle = float(q[2])
        else:
            feet = [(p[0], float(q[2]), half), (p[5], float(q[5]), -half)]
            body_angle = self.body.suspended_body_angle_rad
        return segments, feet, (p[2], body_angle)

    # --- messages ---------------------------------------------------------------------------
    def update(self, t_ns: int, q_joint: NDArray[np.float64], qd_joint: NDArray[np.float64],
               zmp_x_m: float, q_des_joint: NDArray[np.float64] | None = None,
               ) -> dict[str, Any]:
        """The ``SceneUpdate`` of one row: joint angles and rates (rad, rad/s, unit order),
        the ZMP (m, NaN when none) and the desired joint angles (None or NaN: no host)."""
        mech = self.mechanics
        q = mech.absolute_from_joint_angles(q_joint)
        segments, feet, (hip, body_angle) = self._skeleton(q)
        top = np.asarray(hip) + self.body.links[2].length_m * np.array(
            [math.sin(body_angle), math.cos(body_angle)])
        cubes = [self._box(a, b, lat, c) for a, b, lat, c in segments]
        cubes.append(self._box(hip, top, 0.0, _BODY, LEG_GAP_M + LINK_THICKNESS_M))
        cubes += [self._foot(a, angle, lat) for a, angle, lat in feet]
        p = mech.joint_positions(q)
        half = LEG_GAP_M / 2
        spheres = [self._sphere(self._point(pt, lat), JOINT_DIAMETER_M, _JOINT)
                   for pt, lat in zip(p, (half, half, half, -half, -half, -half), strict=True)]
        coms = mech.com_positions(q)
        com = (mech.masses_kg[:, None] * coms).sum(axis=0) / mech.masses_kg.sum()
        spheres.append(self._sphere(self._point(com, 0.0), JOINT_DIAMETER_M, _COM))
        entities = [_entity(t_ns, "robot", cubes=cubes, spheres=spheres)]
        if q_des_joint is not None and np.isfinite(q_des_joint).all():
            qd = mech.absolute_from_joint_angles(q_des_joint)
            segs, _, (hip_d, angle_d) = self._skeleton(qd)
            top_d = np.asarray(hip_d) + self.body.links[2].length_m * np.array(
                [math.sin(angle_d), math.cos(angle_d)])
            points = [_vec(*self._point(pt, lat)) for a, b, lat, _ in segs for pt in (a, b)]
            points += [_vec(*self._point(hip_d, 0.0)), _vec(*self._point(top_d, 0.0))]
            entities.append(_entity(t_ns, "desired", lines=[{
                "type": 2, "pose": _pose(0.0, 0.0, 0.0), "thickness": 0.01,
                "scale_invariant": False, "points": points, "color": _color(_DESIRED),
                "colors": [], "indices": []}]))
        entities.append(_entity(t_ns, "ground", cubes=[{
            "pose": _pose(0.0, 0.0, -0.005), "size": _vec(2.0, 1.0, 0.01),
            "color": _color(_GROUND)}], **self._contact(t_ns, q, qd_joint, zmp_x_m)))
        return {"deletions": [], "entities": entities}

    def _contact(self, t_ns: int, q: NDArray[np.float64], qd_joint: NDArray[np.float64],
                 zmp_x_m: float) -> dict[str, list[dict[str, Any]]]:
        """The ZMP sphere and the ground force arrow (single support, when known)."""
        if not self.single:
            return {}
        out: dict[str, list[dict[str, Any]]] = {}
        lateral = LEG_GAP_M / 2
        if math.isfinite(zmp_x_m):
            out["spheres"] = [self._sphere((zmp_x_m, lateral, 0.0), 0.04, _ZMP)]
        w = self._absolute_rates(qd_joint)
        prev, self._prev = self._prev, (t_ns, np.array(qd_joint, float))
        if not (math.isfinite(zmp_x_m) and np.isfinite(w).all()):
            return out
        wdot = np.zeros(6) if prev is None or prev[0] >= t_ns else (
            w - self._absolute_rates(prev[1])) / ((t_ns - prev[0]) * 1e-9)
        fx, fy, _ = self.mechanics.ground_reaction(q, w, wdot)
        force = math.hypot(fx, fy)
        if force > 0.0:
            length = force * FORCE_M_PER_N
            out["arrows"] = [{"pose": _pose(zmp_x_m, lateral, 0.0, math.atan2(-fy, fx)),
                              "shaft_length": _r(0.8 * length), "shaft_diameter": 0.015,
                              "head_length": _r(0.2 * length), "head_diameter": 0.04,
                              "color": _color(_FORCE)}]
        return out

    def note_row(self, t_ns: int, qd_joint: NDArray[np.float64]) -> None:
        """Remember a row without a scene (its rates are the next scene's reference)."""
        if self.single:
            # a copy (the caller's row may be reused); solved (eq. 9) only if the next
            # row has a scene
            self._prev = (t_ns, np.array(qd_joint, float))

    def _absolute_rates(self, qd_joint: NDArray[np.float64]) -> NDArray[np.float64]:
        """Absolute link rates (rad/s) from joint rates (rad/s), eq. 9."""
        return np.linalg.solve(self.mechanics.rel_matrix, np.asarray(qd_joint, float))

    def rows(self, t: Sequence[int], cols: Mapping[str, NDArray[Any]]) -> list[
            tuple[int, int, dict[str, Any]]]:
        """``(row, t_ns, SceneUpdate)`` of the rows due among ``t`` (``cols``: those rows of
        ``q_rad``, ``qd_rad_s``, ``zmp_x_m`` and, if recorded, ``q_des_rad``)."""
        q, qd, zmp = cols["q_rad"], cols["qd_rad_s"], cols["zmp_x_m"]
        q_des = cols.get("q_des_rad")
        out = []
        for r, t_ns in enumerate(t):
            if self.due(t_ns) and np.isfinite(q[r]).all():
                out.append((r, t_ns, self.update(t_ns, q[r], qd[r], float(zmp[r]),
                                                 None if q_des is None else q_des[r])))
            else:
                self.note_row(t_ns, qd[r])
        return out


# --- the JSON schema of what update() writes (Foxglove's SceneUpdate, the fields used) ------
def _obj(props: Mapping[str, Any], title: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": dict(props),
                           "required": list(props), "additionalProperties": False}
    if title:
        out["title"] = title
    return out


_NUM = {"type": "number"}
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")
_COLOR = _obj({k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"},
              "foxglove.Color")
_TIME = _obj({"sec": {"type": "integer", "minimum": 0},
              "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
_SIZED = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_PRIMITIVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "arrows": _obj({"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM,
                    "head_length": _NUM, "head_diameter": _NUM, "color": _COLOR},
                   "foxglove.ArrowPrimitive"),
    "cubes": {**_SIZED, "title": "foxglove.CubePrimitive"},
    "spheres": {**_SIZED, "title": "foxglove.SpherePrimitive"},
    "cylinders": _obj({"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM,
                       "color": _COLOR}, "foxglove.CylinderPrimitive"),
    "lines": _obj({"type": {"type": "integer", "enum": [0, 1, 2],
                            "description": "0 line strip, 1 line loop, 2 line list"},
                   "pose": _POSE, "thickness": {"type": "number", "minimum": 0},
                   "scale_invariant": {"type": "boolean"},
                   "points": {"type": "array", "items": _obj(
                       {"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Point3")},
                   "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
                   "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
                  "foxglove.LinePrimitive"),
    "triangles": {"type": "object", "title": "foxglove.TriangleListPrimitive"},
    "texts": {"type": "object", "title": "foxglove.TextPrimitive"},
    "models": {"type": "object", "title": "foxglove.ModelPrimitive"},
}
_PRIMITIVES = tuple(_PRIMITIVE_SCHEMAS)
#: The JSON schema of the ``/scene`` messages: Foxglove's ``foxglove.SceneUpdate``
#: (https://docs.foxglove.dev/docs/visualization/message-schemas/scene-update), the fields
#: this module writes, none other allowed.
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    **_obj({
        "deletions": {"type": "array", "items": _obj({
            "timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]},
            "id": {"type": "string"}}, "foxglove.SceneEntityDeletion")},
        "entities": {"type": "array", "items": _obj({
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": _obj(
                {"key": {"type": "string"}, "value": {"type": "string"}})},
            **{k: {"type": "array", "items": v} for k, v in _PRIMITIVE_SCHEMAS.items()},
        }, "foxglove.SceneEntity")},
    }, SCENE_SCHEMA_NAME),
}
