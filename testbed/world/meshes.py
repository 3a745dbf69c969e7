"""Watertight world-frame trimesh meshes for every object of a world (no pybullet here).

The simulation loads these as static concave triangle meshes; the Embree lidar backend ray-casts
them directly. Shapes:

- ground: a box covering the world bounds whose top face is z = 0; with ``[world.terrain]``, the
  terrain's watertight heightfield solid instead (:mod:`testbed.world.terrain`, cached on disk;
  its :class:`StaticObject` carries the :class:`~testbed.world.terrain.Terrain` grid, e.g. for a
  Bullet heightfield);
- speed bumps, curbs, sidewalks: prisms of their profile (see :mod:`testbed.world.schema`),
  reaching :data:`~testbed.world.schema.EMBED_DEPTH_M` below the road into the ground box;
  every profile is convex, so the prism is the convex hull of its corner points (a curved road's
  curbs and sidewalks are one such prism per side of its sampled centre line, boxes without a
  chamfer: :mod:`testbed.world.road`);
- cones (32-sided), poles (32-sided cylinders), walls and buildings (boxes) standing on z = 0;
- custom obstacles: the user's mesh file, transformed (see :class:`CustomObstacle`).

On terrain, every object but a custom one is sheared onto the plane of the terrain under it
(:mod:`testbed.world.placement`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from testbed.world.geometry import custom_mesh
from testbed.world.placement import base_planes, shear_onto
from testbed.world.schema import (
    EMBED_DEPTH_M,
    Building,
    Cone,
    CustomObstacle,
    Pole,
    ProfiledObject,
    Wall,
    WorldConfig,
)
from testbed.world.terrain import Terrain, terrain_of

Kind = Literal["ground", "speed_bump", "curb", "sidewalk", "cone", "pole", "wall", "building"]

#: Number of sides of cone and pole meshes.
ROUND_SECTIONS = 32


@dataclass(frozen=True, eq=False)
class StaticObject:
    """One static world object with its mesh.

    Attributes:
        name: unique within the world ("ground" for the ground).
        kind: what it is.
        traversable: True for ground, speed bumps, curbs and sidewalks (a wheel may roll over
            them); False for cones, poles, walls, buildings and custom obstacles.
        height_m: nominal height above the road surface (m).
        mesh: watertight triangle mesh in the world frame (m).
        terrain: for the ground of a world with terrain, its grid and height function (the
            mesh is then not a box); None otherwise.
    """

    name: str
    kind: Kind
    traversable: bool
    height_m: float
    mesh: trimesh.Trimesh
    terrain: Terrain | None = None


def _placed(mesh: trimesh.Trimesh, x: float, y: float, z: float, yaw: float) -> trimesh.Trimesh:
    transform = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    transform[:3, 3] = [x, y, z]
    mesh.apply_transform(transform)
    return mesh


def profile_prism(obj: ProfiledObject) -> trimesh.Trimesh:
    """The prism of a profiled object's cross-section, extruded across its width, world frame."""
    chain = obj.profile_uz()
    bottom = np.array([[chain[0, 0], -EMBED_DEPTH_M], [chain[-1, 0], -EMBED_DEPTH_M]])
    section = np.vstack([chain, bottom])
    half_w = obj.width_m / 2  # type: ignore[attr-defined]
    pts = np.vstack([
        np.column_stack([section[:, 0], np.full(len(section), w), section[:, 1]])
        for w in (-half_w, half_w)
    ])
    mesh = trimesh.convex.convex_hull(pts)
    return _placed(mesh, obj.x_m, obj.y_m, 0.0, obj.heading_rad)


def _box(x: float, y: float, yaw: float, sx: float, sy: float, h: float) -> trimesh.Trimesh:
    return _placed(trimesh.creation.box(extents=[sx, sy, h]), x, y, h / 2, yaw)


def _mesh_of(spec: object) -> tuple[trimesh.Trimesh, float]:
    if isinstance(spec, ProfiledObject):
        return profile_prism(spec), float(spec.profile_uz()[:, 1].max())
    if isinstance(spec, Cone):
        cone = trimesh.creation.cone(radius=spec.base_diameter_m / 2, height=spec.height_m,
                                     sections=ROUND_SECTIONS)
        return _placed(cone, spec.x_m, spec.y_m, 0.0, 0.0), spec.height_m
    if isinstance(spec, Pole):
        cyl = trimesh.creation.cylinder(radius=spec.diameter_m / 2, height=spec.height_m,
                                        sections=ROUND_SECTIONS)
        return _placed(cyl, spec.x_m, spec.y_m, spec.height_m / 2, 0.0), spec.height_m
    if isinstance(spec, Wall):
        cx, cy = spec.center_xy
        return (_box(cx, cy, spec.heading_rad, spec.length_m, spec.thickness_m, spec.height_m),
                spec.height_m)
    if isinstance(spec, Building):
        return (_box(spec.x_m, spec.y_m, spec.heading_rad, spec.size_x_m, spec.size_y_m,
                     spec.height_m), spec.height_m)
    if isinstance(spec, CustomObstacle):
        mesh = custom_mesh(spec).copy()
        return mesh, float(mesh.bounds[1, 2])
    raise TypeError(f"unknown object {spec!r}")


def ground_mesh(world: WorldConfig) -> trimesh.Trimesh:
    """The ground box: covers the world bounds, top face at z = 0."""
    sx = world.x_max_m - world.x_min_m
    sy = world.y_max_m - world.y_min_m
    t = world.ground_thickness_m
    box = trimesh.creation.box(extents=[sx, sy, t])
    box.apply_translation([(world.x_min_m + world.x_max_m) / 2,
                           (world.y_min_m + world.y_max_m) / 2, -t / 2])
    return box


@functools.lru_cache(maxsize=16)
def build_static_objects(world: WorldConfig) -> tuple[StaticObject, ...]:
    """Every static object of ``world`` with its mesh: the ground first, then the road's curbs and
    sidewalks, then bumps, curbs, sidewalks, cones, poles, walls, buildings, custom obstacles.

    The result is cached per world (worlds are frozen); treat the meshes as read-only.
    """
    terrain = terrain_of(world)
    if terrain is None:
        out = [StaticObject("ground", "ground", True, 0.0, ground_mesh(world))]
    else:
        top = float(terrain.heights.max())
        out = [StaticObject("ground", "ground", True, top, terrain.mesh, terrain)]
    planes = base_planes(world)
    for obj in world.object_specs():
        mesh, height = _mesh_of(obj.spec)
        plane = planes.get(obj.name)
        if plane is not None:
            mesh = trimesh.Trimesh(shear_onto(mesh.vertices, plane), mesh.faces, process=False)
        traversable = isinstance(obj.spec, ProfiledObject)
        out.append(StaticObject(obj.name, obj.kind, traversable, height, mesh))
    return tuple(out)


def combined_mesh(objects: tuple[StaticObject, ...] | list[StaticObject]) -> trimesh.Trimesh:
    """One mesh of several objects (e.g. for ray casting), concatenated, not merged."""
    return trimesh.util.concatenate([o.mesh for o in objects])
