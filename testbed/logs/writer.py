"""MCAP log writer: Foxglove well-known protobuf schemas where Foxglove draws, JSON elsewhere.

Contract:

- Times passed in are **simulation seconds**; they become the MCAP ``log_time`` and
  ``publish_time`` (unsigned nanoseconds) and the messages' own ``timestamp``.
- Frames: ``world`` (z up) is the fixed frame, ``base_link`` the car's chassis, ``lidar`` the
  sensor. Grids, clouds, plans and the scene are published in ``world``.
- Durability: the stream is flushed (finished chunk + OS flush) at least every
  ``flush_interval_s`` of wall time, so a hard kill loses at most that much; :meth:`close`
  (also on exceptions through the context manager) writes the summary and index. After a hard
  kill every completed chunk is still readable with :func:`testbed.logs.reader.read_messages`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from testbed.errors import LogError
from testbed.logs.schemas import JSON_TOPICS

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
LIDAR_FRAME = "lidar"

_KIND_COLORS: dict[str, tuple[float, float, float, float]] = {
    "ground": (0.35, 0.35, 0.38, 1.0),
    "speed_bump": (0.95, 0.75, 0.1, 1.0),
    "curb": (0.7, 0.7, 0.7, 1.0),
    "sidewalk": (0.6, 0.6, 0.6, 1.0),
    "cone": (1.0, 0.45, 0.0, 1.0),
    "pole": (0.2, 0.8, 0.3, 1.0),
    "wall": (0.55, 0.4, 0.35, 1.0),
    "building": (0.55, 0.4, 0.35, 1.0),
}


def to_ns(time_s: float) -> int:
    """Simulation seconds -> unsigned MCAP nanoseconds (rounded, never negative)."""
    if not math.isfinite(time_s) or time_s < 0:
        raise LogError(f"log time must be a finite, non-negative number of seconds, got {time_s}")
    return round(time_s * 1e9)


def _stamp(time_s: float) -> Timestamp:
    ns = to_ns(time_s)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _pose(position: Iterable[float], quat_xyzw: Iterable[float] = (0.0, 0.0, 0.0, 1.0)) -> Pose:
    px, py, pz = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in quat_xyzw)
    return Pose(position=Vector3(x=px, y=py, z=pz), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def yaw_to_quat(yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation by ``yaw_rad`` about +z."""
    return (0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0))


