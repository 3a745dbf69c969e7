"""Roads along a centre line (testbed/world/road.py), [route] lane = K, the curved worlds, and the
straight road's geometry unchanged by them."""

from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path

import numpy as np
import pytest
from scenario_text import MINIMAL, write_scenario

from testbed.errors import ConfigError
from testbed.sim.static_objects import shape_kind
from testbed.world import (
    WORLDS_DIR,
    build_static_objects,
    combined_mesh,
    load_scenario,
    obstacle_at,
    terrain_height_m,
)
from testbed.world.geometry import to_local
from testbed.world.road import ARC_TOLERANCE_M, Arc, Leg, centerline_of
from testbed.world.schema import (
    EMBED_DEPTH_M,
    ForbiddenArea,
    RoadConfig,
    WorldConfig,
    points_in_polygon,
)

CURVED = ["corner_bump", "s_curve"]

# A 90 deg left corner (the corner_bump road without its bump), and an S of two 40 deg bends.
CORNER = RoadConfig(centerline_xy=((-8.0, 0.045), (12.045, 0.045), (12.045, 30.0)),
                    corner_radius_m=9.0, lane_width_m=3.09, sidewalk_width_m=1.5)
S_ROAD = RoadConfig(centerline_xy=((-8.0, 0.0), (10.0, 0.0), (20.7, 9.0), (42.0, 9.0)),
                    corner_radius_m=9.0, lane_count=3, lane_width_m=2.5, curb_edge_run_m=0.03,
                    sidewalk_width_m=1.0)
# Two 120 deg turns whose radius is only 5 cm larger than the half width + curb + sidewalk.
TIGHT = RoadConfig(centerline_xy=((0.0, 0.0), (20.0, 0.0), (10.0, 17.32), (30.0, 25.0)),
                   corner_radius_m=5.2, curb_edge_run_m=0.03)


def _world(road: RoadConfig, lanes: tuple[int, ...] = ()) -> WorldConfig:
    line = centerline_of(road)
    band = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    pts = np.vstack([line.offset(-band), line.offset(band)])
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    return WorldConfig(x_min_m=float(lo[0]), x_max_m=float(hi[0]), y_min_m=float(lo[1]),
                       y_max_m=float(hi[1]), road=road,
                       forbidden_areas=tuple(ForbiddenArea(lane=k) for k in lanes))


# --- the straight form, unchanged -------------------------------------------------------------

def _straight_worlds() -> list[WorldConfig]:
    paper = RoadConfig(x_start_m=-10.0, x_end_m=45.0, center_y_m=0.045, lane_count=2,
                       lane_width_m=3.09, curb_height_m=0.13, curb_width_m=0.15,
                       sidewalk_width_m=2.26)
    other = RoadConfig(x_start_m=-3.0, x_end_m=17.5, center_y_m=-0.7, lane_count=3,
                       lane_width_m=2.8, curb_height_m=0.1, curb_width_m=0.2,
                       curb_edge_run_m=0.03, sidewalk_width_m=0.0)
    return [
        WorldConfig(x_min_m=-10.0, x_max_m=45.0, y_min_m=-9.0, y_max_m=9.0, road=paper,
                    forbidden_areas=(ForbiddenArea(lane=1),)),
        WorldConfig(x_min_m=-5.0, x_max_m=20.0, y_min_m=-8.0, y_max_m=8.0, road=other,
                    forbidden_areas=(ForbiddenArea(lane=0), ForbiddenArea(lane=2))),
    ]


