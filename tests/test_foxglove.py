"""Foxglove: the shipped layout (file == function == the log's metadata, names only logged topics
and fields), the car and the impact markers in the log's scene, the /control and /impacts
schemas against what a run logs, and the live WebSocket view."""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap.reader import make_reader

from testbed.logs.entities import WHEEL_AXIS_QUAT, energy_color
from testbed.logs.layout import (
    LAYOUT_FILE,
    foxglove_layout,
    layout_json,
    layout_paths,
    layout_topics,
)
from testbed.logs.reader import read_log
from testbed.logs.schemas import JSON_TOPICS
from testbed.logs.summary import format_summary, summarize
from testbed.logs.topics import BASE_FRAME, LAYOUT_METADATA_NAME, WORLD_FRAME
from testbed.logs.writer import McapLogger, SceneMesh
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop
from testbed.robot.config import load_robot
from testbed.robot.urdf import WHEEL_NAMES

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


@pytest.fixture(scope="module")
def bump_run(tmp_path_factory):
    """9 s over the default speed bump at 3 J (both axles hit it at ~6.5 s and ~8.6 s), inline,
    with point clouds: every topic the layout shows is in this log."""
    out = tmp_path_factory.mktemp("fx") / "bump.mcap"
    options = RunOptions(scenario_path=WORLDS / "speed_bump.toml", out_path=out,
                         risk_threshold_j=3.0, seed=0, duration_s=9.0, worker="inline")
    run = ClosedLoop(options)
    result = run.run()
    return run, result, read_log(out), out


# -- layout -----------------------------------------------------------------------------------
def test_layout_file_is_the_functions_output() -> None:
    text = LAYOUT_FILE.read_text(encoding="utf-8")
    assert json.loads(text) == foxglove_layout()
    assert text == layout_json()  # regenerate with: python -m testbed.logs.layout


