"""Route search over the known map: a hybrid A* with the car's Ackermann arcs.

:meth:`RouteSearch.search` finds, from the rear axle's pose, the cheapest forward route of arcs no
tighter than 90 % of the smallest turning radius towards a *local goal* (the scenario's goal
when it is on the map, else where the reference leaves the map). What the search reads of the
map (the planner's view, :mod:`testbed.control.map_view`, as the NMPC sees it):

- *hard-blocked* cells, never entered by the car's footprint: known cells that are not
  climbable (``H >= R``: walls, poles, cones), forbidden cells (closed lanes, off the road),
  and, at a zero threshold, every hazard (``lambda > 0``);
- *unobserved* cells, never entered either: a route reaching them ends there (a *frontier*),
  valued as if the unseen rest were free; the map grows and the route is searched again;
- hazards the threshold lets the car cross (``0 < H < R`` at a positive threshold) cost the
  time of crossing them at the speed the threshold allows: ``v_a = sqrt(2 r_th / (m cos^2
  Psi(H)))`` (the paper's r with K = 1), ``v_max / v_a - 1`` metres per metre driven.

The cost of a route is its length, plus ``deviation_weight`` times the rear axle's distance
from the reference per metre, plus those crossing times, plus small curvature and steering
change terms. The search is geometric: the NMPC chooses the speed along the route under the
paper's hard ``E[r] <= r_threshold`` and every executed plan is verified exactly; what the
search adds is the way around. No pybullet here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from types import ModuleType
from typing import Any

import numpy as np
from scipy import ndimage

from testbed.config import param, validate_fields
from testbed.control.reference import arc_length_at, path_geometry
from testbed.mapping.snapshot import MapSnapshot
from testbed.planning import search_core
from testbed.risk.energy import max_speed_for_energy_mps

_kernels: ModuleType | None
try:  # numba is optional: without it the same functions run as Python
    from testbed.planning import search_kernels as _kernels
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _kernels = None


@dataclasses.dataclass(frozen=True)
class RouteSearchConfig:
    """Settings of the route search (SI units)."""

    step_m: float = param(0.5, gt=0.0, doc="arc length of one motion primitive (m)")
    samples_per_step: int = param(5, ge=1, doc="footprint checks along a primitive")
    cell_m: float = param(0.25, gt=0.0, doc="position lattice for merging states (m)")
    heading_bins: int = param(72, ge=8, doc="heading lattice for merging states")
    steer_share: float = param(0.9, gt=0.0, le=1.0,
                               doc="share of the steering limit the arcs use")
    arcs: int = param(5, ge=3, doc="curvatures tried per expansion (odd)")
    margin_m: float = param(0.1, ge=0.0, doc="clearance between footprint and blocked cells (m)")
    deviation_weight_per_m: float = param(0.5, ge=0.0,
                                          doc="cost per metre per metre off the reference")
    curvature_weight_m: float = param(0.5, ge=0.0, doc="cost of |curvature| per metre (m^2)")
    switch_weight_m2: float = param(2.0, ge=0.0, doc="cost of a curvature change (m^2)")
    max_expansions: int = param(12000, ge=1, doc="search effort cap (~70 ms)")
    # A* first, on a third of the effort: its routes are the cheapest (a weighted search heads
    # for the goal and leaves a slightly turned car's heading error uncorrected, drifting off
    # the reference); when it runs out, weighted A* on the whole effort (going around on a
    # fully known map costs far more than the straight line the heuristic sees)
    heuristic_weight: float = param(1.5, ge=1.0,
                                    doc="weighted A*'s factor when plain A* runs out")
    # a car already inside the clearance (the NMPC keeps only its own, smaller margin) may
    # drive away: the clearance grows from the bare footprint at the start over this distance
    clearance_ramp_m: float = param(1.5, ge=0.0, doc="distance to reach the full clearance (m)")
    # the steepest heading off the reference assumed when a frontier route's way back to the
    # reference is valued (it lies in unseen ground, so the search cannot walk it)
    return_heading_rad: float = param(0.5, gt=0.0, lt=1.5,
                                      doc="heading of the assumed way back to the reference")
    # the NMPC's own (NMPCConfig.zero_threshold_j; the nmpc controller passes it): a threshold
    # this low closes every hazard, for the route as for the corridor
    zero_threshold_j: float = param(1e-6, ge=0.0, doc="thresholds up to this close hazards (J)")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.arcs % 2 == 0:
            raise ValueError(f"arcs must be odd, got {self.arcs}")


@dataclasses.dataclass(frozen=True, eq=False)
class MapMasks:
    """What the route layer reads of one map every step (cheap): the map's grid, why each cell
    is hard-blocked (0: it is not; 1, 2, 3: :data:`BLOCK_KINDS`), the unobserved cells, the
    hazards the threshold lets the car cross, H."""

    origin_xy: tuple[float, float]
    resolution_m: float
    hard_kind: np.ndarray
    unknown: np.ndarray
    hazard: np.ndarray
    height_m: np.ndarray
    threshold_j: float

    @property
    def hard(self) -> np.ndarray:
        return self.hard_kind > 0


@dataclasses.dataclass(frozen=True, eq=False)
class SearchGrids:
    """What the search reads of one map, on the map's own grid (``(ny, nx)``, metres)."""

    origin_xy: tuple[float, float]
    resolution_m: float
    dist_hard_m: np.ndarray  # distance from each cell centre to the nearest hard-blocked one
    dist_unknown_m: np.ndarray  # ... to the nearest unobserved one
    nearest_hard: np.ndarray  # (2, ny, nx) index of that nearest hard-blocked cell
    penalty: np.ndarray  # crossing time of the worst hazard within a disc radius (m per m)
    deviation_m: np.ndarray  # distance from the reference (capped)
    hard_kind: np.ndarray  # why a cell is hard-blocked: 0 not, then BLOCK_KINDS' order
    height_m: np.ndarray  # the view's H (for the reasons given)


