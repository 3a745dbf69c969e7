"""The route search's inner loops, written once: plain Python that numba compiles as it is.

:mod:`testbed.planning.route_search` calls the compiled versions (``numba.njit`` of these very
functions, cached on disk) when numba is importable, and the functions themselves otherwise;
the tests run both on the same maps. Everything here works on grids prepared by the caller
(``(ny, nx)`` arrays indexed ``[iy, ix]``, cell ``[0, 0]`` with its lower-left corner at
``(x0, y0)``, cells of ``res`` metres), so that it needs nothing but ``math`` and numpy arrays.

The car is a set of discs of radius ``disc_radius`` centred on its axis at ``disc_offsets``
(metres ahead of the rear axle) covering its footprint; a pose is *closed* when a disc reaches
a hard-blocked cell (``dist_hard < disc_radius``: not climbable, forbidden, a hazard at 0 J),
*at the frontier* when it reaches an unobserved cell (``dist_unknown``) or leaves the grid.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

# how a pose is classified (returned by pose_status)
FREE = 0
CLOSED = 1
FRONTIER = 2


def pose_status(
    x: float, y: float, yaw: float, dist_hard: np.ndarray, dist_unknown: np.ndarray,
    x0: float, y0: float, res: float, disc_offsets: np.ndarray, disc_radius: float,
    exempt_x: float, exempt_y: float, exempt_radius: float,
) -> tuple[int, int, int]:
    """FREE, CLOSED or FRONTIER for the car at rear-axle pose ``(x, y, yaw)``, and the cell
    ``(iy, ix)`` that decided it (-1, -1 when free). Unobserved cells within
    ``exempt_radius`` of ``(exempt_x, exempt_y)`` (under the car at the start: the lidar never
    sees them) count as free."""
    ny, nx = dist_hard.shape
    c = math.cos(yaw)
    s = math.sin(yaw)
    status = FREE
    cell_y = -1
    cell_x = -1
    for k in range(disc_offsets.size):
        px = x + disc_offsets[k] * c
        py = y + disc_offsets[k] * s
        ix = math.floor((px - x0) / res)
        iy = math.floor((py - y0) / res)
        if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
            if status == FREE:
                status, cell_y, cell_x = FRONTIER, iy, ix
            continue
        if dist_hard[iy, ix] < disc_radius:
            return CLOSED, iy, ix
        if (status == FREE and dist_unknown[iy, ix] < disc_radius
                and math.hypot(px - exempt_x, py - exempt_y) > exempt_radius):
            status, cell_y, cell_x = FRONTIER, iy, ix
    return status, cell_y, cell_x


def disc_hit(
    mask: np.ndarray, x: float, y: float, yaw: float, x0: float, y0: float, res: float,
    disc_offsets: np.ndarray, disc_radius: float, off_grid: bool,
) -> bool:
    """Whether a disc of the car at rear-axle pose ``(x, y, yaw)`` reaches a ``mask`` cell: a
    cell whose centre lies within ``disc_radius`` of the centre of the disc's cell (the same
    test as a distance transform read at that cell). A disc off the grid counts as
    ``off_grid``."""
    ny, nx = mask.shape
    c = math.cos(yaw)
    s = math.sin(yaw)
    reach = math.ceil(disc_radius / res)
    r2 = (disc_radius / res) ** 2
    for k in range(disc_offsets.size):
        ix = math.floor((x + disc_offsets[k] * c - x0) / res)
        iy = math.floor((y + disc_offsets[k] * s - y0) / res)
        if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
            if off_grid:
                return True
            continue
        for jy in range(max(iy - reach, 0), min(iy + reach + 1, ny)):
            for jx in range(max(ix - reach, 0), min(ix + reach + 1, nx)):
                if mask[jy, jx] and (jy - iy) ** 2 + (jx - ix) ** 2 < r2:
                    return True
    return False


def first_hit(
    mask: np.ndarray, poses: np.ndarray, x0: float, y0: float, res: float,
    disc_offsets: np.ndarray, disc_radius: float, off_grid: bool,
) -> int:
    """The index of the first of the rear-axle ``poses`` (n, 3) at which :func:`disc_hit`
    holds, -1 when none."""
    for i in range(poses.shape[0]):
        if disc_hit(mask, poses[i, 0], poses[i, 1], poses[i, 2], x0, y0, res, disc_offsets,
                    disc_radius, off_grid):
            return i
    return -1


def sample_cost(
    x: float, y: float, yaw: float, penalty: np.ndarray, deviation: np.ndarray,
    x0: float, y0: float, res: float, disc_offsets: np.ndarray, w_dev: float,
) -> float:
    """Cost per metre at a pose: 1 (length), ``w_dev`` times the rear axle's distance from the
    reference (``deviation``), and the largest hazard ``penalty`` under the discs (the time a
    crossing at the speed the threshold allows costs beyond full speed, in metres)."""
    ny, nx = penalty.shape
    ix = math.floor((x - x0) / res)
    iy = math.floor((y - y0) / res)
    dev = deviation[min(max(iy, 0), ny - 1), min(max(ix, 0), nx - 1)]
    c = math.cos(yaw)
    s = math.sin(yaw)
    worst = 0.0
    for k in range(disc_offsets.size):
        jx = math.floor((x + disc_offsets[k] * c - x0) / res)
        jy = math.floor((y + disc_offsets[k] * s - y0) / res)
        if 0 <= jx < nx and 0 <= jy < ny and penalty[jy, jx] > worst:
            worst = penalty[jy, jx]
    return 1.0 + w_dev * dev + worst


def arc_pose(x: float, y: float, yaw: float, curvature: float, length: float
             ) -> tuple[float, float, float]:
    """The rear axle's pose after ``length`` metres on a circle of ``curvature`` [1/m]."""
    if abs(curvature) < 1e-9:
        return x + length * math.cos(yaw), y + length * math.sin(yaw), yaw
    yaw1 = yaw + curvature * length
    return (x + (math.sin(yaw1) - math.sin(yaw)) / curvature,
            y - (math.cos(yaw1) - math.cos(yaw)) / curvature, yaw1)


