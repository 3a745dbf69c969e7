"""The route layer: when to search, which route to keep, and what the NMPC is handed.

:class:`RouteLayer.update` runs once a control step, before the NMPC:

- It searches (:mod:`testbed.planning.route_search`) when there is no route, when the map now
  closes the route being driven (a known blocked cell under its footprint), when the robot
  nears the end of a route that ends at the frontier, and otherwise every
  ``replan_period_s``.
- It keeps the route being driven unless the new one is clearly better (cheaper by
  ``switch_margin_m`` and ``switch_share`` of the current value) or lies within
  ``same_route_m`` of it (the same way round, seen further): no dithering between sides.
- It hands the NMPC a reference: the route ahead of the robot, then the scenario's reference
  from there on, shifted by the route end's offset from it and faded back onto it over
  ``rejoin_m`` (the ground beyond the frontier is unseen; the next search decides it), with
  collinear points merged (a straight route is one segment, as the scenario's own reference
  is).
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
from testbed.control.reference import path_geometry, project_onto_path
from testbed.mapping.snapshot import MapSnapshot
from testbed.planning.route_search import RouteResult, RouteSearch, RouteSearchConfig, local_goal


@dataclasses.dataclass(frozen=True)
class RouteLayerConfig:
    """When the route layer searches and when it switches routes (SI units)."""

    replan_period_s: float = param(0.5, gt=0.0, doc="search at least this often (s)")
    end_margin_m: float = param(3.0, ge=0.0, doc="search again this close to a frontier end (m)")
    switch_margin_m: float = param(1.0, ge=0.0, doc="a new route must be this much cheaper (m)")
    switch_share: float = param(0.1, ge=0.0, lt=1.0, doc="... and this share cheaper")
    same_route_m: float = param(0.5, gt=0.0, doc="routes this close are the same way round (m)")
    on_reference_m: float = param(0.2, ge=0.0,
                                  doc="a route this close to the reference is the reference (m)")
    rejoin_m: float = param(8.0, gt=0.0, doc="fade from the route's end back to the reference (m)")
    simplify_m: float = param(0.02, gt=0.0, doc="tolerance of the handed-over polyline (m)")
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

    def reset(self) -> None:
        self.route: RouteResult | None = None
        self._last_search_s = -math.inf
        self.searches = 0
        self.switches = 0
        self.plan_ms: list[float] = []

    def update(self, time_s: float, pose_xy_yaw: Any, snapshot: MapSnapshot,
               forbidden: np.ndarray | None, reference_xy: np.ndarray, goal_xy: Any,
               goal_tolerance_m: float, threshold_j: float) -> RouteUpdate:
        """The route for this control step and the reference the NMPC tracks."""
        c = self.config
        t0 = time.perf_counter()
        pose = np.asarray(pose_xy_yaw, float)
        ref = np.asarray(reference_xy, float)
        ny, nx = snapshot.shape
        view = map_view.fill_window(snapshot, (slice(0, ny), slice(0, nx)),
                                    max_gap_m=c.occlusion_gap_m, **self._rule)
        grids = self.search.grids(view, forbidden, threshold_j, ref)
        goal = local_goal(ref, goal_xy, pose, view)
        current, cur_value, closed, near_end = self._current(grids, pose, goal)
        due = time_s - self._last_search_s >= c.replan_period_s
        searched = switched = False
        if current is None or closed or near_end or due:
            new = self.search.search(grids, pose, goal, goal_tolerance_m)
            self._last_search_s = time_s
            self.searches += 1
            self.plan_ms.append(new.plan_ms)
            searched = True
            if not new.found:
                switched = self.route is not None
                self.route = None
                current = None
            elif current is None or closed or self._better(new, current, cur_value):
                switched = current is not None and not self._same(new, current)
                self.route = new
                current = new.poses_xy_yaw
            if switched:
                self.switches += 1
        info: dict[str, Any] = {"searched": searched, "switched": switched,
                                "layer_ms": (time.perf_counter() - t0) * 1e3}
        if searched:
            info.update(search_ms=new.plan_ms, expansions=new.expansions, ended=new.ended)
        if self.route is None or current is None:
            why = self._why(new if searched else None, threshold_j)
            return RouteUpdate(ref, None, searched, switched, why, info)
        poses = self.route.poses_xy_yaw
        info["on_reference"] = on_ref = self._on_reference(poses, ref)
        handed = ref if on_ref else self._handed_over(poses, ref)
        return RouteUpdate(handed, self.route, searched, switched, None, info)

    # -- the route being driven ----------------------------------------------------------
    def _current(self, grids: Any, pose: np.ndarray, goal: tuple[float, float]
                 ) -> tuple[np.ndarray | None, float, bool, bool]:
        """The route's poses from the robot on, its value on today's map, whether the map now
        closes it, and whether the robot nears the end of a frontier route."""
        if self.route is None:
            return None, math.inf, False, False
        poses = self.route.poses_xy_yaw
        i = int(np.argmin(np.hypot(poses[:, 0] - pose[0], poses[:, 1] - pose[1])))
        ahead = poses[i:]
        if ahead.shape[0] < 2:
            return None, math.inf, False, True
        cost, first_closed, first_frontier = self.search.route_cost(grids, ahead, pose[:2])
        closed = first_closed >= 0
        end = ahead[first_frontier] if first_frontier >= 0 else ahead[-1]
        value = cost + self.search.rest_value(grids, float(end[0]), float(end[1]), *goal)
        rest_m = float(np.sum(np.hypot(*np.diff(ahead[:, :2], axis=0).T)))
        near_end = self.route.ended != "goal" and rest_m < self.config.end_margin_m
        return ahead, value, closed, near_end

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
    def _handed_over(self, route: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """The route ahead, then the reference shifted by the route end's offset and faded
        back onto it over ``rejoin_m``; simplified to ``simplify_m``."""
        c = self.config
        end = route[-1]
        geo = path_geometry(ref)
        s_end = project_onto_path(ref, float(end[0]), float(end[1]))
        px = np.interp(s_end, geo.s_cum_m, geo.points_xy[:, 0])
        py = np.interp(s_end, geo.s_cum_m, geo.points_xy[:, 1])
        offset = np.array([end[0] - px, end[1] - py])
        tail_s = np.arange(s_end + 0.5, geo.length_m + 1e-9, 0.5)
        if tail_s.size == 0 or geo.length_m - s_end < 0.5:
            # past the reference's end: straight on along the route's last heading
            tail = end[:2] + np.outer([2.0, 5.0], [math.cos(end[2]), math.sin(end[2])])
        else:
            fade = np.clip(1.0 - (tail_s - s_end) / c.rejoin_m, 0.0, 1.0)
            tail = np.stack([np.interp(tail_s, geo.s_cum_m, geo.points_xy[:, 0]),
                             np.interp(tail_s, geo.s_cum_m, geo.points_xy[:, 1])], axis=1)
            tail = tail + fade[:, None] * offset
            if geo.length_m > tail_s[-1] + 1e-6:
                tail = np.vstack([tail, geo.points_xy[-1]])
        points = np.vstack([route[:, :2], tail])
        return simplify(points, c.simplify_m)

    @staticmethod
    def _why(result: RouteResult | None, threshold_j: float) -> str:
        if result is None or result.blocked_xy.size == 0:
            return f"no route at {threshold_j:g} J: every way ends in cells the map closes"
        xy = result.blocked_xy
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        near = ", ".join(f"({x:.2f}, {y:.2f})" for x, y in xy[:3])
        return (f"no route at {threshold_j:g} J: {xy.shape[0]} known cells close the way "
                f"(nearest the goal {near}; within x {lo[0]:.2f}..{hi[0]:.2f} m, "
                f"y {lo[1]:.2f}..{hi[1]:.2f} m)")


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
