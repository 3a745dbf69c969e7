"""MCAP log writer: Foxglove well-known protobuf schemas where Foxglove draws, JSON elsewhere.

Contract:

- Times passed in are **simulation seconds**; they become the MCAP ``log_time`` and
  ``publish_time`` (unsigned nanoseconds) and the messages' own ``timestamp``.
- Frames: ``world`` (z up) is the fixed frame, ``base_link`` the car's chassis, ``lidar`` the
  sensor. Grids, clouds, plans, the static scene and the impact markers are published in
  ``world``; the car's entities on ``/scene`` (:meth:`McapLogger.log_car`) in ``base_link``.
- Every log carries the Foxglove layout of :func:`testbed.logs.layout.foxglove_layout` as the
  metadata record ``foxglove.layout`` (``{"layout": <JSON text>}``), written first.
- Live view: with ``live=`` (a :class:`~testbed.logs.live.LiveAddress` or a started
  :class:`~testbed.logs.live.LiveServer`) every message written is also sent, with the same
  topic, schema and encoding, to a Foxglove WebSocket server (:mod:`testbed.logs.live`).
- Durability: the stream is flushed (finished chunk + OS flush) at least every
  ``flush_interval_s`` of wall time, so a hard kill loses at most that much; :meth:`close`
  (also on exceptions through the context manager) writes the summary and index. After a hard
  kill every completed chunk is still readable with :func:`testbed.logs.reader.read_messages`.
"""

from __future__ import annotations

import contextlib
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
from mcap_protobuf.schema import build_file_descriptor_set

from testbed.errors import LogError
from testbed.logs.entities import car_entities, impact_entity
from testbed.logs.layout import foxglove_layout
from testbed.logs.schemas import JSON_TOPICS
from testbed.logs.topics import (
    BASE_FRAME,
    IMPACT_MARKERS_TOPIC,
    LAYOUT_METADATA_NAME,
    LIDAR_FRAME,
    ROUTE_TOPIC,
    SCENE_TOPIC,
    WORLD_FRAME,
)

