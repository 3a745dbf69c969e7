"""The rolling elevation map and 3D Lambda-Field mapper on exact synthetic scans.

Scans come from :mod:`testbed.mapping.synthetic` (analytic ray casting of a ground plane and
boxes, seeded Gaussian range noise), so the true surface is known exactly. Tolerances are stated
per assertion; the elevation quantum is 0.1 mm.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from testbed.errors import ConfigError
from testbed.mapping import LambdaFieldMapper, MapperConfig, MapSnapshot, intensity_per_m2
from testbed.mapping.snapshot import handed_over
from testbed.mapping.synthetic import BoxScene, ring_directions, scan

VLP16 = ring_directions(16, 1800)
DENSE = ring_directions(32, 1800, (-22.5, 22.5))
STEP_X = 2.05  # mid-cell 120 (x 2.0 .. 2.1): the face and the top of the step are in that cell


def drive(mapper, scene, rng, xs, *, noise=0.02, dirs=DENSE, y=0.0, extra=None, recenter=False):
    for x in xs:
        origin = (float(x), y, 1.0)
        d = (
            ring_directions(32, 1800, (-22.5, 22.5), yaw_rad=rng.uniform(0, 0.01))
            if dirs is None
            else dirs
        )
        pts = scan(scene, origin, d, rng, range_noise_std_m=noise)
        if extra is not None:
            pts = np.concatenate([pts, extra(rng)])
        mapper.update(pts, origin, robot_xy=origin[:2] if recenter else None)
    return mapper.snapshot()


# ------------------------------------------------------------------------------ intensity
def test_intensity_formula_and_finite_edge_cases() -> None:
    kw = {"error_area_m2": 1e-4, "wheel_radius_m": 0.25, "lambda_max_per_m2": 1e5}
    # check value of the notes: h = s = 1, p = 1 -> 6931.5 per m^2
    assert float(intensity_per_m2(1, 1, 0.30, **kw)) == pytest.approx(6931.47, abs=0.01)
    # severity p = |H| / R
    assert float(intensity_per_m2(1, 1, 0.10, **kw)) == pytest.approx(6931.47 * 0.4, abs=0.01)
    assert float(intensity_per_m2(3, 1, -0.10, **kw)) == pytest.approx(
        math.log(1 + 1 / 3) / 1e-4 * 0.4, rel=1e-12
    )
    # s = 0 < h: the finite cap times p; h = 0 (incl. never measured): exactly 0
    assert float(intensity_per_m2(0, 5, 0.15, **kw)) == pytest.approx(1e5 * 0.6, rel=1e-12)
    assert float(intensity_per_m2(0, 0, 0.15, **kw)) == 0.0
    assert float(intensity_per_m2(7, 0, 0.15, **kw)) == 0.0
    # the cap also bounds huge finite ratios; an undefined H counts as 0
    assert float(intensity_per_m2(1, 1e9, 0.5, **kw)) == pytest.approx(1e5, rel=1e-12)
    assert float(intensity_per_m2(1, 1, np.nan, **kw)) == 0.0
    grid = intensity_per_m2(
        np.array([[0, 1], [2, 0]]), np.array([[3, 0], [2, 0]]), np.full((2, 2), 0.3), **kw
    )
    assert np.all(np.isfinite(grid)) and grid.shape == (2, 2)


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        MapperConfig(resolution_m=0.0)
    with pytest.raises(ConfigError):
        MapperConfig(min_points_per_cell=0)
    with pytest.raises(ConfigError):
        MapperConfig(size_x_cells=10**5, size_y_cells=10**5)

    @dataclasses.dataclass
    class Robot:
        wheel_radius_m: float = 0.3

    assert MapperConfig.for_robot(Robot(), h_safe_m=0.04).wheel_radius_m == 0.3
    assert MapperConfig().cell_area_m2 == pytest.approx(0.01)


# -------------------------------------------------------------------------- flat / noise
@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_flat_road_is_safe_everywhere_observed(noise: float) -> None:
    rng = np.random.default_rng(11)
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    snap = drive(m, BoxScene(), rng, np.linspace(-3, 3, 25), noise=noise, dirs=VLP16)
    known = snap.known
    assert known.mean() > 0.3  # the VLP-16 rings over 25 scans cover a good part of the window
    assert np.all(snap.lambda_[known] == 0.0)
    assert np.all(snap.hazard_count == 0)
    # with 2 cm range noise the elevation error stays ~ 0.26 sigma vertically (<= 2 cm here)
    assert np.max(np.abs(snap.elevation_m[known])) < 0.02
    assert np.max(snap.height_diff_m) < 0.05


def test_stray_points_are_rejected_by_the_order_statistic() -> None:
    def strays(rng: np.random.Generator) -> np.ndarray:
        # 40 isolated returns up to 80 cm above the road, one per cell
        xy = rng.uniform(-9, 9, (40, 2))
        return np.column_stack([xy, rng.uniform(0.1, 0.8, 40)])

    rng = np.random.default_rng(5)
    robust = drive(
        LambdaFieldMapper(MapperConfig(), (0.0, 0.0)),
        BoxScene(),
        rng,
        np.linspace(-2, 2, 10),
        dirs=VLP16,
        extra=strays,
    )
    assert np.all(robust.lambda_ == 0.0)
    rng = np.random.default_rng(5)
    naive = drive(
        LambdaFieldMapper(MapperConfig(min_points_per_cell=1), (0.0, 0.0)),
        BoxScene(),
        rng,
        np.linspace(-2, 2, 10),
        dirs=VLP16,
        extra=strays,
    )
    assert np.count_nonzero(naive.lambda_) > 50  # plain max: every stray makes a hazard ring


def test_overhangs_above_the_robot_are_ignored() -> None:
    ceiling = BoxScene(((-30.0, 30.0, 1.0, 30.0, 2.5, 2.7),))  # a canopy 1.5 m above the lidar
    rng = np.random.default_rng(3)
    snap = drive(LambdaFieldMapper(MapperConfig(), (0, 0)), ceiling, rng, [0.0, 0.5, 1.0])
    assert snap.known.mean() > 0.2 and np.all(snap.lambda_ == 0.0)


# ------------------------------------------------------------------------------- a step
@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_step_is_hazardous_on_its_edge_cells_only(noise: float) -> None:
    step = BoxScene(((STEP_X, 30.0, -30.0, 30.0, 0.0, 0.15),))
    rng = np.random.default_rng(1)
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    snap = drive(m, step, rng, np.linspace(-8, -2, 30), noise=noise)
    _, ix_edge = snap.world_to_cell(np.array([STEP_X]), np.zeros(1))
    assert list(ix_edge) == [120]  # the edge cell: it holds the face and the step's top
    cols = np.arange(200)[None, :].repeat(200, 0)
    edge = cols == 120
    known = snap.known
    positive = snap.lambda_ > 0
    if noise == 0.0:
        assert not np.any(positive & ~edge)  # nothing off the edge
        assert np.all(snap.height_diff_m[known & (cols == 119)] < 0.05)  # foot of the face: safe
    else:
        # with noise a partially seen edge cell (its 2nd-highest point low on the face) can
        # flag the top cell behind it, and face points 2.5 sigma off land in the foot cell:
        # at most one cell off the edge, and rarely
        band = (cols >= 119) & (cols <= 121)
        assert not np.any(positive & ~band)
        assert np.count_nonzero(positive & ~edge) <= 0.05 * np.count_nonzero(positive)
    assert np.count_nonzero(known & edge) > 150
    # edge cells measured before their lower neighbour was known keep s = 1, h = 0 until they
    # are observed again: allow 5 %
    assert np.count_nonzero(positive & edge) >= 0.95 * np.count_nonzero(known & edge)
    # H on the edge is the step height (0.1 mm quantum + noise), the top is flat
    h_edge = snap.height_diff_m[known & edge]
    assert np.median(h_edge) == pytest.approx(0.15, abs=0.01)
    top = known & (cols >= 122) & (cols < 160)
    assert np.max(snap.height_diff_m[top]) < 0.05
    # the severity: p = 0.15 / 0.25 and lambda <= cap * p everywhere
    assert np.max(snap.lambda_) <= 1e5 * 0.7
    # cells never measured hazardous-and-safe: s = 0 < h gives exactly the cap times p
    only_h = edge & (snap.safe_count == 0) & (snap.hazard_count > 0)
    assert np.count_nonzero(only_h) > 0
    np.testing.assert_allclose(
        snap.lambda_[only_h], 1e5 * np.minimum(snap.height_diff_m[only_h] / 0.25, 1), rtol=1e-12
    )


def test_height_difference_definition_on_a_hand_built_cloud() -> None:
    m = LambdaFieldMapper(MapperConfig(size_x_cells=10, size_y_cells=10), (0.5, 0.5))
    # centred on (0.5, 0.5): origin (0, 0), cell [iy, ix] centre = (0.05 + 0.1 ix, 0.05 + 0.1 iy)
    assert m.origin_xy == pytest.approx((0.0, 0.0))
    heights = {(4, 4): 0.10, (4, 5): 0.02, (5, 4): 0.0, (7, 7): 0.3}
    pts = []
    for (iy, ix), z in heights.items():
        x, y = m.cell_center(iy, ix)
        pts += [(x - 0.02, y, z), (x + 0.02, y, z)]  # two points: the 2nd-highest is z
    m.update(np.array(pts), (0.0, 0.0, 1.0))
    H = m.height_diff_m
    # H = height above the lowest known neighbour (only the upper side of a step)
    assert H[4, 4] == pytest.approx(0.10, abs=1e-4)  # vs (5, 4) at 0.0
    assert H[4, 5] == pytest.approx(0.02, abs=1e-4)  # vs (5, 4), diagonal
    assert H[5, 4] == 0.0  # every known neighbour is higher
    assert np.isnan(H[7, 7])  # no known neighbour: no H, not measured
    assert not m.known[7, 7] and m.known[4, 4]
    assert m.hazard_count[4, 4] == 1 and m.safe_count[4, 4] == 0
    assert m.safe_count[5, 4] == 1 and m.safe_count[4, 5] == 1 and m.hazard_count.sum() == 1
    snap = m.snapshot()
    assert snap.height_diff_m[7, 7] == 0.0 and snap.lambda_[7, 7] == 0.0  # finite fill
    assert snap.lambda_[4, 4] == pytest.approx(1e5 * 0.10 / 0.25, rel=1e-3)
    # a single point in a cell is not an observation (min_points_per_cell = 2)
    x, y = m.cell_center(2, 2)
    m.update(np.array([[x, y, 0.5]]), (0.0, 0.0, 1.0))
    assert np.isnan(m.elevation_m[2, 2])


def test_running_max_and_measurements_accumulate() -> None:
    m = LambdaFieldMapper(MapperConfig(size_x_cells=10, size_y_cells=10), (0.5, 0.5))
    cells = [(4, 4), (4, 5)]
    for z44 in (0.0, 0.07, 0.03):  # the (4, 4) cell rises to 7 cm, then a lower reading
        pts = []
        for (iy, ix), z in zip(cells, (z44, 0.0), strict=True):
            x, y = m.cell_center(iy, ix)
            pts += [(x, y, z), (x, y, z)]
        m.update(np.array(pts), (0.0, 0.0, 1.0))
    assert m.elevation_m[4, 4] == pytest.approx(0.07, abs=1e-4)  # running max keeps 7 cm
    assert (m.safe_count[4, 4], m.hazard_count[4, 4]) == (1, 2)
    lam = m.lambda_[4, 4]
    assert lam == pytest.approx(math.log(1 + 2 / 1) / 1e-4 * 0.07 / 0.25, rel=2e-3)


def test_intensities_converge_as_scans_accumulate() -> None:
    # the robot approaches a 15 cm step (paper, fig. lambda-field t1..t3): the share of edge
    # cells whose event probability 1 - exp(-da lambda) is >= 0.99 grows and saturates
    step = BoxScene(((STEP_X, 30.0, -30.0, 30.0, 0.0, 0.15),))
    rng = np.random.default_rng(0)
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    cols = np.arange(200)[None, :]
    rows = np.arange(200)[:, None]
    edge = (cols == 120) & (np.abs(rows - 100) < 50)  # |y| < 5 m
    share = []
    for n, x in enumerate(np.linspace(-8.0, -1.0, 36), 1):
        d = ring_directions(16, 1800, yaw_rad=rng.uniform(0.0, 2 * math.pi / 1800))
        m.update(scan(step, (x, 0.0, 1.0), d, rng, range_noise_std_m=0.02), (x, 0.0, 1.0))
        if n % 6 == 0:
            q = -np.expm1(-m.config.cell_area_m2 * m.lambda_)
            share.append(float((q[edge] >= 0.99).mean()))
            assert np.all(
                m.lambda_[~edge & (np.abs(rows - 100) < 50) & ((cols < 118) | (cols > 121))] == 0
            )
    assert share[0] < 0.5  # far away: the edge is barely seen
    assert all(b >= a for a, b in itertools.pairwise(share))  # non-decreasing
    assert share[-1] >= 0.97


# ---------------------------------------------------------------------- rolling window
def test_recenter_keeps_data_of_cells_that_stay() -> None:
    scene = BoxScene(((3.05, 30.0, -30.0, 30.0, 0.0, 0.12), (-4.0, -3.8, 1.0, 1.2, 0.0, 2.0)))
    rng = np.random.default_rng(4)
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    a = drive(m, scene, rng, np.linspace(-2, 0, 6))
    m.recenter(2.34, -1.27)
    b = m.snapshot()
    assert b.origin_xy == pytest.approx((2.3 - 10.0, -1.3 - 10.0))
    # compare the cells present in both windows by world position
    xa, ya = a.cell_centers()
    iy, ix = b.world_to_cell(xa, ya)
    both = b.inside(iy, ix)
    for name in ("elevation_m", "safe_count", "hazard_count", "known"):
        np.testing.assert_array_equal(getattr(a, name)[both], getattr(b, name)[iy[both], ix[both]])
    # H and lambda are unchanged except next to the window edges (neighbours dropped)
    inner = both & b.inside(iy - 1, ix - 1) & b.inside(iy + 1, ix + 1)
    np.testing.assert_array_equal(a.lambda_[inner], b.lambda_[iy[inner], ix[inner]])
    np.testing.assert_array_equal(a.height_diff_m[inner], b.height_diff_m[iy[inner], ix[inner]])
    # entering cells are unknown
    entered = np.ones(b.shape, bool)
    entered[iy[both], ix[both]] = False
    assert entered.any() and not b.known[entered].any() and np.all(b.lambda_[entered] == 0)
    # update(robot_xy=...) recentres, and moving back cannot resurrect dropped cells
    m.update(np.zeros((0, 3)), (0, 0, 1), robot_xy=(0.0, 0.0))
    assert m.origin_xy == pytest.approx(a.origin_xy)


def test_world_cell_conversions_agree() -> None:
    m = LambdaFieldMapper(MapperConfig(), (12.34, -5.67))
    snap = m.snapshot()
    assert snap.origin_xy == pytest.approx(m.origin_xy)
    rng = np.random.default_rng(0)
    x = rng.uniform(-20, 40, 500)
    y = rng.uniform(-20, 10, 500)
    iy, ix = m.world_to_cell(x, y)
    iy2, ix2 = snap.world_to_cell(x, y)
    np.testing.assert_array_equal(iy, iy2)
    np.testing.assert_array_equal(ix, ix2)
    cx, cy = m.cell_center(iy, ix)
    assert np.all(np.abs(cx - x) <= 0.05 + 1e-9) and np.all(np.abs(cy - y) <= 0.05 + 1e-9)
    assert snap.extent_xy[1] - snap.extent_xy[0] == pytest.approx(20.0)


def test_snapshot_is_an_immutable_copy_and_deterministic() -> None:
    step = BoxScene(((STEP_X, 30.0, -30.0, 30.0, 0.0, 0.15),))
    snaps = []
    for _ in range(2):
        m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
        snaps.append(drive(m, step, np.random.default_rng(9), [-6.0, -5.0]))
    a, b = snaps
    for name in ("lambda_", "height_diff_m", "elevation_m", "safe_count", "hazard_count", "known"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not getattr(a, name).flags.writeable
        assert np.all(np.isfinite(getattr(a, name)))
    with pytest.raises(ValueError):
        a.lambda_[0, 0] = 1.0
    before = a.lambda_.copy()
    drive(m, step, np.random.default_rng(10), [-4.0])
    np.testing.assert_array_equal(a.lambda_, before)
    assert a.scan_count == 2


def test_bad_input() -> None:
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    with pytest.raises(ValueError):
        m.update(np.zeros((5, 2)), (0, 0, 1))
    with pytest.raises(ValueError):
        m.update(np.zeros((5, 3)), (0, np.nan, 1))
    with pytest.raises(ValueError):
        LambdaFieldMapper(MapperConfig(), (np.inf, 0.0))
    # non-finite points are ignored, not propagated
    pts = np.array([[np.nan, 0, 0], [0, np.inf, 0], [0.01, 0.01, np.nan], [0.02, 0.02, 0.0]] * 2)
    upd = m.update(pts, (0, 0, 1))
    assert upd.points_used == 2 and np.all(np.isfinite(m.snapshot().elevation_m))


def test_pole_and_unknown_cells() -> None:
    pole = BoxScene(((3.05, 3.25, -0.05, 0.15, 0.0, 3.0),))  # faces mid-cell
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    snap = drive(m, pole, np.random.default_rng(6), np.linspace(-4, 0, 10))
    iy, ix = snap.world_to_cell(3.07, 0.05)  # the cell holding the pole's front face
    assert snap.known[iy, ix] and snap.lambda_[iy, ix] == pytest.approx(1e5)  # p = 1, s = 0
    hazard = snap.lambda_ > 0
    xs, ys = snap.cell_centers()
    # only the pole's own cells, plus at most one cell in front of its faces (2 cm range noise
    # puts a few face points 2.5 sigma forward, into the foot cell)
    near = (np.abs(xs - 3.15) < 0.21) & (np.abs(ys - 0.05) < 0.21)
    assert not np.any(hazard & ~near)
    # the pole's shadow stays unknown (and reads lambda = 0, H = 0: only `known` tells)
    assert isinstance(snap, MapSnapshot)
    iy0, ix0 = snap.world_to_cell(4.0, 0.05)
    assert not snap.known[iy0, ix0]
    assert snap.lambda_[iy0, ix0] == 0.0 and snap.height_diff_m[iy0, ix0] == 0.0


def test_seed_flat_ground_is_opt_in_and_never_overrides_observations() -> None:
    m = LambdaFieldMapper(MapperConfig(), (0.0, 0.0))
    step = BoxScene(((STEP_X, 30.0, -30.0, 30.0, 0.0, 0.15),))
    drive(m, step, np.random.default_rng(8), [0.0])
    before = m.snapshot()
    iy, ix = before.world_to_cell(0.0, 0.0)
    assert not before.known[iy, ix]  # under the lidar: never seen
    n = m.seed_flat_ground((0.0, 0.0), 3.0)
    after = m.snapshot()
    xs, ys = after.cell_centers()
    disk = np.hypot(xs, ys) <= 3.0
    assert n == np.count_nonzero(disk & ~before.known) and n > 500
    assert np.all(after.known[disk]) and np.all(after.lambda_[disk & ~before.known] == 0)
    # observed cells are untouched (same counts and elevation), the step edge stays hazardous
    obs = before.known
    np.testing.assert_array_equal(after.safe_count[obs], before.safe_count[obs])
    np.testing.assert_array_equal(after.elevation_m[obs], before.elevation_m[obs])
    assert np.count_nonzero(after.lambda_ > 0) >= np.count_nonzero(before.lambda_ > 0)
    with pytest.raises(ValueError):
        m.seed_flat_ground((0.0, 0.0), -1.0)


def test_min_known_neighbours_defers_measurements() -> None:
    cfg = MapperConfig(size_x_cells=10, size_y_cells=10, min_known_neighbours=2)
    m = LambdaFieldMapper(cfg, (0.5, 0.5))

    def cloud(cells: dict) -> np.ndarray:
        pts = []
        for (iy, ix), z in cells.items():
            x, y = m.cell_center(iy, ix)
            pts += [(x, y, z), (x, y, z)]
        return np.array(pts)

    m.update(cloud({(4, 4): 0.1, (4, 5): 0.0}), (0, 0, 1))  # each has one known neighbour
    assert m.safe_count.sum() == 0 and m.hazard_count.sum() == 0
    m.update(cloud({(4, 4): 0.1, (5, 4): 0.0}), (0, 0, 1))  # now (4, 4) has two
    # (4, 4) now has (4, 5) and (5, 4); (5, 4) has (4, 4) and (4, 5) (diagonal)
    assert m.hazard_count[4, 4] == 1 and m.safe_count[4, 4] == 0
    assert m.safe_count[5, 4] == 1 and m.hazard_count[5, 4] == 0
    assert m.safe_count[4, 5] == 0  # not observed in the second scan


def test_known_at_looks_up_world_points_and_is_false_off_the_window() -> None:
    known = np.zeros((4, 5), bool)
    known[1, 2] = True  # the cell [x 1.2-1.3) x [y 0.1-0.2) with the origin at (1.0, 0.0)
    snap = MapSnapshot.synthetic(np.zeros((4, 5)), 0.0, resolution_m=0.1, origin_xy=(1.0, 0.0),
                                 known=known)
    x = np.array([1.25, 1.25, 1.35, 0.95, 1.25])
    y = np.array([0.15, 0.05, 0.15, 0.15, 0.45])
    assert snap.known_at(x, y).tolist() == [True, False, False, False, False]


def test_derive_shares_what_it_keeps_and_copies_what_it_may_not_take() -> None:
    lam = np.arange(12.0).reshape(3, 4)
    snap = MapSnapshot.synthetic(lam, 0.05, origin_xy=(1.0, 2.0))
    given = np.full((3, 4), 7.0)  # writable: its owner could change it later, so copied
    taken = handed_over(np.full((3, 4), 0.2))  # handed over: taken as it is
    out = snap.derive(origin_xy=(3, 4), lambda_=given, height_diff_m=taken)
    assert out.origin_xy == (3.0, 4.0) and out.resolution_m == snap.resolution_m
    given[0, 0] = -1.0
    assert out.lambda_[0, 0] == 7.0 and not out.lambda_.flags.writeable
    assert out.height_diff_m is taken
    for name in ("elevation_m", "safe_count", "hazard_count", "known"):
        assert getattr(out, name) is getattr(snap, name)  # shared, read-only
    np.testing.assert_array_equal(snap.lambda_, lam)  # the original is unchanged
    # a window: views of the read-only arrays, no copy, the origin moved
    part = snap.derive(origin_xy=(1.1, 2.1), **{n: getattr(snap, n)[1:, 1:] for n in (
        "lambda_", "height_diff_m", "elevation_m", "safe_count", "hazard_count", "known")})
    assert part.shape == (2, 3) and np.shares_memory(part.lambda_, snap.lambda_)
    ints = snap.derive(safe_count=handed_over(np.ones((3, 4))))  # float for an int field
    assert ints.safe_count.dtype == np.int64  # copied into the field's dtype
    with pytest.raises(ValueError, match="known has shape"):
        snap.derive(known=np.ones((2, 2), bool))
    with pytest.raises(TypeError, match="unknown arrays"):
        snap.derive(lambda_x=lam)
