"""MCAP logs: schemas, decoding, survival of a hard kill, error reporting."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from testbed.errors import LogError
from testbed.logs.reader import read_log
from testbed.logs.writer import McapLogger, SceneMesh, to_ns


def _write_sample(path) -> None:
    with McapLogger(path) as log:
        log.add_metadata("config", {"seed": 7, "scenario": {"name": "x"}})
        log.log_scene(0.0, [SceneMesh("box", "wall", np.eye(3), np.array([[0, 1, 2]]))])
        for k in range(10):
            t = k * 0.02
            log.log_transform(t, "world", "base_link", (k, 0, 0), (0, 0, 0, 1))
            log.log_json("/vehicle/state", t, {"time_s": t, "x_m": float(k), "y_m": 0.0,
                         "z_m": 0.0, "yaw_rad": 0.0, "roll_rad": 0.0, "pitch_rad": 0.0,
                         "speed_mps": 1.0, "steer_rad": float("nan")})
        log.log_point_cloud(0.1, np.arange(30, dtype=float).reshape(10, 3))
        grid = np.arange(12, dtype=float).reshape(3, 4)
        log.log_grid("/map/lambda", 0.1, (-1.0, 2.0), 0.1, grid, "lambda")
        log.log_plan(0.1, np.array([[0, 0, 0], [1, 0, 0.5]]))


def test_roundtrip_decodes_every_channel(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    _write_sample(path)
    log = read_log(path)
    assert log.finished and log.error is None
    assert log.counts == {"/lidar/points": 1, "/map/lambda": 1, "/plan": 1, "/scene": 1,
                          "/tf": 10, "/vehicle/state": 10}
    assert log.schemas["/tf"] == "foxglove.FrameTransform"
    assert log.schemas["/map/lambda"] == "foxglove.Grid"
    states = log.topic("/vehicle/state")
    assert [m.data["x_m"] for m in states] == list(range(10))
    assert states[3].time_s == pytest.approx(0.06, abs=1e-12)
    assert states[0].data["steer_rad"] is None  # NaN is not valid JSON: logged as null
    grid_msg = log.topic("/map/lambda")[0].data
    values = np.frombuffer(grid_msg.data, dtype=np.float32).reshape(-1, grid_msg.column_count)
    np.testing.assert_array_equal(values, np.arange(12).reshape(3, 4))  # row-major, rows = y
    assert (grid_msg.pose.position.x, grid_msg.pose.position.y) == (-1.0, 2.0)
    assert log.metadata_json("config") == {"seed": 7, "scenario": {"name": "x"}}


def test_times_are_nanoseconds_of_simulation_time() -> None:
    assert to_ns(1.5) == 1_500_000_000
    with pytest.raises(LogError):
        to_ns(float("nan"))


def test_hard_kill_keeps_completed_chunks(tmp_path) -> None:
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import time
        from testbed.logs.writer import McapLogger
        log = McapLogger({str(path)!r}, flush_interval_s=0.05)
        t = 0.0
        while True:
            log.log_json("/run/events", t, {{"time_s": t, "kind": "tick", "message": "x"}})
            t += 0.01
            if t > 1.0:
                print("ready", flush=True)
            time.sleep(0.0005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    log = read_log(path)
    assert not log.finished
    ticks = log.topic("/run/events")
    assert len(ticks) >= 100  # everything up to t = 1 s had been flushed
    times = [m.time_s for m in ticks]
    assert times == sorted(times)


def test_not_mcap_and_missing_files_raise_log_error(tmp_path) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_text("hello")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_log(bogus)
    with pytest.raises(LogError, match="not found"):
        read_log(tmp_path / "missing.mcap")


def test_unwritable_path_raises_log_error(tmp_path) -> None:
    with pytest.raises(LogError, match="cannot write"):
        McapLogger(tmp_path / "no" / "such" / "dir" / "a.mcap")


def test_a_route_is_logged_as_poses_heading_along_its_segments(tmp_path) -> None:
    path = tmp_path / "route.mcap"
    with McapLogger(path) as log:
        log.log_route(0.5, np.array([[0.0, 0.0], [5.0, 0.0], [8.0, 2.0]]))
    (msg,) = read_log(path).topic("/route")
    poses = msg.data.poses
    assert [(p.position.x, p.position.y) for p in poses] == [(0.0, 0.0), (5.0, 0.0), (8.0, 2.0)]
    # yaw from the quaternion about z: 0 on the first segment, atan2(2, 3) on the second (and
    # the last point keeps the segment before it)
    yaws = [2.0 * np.arctan2(p.orientation.z, p.orientation.w) for p in poses]
    np.testing.assert_allclose(yaws, [0.0, np.arctan2(2.0, 3.0), np.arctan2(2.0, 3.0)],
                               atol=1e-12)
