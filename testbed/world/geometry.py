"""Analytic terrain geometry of a world: surface height and which object is where (numpy only).

These functions are the ground truth the meshes of :mod:`testbed.world.meshes` are built from;
a test ray-casts the meshes vertically and compares with :func:`terrain_height_m`.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import trimesh

from testbed.errors import ConfigError
from testbed.world.placement import base_planes
from testbed.world.schema import (
    Building,
    Cone,
    CustomObstacle,
    ObjectSpec,
    Pole,
    ProfiledObject,
    Wall,
    WorldConfig,
    points_in_polygon,
)


def to_local(obj: ProfiledObject, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) -> the object's (u along its heading, w across it), vectorised."""
    c, s = np.cos(obj.heading_rad), np.sin(obj.heading_rad)
    dx = np.asarray(x, dtype=float) - obj.x_m
    dy = np.asarray(y, dtype=float) - obj.y_m
    return c * dx + s * dy, -s * dx + c * dy


def profile_height_m(obj: ProfiledObject, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Surface height of one profiled object on flat ground at world (x, y); NaN outside its
    footprint (on terrain the object's base plane adds to it: :mod:`testbed.world.placement`)."""
    u, w = to_local(obj, x, y)
    chain = obj.profile_uz()
    d = obj.depth_m / 2  # type: ignore[attr-defined]
    inside = (np.abs(u) <= d) & (np.abs(w) <= obj.width_m / 2)  # type: ignore[attr-defined]
    z = np.interp(u, chain[:, 0], chain[:, 1])
    return np.where(inside, z, np.nan)


def _placed_height_m(obj: ObjectSpec, planes: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A profiled object's surface height where it stands: on its base plane when it stands on
    terrain (``planes``, :func:`testbed.world.placement.base_planes`), else on z = 0."""
    z = profile_height_m(obj.spec, x, y)  # type: ignore[arg-type]
    plane = planes.get(obj.name)
    return z if plane is None else z + plane.height_m(x, y)


def terrain_height_m(world: WorldConfig, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True height (m) of the traversable surface at world (x, y), vectorised.

    Args:
        world: the world.
        x, y: world coordinates (m), any broadcastable shapes.

    Returns:
        Array of the broadcast shape: the highest speed-bump / curb / sidewalk surface covering
        the point, else the ground: 0 on flat ground, the terrain's height
        (:meth:`testbed.world.terrain.Terrain.height_m`) with ``[world.terrain]``; NaN outside
        the world bounds (there is no ground there).
        Non-traversable obstacles (cones, poles, walls, buildings) are not terrain and are ignored.
        On a vertical face the higher side is returned.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    if world.terrain is None:
        z = np.zeros(x.shape)
    else:
        from testbed.world.terrain import terrain_of

        z = terrain_of(world).height_m(x, y)  # type: ignore[union-attr]
    planes = base_planes(world)
    for obj in world.object_specs():
        if isinstance(obj.spec, ProfiledObject):
            # fmax ignores the NaN outside the object's footprint
            z = np.fmax(z, _placed_height_m(obj, planes, x, y))
    return np.where(world.contains_xy(x, y), z, np.nan)


@functools.lru_cache(maxsize=64)
def custom_mesh(spec: CustomObstacle) -> trimesh.Trimesh:
    """The custom obstacle's mesh in the world frame (cached).

    Raises:
        ConfigError: the file is missing, unreadable or not a watertight triangle mesh (the field
            is ``mesh_file``; the loader prefixes it with the obstacle's place in the file).
    """
    path = Path(spec.mesh_file)
    if not path.is_file():
        raise ConfigError("", "mesh_file", "mesh file not found", spec.mesh_file)
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise ConfigError("", "mesh_file", f"cannot read mesh: {exc}", spec.mesh_file) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ConfigError("", "mesh_file", "not a triangle mesh", spec.mesh_file)
    if not loaded.is_watertight:
        raise ConfigError("", "mesh_file", "mesh is not watertight", spec.mesh_file)
    mesh = loaded.copy()
    mesh.apply_scale(spec.scale)
    transform = trimesh.transformations.rotation_matrix(spec.yaw_rad, [0, 0, 1])
    transform[:3, 3] = [spec.x_m, spec.y_m, spec.z_m]
    mesh.apply_transform(transform)
    return mesh


@functools.lru_cache(maxsize=64)
def _custom_footprint(spec: CustomObstacle) -> np.ndarray:
    """Convex hull (K, 2) of the custom mesh projected on the ground plane, counter-clockwise."""
    from scipy.spatial import ConvexHull

    pts = custom_mesh(spec).vertices[:, :2]
    hull = ConvexHull(pts)
    return pts[hull.vertices]


def footprint_contains(spec: object, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorised: True where (x, y) lies on the object's ground footprint (boundary included
    for circles and profiled rectangles). Custom meshes use the convex hull of their projection."""
    if isinstance(spec, Cone | Pole):
        return spec.contains(x, y)
    if isinstance(spec, ProfiledObject):
        u, w = to_local(spec, x, y)
        return (np.abs(u) <= spec.depth_m / 2) & (np.abs(w) <= spec.width_m / 2)  # type: ignore[attr-defined]
    if isinstance(spec, Wall | Building):
        return points_in_polygon(x, y, spec.corners_xy())
    if isinstance(spec, CustomObstacle):
        return points_in_polygon(x, y, _custom_footprint(spec))
    raise TypeError(f"unknown object {spec!r}")


def obstacle_at(world: WorldConfig, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Name of the world object at each (x, y), vectorised; ``""`` on the bare ground.

    Non-traversable obstacles (cones, poles, walls, buildings, custom meshes) take precedence over
    terrain objects (bumps, curbs, sidewalks); among terrain objects the highest surface wins.
    Returns an array of ``str`` (numpy unicode) of the broadcast shape of x and y.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    specs = world.object_specs()
    width = max([len(o.name) for o in specs] + [1])
    names = np.full(x.shape, "", dtype=f"<U{width}")
    best_z = np.full(x.shape, -np.inf)
    planes = base_planes(world)
    for obj in specs:
        if isinstance(obj.spec, ProfiledObject):
            z = _placed_height_m(obj, planes, x, y)
            take = np.isfinite(z) & (z > best_z)
            names[take] = obj.name
            best_z = np.where(take, z, best_z)
    for obj in specs:
        if not isinstance(obj.spec, ProfiledObject):
            names[footprint_contains(obj.spec, x, y)] = obj.name
    return names
