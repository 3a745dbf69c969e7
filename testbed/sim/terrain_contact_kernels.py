"""Compiled (numba) core of :mod:`testbed.sim.terrain_contact`: a sphere's contacts with a
terrain grid.

The surface is the one of :class:`testbed.world.terrain.Terrain`: grid cells split into the
triangles (v00, v10, v11) and (v00, v11, v01). :func:`sphere_contacts` finds, for a sphere of
centre ``c`` and radius ``R``, the *local minima* of the distance from ``c`` over that surface
(one per contact region: a face point, or a point on a convex edge or vertex) and gives each
an effective penetration:

- the deepest minimum: ``R - d`` (``d`` its distance from the centre);
- every other one: ``min(R, saddle) - d``, ``saddle`` the largest distance from the centre
  along the surface path (straight in x, y; exact, the surface's kinks along it are all
  evaluated) to a deeper minimum. A minimum whose path to a
  deeper one stays inside the sphere belongs to the same contact region and adds only the
  depth by which it dips below that pass (nearly 0 in the slight concave fold between two
  triangles of a smooth surface, which would otherwise count the load twice); once the pass
  leaves the sphere the region is separate and its penetration is its own, ``R - d``, reached
  continuously.

Plain Python ``.py_func`` of each kernel is the reference it is tested equal to
(``tests/test_terrain_contact.py``). Compiled on first call and cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

#: A minimum dipping less than this below its pass to a deeper one adds no contact (0.15 N at
#: 150 kN/m; rounding makes such near-copies of the deepest point on grid lines).
_MIN_DIP_M = 1e-6
#: Columns of the rows :func:`sphere_contacts` writes.
OUT_COLUMNS = ("qx", "qy", "qz", "nx", "ny", "nz", "distance", "penetration")


@numba.njit(**_JIT)
def _closest_on_triangle(px: float, py: float, pz: float, ax: float, ay: float, az: float,
                         bx: float, by: float, bz: float, cx: float, cy: float, cz: float
                         ) -> tuple[float, float, float]:
    """Closest point of triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w


@numba.njit(**_JIT)
def surface_height(h: np.ndarray, x0: float, y0: float, dx: float, dy: float,
                   x: float, y: float) -> float:
    """Height of the triangulated grid at (x, y), clamped to the grid (the arithmetic of
    :meth:`testbed.world.terrain.Terrain.height_m`)."""
    ny, nx = h.shape
    fx = (x - x0) / dx
    fy = (y - y0) / dy
    ix = min(max(math.floor(fx), 0), nx - 2)
    iy = min(max(math.floor(fy), 0), ny - 2)
    s = fx - ix
    t = fy - iy
    h00, h10 = h[iy, ix], h[iy, ix + 1]
    h01, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
    if s >= t:
        return h00 + s * (h10 - h00) + t * (h11 - h10)
    return h00 + t * (h01 - h00) + s * (h11 - h01)


@numba.njit(**_JIT)
def _contains_xy(x0: float, y0: float, dx: float, dy: float, ix: int, iy: int, upper: int,
                 x: float, y: float) -> bool:
    tol = 1e-9
    s = (x - x0) / dx - ix
    t = (y - y0) / dy - iy
    if s < -tol or s > 1.0 + tol or t < -tol or t > 1.0 + tol:
        return False
    return s <= t + tol if upper else s >= t - tol


@numba.njit(**_JIT)
def _path_max_distance(h: np.ndarray, x0: float, y0: float, dx: float, dy: float, ax: float,
                       ay: float, bx: float, by: float, cx: float, cy: float, cz: float,
                       ends: float) -> float:
    """Largest distance from c to the surface above the xy segment a-b (``ends``: the larger of
    the end points' distances). The surface is linear between the segment's crossings of the
    grid lines and cell diagonals and a distance is convex along a line, so the largest value
    is at a crossing or an end: those are all evaluated (exact, not sampled)."""
    worst = ends
    fa, ga = (ax - x0) / dx, (ay - y0) / dy
    fb, gb = (bx - x0) / dx, (by - y0) / dy
    for family in range(3):  # x = const, y = const, the diagonals fx - fy = const
        if family == 0:
            u, v = fa, fb
        elif family == 1:
            u, v = ga, gb
        else:
            u, v = fa - ga, fb - gb
        if u == v:
            continue
        lo, hi = min(u, v), max(u, v)
        k = math.ceil(lo)
        while k <= hi:
            f = (k - u) / (v - u)
            x = ax + f * (bx - ax)
            y = ay + f * (by - ay)
            z = surface_height(h, x0, y0, dx, dy, x, y)
            worst = max(worst, math.sqrt((cx - x) ** 2 + (cy - y) ** 2 + (cz - z) ** 2))
            k += 1
    return worst