__all__ = ["BASE_FRAME", "LIDAR_FRAME", "WORLD_FRAME", "McapLogger", "SceneMesh",
           "check_writable", "to_ns", "yaw_to_quat"]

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


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON values, for what other code hands over untyped (a controller's
    diagnostics, a summary's findings): numpy scalars and arrays as Python numbers and lists,
    NaN and inf as None, mappings with string keys, anything else as its ``str``."""
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in (value.tolist() if isinstance(value, np.ndarray)
                                       else value)]
    return str(value)


def _clean(value: Any) -> Any:
    """JSON has no NaN/inf: map them to None so every payload is strict JSON."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _proto_info(topic: str, message_class: Any) -> tuple[str, str, str, str, bytes]:
    """(topic, message encoding, schema name, schema encoding, schema bytes) of a protobuf
    channel: the FileDescriptorSet mcap_protobuf writes."""
    data = build_file_descriptor_set(message_class).SerializeToString()
    return (topic, "protobuf", message_class.DESCRIPTOR.full_name, "protobuf", data)


def _json_info(topic: str, schema: Mapping[str, Any]) -> tuple[str, str, str, str, bytes]:
    return (topic, "json", topic.strip("/").replace("/", "."), "jsonschema",
            json.dumps(schema).encode())


#: The Foxglove-typed topics a run logs, and their message types.
PROTO_TOPICS: dict[str, Any] = {
    "/tf": FrameTransform, "/lidar/points": PointCloud, "/map/lambda": Grid,
    "/map/elevation": Grid, "/plan": PosesInFrame, ROUTE_TOPIC: PosesInFrame,
    SCENE_TOPIC: SceneUpdate,
    IMPACT_MARKERS_TOPIC: SceneUpdate,
}


def _known_channels() -> list[tuple[str, str, str, str, bytes]]:
    """Every channel a run logs (the live view advertises them up front)."""
    return ([_proto_info(t, cls) for t, cls in PROTO_TOPICS.items()]
            + [_json_info(t, schema) for t, schema in JSON_TOPICS.items()])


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
        live: also stream every message to the Foxglove app: a
            :class:`~testbed.logs.live.LiveAddress` (a :class:`~testbed.logs.live.LiveServer`
            is started there, and stopped by :meth:`close`) or a sink object with the
            ``add_channel``/``write``/``close`` methods of :class:`~testbed.logs.live.LiveServer`
            (the logger closes it too). See :meth:`attach_live`.

    Raises:
        LogError: the file cannot be written, or the live server cannot start.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size_bytes: int = 512 * 1024,
        flush_interval_s: float = 1.0,
        live: Any = None,
    ) -> None:
        self.path = Path(path)
        self._stream = _open_for_writing(self.path)
        self._writer = Writer(
            self._stream, chunk_size=chunk_size_bytes, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="", library="testbed")
        self._proto_channels: dict[str, tuple[int, str]] = {}
        self._json_channels: dict[str, int] = {}
        # channel id -> (topic, message encoding, schema name, schema encoding, schema bytes)
        self._channel_info: dict[int, tuple[str, str, str, str, bytes]] = {}
        self._live: Any = None
        self.live_error: str | None = None
        self._impact_markers = 0
        self._flush_interval_s = flush_interval_s
        self._last_flush_wall = time.monotonic()
        self._closed = False
        self.message_count = 0
        self._writer.add_metadata(LAYOUT_METADATA_NAME, {"layout": json.dumps(foxglove_layout())})
        if live is not None:
            try:
                self.attach_live(live)
            except BaseException:
                self.close()
                raise

    # -- live mirror ----------------------------------------------------------------------
    def attach_live(self, live: Any) -> Any:
        """Mirror every message from now on (and advertise every channel so far) to ``live``:
        a :class:`~testbed.logs.live.LiveAddress` (starts a
        :class:`~testbed.logs.live.LiveServer`) or a sink object. Returns the sink; the
        logger closes it in :meth:`close`.

        Raises:
            LogError: a live sink is already attached, or the server cannot start.
        """
        if self._live is not None:
            raise LogError("a live sink is already attached")
        if isinstance(live, tuple):  # LiveAddress (a NamedTuple): start the server here
            from testbed.logs.live import LiveServer

            live = LiveServer(*live)
        # Every topic a run logs is advertised now, before any client can connect: a channel
        # advertised while a client is connected can miss that client's subscription
        # (foxglove-sdk 0.30 answers a subscribe sent right after an advertise with "Unknown
        # channel ID" at times), and the log's channels appear one by one during the run.
        for info in [*self._channel_info.values(), *_known_channels()]:
            live.add_channel(*info)
        self._live = live
        return live

    @property
    def channels(self) -> dict[str, tuple[str, str, str]]:
        """Each topic written so far: (message encoding, schema name, schema encoding)."""
        return {info[0]: info[1:4] for info in self._channel_info.values()}

    @property
    def live(self) -> Any:
        """The attached live sink, or None (also after it failed: see :attr:`live_error`)."""
        return self._live

    def _live_failed(self, exc: Exception) -> None:
        # The live view is a convenience: its failure must never cost the run its log.
        self.live_error = f"live view stopped: {type(exc).__name__}: {exc}"
        live, self._live = self._live, None
        with contextlib.suppress(Exception):
            live.close()

    # -- channels -------------------------------------------------------------------------
    def _register(self, topic: str, message_encoding: str, schema_name: str,
                  schema_encoding: str, schema_data: bytes) -> int:
        schema_id = self._writer.register_schema(
            name=schema_name, encoding=schema_encoding, data=schema_data)
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
        info = (topic, message_encoding, schema_name, schema_encoding, schema_data)
        self._channel_info[channel_id] = info
        if self._live is not None:
            try:
                self._live.add_channel(*info)
            except Exception as exc:
                self._live_failed(exc)
        return channel_id

    def _proto_channel(self, topic: str, message: Any) -> int:
        name = type(message).DESCRIPTOR.full_name
        if topic in self._proto_channels:
            channel_id, existing = self._proto_channels[topic]
            if existing != name:
                raise LogError(f"topic {topic} carries {existing}, cannot write {name}")
            return channel_id
        channel_id = self._register(*_proto_info(topic, type(message)))
        self._proto_channels[topic] = (channel_id, name)
        return channel_id

    def _json_channel(self, topic: str, schema: Mapping[str, Any] | None) -> int:
        if topic in self._json_channels:
            return self._json_channels[topic]
        schema = schema if schema is not None else JSON_TOPICS.get(topic)
        if schema is None:
            raise LogError(f"no JSON schema known for topic {topic}")
        channel_id = self._register(*_json_info(topic, schema))
        self._json_channels[topic] = channel_id
        return channel_id

    def _add(self, channel_id: int, time_s: float, data: bytes, latch: str | None = None) -> None:
        """One message; ``latch`` keys the messages the live view re-sends to late subscribers
        (see :meth:`testbed.logs.live.LiveServer.write`)."""
        if self._closed:
            raise LogError(f"log {self.path} is already closed")
        ns = to_ns(time_s)
        self._writer.add_message(channel_id=channel_id, log_time=ns, data=data, publish_time=ns)
        self.message_count += 1
        if self._live is not None:
            try:
                self._live.write(self._channel_info[channel_id][0], ns, data, latch)
            except Exception as exc:
                self._live_failed(exc)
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
        # latched per child frame: a late live subscriber still gets the one-off lidar mount
        self._add(self._proto_channel("/tf", msg), time_s, msg.SerializeToString(), latch=child)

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
        self._log_poses("/plan", time_s, np.asarray(poses_xy_yaw, float), z_m)

    def log_route(self, time_s: float, points_xy: np.ndarray, z_m: float = 0.0) -> None:
        """``/route`` foxglove.PosesInFrame of the (K, 2) polyline the controller follows, each
        point heading along the segment that leaves it (the last along the one before)."""
        p = np.asarray(points_xy, float)
        d = np.diff(p, axis=0)
        yaw = np.arctan2(d[:, 1], d[:, 0]) if d.size else np.zeros(0)
        yaw = np.concatenate([yaw, yaw[-1:]]) if yaw.size else np.zeros(len(p))
        self._log_poses(ROUTE_TOPIC, time_s, np.column_stack([p, yaw]), z_m)

    def _log_poses(self, topic: str, time_s: float, poses_xy_yaw: np.ndarray,
                   z_m: float) -> None:
        poses = [_pose((x, y, z_m), yaw_to_quat(yaw)) for x, y, yaw in poses_xy_yaw]
        msg = PosesInFrame(timestamp=_stamp(time_s), frame_id=WORLD_FRAME, poses=poses)
        self._add(self._proto_channel(topic, msg), time_s, msg.SerializeToString())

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
        self._add(self._proto_channel(SCENE_TOPIC, msg), time_s, msg.SerializeToString(),
                  latch="world")

    def log_car(self, robot: Any, time_s: float = 0.0) -> None:
        """``/scene``: the car's body, four wheels and lidar as entities attached to
        ``base_link`` (:func:`testbed.logs.entities.car_entities`: boxes and cylinders of the
        ``RobotConfig``'s dimensions); call once, they follow the ``/tf`` transforms."""
        msg = SceneUpdate(entities=car_entities(robot, to_ns(time_s)))
        self._add(self._proto_channel(SCENE_TOPIC, msg), time_s, msg.SerializeToString(),
                  latch="car")

    def log_impact_marker(self, time_s: float, record: Mapping[str, Any]) -> bool:
        """``/impacts/markers``: the marker of one ``/impacts`` record (a sphere at its
        ``contact_xyz_m`` coloured by measured / predicted energy, and a text of both in
        Joules; :func:`testbed.logs.entities.impact_entity`), logged at ``time_s`` (when the
        impact is reported, as its ``/impacts`` message) and stamped with the impact's own
        ``time_s``. Returns False (nothing logged) for a record without a contact point."""
        index = self._impact_markers
        entity = impact_entity(record, index, to_ns(float(record.get("time_s", time_s))))
        if entity is None:
            return False
        self._impact_markers += 1
        msg = SceneUpdate(entities=[entity])
        self._add(self._proto_channel(IMPACT_MARKERS_TOPIC, msg), time_s,
                  msg.SerializeToString(), latch=entity.id)
        return True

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
            if self._live is not None:
                live, self._live = self._live, None
                live.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