def _fingerprint(world: WorldConfig) -> str:
    """Everything the straight road produces: its slabs, every mesh's vertices and faces, the
    lane polygons and ranges, drivable and forbidden masks, heights and names on a grid."""
    h = hashlib.sha256()
    road = world.road
    assert road is not None
    h.update(repr(road.generated_slabs()).encode())
    for o in build_static_objects(world):
        h.update(f"{o.name}|{o.kind}|{o.traversable}|{o.height_m!r}".encode())
        h.update(np.ascontiguousarray(o.mesh.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(o.mesh.faces, dtype=np.int64).tobytes())
    for lane in range(road.lane_count):
        h.update(np.ascontiguousarray(world.lane_polygon(lane), dtype=np.float64).tobytes())
        h.update(repr((road.lane_y_range(lane), road.lane_center_y(lane))).encode())
    gx, gy = np.meshgrid(np.linspace(world.x_min_m - 1, world.x_max_m + 1, 200),
                         np.linspace(world.y_min_m - 1, world.y_max_m + 1, 200))
    for arr in (world.drivable_mask(gx, gy), world.forbidden_mask(gx, gy)):
        h.update(np.ascontiguousarray(arr, dtype=bool).tobytes())
    h.update(np.ascontiguousarray(terrain_height_m(world, gx, gy)).tobytes())
    h.update("".join(obstacle_at(world, gx, gy).ravel().tolist()).encode())
    return h.hexdigest()


def test_straight_road_bit_identical_to_before_centre_lines() -> None:
    """Hashes computed by this fingerprint at commit 80bf172, before roads had centre lines
    (the shipped worlds and the paper's results depend on the straight form). Should a trimesh
    or numpy upgrade change mesh bytes, the old-formula test below still pins the geometry."""
    got = [_fingerprint(w) for w in _straight_worlds()]
    assert got == ["da4579afab41e3a61b78e34ca90522343b1615ca0c10af562002d79164373124",
                   "0c55c6b038a11679d17b62e047d9607cfd1f7ff894969a26ea14410b1ef9783a"]


def test_straight_road_matches_the_old_formulas() -> None:
    for world in _straight_worlds():
        r = world.road
        assert r is not None and not r.has_centerline
        hw, length, xc = r.half_width_m, r.x_end_m - r.x_start_m, (r.x_start_m + r.x_end_m) / 2
        slabs = r.generated_slabs()
        assert [s.name for _, s in slabs] == (
            ["curb_right", "sidewalk_right", "curb_left", "sidewalk_left"]
            if r.sidewalk_width_m > 0 else ["curb_right", "curb_left"])
        for _, s in slabs:
            sign = 1.0 if s.name.endswith("left") else -1.0
            assert (s.x_m, s.width_m, s.heading_rad) == (xc, length, sign * math.pi / 2)
        assert slabs[0][1].y_m == r.center_y_m - (hw + r.curb_width_m / 2)
        for lane in range(r.lane_count):
            y0 = r.center_y_m - hw + lane * r.lane_width_m
            assert r.lane_y_range(lane) == (y0, y0 + r.lane_width_m)
            np.testing.assert_array_equal(r.lane_centerline_xy(lane), [
                [r.x_start_m, y0 + r.lane_width_m / 2], [r.x_end_m, y0 + r.lane_width_m / 2]])
        gx, gy = np.meshgrid(np.linspace(world.x_min_m, world.x_max_m, 90),
                             np.linspace(world.y_min_m, world.y_max_m, 70))
        drivable = (world.contains_xy(gx, gy) & (gx >= r.x_start_m) & (gx <= r.x_end_m)
                    & (np.abs(gy - r.center_y_m) <= hw))
        np.testing.assert_array_equal(world.drivable_mask(gx, gy), drivable)


def test_two_point_centre_line_along_x_is_the_straight_road() -> None:
    straight = RoadConfig(x_start_m=-3.0, x_end_m=17.5, center_y_m=-0.7, curb_edge_run_m=0.03)
    line = RoadConfig(centerline_xy=((-3.0, -0.7), (17.5, -0.7)), curb_edge_run_m=0.03)
    a, b = straight.generated_slabs(), line.generated_slabs()
    assert [(k, s.name) for k, s in a] == [(k, s.name) for k, s in b]
    for (_, sa), (_, sb) in zip(a, b, strict=True):
        for f in ("x_m", "y_m", "heading_rad", "depth_m", "width_m", "height_m", "edge_run_m"):
            assert getattr(sb, f) == pytest.approx(getattr(sa, f), abs=1e-12), (sa.name, f)
    wa, wb = (WorldConfig(x_min_m=-5.0, x_max_m=20.0, y_min_m=-8.0, y_max_m=8.0, road=r,
                          forbidden_areas=(ForbiddenArea(lane=1),)) for r in (straight, line))
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-6, 21, 20000), rng.uniform(-9, 9, 20000)
    np.testing.assert_array_equal(wa.forbidden_mask(x, y), wb.forbidden_mask(x, y))