def hybrid_astar(
    dist_hard: np.ndarray, dist_unknown: np.ndarray, penalty: np.ndarray,
    deviation: np.ndarray, x0: float, y0: float, res: float,
    start_x: float, start_y: float, start_yaw: float,
    goal_x: float, goal_y: float, goal_tolerance: float,
    disc_offsets: np.ndarray, disc_radius: float, disc_radius_start: float, ramp_m: float,
    exempt_radius: float, curvatures: np.ndarray, step_m: float, n_sub: int, cell_m: float,
    n_heading: int, w_dev: float, w_curvature: float, w_switch: float, max_expansions: int,
    max_nodes: int, heuristic_weight: float,
) -> tuple[np.ndarray, int, int, int, np.ndarray, int]:
    """Hybrid A* from the rear-axle start pose towards ``goal``, forward arcs only.

    Each expansion tries the arcs of ``curvatures`` over ``step_m`` (checked at ``n_sub``
    points); states are merged on a ``cell_m`` x ``cell_m`` x ``2 pi / n_heading`` lattice.
    The cost of an arc is the integral of :func:`sample_cost` plus ``w_curvature |k| step_m``
    and ``w_switch |k - k_parent|`` (smooth routes); the heuristic is the straight-line
    distance to the goal (admissible: every metre costs at least 1), weighted by
    ``heuristic_weight`` in the open list's order (weighted A*: a route at most that many
    times the cheapest one's cost, for far fewer expansions where going around costs much
    more than the straight line). The discs' radius grows
    from ``disc_radius_start`` at the start to ``disc_radius`` over the first ``ramp_m``: a car
    that stands closer to an obstacle than the full clearance may still drive away from it.

    A node whose arc reaches unobserved ground is a *frontier* node: the route may end there,
    valued at ``g + h`` (as if the unseen rest were free). The search stops at the goal, or
    when the cheapest open node cannot beat the best frontier node, or after
    ``max_expansions``.

    Returns ``(nodes (n, 7): x, y, yaw, g, parent, curvature index, arc length), end node
    (-1: none), how it ended (0 goal, 1 frontier, 2 no route), expansions, blocked cells
    (m, 2) (iy, ix) that closed arcs, blocked count)``.
    """
    ny, nx = dist_hard.shape
    n_cx = math.ceil(nx * res / cell_m) + 1
    n_cy = math.ceil(ny * res / cell_m) + 1
    best_g = np.full(n_cx * n_cy * n_heading, np.inf)
    nodes = np.empty((max_nodes, 7))
    blocked = np.empty((4096, 2), np.int64)
    n_blocked = 0
    two_pi = 2.0 * math.pi
    nodes[0, 0] = start_x
    nodes[0, 1] = start_y
    nodes[0, 2] = start_yaw
    nodes[0, 3] = 0.0
    nodes[0, 4] = -1.0
    k_mid = curvatures.size // 2
    nodes[0, 5] = float(k_mid)
    nodes[0, 6] = 0.0
    n_nodes = 1
    heap = [(heuristic_weight * math.hypot(goal_x - start_x, goal_y - start_y), 0)]
    best_end = -1
    best_end_value = np.inf
    ended = 2
    expansions = 0
    ds = step_m / n_sub
    while len(heap) > 0:
        _f, node = heapq.heappop(heap)
        x = nodes[node, 0]
        y = nodes[node, 1]
        yaw = nodes[node, 2]
        g = nodes[node, 3]
        if g + math.hypot(goal_x - x, goal_y - y) >= best_end_value:
            ended = 1
            break
        if math.hypot(goal_x - x, goal_y - y) <= goal_tolerance:
            best_end = node
            ended = 0
            break
        expansions += 1
        if expansions > max_expansions:
            break
        k_parent = curvatures[int(nodes[node, 5])]
        for ki in range(curvatures.size):
            kappa = curvatures[ki]
            cost = w_curvature * abs(kappa) * step_m + w_switch * abs(kappa - k_parent)
            px, py, pyaw = x, y, yaw
            state = FREE
            for j in range(1, n_sub + 1):
                qx, qy, qyaw = arc_pose(x, y, yaw, kappa, j * ds)
                share = min((nodes[node, 6] + j * ds) / ramp_m, 1.0) if ramp_m > 0.0 else 1.0
                radius = disc_radius_start + share * (disc_radius - disc_radius_start)
                state, cy, cx = pose_status(qx, qy, qyaw, dist_hard, dist_unknown, x0, y0, res,
                                            disc_offsets, radius, start_x, start_y,
                                            exempt_radius)
                if state != FREE:
                    if state == CLOSED and n_blocked < blocked.shape[0]:
                        blocked[n_blocked, 0] = cy
                        blocked[n_blocked, 1] = cx
                        n_blocked += 1
                    break
                cost += ds * sample_cost(0.5 * (px + qx), 0.5 * (py + qy), 0.5 * (pyaw + qyaw),
                                         penalty, deviation, x0, y0, res, disc_offsets, w_dev)
                px, py, pyaw = qx, qy, qyaw
            if state == FRONTIER:
                value = g + math.hypot(goal_x - x, goal_y - y)
                if value < best_end_value:
                    best_end_value = value
                    best_end = node
                continue
            if state == CLOSED:
                continue
            ix = int((px - x0) / cell_m)
            iy = int((py - y0) / cell_m)
            ih = math.floor((pyaw % two_pi) / two_pi * n_heading + 0.5) % n_heading
            key = (iy * n_cx + ix) * n_heading + ih
            g_new = g + cost
            if g_new >= best_g[key] or n_nodes >= max_nodes:
                continue
            best_g[key] = g_new
            nodes[n_nodes, 0] = px
            nodes[n_nodes, 1] = py
            nodes[n_nodes, 2] = pyaw
            nodes[n_nodes, 3] = g_new
            nodes[n_nodes, 4] = float(node)
            nodes[n_nodes, 5] = float(ki)
            nodes[n_nodes, 6] = nodes[node, 6] + step_m
            heapq.heappush(heap, (g_new + heuristic_weight * math.hypot(goal_x - px, goal_y - py),
                                  n_nodes))
            n_nodes += 1
    if ended == 2 and best_end >= 0:
        ended = 1
    return nodes, best_end, ended, expansions, blocked, n_blocked