#: what hard-blocks a cell, by ``SearchGrids.hard_kind`` (1, 2, 3)
BLOCK_KINDS = ("not climbable (H >= R)", "forbidden", "hazard (closed at 0 J)")


@dataclasses.dataclass(frozen=True, eq=False)
class RouteResult:
    """One search's outcome.

    Attributes:
        poses_xy_yaw: ``(n, 3)`` the route's rear-axle poses every ``step_m / samples`` metres
            from the start (the start first); ``(1, 3)`` (the start) when there is none.
        ended: ``"goal"`` (reaches the local goal), ``"frontier"`` (ends where unobserved
            ground begins) or ``"none"`` (every way is closed by known cells).
        cost: the route's cost (its length and penalties, metres).
        value: ``cost`` plus the assumed rest to the local goal (:meth:`RouteSearch.rest_value`;
            how routes compare).
        local_goal_xy: where the search was heading.
        expansions: nodes expanded.
        plan_ms: wall time of the search (grids included).
        blocked_xy: ``(m, 2)`` centres of the known cells that closed arcs (hard-blocked),
            the nearest to the local goal first.
        blockage: when ``ended == "none"``, what closes the way: each connected group of
            hard-blocked cells that closed an arc, with why and where ("" otherwise).
    """

    poses_xy_yaw: np.ndarray
    ended: str
    cost: float
    value: float
    local_goal_xy: tuple[float, float]
    expansions: int
    plan_ms: float
    blocked_xy: np.ndarray
    blockage: str = ""

    @property
    def found(self) -> bool:
        return self.ended != "none"