# --- the sampled centre line -------------------------------------------------------------------

@pytest.mark.parametrize("road", [CORNER, S_ROAD, TIGHT], ids=["corner", "s", "tight"])
def test_sampled_centre_line_follows_its_arcs(road: RoadConfig) -> None:
    """Each arc's polygon: vertices at R / cos(h / 2) from the centre, every side tangent to the
    arc (1e-9 m), headings turning by h per vertex, and the offset curve farthest out within
    ARC_TOLERANCE_M of its circle; the rounded line is G1 at every joint."""
    line = centerline_of(road)
    band = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    v = line.vertices
    sides = np.diff(v, axis=0)
    heading = np.arctan2(sides[:, 1], sides[:, 0])
    first = 1
    for p in line.primitives:
        if not isinstance(p, Arc):
            continue
        h = p.step_rad
        arc_v = v[first:first + p.steps]
        assert np.allclose(np.hypot(*(arc_v - p.center_xy).T), p.radius_m / math.cos(h / 2),
                           atol=1e-9)
        # sides first - 1 (the leg before) ... first + steps - 1 (the leg after) touch the arc
        for k in range(first - 1, first + p.steps):
            t = sides[k] / np.hypot(*sides[k])
            rel = p.center_xy - v[k]
            assert abs(rel[0] * t[1] - rel[1] * t[0]) == pytest.approx(p.radius_m, abs=1e-9)
        turns = np.diff(np.unwrap(heading[first - 1:first + p.steps]))
        assert np.allclose(turns, p.turn * h, atol=1e-9)
        outer = p.radius_m + band
        assert outer * (1 / math.cos(h / 2) - 1) <= ARC_TOLERANCE_M + 1e-12
        assert p.steps == 1 or outer * (1 / math.cos(p.sweep_rad / (p.steps - 1) / 2) - 1) > (
            ARC_TOLERANCE_M)  # the fewest steps that do
        off = line.offset(-p.turn * band)[first:first + p.steps]
        assert np.allclose(np.hypot(*(off - p.center_xy).T), outer / math.cos(h / 2), atol=1e-9)
        first += p.steps
    assert first == len(v) - 1
    joints = np.array([p.s0_m for p in line.primitives[1:]])
    for eps in (1e-7,):
        a, b = line.point_at(joints - eps, 0.0), line.point_at(joints + eps, 0.0)
        assert np.abs(a - b).max() < 3 * eps
        da = line.heading_at(joints - eps) - line.heading_at(joints + eps)
        assert np.abs(np.angle(np.exp(1j * da))).max() < 1e-6
    total = sum(p.length_m for p in line.primitives)
    assert line.length_m == pytest.approx(total, abs=1e-9)


def test_corner_arc_length_and_offsets_in_closed_form() -> None:
    line = centerline_of(CORNER)
    assert [type(p) for p in line.primitives] == [Leg, Arc, Leg]
    assert line.length_m == pytest.approx(11.045 + 9.0 * math.pi / 2 + 20.955, abs=1e-9)
    arc = line.primitives[1]
    assert isinstance(arc, Arc) and np.allclose(arc.center_xy, [3.045, 9.045], atol=1e-12)
    rng = np.random.default_rng(0)
    # leg 1 (x < 3.045), leg 2 (y > 9.045): offsets in closed form; s along the line
    x1, d1 = rng.uniform(-8, 3.0, 500), rng.uniform(-4.7, 4.7, 500)
    s, d, on = line.project(x1, 0.045 + d1)
    assert on.all() and np.allclose(d, d1, atol=1e-12) and np.allclose(s, x1 + 8, atol=1e-12)
    y2, d2 = rng.uniform(9.1, 30, 500), rng.uniform(-4.7, 4.7, 500)
    s, d, on = line.project(12.045 - d2, y2)
    assert on.all() and np.allclose(d, d2, atol=1e-12)
    assert np.allclose(s, 11.045 + 9 * math.pi / 2 + y2 - 9.045, atol=1e-9)
    # the arc: on the radial line through a side's tangent point, d = R - rho exactly
    k = rng.integers(0, arc.steps + 1, 500)
    rho = rng.uniform(9 - 4.7, 9 + 4.7, 500)
    dirs = arc.direction(k * arc.step_rad)
    s, d, on = line.project(*(arc.center_xy + rho[:, None] * dirs).T)
    assert on.all() and np.allclose(d, 9.0 - rho, atol=1e-9)
    assert np.allclose(s, 11.045 + 9.0 * k * arc.step_rad, atol=1e-9)
    # beyond the ends: not on the road
    assert not line.project(-8.01, 0.0)[2] and not line.project(12.0, 30.01)[2]


