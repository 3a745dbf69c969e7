"""The mapper on the paper's scene (worlds/speed_bump.toml) after the car has driven it.

The car drives the reference path (lane 0, y = -1.5 m, over the speed bump) in the PyBullet
simulation at its 2 kHz step: 1.5 m/s commanded, steered by a pure-pursuit tracker on the
reference line (2 m look-ahead, 10 Hz) until the rear axle reaches the goal. The VLP-16 lidar
scans at the scenario's lidar period from the URDF lidar link's pose, through the Embree backend
(static world), with the scenario's seed and range noise (1 cm) and, along the same drive, a
second lidar with 2 cm; each feeds its own default 200 x 200 mapper wired as in the closed loop
(start-area prior ``seed_flat_ground``, ``update`` with the rear axle as window centre).
Snapshots are taken every 2 m travelled and at the end; the evaluated map holds every cell as in
the last snapshot whose window contained it (the map "after the car has driven the path"),
against ground truth:

- truth elevation of each cell = the highest surface in it (downward rays on the world meshes,
  3 x 3 samples over the cell, 1 mm inside its border), truth H with the mapper's definition;
- road-surface cells: on the road (between the curb faces) with no object within 1 mm of the cell;
- hazard cells of an object: cells whose centre lies on the object's footprint and whose truth
  H >= H_safe, restricted to observed (``known``) cells. Every criterion is strict (lambda > 0
  in the hazard cell itself); the rates within one cell are printed too.

No curb or building face of the world lies on a cell border of the map lattice (anchored at the
world origin, 0.1 m cells; see worlds/speed_bump.toml): a face exactly on a border puts its noisy
points on both sides, and the mapper then flags the cell across the border as often as the true
one (measured before the faces were moved: 80 % strict, 97-99 % within one cell).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("embreex")

from testbed.loop.runner import START_CLEAR_RADIUS_M
from testbed.mapping import LambdaFieldMapper, MapperConfig
from testbed.robot import load_robot
from testbed.sensors import EmbreeRayBackend, LidarSensor, load_pattern
from testbed.sim import Simulation
from testbed.world import WORLDS_DIR, build_static_objects, load_scenario, obstacle_at

RES = 0.1
SPEED_MPS = 1.5
LOOKAHEAD_M = 2.0
SNAPSHOT_EVERY_M = 2.0
NOISES = {"noise_scenario": None, "noise_2cm": 0.02}  # None: the scenario's


def _dilate(mask: np.ndarray) -> np.ndarray:
    p = np.pad(mask, 1)
    out = np.zeros_like(mask)
    ny, nx = mask.shape
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            out |= p[dy : dy + ny, dx : dx + nx]
    return out


def _upper_h(elev: np.ndarray) -> np.ndarray:
    e = np.pad(elev, 1, constant_values=np.nan)
    ny, nx = elev.shape
    h = np.full(elev.shape, np.nan)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if (dy, dx) != (1, 1):
                h = np.fmax(h, elev - e[dy : dy + ny, dx : dx + nx])
    return np.maximum(h, 0.0)


def pure_pursuit_steer(pose: tuple[float, float, float], line_y_m: float, wheelbase_m: float,
                       lookahead_m: float) -> float:
    """Bicycle steering angle (rad) towards the point ``lookahead_m`` ahead (in x) on the line
    y = ``line_y_m``, for a rear-axle pose (x_m, y_m, yaw_rad) driving towards +x."""
    _, y, yaw = pose
    dy = line_y_m - y
    alpha = math.atan2(dy, lookahead_m) - yaw
    return math.atan2(2.0 * wheelbase_m * math.sin(alpha), math.hypot(lookahead_m, dy))


@pytest.fixture(scope="module")
def scene() -> dict:
    """The scenario, its static meshes (Embree) and the global ground truth on the map lattice."""
    scenario = load_scenario(WORLDS_DIR / "speed_bump.toml")
    objects = build_static_objects(scenario.world)
    backend = EmbreeRayBackend(objects)
    road = scenario.world.road
    assert road is not None
    y_lo, y_hi = road.center_y_m - road.half_width_m, road.center_y_m + road.half_width_m
    gx = np.arange(-130, 480)
    gy = np.arange(-125, 125)
    cx, cy = np.meshgrid((gx + 0.5) * RES, (gy + 0.5) * RES)
    off = np.array([-RES / 2 + 1e-3, 0.0, RES / 2 - 1e-3])
    tops = []
    names = []
    for dx in off:
        for dy in off:
            o = np.stack([(cx + dx).ravel(), (cy + dy).ravel(), np.full(cx.size, 30.0)], 1)
            hit, dist = backend.cast(o, np.tile([0.0, 0.0, -1.0], (len(o), 1)), 40.0)
            tops.append(np.where(hit, 30.0 - dist, 0.0).reshape(cx.shape))
    for dx in (-RES / 2 - 1e-3, 0.0, RES / 2 + 1e-3):
        for dy in (-RES / 2 - 1e-3, 0.0, RES / 2 + 1e-3):
            names.append(obstacle_at(scenario.world, cx + dx, cy + dy))
    truth_elev = np.max(tops, axis=0)
    centre_name = obstacle_at(scenario.world, cx, cy)
    kinds = {o.name: o.kind for o in objects}
    on_road = (cy >= y_lo) & (cy <= y_hi)  # cell centre between the curb faces
    return {
        "scenario": scenario,
        "backend": backend,
        "gx0": int(gx[0]),
        "gy0": int(gy[0]),
        "truth_elev": truth_elev,
        "truth_h": _upper_h(truth_elev),
        "bare": np.all(np.stack(names) == "", axis=0) & on_road,
        "kind": np.vectorize(lambda n: kinds.get(n, ""))(centre_name),
    }


@pytest.fixture(scope="module")
def drive(scene: dict) -> dict:
    """Drive the reference path once with physics; one lidar + mapper per noise level."""
    scenario = scene["scenario"]
    robot = load_robot(scenario.robot_path)
    run = scenario.run
    pattern = load_pattern(scenario.lidar_pattern_path or run.lidar_pattern)
    config = MapperConfig.for_robot(robot)
    y_ref = float(scenario.reference_path_xy[0][1])
    goal_x = float(scenario.goal_xy[0])
    lidars, mappers = {}, {}
    for name, noise in NOISES.items():
        lidars[name] = LidarSensor(
            pattern, scene["backend"],
            range_noise_std_m=run.range_noise_std_m if noise is None else noise,
            dropout_prob=run.dropout_prob, rng=np.random.default_rng(run.seed))
        mappers[name] = LambdaFieldMapper(config, (scenario.start.x_m, scenario.start.y_m))
    snaps: dict[str, list] = {name: [] for name in NOISES}
    track = []
    with Simulation(scenario, robot) as sim:
        car = sim.car
        steps = sim.steps_per_period(run.lidar_period_s)
        vs = car.state()
        lidar_xy = car.lidar_pose()[0][:2]
        for m in mappers.values():  # as the closed loop does: the lidar's blind start disk
            m.seed_flat_ground((float(lidar_xy[0]), float(lidar_xy[1])), START_CLEAR_RADIUS_M,
                               elevation_m=vs.z_m - robot.wheel_radius_m)
        x_snap = vs.x_m + SNAPSHOT_EVERY_M
        while vs.x_m < goal_x and sim.time_s < run.duration_s:
            pos, quat = car.lidar_pose()
            for name, lidar in lidars.items():
                cloud = lidar.scan(pos, quat, sim.time_s)
                mappers[name].update(cloud.points_world, cloud.origin, robot_xy=(vs.x_m, vs.y_m))
            if vs.x_m >= x_snap:
                x_snap += SNAPSHOT_EVERY_M
                for name, m in mappers.items():
                    snaps[name].append(m.snapshot())
            car.command(SPEED_MPS, pure_pursuit_steer((vs.x_m, vs.y_m, vs.yaw_rad), y_ref,
                                                      robot.wheelbase_m, LOOKAHEAD_M))
            sim.step(steps)
            vs = car.state()
            track.append((sim.time_s, vs.x_m, vs.y_m, vs.z_m, vs.pitch_rad, vs.speed_mps))
        collision = sim.collision()
    for name, m in mappers.items():
        snaps[name].append(m.snapshot())
    return {"snaps": snaps, "config": config, "track": np.array(track), "y_ref": y_ref,
            "goal_x": goal_x, "collision": collision, "duration_s": run.duration_s}


@pytest.fixture(scope="module", params=list(NOISES))
def scene_run(request: pytest.FixtureRequest, scene: dict, drive: dict) -> dict:
    return {**scene, "snaps": drive["snaps"][request.param], "config": drive["config"]}


def _composite(run: dict) -> dict:
    """Each global cell as in the LAST snapshot whose window contained it: the map "after the
    car has driven the path" (the rolling window forgets what it leaves behind)."""
    shape = run["truth_elev"].shape
    out = {
        "lambda_": np.zeros(shape),
        "height_diff_m": np.zeros(shape),
        "elevation_m": np.zeros(shape),
        "known": np.zeros(shape, bool),
    }
    for snap in run["snaps"]:  # in driving order
        ox, oy = (round(v / RES) for v in snap.origin_xy)
        ny, nx = snap.shape
        sl = (
            slice(oy - run["gy0"], oy - run["gy0"] + ny),
            slice(ox - run["gx0"], ox - run["gx0"] + nx),
        )
        for name, arr in out.items():
            arr[sl] = getattr(snap, name)
    return out


