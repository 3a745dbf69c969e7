"""The mapper on the paper's scene (worlds/speed_bump.toml) with real lidar scans.

The car is placed along the reference path every 0.15 m (1.5 m/s at the 10 Hz lidar rate), the
VLP-16 lidar at the robot file's mounting point (``lidar_x_m`` ahead of the rear axle,
``lidar_height_m`` above the terrain), scanning the static world through the Embree backend with
the scenario's seed and range noise (1 cm), and again with 2 cm; the default 200 x 200 rolling
window follows the rear axle.
Snapshots are taken every ~2 m; the evaluated map holds every cell as in the last snapshot whose
window contained it (the map "after the car has driven the path"), against ground truth:

- truth elevation of each cell = the highest surface in it (downward rays on the world meshes,
  3 x 3 samples over the cell, 1 mm inside its border), truth H with the mapper's definition;
- road-surface cells: on the road (|y| <= 3 m) with no object within 1 mm of the cell;
- hazard cells of an object: cells whose centre lies on the object's footprint and whose truth
  H >= H_safe, restricted to observed (``known``) cells.

Curb faces (y = +-3.0 m) and building faces (y = +-5.5 m, x = 14 m, x = 16 m) lie exactly on cell
borders, so with range noise their points land on both sides and the mapper may flag the cell
across the border instead; for those a hazard cell counts as detected when lambda > 0 within
one cell of it (reported strict rates are printed). Bump borders, cones and poles are strict.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("embreex")

from testbed.mapping import LambdaFieldMapper, MapperConfig
from testbed.robot import load_robot
from testbed.sensors import PRESETS, EmbreeRayBackend, LidarSensor
from testbed.world import (
    WORLDS_DIR,
    build_static_objects,
    load_scenario,
    obstacle_at,
    terrain_height_m,
)

RES = 0.1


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


@pytest.fixture(scope="module", params=["scenario", 0.02], ids=["noise_scenario", "noise_2cm"])
def scene_run(request: pytest.FixtureRequest) -> dict:
    scenario = load_scenario(WORLDS_DIR / "speed_bump.toml")
    noise = scenario.run.range_noise_std_m if request.param == "scenario" else request.param
    robot = load_robot(scenario.robot_path)
    objects = build_static_objects(scenario.world)
    backend = EmbreeRayBackend(objects)
    lidar = LidarSensor(
        PRESETS[scenario.run.lidar_pattern],
        backend,
        range_noise_std_m=noise,
        dropout_prob=scenario.run.dropout_prob,
        rng=np.random.default_rng(scenario.run.seed),
    )
    config = MapperConfig.for_robot(robot)
    mapper = LambdaFieldMapper(config, (scenario.start.x_m, scenario.start.y_m))
    (x_start, y_ref), (x_end, _) = scenario.reference_path_xy[0], scenario.goal_xy
    snaps = {}
    for i, x in enumerate(np.arange(x_start, x_end + 1e-9, 0.15)):
        z = float(terrain_height_m(scenario.world, x, y_ref))
        pos = np.array([x + robot.lidar_x_m, y_ref, z + robot.lidar_height_m])
        cloud = lidar.scan(pos, np.array([0.0, 0.0, 0.0, 1.0]), 0.1 * i)
        mapper.update(cloud.points_world, cloud.origin, robot_xy=(x, y_ref))
        if i % 13 == 12:  # every ~2 m
            snaps[round(float(x), 2)] = mapper.snapshot()
    # global truth on the lattice the mapper uses (anchored at world (0, 0))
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
    return {
        "snaps": snaps,
        "config": config,
        "gx0": int(gx[0]),
        "gy0": int(gy[0]),
        "truth_elev": truth_elev,
        "truth_h": _upper_h(truth_elev),
        "bare": np.all(np.stack(names) == "", axis=0) & (np.abs(cy) <= 3.0),
        "kind": np.vectorize(lambda n: kinds.get(n, ""))(centre_name),
    }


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
    for snap in run["snaps"].values():  # in driving order
        ox, oy = (round(v / RES) for v in snap.origin_xy)
        ny, nx = snap.shape
        sl = (
            slice(oy - run["gy0"], oy - run["gy0"] + ny),
            slice(ox - run["gx0"], ox - run["gx0"] + nx),
        )
        for name, arr in out.items():
            arr[sl] = getattr(snap, name)
    return out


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
        rates[f"{kind}_tolerant"] = (float(np.mean(near[cells])), int(cells.sum()))
    print({k: (round(r, 4), n) for k, (r, n) in rates.items()})
    assert rates["road_zero"][1] > 20_000 and rates["road_zero"][0] >= 0.95
    for kind in ("speed_bump", "cone", "pole"):
        assert rates[f"{kind}_strict"][1] > 0
        assert rates[f"{kind}_strict"][0] >= 0.90, kind
    for kind in ("curb", "building"):
        assert rates[f"{kind}_tolerant"][1] > 100
        assert rates[f"{kind}_tolerant"][0] >= 0.90, kind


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
