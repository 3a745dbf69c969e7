"""3-D terrain (``[world.terrain]``): height function against the mesh, generators, heightmap
files, the disk cache, config errors and two terrain worlds (tests/worlds/; the physics of a
terrain ground: tests/test_terrain_contact.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scenario_text import MINIMAL, write_scenario

from testbed.errors import ConfigError
from testbed.world import build_static_objects, load_scenario, terrain_height_m
from testbed.world import terrain as tm
from testbed.world.schema import TerrainConfig, TerrainLayer, WorldConfig

TERRAIN_WORLDS = Path(__file__).resolve().parent / "worlds"  # not shipped: see docstring


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path / "cache"))


def _world(terrain: TerrainConfig, bounds=(-2.0, 3.0, -1.0, 2.0)) -> WorldConfig:
    return WorldConfig(*bounds, terrain=terrain)


def _mixed(seed: int = 1) -> TerrainConfig:
    return TerrainConfig(
        generator="rough", amplitude_m=0.02, wavelength_m=0.5, seed=seed,
        layers=(TerrainLayer(generator="potholes", count=3, diameter_m=0.3, depth_m=0.05),
                TerrainLayer(generator="rocks", density_per_m2=2.0),
                TerrainLayer(generator="washboard", area_xy_m=(-2.0, -1.0, 0.0, 2.0))))


def test_mesh_agrees_with_height_function_to_1mm_and_is_watertight() -> None:
    t = tm.build_terrain(_world(_mixed()), use_cache=False)
    mesh = t.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert len(mesh.faces) == 2 * (len(t.xs) - 1) * (len(t.ys) - 1) + 6 * (
        len(t.xs) + len(t.ys) - 2)
    rng = np.random.default_rng(0)
    n = 5000
    x = rng.uniform(t.xs[0], t.xs[-1], n)
    y = rng.uniform(t.ys[0], t.ys[-1], n)
    origins = np.column_stack([x, y, np.full(n, 1.0)])
    dirs = np.tile([0.0, 0.0, -1.0], (n, 1))
    locs, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    assert len(idx) == n
    z_mesh = np.empty(n)
    z_mesh[idx] = locs[:, 2]
    err = np.abs(z_mesh - t.height_m(x, y))
    assert err.max() < 1e-3, err.max()
    assert np.ptp(t.heights) > 0.05  # the test sampled relief, not a flat plane
    # at the nodes the function returns the node heights exactly
    gx, gy = np.meshgrid(t.xs, t.ys)
    assert np.allclose(t.height_m(gx, gy), t.heights, atol=1e-12)
    assert np.isnan(t.height_m(t.xs[-1] + 0.1, 0.0))


def test_same_seed_same_mesh_other_seed_different() -> None:
    a = tm.build_terrain(_world(_mixed(1)), use_cache=False)
    b = tm.build_terrain(_world(_mixed(1)), use_cache=False)
    c = tm.build_terrain(_world(_mixed(2)), use_cache=False)
    assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes()
    assert a.mesh.faces.tobytes() == b.mesh.faces.tobytes()
    assert a.mesh.vertices.tobytes() != c.mesh.vertices.tobytes()


def test_grid_covers_world_bounds_with_spacing_at_most_resolution() -> None:
    t = tm.build_terrain(_world(TerrainConfig(generator="slope", resolution_m=0.07)),
                        use_cache=False)
    assert (t.xs[0], t.xs[-1], t.ys[0], t.ys[-1]) == (-2.0, 3.0, -1.0, 2.0)
    dx, dy = t.resolution_xy_m
    assert dx <= 0.07 and dy <= 0.07 and dx > 0.06 and dy > 0.06


@pytest.mark.parametrize("direction", [0.0, math.pi / 2, 0.7])
def test_slope_rises_tan_grade_per_metre(direction: float) -> None:
    cfg = TerrainConfig(generator="slope", grade_deg=5.0, direction_rad=direction,
                        pivot_xy_m=(0.5, 0.5))
    t = tm.build_terrain(_world(cfg), use_cache=False)
    c, s = math.cos(direction), math.sin(direction)
    x0, y0 = 0.2, 0.3
    dh = t.height_m(x0 + c, y0 + s) - t.height_m(x0, y0)
    assert float(dh) == pytest.approx(math.tan(math.radians(5.0)), abs=1e-9)
    assert float(t.height_m(0.5, 0.5)) == pytest.approx(0.0, abs=1e-12)
    # across the direction the height does not change
    assert float(t.height_m(x0 - s, y0 + c) - t.height_m(x0, y0)) == pytest.approx(0.0, abs=1e-9)


def test_ramp_rises_between_start_and_end() -> None:
    cfg = TerrainConfig(generator="ramp", ramp_start_x_m=0.0, ramp_end_x_m=2.0, rise_m=0.3)
    t = tm.build_terrain(_world(cfg), use_cache=False)
    h = t.height_m(np.array([-1.0, 0.0, 1.0, 2.0, 2.5]), 0.5)
    assert np.allclose(h, [0.0, 0.0, 0.15, 0.3, 0.3], atol=1e-12)


def test_washboard_period_and_height_from_the_grid() -> None:
    cfg = TerrainConfig(generator="washboard", height_m=0.03, period_m=0.5, resolution_m=0.05)
    t = tm.build_terrain(_world(cfg, bounds=(0.0, 10.0, 0.0, 1.0)), use_cache=False)
    row = t.heights[0]
    assert row.min() == pytest.approx(0.0, abs=1e-12)
    assert row.max() == pytest.approx(0.03, abs=1e-12)
    spectrum = np.abs(np.fft.rfft(row[:-1] - row[:-1].mean()))
    freqs = np.fft.rfftfreq(len(row) - 1, d=t.resolution_xy_m[0])
    assert 1.0 / freqs[spectrum.argmax()] == pytest.approx(0.5, rel=1e-9)
    assert np.allclose(t.heights, t.heights[0])  # ridges across x


def test_potholes_count_and_depth() -> None:
    from scipy import ndimage

    cfg = TerrainConfig(generator="potholes", count=7, depth_m=0.06, diameter_m=0.3, seed=4)
    t = tm.build_terrain(_world(cfg), use_cache=False)
    labels, n = ndimage.label(t.heights < -0.03)
    assert n == 7
    assert t.heights.min() == pytest.approx(-0.06)
    assert set(np.unique(t.heights)) == {0.0, -0.06}
    # each hole is about diameter_m wide (nodes within the radius)
    sizes = ndimage.sum(np.ones_like(t.heights), labels, range(1, n + 1)) * 0.05**2
    assert np.allclose(sizes, math.pi * 0.15**2, rtol=0.25)


def test_rocks_heights_within_max_and_count_from_density() -> None:
    cfg = TerrainConfig(generator="rocks", density_per_m2=0.5, rock_height_mean_m=0.05,
                        rock_height_max_m=0.1, resolution_m=0.02)
    t = tm.build_terrain(_world(cfg, bounds=(0.0, 10.0, 0.0, 4.0)), use_cache=False)
    assert t.heights.min() >= 0.0 and t.heights.max() <= 0.1 + 1e-12
    assert t.heights.max() > 0.02
    from scipy import ndimage

    _, n = ndimage.label(t.heights > 0.005)
    assert 10 <= n <= 20  # round(0.5 * 40) = 20 rocks, the small or merged ones not counted


def test_features_are_named_labelled_and_measured_from_the_base_surface() -> None:
    """Potholes, rocks and curb steps on a 3 deg slope: every feature's nodes lie where the
    total height differs from the base by the feature's height (a pothole's depth, a step's
    rise, a dome's height at its centre), the base is the slope alone, and feature_at finds
    each feature at its centre and nothing on bare slope."""
    grade = math.tan(math.radians(3.0))
    cfg = TerrainConfig(
        generator="slope", grade_deg=3.0, seed=2,
        layers=(TerrainLayer(generator="potholes", count=2, diameter_m=0.5, depth_m=0.07,
                             area_xy_m=(0.0, -1.0, 4.0, 1.0)),
                TerrainLayer(generator="curb_steps", count=2, step_height_min_m=0.08,
                             step_height_max_m=0.12, step_length_m=1.0, step_width_m=0.4,
                             area_xy_m=(5.0, -1.0, 8.0, 1.0)),
                TerrainLayer(generator="rocks", density_per_m2=1.0, rock_height_mean_m=0.06,
                             rock_height_max_m=0.1, area_xy_m=(9.0, -1.0, 12.0, 1.0))))
    t = tm.build_terrain(_world(cfg, bounds=(-1.0, 13.0, -2.0, 2.0)), use_cache=False)
    gx, _ = np.meshgrid(t.xs, t.ys)
    assert np.allclose(t.base, grade * gx, atol=1e-12)
    kinds = [f.kind for f in t.features]
    assert kinds.count("pothole") == 2 and kinds.count("step") == 2 and kinds.count("rock") >= 1
    assert [f.name for f in t.features if f.kind == "step"] == ["step_0", "step_1"]
    relief = t.heights - t.base
    for k, f in enumerate(t.features):
        nodes = t.labels == k
        assert nodes.any(), f.name
        if f.kind == "rock":
            assert relief[nodes].max() <= f.height_m + 1e-12
            assert relief[nodes].max() > f.height_m - 0.02  # within a grid cell of its top
        else:
            assert np.allclose(relief[nodes], f.height_m, atol=1e-12), f.name
            if f.kind == "step":
                assert 0.08 <= f.height_m <= 0.12
        assert t.feature_at(f.x_m, f.y_m) is f or f.kind == "step"  # steps may overlap
    assert t.feature_at(-0.5, 1.5) is None
    n = t.base_normal(2.0, 1.5)
    assert n == pytest.approx((-grade / math.hypot(grade, 1.0), 0.0, 1.0 / math.hypot(grade, 1.0)),
                              abs=1e-9)
    # the cache gives the same features back
    again = tm.build_terrain(_world(cfg, bounds=(-1.0, 13.0, -2.0, 2.0)))
    cached = tm.build_terrain(_world(cfg, bounds=(-1.0, 13.0, -2.0, 2.0)))
    assert cached.features == again.features == t.features
    assert np.array_equal(cached.labels, t.labels) and np.array_equal(cached.base, t.base)


def test_rough_stays_within_amplitude() -> None:
    cfg = TerrainConfig(generator="rough", amplitude_m=0.015, wavelength_m=0.8)
    t = tm.build_terrain(_world(cfg), use_cache=False)
    assert np.abs(t.heights).max() <= 0.015
    assert np.abs(t.heights).max() > 0.005


def test_area_masks_the_generator() -> None:
    cfg = TerrainConfig(generator="slope", grade_deg=10.0, area_xy_m=(0.0, 0.0, 1.0, 1.0))
    t = tm.build_terrain(_world(cfg), use_cache=False)
    gx, gy = np.meshgrid(t.xs, t.ys)
    outside = (gx < 0) | (gx > 1) | (gy < 0) | (gy > 1)
    assert (t.heights[outside] == 0).all() and (t.heights[~outside] != 0).any()


def test_npy_heightmap_round_trips(tmp_path) -> None:
    rng = np.random.default_rng(3)
    h = rng.normal(0.0, 0.02, (41, 61))  # 3 m x 2 m at 5 cm
    path = tmp_path / "h.npy"
    np.save(path, h)
    cfg = TerrainConfig(heightmap=str(path), resolution_m=0.05, origin_xy_m=(-0.5, -0.5))
    world = _world(cfg, bounds=(-0.5, 2.5, -0.5, 1.5))
    t = tm.build_terrain(world, use_cache=False)
    assert np.array_equal(t.heights, h)
    assert np.allclose(t.xs, -0.5 + 0.05 * np.arange(61))
    assert float(t.height_m(-0.5 + 0.05 * 7, -0.5 + 0.05 * 3)) == pytest.approx(h[3, 7])
    z = terrain_height_m(world, np.array([0.0, 9.0]), np.array([0.0, 0.0]))
    assert z[0] == pytest.approx(float(t.height_m(0.0, 0.0))) and np.isnan(z[1])


def test_png_heightmap_maps_grey_to_height_range_north_up(tmp_path) -> None:
    from PIL import Image

    grey = np.zeros((21, 31), dtype=np.uint16)
    grey[0, :] = 65535  # top image row: the largest y
    path = tmp_path / "h.png"
    Image.fromarray(grey).save(path)
    cfg = TerrainConfig(heightmap=str(path), resolution_m=0.1, height_range_m=(-0.1, 0.3))
    t = tm.build_terrain(_world(cfg, bounds=(0.0, 3.0, 0.0, 2.0)), use_cache=False)
    assert t.heights.shape == (21, 31)
    assert np.allclose(t.heights[-1], 0.3) and np.allclose(t.heights[:-1], -0.1)


def test_disk_cache_second_build_loads_and_equals(tmp_path) -> None:
    world = _world(_mixed())
    before = dict(tm.CACHE_STATS)
    a = tm.build_terrain(world)
    assert tm.CACHE_STATS["built"] == before["built"] + 1
    files = list(tm.cache_dir().glob("*.npz"))
    assert [f.stem for f in files] == [a.key]
    mtime = files[0].stat().st_mtime_ns
    b = tm.build_terrain(world)
    assert tm.CACHE_STATS["loaded"] == before["loaded"] + 1
    assert tm.CACHE_STATS["built"] == before["built"] + 1
    assert files[0].stat().st_mtime_ns == mtime
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.faces, b.mesh.faces)
    assert np.array_equal(a.heights, b.heights) and b.mesh.is_watertight
    # another config is another key
    assert tm.build_terrain(_world(_mixed(seed=9))).key != a.key


def test_cache_key_includes_the_heightmap_bytes(tmp_path) -> None:
    path = tmp_path / "h.npy"
    np.save(path, np.zeros((11, 11)))
    world = _world(TerrainConfig(heightmap=str(path), resolution_m=0.1),
                   bounds=(0.0, 1.0, 0.0, 1.0))
    k1 = tm.cache_key(world)
    np.save(path, np.ones((11, 11)))
    assert tm.cache_key(world) != k1


def _load(tmp_path: Path, extra: str):
    return load_scenario(write_scenario(tmp_path, MINIMAL + extra))


@pytest.mark.parametrize(("extra", "field"), [
    ('[world.terrain]\ngenerator = "slope"\nresolution_m = -0.1\n', "world.terrain.resolution_m"),
    ('[world.terrain]\ngenerator = "dunes"\n', "world.terrain.generator"),
    ('[world.terrain]\nheightmap = "/nonexistent/h.npy"\n', "world.terrain.heightmap"),
    ('[world.terrain]\nheightmap = "h.png"\n', "world.terrain.height_range_m"),
    ('[world.terrain]\nheightmap = "h.tif"\n', "world.terrain.heightmap"),
    ('[world.terrain]\ngenerator = "slope"\nperiod_m = 1.0\n', "world.terrain.period_m"),
    ('[world.terrain]\ngenerator = "ramp"\nrise_m = 0.2\n', "world.terrain.ramp_start_x_m"),
    ('[world.terrain]\ngenerator = "slope"\ngrade_deg = 50.0\n', "world.terrain.grade_deg"),
    ('[world.terrain]\ngenerator = "slope"\nheight_range_m = [0.0, 1.0]\n',
     "world.terrain.height_range_m"),
    ('[world.terrain]\nresolution_m = 0.1\n', "world.terrain.generator"),
    ('[world.terrain]\ngenerator = "washboard"\nperiod_m = 0.05\n', "world.terrain.period_m"),
    ('[world.terrain]\ngenerator = "rocks"\nrock_height_mean_m = 0.2\nrock_height_max_m = 0.1\n',
     "world.terrain.rock_height_mean_m"),
    ('[world.terrain]\ngenerator = "slope"\nbogus = 1\n', "world.terrain.bogus"),
    ('[world.terrain]\ngenerator = "slope"\n[[world.terrain.layers]]\ngenerator = "potholes"\n'
     'count = 500\ndiameter_m = 1.0\n', "world.terrain.layers[0].count"),
    ('[world.terrain]\ngenerator = "slope"\n[[world.terrain.layers]]\ndepth_m = 0.1\n',
     "world.terrain.layers[0].depth_m"),
    ('[world.terrain]\ngenerator = "rough"\namplitude_m = 0.05\n[[world.cones]]\nx_m = 5.0\n'
     'y_m = 0.0\n', "world.cones[0]"),
    ('[world.terrain]\ngenerator = "potholes"\ncount = 1\ndiameter_m = 0.6\n'
     'area_xy_m = [4.5, -0.5, 5.5, 0.5]\n[[world.cones]]\nx_m = 5.0\ny_m = 0.0\n',
     "world.cones[0]"),
    ('[world.terrain]\ngenerator = "rough"\narea_xy_m = [4.0, -1.0, 0.0, 1.0]\n',
     "world.terrain.area_xy_m"),
])
def test_bad_terrain_config_is_one_config_error_naming_the_field(tmp_path, extra, field) -> None:
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, extra)
    assert err.value.field == field, str(err.value)
    assert "\n" not in str(err.value)


def test_heightmap_must_cover_the_world(tmp_path) -> None:
    np.save(tmp_path / "small.npy", np.zeros((10, 10)))
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, f'[world.terrain]\nheightmap = "{tmp_path / "small.npy"}"\n')
    assert err.value.field == "world.terrain.heightmap" and "cover" in err.value.reason


def test_bad_heightmap_contents(tmp_path) -> None:
    np.save(tmp_path / "nan.npy", np.full((300, 300), np.nan))
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    for name in ("nan.npy", "junk.npy"):
        with pytest.raises(ConfigError) as err:
            _load(tmp_path, f'[world.terrain]\nheightmap = "{tmp_path / name}"\n'
                  "origin_xy_m = [-5.0, -5.0]\nresolution_m = 0.1\n")
        assert err.value.field == "world.terrain.heightmap"


def test_objects_next_to_a_terrain_area_are_allowed(tmp_path) -> None:
    sc = _load(tmp_path, '[world.terrain]\ngenerator = "rough"\n'
               'area_xy_m = [0.0, -1.0, 4.0, 1.0]\n[[world.cones]]\nx_m = 4.5\ny_m = 0.0\n')
    objs = build_static_objects(sc.world)
    assert [o.kind for o in objs] == ["ground", "cone"]
    assert objs[0].terrain is not None and objs[0].mesh.is_watertight


def test_shipped_slope_world() -> None:
    sc = load_scenario(TERRAIN_WORLDS / "terrain_slope.toml")
    objs = build_static_objects(sc.world)
    ground = objs[0]
    assert ground.name == "ground" and ground.kind == "ground" and ground.traversable
    assert ground.terrain is not None and ground.mesh.is_watertight
    w = sc.world
    assert np.allclose(ground.mesh.bounds[:, :2], [[w.x_min_m, w.y_min_m], [w.x_max_m, w.y_max_m]])
    s = sc.start
    assert float(terrain_height_m(w, s.x_m, s.y_m)) == pytest.approx(0.0, abs=1e-12)
    gx, gy = sc.goal_xy
    assert float(terrain_height_m(w, gx, gy)) == pytest.approx(
        (gx - s.x_m) * math.tan(math.radians(5.0)), abs=1e-9)


def test_shipped_rough_world() -> None:
    sc = load_scenario(TERRAIN_WORLDS / "terrain_rough.toml")
    objs = build_static_objects(sc.world)
    t = objs[0].terrain
    assert t is not None and objs[0].mesh.is_watertight
    assert {o.name for o in objs[1:]} == {"curb_right", "curb_left", "sidewalk_right",
                                          "sidewalk_left"}
    from scipy import ndimage

    assert ndimage.label(t.heights < -0.03)[1] == 4
    rough = t.heights[t.heights > -0.03]
    assert 0.005 < np.abs(rough).max() <= 0.015
    # the curbs and sidewalks keep their heights, the terrain is 0 under them
    assert float(terrain_height_m(sc.world, 20.0, 3.05)) == pytest.approx(0.13)
    assert float(t.height_m(20.0, 3.0)) == 0.0


def test_the_simulator_loads_a_terrain_ground_and_refuses_an_oversized_one(monkeypatch) -> None:
    from testbed.robot.config import load_robot
    from testbed.sim import static_objects
    from testbed.sim.simulation import Simulation

    sc = load_scenario(TERRAIN_WORLDS / "terrain_slope.toml")
    robot = load_robot(sc.robot_path)
    with Simulation(sc, robot) as sim:  # the heightfield and the tyres' proxies
        assert sim.terrain_contacts is not None
        sim.step(200)
        assert sim.collision() is None
    monkeypatch.setattr(static_objects, "MAX_HEIGHTFIELD_NODES", 1000)
    with pytest.raises(ConfigError) as info:
        Simulation(sc, robot)
    assert info.value.field == "world.terrain" and "\n" not in str(info.value)


def test_a_heightmap_path_is_relative_to_its_scenario_file(tmp_path, monkeypatch) -> None:
    grid = np.zeros((301, 301))  # covers the scenario's bounds at 0.1 m from (-10, -10)
    grid[150:160, 150:160] = 0.02
    np.save(tmp_path / "h.npy", grid)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    sc = _load(tmp_path, '[world.terrain]\nheightmap = "h.npy"\nresolution_m = 0.1\n'
                         'origin_xy_m = [-10.0, -10.0]\n')
    assert Path(sc.world.terrain.heightmap) == (tmp_path / "h.npy").resolve()
