"""The route search (hybrid A*) and the route layer on hand-built maps, against closed forms.

Maps are 0.1 m cells, 30 m x 12 m, the robot's rear axle at (1, 0) heading +x, the reference
the line y = 0, the goal at (24, 0); |y| > 5 m is forbidden (a road's edges). What is checked:
the route's geometry (curvature within the arcs' limit, the
footprint clear of every blocked and unobserved cell with the search's clearance), what the
threshold decides (0 J around a hazard, over it at 3 J and 40 J), walls with gaps, closed ways
and their reasons, the compiled and interpreted searches giving the same route, and the layer's
keeping, replacing and handing over of routes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from testbed.control.corridor.profiles import reference_offsets
from testbed.control.reference import path_geometry
from testbed.mapping.snapshot import MapSnapshot
from testbed.planning import search_core
from testbed.planning.route_layer import RouteLayer, simplify
from testbed.planning.route_search import RouteSearch, local_goal
from testbed.robot.config import load_robot

CAR = load_robot(Path(__file__).resolve().parents[1] / "robots" / "ackermann_car.toml")
ORIGIN = (-2.0, -6.0)
NX, NY = 300, 120
GOAL = (24.0, 0.0)
REF = np.array([[-2.0, 0.0], [30.0, 0.0]])
START = (1.0, 0.0, 0.0)
LAMBDA_HAZARD = 1e5  # a cell measured hazardous with certainty


def _cells(x0: float, x1: float, y0: float, y1: float) -> tuple[slice, slice]:
    """The cells whose centres lie in [x0, x1] x [y0, y1] (as (rows, columns))."""
    res = 0.1
    ix0 = math.ceil((x0 - ORIGIN[0]) / res - 0.5)
    ix1 = math.floor((x1 - ORIGIN[0]) / res - 0.5) + 1
    iy0 = math.ceil((y0 - ORIGIN[1]) / res - 0.5)
    iy1 = math.floor((y1 - ORIGIN[1]) / res - 0.5) + 1
    return slice(iy0, iy1), slice(ix0, ix1)


def _map(hazards=(), walls=(), unknown=()) -> MapSnapshot:
    """A flat, fully known map with hazard boxes ``(x0, x1, y0, y1, H)``, walls (H = 1 m) and
    unobserved boxes."""
    lam = np.zeros((NY, NX))
    hgt = np.zeros((NY, NX))
    known = np.ones((NY, NX), bool)
    for x0, x1, y0, y1, h in hazards:
        lam[_cells(x0, x1, y0, y1)] = LAMBDA_HAZARD
        hgt[_cells(x0, x1, y0, y1)] = h
    for x0, x1, y0, y1 in walls:
        lam[_cells(x0, x1, y0, y1)] = LAMBDA_HAZARD
        hgt[_cells(x0, x1, y0, y1)] = 1.0
    for x0, x1, y0, y1 in unknown:
        known[_cells(x0, x1, y0, y1)] = False
        lam[_cells(x0, x1, y0, y1)] = 0.0
        hgt[_cells(x0, x1, y0, y1)] = 0.0
    return MapSnapshot.synthetic(lam, hgt, origin_xy=ORIGIN, known=known)


def _road_edges() -> np.ndarray:
    y = ORIGIN[1] + (np.arange(NY) + 0.5) * 0.1
    return np.broadcast_to((np.abs(y) > 5.0)[:, None], (NY, NX)).copy()


def _search(snapshot: MapSnapshot, threshold_j: float, goal=GOAL, use_numba=None,
            forbidden=None, config=None):
    forbidden = _road_edges() if forbidden is None else forbidden
    rs = RouteSearch(CAR, config, use_numba=use_numba)
    masks = rs.masks(snapshot, forbidden, threshold_j)
    grids = rs.grids(masks, REF)
    return rs, masks, rs.search(grids, START, goal, 0.5)


def _clear_of(rs: RouteSearch, masks, poses: np.ndarray, which: np.ndarray) -> bool:
    r = rs.disc_radius_m(masks.resolution_m)
    far = poses[np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))))
                >= rs.config.clearance_ramp_m]
    return search_core.first_hit(which, far, masks.origin_xy[0], masks.origin_xy[1],
                                 masks.resolution_m, rs.disc_offsets_m, r, False) < 0


def _curvature(poses: np.ndarray) -> np.ndarray:
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    turn = np.diff(np.unwrap(poses[:, 2]))
    return np.abs(turn) / np.maximum(step, 1e-12)


def test_on_a_free_map_the_route_is_the_reference() -> None:
    rs, _, route = _search(_map(), 3.0)
    assert route.ended == "goal"
    poses = route.poses_xy_yaw
    assert np.abs(poses[:, 1]).max() < 1e-9 and np.abs(poses[:, 2]).max() < 1e-9
    assert math.hypot(poses[-1, 0] - GOAL[0], poses[-1, 1]) <= 0.5
    # its cost is its length, plus the deviation read at the cells it crosses: their centres
    # lie 0.05 m off the line y = 0 (a cell border); no curvature terms
    length = 0.5 * round((poses.shape[0] - 1) / 5)
    w = rs.config.deviation_weight_per_m
    assert route.cost == pytest.approx(length * (1 + w * 0.05), rel=1e-9)


@pytest.mark.parametrize("threshold_j, around", [(0.0, True), (3.0, False), (40.0, False)])
def test_the_threshold_decides_around_or_over_a_speed_bump(threshold_j, around) -> None:
    # a 9 cm bump 0.8 m deep across y in [-1.5, 1.5] at x = 8 m: free ground on both sides
    snap = _map(hazards=[(11.0, 11.8, -1.5, 1.5, 0.09)])
    rs, masks, route = _search(snap, threshold_j)
    assert route.ended == "goal"
    poses = route.poses_xy_yaw
    beside = poses[(poses[:, 0] > 10.5) & (poses[:, 0] < 12.3)]
    if around:
        # the footprint with its clearance stays off the bump: the axle passes > 1.5 + r aside
        assert np.abs(beside[:, 1]).min() > 1.5 + rs.body_radius_m
        assert _clear_of(rs, masks, poses, masks.hard)
    else:
        assert np.abs(poses[:, 1]).max() < 1e-9  # straight over it
    kappa_max = rs.config.steer_share * math.tan(CAR.max_steer_rad) / CAR.wheelbase_m
    # (the curvature measured over 0.1 m chords: 2e-5 above the arc's)
    assert _curvature(poses).max() <= kappa_max * (1 + 1e-4)


def test_crossing_costs_the_time_the_threshold_allows() -> None:
    # over at 3 J costs more than at 40 J by the penalty v_max / v_a - 1 per metre
    snap = _map(hazards=[(11.0, 11.8, -1.5, 1.5, 0.09)])
    # (at 40 J the bump's 9 cm allow more than v_max: no penalty)
    costs = {t: _search(snap, t)[2].cost for t in (3.0, 10.0, 40.0)}
    free = _search(_map(), 3.0)[2].cost
    assert free == costs[40.0] < costs[10.0] < costs[3.0]
    R = CAR.wheel_radius_m
    cos2 = 1 - ((R - 0.09) / R) ** 2
    v_a = {t: math.sqrt(2 * t / (CAR.mass_kg * cos2)) for t in (3.0, 10.0)}
    per_m = {t: CAR.max_speed_mps / v_a[t] - 1 for t in (3.0, 10.0)}
    # the same stretch of road is penalised at both thresholds: the ratio of the extra costs
    assert (costs[3.0] - free) / (costs[10.0] - free) == pytest.approx(per_m[3.0] / per_m[10.0],
                                                                       rel=1e-6)


def test_a_wall_with_a_gap_is_passed_through_the_gap_and_unclimbable_cells_never_entered(
) -> None:
    # a wall across the map at x = 11 m with a 2.4 m gap centred on y = 2.5 m
    snap = _map(walls=[(11.0, 11.3, -6.0, 1.3), (11.0, 11.3, 3.7, 6.0)])
    for threshold_j in (0.0, 40.0):
        rs, masks, route = _search(snap, threshold_j)
        assert route.ended == "goal"
        poses = route.poses_xy_yaw
        at_wall = poses[np.abs(poses[:, 0] - 11.15) < 0.3]
        assert np.all(np.abs(at_wall[:, 1] - 2.5) < 1.2 - rs.body_radius_m)
        assert _clear_of(rs, masks, poses, masks.hard)


def test_no_route_names_what_closes_the_way() -> None:
    # a bump across the whole road at x = 11 m: 0 J closes it; 3 J crosses
    snap = _map(hazards=[(11.0, 11.8, -6.0, 6.0, 0.07)])
    _, _, route = _search(snap, 0.0)
    assert route.ended == "none" and not route.found
    assert "hazard (closed at 0 J) at x 11.0..11.8 m" in route.blockage
    assert "H up to 0.07 m" in route.blockage
    assert _search(snap, 3.0)[2].ended == "goal"


def test_unobserved_ground_ends_the_route_at_the_frontier() -> None:
    snap = _map(unknown=[(12.0, 28.0, -6.0, 6.0)])
    rs, masks, route = _search(snap, 3.0)
    assert route.ended == "frontier"
    poses = route.poses_xy_yaw
    assert np.abs(poses[:, 1]).max() < 1e-9
    assert _clear_of(rs, masks, poses, masks.unknown)
    # it ends where the next arc's footprint would reach the unobserved cells
    front = poses[-1, 0] + rs.disc_offsets_m.max() + rs.disc_radius_m(0.1)
    assert 12.0 - 0.1 - rs.config.step_m <= front <= 12.0 + 0.1
    # valued with the straight rest to the goal and the way back from 0.05 m off (cell centre)
    w, psi = rs.config.deviation_weight_per_m, rs.config.return_heading_rad
    rest = GOAL[0] - poses[-1, 0] + w * 0.05**2 / (2 * math.tan(psi))
    assert route.value == pytest.approx(route.cost + rest, abs=1e-9)


def test_the_compiled_search_gives_the_interpreted_searchs_route() -> None:
    snap = _map(hazards=[(11.0, 11.8, -1.5, 1.5, 0.09)], walls=[(15.0, 15.3, -6.0, -2.0)])
    for threshold_j in (0.0, 3.0):
        a = _search(snap, threshold_j, use_numba=True)[2]
        b = _search(snap, threshold_j, use_numba=False)[2]
        np.testing.assert_array_equal(a.poses_xy_yaw, b.poses_xy_yaw)
        assert (a.cost, a.expansions, a.ended) == (b.cost, b.expansions, b.ended)


def test_local_goal_is_the_goal_on_the_map_else_where_the_reference_leaves_it() -> None:
    snap = _map()
    assert local_goal(REF, GOAL, (1.0, 0.0), snap) == GOAL
    gx, gy = local_goal(REF, (29.9, 0.0), (1.0, 0.0), snap)
    assert gy == 0.0 and 27.45 <= gx <= 27.5  # 0.5 m inside the map's edge at x = 28 m


def test_reference_offsets_are_none_on_a_straight_reference_and_an_arc_in_closed_form() -> None:
    stations = np.arange(-1.0, 9.0, 0.1)
    geo = path_geometry(REF)
    assert reference_offsets(geo, np.array([1.0, 0.0]), np.array([1.0, 0.0]), stations) is None
    # a circle of radius 20 m tangent to the frame at its origin: d = R - sqrt(R^2 - s^2)
    R = 20.0
    phi = np.linspace(0.0, 1.0, 2001)
    arc = np.stack([R * np.sin(phi), R - R * np.cos(phi)], axis=1)
    d = reference_offsets(path_geometry(arc), np.zeros(2), np.array([1.0, 0.0]), stations)
    ahead = stations >= 0.0
    exact = R - np.sqrt(R * R - stations[ahead] ** 2)
    np.testing.assert_allclose(d[ahead], exact, atol=1e-3)


def test_simplify_keeps_a_straight_route_one_segment_and_bounds_the_error() -> None:
    line = np.stack([np.linspace(0, 10, 101), np.zeros(101)], axis=1)
    assert simplify(line, 0.02).shape == (2, 2)
    phi = np.linspace(0.0, 1.2, 400)
    arc = np.stack([5 * np.sin(phi), 5 - 5 * np.cos(phi)], axis=1)
    out = simplify(arc, 0.02)
    geo = path_geometry(out)
    for p in arc:
        i = np.argmin(np.hypot(*(geo.points_xy - p).T))
        lo, hi = max(i - 1, 0), min(i + 1, out.shape[0] - 1)
        seg = []
        for k in range(lo, hi):
            (ax, ay), (bx, by) = out[k + 1] - out[k], p - out[k]
            seg.append(abs(ax * by - ay * bx) / math.hypot(ax, ay))
        assert min(seg) <= 0.02 + 1e-12


def _layer_step(layer: RouteLayer, t: float, snap: MapSnapshot, pose=START, threshold=0.0):
    return layer.update(t, pose, snap, _road_edges(), REF, GOAL, 0.5, threshold)


def _min_offset(polyline: np.ndarray, x0: float, x1: float) -> float:
    """The smallest |y| of a polyline between x0 and x1 (sampled every 1 cm)."""
    geo = path_geometry(polyline)
    s = np.arange(0.0, geo.length_m, 0.01)
    x = np.interp(s, geo.s_cum_m, geo.points_xy[:, 0])
    y = np.interp(s, geo.s_cum_m, geo.points_xy[:, 1])
    return float(np.abs(y[(x >= x0) & (x <= x1)]).min())


def test_the_layer_hands_the_reference_itself_when_the_route_is_on_it() -> None:
    layer = RouteLayer(CAR)
    up = _layer_step(layer, 0.0, _map())
    assert up.no_route is None and up.info["on_reference"]
    assert up.reference_xy is REF


def test_the_layer_goes_around_stops_with_a_reason_and_drives_on_when_the_way_opens() -> None:
    layer = RouteLayer(CAR)
    bump = (11.0, 11.8, -1.5, 1.5, 0.09)
    up = _layer_step(layer, 0.0, _map(hazards=[bump]))
    assert up.route is not None and not up.info["on_reference"]
    assert _min_offset(up.reference_xy, 10.8, 12.0) > 1.5  # the handed reference goes around
    # the way closes (walls left and right of the bump): no route, and why
    closed = _map(hazards=[bump], walls=[(11.0, 11.8, -6.0, -1.6), (11.0, 11.8, 1.6, 6.0)])
    up = _layer_step(layer, 0.1, closed)
    assert up.route is None and up.reference_xy is REF
    assert up.no_route.startswith("no route at 0 J: ")
    assert "not climbable (H >= R) at x 11.0..11.8 m" in up.no_route
    assert "hazard (closed at 0 J) at x 11.0..11.8 m" in up.no_route
    # between searches the reason stays; the next search (0.5 s later) finds the opened gap
    assert _layer_step(layer, 0.3, _map(hazards=[bump])).no_route == up.no_route
    up = _layer_step(layer, 0.6, _map(hazards=[bump]))
    assert up.route is not None and up.no_route is None


def test_the_layer_keeps_its_side_unless_the_other_is_clearly_better() -> None:
    # a bump centred on the reference: both sides cost the same and the layer takes one; the
    # bump then shrinks on the other side, which gets a little cheaper (kept) and then much
    # cheaper (switched once)
    layer = RouteLayer(CAR)
    first = _layer_step(layer, 0.0, _map(hazards=[(11.0, 11.8, -1.5, 1.5, 0.09)]))
    assert first.route is not None
    side = np.sign(first.route.poses_xy_yaw[:, 1].sum())

    def bump_without(cut: float) -> MapSnapshot:
        lo, hi = (-1.5 + cut, 1.5) if side > 0 else (-1.5, 1.5 - cut)
        return _map(hazards=[(11.0, 11.8, lo, hi, 0.09)])

    for k in range(1, 7):  # up to 0.3 m less on the other side
        up = _layer_step(layer, 0.5 * k, bump_without(0.05 * k))
        assert np.sign(up.route.poses_xy_yaw[:, 1].sum()) == side
    assert layer.switches == 0 and layer.searches == 7
    up = _layer_step(layer, 3.5, bump_without(2.0))  # the bump now spans [0.5, 1.5] m aside
    poses = up.route.poses_xy_yaw
    beside = poses[(poses[:, 0] > 10.5) & (poses[:, 0] < 12.3)]
    assert np.all(side * beside[:, 1] < 0.0)  # past the shrunk side of the bump now
    assert layer.switches == 1 and up.switched