@pytest.mark.parametrize("road", [CORNER, S_ROAD, TIGHT], ids=["corner", "s", "tight"])
def test_project_inverts_point_at_inside_the_band(road: RoadConfig) -> None:
    line = centerline_of(road)
    band = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    rng = np.random.default_rng(1)
    s, d = rng.uniform(0, line.length_m, 20000), rng.uniform(-band, band, 20000)
    xy = line.point_at(s, d)
    s2, d2, on = line.project(xy[:, 0], xy[:, 1])
    assert on.all()
    assert np.abs(d2 - d).max() < 1e-9 and np.abs(s2 - s).max() < 1e-9


# --- lanes and masks ---------------------------------------------------------------------------

@pytest.mark.parametrize("road", [CORNER, S_ROAD, TIGHT], ids=["corner", "s", "tight"])
def test_lane_polygons_partition_the_road(road: RoadConfig) -> None:
    """A point at lateral offset d lies in exactly lane floor((d + hw) / w)."""
    world = _world(road)
    line = centerline_of(road)
    hw, w = road.half_width_m, road.lane_width_m
    rng = np.random.default_rng(2)
    s, d = rng.uniform(0.01, line.length_m - 0.01, 5000), rng.uniform(-hw, hw, 5000)
    lane = np.floor((d + hw) / w).astype(int)
    keep = np.abs((d + hw) / w - np.round((d + hw) / w)) > 1e-6  # not on a lane boundary
    xy = line.point_at(s[keep], d[keep])
    inside = np.array([points_in_polygon(xy[:, 0], xy[:, 1], world.lane_polygon(k))
                       for k in range(road.lane_count)])
    assert (inside.sum(axis=0) == 1).all()
    np.testing.assert_array_equal(inside.argmax(axis=0), lane[keep])


def test_lane_polygon_and_centre_line_follow_the_offsets() -> None:
    line = centerline_of(S_ROAD)
    for lane in range(S_ROAD.lane_count):
        lo, hi = S_ROAD.lane_offset_range(lane)
        assert (lo, hi) == (-3.75 + 2.5 * lane, -3.75 + 2.5 * (lane + 1))
        poly = _world(S_ROAD).lane_polygon(lane)
        _, d, on = line.project(poly[:, 0], poly[:, 1])
        n = len(line.vertices)
        assert on.all() and np.allclose(d[:n], lo, atol=1e-9) and np.allclose(d[n:], hi, atol=1e-9)
        c = S_ROAD.lane_centerline_xy(lane)
        s, d, on = line.project(c[:, 0], c[:, 1])
        assert on.all() and np.allclose(d, (lo + hi) / 2, atol=1e-9)
        assert s[0] == pytest.approx(0.0, abs=1e-9)
        assert s[-1] == pytest.approx(line.length_m, abs=1e-9)
        assert (np.diff(s) > 0).all()


