"""Foxglove scene entities of the car and of the impacts (``foxglove.SceneEntity`` protobufs).

- :func:`car_entities`: the chassis box and the four wheel cylinders (and the lidar puck), in
  ``base_link`` (rear-axle centre at wheel-centre height, x forward, y left, z up) with the
  geometry of the URDF :func:`testbed.robot.urdf.car_urdf` generates from the same
  :class:`~testbed.robot.config.RobotConfig`. The wheels are drawn unsteered.
- :func:`impact_entity`: a sphere at an impact's contact point (world frame) coloured by the
  measured energy relative to the prediction, and a text with both energies in Joules.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from testbed.logs.topics import BASE_FRAME, WORLD_FRAME
from testbed.robot.urdf import WHEEL_NAMES

BODY_COLOR = (0.2, 0.4, 0.8, 0.9)  # the URDF's "body" material
WHEEL_COLOR = (0.08, 0.08, 0.08, 1.0)
LIDAR_COLOR = (0.85, 0.85, 0.85, 1.0)
#: A cylinder's axis is its z; a wheel's is the car's y: rotate +90 deg about x (the URDF's
#: visual rpy = (pi/2, 0, 0)).
WHEEL_AXIS_QUAT = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
#: Lidar puck (the URDF's visual: r = 5 cm, h = 7 cm).
LIDAR_PUCK_M = (0.10, 0.10, 0.07)
IMPACT_SPHERE_M = 0.12
IMPACT_TEXT_M = 0.12


def stamp(time_ns: int) -> Timestamp:
    return Timestamp(seconds=time_ns // 1_000_000_000, nanos=time_ns % 1_000_000_000)


def pose(xyz: Sequence[float], quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> Pose:
    x, y, z = (float(v) for v in xyz)
    qx, qy, qz, qw = (float(v) for v in quat_xyzw)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(v) for v in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _meta(**kv: Any) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=str(v)) for k, v in kv.items()]


def car_geometry(robot: Any) -> dict[str, dict[str, tuple[float, ...]]]:
    """Each part's centre (``xyz``, base_link) and ``size`` (cube: length, width, height;
    cylinder: diameter x, diameter y, length along its axis), as in the URDF."""
    L, T, R = robot.wheelbase_m, robot.track_m, robot.wheel_radius_m
    parts: dict[str, dict[str, tuple[float, ...]]] = {
        "body": {
            "xyz": (L / 2, 0.0, robot.chassis_clearance_m + robot.chassis_height_m / 2 - R),
            "size": (robot.chassis_length_m, robot.chassis_width_m, robot.chassis_height_m),
        },
    }
    wheel_xy = {"front_left_wheel": (L, T / 2), "front_right_wheel": (L, -T / 2),
                "rear_left_wheel": (0.0, T / 2), "rear_right_wheel": (0.0, -T / 2)}
    for name in WHEEL_NAMES:
        x, y = wheel_xy[name]
        parts[name] = {"xyz": (x, y, 0.0), "size": (2 * R, 2 * R, robot.wheel_width_m)}
    parts["lidar"] = {"xyz": (robot.lidar_x_m, 0.0, robot.lidar_height_m - R),
                      "size": LIDAR_PUCK_M}
    return parts


def car_entities(robot: Any, time_ns: int) -> list[SceneEntity]:
    """The car's parts as entities ``car/body``, ``car/<wheel name>``, ``car/lidar`` attached
    to ``base_link`` (``frame_locked``: they move with its transforms; no lifetime)."""
    entities = []
    for name, part in car_geometry(robot).items():
        sx, sy, sz = part["size"]
        size = Vector3(x=sx, y=sy, z=sz)
        entity = SceneEntity(timestamp=stamp(time_ns), frame_id=BASE_FRAME, id=f"car/{name}",
                             frame_locked=True,
                             metadata=_meta(part=name, robot=getattr(robot, "name", "")))
        if name == "body":
            entity.cubes.append(CubePrimitive(pose=pose(part["xyz"]), size=size,
                                              color=color(BODY_COLOR)))
        else:
            wheel = name != "lidar"
            entity.cylinders.append(CylinderPrimitive(
                pose=pose(part["xyz"], WHEEL_AXIS_QUAT if wheel else (0.0, 0.0, 0.0, 1.0)),
                size=size, bottom_scale=1.0, top_scale=1.0,
                color=color(WHEEL_COLOR if wheel else LIDAR_COLOR)))
        entities.append(entity)
    return entities


def energy_color(measured_j: float, predicted_j: float) -> tuple[float, float, float, float]:
    """Green (measured << predicted) -> yellow (half) -> red (measured >= predicted); grey when
    there is no prediction."""
    if not (predicted_j > 0 and math.isfinite(predicted_j) and math.isfinite(measured_j)):
        return (0.6, 0.6, 0.6, 0.9)
    ratio = min(max(measured_j / predicted_j, 0.0), 1.0)
    if ratio <= 0.5:
        f = ratio / 0.5
        return (0.1 + 0.9 * f, 0.8 + 0.05 * f, 0.2 * (1 - f), 0.9)
    f = (ratio - 0.5) / 0.5
    return (1.0, 0.85 - 0.75 * f, 0.1 * f, 0.9)


def impact_entity(record: Mapping[str, Any], index: int, time_ns: int) -> SceneEntity | None:
    """The marker of one ``/impacts`` record (see :func:`testbed.loop.recorder.impact_record`)
    at its ``contact_xyz_m`` (None when the record has no contact point). ``time_ns`` is the
    impact's own time (its first contact)."""
    point = record.get("contact_xyz_m")
    if point is None:
        return None
    measured = float(record.get("measured_j") or 0.0)
    predicted = float(record.get("predicted_j") or 0.0)
    rgba = energy_color(measured, predicted)
    x, y, z = (float(v) for v in point)
    d = IMPACT_SPHERE_M
    entity = SceneEntity(
        timestamp=stamp(time_ns), frame_id=WORLD_FRAME,
        id=f"impact/{index}/{record.get('wheel', '')}", frame_locked=True,
        metadata=_meta(wheel=record.get("wheel", ""), obstacle=record.get("obstacle", ""),
                       measured_j=f"{measured:.4f}", predicted_j=f"{predicted:.4f}"),
    )
    entity.spheres.append(SpherePrimitive(pose=pose((x, y, z)), size=Vector3(x=d, y=d, z=d),
                                          color=color(rgba)))
    entity.texts.append(TextPrimitive(
        pose=pose((x, y, z + d)), billboard=True, font_size=IMPACT_TEXT_M,
        scale_invariant=False, color=color((1.0, 1.0, 1.0, 1.0)),
        text=f"{measured:.2f} J / {predicted:.2f} J pred."))
    return entity
