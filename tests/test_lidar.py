"""Ray-cast lidar: beam patterns, closed-form ranges, noise, dropouts, determinism, backends."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh
from pybullet_utils.bullet_client import BulletClient

from testbed.errors import ConfigError
from testbed.sensors import (
    MAX_BATCH,
    OS1_64,
    VLP16,
    EmbreeRayBackend,
    LidarPattern,
    LidarSensor,
    PyBulletRayBackend,
    add_static_objects,
    load_pattern,
    quat_to_matrix,
)
from testbed.world import WORLDS_DIR, build_static_objects, load_scenario

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _quat_yaw_pitch(yaw: float, pitch: float) -> np.ndarray:
    """xyzw of R = Rz(yaw) Ry(pitch)."""
    qz = np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
    qy = np.array([0, math.sin(pitch / 2), 0, math.cos(pitch / 2)])
    x1, y1, z1, w1 = qz
    x2, y2, z2, w2 = qy
    return np.array([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])


@pytest.fixture(scope="module")
def paper_scene():
    sc = load_scenario(WORLDS_DIR / "speed_bump.toml")
    return sc, build_static_objects(sc.world)


@pytest.fixture()
def client():
    c = BulletClient(connection_mode=pybullet.DIRECT)
    yield c
    c.disconnect()


def test_presets_match_the_datasheet_like_figures() -> None:
    assert VLP16.ray_count == 16 * 1800 and VLP16.rate_hz == 10 and VLP16.max_range_m == 100
    el = np.degrees(VLP16.elevations_rad())
    assert np.allclose(el, np.arange(-15, 16, 2), atol=1e-12)
    az = np.degrees(VLP16.azimuths_rad())
    assert np.allclose(np.diff(az), 0.2) and az[0] == -180.0 and az[-1] < 180.0
    assert OS1_64.channels == 64 and OS1_64.ray_count == 64 * 1024
    for p in (VLP16, OS1_64):
        d = p.directions()
        assert d.shape == (p.ray_count, 3)
        assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # column-major: ray k is channel k % channels
    d = VLP16.directions()
    assert np.allclose(np.degrees(np.arcsin(d[:16, 2])), el)
    assert VLP16.channel_of_ray()[17] == 1


def test_custom_pattern_from_toml_and_bad_files(tmp_path: Path) -> None:
    good = tmp_path / "p.toml"
    good.write_text('name = "mini"\nchannels = 3\nvertical_angles_deg = [-10.0, 0.0, 5.0]\n'
                    "columns = 90\nhorizontal_fov_deg = 90.0\nmax_range_m = 30.0\n")
    p = load_pattern(str(good))
    assert p.ray_count == 270 and np.allclose(np.degrees(p.elevations_rad()), [-10, 0, 5])
    assert np.degrees(p.azimuths_rad()).tolist() == pytest.approx(np.linspace(-45, 45, 90))
    bad = tmp_path / "bad.toml"
    bad.write_text("channels = 3\nvertical_angles_deg = [1.0]\n")
    with pytest.raises(ConfigError) as info:
        load_pattern(str(bad))
    assert info.value.field == "vertical_angles_deg" and str(bad) in str(info.value)
    bad.write_text("channels = 0\n")
    with pytest.raises(ConfigError, match="channels"):
        load_pattern(str(bad))
    with pytest.raises(ConfigError, match="unknown preset"):
        load_pattern("hdl64")
    assert load_pattern("vlp16") is VLP16


def test_flat_ground_ranges_match_closed_form(flat_ground) -> None:
    """At height h, a beam of elevation e < 0 hits flat ground at range h / sin(-e).
    Tolerance 0.1 mm (float32 rays)."""
    h = 1.2
    sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), rng=np.random.default_rng(0))
    cloud = sensor.scan(np.array([3.0, -2.0, h]), IDENTITY, 1.25)
    el = VLP16.elevations_rad()[cloud.ring]
    assert np.all(el < 0)  # upward beams miss
    assert len(cloud) == 8 * 1800  # every downward beam returns
    assert np.allclose(cloud.ranges_m, h / np.sin(-el), atol=1e-4)
    assert np.allclose(cloud.points_world[:, 2], 0.0, atol=1e-4)
    assert cloud.time_s == 1.25 and np.allclose(cloud.origin, [3.0, -2.0, h])
    horiz = np.hypot(cloud.points_world[:, 0] - 3.0, cloud.points_world[:, 1] + 2.0)
    assert np.allclose(horiz, h / np.tan(-el), atol=1e-4)


def test_pose_rotates_the_beams_into_the_world_frame(flat_ground) -> None:
    """Pitched down by 10 deg, the beam of elevation e looking forward hits at h / sin(10 - e)."""
    h, pitch = 1.0, math.radians(10.0)  # +pitch about y tilts +x downwards
    q = _quat_yaw_pitch(math.radians(30.0), pitch)
    assert np.allclose(quat_to_matrix(q) @ [1, 0, 0],
                       [math.cos(pitch) * math.cos(math.radians(30)),
                        math.cos(pitch) * math.sin(math.radians(30)), -math.sin(pitch)])
    sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), rng=np.random.default_rng(0))
    cloud = sensor.scan(np.array([0.0, 0.0, h]), q, 0.0)
    az = VLP16.azimuths_rad()
    forward = np.flatnonzero(np.isclose(az, 0.0))[0]  # column looking along sensor +x
    starts, dirs = sensor.rays(np.array([0.0, 0.0, h]), q)
    k = forward * 16 + np.arange(16)
    el = VLP16.elevations_rad()
    down = el - pitch < 0
    expect = h / np.sin(pitch - el[down])
    assert dirs.shape == (VLP16.ray_count, 3)
    hit, dist = sensor.backend.cast(starts[k], dirs[k], 99.7)  # the forward column
    assert hit.tolist() == down.tolist()
    assert np.allclose(dist[down] + VLP16.min_range_m, expect, atol=1e-4)
    assert len(cloud) > 0 and np.allclose(cloud.points_world[:, 2], 0.0, atol=1e-4)


def test_range_noise_is_gaussian_with_the_given_sigma(flat_ground) -> None:
    """Residuals against the exact range: mean within 4 standard errors of 0, std within 3 %."""
    sigma = 0.02
    backend = EmbreeRayBackend([flat_ground])
    sensor = LidarSensor(VLP16, backend, range_noise_std_m=sigma, rng=np.random.default_rng(5))
    cloud = sensor.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)
    exact = 1.0 / np.sin(-VLP16.elevations_rad()[cloud.ring])
    res = cloud.ranges_m - exact
    n = len(res)
    assert abs(res.mean()) < 4 * sigma / math.sqrt(n)
    assert res.std() == pytest.approx(sigma, rel=0.03)
    # points lie on their rays at the noisy range
    assert np.allclose(np.linalg.norm(cloud.points_world - cloud.origin, axis=1), cloud.ranges_m)


def test_dropouts_follow_the_probability(flat_ground) -> None:
    """Returned fraction within 5 binomial standard deviations of 1 - p."""
    p = 0.3
    sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), dropout_prob=p,
                         rng=np.random.default_rng(2))
    n_hit = 8 * 1800
    got = len(sensor.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0))
    sd = math.sqrt(n_hit * p * (1 - p))
    assert abs(got - n_hit * (1 - p)) < 5 * sd


def test_same_seed_same_cloud_different_seed_different(flat_ground) -> None:
    backend = EmbreeRayBackend([flat_ground])

    def cloud(seed: int):
        s = LidarSensor(VLP16, backend, range_noise_std_m=0.01, dropout_prob=0.1,
                        rng=np.random.default_rng(seed))
        return s.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)

    a, b, c = cloud(7), cloud(7), cloud(8)
    assert np.array_equal(a.points_world, b.points_world) and np.array_equal(a.ring, b.ring)
    assert len(a) != len(c) or not np.array_equal(a.points_world, c.points_world)


def _distance_to_edges(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Distance (k,) from each point to the nearest edge segment of the mesh."""
    a = mesh.vertices[mesh.edges_unique[:, 0]]
    b = mesh.vertices[mesh.edges_unique[:, 1]]
    ab = b - a
    t = np.einsum("kej,ej->ke", points[:, None, :] - a[None], ab) / np.einsum("ej,ej->e", ab, ab)
    closest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


