"""Loading the world's static objects into a Bullet client (rigid, mass 0).

Shape choice per :class:`~testbed.world.StaticObject` (measured with the spherical tyre of
:mod:`testbed.robot.urdf`, 50 kg on one wheel, see ``tests/test_sim_static_objects.py``):

- ``kind == "ground"``: a ``GEOM_BOX`` from the mesh bounds (top face z = 0). Sphere-box contact
  is analytic: one point, F = k * penetration to 1e-9, no noise while rolling.
- A mesh that is a box (8 vertices, convex, volume = its oriented bounding box): an oriented
  ``GEOM_BOX``, same reasons. Curbs, sidewalks, walls and buildings are usually boxes.
- Any other convex mesh (cones, poles, a convex bump profile): a convex hull (GJK). Bullet
  inflates hulls by a 1 mm collision margin, so the hull is shrunk by that margin first
  (halfspace intersection) to keep the surface where the mesh says.
- A non-convex mesh: a static concave triangle mesh with
  ``GEOM_FORCE_CONCAVE_TRIMESH | GEOM_CONCAVE_INTERNAL_EDGE``. Known limitation: a soft sphere
  rolling across a triangle edge of a concave mesh gets a spurious kick (measured: +-200 N on a
  490 N load), because Bullet's concave pipeline reports the contact from both triangles.
  That is why convex shapes are preferred whenever the mesh allows it.

A ground with terrain (``[world.terrain]``, :mod:`testbed.world.terrain`) is a
``GEOM_HEIGHTFIELD`` on the terrain's grid, with exactly the mesh's triangles; the wheels touch
it through tangent-plane proxies placed every step (:mod:`testbed.sim.terrain_contact`), because
the heightfield's own tyre contacts kick like the concave mesh's. A terrain whose grid Bullet
cannot hold as one field (more than :data:`MAX_HEIGHTFIELD_NODES` nodes) is refused with one
error line.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, HalfspaceIntersection

from testbed.errors import ConfigError

#: Bullet's collision margin of convex hull shapes (m), measured: a hull box rests a sphere 1 mm
#: higher than the box primitive.
HULL_MARGIN_M = 0.001
#: Bullet's per-shape vertex limit for meshes.
MAX_MESH_VERTICES = 131_072
#: Largest terrain grid loaded as one heightfield: the heights go through pybullet's command
#: buffer as one list (a 55 m x 18 m world at 5 cm has 397k nodes; measured to load in 0.2 s).
MAX_HEIGHTFIELD_NODES = 4_000_000


class StaticObjectLike(Protocol):
    """What the simulator needs from :class:`testbed.world.StaticObject`."""

    name: str
    kind: str
    traversable: bool
    height_m: float
    mesh: trimesh.Trimesh


def _quat_from_matrix(rot: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rot).as_quat().tolist()  # x, y, z, w


def _is_box(mesh: trimesh.Trimesh) -> bool:
    if len(mesh.vertices) != 8 or not mesh.is_convex:
        return False
    obb = mesh.bounding_box_oriented
    return abs(obb.volume - mesh.volume) <= 1e-6 * max(obb.volume, 1e-12)


def shrunk_hull_vertices(mesh: trimesh.Trimesh, margin_m: float) -> np.ndarray:
    """Vertices of the convex hull of ``mesh`` with every face moved inwards by ``margin_m``."""
    hull = ConvexHull(mesh.vertices)
    eq = hull.equations.copy()  # rows (n, d) with n . x + d <= 0 inside, |n| = 1
    eq[:, 3] += margin_m
    interior = mesh.vertices[hull.vertices].mean(axis=0)
    return HalfspaceIntersection(eq, interior).intersections


def shape_kind(obj: StaticObjectLike) -> str:
    """"box", "hull" or "concave": how :func:`load_static_objects` represents ``obj``."""
    if obj.kind == "ground" or _is_box(obj.mesh):
        return "box"
    if obj.mesh.is_convex:
        return "hull"
    return "concave"


def load_static_objects(
    client: Any, objects: Iterable[StaticObjectLike], *, friction: float, visual: bool = False
) -> dict[int, StaticObjectLike]:
    """Create one static body per object in ``client``; returns ``{body_id: object}``.

    Raises:
        ConfigError: a mesh above Bullet's vertex limit, or two objects with the same name.
    """
    import pybullet as p  # only for constants; all calls go through ``client``

    out: dict[int, StaticObjectLike] = {}
    names: set[str] = set()
    for obj in objects:
        if obj.name in names:
            raise ConfigError("", f"objects.{obj.name}", "duplicate object name", obj.name)
        names.add(obj.name)
        mesh = obj.mesh
        terrain = getattr(obj, "terrain", None)
        if terrain is not None:
            out[_load_terrain(client, obj, terrain, friction, visual)] = obj
            continue
        if len(mesh.vertices) > MAX_MESH_VERTICES:
            raise ConfigError(
                "", f"objects.{obj.name}", f"mesh exceeds {MAX_MESH_VERTICES} vertices",
                len(mesh.vertices),
            )
        kind = shape_kind(obj)
        pos: list[float] = [0.0, 0.0, 0.0]
        orn: list[float] = [0.0, 0.0, 0.0, 1.0]
        vis = -1
        if kind == "box":
            if obj.kind == "ground":
                lo, hi = mesh.bounds
                half = ((hi - lo) / 2).tolist()
                pos = ((hi + lo) / 2).tolist()
            else:
                obb = mesh.bounding_box_oriented
                half = (np.asarray(obb.primitive.extents) / 2).tolist()
                tf = np.asarray(obb.primitive.transform)
                pos = tf[:3, 3].tolist()
                orn = _quat_from_matrix(tf[:3, :3])
            col = client.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            if visual:
                vis = client.createVisualShape(p.GEOM_BOX, halfExtents=half)
        elif kind == "hull":
            verts = shrunk_hull_vertices(mesh, HULL_MARGIN_M)
            col = client.createCollisionShape(p.GEOM_MESH, vertices=verts.tolist())
        else:
            flags = p.GEOM_FORCE_CONCAVE_TRIMESH | p.GEOM_CONCAVE_INTERNAL_EDGE
            col = client.createCollisionShape(
                p.GEOM_MESH,
                vertices=np.asarray(mesh.vertices, dtype=float).tolist(),
                indices=np.asarray(mesh.faces, dtype=int).ravel().tolist(),
                flags=flags,
            )
        if visual and vis < 0:
            vis = client.createVisualShape(
                p.GEOM_MESH,
                vertices=np.asarray(mesh.vertices, dtype=float).tolist(),
                indices=np.asarray(mesh.faces, dtype=int).ravel().tolist(),
            )
        body = client.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
            basePosition=pos, baseOrientation=orn,
        )
        client.changeDynamics(body, -1, lateralFriction=friction)
        out[body] = obj
    return out


def _load_terrain(client: Any, obj: StaticObjectLike, terrain: Any, friction: float,
                  visual: bool) -> int:
    """The terrain ground as one heightfield body (:mod:`testbed.sim.terrain_contact`)."""
    import pybullet as p

    from testbed.sim.terrain_contact import create_heightfield, heightfield_pose

    nodes = terrain.heights.size
    if nodes > MAX_HEIGHTFIELD_NODES:
        raise ConfigError("", "world.terrain", f"a grid of {nodes} nodes is more than the "
                          f"physics loads as one heightfield ({MAX_HEIGHTFIELD_NODES}): use a "
                          "coarser resolution_m or smaller world bounds", nodes)
    col = create_heightfield(client, terrain)
    _, _, pos, _, _, orn = heightfield_pose(terrain)
    vis = -1
    if visual:
        # the visual is the mesh itself, in the world frame: undo the body's pose
        mesh = obj.mesh.copy()
        mesh.apply_translation(-np.asarray(pos))
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [0, 0, 1]))
        vis = client.createVisualShape(
            p.GEOM_MESH, vertices=np.asarray(mesh.vertices, dtype=float).tolist(),
            indices=np.asarray(mesh.faces, dtype=int).ravel().tolist())
    body = client.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col,
                                  baseVisualShapeIndex=vis, basePosition=pos,
                                  baseOrientation=orn)
    client.changeDynamics(body, -1, lateralFriction=friction)
    return body
