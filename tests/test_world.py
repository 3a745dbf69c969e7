"""Shipped scenario worlds: geometry, meshes against the analytic terrain, the paper's layout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.world import (
    WORLDS_DIR,
    build_static_objects,
    combined_mesh,
    list_scenarios,
    load_scenario,
    obstacle_at,
    terrain_height_m,
)
from testbed.world.schema import SpeedBump

SHIPPED = ["speed_bump", "speed_bump_lane_closed", "curb", "flat"]
H_SAFE_M = 0.05
CELL_M = 0.10


@pytest.fixture(scope="module")
def bump_scene():
    return load_scenario(WORLDS_DIR / "speed_bump.toml")


def test_all_shipped_worlds_exist_and_load() -> None:
    names = {p.stem for p in list_scenarios()}
    assert set(SHIPPED) <= names
    for path in list_scenarios():
        sc = load_scenario(path)
        assert sc.robot_path.is_file()
        assert sc.reference_path_xy.shape[1] == 2 and len(sc.reference_path_xy) >= 2


@pytest.mark.parametrize("name", SHIPPED)
def test_meshes_watertight_named_and_inside_bounds(name: str) -> None:
    sc = load_scenario(WORLDS_DIR / f"{name}.toml")
    objs = build_static_objects(sc.world)
    assert objs[0].name == "ground" and objs[0].kind == "ground"
    assert len({o.name for o in objs}) == len(objs)
    w = sc.world
    for o in objs:
        assert o.mesh.is_watertight and o.mesh.is_volume, o.name
        lo, hi = o.mesh.bounds
        assert lo[0] >= w.x_min_m - 1e-9 and hi[0] <= w.x_max_m + 1e-9, o.name
        assert lo[1] >= w.y_min_m - 1e-9 and hi[1] <= w.y_max_m + 1e-9, o.name
        assert o.traversable == (o.kind in ("ground", "speed_bump", "curb", "sidewalk"))
        if o.kind != "ground":
            assert hi[2] == pytest.approx(o.height_m, abs=1e-9), o.name
    ground = objs[0].mesh
    assert ground.bounds[1, 2] == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(ground.bounds[:, :2], [[w.x_min_m, w.y_min_m], [w.x_max_m, w.y_max_m]])


@pytest.mark.parametrize("name", ["speed_bump", "curb"])
def test_terrain_height_matches_vertical_ray_cast_of_meshes(name: str) -> None:
    """Rays cast straight down onto the traversable meshes hit at terrain_height_m.
    Tolerance 0.1 mm (Embree works in float32 on coordinates up to ~50 m)."""
    sc = load_scenario(WORLDS_DIR / f"{name}.toml")
    w = sc.world
    terrain = combined_mesh([o for o in build_static_objects(w) if o.traversable])
    rng = np.random.default_rng(1)
    n = 20000
    x = rng.uniform(w.x_min_m, w.x_max_m, n)
    y = rng.uniform(w.y_min_m, w.y_max_m, n)
    # and densely around every profiled object, where the profile changes
    for spec in w.object_specs():
        if spec.kind in ("speed_bump", "curb"):
            s = spec.spec
            u = rng.uniform(-0.6 * s.depth_m, 0.6 * s.depth_m, 5000)
            v = rng.uniform(-0.55 * s.width_m, 0.55 * s.width_m, 5000)
            c, sn = math.cos(s.heading_rad), math.sin(s.heading_rad)
            x = np.concatenate([x, s.x_m + c * u - sn * v])
            y = np.concatenate([y, s.y_m + sn * u + c * v])
    keep = w.contains_xy(x, y)
    x, y = x[keep], y[keep]
    origins = np.column_stack([x, y, np.full(len(x), 2.0)])
    dirs = np.tile([0.0, 0.0, -1.0], (len(x), 1))
    locs, idx, _ = terrain.ray.intersects_location(origins, dirs, multiple_hits=False)
    assert len(idx) == len(x)  # the ground covers the world: every ray hits
    z_mesh = np.empty(len(x))
    z_mesh[idx] = locs[:, 2]
    z_true = terrain_height_m(w, x, y)
    err = np.abs(z_mesh - z_true)
    assert err.max() < 1e-4, (err.max(), x[err.argmax()], y[err.argmax()])
    assert (z_true > 0.01).sum() > 1000  # the test did sample raised terrain


def test_terrain_is_nan_outside_world_and_vectorised(bump_scene) -> None:
    w = bump_scene.world
    z = terrain_height_m(w, np.array([[w.x_min_m - 1.0, 0.0]]), np.array([[0.0, -1.5]]))
    assert z.shape == (1, 2) and np.isnan(z[0, 0]) and z[0, 1] == 0.0


def test_speed_bump_borders_steeper_than_h_safe_and_ramps_gentler(bump_scene) -> None:
    """Across any 10 cm window containing a border the height changes by more than H_safe;
    any 10 cm window on the ramps and the top changes by less than H_safe / 2."""
    bump = bump_scene.world.speed_bumps[0]
    assert isinstance(bump, SpeedBump) and 0.07 <= bump.height_m <= 0.10
    u = np.linspace(-bump.depth_m / 2, bump.depth_m / 2, 7401)  # 0.1 mm spacing
    x, y = bump.x_m + u, np.full_like(u, bump.y_m)
    z = terrain_height_m(bump_scene.world, x, y)
    border = -bump.depth_m / 2
    # window [border - 5 cm, border + 5 cm] (straddling the road)
    zw = terrain_height_m(bump_scene.world, bump.x_m + np.linspace(border - 0.05, border + 0.05,
                                                                   1001), bump.y_m)
    assert zw.max() - zw.min() > H_SAFE_M
    inner = (u >= border + bump.edge_run_m) & (u <= -border - bump.edge_run_m)
    step = round(CELL_M / (u[1] - u[0]))
    zi = z[inner]
    rises = np.abs(zi[step:] - zi[:-step])
    assert rises.max() < H_SAFE_M / 2
    assert z.max() == pytest.approx(bump.height_m, abs=1e-12)


def test_paper_scene_layout(bump_scene) -> None:
    sc = bump_scene
    road = sc.world.road
    assert road is not None and road.lane_count == 2
    assert road.x_end_m - road.x_start_m >= 30.0
    assert 0.12 <= road.curb_height_m <= 0.15
    kinds = [o.kind for o in sc.world.object_specs()]
    assert kinds.count("curb") == 2 and kinds.count("sidewalk") == 2
    assert kinds.count("cone") >= 2 and kinds.count("pole") == 2 and kinds.count("building") >= 2
    bump = sc.world.speed_bumps[0]
    # the bump covers the reference lane and only it
    lo, hi = road.lane_y_range(0)
    assert lo <= sc.start.y_m <= hi
    xs = np.linspace(road.x_start_m, road.x_end_m, 5001)
    on_ref = terrain_height_m(sc.world, xs, sc.start.y_m)
    assert on_ref.max() == pytest.approx(bump.height_m)
    other = terrain_height_m(sc.world, xs, road.lane_center_y(1))
    assert np.all(other == 0.0)
    assert obstacle_at(sc.world, xs, road.lane_center_y(1)).tolist() == [""] * len(xs)
    # start 8-10 m before the bump; its near border outside a 20 m map centred on the start
    near_border = bump.x_m - bump.depth_m / 2
    assert 8.0 <= near_border - sc.start.x_m <= 10.5
    assert near_border - sc.start.x_m > 10.0
    # the reference path passes over the bump
    assert sc.reference_path_xy[0, 0] < bump.x_m < sc.reference_path_xy[-1, 0]
    # building walls beyond the sidewalks
    outer = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    for b in sc.world.buildings:
        assert abs(b.y_m) - b.size_y_m / 2 >= outer


def test_curb_scene_has_a_10_to_15_cm_step_on_the_path() -> None:
    sc = load_scenario(WORLDS_DIR / "curb.toml")
    xs = np.linspace(sc.reference_path_xy[0, 0], sc.reference_path_xy[-1, 0], 3001)
    z = terrain_height_m(sc.world, xs, sc.start.y_m)
    step = np.abs(np.diff(z)).max()
    assert 0.10 <= step <= 0.15
    other = terrain_height_m(sc.world, xs, sc.world.road.lane_center_y(1))
    assert np.all(other == 0.0)  # avoidable through the other lane


def test_obstacle_at_names(bump_scene) -> None:
    w = bump_scene.world
    cone = w.cones[0]
    bump = w.speed_bumps[0]
    pole = w.poles[0]
    names = obstacle_at(w, np.array([cone.x_m, bump.x_m, 0.0, 0.0, pole.x_m, 0.0]),
                        np.array([cone.y_m, bump.y_m, -1.5, -3.05, pole.y_m, -4.0]))
    assert names.tolist() == [cone.name, "speed_bump", "", "curb_right", pole.name,
                              "sidewalk_right"]


def test_forbidden_mask_lane_closed_and_open() -> None:
    open_ = load_scenario(WORLDS_DIR / "speed_bump.toml").world
    closed = load_scenario(WORLDS_DIR / "speed_bump_lane_closed.toml").world
    x = np.array([5.0, 5.0, 5.0, 5.0, -20.0])
    y = np.array([-1.5, 1.5, 4.0, -4.0, -1.5])  # lane 0, lane 1, sidewalks, outside world
    assert open_.forbidden_mask(x, y).tolist() == [False, False, True, True, True]
    assert closed.forbidden_mask(x, y).tolist() == [False, True, True, True, True]
    gx, gy = np.meshgrid(np.linspace(-5, 40, 50), np.linspace(-2.9, -0.1, 10))
    assert closed.forbidden_mask(gx, gy).shape == (10, 50)
    assert not closed.forbidden_mask(gx, gy).any()


def test_extends_shares_everything_but_name_and_forbidden_areas() -> None:
    base = load_scenario(WORLDS_DIR / "speed_bump.toml")
    closed = load_scenario(WORLDS_DIR / "speed_bump_lane_closed.toml")
    assert closed.name == "speed_bump_lane_closed" and closed.description != base.description
    assert closed.world.forbidden_areas and not base.world.forbidden_areas
    assert closed.world.speed_bumps == base.world.speed_bumps
    assert closed.world.cones == base.world.cones and closed.world.road == base.world.road
    assert closed.start == base.start and closed.run == base.run
    assert closed.robot_path == base.robot_path


def test_cli_worlds_lists_scenarios(capsys) -> None:
    from testbed.cli.main import main

    assert main(["worlds"]) == 0
    out = capsys.readouterr().out
    for name in SHIPPED:
        assert name in out
    line = next(ln for ln in out.splitlines() if ln.startswith("speed_bump "))
    assert " 14 " in line and str(WORLDS_DIR / "speed_bump.toml") in line