def test_masks_of_a_curved_road_against_closed_forms() -> None:
    """The corner's drivable road and closed lane 1 (the inner one) from the distances to its
    legs and its arc: exact on the legs, within the sampling tolerance in the bend."""
    world = _world(CORNER, lanes=(1,))
    hw = CORNER.half_width_m
    gx, gy = np.meshgrid(np.linspace(world.x_min_m, world.x_max_m, 300),
                         np.linspace(world.y_min_m, world.y_max_m, 300))
    x, y = gx.ravel(), gy.ravel()
    cx, cy = 3.045, 9.045
    ang = np.arctan2(y - cy, x - cx)
    leg1, leg2 = (x >= -8) & (x <= cx), (y >= cy) & (y <= 30)
    in_arc = (x > cx) & (y < cy) & (ang >= -math.pi / 2) & (ang <= 0)
    d = np.full(x.shape, np.inf)
    d = np.where(leg1, y - 0.045, d)
    d = np.where(leg2 & (np.abs(12.045 - x) < np.abs(d)), 12.045 - x, d)
    d = np.where(in_arc, 9.0 - np.hypot(x - cx, y - cy), d)
    drivable = world.drivable_mask(x, y)
    forbidden = world.forbidden_mask(x, y)
    sure = np.abs(np.abs(d) - hw) > ARC_TOLERANCE_M
    np.testing.assert_array_equal(drivable[sure], (np.abs(d) <= hw)[sure])
    closed = (d >= 0) & (d <= hw)
    sure &= np.abs(d) > ARC_TOLERANCE_M
    np.testing.assert_array_equal(forbidden[sure], (~(np.abs(d) <= hw) | closed)[sure])
    assert drivable.sum() > 10000 and (drivable & ~forbidden).sum() > 5000
    # points at known offsets of the sampled line
    line = centerline_of(CORNER)
    s = np.linspace(0.5, line.length_m - 0.5, 200)
    for off, expect_drivable, expect_forbidden in ((-1.5, True, False), (1.5, True, True),
                                                   (hw + 0.01, False, True),
                                                   (-hw - 0.01, False, True)):
        p = line.point_at(s, off)
        assert (world.drivable_mask(p[:, 0], p[:, 1]) == expect_drivable).all(), off
        assert (world.forbidden_mask(p[:, 0], p[:, 1]) == expect_forbidden).all(), off


def test_masks_of_a_curved_road_are_fast() -> None:
    """A 200 x 200 map every control period: measured ~1-2 ms on the 2-core CI machine; the
    bound is loose (a shared machine), but a polygon test per lane vertex would be ~100 ms."""
    world = _world(S_ROAD, lanes=(0, 2))
    gx, gy = np.meshgrid(np.linspace(world.x_min_m, world.x_max_m, 200),
                         np.linspace(world.y_min_m, world.y_max_m, 200))
    world.forbidden_mask(gx, gy)
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        world.forbidden_mask(gx, gy)
        times.append(time.perf_counter() - t0)
    assert min(times) < 0.02, times


# --- curbs and sidewalks -----------------------------------------------------------------------

@pytest.mark.parametrize("road", [CORNER, S_ROAD, TIGHT], ids=["corner", "s", "tight"])
def test_curb_and_sidewalk_boxes_are_watertight_with_the_profile(road: RoadConfig) -> None:
    world = _world(road)
    objs = [o for o in build_static_objects(world) if o.kind in ("curb", "sidewalk")]
    specs = {s.name: s for _, s in road.generated_slabs()}
    assert len(objs) == len(specs) > 40
    for o in objs:
        assert o.mesh.is_watertight and o.mesh.is_volume, o.name
        assert o.mesh.bounds[1, 2] == pytest.approx(road.curb_height_m, abs=1e-12), o.name
        assert shape_kind(o) == ("box" if road.curb_edge_run_m == 0 or o.kind == "sidewalk"
                                 else "hull"), o.name
        spec = specs[o.name]
        u, _ = to_local(spec, o.mesh.vertices[:, 0], o.mesh.vertices[:, 1])
        z, chain = o.mesh.vertices[:, 2], spec.profile_uz()
        top = z > -EMBED_DEPTH_M / 2  # the profile's points; the others are the embedded base
        assert np.allclose(z[~top], -EMBED_DEPTH_M, atol=1e-9)
        assert np.abs(z[top] - np.interp(u[top], chain[:, 0], chain[:, 1])).max() < 1e-3