def route_cost(
    poses: np.ndarray, dist_hard: np.ndarray, dist_unknown: np.ndarray, penalty: np.ndarray,
    deviation: np.ndarray, x0: float, y0: float, res: float, disc_offsets: np.ndarray,
    disc_radius: float, w_dev: float, exempt_x: float, exempt_y: float, exempt_radius: float,
) -> tuple[float, int, int]:
    """The cost of a route given as dense rear-axle poses ``(n, 3)`` on today's grids (the
    search's :func:`sample_cost` along it, without the curvature terms), and where it stops
    being usable: the index of the first pose that is closed (-1: none) and of the first at
    the frontier (-1: none)."""
    cost = 0.0
    first_closed = -1
    first_frontier = -1
    for i in range(poses.shape[0]):
        state, _cy, _cx = pose_status(poses[i, 0], poses[i, 1], poses[i, 2], dist_hard,
                                      dist_unknown, x0, y0, res, disc_offsets, disc_radius,
                                      exempt_x, exempt_y, exempt_radius)
        if state == CLOSED:
            first_closed = i
            break
        if state == FRONTIER and first_frontier < 0:
            first_frontier = i
        if i > 0 and first_frontier < 0:
            seg = math.hypot(poses[i, 0] - poses[i - 1, 0], poses[i, 1] - poses[i - 1, 1])
            cost += seg * sample_cost(poses[i, 0], poses[i, 1], poses[i, 2], penalty, deviation,
                                      x0, y0, res, disc_offsets, w_dev)
    return cost, first_closed, first_frontier


