"""The shipped Foxglove layout: the paper's figures as panels, beside Lucy in 3D.

``hil_tests/foxglove/lucy_layout.json`` (:data:`LAYOUT_PATH`; in Foxglove: Layouts,
"Import from file") opens a ``run.mcap`` or a live view (``--live``) with two tabs:

* **Single support (Figs. 9-15)**: the 3D panel on ``/scene``; the stance knee's and
  hip's joint angles, desired and actual (Figs. 9 and 13 show the absolute angles
  theta_2 = ankle - knee and theta_3 = theta_2 - hip of these); the stance knee's
  front and rear muscle pressures, desired and actual, with the valve actions on an
  axis of their own (Figs. 10, 11); the stance knee's and ankle's torque against the
  perfect-tracking torque (Figs. 12, 14); the ZMP, actual and for perfect tracking
  (Fig. 15); the log (faults, safe-state changes).
* **Suspended (Figs. 16-18)**: the 3D panel; the left leg's ankle, knee and hip,
  desired and measured (Fig. 16); its knee's pressures and valve actions (Figs. 17, 18).

It is built with foxglove-sdk's typed layout classes (:func:`paper_layout`) and
written by ``python -m hil_tests.layout`` (the test checks the shipped file is what
it builds, and that every path it plots exists in a run's log).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hil_tests.scene import FRAME_ID, SCENE_TOPIC

#: The shipped layout file.
LAYOUT_PATH = Path(__file__).parent / "foxglove" / "lucy_layout.json"
_VALVE_AXIS = "valves"


def _series(path: str, label: str, dashed: bool = False, axis: str | None = None,
            step: bool = False) -> Any:
    import foxglove.layouts as fl

    return fl.PlotSeries(value=path, label=label, line_style="dashed" if dashed else None,
                         y_axis_id=axis, line_interpolation="step" if step else None,
                         timestamp_method="receiveTime")


def _plot(title: str, ylabel: str, series: list[Any], valves: bool = False) -> Any:
    import foxglove.layouts as fl

    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, y_axis_label=ylabel, show_legend=True, legend_display="floating",
        is_synced=True, x_axis_val="timestamp",
        secondary_axes=[fl.PlotSecondaryAxis(id=_VALVE_AXIS, label="valves open (in - out)",
                                             min=-4, max=4)] if valves else None))


def _pair(topic_path: str, desired: str, name: str) -> list[Any]:
    return [_series(topic_path, f"{name} actual"), _series(desired, f"{name} desired", True)]


def _pressures(unit: str, joint: str, figs: str) -> Any:
    series = []
    for side in ("front", "rear"):
        series += [_series(f"/plant.p_pa.{joint}.{side}", f"{side} actual (Pa)"),
                   _series(f"/units/{unit}.p_des_pa.{side}", f"{side} desired (Pa)", True),
                   _series(f"/plant.valves.{joint}.{side}", f"{side} valves", axis=_VALVE_AXIS,
                           step=True)]
    return _plot(f"{figs}: {joint.replace('_', ' ')} muscle pressures", "gauge pressure (Pa)",
                 series, valves=True)


def _scene_panel() -> Any:
    import foxglove.layouts as fl

    return fl.ThreeDeePanel(title="Lucy", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID, topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(
            visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=2.5, perspective=True, phi=75.0,
                                            theta_offset=90.0, target_offset=(0.0, 0.0, 0.6))))


def _tab(title: str, plots: list[Any]) -> Any:
    import foxglove.layouts as fl

    stack = fl.StackContainer(panels=[fl.StackItem(panel=p, size=1.0 / len(plots))
                                      for p in plots])
    return fl.TabItem(title=title, content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=_scene_panel()),
            fl.SplitItem(proportion=1, content=fl.LogPanel(
                title="faults and safe states", config=fl.LogConfig(topic_to_render="/log")))])),
        fl.SplitItem(proportion=1, content=stack)]))


def paper_layout() -> Any:
    """The layout (module docstring) as a ``foxglove.layouts.Layout``."""
    import foxglove.layouts as fl

    single = [
        _plot("Figs. 9, 13: stance knee and hip", "joint angle (rad)",
              _pair("/plant.q_rad.stance_knee", "/host.q_des_rad.stance_knee", "knee")
              + _pair("/plant.q_rad.stance_hip", "/host.q_des_rad.stance_hip", "hip")),
        _pressures("stance_knee", "stance_knee", "Figs. 10, 11"),
        _plot("Fig. 12: stance knee torque", "torque (N m)",
              [_series("/plant.tau_nm.stance_knee", "pneumatic tracking"),
               _series("/host.tau_ff_nm.stance_knee", "perfect tracking", True)]),
        _plot("Fig. 14: stance ankle torque", "torque (N m)",
              [_series("/plant.tau_nm.stance_ankle", "pneumatic tracking"),
               _series("/host.tau_ff_nm.stance_ankle", "perfect tracking", True)]),
        _plot("Fig. 15: ZMP forward of the ankle", "ZMP x (m)",
              [_series("/plant.zmp_x_m", "pneumatic tracking"),
               _series("/host.zmp_des_x_m", "perfect tracking", True)]),
    ]
    suspended = [
        _plot(f"Fig. 16: left {part}", "joint angle (rad)",
              [_series(f"/host.q_meas_rad.left_{part}", "measured"),
               _series(f"/host.q_des_rad.left_{part}", "desired", True)])
        for part in ("ankle", "knee", "hip")
    ] + [_pressures("left_knee", "left_knee", "Figs. 17, 18")]
    return fl.Layout(content=fl.TabContainer(selected_tab_index=0, tabs=[
        _tab("Single support (Figs. 9-15)", single),
        _tab("Suspended (Figs. 16-18)", suspended)]))


def layout_json() -> str:
    """The layout as the shipped file holds it (indented, one trailing newline)."""
    import json

    return json.dumps(json.loads(paper_layout().to_json()), indent=1) + "\n"


def plotted_paths(layout: Any) -> list[str]:
    """Every message path the layout's plot panels read (for the tests)."""
    import json

    found: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if node.get("panelType") == "Plot":
                found.extend(p["value"] for p in node["config"]["paths"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(json.loads(layout) if isinstance(layout, str) else layout)
    return found


if __name__ == "__main__":  # python -m hil_tests.layout [PATH]: (re)write the layout
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else LAYOUT_PATH
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(layout_json())
    print(f"wrote {out}")
