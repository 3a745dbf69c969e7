"""The lidar's compiled (numba) path against its numpy path and against closed forms.

Both paths draw the same numbers; the clouds agree within float32 rounding (tolerances stated per
test). The kernels' own log, sine and cosine are checked against float64 numpy.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from testbed.sensors import VLP16, EmbreeRayBackend, LidarPattern, LidarSensor
from testbed.sensors import lidar as lidar_module
from testbed.sensors.lidar import box_muller_uniforms
from testbed.world import WORLDS_DIR, build_static_objects, load_scenario

kernels = pytest.importorskip("testbed.sensors.lidar_kernels")

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def paper_backend():
    sc = load_scenario(WORLDS_DIR / "speed_bump.toml")
    return sc, EmbreeRayBackend(build_static_objects(sc.world))


def _pair(seed: int, backend, **kw) -> tuple[LidarSensor, LidarSensor]:
    """A numba and a numpy sensor with generators of the same seed."""
    return (LidarSensor(VLP16, backend, rng=np.random.default_rng(seed), use_numba=True, **kw),
            LidarSensor(VLP16, backend, rng=np.random.default_rng(seed), use_numba=False, **kw))


def _assert_same_returns(a: tuple, b: tuple) -> None:
    """Same mask exactly; ranges within one float32 ulp of the range plus 1e-7 m (the noise
    values differ by < 1e-6 sigma, which can move a sum across a rounding boundary); points
    within that range difference plus 2 ulp of the coordinate (unit directions)."""
    (mask_a, r_a, p_a), (mask_b, r_b, p_b) = a, b
    assert np.array_equal(mask_a, mask_b)
    assert r_a.dtype == r_b.dtype == np.float32 and p_a.dtype == p_b.dtype == np.float32
    dr = np.abs(r_a.astype(float) - r_b)
    assert np.all(dr <= np.spacing(np.maximum(r_a, r_b)) + 1e-7)
    dp = np.abs(p_a.astype(float) - p_b)
    assert np.all(dp <= dr[:, None] + 2 * np.spacing(np.abs(p_b)) + 1e-7)


@pytest.mark.parametrize(("noise", "dropout"), [(0.0, 0.0), (0.01, 0.0), (0.02, 0.3)])
def test_both_paths_give_the_same_returns_on_the_paper_scene(paper_backend, noise, dropout):
    """Two poses of the paper scene, the backend's answer fed to both paths: equal masks, ranges
    and points within float32 rounding (see _assert_same_returns), same generator state after."""
    sc, backend = paper_backend
    a, b = _pair(3, backend, range_noise_std_m=noise, dropout_prob=dropout)
    reach = VLP16.max_range_m - VLP16.min_range_m
    for pos in (np.array([sc.start.x_m, sc.start.y_m, 1.0]), np.array([8.5, -1.5, 1.0])):
        starts_a, dirs_a = a.rays(pos, IDENTITY)
        starts_b, dirs_b = b.rays(pos, IDENTITY)
        # float32 products of the same table: equal up to 1 ulp (|coordinate| < 100 m)
        assert np.allclose(starts_a, starts_b, rtol=0, atol=1e-5)
        assert np.allclose(dirs_a, dirs_b, rtol=0, atol=1.2e-7)
        hit, dist = backend.cast(starts_b, dirs_b, reach)
        out_a = a.returns_points(hit, dist, pos)
        out_b = b.returns_points(hit, dist, pos)
        _assert_same_returns(out_a, out_b)
        assert out_a[2].shape == (int(out_a[0].sum()), 3) and out_a[2][:, 0].flags.c_contiguous
    assert a.rng.random() == b.rng.random()


def test_both_paths_scan_the_same_cloud(flat_ground) -> None:
    """Full scans on flat ground (no grazing rays: the same hits from rays 1 ulp apart), noise
    and dropouts, same seed: the same cloud within float32 rounding; the noisy ranges of the
    compiled path scatter about the exact range h / sin(-e) with the given sigma (std within
    3 %)."""
    sigma = 0.02
    a, b = _pair(9, EmbreeRayBackend([flat_ground]), range_noise_std_m=sigma, dropout_prob=0.1)
    pos = np.array([2.0, -1.0, 1.3])
    ca, cb = a.scan(pos, IDENTITY, 0.5), b.scan(pos, IDENTITY, 0.5)
    _assert_same_returns((ca.ray_mask, ca.ranges_m, ca.points_world),
                         (cb.ray_mask, cb.ranges_m, cb.points_world))
    exact = 1.3 / np.sin(-VLP16.elevations_rad()[ca.ring])
    assert (ca.ranges_m - exact).std() == pytest.approx(sigma, rel=0.03)
    assert ca.time_s == 0.5 and np.array_equal(ca.origin, pos)


def test_draws_follow_the_documented_contract(flat_ground) -> None:
    """A scan draws rng.random(hits, float32) for dropouts, then rng.random(ceil(n / 2)) for
    the noise: a twin generator making exactly these calls ends in the same state; the dropped
    rays are those whose uniform is < p (compared with the twin's draws)."""
    p = 0.25
    for use_numba in (True, False):
        sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), range_noise_std_m=0.01,
                             dropout_prob=p, rng=np.random.default_rng(21), use_numba=use_numba)
        cloud = sensor.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)
        twin = np.random.default_rng(21)
        hits = 8 * 1800  # every downward beam hits the ground
        drops = twin.random(hits, dtype=np.float32)
        twin.random((len(cloud) + 1) // 2)
        assert len(cloud) == int(np.count_nonzero(drops >= p))
        assert sensor.rng.random() == twin.random()
        hit_rays = np.flatnonzero(VLP16.elevations_rad()[VLP16.channel_of_ray()] < 0)
        assert np.array_equal(cloud.ray_index, hit_rays[drops >= p])


def test_kernel_noise_is_box_muller_of_the_split_uniforms() -> None:
    """gaussian_f32 against float64 Box-Muller of the same uniforms (box_muller_uniforms): every
    value within 1e-6 sigma (bounds: radius within 2 ulp, sine and cosine within 2e-7, and
    |noise| <= 5.77 sigma); odd n leaves the spare slot, n = 0 and 1 work."""
    rng = np.random.default_rng(4)
    for n in (0, 1, 2, 7, 100_001):
        m = (n + 1) // 2
        u = rng.random(m)
        out = np.full(2 * m, np.nan, dtype=np.float32)
        kernels.gaussian_f32(u, n, 0.5, out)
        x, t = box_muller_uniforms(u)
        radius = 0.5 * np.sqrt(-2.0 * np.log(x.astype(float)))
        exact = np.concatenate([radius * np.cos(2 * np.pi * t.astype(float)),
                                radius * np.sin(2 * np.pi * t.astype(float))])[:n]
        assert np.all(np.abs(out[:n] - exact) <= 0.5e-6)


def test_box_muller_uniforms_are_exact_24_bit_splits() -> None:
    """The two uniforms of u = k 2^-53 are 1 - (k >> 29) 2^-24 and ((k >> 5) & (2^24 - 1))
    2^-24, exactly (integer arithmetic as the reference), including the ends 0 and 1 - 2^-53."""
    k = np.concatenate([np.random.default_rng(2).integers(0, 2**53, 10_000, dtype=np.int64),
                        [0, 2**53 - 1, 2**29 - 1, 2**29]])
    x, t = box_muller_uniforms(k * 2.0**-53)
    assert x.dtype == t.dtype == np.float32
    assert np.array_equal(x, 1.0 - (k >> 29) * 2.0**-24)
    assert np.array_equal(t, ((k >> 5) & (2**24 - 1)) * 2.0**-24)
    assert x.min() > 0 and x.max() == 1.0 and t.max() < 1.0


def test_kernel_log_sine_and_cosine_on_every_fourth_uniform() -> None:
    """ln_f32 within 2 float32 ulp of float64 ln, cos/sin 2 pi t within 2e-7 absolute, on all
    2^22 float32 values j 2^-22 (and 2^-24 .. 2^-22, the smallest inputs)."""
    import numba

    @numba.njit
    def evaluate(x, t, ln, cos, sin):
        for i in range(len(x)):
            ln[i] = kernels.ln_f32(x[i])
            cos[i], sin[i] = kernels.cos_sin_2pi_f32(t[i])

    j = np.arange(1, 2**22 + 1, dtype=np.float64)
    x = np.concatenate([[2.0**-24, 2.0**-23, 3 * 2.0**-24], j * 2.0**-22]).astype(np.float32)
    t = (x - np.float32(2.0**-24)).astype(np.float32)  # [0, 1) including 0
    ln, cos, sin = (np.empty_like(x) for _ in range(3))
    evaluate(x, t, ln, cos, sin)
    ref = np.log(x.astype(float))
    nonzero = ref != 0
    ulp = np.spacing(np.abs(ref[nonzero]).astype(np.float32))
    assert np.all(np.abs(ln[nonzero] - ref[nonzero]) <= 2 * ulp)
    assert ln[~nonzero].tolist() == [0.0]  # ln 1
    assert np.abs(cos - np.cos(2 * np.pi * t.astype(float))).max() < 2e-7
    assert np.abs(sin - np.sin(2 * np.pi * t.astype(float))).max() < 2e-7


def test_no_returns_and_all_returns(flat_ground) -> None:
    """A pattern that only looks up returns an empty cloud on both paths (with noise: no draws
    for the noise); one that only looks down returns every ray, in ray order."""
    up = LidarPattern(channels=4, vertical_min_deg=5.0, vertical_max_deg=20.0, columns=90)
    down = LidarPattern(channels=4, vertical_min_deg=-40.0, vertical_max_deg=-10.0, columns=90)
    backend = EmbreeRayBackend([flat_ground])
    for use_numba in (True, False):
        rng = np.random.default_rng(1)
        s = LidarSensor(up, backend, range_noise_std_m=0.01, rng=rng, use_numba=use_numba)
        cloud = s.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)
        assert len(cloud) == 0 and cloud.points_world.shape == (0, 3)
        assert rng.random() == np.random.default_rng(1).random()
        s = LidarSensor(down, backend, rng=np.random.default_rng(1), use_numba=use_numba)
        cloud = s.scan(np.array([0.0, 0.0, 1.0]), IDENTITY, 0.0)
        assert len(cloud) == down.ray_count and np.array_equal(cloud.ray_index,
                                                                np.arange(down.ray_count))
        el = down.elevations_rad()[cloud.ring]
        assert np.allclose(cloud.ranges_m, 1.0 / np.sin(-el), atol=1e-5)


