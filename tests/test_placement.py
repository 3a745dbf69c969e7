"""Objects on terrain (:mod:`testbed.world.placement`): on a slope every object is its flat-ground
shape sheared onto the slope's plane, the meshes agree with the height function, objects off the
terrain are the flat-ground ones bit for bit, and rough ground under an object is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenario_text import MINIMAL, write_scenario

from testbed.errors import ConfigError
from testbed.world import build_static_objects, load_scenario, terrain_height_m
from testbed.world.meshes import combined_mesh
from testbed.world.placement import PLANAR_TOLERANCE_M, base_planes, fit_base_plane

GRADE_DEG = 8.0

SLOPE = f"""
[world.terrain]
generator = "slope"
grade_deg = {GRADE_DEG}
direction_rad = 0.3
pivot_xy_m = [2.0, 1.0]
resolution_m = 0.1
"""
OBJECTS = """
[[world.speed_bumps]]
x_m = 6.0
y_m = 0.5
heading_rad = 0.2
[[world.curbs]]
x_m = 12.0
y_m = -2.0
height_m = 0.12
depth_m = 1.0
width_m = 4.0
heading_rad = 1.0
[[world.cones]]
x_m = 15.0
y_m = 2.0
"""


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path / "cache"))


def _slope_z(x, y):
    g = math.tan(math.radians(GRADE_DEG))
    return g * ((np.asarray(x) - 2.0) * math.cos(0.3) + (np.asarray(y) - 1.0) * math.sin(0.3))


def test_objects_on_a_slope_follow_its_plane_and_the_meshes_agree_to_1mm(tmp_path) -> None:
    world = load_scenario(write_scenario(tmp_path, MINIMAL + SLOPE + OBJECTS)).world
    planes = base_planes(world)
    assert set(planes) == {"speed_bump_0", "curb_0", "cone_0"}
    for plane in planes.values():
        assert plane.grade_deg == pytest.approx(GRADE_DEG, abs=1e-9)
        assert plane.max_residual_m < 1e-9
        assert plane.height_m(7.0, -3.0) == pytest.approx(_slope_z(7.0, -3.0), abs=1e-9)
    # the height function: the slope plus each object's flat-ground profile
    flat = load_scenario(write_scenario(tmp_path, MINIMAL + OBJECTS, name="flat.toml")).world
    rng = np.random.default_rng(3)
    x = rng.uniform(4.0, 14.0, 4000)
    y = rng.uniform(-4.0, 4.0, 4000)
    relief = terrain_height_m(world, x, y) - _slope_z(x, y)
    assert np.allclose(relief, terrain_height_m(flat, x, y), atol=1e-9)
    assert relief.max() == pytest.approx(0.12, abs=1e-9)  # the curb top, sheared with it
    # the meshes (ground, bump, curb) ray-cast from above give the same surface
    objs = [o for o in build_static_objects(world) if o.traversable]
    mesh = combined_mesh(objs)
    origins = np.column_stack([x, y, np.full(len(x), 5.0)])
    locs, idx, _ = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(x), 1)),
                                                multiple_hits=False)
    assert len(idx) == len(x)
    err = np.abs(locs[:, 2] - terrain_height_m(world, x[idx], y[idx]))
    assert err.max() < 1e-3, err.max()
    for o in build_static_objects(world):
        if o.name != "ground":
            assert o.mesh.is_watertight, o.name
            # no part floats: the lowest vertex lies below the slope under it
            v = o.mesh.vertices
            assert np.all(v[:, 2].min() <= _slope_z(v[:, 0], v[:, 1]).max() + 1e-9)


def test_objects_off_the_terrain_are_the_flat_ground_ones_bit_for_bit(tmp_path) -> None:
    on_flat = MINIMAL + "[[world.speed_bumps]]\nx_m = 6.0\ny_m = 0.5\n"
    with_terrain = on_flat + ("[world.terrain]\ngenerator = \"rough\"\namplitude_m = 0.05\n"
                              "area_xy_m = [10.0, -4.0, 18.0, 4.0]\n")
    a = load_scenario(write_scenario(tmp_path, on_flat, name="a.toml")).world
    b = load_scenario(write_scenario(tmp_path, with_terrain, name="b.toml")).world
    assert base_planes(b) == {}
    ma = {o.name: o.mesh for o in build_static_objects(a)}["speed_bump_0"]
    mb = {o.name: o.mesh for o in build_static_objects(b)}["speed_bump_0"]
    assert np.array_equal(ma.vertices, mb.vertices) and np.array_equal(ma.faces, mb.faces)


def test_a_road_climbs_a_slope_with_its_curbs(tmp_path) -> None:
    text = MINIMAL + """
[world.road]
x_start_m = -5.0
x_end_m = 20.0
lane_count = 1
lane_width_m = 3.0
curb_height_m = 0.15
[world.terrain]
generator = "slope"
grade_deg = 6.0
"""
    world = load_scenario(write_scenario(tmp_path, text)).world
    planes = base_planes(world)
    assert planes and all(p.grade_deg == pytest.approx(6.0, abs=1e-9) for p in planes.values())
    g = math.tan(math.radians(6.0))
    curb = next(o for o in world.object_specs() if o.kind == "curb")
    cx, cy = curb.spec.x_m, curb.spec.y_m  # type: ignore[attr-defined]
    for x in (cx - 5.0, cx, cx + 5.0):
        top = float(terrain_height_m(world, np.array([x]), np.array([cy]))[0])
        assert top - g * x == pytest.approx(0.15, abs=1e-9)


def test_rough_ground_under_an_object_is_one_error_naming_the_object(tmp_path) -> None:
    text = MINIMAL + ("[world.terrain]\ngenerator = \"rough\"\namplitude_m = 0.04\n"
                      "[[world.speed_bumps]]\nx_m = 6.0\ny_m = 0.5\n")
    with pytest.raises(ConfigError) as err:
        load_scenario(write_scenario(tmp_path, text))
    assert err.value.field == "world.speed_bumps[0]"
    assert "not planar" in str(err.value) and "\n" not in str(err.value)


def test_plane_fit_is_exact_on_a_plane_and_reports_the_residual() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.uniform(100.0, 110.0, 50), rng.uniform(-3.0, 3.0, 50)
    z = 0.3 - 0.05 * x + 0.02 * y
    p = fit_base_plane(x, y, z)
    assert (p.z0_m, p.dz_dx, p.dz_dy) == pytest.approx((0.3, -0.05, 0.02), abs=1e-9)
    assert p.max_residual_m < 1e-9
    bumped = z.copy()
    bumped[7] += 2 * PLANAR_TOLERANCE_M
    assert fit_base_plane(x, y, bumped).max_residual_m > PLANAR_TOLERANCE_M