def test_embree_and_pybullet_agree_on_the_paper_scene(paper_scene, client) -> None:
    """Same hit/miss and distances within 1 mm, from two poses of the paper scene (the start,
    and 2 m before the bump, yawed and pitched down across cones, curbs, poles).

    The one allowed exception is a ray that grazes a mesh edge (its hit point within 5 mm of
    an edge; at most 0.1 % of the rays): Bullet's triangle ray test accepts hits up to about
    1e-4 x the triangle's size outside its edges (~3 mm on the 28 m building faces)."""
    sc, objects = paper_scene
    add_static_objects(client, objects)
    pb = PyBulletRayBackend(client)
    em = EmbreeRayBackend(objects)
    scene = trimesh.util.concatenate([o.mesh for o in objects])
    sensor = LidarSensor(VLP16, em, rng=np.random.default_rng(0))
    poses = [(np.array([sc.start.x_m, sc.start.y_m, 1.0]), IDENTITY),
             (np.array([8.5, -1.5, 1.0]), _quat_yaw_pitch(0.2, math.radians(5.0)))]
    for pos, q in poses:
        starts, dirs = sensor.rays(pos, q)
        reach = VLP16.max_range_m - VLP16.min_range_m
        h_pb, d_pb = pb.cast(starts, dirs, reach)
        h_em, d_em = em.cast(starts, dirs, reach)
        assert h_pb.sum() > 0.8 * len(h_pb)
        both = h_pb & h_em
        gap = np.zeros(len(h_pb))
        gap[both] = np.abs(d_pb[both] - d_em[both])
        differ = (h_pb != h_em) | (gap >= 1e-3)
        assert np.all(np.isinf(d_pb[~h_pb])) and np.all(np.isinf(d_em[~h_em]))
        if differ.any():
            k = np.flatnonzero(differ)
            assert len(k) <= 1e-3 * len(h_pb), len(k)
            dist = np.where(h_pb[k], d_pb[k], d_em[k])
            pts = starts[k].astype(float) + dirs[k].astype(float) * dist[:, None]
            assert _distance_to_edges(pts, scene).max() < 5e-3
        assert np.abs(d_pb[both & ~differ] - d_em[both & ~differ]).max() < 1e-3


