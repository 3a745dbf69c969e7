"""The loop's perception: which scan's map the planner gets (latency), and the worker process
making the same maps as the loop's own process would."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from testbed.errors import ConfigError, LogError
from testbed.logs.writer import McapLogger
from testbed.loop.perception import InlinePerception, MapLatency, PerceptionSpec
from testbed.loop.worker import LoopWorker
from testbed.mapping import MapperConfig
from testbed.robot.config import load_robot
from testbed.world import load_scenario

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


@pytest.mark.parametrize(("latency", "expected"), [
    (0, {0: 0, 200: 200, 400: 400, 600: 600}),
    (1, {0: 0, 200: 0, 400: 200, 600: 400}),
    (2, {0: 0, 200: 0, 400: 0, 600: 200}),
])
def test_the_planner_gets_the_map_of_the_scan_latency_periods_old(latency, expected) -> None:
    lat = MapLatency(latency, steps_per_scan=200)
    for step in (0, 200, 400, 600):
        lat.taken(step)
        assert lat.scan_for(step) == expected[step]


def test_a_faster_lidar_gives_the_newest_scan_old_enough() -> None:
    lat = MapLatency(1, steps_per_scan=100)  # lidar at 20 Hz, planner at 10 Hz
    chosen = {}
    for step in range(0, 801, 100):
        lat.taken(step)
        if step % 200 == 0:
            chosen[step] = lat.scan_for(step)
    assert chosen == {0: 0, 200: 100, 400: 300, 600: 500, 800: 700}


def test_latency_must_not_be_negative_and_needs_a_scan() -> None:
    with pytest.raises(ConfigError, match="map_latency_scans"):
        MapLatency(-1, 200)
    with pytest.raises(ConfigError, match="no scan"):
        MapLatency(1, 200).scan_for(0)


def _spec() -> PerceptionSpec:
    scenario = load_scenario(WORLDS / "speed_bump.toml")
    robot = load_robot(scenario.robot_path)
    run = scenario.run
    return PerceptionSpec(
        world=scenario.world, cast_rays=True, lidar_pattern=run.lidar_pattern,
        range_noise_std_m=run.range_noise_std_m, dropout_prob=run.dropout_prob,
        rng=np.random.default_rng(5),
        mapper=MapperConfig.for_robot(robot), map_center_xy=(0.0, -1.5),
        prior_center_xy=(0.0, -1.5), prior_radius_m=4.0, prior_elevation_m=0.0,
        dt_s=5e-4, steps_per_grid_log=1000,
    )


#: three lidar poses along lane 0 (1 m above the road, looking along +x)
POSES = [((x, -1.5, 1.0), (0.0, 0.0, 0.0, 1.0), (x - 0.3, -1.5)) for x in (0.0, 1.0, 2.0)]


def test_the_worker_makes_the_maps_the_loop_would_make_itself(tmp_path) -> None:
    spec = _spec()  # each with its own generator from the same seed (the noise draws)
    with McapLogger(tmp_path / "inline.mcap") as log:
        inline = InlinePerception(spec, log, MapLatency(1, 200))
        for k, (pos, quat, xy) in enumerate(POSES):
            inline.submit(200 * k, pos, quat, xy)
        inline_maps = [inline.map_for(200 * k) for k in (1, 2)]
    worker = LoopWorker(tmp_path / "worker.mcap")
    try:
        worker.start_perception(_spec(), MapLatency(1, 200))
        worker_maps = []
        for k, (pos, quat, xy) in enumerate(POSES):
            worker.submit(200 * k, pos, quat, xy)
            if k:
                worker_maps.append(worker.map_for(200 * k))
    finally:
        worker.close()
    world = spec.world
    for (a, forbidden_a), (b, forbidden_b) in zip(inline_maps, worker_maps, strict=True):
        # the forbidden cells come with the map, those of its window
        np.testing.assert_array_equal(forbidden_a, forbidden_b)
        np.testing.assert_array_equal(forbidden_b, world.forbidden_mask(*b.cell_centers()))
        assert forbidden_b.any() and not forbidden_b.all()
        assert a.scan_count == b.scan_count
        assert a.origin_xy == b.origin_xy
        for name in ("lambda_", "height_diff_m", "elevation_m", "safe_count", "hazard_count",
                     "known"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            assert not getattr(b, name).flags.writeable  # read-only after the pipe too
    assert [m.scan_count for m, _ in worker_maps] == [1, 2]  # one scan behind
    assert worker_maps[1][0].known.sum() > worker_maps[0][0].known.sum()  # the maps do grow


def test_a_perception_failure_in_the_worker_is_a_log_error_for_the_loop(tmp_path) -> None:
    worker = LoopWorker(tmp_path / "fail.mcap")
    try:
        worker.start_perception(_spec(), MapLatency(0, 200))
        worker.submit(0, (np.nan, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0))
        with pytest.raises(LogError, match="perceive"):
            worker.map_for(0)
    finally:
        with pytest.raises(LogError):
            worker.close()


def test_a_map_slot_gives_its_map_back_and_refuses_another_steps() -> None:
    from testbed.loop.worker import MapSlots
    from testbed.mapping import MapSnapshot

    rng = np.random.default_rng(1)
    slots = MapSlots.create((30, 40), 2, 0.1)
    try:
        snap = MapSnapshot.synthetic(rng.uniform(0, 5, (30, 40)), rng.uniform(0, 0.1, (30, 40)),
                                     origin_xy=(-1.5, 2.0), known=rng.random((30, 40)) > 0.3)
        forbidden = rng.random((30, 40)) > 0.8
        slots.write(1, 200, snap, forbidden)
        back, back_forbidden = slots.read(1, 200)
        assert back.origin_xy == snap.origin_xy and back.resolution_m == 0.1
        for name in ("lambda_", "height_diff_m", "elevation_m", "safe_count", "hazard_count",
                     "known"):
            np.testing.assert_array_equal(getattr(back, name), getattr(snap, name))
        np.testing.assert_array_equal(back_forbidden, forbidden)
        slots.write(1, 400, snap, forbidden)  # the slot reused by a later scan
        with pytest.raises(LogError, match="holds step 400"):
            slots.read(1, 200)
    finally:
        slots.close(unlink=True)
    assert not Path(slots.path).exists()


def test_map_slots_without_room_are_a_log_error_and_leave_no_file(monkeypatch, tmp_path) -> None:
    import errno
    import os
    from types import SimpleNamespace

    from testbed.loop import worker

    def full(fd: int, offset: int, length: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(worker.os, "posix_fallocate", full)
    monkeypatch.setattr(worker.tempfile, "tempdir", str(tmp_path))
    no_room = SimpleNamespace(total=0, used=0, free=0)
    monkeypatch.setattr(worker.shutil, "disk_usage", lambda path: no_room)  # no /dev/shm room
    with pytest.raises(LogError, match="cannot allocate"):
        worker.MapSlots.create((200, 200), 4, 0.1)
    assert list(tmp_path.iterdir()) == []