@pytest.mark.parametrize("road", [CORNER, S_ROAD, TIGHT], ids=["corner", "s", "tight"])
def test_curbs_and_sidewalks_cover_exactly_their_bands(road: RoadConfig) -> None:
    """The boxes' union is the band hw < |d| <= hw + curb + sidewalk of the sampled line: raised
    there (to the profile), road level elsewhere, on a grid over the whole world (the tight
    road: 120 deg turns of a radius 5 cm above the band, its inner sidewalk ending 5 cm from the
    arc's centre)."""
    world = _world(road)
    line = centerline_of(road)
    hw, cw, sw, er = (road.half_width_m, road.curb_width_m, road.sidewalk_width_m,
                      road.curb_edge_run_m)
    gx, gy = np.meshgrid(np.linspace(world.x_min_m, world.x_max_m, 300),
                         np.linspace(world.y_min_m, world.y_max_m, 300))
    x, y = gx.ravel(), gy.ravel()
    _, d, on = line.project(x, y)
    z = terrain_height_m(world, x, y)
    a = np.abs(d)
    keep = np.abs(a[:, None] - np.array([hw, hw + cw, hw + cw + sw])).min(axis=1) > 1e-6
    raised = on & (a > hw) & (a <= hw + cw + sw)
    assert (z[keep & ~raised] == 0).all()
    assert (z[keep & raised] > 0).all() and (keep & raised).sum() > 1000
    flat = keep & raised & ((a > hw + er) & (a < hw + cw - er) | (a > hw + cw))
    assert np.allclose(z[flat], road.curb_height_m, atol=1e-12)
    sel = keep & raised
    names = obstacle_at(world, x[sel], y[sel])
    side = np.where(d[sel] > 0, "left", "right")
    kind = np.where(a[sel] <= hw + cw, "curb", "sidewalk")
    assert all(nm.startswith(f"{k}_{sd}") for nm, k, sd in zip(names, kind, side, strict=True))


@pytest.mark.parametrize("name", CURVED)
def test_curved_worlds_meshes_match_the_terrain_height(name: str) -> None:
    """Vertical rays onto the traversable meshes hit at terrain_height_m (0.1 mm, as for the
    straight worlds), sampled uniformly and densely across the road's edges; every object is
    watertight, inside the bounds and a box or a hull (no concave mesh)."""
    sc = load_scenario(WORLDS_DIR / f"{name}.toml")
    w = sc.world
    objs = build_static_objects(w)
    for o in objs:
        assert o.mesh.is_watertight and o.mesh.is_volume, o.name
        assert shape_kind(o) in ("box", "hull"), o.name
    terrain = combined_mesh([o for o in objs if o.traversable])
    road = w.road
    assert road is not None
    line = centerline_of(road)
    rng = np.random.default_rng(5)
    hw, outer = road.half_width_m, road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    edges = rng.choice([-outer, -hw - road.curb_width_m, -hw, hw, hw + road.curb_width_m, outer],
                       10000)
    xy = line.point_at(rng.uniform(0, line.length_m, 10000), edges + rng.normal(0, 0.05, 10000))
    x = np.concatenate([rng.uniform(w.x_min_m, w.x_max_m, 20000), xy[:, 0]])
    y = np.concatenate([rng.uniform(w.y_min_m, w.y_max_m, 20000), xy[:, 1]])
    keep = w.contains_xy(x, y)
    x, y = x[keep], y[keep]
    origins = np.column_stack([x, y, np.full(len(x), 2.0)])
    locs, idx, _ = terrain.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(x), 1)),
                                                   multiple_hits=False)
    assert len(idx) == len(x)
    z_mesh = np.empty(len(x))
    z_mesh[idx] = locs[:, 2]
    err = np.abs(z_mesh - terrain_height_m(w, x, y))
    assert err.max() < 1e-4, (err.max(), x[err.argmax()], y[err.argmax()])


# --- [route] lane ------------------------------------------------------------------------------

STRAIGHT_ROAD = """[world.road]
x_start_m = -5.0
x_end_m = 20.0
lane_count = 2
lane_width_m = 2.0
curb_width_m = 0.15
sidewalk_width_m = 0.5
"""
CURVED_ROAD = """[world.road]
centerline_xy = [[-5.0, -2.0], [8.0, -2.0], [18.0, 2.0]]
corner_radius_m = 5.0
lane_count = 2
lane_width_m = 2.0
curb_width_m = 0.15
sidewalk_width_m = 0.5
"""


def _with_lane(text: str, lane: int) -> str:
    return text.replace("reference_xy = [[0.0, 0.0], [10.0, 0.0]]", f"lane = {lane}")