def polyline_distance(
    points: np.ndarray, x0: float, y0: float, res: float, ny: int, nx: int, cap: float
) -> np.ndarray:
    """``(ny, nx)`` distance from each cell centre to the polyline ``points`` (k, 2), capped
    at ``cap`` metres (cells farther than that from every segment's box are not refined)."""
    out = np.full((ny, nx), cap)
    for k in range(points.shape[0] - 1):
        ax, ay = points[k, 0], points[k, 1]
        bx, by = points[k + 1, 0], points[k + 1, 1]
        dx, dy = bx - ax, by - ay
        len2 = max(dx * dx + dy * dy, 1e-18)
        lo_x = int(max(math.floor((min(ax, bx) - cap - x0) / res), 0))
        hi_x = int(min(math.ceil((max(ax, bx) + cap - x0) / res), nx))
        lo_y = int(max(math.floor((min(ay, by) - cap - y0) / res), 0))
        hi_y = int(min(math.ceil((max(ay, by) + cap - y0) / res), ny))
        for iy in range(lo_y, hi_y):
            cy = y0 + (iy + 0.5) * res
            for ix in range(lo_x, hi_x):
                cx = x0 + (ix + 0.5) * res
                t = min(max(((cx - ax) * dx + (cy - ay) * dy) / len2, 0.0), 1.0)
                d = math.hypot(cx - ax - t * dx, cy - ay - t * dy)
                if d < out[iy, ix]:
                    out[iy, ix] = d
    return out