@dataclass(frozen=True)
class SceneMesh:
    """One static object for ``/scene``: a triangle mesh in the world frame.

    Attributes:
        name: unique entity id.
        kind: obstacle kind (chooses the colour), e.g. ``"speed_bump"``.
        vertices: (V, 3) float metres, world frame.
        faces: (F, 3) int vertex indices.
    """

    name: str
    kind: str
    vertices: np.ndarray
    faces: np.ndarray


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _clean(value: Any) -> Any:
    """JSON has no NaN/inf: map them to None so every payload is strict JSON."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _open_for_writing(path: Path) -> Any:
    try:
        return open(path, "wb")  # the caller closes it
    except OSError as exc:
        raise LogError(f"cannot write log file {path}: {exc.strerror}") from None


def check_writable(path: str | Path) -> None:
    """Raise :class:`LogError` (as :class:`McapLogger` would) unless ``path`` can be written;
    leaves an empty file there."""
    _open_for_writing(Path(path)).close()


class McapLogger:
    """Writes one run's MCAP file. Use as a context manager, or call :meth:`close`.

    Args:
        path: output file; its parent directory must exist and be writable.
        chunk_size_bytes: uncompressed chunk size before a chunk is closed.
        flush_interval_s: wall-clock period of forced flushes (durability after a hard kill).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size_bytes: int = 512 * 1024,
        flush_interval_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self._stream = _open_for_writing(self.path)
        self._writer = Writer(
            self._stream, chunk_size=chunk_size_bytes, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="", library="testbed")
        self._proto_channels: dict[str, tuple[int, str]] = {}
        self._json_channels: dict[str, int] = {}
        self._flush_interval_s = flush_interval_s
        self._last_flush_wall = time.monotonic()
        self._closed = False
        self.message_count = 0

    # -- channels -------------------------------------------------------------------------
    def _proto_channel(self, topic: str, message: Any) -> int:
        name = type(message).DESCRIPTOR.full_name
        if topic in self._proto_channels:
            channel_id, existing = self._proto_channels[topic]
            if existing != name:
                raise LogError(f"topic {topic} carries {existing}, cannot write {name}")
            return channel_id
        schema_id = register_schema(self._writer, type(message))
        channel_id = self._writer.register_channel(topic, "protobuf", schema_id)
        self._proto_channels[topic] = (channel_id, name)
        return channel_id

    def _json_channel(self, topic: str, schema: Mapping[str, Any] | None) -> int:
        if topic in self._json_channels:
            return self._json_channels[topic]
        schema = schema if schema is not None else JSON_TOPICS.get(topic)
        if schema is None:
            raise LogError(f"no JSON schema known for topic {topic}")
        schema_id = self._writer.register_schema(
            name=topic.strip("/").replace("/", "."),
            encoding="jsonschema",
            data=json.dumps(schema).encode(),
        )
        channel_id = self._writer.register_channel(topic, "json", schema_id)
        self._json_channels[topic] = channel_id
        return channel_id

    def _add(self, channel_id: int, time_s: float, data: bytes) -> None:
        if self._closed:
            raise LogError(f"log {self.path} is already closed")
        ns = to_ns(time_s)
        self._writer.add_message(channel_id=channel_id, log_time=ns, data=data, publish_time=ns)
        self.message_count += 1
        now = time.monotonic()
        if now - self._last_flush_wall >= self._flush_interval_s:
            self.flush()

    # -- typed messages -------------------------------------------------------------------
    def log_json(
        self,
        topic: str,
        time_s: float,
        payload: Mapping[str, Any],
        schema: Mapping[str, Any] | None = None,
    ) -> None:
        """A JSON message; the schema defaults to the one in :mod:`testbed.logs.schemas`."""
        channel = self._json_channel(topic, schema)
        data = json.dumps(_clean(payload), default=_json_default, allow_nan=False).encode()
        self._add(channel, time_s, data)

    def log_transform(
        self,
        time_s: float,
        parent: str,
        child: str,
        translation: Iterable[float],
        quat_xyzw: Iterable[float],
    ) -> None:
        """``/tf`` foxglove.FrameTransform from ``parent`` to ``child``."""
        tx, ty, tz = (float(v) for v in translation)
        qx, qy, qz, qw = (float(v) for v in quat_xyzw)
        msg = FrameTransform(
            timestamp=_stamp(time_s),
            parent_frame_id=parent,
            child_frame_id=child,
            translation=Vector3(x=tx, y=ty, z=tz),
            rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
        )
        self._add(self._proto_channel("/tf", msg), time_s, msg.SerializeToString())

    def log_point_cloud(
        self, time_s: float, points_world: np.ndarray, topic: str = "/lidar/points"
    ) -> None:
        """foxglove.PointCloud of (N, 3) world-frame points (x, y, z float32)."""
        pts = np.ascontiguousarray(np.asarray(points_world, dtype=np.float32).reshape(-1, 3))
        fields = [
            PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
            for i, n in enumerate("xyz")
        ]
        msg = PointCloud(
            timestamp=_stamp(time_s),
            frame_id=WORLD_FRAME,
            pose=_pose((0, 0, 0)),
            point_stride=12,
            fields=fields,
            data=pts.tobytes(),
        )
        self._add(self._proto_channel(topic, msg), time_s, msg.SerializeToString())

    def log_grid(
        self,
        topic: str,
        time_s: float,
        origin_xy: tuple[float, float],
        resolution_m: float,
        values: np.ndarray,
        field_name: str,
        z_m: float = 0.0,
    ) -> None:
        """foxglove.Grid of a (ny, nx) array indexed [iy, ix]; ``origin_xy`` is the lower-left
        corner of cell [0, 0] (the Grid pose), rows run along +y (row-major data)."""
        grid = np.ascontiguousarray(np.asarray(values, dtype=np.float32))
        if grid.ndim != 2:
            raise LogError(f"grid {topic} must be 2-D, got shape {grid.shape}")
        nx = grid.shape[1]
        msg = Grid(
            timestamp=_stamp(time_s),
            frame_id=WORLD_FRAME,
            pose=_pose((origin_xy[0], origin_xy[1], z_m)),
            column_count=nx,
            cell_size=Vector2(x=resolution_m, y=resolution_m),
            row_stride=4 * nx,
            cell_stride=4,
            fields=[PackedElementField(name=field_name, offset=0, type=PackedElementField.FLOAT32)],
            data=grid.tobytes(),
        )
        self._add(self._proto_channel(topic, msg), time_s, msg.SerializeToString())

    def log_plan(self, time_s: float, poses_xy_yaw: np.ndarray, z_m: float = 0.0) -> None:
        """``/plan`` foxglove.PosesInFrame of (N, 3) rear-axle poses (x, y, yaw)."""
        poses = [
            _pose((x, y, z_m), yaw_to_quat(yaw)) for x, y, yaw in np.asarray(poses_xy_yaw, float)
        ]
        msg = PosesInFrame(timestamp=_stamp(time_s), frame_id=WORLD_FRAME, poses=poses)
        self._add(self._proto_channel("/plan", msg), time_s, msg.SerializeToString())

    def log_scene(self, time_s: float, meshes: Iterable[SceneMesh]) -> None:
        """``/scene`` foxglove.SceneUpdate with one triangle-list entity per static object."""
        entities = []
        for mesh in meshes:
            r, g, b, a = _KIND_COLORS.get(mesh.kind, (0.8, 0.8, 0.8, 1.0))
            verts = np.asarray(mesh.vertices, dtype=float)
            faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1)
            tri = TriangleListPrimitive(
                pose=_pose((0, 0, 0)),
                points=[Point3(x=x, y=y, z=z) for x, y, z in verts],
                color=Color(r=r, g=g, b=b, a=a),
                indices=faces.tolist(),
            )
            entities.append(
                SceneEntity(
                    timestamp=_stamp(time_s),
                    frame_id=WORLD_FRAME,
                    id=mesh.name,
                    frame_locked=True,
                    triangles=[tri],
                )
            )
        msg = SceneUpdate(entities=entities)
        self._add(self._proto_channel("/scene", msg), time_s, msg.SerializeToString())

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON text."""
        if self._closed:
            raise LogError(f"log {self.path} is already closed")
        flat = {
            str(k): v if isinstance(v, str) else json.dumps(_clean(v), default=_json_default)
            for k, v in data.items()
        }
        self._writer.add_metadata(name, flat)

    # -- lifetime -------------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (survives a process kill)."""
        if not self._closed:
            self._writer.flush()
            self._last_flush_wall = time.monotonic()

    def close(self) -> None:
        """Write summary and index and close the file; idempotent."""
        if self._closed:
            return
        try:
            self._writer.finish()
        finally:
            self._closed = True
            self._stream.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