def test_layout_panels_and_tree() -> None:
    layout = foxglove_layout()
    panels = layout["configById"]
    kinds = sorted(pid.split("!")[0] for pid in panels)
    assert kinds == ["3D", "Plot", "Plot", "Plot", "RawMessages"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
    paths = set(layout_paths(layout))
    assert {"/vehicle/state.speed_mps", "/control.speed_cmd_mps", "/control.predicted_risk_j",
            "/control.risk_threshold_j"} <= paths
    assert {f"/wheels/contact.wheels.{w}.energy_j" for w in WHEEL_NAMES} <= paths
    three_d = panels["3D!testbed"]
    assert three_d["followTf"] == BASE_FRAME
    assert {"/scene", "/lidar/points", "/map/lambda", "/plan", "/impacts/markers"} <= set(
        three_d["topics"])
    assert panels["RawMessages!impacts"]["topicPath"] == "/impacts"


def _resolve(data, dotted: str):
    for key in dotted.split("."):
        if not isinstance(data, dict) or key not in data:
            return None
        data = data[key]
    return data


def test_layout_names_only_what_the_log_has(bump_run) -> None:
    _, _, log, _ = bump_run
    layout = foxglove_layout()
    assert layout_topics(layout) <= set(log.counts)
    # every plotted path is a number in the log's messages (not a typo the app shows as empty)
    for path in layout_paths(layout):
        topic, field = path.split(".", 1)
        values = [_resolve(m.data, field) for m in log.topic(topic)]
        assert any(isinstance(v, float | int) for v in values), path


def test_layout_is_embedded_in_the_log(bump_run) -> None:
    _, _, log, out = bump_run
    assert log.metadata[LAYOUT_METADATA_NAME].keys() == {"layout"}
    assert json.loads(log.metadata[LAYOUT_METADATA_NAME]["layout"]) == foxglove_layout()
    with open(out, "rb") as fh:  # the indexed reader (summary section) sees it too
        names = [m.name for m in make_reader(fh).iter_metadata()]
    assert names.count(LAYOUT_METADATA_NAME) == 1 and {"run", "result"} <= set(names)


# -- the car ----------------------------------------------------------------------------------
def _car_entities(log) -> dict:
    return {e.id: e for m in log.topic("/scene") for e in m.data.entities
            if e.id.startswith("car/")}


def _check_car(entities: dict, robot) -> None:
    assert set(entities) == {"car/body", "car/lidar", *(f"car/{w}" for w in WHEEL_NAMES)}
    for e in entities.values():
        assert e.frame_id == BASE_FRAME and e.frame_locked
    body = entities["car/body"].cubes[0]
    assert (body.size.x, body.size.y, body.size.z) == pytest.approx(
        (robot.chassis_length_m, robot.chassis_width_m, robot.chassis_height_m))
    # the box's bottom is chassis_clearance_m above the ground (base_link is R above it)
    assert body.pose.position.z - body.size.z / 2 == pytest.approx(
        robot.chassis_clearance_m - robot.wheel_radius_m)
    assert body.pose.position.x == pytest.approx(robot.wheelbase_m / 2)
    centres = {}
    for w in WHEEL_NAMES:
        (cyl,) = entities[f"car/{w}"].cylinders
        assert cyl.size.x / 2 == pytest.approx(robot.wheel_radius_m)
        assert cyl.size.y / 2 == pytest.approx(robot.wheel_radius_m)
        assert cyl.size.z == pytest.approx(robot.wheel_width_m)
        q = cyl.pose.orientation
        assert (q.x, q.y, q.z, q.w) == pytest.approx(WHEEL_AXIS_QUAT)  # axis along y
        centres[w] = (cyl.pose.position.x, cyl.pose.position.y, cyl.pose.position.z)
    L, T = robot.wheelbase_m, robot.track_m
    expected = {"front_left_wheel": (L, T / 2, 0.0), "front_right_wheel": (L, -T / 2, 0.0),
                "rear_left_wheel": (0.0, T / 2, 0.0), "rear_right_wheel": (0.0, -T / 2, 0.0)}
    for w, xyz in expected.items():
        assert centres[w] == pytest.approx(xyz), w


def test_car_is_drawn_in_the_runs_scene(bump_run) -> None:
    run, _, log, _ = bump_run
    _check_car(_car_entities(log), run.robot)
    # the world meshes are still there, in their own message
    world = [e for m in log.topic("/scene") for e in m.data.entities if e.frame_id == WORLD_FRAME]
    assert {e.id for e in world} >= {"speed_bump"}


def test_car_entities_follow_the_robot_config(tmp_path) -> None:
    import dataclasses

    robot = dataclasses.replace(load_robot(), wheel_radius_m=0.3, track_m=0.8, wheelbase_m=1.1,
                                wheel_width_m=0.12)
    with McapLogger(tmp_path / "car.mcap") as log:
        log.log_car(robot, 0.0)
    _check_car(_car_entities(read_log(tmp_path / "car.mcap")), robot)


# -- impacts ----------------------------------------------------------------------------------
def test_one_marker_per_impact_at_its_contact_point(bump_run) -> None:
    _, result, log, _ = bump_run
    impacts = log.topic("/impacts")
    markers = log.topic("/impacts/markers")
    assert len(impacts) >= 2  # the front axle at least
    assert len(markers) == len(impacts) == len(result.impacts)
    assert log.schemas["/impacts/markers"] == "foxglove.SceneUpdate"
    ids = set()
    for imp, mk in zip(impacts, markers, strict=True):
        assert mk.time_s == imp.time_s  # logged together, when the impact is reported
        (entity,) = mk.data.entities
        ids.add(entity.id)
        assert entity.frame_id == WORLD_FRAME
        stamp = entity.timestamp.seconds + entity.timestamp.nanos * 1e-9
        assert stamp == pytest.approx(imp.data["time_s"], abs=1e-9)  # the first contact
        xyz = imp.data["contact_xyz_m"]
        assert len(xyz) == 3
        (sphere,) = entity.spheres
        p = sphere.pose.position
        assert (p.x, p.y, p.z) == pytest.approx(xyz, abs=1e-9)
        c = sphere.color
        assert (c.r, c.g, c.b, c.a) == pytest.approx(
            energy_color(imp.data["measured_j"], imp.data["predicted_j"]), abs=1e-6)
        (text,) = entity.texts
        assert f"{imp.data['measured_j']:.2f} J" in text.text
        assert f"{imp.data['predicted_j']:.2f} J" in text.text
    assert len(ids) == len(markers)  # each impact its own entity: none replaces another
    # the contact point is on the bump: inside its footprint, at most its height up
    bump = next(e for m in log.topic("/scene") for e in m.data.entities if e.id == "speed_bump")
    pts = np.array([(q.x, q.y, q.z) for tri in bump.triangles for q in tri.points])
    for imp in impacts:
        x, y, z = imp.data["contact_xyz_m"]
        assert pts[:, 0].min() - 1e-3 <= x <= pts[:, 0].max() + 1e-3
        assert pts[:, 1].min() - 1e-3 <= y <= pts[:, 1].max() + 1e-3
        assert -0.01 <= z <= imp.data["height_m"] + 0.01


def test_energy_colour_scale() -> None:
    assert energy_color(0.0, 2.0)[:3] == pytest.approx((0.1, 0.8, 0.2))  # green
    assert energy_color(1.0, 2.0)[:3] == pytest.approx((1.0, 0.85, 0.0))  # yellow at half
    assert energy_color(2.0, 2.0)[:3] == pytest.approx((1.0, 0.1, 0.1))  # red at the prediction
    assert energy_color(5.0, 2.0) == energy_color(2.0, 2.0)
    assert energy_color(1.0, 0.0)[:3] == pytest.approx((0.6, 0.6, 0.6))  # no prediction


# -- schemas of what a run logs ---------------------------------------------------------------
_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "object": (dict,),
          "array": (list,), "null": (type(None),), "boolean": (bool,)}


