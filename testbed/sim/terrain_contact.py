"""Terrain grounds in Bullet: a heightfield for the car's body, tangent-plane proxies for the
tyres.

**Why not the triangles themselves.** A soft contact is one spring per contact point, and
Bullet's concave pipeline (triangle mesh or ``GEOM_HEIGHTFIELD`` alike) makes one point per
triangle the tyre's sphere reaches, plus stale points its persistent manifold keeps while the
sphere rolls. Measured with the single-wheel rig rolling at 1 m/s on flat ground at 5 cm
(122.6 N static load, ``tests/test_terrain_contact.py`` keeps the numbers): the box ground
gives one point and no ripple (std 0, max deviation 0 N); a flat heightfield gives 1-2 points
and std 15-57 N, max deviation 74-230 N; a flat trimesh 0-3 points, std 15-95 N, up to 365 N;
``GEOM_CONCAVE_INTERNAL_EDGE`` changes nothing (it corrects normals, not the extra points);
``contactBreakingThreshold`` (0.2 mm, 1 mm) makes it worse and, being Bullet's process-global
``gContactBreakingThreshold``, changes every simulation of the process (the box too: std
120-160 N afterwards); a per-body ``contactProcessingThreshold`` of 0 does not help.

**What is done instead.**

- The terrain is one ``GEOM_HEIGHTFIELD`` body on the terrain's own grid. Bullet splits each
  cell along the (x+1, y)-(x, y+1) diagonal; the terrain's triangles are split along
  (x, y)-(x+1, y+1), so the field is given transposed and turned 90 deg about z (its local x
  is the world's y): then its triangles are exactly the mesh's (rays agree with
  :meth:`~testbed.world.terrain.Terrain.height_m` to rounding, 1e-8 m). Bullet centres a field
  on its body: the body sits at the grid's centre and at (min + max) / 2 of the heights. The
  chassis, knuckles and lidar collide with it (a chassis scraping a crest is a collision);
  the wheels do not.
- Each wheel touches the terrain through up to :data:`PROXIES_PER_WHEEL` small static boxes,
  moved before every physics step onto the tangent planes of its contacts with the exact
  triangle surface (:func:`testbed.sim.terrain_contact_kernels.sphere_contacts`: one contact
  per contact region, a face or a convex edge or vertex). A sphere on a box is Bullet's exact
  analytic pair: one point, F = k * penetration, as on the flat ground box. Collision
  detection runs at the start of a step on the current poses, so a proxy placed from those
  poses is what Bullet's own narrow phase would have computed for a smooth surface.
- Proxies are static bodies named like the ground (their contacts are the ground's for the
  wheel decoder, the impact detector and the collision check); an unused proxy is parked far
  below the world.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from testbed.world.terrain import Terrain

#: Contact regions handled per wheel (a wheel in a pothole touches the bottom and one rim).
PROXIES_PER_WHEEL = 3
#: Half extents (m) of a proxy box: its top face is the tangent plane; 5 cm holds the contact
#: point with room for a step's motion, 1 cm of thickness is far more than a tyre penetrates.
PROXY_HALF_EXTENTS_M = (0.05, 0.05, 0.01)
#: Contacts up to this far outside the sphere get a proxy already (Bullet then sees them
#: approach, as it does a box within its contact threshold).
CONTACT_MARGIN_M = 0.005
_PARKED = (0.0, 0.0, -1000.0)


def heightfield_pose(terrain: Terrain) -> tuple[list[float], list[float], list[float], int,
                                                int, list[float]]:
    """(data, mesh scale, position, rows, columns, orientation) of the ``GEOM_HEIGHTFIELD``
    whose triangles are ``terrain``'s (see the module docstring)."""
    h = terrain.heights
    dx, dy = terrain.resolution_xy_m
    field = np.ascontiguousarray(h.T[::-1, :])  # field[j, i] = h[i, nx - 1 - j]
    lo, hi = float(h.min()), float(h.max())
    pos = [float(terrain.xs[0] + terrain.xs[-1]) / 2, float(terrain.ys[0] + terrain.ys[-1]) / 2,
           (lo + hi) / 2]
    quarter = math.sqrt(0.5)
    return (field.ravel().tolist(), [dy, dx, 1.0], pos, h.shape[0], h.shape[1],
            [0.0, 0.0, quarter, quarter])