def test_scene_faces_lie_off_the_map_lattice(scene: dict) -> None:
    """The curb faces (road edges), the buildings' road-side faces and their x faces more than 1 m
    inside the world (the gap between the right-hand buildings) are >= 2 cm from every cell
    border of the 0.1 m lattice anchored at the world origin (see the module docstring)."""
    world = scene["scenario"].world
    road = world.road
    faces = {"curb_right": road.lane_y_range(0)[0],
             "curb_left": road.lane_y_range(road.lane_count - 1)[1]}
    for b in world.buildings:
        faces[f"{b.name}.y"] = b.y_m - math.copysign(b.size_y_m / 2, b.y_m)  # faces the road
        for end in (b.x_m - b.size_x_m / 2, b.x_m + b.size_x_m / 2):
            if world.x_min_m + 1.0 < end < world.x_max_m - 1.0:
                faces[f"{b.name}.x={end:.3f}"] = end
    assert len(faces) == 7
    for name, v in faces.items():
        off = abs(v / RES - round(v / RES)) * RES
        assert off >= 0.02, (name, v)


def test_scene_drive_follows_the_reference_over_the_bump(drive: dict) -> None:
    """The drive itself: goal reached in time without a collision, the rear axle within 0.15 m
    of the reference line throughout (measured 2 cm), over the bump (rear axle lifted >= 3 cm
    near x = 10.5 m; measured 12.6 cm) without stalling (>= 0.8 m/s there; measured 1.0 m/s), and
    ~1.5 m/s cruise (median speed within 0.1 m/s of the command)."""
    t, x, y, z, _, v = drive["track"].T
    assert x[-1] >= drive["goal_x"] and t[-1] < drive["duration_s"]
    assert drive["collision"] is None
    assert np.abs(y - drive["y_ref"]).max() < 0.15
    on_bump = np.abs(x - 10.5) < 0.6
    assert z[on_bump].max() - np.median(z) >= 0.03
    assert v[on_bump].min() >= 0.8
    assert np.median(v) == pytest.approx(SPEED_MPS, abs=0.1)