def test_route_lane_on_a_straight_road(tmp_path: Path) -> None:
    sc = load_scenario(write_scenario(tmp_path, _with_lane(MINIMAL, 1) + STRAIGHT_ROAD))
    assert sc.reference_xy == ((-5.0, 1.0), (20.0, 1.0))
    assert sc.reference_path_xy.shape == (2, 2)


def test_route_lane_on_a_curved_road(tmp_path: Path) -> None:
    sc = load_scenario(write_scenario(tmp_path, _with_lane(MINIMAL, 0) + CURVED_ROAD))
    road = sc.world.road
    assert road is not None
    line = centerline_of(road)
    ref = sc.reference_path_xy
    s, d, on = line.project(ref[:, 0], ref[:, 1])
    assert on.all() and np.allclose(d, -1.0, atol=1e-9)
    assert s[0] == pytest.approx(0.0, abs=1e-9) and s[-1] == pytest.approx(line.length_m)
    assert ref[0] == pytest.approx([-5.0, -3.0])
    np.testing.assert_array_equal(ref, road.lane_centerline_xy(0))
    assert all(isinstance(v, float) for p in sc.reference_xy for v in p)


def test_extends_switches_between_the_forms(tmp_path: Path) -> None:
    base = write_scenario(tmp_path, MINIMAL + STRAIGHT_ROAD, "base.toml")
    lane = write_scenario(tmp_path, f'extends = "{base.name}"\n[route]\nlane = 0\n', "lane.toml")
    assert load_scenario(lane).reference_xy == ((-5.0, -1.0), (20.0, -1.0))
    curved = write_scenario(tmp_path, f'extends = "{base.name}"\n' + CURVED_ROAD, "curved.toml")
    road = load_scenario(curved).world.road
    assert road is not None and road.has_centerline and road.x_start_m is None


def _error(tmp_path: Path, text: str) -> ConfigError:
    path = write_scenario(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    return info.value


def _curved(centerline: str, radius: str = "corner_radius_m = 6.0\n") -> str:
    return (MINIMAL + "[world.road]\n" + f"centerline_xy = {centerline}\n" + radius
            + "lane_count = 2\nlane_width_m = 2.0\nsidewalk_width_m = 0.5\n")


@pytest.mark.parametrize(("text", "field", "words"), [
    (_curved("[[0.0, 0.0]]"), "world.road.centerline_xy", "at least 2 points"),
    (_curved("[[0.0, 0.0], [0.0, 0.0], [10.0, 0.0]]"), "world.road.centerline_xy[1]",
     "repeats"),
    (_curved("[[0.0, 0.0], [10.0, 0.0], [2.0, 0.0]]"), "world.road.centerline_xy[1]",
     "turns back"),
    (_curved("[[0.0, 0.0], [10.0, 0.0], [10.0, 4.0]]"), "world.road.corner_radius_m",
     "too large"),
    (_curved("[[0.0, 0.0], [10.0, 0.0], [14.0, 4.0]]", "corner_radius_m = 2.5\n"),
     "world.road.corner_radius_m", "must be > the road's half width"),
    (_curved("[[0.0, 0.0], [10.0, 0.0], [14.0, 4.0]]", ""), "world.road.corner_radius_m",
     "required"),
    (_curved("[[-4.0, -4.0], [16.0, -4.0], [16.0, 4.0], [8.0, 4.0], [8.0, -4.5]]",
             "corner_radius_m = 3.3\n"), "world.road.centerline_xy", "overlap"),
    (_curved("[[0.0, 0.0], [10.0, 0.0]]") + "x_start_m = 0.0\n", "world.road.x_start_m",
     "not with centerline_xy"),
    (MINIMAL + "[world.road]\nx_start_m = 0.0\nx_end_m = 9.0\ncorner_radius_m = 6.0\n",
     "world.road.corner_radius_m", "only with centerline_xy"),
    (MINIMAL + "[world.road]\nlane_count = 2\n", "world.road.x_start_m", "missing"),
    (_with_lane(MINIMAL, 0), "route.lane", "needs a road"),
    (_with_lane(MINIMAL, 2) + STRAIGHT_ROAD, "route.lane", "must be < world.road.lane_count"),
    (MINIMAL.replace("[route]\n", "[route]\nlane = 0\n") + STRAIGHT_ROAD, "route.lane",
     "not both"),
    (MINIMAL.replace("reference_xy = [[0.0, 0.0], [10.0, 0.0]]\n", ""), "route.reference_xy",
     "missing"),
], ids=["one-point", "repeated", "reversal", "radius-too-large", "radius-too-small",
        "radius-missing", "overlap", "both-forms", "radius-on-straight", "no-form",
        "lane-without-road", "lane-out-of-range", "lane-and-reference", "no-reference"])
def test_bad_roads_and_routes_give_one_error_naming_the_field(
        tmp_path: Path, text: str, field: str, words: str) -> None:
    err = _error(tmp_path, text)
    assert err.field == field and words in str(err), str(err)


# --- the shipped curved worlds -----------------------------------------------------------------

def _along(ref: np.ndarray, step: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref, axis=0).T))])
    ss = np.arange(0.0, s[-1], step)
    return ss, np.interp(ss, s, ref[:, 0]), np.interp(ss, s, ref[:, 1])


