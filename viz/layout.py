"""The Foxglove layout shipped with the repository (``viz/foxglove_layout.json``), built here.

A 3D panel (the road, the vehicle boxes coloured by role with their slot labels, the slots'
poses; camera above the junction, frame ``junction``), a plot of speeds (the mean over every
vehicle on the road, and each slot's odometry), a plot of the mean fuel rate, and the step
diagnostics (``/intersection/step``). The panels' configurations come from the layout model of
``foxglove-sdk`` (so their fields are the ones Foxglove reads); the file is in the form the
Foxglove app exports and imports (*Layouts -> Import from file*): ``configById`` keyed by
``<panel type>!<id>``, and a ``layout`` tree of binary splits. ``python -m viz.layout`` rewrites
the file; a test checks the file equals what this module builds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from msgs_schema import topics

LAYOUT_PATH = Path(__file__).with_name("foxglove_layout.json")


def build_layout() -> Any:
    """The layout as ``foxglove.layouts.Layout``."""
    from foxglove import layouts as fl

    topic_settings: dict[str, Any] = {
        topics.ROAD_TOPIC: fl.BaseRendererRosMarkerTopicSettings(visible=True),
        topics.MARKERS_TOPIC: fl.BaseRendererRosMarkerTopicSettings(visible=True),
    }
    for slot in range(topics.N_SLOTS):
        topic_settings[topics.pose_topic(slot)] = fl.BaseRendererPoseTopicSettings(
            visible=False, type="arrow"
        )
    three_d = fl.ThreeDeePanel(
        title="junction (top-down)",
        config=fl.ThreeDeeConfig(
            follow_tf=topics.JUNCTION_FRAME,
            camera_state=fl.ThreeDeeCameraState(
                distance=180.0, perspective=False, phi=0.0, theta_offset=0.0,
                target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0),
            ),
            topics=topic_settings,
        ),
    )
    speed_paths = [fl.PlotSeries(value=f"{topics.METRICS_TOPIC}.vector.x", enabled=True,
                                 label="mean speed, all vehicles",
                                 timestamp_method="receiveTime")]
    speed_paths += [  # one per slot, off until wanted (a slot changes vehicles often)
        fl.PlotSeries(value=f"{topics.odom_topic(slot)}.twist.twist.linear.x",
                      label=f"slot {slot}", enabled=False, timestamp_method="receiveTime")
        for slot in range(topics.N_SLOTS)
    ]
    speed = fl.PlotPanel(title="speed (m/s)",
                         config=fl.PlotConfig(paths=speed_paths, show_legend=True))
    fuel = fl.PlotPanel(title="fuel (ml/s)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{topics.METRICS_TOPIC}.vector.y", enabled=True,
                             label="mean fuel rate, all vehicles",
                             timestamp_method="receiveTime")],
        show_legend=True,
    ))
    diagnostics = fl.DiagnosticsDetailPanel(
        title="step",
        config=fl.DiagnosticsDetailConfig(
            topic_to_render=topics.STEP_TOPIC, selected_name=topics.STEP_STATUS_NAME,
            selected_hardware_id="sumo",
        ),
    )
    side = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=speed), fl.SplitItem(content=fuel),
        fl.SplitItem(content=diagnostics),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=side),
    ]))


APP_PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot", "DiagnosticsDetail": "DiagnosticStatusPanel"}
"""The app's panel type of each SDK panel type used here."""


def app_layout(sdk_layout: dict[str, Any]) -> dict[str, Any]:
    """An SDK layout (its JSON as a dict) in the app's export form."""
    config_by_id: dict[str, Any] = {}

    def convert(content: dict[str, Any]) -> Any:
        if content["type"] == "panel":
            panel_id = f"{APP_PANEL_TYPES[content['panelType']]}!{len(config_by_id)}"
            config_by_id[panel_id] = content.get("config", {})
            return panel_id
        items = content["items"]
        if len(items) == 1:
            return convert(items[0]["content"])
        first, rest = items[0], items[1:]
        total = sum(item.get("proportion", 1) for item in items)
        return {
            "first": convert(first["content"]),
            "second": convert({**content, "items": rest}),
            "direction": content.get("direction", "row"),
            "splitPercentage": round(100.0 * first.get("proportion", 1) / total, 3),
        }

    tree = convert(sdk_layout["content"])
    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}, "layout": tree}


def layout_json() -> str:
    """The layout file's text (indented, ending in a newline)."""
    sdk = json.loads(build_layout().to_json())
    return json.dumps(app_layout(sdk), indent=2, sort_keys=True) + "\n"


def main() -> int:
    LAYOUT_PATH.write_text(layout_json())
    print(f"wrote {LAYOUT_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
