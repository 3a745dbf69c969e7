"""The Foxglove layout of a testbed log, built in one place.

:func:`foxglove_layout` returns the layout (the Foxglove app's exported-layout format:
``configById`` + a mosaic ``layout`` tree, as *Layouts -> Import from file* reads it). The same
dict is shipped as ``docs/foxglove/testbed-layout.json`` (regenerate with
``python -m testbed.logs.layout``) and embedded in every log by
:class:`testbed.logs.writer.McapLogger` as the metadata record ``foxglove.layout``
(``{"layout": <JSON text>}``).

Panels: a 3D view following ``base_link`` (static scene, car, lidar points, Lambda-Field grid,
plan, impact markers); plots of the speed (measured, commanded, the controller's proposal), of
the predicted risk of the executed plan against the threshold (with each impact's measured and
predicted energy as points), of each wheel's measured tyre energy; the ``/impacts`` messages.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from testbed.logs.topics import (
    BASE_FRAME,
    CONTROL_TOPIC,
    ELEVATION_TOPIC,
    IMPACT_MARKERS_TOPIC,
    IMPACTS_TOPIC,
    LAMBDA_TOPIC,
    PLAN_TOPIC,
    POINTS_TOPIC,
    ROUTE_TOPIC,
    SCENE_TOPIC,
    VEHICLE_STATE_TOPIC,
    WHEELS_TOPIC,
    WORLD_FRAME,
)
from testbed.robot.urdf import WHEEL_NAMES

#: Where the layout is shipped, relative to the repository root.
LAYOUT_FILE = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "testbed-layout.json"

_WHEEL_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")


def _series(path: str, label: str, color: str, **extra: Any) -> dict[str, Any]:
    return {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label,
            "color": color, **extra}


def _plot(title: str, paths: list[dict[str, Any]], y_label: str) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "paths": paths,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "yAxisLabel": y_label,
        "sidebarDimension": 240,
    }


def _three_d() -> dict[str, Any]:
    return {
        "foxglovePanelTitle": "3D: scene, car, lidar, Lambda-Field, plan, route, impacts",
        "cameraState": {
            "distance": 9.0, "perspective": True, "phi": 55.0, "thetaOffset": 135.0,
            "target": [0.0, 0.0, 0.0], "targetOffset": [0.0, 0.0, 0.0],
            "targetOrientation": [0.0, 0.0, 0.0, 1.0], "fovy": 45.0, "near": 0.05,
            "far": 5000.0,
        },
        "followMode": "follow-position",
        "followTf": BASE_FRAME,
        "scene": {"enableStats": False, "transforms": {"showLabel": False, "axisSize": 0.3}},
        "transforms": {},
        "layers": {
            "grid": {
                "visible": True, "layerId": "foxglove.Grid", "frameId": WORLD_FRAME,
                "size": 60, "divisions": 60, "lineWidth": 0.5, "color": "#24808080",
                "position": [0.0, 0.0, 0.001], "rotation": [0.0, 0.0, 0.0], "order": 1,
            },
        },
        "topics": {
            SCENE_TOPIC: {"visible": True, "showOutlines": True},
            POINTS_TOPIC: {
                "visible": True, "pointSize": 2.0, "pointShape": "circle",
                "colorMode": "colormap", "colorField": "z", "colorMap": "turbo",
                "decayTime": 0.0,
            },
            LAMBDA_TOPIC: {
                "visible": True, "colorMode": "colormap", "colorField": "lambda",
                "colorMap": "turbo", "minValue": 0.0, "maxValue": 1000.0,
                "explicitAlpha": 0.6, "frameLocked": True,
            },
            ELEVATION_TOPIC: {
                "visible": False, "colorMode": "colormap", "colorField": "elevation",
                "colorMap": "rainbow", "minValue": -0.05, "maxValue": 0.3,
            },
            PLAN_TOPIC: {
                "visible": True, "type": "line", "lineWidth": 0.05,
                "gradient": ["#00ff66ff", "#00ff6640"],
            },
            ROUTE_TOPIC: {
                "visible": True, "type": "line", "lineWidth": 0.03,
                "gradient": ["#3399ffcc", "#3399ffcc"],
            },
            IMPACT_MARKERS_TOPIC: {"visible": True},
        },
    }


def foxglove_layout() -> dict[str, Any]:
    """The layout (a JSON-ready dict; the same every call)."""
    wheel_paths = [
        _series(f"{WHEELS_TOPIC}.wheels.{name}.energy_j", name.removesuffix("_wheel"), color,
                lineSize=1.0)
        for name, color in zip(WHEEL_NAMES, _WHEEL_COLORS, strict=True)
    ]
    config = {
        "3D!testbed": _three_d(),
        "Plot!speed": _plot("speed [m/s]", [
            _series(f"{VEHICLE_STATE_TOPIC}.speed_mps", "measured", "#9467bd", lineSize=1.5),
            _series(f"{CONTROL_TOPIC}.speed_cmd_mps", "commanded (executed)", "#1f77b4",
                    lineInterpolation="step"),
            _series(f"{CONTROL_TOPIC}.controller_speed_mps", "controller's proposal",
                    "#aec7e8", lineStyle="dashed", lineInterpolation="step"),
        ], "m/s"),
        "Plot!risk": _plot("predicted risk of the executed plan [J]", [
            _series(f"{CONTROL_TOPIC}.predicted_risk_j", "predicted E[r]", "#d62728",
                    lineInterpolation="step"),
            _series(f"{CONTROL_TOPIC}.risk_threshold_j", "threshold", "#000000",
                    lineStyle="dashed"),
            _series(f"{IMPACTS_TOPIC}.measured_j", "impact: measured", "#ff7f0e",
                    showLine=False),
            _series(f"{IMPACTS_TOPIC}.predicted_j", "impact: predicted", "#8c564b",
                    showLine=False),
        ], "J"),
        "Plot!wheel_energy": _plot("measured tyre energy per wheel [J]", wheel_paths, "J"),
        "RawMessages!impacts": {
            "foxglovePanelTitle": "impacts",
            "topicPath": IMPACTS_TOPIC,
            "diffEnabled": False,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": False,
            "expansion": "all",
        },
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "row",
            "first": "3D!testbed",
            "second": {
                "direction": "column",
                "first": {"direction": "column", "first": "Plot!speed",
                          "second": "Plot!risk", "splitPercentage": 50},
                "second": {"direction": "column", "first": "Plot!wheel_energy",
                           "second": "RawMessages!impacts", "splitPercentage": 50},
                "splitPercentage": 50,
            },
            "splitPercentage": 55,
        },
    }


def layout_json(layout: dict[str, Any] | None = None) -> str:
    """The layout as the text shipped in the file (sorted keys, indented, final newline)."""
    return json.dumps(foxglove_layout() if layout is None else layout, indent=2,
                      sort_keys=True) + "\n"


def _topic_of(message_path: str) -> str:
    """``/wheels/contact.wheels.x.energy_j`` -> ``/wheels/contact`` (topics have no dots)."""
    return message_path.split(".", 1)[0].split("{", 1)[0]


def layout_paths(layout: dict[str, Any]) -> list[str]:
    """Every message path (``/topic.field.field``) the layout's plots read."""
    return [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]


def layout_topics(layout: dict[str, Any]) -> set[str]:
    """Every topic the layout names: the 3D panels' topics, the plots' and the message panels'
    topics."""
    topics: set[str] = set()
    for cfg in layout["configById"].values():
        topics.update(cfg.get("topics", {}))
        topics.update(_topic_of(p) for p in layout_paths({"configById": {"x": cfg}}))
        if "topicPath" in cfg:
            topics.add(_topic_of(cfg["topicPath"]))
    return topics


def write_layout_file(path: str | Path = LAYOUT_FILE) -> Path:
    """Write :func:`foxglove_layout` to ``path`` (default: the shipped file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(layout_json(), encoding="utf-8")
    return path


if __name__ == "__main__":  # python -m testbed.logs.layout [path]
    print(write_layout_file(*sys.argv[1:2]))