@pytest.mark.parametrize("name", CURVED)
def test_curved_worlds_bump_spans_lane_0_only(name: str) -> None:
    sc = load_scenario(WORLDS_DIR / f"{name}.toml")
    road, bump = sc.world.road, sc.world.speed_bumps[0]
    assert road is not None and road.has_centerline and road.lane_count == 2
    assert bump.height_m == 0.09 and (bump.edge_height_m, bump.edge_run_m) == (0.06, 0.02)
    np.testing.assert_array_equal(sc.reference_path_xy, road.lane_centerline_xy(0))
    _, x, y = _along(sc.reference_path_xy)
    z = terrain_height_m(sc.world, x, y)
    assert z.max() == pytest.approx(0.09) and not sc.world.forbidden_mask(x, y).any()
    _, x1, y1 = _along(road.lane_centerline_xy(1))
    assert np.all(terrain_height_m(sc.world, x1, y1) == 0.0)
    line = centerline_of(road)
    s_start, d_start, _ = line.project(sc.start.x_m, sc.start.y_m)
    assert road.lane_offset_range(0)[0] < d_start < road.lane_offset_range(0)[1]
    assert s_start < line.primitives[1].s0_m  # before the first bend
    s_bump = line.project(bump.x_m, bump.y_m)[0]
    last_arc = [p for p in line.primitives if isinstance(p, Arc)][-1]
    assert 8.0 <= s_bump - (last_arc.s0_m + last_arc.length_m) <= 10.0
    assert s_bump < line.project(*sc.goal_xy)[0]
    turns = [math.degrees(p.sweep_rad) for p in line.primitives if isinstance(p, Arc)]
    assert turns == pytest.approx([90.0], abs=0.01) if name == "corner_bump" else (
        len(turns) == 2 and all(30 <= t <= 45 for t in turns))


def test_open_area_bump_across_the_leg_after_the_bend() -> None:
    sc = load_scenario(WORLDS_DIR / "open_area.toml")
    assert sc.world.road is None and not sc.world.forbidden_areas
    ref = sc.reference_path_xy
    heading = np.arctan2(*np.diff(ref, axis=0)[:, ::-1].T)
    assert len(ref) == 3 and 35 <= math.degrees(heading[1] - heading[0]) <= 45
    bump = sc.world.speed_bumps[0]
    assert bump.heading_rad == pytest.approx(heading[1]) and bump.width_m == pytest.approx(3.0)
    # on the second leg, centred on it, with free ground beside it
    rel = np.array([bump.x_m, bump.y_m]) - ref[1]
    along = rel @ [math.cos(heading[1]), math.sin(heading[1])]
    assert 0 < along < np.hypot(*(ref[2] - ref[1]))
    assert abs(rel @ [-math.sin(heading[1]), math.cos(heading[1])]) < 1e-9
    c = bump.corners_xy()
    side = np.array([-math.sin(heading[1]), math.cos(heading[1])])
    beside = np.array([bump.x_m, bump.y_m]) + np.outer([-2.5, 2.5], side)
    assert np.all(terrain_height_m(sc.world, beside[:, 0], beside[:, 1]) == 0.0)
    assert sc.world.contains_xy(c[:, 0], c[:, 1]).all()
    assert not sc.world.forbidden_mask(beside[:, 0], beside[:, 1]).any()