@numba.njit(**_JIT)
def sphere_contacts(h: np.ndarray, x0: float, y0: float, dx: float, dy: float,
                    cx: float, cy: float, cz: float, radius: float, margin: float,
                    out: np.ndarray) -> int:
    """Contacts of the sphere (c, radius) with the terrain grid ``h[iy, ix]`` (node (0, 0) at
    (x0, y0), spacing dx, dy): the local minima of the distance within ``radius + margin``,
    written to ``out`` (rows of :data:`OUT_COLUMNS`: surface point, unit normal from it towards
    the centre, distance, effective penetration, see the module docstring), largest effective
    penetration first. Returns how many rows were written (at most ``len(out)``)."""
    ny, nx = h.shape
    reach = radius + margin
    i0 = max(math.floor((cx - reach - x0) / dx) - 1, 0)
    i1 = min(math.floor((cx + reach - x0) / dx) + 1, nx - 2)
    j0 = max(math.floor((cy - reach - y0) / dy) - 1, 0)
    j1 = min(math.floor((cy + reach - y0) / dy) + 1, ny - 2)
    if i1 < i0 or j1 < j0:
        return 0
    cap = 2 * (i1 - i0 + 1) * (j1 - j0 + 1)
    cand = np.empty((cap, 4))  # qx, qy, qz, d
    tri = np.empty((cap, 3), np.int64)  # ix, iy, upper
    n = 0
    for iy in range(j0, j1 + 1):
        ya, yb = y0 + iy * dy, y0 + (iy + 1) * dy
        for ix in range(i0, i1 + 1):
            xa, xb = x0 + ix * dx, x0 + (ix + 1) * dx
            h00, h10 = h[iy, ix], h[iy, ix + 1]
            h01, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
            if cz - reach > max(max(h00, h10), max(h01, h11)):
                continue  # the sphere is wholly above this cell
            for upper in range(2):
                if upper:
                    qx, qy, qz = _closest_on_triangle(cx, cy, cz, xa, ya, h00, xb, yb, h11,
                                                      xa, yb, h01)
                else:
                    qx, qy, qz = _closest_on_triangle(cx, cy, cz, xa, ya, h00, xb, ya, h10,
                                                      xb, yb, h11)
                d = math.sqrt((cx - qx) ** 2 + (cy - qy) ** 2 + (cz - qz) ** 2)
                if d < reach:
                    cand[n, 0], cand[n, 1], cand[n, 2], cand[n, 3] = qx, qy, qz, d
                    tri[n, 0], tri[n, 1], tri[n, 2] = ix, iy, upper
                    n += 1
    # Local minima: no triangle containing the point has a closer point (each triangle's
    # distance is convex on it); a point found from several triangles is kept once (ties go
    # to the first).
    keep = np.zeros(n, np.bool_)
    m = 0
    for i in range(n):
        ok = True
        for j in range(n):
            if j == i:
                continue
            closer = cand[j, 3] < cand[i, 3] or (cand[j, 3] == cand[i, 3] and j < i)
            if closer and _contains_xy(x0, y0, dx, dy, tri[j, 0], tri[j, 1], tri[j, 2],
                                       cand[i, 0], cand[i, 1]):
                ok = False
                break
        if ok:
            keep[i] = True
            m += 1
    mins = np.empty(m, np.int64)
    k = 0
    for i in range(n):
        if keep[i]:
            mins[k] = i
            k += 1
    order = mins[np.argsort(cand[mins, 3], kind="mergesort")]  # deepest (closest) first
    pen = np.empty(m)
    for a in range(m):
        i = order[a]
        di = cand[i, 3]
        saddle = np.inf
        for b in range(a):  # the lowest pass to a deeper minimum
            j = order[b]
            saddle = min(saddle, _path_max_distance(h, x0, y0, dx, dy, cand[i, 0], cand[i, 1],
                                                    cand[j, 0], cand[j, 1], cx, cy, cz,
                                                    max(di, cand[j, 3])))
        pen[a] = min(radius, saddle) - di
        if saddle < radius and pen[a] < _MIN_DIP_M:
            pen[a] = -np.inf  # a dip of a region already counted: nothing to add
    by_pen = np.argsort(-pen, kind="mergesort")
    written = 0
    for a in by_pen:
        if written >= out.shape[0] or pen[a] < -margin:
            break
        i = order[a]
        d = cand[i, 3]
        inv = 1.0 / d if d > 0.0 else 0.0
        out[written, 0], out[written, 1], out[written, 2] = cand[i, 0], cand[i, 1], cand[i, 2]
        out[written, 3] = (cx - cand[i, 0]) * inv
        out[written, 4] = (cy - cand[i, 1]) * inv
        out[written, 5] = (cz - cand[i, 2]) * inv if d > 0.0 else 1.0
        out[written, 6] = d
        out[written, 7] = pen[a]
        written += 1
    return written


def warm_up() -> None:
    """Compile (or load from numba's disk cache) the kernels with the types the simulation
    passes (a read-only float64 grid)."""
    h = np.zeros((3, 3))
    h.flags.writeable = False
    out = np.empty((3, len(OUT_COLUMNS)))
    sphere_contacts(h, 0.0, 0.0, 0.1, 0.1, 0.1, 0.1, 0.2, 0.25, 0.005, out)
    surface_height(h, 0.0, 0.0, 0.1, 0.1, 0.05, 0.05)