def _errors(value, schema: dict, where: str = "") -> list[str]:
    """The subset of JSON Schema the testbed's schemas use."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = any(isinstance(value, _TYPES[t]) and not (t in ("number", "integer")
                                                       and isinstance(value, bool))
                 for t in types)
        if not ok:
            return [f"{where}: {value!r} is not {types}"]
    out = []
    if "enum" in schema and value not in schema["enum"]:
        out.append(f"{where}: {value!r} not in {schema['enum']}")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        out += [f"{where}: missing {k}" for k in schema.get("required", []) if k not in value]
        for k, v in value.items():
            sub = props.get(k, schema.get("additionalProperties"))
            if sub is None and props:
                out.append(f"{where}: {k} is not in the schema")
            elif isinstance(sub, dict):
                out += _errors(v, sub, f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf):
            out.append(f"{where}: {len(value)} items")
        for i, v in enumerate(value):
            out += _errors(v, schema["items"], f"{where}[{i}]")
    return out


def test_every_json_message_matches_its_schema(bump_run) -> None:
    _, _, log, _ = bump_run
    assert {"/control", "/impacts", "/vehicle/state", "/wheels/contact"} <= set(log.counts)
    for topic, schema in JSON_TOPICS.items():
        for m in log.topic(topic):
            assert _errors(m.data, schema, topic) == []
    control = JSON_TOPICS["/control"]
    # the schema lists exactly what the runner logs, nothing more
    assert set(control["properties"]) == set(log.topic("/control")[0].data)
    assert control["properties"]["predicted_risk_j"]["type"] == ["number", "null"]


def test_inspect_reads_the_new_control_fields(bump_run) -> None:
    _, _, log, _ = bump_run
    s = summarize(log)
    verdicts = [m.data["shield"] for m in log.topic("/control")]
    assert s["shield"] == {v: verdicts.count(v) for v in set(verdicts)}
    assert sum(s["shield"].values()) == log.counts["/control"]
    text = format_summary(s)
    assert "shield:" in text and "impacts:" in text


def test_summary_counts_fallbacks_by_name(tmp_path) -> None:
    path = tmp_path / "c.mcap"
    with McapLogger(path) as log:
        for k, (verdict, fallback) in enumerate([("passed", None), ("fallback", "stop: risk"),
                                                 ("fallback", "stop: fault: x"),
                                                 ("fallback", "last_plan: risk 3.2 J")]):
            log.log_json("/control", 0.1 * k, {"time_s": 0.1 * k, "speed_cmd_mps": 0.0,
                         "steer_cmd_rad": 0.0, "solve_ms": 1.0, "shield_ms": 0.1,
                         "shield": verdict, "fallback": fallback, "predicted_risk_j": None,
                         "risk_threshold_j": 3.0})
    s = summarize(path)
    assert s["fallbacks"] == {"stop": 2, "last_plan": 1}
    assert s["shield"] == {"passed": 1, "fallback": 3}
    assert s["max_predicted_risk_j"] is None


# -- live -------------------------------------------------------------------------------------
def _log_one_of_each(log: McapLogger, t: float, robot, once: bool) -> None:
    """One message on every topic a run logs (the scene only with ``once``)."""
    if once:
        tri = SceneMesh("box", "wall", np.eye(3), np.array([[0, 1, 2]]))
        log.log_scene(t, [tri])
        log.log_car(robot, t)
        log.log_transform(t, BASE_FRAME, "lidar", (0.45, 0, 0.75), (0, 0, 0, 1))
    log.log_transform(t, WORLD_FRAME, BASE_FRAME, (t, 0, 0), (0, 0, 0, 1))
    log.log_point_cloud(t, np.arange(30, dtype=float).reshape(10, 3))
    log.log_grid("/map/lambda", t, (-1.0, 2.0), 0.1, np.ones((3, 4)), "lambda")
    log.log_grid("/map/elevation", t, (-1.0, 2.0), 0.1, np.zeros((3, 4)), "elevation")
    log.log_plan(t, np.array([[0, 0, 0], [1, 0, 0.5]]))
    log.log_route(t, np.array([[0.0, 0.0], [5.0, 0.0], [8.0, 2.0]]))
    log.log_json("/vehicle/state", t, {"time_s": t, "x_m": t, "y_m": 0.0, "z_m": 0.0,
                 "yaw_rad": 0.0, "roll_rad": 0.0, "pitch_rad": 0.0, "speed_mps": 1.0,
                 "steer_rad": 0.0})
    log.log_json("/control", t, {"time_s": t, "speed_cmd_mps": 1.0, "steer_cmd_rad": 0.0,
                 "solve_ms": 1.0, "shield_ms": 0.1, "shield": "passed",
                 "predicted_risk_j": 0.5, "risk_threshold_j": 3.0})
    log.log_json("/wheels/contact", t, {"time_s": t, "interval_s": 0.005, "wheels": {
        w: {"normal_force_n": 120.0, "compression_m": 1e-3, "energy_j": 0.05, "touching": ""}
        for w in WHEEL_NAMES}})
    record = {"time_s": t, "wheel": "front_left_wheel", "obstacle": "box", "speed_mps": 1.0,
              "height_m": 0.06, "psi_rad": 1.0, "peak_compression_m": 0.01,
              "predicted_j": 2.0, "measured_j": 0.5, "contact_xyz_m": [t, 0.3, 0.02]}
    log.log_json("/impacts", t, record)
    log.log_impact_marker(t, record)
    log.log_json("/run/events", t, {"time_s": t, "kind": "note", "message": "live test"})


def test_live_view_serves_every_topic(tmp_path) -> None:
    pytest.importorskip("foxglove", reason="live view needs foxglove-sdk (extra 'live')")
    ws_client = pytest.importorskip("websockets.sync.client",
                                    reason="the test's WebSocket client: pip install websockets")
    from testbed.logs.live import LiveAddress, LiveServer

    robot = load_robot()
    path = tmp_path / "live.mcap"
    log = McapLogger(path, live=LiveAddress("127.0.0.1", 0))  # 0: a free port
    try:
        server = log.live
        assert isinstance(server, LiveServer) and server.port > 0
        topics = {"/tf", "/lidar/points", "/map/lambda", "/map/elevation", "/plan", "/route",
                  "/scene", "/impacts/markers", "/vehicle/state", "/control",
                  "/wheels/contact", "/impacts", "/run/events"}
        received: dict[str, list[tuple[int, bytes]]] = {}
        # foxglove-sdk 0.30's server speaks "foxglove.sdk.v1" (it refuses the older
        # "foxglove.websocket.v1" with HTTP 400)
        with ws_client.connect(server.url, subprotocols=["foxglove.sdk.v1"],
                               open_timeout=5, close_timeout=2, max_size=None) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[int, dict] = {}
            deadline = time.monotonic() + 10.0
            # every topic is advertised at once, before its first message is written
            while {c["topic"] for c in channels.values()} != topics:
                assert time.monotonic() < deadline, "no advertise of every channel"
                msg = ws.recv(timeout=5)
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op["op"] == "advertise":
                        channels.update({c["id"]: c for c in op["channels"]})
            assert log.message_count == 0
            # written before the client subscribes: only the latched ones can still arrive
            _log_one_of_each(log, 0.0, robot, once=True)
            assert set(log.channels) == topics
            # the same encodings and schema names as the file
            for c in channels.values():
                encoding, schema_name, schema_encoding = log.channels[c["topic"]]
                assert (c["encoding"], c["schemaName"]) == (encoding, schema_name)
                assert c.get("schemaEncoding", schema_encoding) == schema_encoding
            subs = {i: c["topic"] for i, c in enumerate(channels.values())}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": cid} for i, cid in enumerate(channels)]}))
            t = 0.0
            deadline = time.monotonic() + 10.0
            while set(received) != topics:
                assert time.monotonic() < deadline, f"missing {topics - set(received)}"
                t += 0.05
                _log_one_of_each(log, t, robot, once=False)  # /scene only by the latch
                end = time.monotonic() + 0.05
                while time.monotonic() < end:
                    try:
                        msg = ws.recv(timeout=0.05)
                    except TimeoutError:
                        break
                    if isinstance(msg, bytes) and msg[0] == 0x01:  # message data
                        sub, ns = struct.unpack_from("<IQ", msg, 1)
                        received.setdefault(subs[sub], []).append((ns, msg[13:]))
        # what came is byte for byte what the file has, at the file's log times
        file_msgs = {}
        log.close()
        for record in read_log(path).messages.values():
            for m in record:
                file_msgs.setdefault(m.topic, set()).add(round(m.time_s * 1e9))
        for topic, msgs in received.items():
            assert {ns for ns, _ in msgs} <= file_msgs[topic], topic
        scene = received["/scene"]
        assert {ns for ns, _ in scene} == {0}  # re-sent from the latch: world + car
        assert len(scene) >= 2
        tf = [FrameTransform.FromString(data) for _, data in received["/tf"]]
        assert "lidar" in {f.child_frame_id for f in tf}  # the one-off mount, latched
        state = json.loads(received["/vehicle/state"][-1][1])
        assert state["speed_mps"] == 1.0
    finally:
        log.close()
    assert log.live is None  # closed with the log


def test_live_server_port_in_use_is_a_log_error(tmp_path) -> None:
    pytest.importorskip("foxglove", reason="live view needs foxglove-sdk (extra 'live')")
    import socket

    from testbed.errors import LogError
    from testbed.logs.live import LiveAddress, parse_live_address

    assert parse_live_address("9000") == LiveAddress("127.0.0.1", 9000)
    assert parse_live_address("0.0.0.0:9001") == LiveAddress("0.0.0.0", 9001)
    with pytest.raises(LogError, match="port"):
        parse_live_address("127.0.0.1:http")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(LogError, match="cannot start the live Foxglove server"):
            McapLogger(tmp_path / "busy.mcap", live=LiveAddress("127.0.0.1", port))
    log = read_log(tmp_path / "busy.mcap")  # the file was still finished
    assert log.finished


def test_car_geometry_is_the_urdfs() -> None:
    import xml.etree.ElementTree as ET

    from testbed.logs.entities import car_geometry
    from testbed.robot.urdf import car_urdf

    robot = load_robot()
    root = ET.fromstring(car_urdf(robot))
    parts = car_geometry(robot)

    def vec(text: str) -> tuple[float, ...]:
        return tuple(float(v) for v in text.split())

    base_visual = root.find("link[@name='base_link']/visual")
    assert parts["body"]["xyz"] == pytest.approx(vec(base_visual.find("origin").get("xyz")))
    assert parts["body"]["size"] == pytest.approx(vec(base_visual.find("geometry/box").get("size")))
    joints = {j.find("child").get("link"): j for j in root.iter("joint")}

    def in_base(link: str) -> np.ndarray:  # the link frame's origin in base_link (no rotation)
        xyz = np.zeros(3)
        while link != "base_link":
            joint = joints[link]
            xyz += vec(joint.find("origin").get("xyz"))
            link = joint.find("parent").get("link")
        return xyz

    for w in WHEEL_NAMES:
        cyl = root.find(f"link[@name='{w}']/visual/geometry/cylinder")
        r, length = float(cyl.get("radius")), float(cyl.get("length"))
        assert parts[w]["size"] == pytest.approx((2 * r, 2 * r, length))
        assert parts[w]["xyz"] == pytest.approx(tuple(in_base(w)))