def test_use_numba_switch(flat_ground, monkeypatch) -> None:
    """Default: the kernels when numba is importable; True without numba raises ImportError,
    None then falls back to numpy."""
    backend = EmbreeRayBackend([flat_ground])
    assert LidarSensor(VLP16, backend, rng=np.random.default_rng(0)).use_numba
    assert not LidarSensor(VLP16, backend, rng=np.random.default_rng(0),
                           use_numba=False).use_numba
    monkeypatch.setattr(lidar_module, "NUMBA_AVAILABLE", False)
    with pytest.raises(ImportError):
        LidarSensor(VLP16, backend, rng=np.random.default_rng(0), use_numba=True)
    assert not LidarSensor(VLP16, backend, rng=np.random.default_rng(0)).use_numba


def test_sensor_works_when_numba_cannot_be_imported() -> None:
    """In a fresh interpreter where ``import numba`` fails, the package imports, reports
    NUMBA_AVAILABLE False and scans with the numpy path (flat ground from 1 m: every downward
    beam returns at 1 / sin(-e), 0.1 mm)."""
    code = """
import sys
sys.modules["numba"] = None  # import numba raises ImportError
import numpy as np, trimesh
from testbed.sensors import VLP16, EmbreeRayBackend, LidarSensor, lidar
box = trimesh.creation.box(extents=[400.0, 400.0, 1.0]); box.apply_translation([0, 0, -0.5])
s = LidarSensor(VLP16, EmbreeRayBackend([box]), range_noise_std_m=0.0,
                rng=np.random.default_rng(0))
c = s.scan(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), 0.0)
el = VLP16.elevations_rad()[c.ring]
assert not lidar.NUMBA_AVAILABLE and not s.use_numba and len(c) == 8 * 1800
assert np.allclose(c.ranges_m, 1.0 / np.sin(-el), atol=1e-4)
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


@pytest.mark.parametrize("columns", [1, 3, 37])
def test_both_paths_agree_when_the_rays_do_not_fill_whole_blocks(flat_ground, columns) -> None:
    """5 uneven channels x 1, 3 or 37 columns (5, 15, 185 rays: none a multiple of the kernel's
    8-ray block, the first below one block), pitched down so that some rays hit: equal masks,
    ranges and points within float32 rounding (as above), with noise and dropouts."""
    assert kernels.BLOCK == 8
    pattern = LidarPattern(channels=5, vertical_angles_deg=(-40.0, -7.5, 0.0, 3.0, 22.0),
                           columns=columns, horizontal_fov_deg=120.0, min_range_m=0.45)
    backend = EmbreeRayBackend([flat_ground])
    pitch = 0.4  # +pitch about y tilts +x downwards: the forward rays of 3 deg and 0 deg hit
    q = np.array([0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2)])
    pos = np.array([-2.0, 4.0, 0.8])
    a, b = (LidarSensor(pattern, backend, range_noise_std_m=0.01, dropout_prob=0.2,
                        rng=np.random.default_rng(6), use_numba=flag) for flag in (True, False))
    ca, cb = a.scan(pos, q, 0.0), b.scan(pos, q, 0.0)
    assert 0 < len(cb) < pattern.ray_count or columns == 1
    _assert_same_returns((ca.ray_mask, ca.ranges_m, ca.points_world),
                         (cb.ray_mask, cb.ranges_m, cb.points_world))


def test_kernel_rejects_a_wrong_return_count(flat_ground) -> None:
    """The outputs are sized by n: a count that does not match the mask raises ValueError
    (no write past the arrays), as do non-contiguous or mismatched inputs; the sensor makes
    strided inputs contiguous (ranges exactly float32(distance + min_range) without noise)."""
    sensor = LidarSensor(VLP16, EmbreeRayBackend([flat_ground]), rng=np.random.default_rng(0))
    pos = np.array([0.0, 0.0, 1.0])
    starts, dirs = sensor.rays(pos, IDENTITY)
    hit, dist = sensor.backend.cast(starts, dirs, 99.7)
    none = np.empty(0, dtype=np.float32)
    for n in (int(hit.sum()) - 1, int(hit.sum()) + 1):
        with pytest.raises(ValueError, match="number of returns"):
            kernels.returns_points(hit, dist, dirs, pos, VLP16.min_range_m, none, 0.0,
                                   np.empty(0), n, 0.0)
    n = int(hit[::2].sum())  # strided inputs would be read wrongly by the blocks: refused
    with pytest.raises(ValueError, match="C-contiguous"):
        kernels.returns_points(hit[::2], dist[::2], dirs[::2], pos, VLP16.min_range_m, none,
                               0.0, np.empty(0), n, 0.0)
    with pytest.raises(ValueError, match="do not match"):
        kernels.returns_points(hit, dist[:-1], dirs, pos, VLP16.min_range_m, none, 0.0,
                               np.empty(0), int(hit.sum()), 0.0)
    # through the sensor, any layout is made contiguous first: the same returns
    mask, ranges, _ = sensor.returns_points(np.repeat(hit, 2)[::2], np.repeat(dist, 2)[::2],
                                            pos)
    assert np.array_equal(mask, hit) and np.array_equal(ranges, (dist[hit] + 0.3).astype(
        np.float32))
