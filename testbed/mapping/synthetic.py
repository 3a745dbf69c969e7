"""Exact synthetic lidar scans of box worlds (pure numpy), for mapper tests and benchmarks.

A :class:`BoxScene` is a ground plane ``z = ground_z_m`` plus axis-aligned boxes (steps, curbs,
walls, poles); rays are intersected analytically (slab method), so a scan's geometry is exact
and independent of the mapper under test. Not a sensor model of the simulator (see
``testbed.sensors``), just ground truth for unit tests.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class BoxScene:
    """Ground plane plus boxes ``(x_min, x_max, y_min, y_max, z_min, z_max)`` in metres."""

    boxes: tuple[tuple[float, float, float, float, float, float], ...] = ()
    ground_z_m: float = 0.0

    def height_at(self, x: Any, y: Any) -> np.ndarray:
        """True top-surface height at world points (ground or the highest box covering them)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = np.full(np.broadcast(x, y).shape, self.ground_z_m)
        for x0, x1, y0, y1, _, z1 in self.boxes:
            inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
            z = np.where(inside, np.maximum(z, z1), z)
        return z

    def cast(self, origin: Any, directions: Any, max_range_m: float) -> np.ndarray:
        """Distance to the first hit along unit ``directions`` (N, 3); ``inf`` on a miss."""
        o = np.asarray(origin, dtype=float).reshape(3)
        d = np.asarray(directions, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_best = np.where(d[:, 2] < 0, (self.ground_z_m - o[2]) / d[:, 2], np.inf)
            inv = 1.0 / d
            for box in self.boxes:
                lo = np.array(box[0::2])
                hi = np.array(box[1::2])
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
                t_near = np.nanmax(np.minimum(t1, t2), axis=1)
                t_far = np.nanmin(np.maximum(t1, t2), axis=1)
                hit = (t_near <= t_far) & (t_far > 0)
                t_hit = np.where(t_near > 0, t_near, 0.0)
                t_best = np.where(hit & (t_hit < t_best), t_hit, t_best)
        return np.where(t_best <= max_range_m, t_best, np.inf)


def ring_directions(
    channels: int, columns: int, fov_deg: tuple[float, float] = (-15.0, 15.0), yaw_rad: float = 0.0
) -> np.ndarray:
    """Unit directions ``(channels * columns, 3)`` of a spinning multi-beam lidar."""
    el = np.radians(np.linspace(fov_deg[0], fov_deg[1], channels))
    az = yaw_rad + np.linspace(0.0, 2.0 * math.pi, columns, endpoint=False)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    c = np.cos(el_g)
    return np.stack([c * np.cos(az_g), c * np.sin(az_g), np.sin(el_g)], axis=-1).reshape(-1, 3)


def scan(
    scene: BoxScene,
    origin: Any,
    directions: np.ndarray,
    rng: np.random.Generator,
    *,
    range_noise_std_m: float = 0.0,
    max_range_m: float = 100.0,
) -> np.ndarray:
    """Hit points ``(M, 3)`` of one scan with Gaussian range noise (misses are dropped)."""
    o = np.asarray(origin, dtype=float).reshape(3)
    t = scene.cast(o, directions, max_range_m)
    hit = np.isfinite(t)
    t = t[hit]
    if range_noise_std_m > 0:
        t = t + rng.normal(0.0, range_noise_std_m, t.size)
    return o + directions[hit] * t[:, None]
