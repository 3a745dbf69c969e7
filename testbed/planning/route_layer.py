"""The route layer: when to search, which route to keep, and what the NMPC is handed.

:class:`RouteLayer.update` runs once a control step, before the NMPC:

- It searches (:mod:`testbed.planning.route_search`) when the map now closes the route being
  driven (a known blocked cell under its footprint with the search's clearance), when the
  robot nears the end of a route that ends at the frontier, when the map, grown past such an
  end, closes the way on from it (every arc from the end is closed within ``probe_m``: the
  route leads into something), and otherwise, route or none, every ``replan_period_s``. A
  check reads the map around the route ahead only, a search the map around the robot, the
  local goal and the route (``search_pad_m``), each through the planner's view
  (:mod:`testbed.control.map_view`, filled as on the whole map).
- A closed or nearly driven route, one that leads into something, and a frontier route the
  map has grown past (its end is no longer at unobserved ground within ``probe_m``: what it
  was valued on is out of date) are replaced by the new one. Otherwise the route being driven
  is kept unless the new one is clearly better (cheaper by ``switch_margin_m`` and
  ``switch_share`` of the current value), or runs within ``same_route_m`` of it and reaches
  further (the same way round, seen further): no dithering between sides.
- It hands the NMPC a reference: the scenario's reference itself when the route runs within
  ``on_reference_m`` of it (then the NMPC does exactly what it does without a route layer);
  otherwise the route, then the scenario's reference from its end on, shifted by the end's
  offset from it and faded back onto it over ``rejoin_m`` (the ground beyond the frontier is
  unseen; the next search decides it), with collinear points merged.
- When no route exists it hands the NMPC the scenario's reference (the NMPC's hard constraints
  stop the car before what closes the way) and says why: :attr:`RouteUpdate.no_route`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from testbed.config import param, validate_fields
from testbed.control import map_view
from testbed.control.reference import arc_length_at, path_geometry
from testbed.mapping.snapshot import MapSnapshot
from testbed.planning.route_search import RouteResult, RouteSearch, RouteSearchConfig, local_goal


@dataclasses.dataclass(frozen=True)
class RouteLayerConfig:
    """When the route layer searches and when it switches routes (SI units)."""

    replan_period_s: float = param(0.5, gt=0.0, doc="search at least this often (s)")
    end_margin_m: float = param(3.0, ge=0.0, doc="search again this close to a frontier end (m)")
    probe_m: float = param(3.0, gt=0.0, doc="how far the way on from a frontier end is checked")
    switch_margin_m: float = param(1.0, ge=0.0, doc="a new route must be this much cheaper (m)")
    switch_share: float = param(0.1, ge=0.0, lt=1.0, doc="... and this share cheaper")
    same_route_m: float = param(0.5, gt=0.0, doc="routes this close are the same way round (m)")
    on_reference_m: float = param(0.2, ge=0.0,
                                  doc="a route this close to the reference is the reference (m)")
    rejoin_m: float = param(8.0, gt=0.0, doc="fade from the route's end back to the reference (m)")
    past_goal_m: float = param(3.0, gt=0.0, doc="reference handed past a route to the goal (m)")
    simplify_m: float = param(0.02, gt=0.0, doc="tolerance of the handed-over polyline (m)")
    goal_share: float = param(0.3, gt=0.0, le=1.0,
                              doc="share of the goal tolerance a route must end within")
    search_pad_m: float = param(6.0, gt=0.0,
                                doc="map read by a search around the robot and the goal (m)")
    occlusion_gap_m: float = param(0.6, ge=0.0, doc="the planner view's gap fill (m)")

    def __post_init__(self) -> None:
        validate_fields(self)


@dataclasses.dataclass(frozen=True, eq=False)
class RouteUpdate:
    """What :meth:`RouteLayer.update` returns.

    Attributes:
        reference_xy: ``(k, 2)`` the polyline the NMPC tracks.
        route: the route being driven (None when there is none).
        searched: a search ran this step; ``switched``: its route replaced the one driven.
        no_route: why no route exists (None when one does): the cells that close the way and
            the threshold.
        info: a few numbers for the log (search time, expansions, how the route ends).
    """

    reference_xy: np.ndarray
    route: RouteResult | None
    searched: bool
    switched: bool
    no_route: str | None
    info: dict[str, Any]


class RouteLayer:
    """Keeps one route per run (see the module docstring). Call :meth:`reset` per run."""

    def __init__(self, robot: Any, config: RouteLayerConfig | None = None,
                 search_config: RouteSearchConfig | None = None,
                 use_numba: bool | None = None) -> None:
        from testbed.mapping.config import MapperConfig

        self.config = config or RouteLayerConfig()
        self.search = RouteSearch(robot, search_config, use_numba=use_numba)
        mapping = MapperConfig.for_robot(robot)
        self._rule = {"h_safe_m": mapping.h_safe_m, "wheel_radius_m": float(robot.wheel_radius_m),
                      "lambda_max_per_m2": mapping.lambda_max_per_m2}
        self.reset()

    def warm_up(self) -> None:
        """Compile (or load) the search's kernels now, before a run's clock starts."""
        from testbed.planning import route_search

        if route_search._kernels is not None and self.search._core is route_search._kernels:
            route_search._kernels.warm_up()

    def reset(self) -> None:
        self.route: RouteResult | None = None
        self._last_search_s = -math.inf
        self.searches = 0
        self.switches = 0
        self._handed: tuple[RouteResult, bool, np.ndarray] | None = None
        self._no_route: str | None = None  # why the last search found none

    def update(self, time_s: float, pose_xy_yaw: Any, snapshot: MapSnapshot,
               forbidden: np.ndarray | None, reference_xy: np.ndarray, goal_xy: Any,
               goal_tolerance_m: float, threshold_j: float) -> RouteUpdate:
        """The route for this control step and the reference the NMPC tracks."""
        c = self.config
        t0 = time.perf_counter()
        pose = np.asarray(pose_xy_yaw, float)
        ref = np.asarray(reference_xy, float)
        current = self._ahead(pose)
        closed = near_end = blocked = grown = False
        if current is not None:
            # the check reads only the cells around the route ahead (and the arcs from its end)
            pad = (self.search.disc_radius_m(snapshot.resolution_m)
                   + float(self.search.disc_offsets_m.max()) + c.probe_m + 0.3)
            masks = self._masks(snapshot, forbidden, threshold_j, current[:, :2], pad)
            closed, near_end = self._check(masks, current)
            if self.route is not None and self.route.ended == "frontier":
                way = self.search.way_on(masks, current[-1], c.probe_m)
                blocked, grown = way == "closed", way == "open"
        spent = closed or near_end or blocked
        due = time_s - self._last_search_s >= c.replan_period_s
        searched = switched = False
        # with no route, searched every replan_period_s as the map grows
        if spent or due or (current is None and self.route is not None):
            # the search reads the map around the robot and the local goal
            goal = local_goal(ref, goal_xy, pose, snapshot)
            span = np.vstack([pose[None, :2], np.asarray(goal)[None, :]]
                             + ([] if current is None else [current[:, :2]]))
            masks = self._masks(snapshot, forbidden, threshold_j, span, self.config.search_pad_m)
            grids = self.search.grids(masks, ref)
            # the route ends near the goal itself (the car's tracking takes the rest of the
            # tolerance): a route ending at its edge, at an angle, leads the car past it
            new = self.search.search(grids, pose, goal, c.goal_share * goal_tolerance_m)
            self._last_search_s = time_s
            self.searches += 1
            searched = True
            if not new.found:
                switched = self.route is not None
                self.route = None
                current = None
                self._no_route = self._why(new, threshold_j)
            elif (current is None or spent or grown
                  or self._better(new, current, self._value(grids, current, pose, goal))):
                switched = current is not None and not self._same(new, current)
                self.route = new
                self._no_route = None
                current = new.poses_xy_yaw
            if switched:
                self.switches += 1
        info: dict[str, Any] = {"searched": searched, "switched": switched,
                                "layer_ms": (time.perf_counter() - t0) * 1e3}
        if searched:
            info.update(search_ms=new.plan_ms, expansions=new.expansions, ended=new.ended)
        if self.route is None or current is None:
            why = self._no_route or self._why(None, threshold_j)
            return RouteUpdate(ref, None, searched, switched, why, info)
        if self._handed is None or self._handed[0] is not self.route:
            poses = self.route.poses_xy_yaw
            on_ref = self._on_reference(poses, ref)
            self._handed = (self.route, on_ref, ref if on_ref else self._handed_over(
                poses, ref, self.route.ended == "goal"))
        info["on_reference"] = self._handed[1]
        return RouteUpdate(self._handed[2], self.route, searched, switched, None, info)

    # -- the route being driven ----------------------------------------------------------
    def _masks(self, snapshot: MapSnapshot, forbidden: np.ndarray | None, threshold_j: float,
               points_xy: np.ndarray, pad_m: float) -> Any:
        """The search's masks on the planner's view of the map around ``points_xy`` (their box
        widened by ``pad_m``, clipped to the map): filled as on the whole map (the fill's reach
        is added), then cut to the box."""
        lo = points_xy.min(axis=0) - pad_m
        hi = points_xy.max(axis=0) + pad_m
        xs, ys = np.array([lo[0], hi[0]]), np.array([lo[1], hi[1]])
        window = map_view.covering_window(snapshot, xs, ys, self.config.occlusion_gap_m)
        if window is None:  # nothing of it on the map: the map itself
            ny, nx = snapshot.shape
            window = (slice(0, ny), slice(0, nx))
        view = map_view.fill_window(snapshot, window, max_gap_m=self.config.occlusion_gap_m,
                                    **self._rule)
        iy, ix = snapshot.world_to_cell(xs, ys)
        ny, nx = snapshot.shape
        box = (slice(max(int(iy.min()), 0), min(int(iy.max()) + 1, ny)),
               slice(max(int(ix.min()), 0), min(int(ix.max()) + 1, nx)))
        if box[0].start >= box[0].stop or box[1].start >= box[1].stop:
            box = window
        cut = None if forbidden is None else np.asarray(forbidden, bool)[box]
        return self.search.masks(view.window(*box), cut, threshold_j)

    def _ahead(self, pose: np.ndarray) -> np.ndarray | None:
        """The route's poses from the one nearest the robot on (None: no route left)."""
        if self.route is None:
            return None
        poses = self.route.poses_xy_yaw
        i = int(np.argmin(np.hypot(poses[:, 0] - pose[0], poses[:, 1] - pose[1])))
        ahead = poses[i:]
        return ahead if ahead.shape[0] >= 2 else None

    def _check(self, masks: Any, ahead: np.ndarray) -> tuple[bool, bool]:
        """Whether the map now closes the route ahead, and whether the robot nears the end of
        a frontier route."""
        arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(ahead[:, :2], axis=0).T))))
        # checked as it was searched: the clearance is full from clearance_ramp_m on (nearer,
        # the robot may stand inside it; the NMPC and the shield check that part exactly)
        far = ahead[arc >= self.search.config.clearance_ramp_m]
        closed = far.shape[0] > 0 and self.search.first_closed(masks, far) >= 0
        assert self.route is not None
        near_end = self.route.ended != "goal" and float(arc[-1]) < self.config.end_margin_m
        return closed, near_end

    def _value(self, grids: Any, current: np.ndarray, pose: np.ndarray,
               goal: tuple[float, float]) -> float:
        """The current route's value on today's map: its cost from the robot to where it
        reaches the frontier (or its end), plus the assumed rest to the local goal."""
        cost, first_closed, first_frontier = self.search.route_cost(grids, current, pose[:2])
        if first_closed >= 0:
            return math.inf
        end = current[first_frontier] if first_frontier >= 0 else current[-1]
        return cost + self.search.rest_value(grids, float(end[0]), float(end[1]), *goal)

    def _on_reference(self, poses: np.ndarray, ref: np.ndarray) -> bool:
        """Whether every pose of the route lies within ``on_reference_m`` of the reference:
        then the NMPC tracks the reference itself, exactly as without a route layer."""
        geo = path_geometry(ref)
        a, seg = geo.points_xy[:-1], geo.d_xy
        rel = poses[:, None, :2] - a[None, :, :]
        t = np.clip(np.einsum("nkj,kj->nk", rel, seg) / geo.d_len2_m2, 0.0, 1.0)
        gap = np.hypot(*(rel - t[..., None] * seg[None]).transpose(2, 0, 1)).min(axis=1)
        return bool(gap.max() <= self.config.on_reference_m)

    def _better(self, new: RouteResult, current: np.ndarray, cur_value: float) -> bool:
        if self._same(new, current):
            # the same way round: taken when it reaches further (the map grew)
            old_end = current[-1, :2]
            ahead = new.poses_xy_yaw[-1, :2] - old_end
            heading = np.array([math.cos(current[-1, 2]), math.sin(current[-1, 2])])
            return bool(ahead @ heading > 0.5)
        c = self.config
        return new.value < cur_value - max(c.switch_margin_m, c.switch_share * cur_value)

    def _same(self, new: RouteResult, current: np.ndarray) -> bool:
        """Whether ``new`` runs within ``same_route_m`` of the current route where both are."""
        a, b = new.poses_xy_yaw[:, :2], current[:, :2]
        n = min(a.shape[0], b.shape[0])
        if n < 2:
            return False
        # compare by arc length: both start at (or next to) the robot
        gap = np.hypot(*(a[:n] - b[:n]).T)
        return bool(gap.max() <= self.config.same_route_m)

    # -- what the NMPC gets ----------------------------------------------------------------
    def _handed_over(self, route: np.ndarray, ref: np.ndarray, to_goal: bool) -> np.ndarray:
        """The route, then the reference shifted by the route end's offset and faded back onto
        it over ``rejoin_m`` (``to_goal``: only ``past_goal_m`` of it: the run ends at the
        goal, and the NMPC's corridor is not steered by what lies past it); simplified to
        ``simplify_m``."""
        c = self.config
        end = route[-1]
        geo = path_geometry(ref)
        s_end = arc_length_at(geo, float(end[0]), float(end[1]))
        px = np.interp(s_end, geo.s_cum_m, geo.points_xy[:, 0])
        py = np.interp(s_end, geo.s_cum_m, geo.points_xy[:, 1])
        offset = np.array([end[0] - px, end[1] - py])
        stop_s = min(geo.length_m, s_end + c.past_goal_m) if to_goal else geo.length_m
        tail_s = np.arange(s_end + 0.5, stop_s + 1e-9, 0.5)
        if tail_s.size == 0 or stop_s - s_end < 0.5:
            # past the reference's end: straight on along the route's last heading
            tail = end[:2] + np.outer([2.0, 5.0], [math.cos(end[2]), math.sin(end[2])])
        else:
            fade = np.clip(1.0 - (tail_s - s_end) / c.rejoin_m, 0.0, 1.0)
            tail = np.stack([np.interp(tail_s, geo.s_cum_m, geo.points_xy[:, 0]),
                             np.interp(tail_s, geo.s_cum_m, geo.points_xy[:, 1])], axis=1)
            tail = tail + fade[:, None] * offset
            if not to_goal and geo.length_m > tail_s[-1] + 1e-6:
                tail = np.vstack([tail, geo.points_xy[-1]])
        points = np.vstack([route[:, :2], tail])
        return simplify(points, c.simplify_m)

    @staticmethod
    def _why(result: RouteResult | None, threshold_j: float) -> str:
        what = "" if result is None else result.blockage
        return f"no route at {threshold_j:g} J: {what or 'every way is closed'}"


def simplify(points: np.ndarray, tolerance_m: float) -> np.ndarray:
    """The polyline ``points`` (n, 2) without the points that lie within ``tolerance_m`` of
    the chord over them (Ramer-Douglas-Peucker), repeated points dropped; ends kept."""
    keep_rows = np.concatenate(([True], np.any(np.diff(points, axis=0) != 0.0, axis=1)))
    p = points[keep_rows]
    if p.shape[0] <= 2:
        return p
    keep = np.zeros(p.shape[0], bool)
    keep[[0, -1]] = True
    stack = [(0, p.shape[0] - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        d = p[b] - p[a]
        length = math.hypot(*d)
        rel = p[a + 1:b] - p[a]
        if length < 1e-12:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / length
        k = int(np.argmax(dist))
        if dist[k] > tolerance_m:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return p[keep]