def create_heightfield(client: Any, terrain: Terrain) -> int:
    """The collision shape of ``terrain`` as a Bullet heightfield (see :func:`heightfield_pose`);
    returns the shape id. The caller creates the body at the returned pose."""
    import pybullet as p

    data, scale, _, rows, cols, _ = heightfield_pose(terrain)
    return client.createCollisionShape(p.GEOM_HEIGHTFIELD, meshScale=scale,
                                       heightfieldData=data, numHeightfieldRows=rows,
                                       numHeightfieldColumns=cols)


def _quat_z_to(nx: float, ny: float, nz: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) turning +z onto the unit vector n (shortest arc)."""
    w = 1.0 + nz
    if w < 1e-12:  # n = -z: half a turn about x
        return (1.0, 0.0, 0.0, 0.0)
    s = 1.0 / math.sqrt(2.0 * w)
    return (-ny * s, nx * s, 0.0, w * s)


class TerrainContacts:
    """The tyre proxies of one car on one terrain (see the module docstring).

    Args:
        client: the Bullet client.
        terrain: the ground's terrain.
        ground_body: the heightfield body (its pairs with the wheels are disabled).
        car_body, wheel_links: the car and its wheel link indices.
        wheel_radius_m: the tyre sphere's radius.
        friction: lateral friction of the proxies (the ground's).
    """

    def __init__(self, client: Any, terrain: Terrain, ground_body: int, car_body: int,
                 wheel_links: tuple[int, ...], wheel_radius_m: float, friction: float) -> None:
        import pybullet as p

        from testbed.sim.terrain_contact_kernels import OUT_COLUMNS, sphere_contacts

        self.client = client
        self.terrain = terrain
        self._kernel = sphere_contacts
        self._h = terrain.heights
        self._grid = (float(terrain.xs[0]), float(terrain.ys[0]), *terrain.resolution_xy_m)
        self._radius = float(wheel_radius_m)
        self._car = car_body
        self._wheels = list(wheel_links)
        self._out = np.empty((PROXIES_PER_WHEEL, len(OUT_COLUMNS)))
        self._reset = client.resetBasePositionAndOrientation
        self._link_states = client.getLinkStates
        n_links = client.getNumJoints(car_body)
        shape = client.createCollisionShape(p.GEOM_BOX, halfExtents=list(PROXY_HALF_EXTENTS_M))
        self.proxies: list[list[int]] = []
        for w in self._wheels:
            client.setCollisionFilterPair(ground_body, car_body, -1, w, 0)
            row = []
            for _ in range(PROXIES_PER_WHEEL):
                b = client.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                           basePosition=list(_PARKED))
                client.changeDynamics(b, -1, lateralFriction=friction)
                for link in range(-1, n_links):
                    if link != w:
                        client.setCollisionFilterPair(b, car_body, -1, link, 0)
                row.append(b)
            self.proxies.append(row)
        self._parked = [[True] * PROXIES_PER_WHEEL for _ in self._wheels]
        self.body_ids = frozenset(b for row in self.proxies for b in row)

    def update(self) -> None:
        """Place every wheel's proxies on its current contacts (call before each step)."""
        x0, y0, dx, dy = self._grid
        r, out, h, kernel, reset = self._radius, self._out, self._h, self._kernel, self._reset
        half_z = PROXY_HALF_EXTENTS_M[2]
        states = self._link_states(self._car, self._wheels)
        for w, ls in enumerate(states):
            cx, cy, cz = ls[4]
            n = kernel(h, x0, y0, dx, dy, cx, cy, cz, r, CONTACT_MARGIN_M, out)
            row, parked = self.proxies[w], self._parked[w]
            for k in range(PROXIES_PER_WHEEL):
                if k < n:
                    nx, ny, nz = out[k, 3], out[k, 4], out[k, 5]
                    # top face on the plane at distance R - penetration from the centre
                    back = r - out[k, 7] + half_z
                    reset(row[k], (cx - nx * back, cy - ny * back, cz - nz * back),
                          _quat_z_to(nx, ny, nz))
                    parked[k] = False
                elif not parked[k]:
                    reset(row[k], _PARKED, (0.0, 0.0, 0.0, 1.0))
                    parked[k] = True
