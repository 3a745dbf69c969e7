"""A scenario mapped by the Lambda-Field mapper from its true terrain, without physics or lidar:
what the NMPC and route benchmarks plan on (not a benchmark itself).

Each :meth:`MappedWorld.update` feeds the mapper the terrain sampled in a lidar-like ring around
the rear axle (3.7 m to 10 m, every ``spacing_m``; the blind disc is seeded flat at the start)
and returns the map and the world's forbidden mask on it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

RING_M = (3.7, 10.0)  # the lidar-like ring the terrain is sampled in (inner, outer radius)


class MappedWorld:
    """A scenario mapped as the car moves (see the module docstring).

    Args:
        scenario: the loaded scenario (:func:`testbed.world.load_scenario`).
        spacing_m: sampling of the terrain in the ring.
        start_xy: where the map starts and the flat prior is seeded (default: the scenario's
            start).
    """

    def __init__(self, scenario: Any, spacing_m: float,
                 start_xy: tuple[float, float] | None = None) -> None:
        from testbed.mapping.config import MapperConfig
        from testbed.mapping.mapper import LambdaFieldMapper
        from testbed.robot.config import load_robot

        sc = scenario
        self.world = sc.world
        self.robot = load_robot(sc.robot_path)
        self.start = np.array([sc.start.x_m, sc.start.y_m, sc.start.yaw_rad])
        self.reference = np.asarray(sc.reference_path_xy, float)
        xy = (float(self.start[0]), float(self.start[1])) if start_xy is None else start_xy
        self.mapper = LambdaFieldMapper(MapperConfig.for_robot(self.robot), xy)
        self.mapper.seed_flat_ground(xy, RING_M[0])
        r = np.arange(-RING_M[1], RING_M[1] + 1e-9, spacing_m)
        gx, gy = np.meshgrid(r, r)
        d = np.hypot(gx, gy)
        ring = (d >= RING_M[0]) & (d <= RING_M[1])
        self._dx, self._dy = gx[ring], gy[ring]

    def update(self, state: Any) -> tuple[Any, np.ndarray]:
        """The map after the terrain around rear-axle ``state`` (x, y, ...) is fed, and the
        forbidden mask on its cells."""
        from testbed.world.geometry import terrain_height_m

        x = state[0] + self._dx
        y = state[1] + self._dy
        z = terrain_height_m(self.world, x, y)
        ok = np.isfinite(z)
        pts = np.stack((x[ok], y[ok], z[ok]), axis=1)
        origin = np.array([state[0], state[1], 1.0])
        self.mapper.update(pts, origin, robot_xy=(state[0], state[1]))
        snap = self.mapper.snapshot()
        cx, cy = snap.cell_centers()
        return snap, np.asarray(self.world.forbidden_mask(cx, cy), bool)
