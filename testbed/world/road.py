"""Geometry of a road given by a centre line (``[world.road] centerline_xy``), numpy only.

The dataclass is :class:`testbed.world.schema.RoadConfig`; a straight road along +x (``x_start_m``,
``x_end_m``, ``center_y_m``) keeps its own closed forms there and never comes here.

The centre line is the polyline ``centerline_xy`` with each interior vertex rounded by a circular
arc of radius ``corner_radius_m`` tangent to both segments (G1: legs and arcs, s = arc length).
Everything else is built on one *sampled* centre line, so that the masks, the lane polygons, the
lane centre lines and the curb and sidewalk meshes agree exactly:

- each arc of sweep A is split into n equal steps h = A / n and replaced by the polygon
  circumscribed about it: n vertices at the half steps, R / cos(h / 2) from the centre, each side
  touching the arc (the first and last sides run on into the straight legs). n is the smallest
  for which the offset curve farthest out (the outer sidewalk's back, R + D) lies at most
  ARC_TOLERANCE_M outside its arc: (R + D) (1 / cos(h / 2) - 1) <= 5 mm (R = 9 m, D = 4.74 m:
  30 steps of 3 deg for 90 deg; the centre line 3.1 mm off its arc).
- lateral offset ``d`` (left of the direction of travel positive) of a point: its distance to
  the side of the sampled polyline whose quadrilateral (between the miter lines of the side's
  two vertices) holds it. On an arc the miter lines are the radial lines through the vertices,
  so a point of an arc's wedge at angle phi belongs to side k = round(phi / h) (k = 0 and n: the
  legs): :meth:`CenterLine.project` needs no search, one vectorised pass over the legs and arcs.
- the offset curve at ``d`` is the miter offset of the polyline (each side moved by d along its
  normal); on an arc: the polygon circumscribed about the circle of radius R -+ d.

Curbs and sidewalks are bands [d_a, d_b] of offset, built of one box-shaped
:class:`~testbed.world.schema.RaisedSlab` per side of the sampled polyline: the bounding rectangle
of the side's quadrilateral in the side's own frame. A rectangle's corners beyond its quadrilateral
stay between the next side's offset lines (a vertex turns by h), so every rectangle lies inside
the band and their union is the band: the straight road's profile, the faces exactly the offset
polyline. Boxes, not one swept mesh: a swept band is not convex, and Bullet's concave mesh path
kicks a rolling tyre at every triangle edge (:mod:`testbed.sim.static_objects`); a box is an
analytic sphere-box contact. The price is one object per side and band (124 for a 90 deg corner
of 9 m radius, see ARC_TOLERANCE_M); overlaps are harmless for the lidar and for
``terrain_height_m`` (a max).

A curved curb face crosses 0.1 m map cell borders wherever the road is not parallel to x or y, so
the world rule "no hazard face on a cell border" cannot hold for it (nor on a diagonal road).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from testbed.errors import ConfigError

if TYPE_CHECKING:
    from testbed.world.schema import RaisedSlab, RoadConfig

#: Largest distance (m) of a sampled offset curve outside its arc. Each side of the sampled
#: polyline is one box per curb and sidewalk band, and every box is a Bullet body, which costs
#: about 0.75 ms of physics per simulated second (measured: 572 boxes of a 90 deg corner sampled
#: every 0.1 m made 1 s of physics 8x slower than the paper's scene); 5 mm is below the lidar's
#: 1 cm range noise and a twentieth of a map cell.
ARC_TOLERANCE_M = 0.005
#: Turns smaller than this (rad) are straight (no arc); lengths below it (m) are zero.
_EPS = 1e-9
#: Points per chunk of :meth:`CenterLine.project` (64 KB float64 temporaries).
_CHUNK = 8192


@dataclass(frozen=True, eq=False)
class Leg:
    """A straight piece of the centre line from ``start_xy`` along ``tangent`` (unit)."""

    start_xy: np.ndarray
    tangent: np.ndarray
    length_m: float
    s0_m: float  # arc length at its start


@dataclass(frozen=True, eq=False)
class Arc:
    """A rounded corner: centre, radius, ``turn`` +1 (left, counter-clockwise) or -1 (right),
    ``r0`` the unit vector from the centre to its start, sweep and the sampled steps."""

    center_xy: np.ndarray
    radius_m: float
    turn: float
    r0: np.ndarray
    sweep_rad: float
    steps: int
    s0_m: float

    @property
    def length_m(self) -> float:
        return self.radius_m * self.sweep_rad

    @property
    def step_rad(self) -> float:
        return self.sweep_rad / self.steps

    @functools.cached_property
    def _side_cos_sin(self) -> tuple[np.ndarray, np.ndarray]:
        """cos, sin of the angles k h (k = 0..n) at which the polygon's sides touch the arc."""
        ang = np.arange(self.steps + 1) * self.step_rad
        return np.cos(ang), np.sin(ang)

    def direction(self, phi: np.ndarray) -> np.ndarray:
        """Unit radial vectors (..., 2) at angles ``phi`` from ``r0`` in the travel sense."""
        perp = self.turn * np.array([-self.r0[1], self.r0[0]])
        c, s = np.cos(phi)[..., None], np.sin(phi)[..., None]
        return c * self.r0 + s * perp


