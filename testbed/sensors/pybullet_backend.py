"""PyBullet ``rayTestBatch`` ray backend: the reference, it sees every body of the client.

Bodies listed in ``ignore_body_ids`` (the car carrying the lidar) block rays but never return a
point: a ray whose first hit is an ignored body is reported as a miss. That is what a real lidar
with a self-filter delivers (the car occludes what lies behind it). Re-casting from just past the
hit does not work in Bullet: a ray starting within the collision margin of a convex shape reports
that shape again at fraction 0. Batches never exceed 16,383 rays (at 16,384 pybullet silently
drops rays, see the pybullet notes).
"""

from __future__ import annotations

from collections.abc import Iterable
from operator import itemgetter
from typing import Any

import numpy as np

from testbed.sensors.backends import check_rays

#: Largest batch pybullet's rayTestBatch handles correctly.
MAX_BATCH = 16_383

_get_id = itemgetter(0)
_get_fraction = itemgetter(2)


class PyBulletRayBackend:
    """Ray casting with a given BulletClient (owned by the caller, e.g. the Simulation).

    Args:
        client: a ``pybullet_utils.bullet_client.BulletClient``.
        ignore_body_ids: bodies that block rays without returning points (the robot itself).
        num_threads: ``numThreads`` of rayTestBatch (0 = all cores).
        batch_size: rays per rayTestBatch call, 1..16,383.
    """

    def __init__(self, client: Any, ignore_body_ids: Iterable[int] = (), *, num_threads: int = 1,
                 batch_size: int = MAX_BATCH) -> None:
        if not 1 <= batch_size <= MAX_BATCH:
            raise ValueError(f"batch_size must be in [1, {MAX_BATCH}], got {batch_size}")
        self.client = client
        self.ignore_body_ids = np.array(sorted(set(ignore_body_ids)), dtype=np.int64)
        self.num_threads = int(num_threads)
        self.batch_size = int(batch_size)

    def raw_cast(self, ray_from: np.ndarray, ray_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rayTestBatch in batches: (body id (N,) int64, -1 = miss; hit fraction (N,) float64)."""
        n = len(ray_from)
        ids = np.empty(n, dtype=np.int64)
        frac = np.empty(n, dtype=np.float64)
        for start in range(0, n, self.batch_size):
            stop = min(start + self.batch_size, n)
            res = self.client.rayTestBatch(ray_from[start:stop], ray_to[start:stop],
                                           numThreads=self.num_threads)
            if len(res) != stop - start:  # would mean a silently dropped batch
                raise RuntimeError(f"rayTestBatch returned {len(res)} results for "
                                   f"{stop - start} rays")
            ids[start:stop] = np.fromiter(map(_get_id, res), dtype=np.int64, count=stop - start)
            frac[start:stop] = np.fromiter(map(_get_fraction, res), dtype=np.float64,
                                           count=stop - start)
        return ids, frac

    def cast(
        self, origins: np.ndarray, directions: np.ndarray, max_range_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """See :class:`~testbed.sensors.backends.RayBackend`. Directions must be unit vectors."""
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        check_rays(origins, directions, max_range_m)
        ids, frac = self.raw_cast(origins, origins + directions * max_range_m)
        hit = ids >= 0
        if len(self.ignore_body_ids):
            hit &= ~np.isin(ids, self.ignore_body_ids)
        distance = np.where(hit, frac * max_range_m, np.inf)
        return hit, distance


def add_static_objects(client: Any, objects: Iterable[Any]) -> dict[int, Any]:
    """Load world objects (with a ``mesh``, e.g. :class:`~testbed.world.StaticObject`) into a
    client as static concave triangle meshes with internal-edge info; returns body id -> object.

    For tests and benchmarks that need a ray-castable world without a full simulation.
    """
    import pybullet

    bodies: dict[int, Any] = {}
    for obj in objects:
        mesh = obj.mesh
        shape = client.createCollisionShape(
            pybullet.GEOM_MESH, vertices=np.asarray(mesh.vertices).tolist(),
            indices=np.asarray(mesh.faces).reshape(-1).tolist(),
            flags=pybullet.GEOM_FORCE_CONCAVE_TRIMESH | pybullet.GEOM_CONCAVE_INTERNAL_EDGE)
        body = client.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape)
        bodies[body] = obj
    return bodies