def test_pybullet_ignored_car_blocks_rays_but_returns_no_points(flat_ground, client) -> None:
    """A 'car' box below the sensor: not ignored, the low beams return points on it; ignored,
    those rays return nothing and every other ray returns the same point (1 mm)."""
    from testbed.world.meshes import StaticObject

    ground = StaticObject("ground", "ground", True, 0.0, flat_ground)
    add_static_objects(client, [ground])
    car_shape = client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.6, 0.4, 0.3])
    car = client.createMultiBody(baseMass=10.0, baseCollisionShapeIndex=car_shape,
                                 basePosition=[0.2, 0.0, 0.45])
    pattern = LidarPattern(channels=16, columns=360, min_range_m=0.0)
    origin = np.array([0.0, 0.0, 0.85])  # 0.1 m above the box top: rays start outside it
    starts = LidarSensor(pattern, PyBulletRayBackend(client), rng=np.random.default_rng(0))
    s_blind, d = starts.rays(origin, IDENTITY)
    reach = pattern.max_range_m
    h_blind, d_blind = PyBulletRayBackend(client).cast(s_blind, d, reach)
    h_ign, d_ign = PyBulletRayBackend(client, ignore_body_ids=[car]).cast(s_blind, d, reach)
    z_blind = s_blind[:, 2] + d[:, 2] * np.where(h_blind, d_blind, 0.0)
    on_car = h_blind & (z_blind > 0.1)
    assert on_car.sum() > 100  # the car is in view of the low beams
    assert not h_ign[on_car].any()
    assert np.array_equal(h_ign, h_blind & ~on_car)
    assert np.allclose(d_ign[h_ign], d_blind[h_ign], atol=1e-3)
    cloud = LidarSensor(pattern, PyBulletRayBackend(client, ignore_body_ids=[car]),
                        rng=np.random.default_rng(0)).scan(origin, IDENTITY, 0.0)
    assert len(cloud) == h_ign.sum() and np.all(cloud.points_world[:, 2] < 1e-3)


class _SpyClient:
    """Wraps a BulletClient and records the size of every rayTestBatch call."""

    def __init__(self, inner: BulletClient) -> None:
        self.inner = inner
        self.sizes: list[int] = []

    def rayTestBatch(self, ray_from, ray_to, **kw):  # noqa: N802 - pybullet's name
        self.sizes.append(len(ray_from))
        return self.inner.rayTestBatch(ray_from, ray_to, **kw)