Primitive = Leg | Arc


def _turn_angles(pts: np.ndarray) -> np.ndarray:
    """Signed turn (rad, left positive) at each interior vertex of a polyline."""
    e = np.diff(pts, axis=0)
    cross = e[:-1, 0] * e[1:, 1] - e[:-1, 1] * e[1:, 0]
    dot = np.einsum("ij,ij->i", e[:-1], e[1:])
    return np.arctan2(cross, dot)


def _arc_steps(sweep_rad: float, outer_radius_m: float) -> int:
    """Fewest equal steps of an arc whose circumscribed polygon at ``outer_radius_m`` lies at
    most ARC_TOLERANCE_M outside the circle."""
    h_max = 2.0 * math.acos(outer_radius_m / (outer_radius_m + ARC_TOLERANCE_M))
    return max(1, math.ceil(sweep_rad / h_max - _EPS))


class CenterLine:
    """The rounded and sampled centre line of a road (see the module docstring).

    Attributes:
        primitives: the legs and arcs in order (zero-length legs left out).
        vertices: ``(M + 1, 2)`` the sampled polyline: start, the arcs' polygon vertices, end.
        length_m: arc length of the rounded centre line.
    """

    def __init__(self, points_xy: np.ndarray, radius_m: float | None,
                 outer_offset_m: float = 0.0) -> None:
        pts = np.asarray(points_xy, dtype=float)
        turns = _turn_angles(pts)
        e = np.diff(pts, axis=0)
        seg_len = np.hypot(e[:, 0], e[:, 1])
        e = e / seg_len[:, None]
        radius = 0.0 if radius_m is None else float(radius_m)  # None: no corner to round
        tan_len = np.zeros(len(pts))  # tangent length of the arc at each vertex (0: none)
        tan_len[1:-1] = np.where(np.abs(turns) < _EPS, 0.0, radius * np.tan(np.abs(turns) / 2))
        prims: list[Primitive] = []
        verts: list[np.ndarray] = [pts[0]]
        s = 0.0
        for j in range(len(e)):
            if j > 0 and tan_len[j] > 0.0:
                turn = math.copysign(1.0, turns[j - 1])
                normal = np.array([-e[j - 1, 1], e[j - 1, 0]])
                start = pts[j] - e[j - 1] * tan_len[j]
                center = start + turn * radius * normal
                sweep = abs(float(turns[j - 1]))
                steps = _arc_steps(sweep, radius + outer_offset_m)
                arc = Arc(center, radius, turn, -turn * normal, sweep, steps, s)
                half = arc.step_rad / 2
                verts.extend(center + arc.radius_m / math.cos(half)
                             * arc.direction(np.arange(steps) * arc.step_rad + half))
                prims.append(arc)
                s += arc.length_m
            length = float(seg_len[j] - tan_len[j] - tan_len[j + 1])
            if length > _EPS:
                prims.append(Leg(pts[j] + e[j] * tan_len[j], e[j], length, s))
                s += length
        verts.append(pts[-1])
        self.primitives: tuple[Primitive, ...] = tuple(prims)
        self.vertices = np.array(verts)
        self.vertices.flags.writeable = False
        self.length_m = s
        self._s0 = np.array([p.s0_m for p in prims])

    # --- points -> (s, d) ---------------------------------------------------------------------
    @staticmethod
    def _offsets(p: Primitive, x: np.ndarray, y: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(inside p's normal sweep, s, d) of points relative to one primitive (the sweep
        reaches 1 nm / 1 nrad beyond its ends, so that the road's own end points are on it)."""
        if isinstance(p, Leg):
            rx, ry = x - p.start_xy[0], y - p.start_xy[1]
            u = rx * p.tangent[0] + ry * p.tangent[1]
            d = ry * p.tangent[0] - rx * p.tangent[1]
            return (u >= -_EPS) & (u <= p.length_m + _EPS), p.s0_m + u, d
        vx, vy = x - p.center_xy[0], y - p.center_xy[1]
        a = vx * p.r0[0] + vy * p.r0[1]  # along r0
        b = p.turn * (p.r0[0] * vy - p.r0[1] * vx)  # along the start's direction of travel
        phi = np.arctan2(b, a)
        k = np.clip(np.rint(phi * (1.0 / p.step_rad)), 0, p.steps).astype(np.intp)
        cos_k, sin_k = p._side_cos_sin
        d = p.turn * (p.radius_m - (a * cos_k[k] + b * sin_k[k]))
        return (phi >= -_EPS) & (phi <= p.sweep_rad + _EPS), p.s0_m + p.radius_m * phi, d

    def project(self, x: np.ndarray, y: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised ``(s, d, on)`` of points (any broadcastable shapes).

        ``on``: the point lies between the road's end caps (the normals at its ends) in the
        normal sweep of some leg or arc; ``d``: its lateral offset from the sampled centre line
        (exact within the road's band, where the sweeps do not overlap; beyond it, the smallest
        offset over the sweeps holding the point), inf where not ``on``; ``s``: arc length along
        the rounded centre line of its foot point, NaN where not ``on``.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        shape = x.shape
        x, y = x.ravel(), y.ravel()
        best = np.full(x.shape, np.inf)
        s = np.full(x.shape, np.nan)
        d = np.full(x.shape, np.inf)
        # in chunks: temporaries below malloc's mmap threshold are 3x faster (no page faults;
        # 40k points: 2.4 ms whole, 0.8 ms in chunks of 8192)
        for i in range(0, len(x), _CHUNK):
            cx, cy, cb = x[i:i + _CHUNK], y[i:i + _CHUNK], best[i:i + _CHUNK]
            for p in self.primitives:
                inside, sp, dp = self._offsets(p, cx, cy)
                ad = np.abs(dp)
                take = inside & (ad < cb)
                np.copyto(cb, ad, where=take)
                np.copyto(s[i:i + _CHUNK], sp, where=take)
                np.copyto(d[i:i + _CHUNK], dp, where=take)
        return s.reshape(shape), d.reshape(shape), np.isfinite(best).reshape(shape)

    # --- (s, d) -> points ---------------------------------------------------------------------
    def _primitive_index(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._s0) - 1)

    def point_at(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Points ``(..., 2)`` at arc length ``s`` and lateral offset ``d`` (the inverse of
        :meth:`project` within the band; ``s`` is clipped to [0, length_m])."""
        s, d = np.broadcast_arrays(np.clip(np.asarray(s, dtype=float), 0.0, self.length_m),
                                   np.asarray(d, dtype=float))
        out = np.empty((*s.shape, 2))
        idx = self._primitive_index(s)
        for i, p in enumerate(self.primitives):
            m = idx == i
            if not m.any():
                continue
            u, dm = s[m] - p.s0_m, d[m]
            if isinstance(p, Leg):
                normal = np.array([-p.tangent[1], p.tangent[0]])
                out[m] = p.start_xy + u[:, None] * p.tangent + dm[:, None] * normal
            else:
                phi = u / p.radius_m
                k = np.clip(np.rint(phi / p.step_rad), 0, p.steps)
                rho = (p.radius_m - p.turn * dm) / np.cos(phi - k * p.step_rad)
                out[m] = p.center_xy + rho[:, None] * p.direction(phi)
        return out

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Heading (rad) of the rounded centre line's tangent at arc length ``s``."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length_m)
        out = np.empty(s.shape)
        idx = self._primitive_index(s)
        for i, p in enumerate(self.primitives):
            m = idx == i
            if isinstance(p, Leg):
                out[m] = math.atan2(p.tangent[1], p.tangent[0])
            else:
                start = math.atan2(p.r0[1], p.r0[0]) + p.turn * math.pi / 2
                out[m] = start + p.turn * (s[m] - p.s0_m) / p.radius_m
        return out

    # --- offset curves and bands ---------------------------------------------------------------
    @functools.cached_property
    def _frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit tangents and left normals ``(M, 2)`` of the sides, miter vectors ``(M + 1, 2)``
        (a vertex moves by d * miter when every side moves by d along its normal)."""
        e = np.diff(self.vertices, axis=0)
        t = e / np.hypot(e[:, 0], e[:, 1])[:, None]
        n = np.column_stack([-t[:, 1], t[:, 0]])
        miter = np.vstack([n[:1], n[:-1] + n[1:], n[-1:]])
        miter[1:-1] /= (1.0 + np.einsum("ij,ij->i", n[:-1], n[1:]))[:, None]
        return t, n, miter

    def offset(self, d: float) -> np.ndarray:
        """The offset polyline ``(M + 1, 2)`` at lateral offset ``d`` (see the module docstring)."""
        return self.vertices + d * self._frames[2]

    def band_rectangles(self, d_a: float, d_b: float) -> list[tuple[float, float, float, float]]:
        """Per side of the sampled polyline: (centre x, centre y, tangential length, side
        heading rad) of the bounding rectangle of its quadrilateral between offsets d_a < d_b."""
        t, n, _ = self._frames
        va, vb = self.offset(d_a), self.offset(d_b)
        out = []
        for k in range(len(t)):
            corners = np.array([va[k], va[k + 1], vb[k], vb[k + 1]]) - self.vertices[k]
            tau = corners @ t[k]
            lo, hi = float(tau.min()), float(tau.max())
            c = self.vertices[k] + t[k] * (lo + hi) / 2 + n[k] * (d_a + d_b) / 2
            out.append((float(c[0]), float(c[1]), hi - lo, math.atan2(t[k, 1], t[k, 0])))
        return out

    def check_no_overlap(self, half_band_m: float, spacing_m: float = 0.25) -> None:
        """ConfigError when the band |d| <= half_band_m overlaps itself (on a lattice of points
        ``spacing_m`` apart along the road and 9 offsets across it)."""
        if len(self.primitives) < 3:
            return  # neighbours only meet along their common normal line
        s = np.linspace(0.0, self.length_m, max(2, math.ceil(self.length_m / spacing_m) + 1))
        d = np.linspace(-half_band_m, half_band_m, 9)
        ss, dd = np.meshgrid(s, d)
        xy = self.point_at(ss, dd).reshape(-1, 2)
        own = self._primitive_index(ss.ravel())
        for j, p in enumerate(self.primitives):
            inside, _, dj = self._offsets(p, xy[:, 0], xy[:, 1])
            hit = inside & (np.abs(dj) < half_band_m - _EPS) & (np.abs(own - j) >= 2)
            if hit.any():
                x, y = xy[np.argmax(hit)]
                raise ConfigError("", "centerline_xy", "the road, its curbs and sidewalks "
                                  f"({half_band_m:g} m either side) overlap themselves near "
                                  f"({x:.2f}, {y:.2f})")


def _validate(road: RoadConfig) -> np.ndarray:
    """The centre line's points after the checks that need no geometry (fields relative to
    ``[world.road]``)."""
    pts = np.asarray(road.centerline_xy, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        raise ConfigError("", "centerline_xy", "needs at least 2 points", road.centerline_xy)
    for i in range(1, len(pts)):
        if math.dist(pts[i - 1], pts[i]) <= _EPS:
            raise ConfigError("", f"centerline_xy[{i}]", "repeats the previous point",
                              road.centerline_xy[i])
    turns = _turn_angles(pts)
    for i, a in enumerate(turns, start=1):
        if abs(a) > math.pi - 1e-6:
            raise ConfigError("", f"centerline_xy[{i}]", "turns back on itself (180 deg)",
                              road.centerline_xy[i])
    band = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    radius = road.corner_radius_m
    if radius is None:
        if (np.abs(turns) >= _EPS).any():
            raise ConfigError("", "corner_radius_m", "required when centerline_xy has a corner "
                              "(each interior vertex is rounded by an arc of this radius)")
        return pts
    if not radius > band:
        raise ConfigError("", "corner_radius_m", "must be > the road's half width + "
                          f"curb_width_m + sidewalk_width_m ({band:g} m): the inner curb and "
                          "sidewalk must fit inside each bend", radius)
    tan_len = np.concatenate([[0.0], radius * np.tan(np.abs(turns) / 2), [0.0]])
    for j in range(len(pts) - 1):
        need, have = tan_len[j] + tan_len[j + 1], math.dist(pts[j], pts[j + 1])
        if need > have + _EPS:
            raise ConfigError("", "corner_radius_m", f"too large: the arcs need {need:.3f} m of "
                              f"the {have:.3f} m segment from centerline_xy[{j}] to "
                              f"centerline_xy[{j + 1}]", radius)
    return pts


@functools.lru_cache(maxsize=32)
def centerline_of(road: RoadConfig) -> CenterLine:
    """The (cached, validated) :class:`CenterLine` of a road with ``centerline_xy``.

    Raises:
        ConfigError: naming ``centerline_xy[...]`` or ``corner_radius_m`` (see
            :class:`~testbed.world.schema.RoadConfig`).
    """
    band = road.half_width_m + road.curb_width_m + road.sidewalk_width_m
    line = CenterLine(_validate(road), road.corner_radius_m, band)
    line.check_no_overlap(band)
    return line


@functools.lru_cache(maxsize=32)
def swept_slabs(road: RoadConfig) -> tuple[tuple[str, RaisedSlab], ...]:
    """The curbs and sidewalks of both sides along the centre line, as (kind, slab): one box
    per side of the sampled polyline, named ``curb_right`` when a band has one box, else
    ``curb_right_0``, ``curb_right_1``, ... (right before left, curb before sidewalk). Cached:
    ``terrain_height_m`` asks for every object at each call."""
    from testbed.world.schema import Curb, Sidewalk

    line = centerline_of(road)
    hw, cw, sw = road.half_width_m, road.curb_width_m, road.sidewalk_width_m
    out: list[tuple[str, RaisedSlab]] = []
    for side, sign in (("right", -1.0), ("left", 1.0)):
        bands = [("curb", hw, hw + cw)] + ([("sidewalk", hw + cw, hw + cw + sw)] if sw > 0 else [])
        for kind, near, far in bands:
            lo, hi = sorted((sign * near, sign * far))
            rects = line.band_rectangles(lo, hi)
            for k, (x, y, length, heading) in enumerate(rects):
                name = f"{kind}_{side}" if len(rects) == 1 else f"{kind}_{side}_{k}"
                # as on the straight road: heading away from the road, depth across it
                away = heading + sign * math.pi / 2
                if kind == "curb":
                    out.append((kind, Curb(x_m=x, y_m=y, heading_rad=away, depth_m=cw,
                                           width_m=length, height_m=road.curb_height_m,
                                           edge_run_m=road.curb_edge_run_m, name=name)))
                else:
                    out.append((kind, Sidewalk(x_m=x, y_m=y, heading_rad=away, depth_m=sw,
                                               width_m=length, height_m=road.curb_height_m,
                                               name=name)))
    return tuple(out)


def lane_polygon(road: RoadConfig, lane: int) -> np.ndarray:
    """Vertices ``(2 (M + 1), 2)`` of lane ``lane``'s polygon: its right edge forward, its left
    edge back."""
    lo, hi = road.lane_offset_range(lane)
    line = centerline_of(road)
    return np.vstack([line.offset(lo), line.offset(hi)[::-1]])


def road_masks(road: RoadConfig, x: np.ndarray, y: np.ndarray, lanes: tuple[int, ...] = ()
               ) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised: (on the drivable road, in one of ``lanes``); boundaries included."""
    _, d, on = centerline_of(road).project(x, y)
    drivable = on & (np.abs(d) <= road.half_width_m)
    in_lanes = np.zeros(d.shape, dtype=bool)
    for lane in lanes:
        lo, hi = road.lane_offset_range(lane)
        in_lanes |= on & (d >= lo) & (d <= hi)
    return drivable, in_lanes