def test_scene_road_is_safe_and_obstacles_are_hazardous(scene_run: dict) -> None:
    h_safe = scene_run["config"].h_safe_m
    m = _composite(scene_run)
    known, pos = m["known"], m["lambda_"] > 0
    near = _dilate(pos)
    hazard = scene_run["truth_h"] >= h_safe
    road = scene_run["bare"] & ~hazard & known
    rates = {"road_zero": (float(np.mean(~pos[road])), int(road.sum()))}
    for kind in ("speed_bump", "curb", "cone", "pole", "building"):
        cells = (scene_run["kind"] == kind) & hazard & known
        rates[f"{kind}_strict"] = (float(np.mean(pos[cells])), int(cells.sum()))
        rates[f"{kind}_within_1_cell"] = (float(np.mean(near[cells])), int(cells.sum()))
    print({k: (round(r, 4), n) for k, (r, n) in rates.items()})
    assert rates["road_zero"][1] > 20_000 and rates["road_zero"][0] >= 0.95
    for kind in ("speed_bump", "cone", "pole", "curb", "building"):
        assert rates[f"{kind}_strict"][1] > (500 if kind in ("curb", "building") else 0)
        assert rates[f"{kind}_strict"][0] >= 0.90, kind


def test_scene_bump_top_is_lower_than_its_borders(scene_run: dict) -> None:
    h_safe = scene_run["config"].h_safe_m
    m = _composite(scene_run)
    bump = (scene_run["kind"] == "speed_bump") & m["known"]
    border = bump & (scene_run["truth_h"] >= h_safe)
    top = bump & (scene_run["truth_elev"] >= 0.089) & (scene_run["truth_h"] < h_safe)
    assert border.sum() >= 40 and top.sum() >= 40
    assert m["lambda_"][top].mean() < m["lambda_"][border].mean()
    assert np.mean(m["lambda_"][top] == 0) >= 0.9  # the flat top is safe
    # the map's bump: border H ~ 6 to 7 cm (true 6.75), top ~ 9 cm above the road (tol 1 cm)
    assert np.median(m["height_diff_m"][border]) == pytest.approx(0.0675, abs=0.01)
    assert np.median(m["elevation_m"][top]) == pytest.approx(0.09, abs=0.01)