def test_pybullet_batches_never_exceed_16383_rays(flat_ground, client) -> None:
    from testbed.world.meshes import StaticObject

    add_static_objects(client, [StaticObject("ground", "ground", True, 0.0, flat_ground)])
    spy = _SpyClient(client)
    sensor = LidarSensor(VLP16, PyBulletRayBackend(spy), rng=np.random.default_rng(0))
    cloud = sensor.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)
    assert max(spy.sizes) <= MAX_BATCH == 16_383 and sum(spy.sizes) == VLP16.ray_count
    assert len(cloud) == 8 * 1800  # no ray lost between batches
    small = LidarSensor(VLP16, PyBulletRayBackend(client, batch_size=1000),
                        rng=np.random.default_rng(0))
    assert np.allclose(small.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0).points_world,
                       cloud.points_world)
    with pytest.raises(ValueError):
        PyBulletRayBackend(client, batch_size=16_384)


def test_sensor_rejects_bad_arguments(flat_ground) -> None:
    backend = EmbreeRayBackend([flat_ground])
    with pytest.raises(TypeError):
        LidarSensor(VLP16, backend, rng=np.random.RandomState(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        LidarSensor(VLP16, backend, dropout_prob=1.0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        LidarSensor(VLP16, backend, range_noise_std_m=-0.1, rng=np.random.default_rng(0))


def test_bench_lidar_reports_both_backends() -> None:
    import argparse

    from testbed.bench import lidar

    parser = argparse.ArgumentParser()
    lidar.add_arguments(parser)
    args = parser.parse_args(["--scans", "1", "--pybullet-scans", "1", "--pattern", "vlp16"])
    out = lidar.run(args)
    for name in ("pybullet", "embree"):
        b = out["backends"][name]
        assert b["rays_per_s"] > 0 and b["raw_rays_per_s"] > 0 and b["points_per_scan"] > 20000


def test_paper_scene_bump_is_seen_only_after_a_while(paper_scene) -> None:
    """From the start (lidar 0.45 m ahead of the rear axle, 1 m up) no return lies on the bump;
    4 m further on, the bump returns points on its border and top."""
    sc, objects = paper_scene
    bump = sc.world.speed_bumps[0]
    sensor = LidarSensor(VLP16, EmbreeRayBackend(objects), rng=np.random.default_rng(0))

    def on_bump(x_m: float) -> int:
        cloud = sensor.scan(np.array([x_m, sc.start.y_m, 1.0]), IDENTITY, 0.0)
        p = cloud.points_world
        inside = ((np.abs(p[:, 0] - bump.x_m) <= bump.depth_m / 2)
                  & (np.abs(p[:, 1] - bump.y_m) <= bump.width_m / 2) & (p[:, 2] > 1e-3))
        return int(inside.sum())

    assert on_bump(sc.start.x_m + 0.45) == 0
    assert on_bump(sc.start.x_m + 4.45) > 20


def test_scenario_lidar_pattern_setting_loads(tmp_path: Path) -> None:
    sc = load_scenario(WORLDS_DIR / "speed_bump.toml")
    assert load_pattern(sc.run.lidar_pattern) is VLP16


def test_box_muller_noise_is_standard_normal_and_draws_a_fixed_count() -> None:
    """add_gaussian_f32 on 200,001 zeros (odd n): Kolmogorov-Smirnov distance to N(0, sigma)
    below 0.005 (the 1 % critical value at this n is 0.0036; seeded, so deterministic), mean
    within 4 standard errors, std within 1 %, the 3-sigma tail fraction within 5 binomial
    standard deviations of 0.27 %; it draws exactly ceil(n / 2) float64 uniforms."""
    from scipy import stats

    from testbed.sensors.lidar import add_gaussian_f32

    n, sigma = 200_001, 0.02
    rng = np.random.default_rng(11)
    values = np.zeros(n, dtype=np.float32)
    add_gaussian_f32(rng, values, sigma)
    assert values.dtype == np.float32 and np.all(np.isfinite(values))
    assert stats.kstest(values / sigma, "norm").statistic < 0.005
    assert abs(values.mean()) < 4 * sigma / math.sqrt(n)
    assert values.std() == pytest.approx(sigma, rel=0.01)
    p3 = 2 * stats.norm.sf(3.0)
    assert abs(np.mean(np.abs(values) > 3 * sigma) - p3) < 5 * math.sqrt(p3 * (1 - p3) / n)
    twin = np.random.default_rng(11)
    twin.random((n + 1) // 2)
    assert rng.random() == twin.random()  # same generator state afterwards
    # adds in place to what is there; n = 0 and n = 1 work
    base = np.arange(5, dtype=np.float32)
    add_gaussian_f32(np.random.default_rng(3), base, 1e-3)
    assert np.allclose(base, np.arange(5), atol=6e-3) and not np.array_equal(base, np.arange(5))
    for size in (0, 1):
        add_gaussian_f32(np.random.default_rng(3), np.zeros(size, dtype=np.float32), 1.0)


def test_point_cloud_layout_ring_and_ray_index(flat_ground) -> None:
    """float32 points, contiguous columns; ring and ray_index agree with the pattern; each point
    lies on its own ray (start + (range - min_range) * direction, 0.1 mm)."""
    sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), range_noise_std_m=0.01,
                         rng=np.random.default_rng(4))
    pos, q = np.array([1.0, 2.0, 1.1]), _quat_yaw_pitch(0.7, 0.05)
    cloud = sensor.scan(pos, q, 0.0)
    p = cloud.points_world
    assert p.dtype == np.float32 and p.shape == (len(cloud), 3) and p[:, 0].flags.c_contiguous
    assert cloud.ranges_m.dtype == np.float32 and np.all(np.diff(cloud.ray_index) > 0)
    assert np.array_equal(cloud.ring, VLP16.channel_of_ray()[cloud.ray_index])
    assert cloud.ring.dtype == np.int16
    starts, dirs = sensor.rays(pos, q)
    k = cloud.ray_index
    along = (cloud.ranges_m - VLP16.min_range_m)[:, None]
    assert np.allclose(p, starts[k] + along * dirs[k], atol=1e-4)


def test_rays_are_the_rotated_pattern_for_custom_patterns(flat_ground) -> None:
    """rays() = (origin + min_range * R d, R d) for every pattern direction d (1e-6, float32),
    for a custom pattern (explicit uneven channels, 120 deg field of view) and a tilted pose."""
    pattern = LidarPattern(channels=5, vertical_angles_deg=(-40.0, -7.5, 0.0, 3.0, 22.0),
                           columns=37, horizontal_fov_deg=120.0, min_range_m=0.45)
    sensor = LidarSensor(pattern, EmbreeRayBackend([flat_ground]), rng=np.random.default_rng(0))
    pos, q = np.array([-2.0, 4.0, 0.8]), _quat_yaw_pitch(2.5, -0.3)
    starts, dirs = sensor.rays(pos, q)
    expect = pattern.directions() @ quat_to_matrix(q).T
    assert starts.dtype == dirs.dtype == np.float32 and dirs.shape == (5 * 37, 3)
    assert np.allclose(dirs, expect, atol=1e-6)
    assert np.allclose(starts, pos + 0.45 * expect, atol=1e-6)


def test_backends_do_not_depend_on_the_memory_layout_of_the_rays(paper_scene, client) -> None:
    """Both backends return exactly the same answer for the sensor's C-ordered rays and for
    Fortran-ordered copies of them (any (N, 3) layout is accepted)."""
    sc, objects = paper_scene
    add_static_objects(client, objects)
    sensor = LidarSensor(VLP16, EmbreeRayBackend(objects), rng=np.random.default_rng(0))
    starts, dirs = sensor.rays(np.array([sc.start.x_m, sc.start.y_m, 1.0]), IDENTITY)
    assert starts.flags.c_contiguous and dirs.flags.c_contiguous
    reach = VLP16.max_range_m - VLP16.min_range_m
    for backend in (sensor.backend, PyBulletRayBackend(client)):
        h_c, d_c = backend.cast(starts, dirs, reach)
        h_f, d_f = backend.cast(np.asfortranarray(starts), np.asfortranarray(dirs), reach)
        assert h_c.sum() > 20_000
        assert np.array_equal(h_f, h_c) and np.array_equal(d_f, d_c)