class RouteSearch:
    """The hybrid A* for one robot (see the module docstring).

    Args:
        robot: ``RobotConfig`` (wheelbase, track, wheel radius and width, steering limit,
            speed limit, mass).
        config: the search's settings.
        use_numba: None compiles the loops when numba is importable, False runs them as
            Python (the same functions), True requires numba.
    """

    def __init__(self, robot: Any, config: RouteSearchConfig | None = None,
                 use_numba: bool | None = None) -> None:
        from testbed.compiled import use_kernels
        from testbed.risk.energy import WheelModel

        self.config = c = config or RouteSearchConfig()
        self.robot = robot
        self.wheel = WheelModel.from_robot(robot)
        self._core: Any = _kernels if use_kernels(use_numba, _kernels is not None) else (
            search_core)
        wheelbase = float(robot.wheelbase_m)
        radius = float(robot.wheel_radius_m)
        half_width = 0.5 * (float(robot.track_m) + float(robot.wheel_width_m))
        # the tyres' footprint, from a wheel radius behind the rear axle to one ahead of the
        # front axle, covered by discs: n discs over the length leave squares of half-side
        # ``half_width`` by ``length / 2n`` whose half-diagonal is the radius
        rear, front = -radius, wheelbase + radius
        n = max(1, math.ceil((front - rear) / (2.0 * half_width)))
        piece = (front - rear) / n
        self.disc_offsets_m = rear + piece * (np.arange(n) + 0.5)
        self.body_radius_m = math.hypot(half_width, 0.5 * piece)
        kappa_max = c.steer_share * math.tan(float(robot.max_steer_rad)) / wheelbase
        self.curvatures = np.linspace(-kappa_max, kappa_max, c.arcs)
        self.v_max = float(robot.max_speed_mps)

    def disc_radius_m(self, resolution_m: float) -> float:
        """The discs' radius as checked on a grid: the body's, the margin, and a cell (cell
        centre distances stand for distances to the cells' nearest points)."""
        return self.body_radius_m + self.config.margin_m + resolution_m

    def _exempt_radius_m(self, resolution_m: float) -> float:
        """Around the start, unobserved cells count as free: the car's own footprint (the lidar
        never sees under the car) and its clearance."""
        return float(self.disc_offsets_m.max()) + self.disc_radius_m(resolution_m) + 0.3

    # -- grids ---------------------------------------------------------------------------
    def masks(self, snapshot: MapSnapshot, forbidden: np.ndarray | None, threshold_j: float
              ) -> MapMasks:
        """The cells the search may not enter and why, on ``snapshot`` (the planner's view)."""
        known = np.asarray(snapshot.known, bool)
        lam = np.asarray(snapshot.lambda_, float)
        hgt = np.asarray(snapshot.height_diff_m, float)
        hard = known & (hgt >= self.wheel.wheel_radius_m)
        kind = hard.astype(np.int8)
        if forbidden is not None:
            closed = np.asarray(forbidden, bool) & ~hard
            kind[closed] = 2
            hard |= closed
        hazard = known & (lam > 0.0) & ~hard
        if threshold_j <= self.config.zero_threshold_j:
            kind[hazard] = 3
            hard |= hazard
            hazard[:] = False
        return MapMasks(snapshot.origin_xy, snapshot.resolution_m, kind, ~known & ~hard, hazard,
                        hgt, float(threshold_j))

    def grids(self, masks: MapMasks, reference_xy: np.ndarray) -> SearchGrids:
        """The search's distance, penalty and deviation grids (the costly part: a search)."""
        res = masks.resolution_m
        hard, unknown, hazard, hgt = masks.hard, masks.unknown, masks.hazard, masks.height_m
        if hard.any():
            dist_hard, nearest = ndimage.distance_transform_edt(~hard, return_indices=True)
        else:
            dist_hard = np.full(hard.shape, np.inf)
            nearest = np.full((2, *hard.shape), -1, np.int64)
        dist_unknown = (ndimage.distance_transform_edt(~unknown) if unknown.any()
                        else np.full(hard.shape, np.inf))
        penalty = np.zeros(hard.shape)
        if hazard.any():
            w = self.wheel
            v_a = max_speed_for_energy_mps(masks.threshold_j, hgt[hazard],
                                           stiffness_n_per_m=w.stiffness_n_per_m,
                                           mass_kg=w.mass_kg, wheel_radius_m=w.wheel_radius_m)
            penalty[hazard] = np.maximum(self.v_max / np.minimum(v_a, self.v_max) - 1.0, 0.0)
            size = 2 * math.ceil(self.disc_radius_m(res) / res) + 1
            penalty = ndimage.maximum_filter(penalty, size=size, mode="constant")
        ny, nx = hard.shape
        x0, y0 = masks.origin_xy
        ref = _near_window(np.asarray(reference_xy, float), x0, y0, nx * res, ny * res)
        deviation = self._core.polyline_distance(ref, x0, y0, res, ny, nx, 20.0)
        return SearchGrids((x0, y0), res, dist_hard * res, dist_unknown * res, nearest,
                           penalty, deviation, masks.hard_kind, hgt)

    def first_closed(self, masks: MapMasks, poses: np.ndarray) -> int:
        """The first of ``poses`` whose footprint (with the full clearance) reaches a
        hard-blocked cell, -1 when none: the search's own test, without its grids."""
        r = self.disc_radius_m(masks.resolution_m)
        return int(self._core.first_hit(
            masks.hard, np.ascontiguousarray(poses, float), masks.origin_xy[0],
            masks.origin_xy[1], masks.resolution_m, self.disc_offsets_m, r, False))

    # -- search --------------------------------------------------------------------------
    def search(self, grids: SearchGrids, start_xy_yaw: Any, local_goal_xy: Any,
               goal_tolerance_m: float) -> RouteResult:
        """The cheapest route from ``start_xy_yaw`` on ``grids`` (see the module docstring)."""
        t0 = time.perf_counter()
        c = self.config
        x, y, yaw = (float(v) for v in start_xy_yaw)
        gx, gy = (float(v) for v in local_goal_xy)
        x0, y0 = grids.origin_xy
        res = grids.resolution_m
        r = self.disc_radius_m(res)
        exempt = self._exempt_radius_m(res)
        max_nodes = c.max_expansions * c.arcs + 1
        spent = 0
        for weight, budget in ((1.0, max(c.max_expansions // 3, 1)),
                               (c.heuristic_weight, c.max_expansions)):
            nodes, end, ended, expansions, blocked, n_blocked = (
                self._core.hybrid_astar(
                    grids.dist_hard_m, grids.dist_unknown_m, grids.penalty, grids.deviation_m,
                    x0, y0, res, x, y, yaw, gx, gy, float(goal_tolerance_m),
                    self.disc_offsets_m, r, self.body_radius_m, c.clearance_ramp_m, exempt,
                    self.curvatures, c.step_m,
                    c.samples_per_step, c.cell_m, c.heading_bins, c.deviation_weight_per_m,
                    c.curvature_weight_m, c.switch_weight_m2, budget, max_nodes, weight))
            spent += int(min(expansions, budget))
            if expansions <= budget:  # finished within its effort
                break
        expansions = spent
        blocked_xy = self._blocked_cells(grids, blocked[:n_blocked], gx, gy)
        if end < 0:
            poses = np.array([[x, y, yaw]])
            return RouteResult(poses, "none", math.inf, math.inf, (gx, gy), int(expansions),
                               (time.perf_counter() - t0) * 1e3, blocked_xy,
                               describe_blockage(grids, blocked_xy))
        poses = self._poses(nodes, int(end))
        cost = float(nodes[end, 3])
        value = cost + self.rest_value(grids, nodes[end, 0], nodes[end, 1], gx, gy)
        return RouteResult(poses, "goal" if ended == 0 else "frontier", cost, value, (gx, gy),
                           int(expansions), (time.perf_counter() - t0) * 1e3, blocked_xy)

    def rest_value(self, grids: SearchGrids, x: float, y: float, gx: float, gy: float) -> float:
        """What the unseen rest of a route ending at ``(x, y)`` is assumed to cost: the straight
        line to the local goal, and the deviation integral of getting back to the reference
        (off by ``d``) at ``return_heading_rad``: ``w d^2 / (2 tan(heading))``."""
        res = grids.resolution_m
        ny, nx = grids.deviation_m.shape
        ix = min(max(int((x - grids.origin_xy[0]) / res), 0), nx - 1)
        iy = min(max(int((y - grids.origin_xy[1]) / res), 0), ny - 1)
        d = float(grids.deviation_m[iy, ix])
        back = self.config.deviation_weight_per_m * d * d / (
            2.0 * math.tan(self.config.return_heading_rad))
        return math.hypot(gx - x, gy - y) + back

    def way_on(self, masks: MapMasks, pose: Any, probe_m: float) -> str:
        """The way on from ``pose`` (a frontier route's end), probed with the search's arcs over
        ``probe_m``: ``"frontier"`` when one reaches unobserved ground (or leaves the map)
        before a blocked cell, ``"open"`` when none does but one runs the whole length clear
        (the map has grown past the end), ``"closed"`` when every arc is closed (the route
        leads into something)."""
        res = masks.resolution_m
        r = self.disc_radius_m(res)
        x, y, yaw = (float(v) for v in pose)
        ds = self.config.step_m / self.config.samples_per_step
        core = self._core
        x0, y0 = masks.origin_xy
        hard, unknown = masks.hard, masks.unknown
        steps = max(1, round(probe_m / ds))
        way = "closed"
        for kappa in self.curvatures:
            for j in range(1, steps + 1):
                qx, qy, qyaw = core.arc_pose(x, y, yaw, float(kappa), j * ds)
                if core.disc_hit(hard, qx, qy, qyaw, x0, y0, res, self.disc_offsets_m, r,
                                 False):
                    break
                if core.disc_hit(unknown, qx, qy, qyaw, x0, y0, res, self.disc_offsets_m, r,
                                 True):
                    return "frontier"
            else:
                way = "open"
        return way

    def route_cost(self, grids: SearchGrids, poses: np.ndarray, start_xy: Any
                   ) -> tuple[float, int, int]:
        """An existing route's cost on ``grids`` from its first pose, and the index of its
        first closed and first frontier pose (-1: none); see
        :func:`~testbed.planning.search_core.route_cost`."""
        res = grids.resolution_m
        r = self.disc_radius_m(res)
        exempt = self._exempt_radius_m(res)
        cost, closed, frontier = self._core.route_cost(
            np.ascontiguousarray(poses, float), grids.dist_hard_m, grids.dist_unknown_m,
            grids.penalty, grids.deviation_m, grids.origin_xy[0], grids.origin_xy[1], res,
            self.disc_offsets_m, r, self.config.deviation_weight_per_m, float(start_xy[0]),
            float(start_xy[1]), exempt)
        return float(cost), int(closed), int(frontier)

    def _poses(self, nodes: np.ndarray, end: int) -> np.ndarray:
        """The dense poses from the start to node ``end`` (the arcs re-sampled)."""
        chain = []
        i = end
        while i > 0:
            chain.append(i)
            i = int(nodes[i, 4])
        c = self.config
        ds = c.step_m / c.samples_per_step
        out = [nodes[0, :3].copy()]
        for i in reversed(chain):
            p = nodes[int(nodes[i, 4])]
            kappa = self.curvatures[int(nodes[i, 5])]
            for j in range(1, c.samples_per_step + 1):
                out.append(np.array(search_core.arc_pose(p[0], p[1], p[2], kappa, j * ds)))
        return np.array(out)

    @staticmethod
    def _blocked_cells(grids: SearchGrids, cells: np.ndarray, gx: float, gy: float
                       ) -> np.ndarray:
        """The hard-blocked cells that closed arcs (the nearest blocked cell to each checked
        point), unique, world centres, nearest to the local goal first."""
        if cells.size == 0:
            return np.zeros((0, 2))
        iy, ix = grids.nearest_hard[0][cells[:, 0], cells[:, 1]], \
            grids.nearest_hard[1][cells[:, 0], cells[:, 1]]
        uniq = np.unique(np.stack([iy, ix], axis=1), axis=0)
        res = grids.resolution_m
        xy = np.stack([grids.origin_xy[0] + (uniq[:, 1] + 0.5) * res,
                       grids.origin_xy[1] + (uniq[:, 0] + 0.5) * res], axis=1)
        order = np.argsort(np.hypot(xy[:, 0] - gx, xy[:, 1] - gy), kind="stable")
        return xy[order]


def describe_blockage(grids: SearchGrids, blocked_xy: np.ndarray) -> str:
    """What closes the way, from the cells ``blocked_xy`` that closed the search's arcs: the
    connected group of each kind of blocked cells they lie in (a forbidden area, which may be
    everything off the road, by the extent of the blocking cells only), largest first."""
    if blocked_xy.size == 0:
        return "every way ends in known blocked cells"
    res = grids.resolution_m
    x0, y0 = grids.origin_xy
    ix = np.floor((blocked_xy[:, 0] - x0) / res).astype(int)
    iy = np.floor((blocked_xy[:, 1] - y0) / res).astype(int)
    found = []
    for k, name in enumerate(BLOCK_KINDS, start=1):
        labels, _ = ndimage.label(grids.hard_kind == k, structure=np.ones((3, 3), bool))
        here = labels[iy, ix]
        for g in np.unique(here[here > 0]):
            if name == "forbidden":
                cy, cx = iy[here == g], ix[here == g]
            else:
                cy, cx = np.nonzero(labels == g)
            found.append((cy.size, name, cy, cx))
    parts = []
    for count, name, cy, cx in sorted(found, key=lambda f: -f[0]):
        parts.append(
            f"{name} at x {x0 + cx.min() * res:.1f}..{x0 + (cx.max() + 1) * res:.1f} m, "
            f"y {y0 + cy.min() * res:.1f}..{y0 + (cy.max() + 1) * res:.1f} m "
            f"({count} cells, H up to {grids.height_m[cy, cx].max():.2f} m)")
    return "; ".join(parts)


def local_goal(reference_xy: np.ndarray, goal_xy: Any, pose_xy: Any, snapshot: MapSnapshot,
               inset_m: float = 0.5) -> tuple[float, float]:
    """Where the search heads: the goal when it lies on the map (``inset_m`` inside its
    edges), else the first point ahead of the robot's projection where the reference leaves
    that area (or its end on the map)."""
    ny, nx = snapshot.shape
    res = snapshot.resolution_m
    x0, y0 = snapshot.origin_xy
    lo = np.array([x0 + inset_m, y0 + inset_m])
    hi = np.array([x0 + nx * res - inset_m, y0 + ny * res - inset_m])
    g = np.asarray(goal_xy, float)
    if np.all(g >= lo) and np.all(g <= hi):
        return float(g[0]), float(g[1])
    ref = np.asarray(reference_xy, float)
    geo = path_geometry(ref)
    s0 = arc_length_at(geo, float(pose_xy[0]), float(pose_xy[1]))
    ds = 0.5 * res
    s = np.arange(s0, geo.length_m + ds, ds)
    px = np.interp(s, geo.s_cum_m, geo.points_xy[:, 0])
    py = np.interp(s, geo.s_cum_m, geo.points_xy[:, 1])
    inside = (px >= lo[0]) & (px <= hi[0]) & (py >= lo[1]) & (py <= hi[1])
    if not inside.any():
        return float(px[0]), float(py[0])
    first_in = int(np.argmax(inside))
    out = np.nonzero(~inside[first_in:])[0]
    k = first_in + (int(out[0]) - 1 if out.size else inside.size - first_in - 1)
    return float(px[k]), float(py[k])


def _near_window(ref: np.ndarray, x0: float, y0: float, w: float, h: float,
                 pad_m: float = 20.0) -> np.ndarray:
    """The reference's segments that come within ``pad_m`` of the map (a long reference is
    mostly far away); at least one segment."""
    lo = np.array([x0 - pad_m, y0 - pad_m])
    hi = np.array([x0 + w + pad_m, y0 + h + pad_m])
    a, b = ref[:-1], ref[1:]
    near = np.all(np.maximum(a, b) >= lo, axis=1) & np.all(np.minimum(a, b) <= hi, axis=1)
    # a writable copy: the kernels are compiled for the warm-up's writable arrays (a read-only
    # reference would compile a second signature in the middle of a run)
    if not near.any():
        return np.array(ref[-2:], float)
    idx = np.nonzero(near)[0]
    return np.array(ref[idx[0]:idx[-1] + 2], float)
