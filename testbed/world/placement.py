"""Objects on terrain: each object of a world with ``[world.terrain]`` stands on the plane of the
terrain under it (numpy only).

**The rule.** An object's *base plane* is the least-squares plane through the terrain's grid
nodes on its footprint, dilated by one grid cell. The object's mesh and its surface height are
its flat-ground shape sheared onto that plane: z -> z + plane(x, y). A shear is affine, so a
prism stays a watertight convex prism, its height above the plane is its height on flat ground
everywhere, and its part below z = 0 (a bump's or curb's embedding) stays below the plane. The
terrain must be planar under the object: no node of the footprint may lie more than
:data:`PLANAR_TOLERANCE_M` from the plane (else the object would float over a dip or sink into a
crest there), checked when the world loads. Slopes, the flat parts of a ramp and the flat ground
between features are planar; rough ground and features under an object are errors.

An object wholly on ground where the terrain is exactly 0 gets no plane (its mesh is the
flat-ground one, bit for bit). Custom obstacles keep the z of their own mesh file and are not
placed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from testbed.errors import ConfigError
from testbed.world.schema import CustomObstacle, ObjectSpec, WorldConfig, _bounds_of

#: Largest distance (m) of a footprint node from an object's base plane.
PLANAR_TOLERANCE_M = 0.005


@dataclass(frozen=True)
class BasePlane:
    """z = z0_m + dz_dx * x + dz_dy * y (world frame, m), and the fit's largest residual."""

    z0_m: float
    dz_dx: float
    dz_dy: float
    max_residual_m: float

    def height_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The plane's height (m) at world (x, y), vectorised."""
        return self.z0_m + self.dz_dx * np.asarray(x, dtype=float) \
            + self.dz_dy * np.asarray(y, dtype=float)

    @property
    def normal(self) -> tuple[float, float, float]:
        """The plane's unit upward normal."""
        norm = math.sqrt(self.dz_dx ** 2 + self.dz_dy ** 2 + 1.0)
        return (-self.dz_dx / norm, -self.dz_dy / norm, 1.0 / norm)

    @property
    def grade_deg(self) -> float:
        """Steepest slope of the plane (deg)."""
        return math.degrees(math.atan(math.hypot(self.dz_dx, self.dz_dy)))


def _footprint_nodes(world: WorldConfig, obj: ObjectSpec) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """(x, y, terrain height) of the grid nodes on the object's footprint dilated by one cell."""
    from testbed.world.geometry import footprint_contains
    from testbed.world.terrain import terrain_of

    terrain = terrain_of(world)
    assert terrain is not None
    dx, dy = terrain.resolution_xy_m
    bx0, by0, bx1, by1 = _bounds_of(obj.spec)
    i0, i1 = np.searchsorted(terrain.xs, [bx0 - dx, bx1 + dx])
    j0, j1 = np.searchsorted(terrain.ys, [by0 - dy, by1 + dy], side="right")
    i0, j0 = max(i0 - 1, 0), max(j0 - 1, 0)
    gx, gy = np.meshgrid(terrain.xs[i0:i1 + 1], terrain.ys[j0:j1 + 1])
    on = np.zeros(gx.shape, dtype=bool)
    for ox in (-dx, 0.0, dx):
        for oy in (-dy, 0.0, dy):
            on |= footprint_contains(obj.spec, gx + ox, gy + oy)
    h = terrain.heights[j0:j1 + 1, i0:i1 + 1]
    return gx[on], gy[on], h[on]


def fit_base_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> BasePlane:
    """Least-squares plane through the points (at least one)."""
    if len(z) < 3:
        c = float(np.mean(z))
        return BasePlane(c, 0.0, 0.0, float(np.max(np.abs(z - c))))
    # centred, so that the fit is well conditioned far from the origin
    mx, my = float(np.mean(x)), float(np.mean(y))
    a = np.column_stack([np.ones_like(x), x - mx, y - my])
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    c0, gx, gy = (float(v) for v in coef)
    resid = float(np.max(np.abs(a @ coef - z)))
    return BasePlane(c0 - gx * mx - gy * my, gx, gy, resid)


@functools.lru_cache(maxsize=16)
def base_planes(world: WorldConfig) -> dict[str, BasePlane]:
    """The base plane of every placed object of ``world`` by object name; objects on ground
    where the terrain is 0, custom obstacles and every object of a world without terrain are
    left out (they stand on z = 0)."""
    if world.terrain is None:
        return {}
    from testbed.world.terrain import active_areas, grid_axes

    xs, ys = grid_axes(world)
    cell = max(float(xs[1] - xs[0]), float(ys[1] - ys[0]))
    areas = [a for _, a in active_areas(world, xs, ys)]
    out: dict[str, BasePlane] = {}
    for obj in world.object_specs():
        if isinstance(obj.spec, CustomObstacle):
            continue
        bx0, by0, bx1, by1 = _bounds_of(obj.spec)
        if not any(bx0 <= x1 + cell and bx1 >= x0 - cell and by0 <= y1 + cell
                   and by1 >= y0 - cell for x0, y0, x1, y1 in areas):
            continue  # the terrain is 0 there: no need to build it
        x, y, z = _footprint_nodes(world, obj)
        if len(z) == 0 or not np.any(z):
            continue
        out[obj.name] = fit_base_plane(x, y, z)
    return out


def base_plane_of(world: WorldConfig, name: str) -> BasePlane | None:
    """The base plane of the object ``name`` (see :func:`base_planes`), or None."""
    return base_planes(world).get(name)


def check_placement(world: WorldConfig) -> None:
    """Every placed object stands on planar terrain (see the module docstring).

    Raises:
        ConfigError: naming the object's field, with the fit's largest deviation.
    """
    planes = base_planes(world)
    for obj in world.object_specs():
        plane = planes.get(obj.name)
        if plane is not None and plane.max_residual_m > PLANAR_TOLERANCE_M:
            raise ConfigError(
                "", obj.field, f"the terrain under {obj.name} is not planar (it departs "
                f"{plane.max_residual_m * 1000:.1f} mm from its best plane; at most "
                f"{PLANAR_TOLERANCE_M * 1000:.0f} mm): objects stand on the plane of the "
                "terrain under them; move the object or keep rough ground and features off it "
                "with area_xy_m", obj.name)


def shear_onto(vertices: np.ndarray, plane: BasePlane) -> np.ndarray:
    """Vertices (V, 3) of a flat-ground mesh moved onto ``plane`` (z + plane(x, y))."""
    out = np.array(vertices, dtype=float)
    out[:, 2] += plane.height_m(out[:, 0], out[:, 1])
    return out
