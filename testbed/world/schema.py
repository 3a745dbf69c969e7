"""The world part of a scenario file: frozen, validated dataclasses (no geometry computation).

Frames and conventions (all SI, world frame, z up, the road surface is z = 0):

- A *profiled* object (speed bump, curb, sidewalk) has a centre ``(x_m, y_m)`` and a
  ``heading_rad``: the direction of travel across it. ``depth_m`` is its extent along the heading,
  ``width_m`` its extent across. Its cross-section (height against the local coordinate ``u``
  along the heading, ``u = 0`` at the centre) is the same everywhere across its width.
- The road (optional) is straight along +x, from ``x_start_m`` to ``x_end_m``, centred on
  ``center_y_m``, or follows a centre line ``centerline_xy`` whose corners are rounded by arcs of
  ``corner_radius_m`` (geometry in :mod:`testbed.world.road`). Lane 0 is the right-most lane
  (smallest y when driving towards +x; the right-most along the centre line's direction). The
  road generates a curb and a sidewalk on both sides: ``curb_right`` / ``sidewalk_right`` (y < road)
  and ``curb_left`` / ``sidewalk_left``; along a curved centre line each is a row of boxes
  ``curb_right_0``, ``curb_right_1``, ...
- Every object has a unique name; an empty ``name`` in the file becomes ``<kind>_<index>``.

Cross-field rules (profile shape, objects inside the world, unique names, lane indices) are checked
in ``__post_init__`` and reported as :class:`~testbed.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from testbed.config import param, validate_fields
from testbed.errors import ConfigError

#: Depth (m) by which bumps, curbs and sidewalks reach below the road surface into the ground box,
#: so that the meshes overlap the ground instead of touching it along a coplanar face.
EMBED_DEPTH_M = 0.01

ObstacleKind = Literal["cone", "pole", "wall", "building"]


def _rot(heading_rad: float) -> np.ndarray:
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return np.array([[c, -s], [s, c]])


def _rect_corners(x: float, y: float, heading: float, depth: float, width: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle: ``depth`` along ``heading``, ``width`` across it."""
    local = np.array([[-depth, -width], [depth, -width], [depth, width], [-depth, width]]) / 2.0
    return local @ _rot(heading).T + np.array([x, y])


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position (m) and yaw (rad, from +x towards +y)."""

    x_m: float
    y_m: float
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class ProfiledObject:
    """Base of speed bumps, curbs and sidewalks (see the module docstring for the frame)."""

    x_m: float = param(doc="centre x (m)")
    y_m: float = param(doc="centre y (m)")
    heading_rad: float = param(0.0, doc="direction of travel across the object (rad)")
    name: str = ""

    def profile_uz(self) -> np.ndarray:
        """Upper surface chain (K, 2) of (u, z) with strictly increasing u, over the depth."""
        raise NotImplementedError

    @property
    def depth(self) -> float:
        return float(self.depth_m)  # type: ignore[attr-defined]

    def corners_xy(self) -> np.ndarray:
        """Footprint corners (4, 2) in the world frame."""
        return _rect_corners(self.x_m, self.y_m, self.heading_rad, self.depth,
                             self.width_m)  # type: ignore[attr-defined]


def _dedupe_chain(points: list[tuple[float, float]]) -> np.ndarray:
    """Drop points whose u repeats the previous one (vertical edges), keeping the higher z."""
    out: list[tuple[float, float]] = []
    for u, z in points:
        if out and abs(u - out[-1][0]) <= 1e-12:
            if z > out[-1][1]:
                out[-1] = (u, z)
            continue
        out.append((u, z))
    return np.asarray(out, dtype=float)


@dataclass(frozen=True)
class SpeedBump(ProfiledObject):
    """A rubber-bump-like speed bump: steep borders, gentler ramps, a flat top.

    Cross-section along the heading (u from -depth/2 to +depth/2): from z = 0 the border rises to
    ``edge_height_m`` over a horizontal run of ``edge_run_m`` (0 = vertical), then a straight ramp
    rises to ``height_m`` at ``u = -top_depth_m/2``; flat top; mirror image down. The profile must
    be convex (border at least as steep as the ramp). With the defaults the border rises 6 cm within
    2 cm (steeper than H_safe = 5 cm over a 10 cm cell) while the ramp rises 1.5 cm per 10 cm.
    """

    height_m: float = param(0.09, gt=0.0, le=0.5, doc="top height above the road (m)")
    depth_m: float = param(0.74, gt=0.0, doc="extent along the direction of travel (m)")
    width_m: float = param(3.0, gt=0.0, doc="extent across the direction of travel (m)")
    edge_height_m: float = param(0.06, gt=0.0, doc="height reached by the steep border (m)")
    edge_run_m: float = param(0.02, ge=0.0, doc="horizontal run of the border, 0 = vertical (m)")
    top_depth_m: float = param(0.30, ge=0.0, doc="depth of the flat top (m)")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.edge_height_m > self.height_m:
            raise ConfigError("", "edge_height_m", "must be <= height_m", self.edge_height_m)
        ramp = self.ramp_run_m
        if ramp < 0 or (ramp == 0 and self.edge_height_m < self.height_m):
            raise ConfigError(
                "", "depth_m", "too small for top_depth_m + 2 * edge_run_m + the ramps",
                self.depth_m)
        if ramp > 0 and self.edge_run_m > 0:
            edge_slope = self.edge_height_m / self.edge_run_m
            ramp_slope = (self.height_m - self.edge_height_m) / ramp
            if edge_slope < ramp_slope:
                raise ConfigError(
                    "", "edge_run_m",
                    "the border must be at least as steep as the ramp (convex profile)",
                    self.edge_run_m,
                )

    @property
    def ramp_run_m(self) -> float:
        """Horizontal run of each ramp between the border and the flat top (m)."""
        return (self.depth_m - self.top_depth_m) / 2.0 - self.edge_run_m

    def profile_uz(self) -> np.ndarray:
        d, t, er = self.depth_m / 2, self.top_depth_m / 2, self.edge_run_m
        pts = [(-d, 0.0), (-d + er, self.edge_height_m), (-t, self.height_m),
               (t, self.height_m), (d - er, self.edge_height_m), (d, 0.0)]
        return _dedupe_chain(pts)


@dataclass(frozen=True)
class RaisedSlab(ProfiledObject):
    """A flat raised slab (curb stone, sidewalk, step) with optionally chamfered ends along u."""

    depth_m: float = param(0.15, gt=0.0, doc="extent along the heading (m)")
    width_m: float = param(1.0, gt=0.0, doc="extent across the heading (m)")
    height_m: float = param(0.13, gt=0.0, le=1.0, doc="top height above the road (m)")
    edge_run_m: float = param(0.0, ge=0.0, doc="horizontal run of the chamfer at both ends (m)")

    def __post_init__(self) -> None:
        validate_fields(self)
        if 2 * self.edge_run_m >= self.depth_m:
            raise ConfigError("", "edge_run_m", "must be < depth_m / 2", self.edge_run_m)

    def profile_uz(self) -> np.ndarray:
        d, er, h = self.depth_m / 2, self.edge_run_m, self.height_m
        return _dedupe_chain([(-d, 0.0), (-d + er, h), (d - er, h), (d, 0.0)])


@dataclass(frozen=True)
class Curb(RaisedSlab):
    """A curb stone or a curb step: a raised slab whose end (depth direction) is the step."""


@dataclass(frozen=True)
class Sidewalk(RaisedSlab):
    """A sidewalk: a raised slab, usually behind a curb."""

    depth_m: float = param(2.0, gt=0.0, doc="extent along the heading (m)")


@dataclass(frozen=True)
class RoadConfig:
    """A road with lanes, curbs and sidewalks on both sides, in one of two forms:

    - straight along +x: ``x_start_m``, ``x_end_m``, ``center_y_m`` (default 0);
    - along a centre line: ``centerline_xy`` (>= 2 points) with ``corner_radius_m`` (required
      when it has a corner; every interior vertex rounded by an arc of that radius). Its geometry
      is :mod:`testbed.world.road`.

    Lane k lies at lateral offsets [-half_width + k w, -half_width + (k + 1) w] from the centre
    line (left of the direction of travel positive), so lane 0 is the right-most.
    """

    x_start_m: float | None = None
    x_end_m: float | None = None
    center_y_m: float | None = None
    centerline_xy: tuple[tuple[float, float], ...] = ()
    corner_radius_m: float | None = param(None, gt=0.0, doc="radius of the rounded corners (m)")
    lane_count: int = param(2, ge=1, le=8)
    lane_width_m: float = param(3.0, gt=0.0, doc="width of one lane (m)")
    curb_height_m: float = param(0.13, gt=0.0, le=0.5, doc="curb height above the road (m)")
    curb_width_m: float = param(0.15, gt=0.0, doc="width of the curb stone (m)")
    curb_edge_run_m: float = param(0.0, ge=0.0, doc="chamfer run of the curb edges (m)")
    sidewalk_width_m: float = param(2.0, ge=0.0, doc="sidewalk width behind the curb, 0 = none")

    def __post_init__(self) -> None:
        validate_fields(self)
        if 2 * self.curb_edge_run_m >= self.curb_width_m:
            raise ConfigError("", "curb_edge_run_m", "must be < curb_width_m / 2",
                              self.curb_edge_run_m)
        if self.centerline_xy:
            for key in ("x_start_m", "x_end_m", "center_y_m"):
                if getattr(self, key) is not None:
                    raise ConfigError("", key, "not with centerline_xy: give either "
                                      "centerline_xy or x_start_m/x_end_m/center_y_m",
                                      getattr(self, key))
            from testbed.world.road import centerline_of  # validates the centre line

            centerline_of(self)
            return
        if self.corner_radius_m is not None:
            raise ConfigError("", "corner_radius_m", "only with centerline_xy",
                              self.corner_radius_m)
        for key in ("x_start_m", "x_end_m"):
            if getattr(self, key) is None:
                raise ConfigError("", key, "missing required key (or give centerline_xy)")
        if self.center_y_m is None:
            object.__setattr__(self, "center_y_m", 0.0)
        if not self.x_end_m > self.x_start_m:  # type: ignore[operator]
            raise ConfigError("", "x_end_m", "must be > x_start_m", self.x_end_m)

    @property
    def has_centerline(self) -> bool:
        """True for the ``centerline_xy`` form (even with 2 points); False: straight along +x."""
        return bool(self.centerline_xy)

    @property
    def half_width_m(self) -> float:
        """Half the drivable width, from the centre line to the curb face (m)."""
        return self.lane_count * self.lane_width_m / 2.0

    def lane_offset_range(self, lane: int) -> tuple[float, float]:
        """(lo, hi) signed lateral offsets of lane ``lane`` from the centre line (m)."""
        lo = -self.half_width_m + lane * self.lane_width_m
        return (lo, lo + self.lane_width_m)

    def _straight_only(self, what: str) -> None:
        if self.has_centerline:
            raise ValueError(f"{what} is only defined for a straight road along +x; use "
                             "lane_offset_range, lane_centerline_xy or WorldConfig.lane_polygon")

    def lane_y_range(self, lane: int) -> tuple[float, float]:
        """(y_low, y_high) of lane ``lane`` (0 = right-most when driving towards +x); straight
        roads only."""
        self._straight_only("lane_y_range")
        y0 = self.center_y_m - self.half_width_m + lane * self.lane_width_m  # type: ignore[operator]
        return (y0, y0 + self.lane_width_m)

    def lane_center_y(self, lane: int) -> float:
        lo, hi = self.lane_y_range(lane)
        return (lo + hi) / 2.0

    def lane_centerline_xy(self, lane: int) -> np.ndarray:
        """Lane ``lane``'s centre line, ``(N, 2)``: for a straight road from x_start_m to x_end_m
        at the lane's centre y; along a centre line, its sampled offset polyline
        (:mod:`testbed.world.road`)."""
        if not 0 <= lane < self.lane_count:
            raise ValueError(f"no lane {lane} (lane_count = {self.lane_count})")
        if not self.has_centerline:
            y = self.lane_center_y(lane)
            return np.array([[self.x_start_m, y], [self.x_end_m, y]], dtype=float)
        from testbed.world.road import centerline_of

        lo, hi = self.lane_offset_range(lane)
        return centerline_of(self).offset((lo + hi) / 2.0)

    def generated_slabs(self) -> list[tuple[str, RaisedSlab]]:
        """The curbs and sidewalks of both sides, as (kind, slab) with their fixed names (along a
        centre line: one box per side of the sampled polyline, see :mod:`testbed.world.road`)."""
        if self.has_centerline:
            from testbed.world.road import swept_slabs

            return list(swept_slabs(self))
        length = self.x_end_m - self.x_start_m  # type: ignore[operator]
        xc = (self.x_start_m + self.x_end_m) / 2.0  # type: ignore[operator]
        out: list[tuple[str, RaisedSlab]] = []
        for side, sign in (("right", -1.0), ("left", 1.0)):
            # heading points away from the road, so depth is across the road
            heading = sign * math.pi / 2
            y_curb = self.center_y_m + sign * (self.half_width_m + self.curb_width_m / 2)  # type: ignore[operator]
            out.append(("curb", Curb(
                x_m=xc, y_m=y_curb, heading_rad=heading, depth_m=self.curb_width_m,
                width_m=length, height_m=self.curb_height_m, edge_run_m=self.curb_edge_run_m,
                name=f"curb_{side}")))
            if self.sidewalk_width_m > 0:
                y_sw = self.center_y_m + sign * (  # type: ignore[operator]
                    self.half_width_m + self.curb_width_m + self.sidewalk_width_m / 2)
                out.append(("sidewalk", Sidewalk(
                    x_m=xc, y_m=y_sw, heading_rad=heading, depth_m=self.sidewalk_width_m,
                    width_m=length, height_m=self.curb_height_m, name=f"sidewalk_{side}")))
        return out


@dataclass(frozen=True)
class Cone:
    """A traffic cone standing on the road (circular base)."""

    x_m: float
    y_m: float
    base_diameter_m: float = param(0.36, gt=0.0)
    height_m: float = param(0.70, gt=0.0, le=5.0)
    name: str = ""

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x - self.x_m) ** 2 + (y - self.y_m) ** 2 <= (self.base_diameter_m / 2) ** 2

    def bounds_xy(self) -> tuple[float, float, float, float]:
        r = self.base_diameter_m / 2
        return (self.x_m - r, self.y_m - r, self.x_m + r, self.y_m + r)


@dataclass(frozen=True)
class Pole:
    """A vertical cylindrical pole (light pole, traffic-light pole)."""

    x_m: float
    y_m: float
    diameter_m: float = param(0.15, gt=0.0)
    height_m: float = param(5.0, gt=0.0, le=50.0)
    name: str = ""

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x - self.x_m) ** 2 + (y - self.y_m) ** 2 <= (self.diameter_m / 2) ** 2

    def bounds_xy(self) -> tuple[float, float, float, float]:
        r = self.diameter_m / 2
        return (self.x_m - r, self.y_m - r, self.x_m + r, self.y_m + r)


@dataclass(frozen=True)
class Wall:
    """A straight wall from ``start_xy`` to ``end_xy`` (its centre line), standing on z = 0."""

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    thickness_m: float = param(0.3, gt=0.0)
    height_m: float = param(3.0, gt=0.0, le=100.0)
    name: str = ""

    def __post_init__(self) -> None:
        validate_fields(self)
        if math.dist(self.start_xy, self.end_xy) <= 0.0:
            raise ConfigError("", "end_xy", "must differ from start_xy", self.end_xy)

    @property
    def length_m(self) -> float:
        return math.dist(self.start_xy, self.end_xy)

    @property
    def heading_rad(self) -> float:
        return math.atan2(self.end_xy[1] - self.start_xy[1], self.end_xy[0] - self.start_xy[0])

    @property
    def center_xy(self) -> tuple[float, float]:
        return ((self.start_xy[0] + self.end_xy[0]) / 2, (self.start_xy[1] + self.end_xy[1]) / 2)

    def corners_xy(self) -> np.ndarray:
        cx, cy = self.center_xy
        return _rect_corners(cx, cy, self.heading_rad, self.length_m, self.thickness_m)


@dataclass(frozen=True)
class Building:
    """A box-shaped building: centre, footprint sizes along its own axes, heading, height."""

    x_m: float
    y_m: float
    size_x_m: float = param(gt=0.0)
    size_y_m: float = param(gt=0.0)
    heading_rad: float = 0.0
    height_m: float = param(10.0, gt=0.0, le=500.0)
    name: str = ""

    def corners_xy(self) -> np.ndarray:
        return _rect_corners(self.x_m, self.y_m, self.heading_rad, self.size_x_m, self.size_y_m)


@dataclass(frozen=True)
class CustomObstacle:
    """A non-traversable obstacle from a user mesh file (any format trimesh reads; watertight).

    The mesh is scaled by ``scale``, rotated by ``yaw_rad`` about z and translated by
    (x_m, y_m, z_m). ``mesh_file`` is relative to the scenario file.
    """

    name: str
    mesh_file: str
    kind: ObstacleKind = "building"
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float = 0.0
    scale: float = param(1.0, gt=0.0)


@dataclass(frozen=True)
class ForbiddenArea:
    """An area the robot must not enter: a polygon (>= 3 vertices) or a whole road lane."""

    name: str = ""
    polygon_xy: tuple[tuple[float, float], ...] = ()
    lane: int | None = param(None, ge=0)

    def __post_init__(self) -> None:
        validate_fields(self)
        if (self.lane is None) == (len(self.polygon_xy) == 0):
            raise ConfigError("", "polygon_xy", "give exactly one of polygon_xy or lane",
                              self.polygon_xy)
        if self.polygon_xy and len(self.polygon_xy) < 3:
            raise ConfigError("", "polygon_xy", "needs at least 3 vertices", self.polygon_xy)


def points_in_polygon(x: np.ndarray, y: np.ndarray, polygon_xy: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test, vectorised over points (loop over the polygon's edges)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    poly = np.asarray(polygon_xy, dtype=float)
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if y1 == y2:
            continue
        crosses = (y1 > y) != (y2 > y)
        x_at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < x_at)
    return inside


#: Generator names of :class:`TerrainLayer` and the parameters each one takes (the others must
#: be left out of its table).
TERRAIN_GENERATORS: dict[str, tuple[str, ...]] = {
    "rough": ("amplitude_m", "wavelength_m", "octaves"),
    "slope": ("grade_deg", "direction_rad", "pivot_xy_m"),
    "ramp": ("ramp_start_x_m", "ramp_end_x_m", "rise_m"),
    "potholes": ("depth_m", "diameter_m", "count"),
    "rocks": ("rock_height_mean_m", "rock_height_max_m", "density_per_m2"),
    "washboard": ("height_m", "period_m", "direction_rad"),
    "curb_steps": ("step_height_min_m", "step_height_max_m", "step_length_m", "step_width_m",
                   "count"),
}

#: Defaults of the generator parameters (None: required for that generator).
TERRAIN_DEFAULTS: dict[str, object] = {
    "amplitude_m": 0.01, "wavelength_m": 1.0, "octaves": 3,
    "grade_deg": 5.0, "direction_rad": 0.0, "pivot_xy_m": (0.0, 0.0),
    "ramp_start_x_m": None, "ramp_end_x_m": None, "rise_m": None,
    "depth_m": 0.05, "diameter_m": 0.4, "count": 3,
    "rock_height_mean_m": 0.03, "rock_height_max_m": 0.08, "density_per_m2": 0.2,
    "height_m": 0.02, "period_m": 0.5,
    "step_height_min_m": 0.05, "step_height_max_m": 0.15, "step_length_m": 2.0,
    "step_width_m": 1.0,
}

TerrainGenerator = Literal["rough", "slope", "ramp", "potholes", "rocks", "washboard",
                           "curb_steps"]


@dataclass(frozen=True)
class TerrainLayer:
    """One seeded terrain generator, added to the ground height (see :mod:`testbed.world.terrain`).

    ``generator`` picks the closed form; only its own parameters may be given (the others are
    errors), missing ones take :data:`TERRAIN_DEFAULTS`. Heights are evaluated on the terrain grid
    nodes inside ``area_xy_m`` (default: the whole grid) and are 0 at nodes outside it.

    - ``rough``: fractal value noise, ``octaves`` octaves of smooth random lattice noise, the first
      of lattice spacing ``wavelength_m``, each next one half the spacing and half the weight;
      normalised to lie in [-amplitude_m, +amplitude_m].
    - ``slope``: a plane rising ``grade_deg`` towards ``direction_rad``, 0 at ``pivot_xy_m``.
    - ``ramp``: 0 for x <= ramp_start_x_m, ``rise_m`` for x >= ramp_end_x_m, linear between.
    - ``potholes``: ``count`` flat-bottomed round holes ``depth_m`` deep (nodes within
      ``diameter_m`` / 2 of a centre), centres uniform in the area, not overlapping (at least one
      grid cell between rims), wholly inside the area.
    - ``rocks``: round(``density_per_m2`` * area) half-spheres (radius = the rock's height) with
      heights drawn from an exponential distribution of mean ``rock_height_mean_m`` clipped to
      ``rock_height_max_m``, centres uniform in the area; overlapping rocks take the maximum.
    - ``washboard``: corrugations h = height_m * (1 - cos(2 pi s / period_m)) / 2 in [0, height_m],
      s the distance along ``direction_rad`` (ridges across it).
    - ``curb_steps``: ``count`` raised rectangular platforms (``step_length_m`` x
      ``step_width_m``) with vertical sides, heights uniform in [``step_height_min_m``,
      ``step_height_max_m``], centres uniform in the area, headings uniform in [0, pi);
      overlapping steps take the maximum. On the grid a vertical side is as steep as one cell
      allows (it rises over one grid spacing).

    Potholes, rocks and curb steps are the terrain's *features* (named ``pothole_K``,
    ``rock_K``, ``step_K``); the other generators and the heightmap make its *base* surface,
    the local ground a feature's height is measured from.
    """

    generator: TerrainGenerator | None = None
    area_xy_m: tuple[float, float, float, float] | None = param(
        None, doc="x_min, y_min, x_max, y_max of the generated area (m); default the whole grid")
    amplitude_m: float | None = param(None, gt=0.0, le=1.0, doc="rough: peak height (m)")
    wavelength_m: float | None = param(None, gt=0.0, doc="rough: largest noise wavelength (m)")
    octaves: int | None = param(None, ge=1, le=8, doc="rough: number of octaves")
    grade_deg: float | None = param(None, ge=0.0, lt=45.0, doc="slope: grade (deg)")
    direction_rad: float | None = param(None, doc="slope: uphill / washboard: across ridges (rad)")
    pivot_xy_m: tuple[float, float] | None = param(None, doc="slope: where the height is 0 (m)")
    ramp_start_x_m: float | None = param(None, doc="ramp: x where the rise starts (m)")
    ramp_end_x_m: float | None = param(None, doc="ramp: x where the rise ends (m)")
    rise_m: float | None = param(None, ge=-10.0, le=10.0, doc="ramp: total rise (m)")
    depth_m: float | None = param(None, gt=0.0, le=1.0, doc="potholes: depth (m)")
    diameter_m: float | None = param(None, gt=0.0, doc="potholes: diameter (m)")
    count: int | None = param(None, ge=0, le=10_000,
                              doc="potholes, curb_steps: number of holes / steps")
    rock_height_mean_m: float | None = param(None, gt=0.0, doc="rocks: mean height (m)")
    rock_height_max_m: float | None = param(None, gt=0.0, le=1.0, doc="rocks: max height (m)")
    density_per_m2: float | None = param(None, ge=0.0, le=100.0, doc="rocks: rocks per m^2")
    height_m: float | None = param(None, gt=0.0, le=1.0, doc="washboard: crest height (m)")
    period_m: float | None = param(None, gt=0.0, doc="washboard: ridge spacing (m)")
    step_height_min_m: float | None = param(None, gt=0.0, le=1.0,
                                            doc="curb_steps: lowest step height (m)")
    step_height_max_m: float | None = param(None, gt=0.0, le=1.0,
                                            doc="curb_steps: highest step height (m)")
    step_length_m: float | None = param(None, gt=0.0, doc="curb_steps: step length (m)")
    step_width_m: float | None = param(None, gt=0.0, doc="curb_steps: step width (m)")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.generator is None:
            given = [k for ks in TERRAIN_GENERATORS.values() for k in ks
                     if getattr(self, k) is not None]
            if given:
                raise ConfigError("", given[0], "needs a generator", getattr(self, given[0]))
            return
        if self.generator not in TERRAIN_GENERATORS:
            raise ConfigError("", "generator", "must be one of " + ", ".join(
                repr(g) for g in TERRAIN_GENERATORS), self.generator)
        own = TERRAIN_GENERATORS[self.generator]
        for names in TERRAIN_GENERATORS.values():
            for k in names:
                if k not in own and getattr(self, k) is not None:
                    raise ConfigError("", k, f"not a parameter of generator {self.generator!r}",
                                      getattr(self, k))
        for k in own:
            if getattr(self, k) is None:
                if TERRAIN_DEFAULTS[k] is None:
                    raise ConfigError("", k, f"required by generator {self.generator!r}")
                object.__setattr__(self, k, TERRAIN_DEFAULTS[k])
        if self.area_xy_m is not None:
            x0, y0, x1, y1 = self.area_xy_m
            if not (x1 > x0 and y1 > y0):
                raise ConfigError("", "area_xy_m", "must be [x_min, y_min, x_max, y_max] with "
                                  "x_max > x_min and y_max > y_min", self.area_xy_m)
        if self.generator == "ramp" and not self.ramp_end_x_m > self.ramp_start_x_m:  # type: ignore[operator]
            raise ConfigError("", "ramp_end_x_m", "must be > ramp_start_x_m", self.ramp_end_x_m)
        if (self.generator == "rocks"
                and self.rock_height_mean_m > self.rock_height_max_m):  # type: ignore[operator]
            raise ConfigError("", "rock_height_mean_m", "must be <= rock_height_max_m",
                              self.rock_height_mean_m)
        if (self.generator == "curb_steps"
                and self.step_height_min_m > self.step_height_max_m):  # type: ignore[operator]
            raise ConfigError("", "step_height_min_m", "must be <= step_height_max_m",
                              self.step_height_min_m)


@dataclass(frozen=True)
class TerrainConfig(TerrainLayer):
    """``[world.terrain]``: the ground's height field (see :mod:`testbed.world.terrain`).

    The ground is a heightmap file, a generator (this table's own ``generator`` and its
    parameters, see :class:`TerrainLayer`), further generators in ``[[world.terrain.layers]]``,
    or a sum of these. Heights are in metres above z = 0.

    - ``heightmap``: a ``.npy`` file of a 2-D float array ``h[iy, ix]`` (m), node ``[0, 0]`` at
      ``origin_xy_m`` (default the world's (x_min_m, y_min_m)), nodes ``resolution_m`` apart; or a
      16-bit grey ``.png`` mapped linearly from [0, 65535] to ``height_range_m`` = [lo, hi] (m),
      its top image row at the largest y (the image looks like a map, north up). The heightmap's
      grid must cover the world bounds; the ground mesh is that grid.
    - Without a heightmap the grid covers exactly the world bounds with the largest spacing
      <= ``resolution_m`` that divides each extent.
    - ``area_xy_m`` of this table masks the heightmap and this table's generator (0 outside).

    Objects (bumps, curbs, road, cones, walls...) stand on z = 0: no object may lie within one
    grid cell of an area where the terrain is not 0 (give ``area_xy_m`` to keep it off them).
    """

    heightmap: str = ""
    resolution_m: float = param(0.05, gt=0.0, le=10.0, doc="grid spacing (m)")
    origin_xy_m: tuple[float, float] | None = param(None, doc="heightmap node [0, 0] (m)")
    height_range_m: tuple[float, float] | None = param(
        None, doc="PNG heightmap: heights of grey 0 and 65535 (m)")
    seed: int = param(0, ge=0, doc="seed of the generators")
    layers: tuple[TerrainLayer, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        hm = self.heightmap
        if hm:
            suffix = hm.lower().rsplit(".", 1)[-1] if "." in hm else ""
            if suffix not in ("npy", "png"):
                raise ConfigError("", "heightmap", "must be a .npy or a 16-bit .png file", hm)
            if suffix == "png" and self.height_range_m is None:
                raise ConfigError("", "height_range_m", "required for a PNG heightmap")
            if suffix == "npy" and self.height_range_m is not None:
                raise ConfigError("", "height_range_m", "only for PNG heightmaps (a .npy holds "
                                  "heights in metres)", self.height_range_m)
            from testbed.world.terrain import load_heightmap  # reads and checks the file

            load_heightmap(self)
        else:
            for k in ("origin_xy_m", "height_range_m"):
                if getattr(self, k) is not None:
                    raise ConfigError("", k, "only with a heightmap", getattr(self, k))
            if self.generator is None and not self.layers:
                raise ConfigError("", "generator", "give a heightmap, a generator or layers")
        if self.height_range_m is not None and not self.height_range_m[1] > self.height_range_m[0]:
            raise ConfigError("", "height_range_m", "must be [lo, hi] with hi > lo",
                              self.height_range_m)
        for i, layer in enumerate(self.layers):
            if layer.generator is None:
                raise ConfigError("", f"layers[{i}].generator", "missing required key")
        for field, layer in [("", self), *((f"layers[{i}].", ly) for i, ly in
                                           enumerate(self.layers))]:
            if layer.generator == "washboard" and layer.period_m < 2 * self.resolution_m:  # type: ignore[operator]
                raise ConfigError("", f"{field}period_m", "must be >= 2 * resolution_m (the "
                                  "grid cannot represent it)", layer.period_m)
            if layer.generator == "rough" and layer.wavelength_m < 2 * self.resolution_m:  # type: ignore[operator]
                raise ConfigError("", f"{field}wavelength_m", "must be >= 2 * resolution_m",
                                  layer.wavelength_m)

    def parts(self) -> list[tuple[str, TerrainLayer]]:
        """(field prefix, layer) of every generator: this table's own first, then the layers."""
        out: list[tuple[str, TerrainLayer]] = []
        if self.generator is not None:
            out.append(("", self))
        out += [(f"layers[{i}].", ly) for i, ly in enumerate(self.layers)]
        return out


@dataclass(frozen=True)
class ObjectSpec:
    """One world object as declared (or generated by the road), with its unique name."""

    name: str
    kind: Literal["speed_bump", "curb", "sidewalk", "cone", "pole", "wall", "building"]
    field: str  # where it came from in the file, e.g. "speed_bumps[0]" or "road"
    spec: object


@dataclass(frozen=True)
class WorldConfig:
    """Bounds, road and objects of a world. See the module docstring for frames and names."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    ground_thickness_m: float = param(0.2, gt=0.0, doc="thickness of the ground box (m)")
    road: RoadConfig | None = None
    speed_bumps: tuple[SpeedBump, ...] = ()
    curbs: tuple[Curb, ...] = ()
    sidewalks: tuple[Sidewalk, ...] = ()
    cones: tuple[Cone, ...] = ()
    poles: tuple[Pole, ...] = ()
    walls: tuple[Wall, ...] = ()
    buildings: tuple[Building, ...] = ()
    custom_obstacles: tuple[CustomObstacle, ...] = ()
    forbidden_areas: tuple[ForbiddenArea, ...] = ()
    terrain: TerrainConfig | None = None

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.x_max_m > self.x_min_m:
            raise ConfigError("", "x_max_m", "must be > x_min_m", self.x_max_m)
        if not self.y_max_m > self.y_min_m:
            raise ConfigError("", "y_max_m", "must be > y_min_m", self.y_max_m)
        seen: dict[str, str] = {"ground": "ground"}
        for obj in self.object_specs():
            if obj.name in seen:
                raise ConfigError("", f"{obj.field}.name", f"duplicate object name (also "
                                  f"{seen[obj.name]})", obj.name)
            seen[obj.name] = obj.field
            if isinstance(obj.spec, CustomObstacle):
                continue  # bounds known only once the mesh is loaded (checked by the loader)
            xmin, ymin, xmax, ymax = _bounds_of(obj.spec)
            if not self.contains_box(xmin, ymin, xmax, ymax):
                raise ConfigError(
                    "", obj.field, "lies (partly) outside the world bounds "
                    f"x [{self.x_min_m:g}, {self.x_max_m:g}], "
                    f"y [{self.y_min_m:g}, {self.y_max_m:g}]",
                    (round(xmin, 6), round(ymin, 6), round(xmax, 6), round(ymax, 6)))
        for i, area in enumerate(self.forbidden_areas):
            if area.lane is not None:
                if self.road is None:
                    raise ConfigError("", f"forbidden_areas[{i}].lane", "needs a road", area.lane)
                if area.lane >= self.road.lane_count:
                    raise ConfigError("", f"forbidden_areas[{i}].lane",
                                      f"must be < road.lane_count ({self.road.lane_count})",
                                      area.lane)
        if self.terrain is not None:
            from testbed.world.terrain import check_terrain  # coverage, placement, overlaps

            check_terrain(self)

    def contains_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
        """True when the axis-aligned box lies inside the world bounds (1 um tolerance)."""
        tol = 1e-6
        return (xmin >= self.x_min_m - tol and xmax <= self.x_max_m + tol
                and ymin >= self.y_min_m - tol and ymax <= self.y_max_m + tol)

    def contains_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Vectorised: True inside the world bounds."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return (x >= self.x_min_m) & (x <= self.x_max_m) & (y >= self.y_min_m) & (y <= self.y_max_m)

    def object_specs(self) -> list[ObjectSpec]:
        """All objects except the ground, road-generated ones first, with unique names."""
        out: list[ObjectSpec] = []
        if self.road is not None:
            for kind, slab in self.road.generated_slabs():
                out.append(ObjectSpec(slab.name, kind, "road", slab))  # type: ignore[arg-type]
        groups: list[tuple[str, str, tuple]] = [
            ("speed_bumps", "speed_bump", self.speed_bumps), ("curbs", "curb", self.curbs),
            ("sidewalks", "sidewalk", self.sidewalks), ("cones", "cone", self.cones),
            ("poles", "pole", self.poles), ("walls", "wall", self.walls),
            ("buildings", "building", self.buildings),
        ]
        for field, kind, items in groups:
            for i, spec in enumerate(items):
                out.append(ObjectSpec(spec.name or f"{kind}_{i}", kind,  # type: ignore[arg-type]
                                      f"{field}[{i}]", spec))
        for i, spec in enumerate(self.custom_obstacles):
            out.append(ObjectSpec(spec.name, spec.kind, f"custom_obstacles[{i}]", spec))
        return out

    def lane_polygon(self, lane: int) -> np.ndarray:
        """Corners (4, 2) of a straight road's lane, or the polygon (N, 2) of a lane along a
        centre line (ConfigError without a road or for a bad index)."""
        if self.road is None or not 0 <= lane < self.road.lane_count:
            raise ConfigError("", "lane", "no such lane", lane)
        r = self.road
        if r.has_centerline:
            from testbed.world.road import lane_polygon

            return lane_polygon(r, lane)
        lo, hi = r.lane_y_range(lane)
        return np.array([[r.x_start_m, lo], [r.x_end_m, lo], [r.x_end_m, hi], [r.x_start_m, hi]])

    def forbidden_polygons(self) -> list[np.ndarray]:
        """The forbidden areas as polygons (M, 2) in the world frame."""
        return [self.lane_polygon(a.lane) if a.lane is not None else np.asarray(a.polygon_xy)
                for a in self.forbidden_areas]

    def drivable_mask(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Vectorised: True on the drivable road (between the curb faces), or anywhere inside
        the world bounds when the world has no road."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        inside = self.contains_xy(x, y)
        if self.road is None:
            return inside
        r = self.road
        if r.has_centerline:
            from testbed.world.road import road_masks

            return inside & road_masks(r, x, y)[0]
        return (inside & (x >= r.x_start_m) & (x <= r.x_end_m)
                & (np.abs(y - r.center_y_m) <= r.half_width_m))

    def forbidden_mask(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Vectorised (any broadcastable shapes): True inside a forbidden area (a closed lane or
        a polygon) or outside the drivable road (see :meth:`drivable_mask`)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        r = self.road
        if r is not None and r.has_centerline:
            # one projection onto the centre line for the road and its closed lanes (a lane's
            # polygon has a vertex per 0.1 m of bend: too many for points_in_polygon)
            from testbed.world.road import road_masks

            lanes = tuple(a.lane for a in self.forbidden_areas if a.lane is not None)
            drivable, closed = road_masks(r, x, y, lanes)
            mask = ~(self.contains_xy(x, y) & drivable) | closed
            for a in self.forbidden_areas:
                if a.lane is None:
                    mask |= points_in_polygon(x, y, np.asarray(a.polygon_xy))
            return mask
        mask = ~self.drivable_mask(x, y)
        for poly in self.forbidden_polygons():
            mask |= points_in_polygon(x, y, poly)
        return mask


def _bounds_of(spec: object) -> tuple[float, float, float, float]:
    if isinstance(spec, Cone | Pole):
        return spec.bounds_xy()
    corners = spec.corners_xy()  # type: ignore[attr-defined]
    return (float(corners[:, 0].min()), float(corners[:, 1].min()),
            float(corners[:, 0].max()), float(corners[:, 1].max()))


def with_resolved_meshes(world: WorldConfig, resolved: tuple[CustomObstacle, ...]) -> WorldConfig:
    """A copy of ``world`` whose custom obstacles carry absolute mesh paths."""
    return dataclasses.replace(world, custom_obstacles=resolved)
