"""The ray-cast 3D lidar: a beam pattern, a pose, a ray backend, range noise and dropouts.

A scan is instantaneous (all rays of one revolution cast from one pose at ``time_s``); at the
speeds of this testbed (<= 1.5 m/s, 10 Hz) the motion during a real revolution is <= 15 cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from testbed.sensors.backends import RayBackend
from testbed.sensors.pattern import LidarPattern


@dataclass(frozen=True, eq=False)
class PointCloud:
    """One scan's returns.

    Attributes:
        points_world: (N, 3) float64, world frame (m); only rays that returned.
        origin: (3,) sensor origin in the world frame (m).
        time_s: time of the scan (s).
        ring: (N,) int16 channel of each point (0 = lowest elevation).
        ranges_m: (N,) measured range of each point from the origin (noise included).
    """

    points_world: np.ndarray
    origin: np.ndarray
    time_s: float
    ring: np.ndarray
    ranges_m: np.ndarray

    def __len__(self) -> int:
        return len(self.points_world)


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (x, y, z, w) (normalised first)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / np.linalg.norm(quat_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


class LidarSensor:
    """A spinning lidar.

    Args:
        pattern: the beam pattern (directions, range limits).
        backend: a :class:`~testbed.sensors.backends.RayBackend`.
        range_noise_std_m: sigma of the zero-mean Gaussian noise added to every returned range.
        dropout_prob: probability that a ray which hit something returns nothing.
        rng: the generator all noise and dropouts are drawn from (same seed, same clouds).

    Rays start ``pattern.min_range_m`` from the origin along their direction and reach
    ``pattern.max_range_m`` from it. A noisy range is clipped at ``min_range_m``.
    """

    def __init__(self, pattern: LidarPattern, backend: RayBackend, *,
                 range_noise_std_m: float = 0.0, dropout_prob: float = 0.0,
                 rng: np.random.Generator) -> None:
        if not range_noise_std_m >= 0:
            raise ValueError(f"range_noise_std_m must be >= 0, got {range_noise_std_m}")
        if not 0 <= dropout_prob < 1:
            raise ValueError(f"dropout_prob must be in [0, 1), got {dropout_prob}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        self.pattern = pattern
        self.backend = backend
        self.range_noise_std_m = float(range_noise_std_m)
        self.dropout_prob = float(dropout_prob)
        self.rng = rng
        # float32 rays: what Embree consumes; 1e-7 relative error (10 um at 100 m) is far below
        # the lidar's noise
        self._rings = pattern.channel_of_ray()
        # float32 rays: what Embree consumes; 1e-7 relative error (10 um at 100 m) is far below
        # the lidar's noise. Homogeneous directions [d, 1] turn "rotate" and "rotate, scale by
        # min_range, add the origin" into one small matrix product each.
        dirs = pattern.directions()
        self._dirs_h = np.hstack([dirs, np.ones((len(dirs), 1))]).astype(np.float32)
        # scratch buffers reused by every scan (fresh large arrays cost page faults each time)
        self._dw = np.empty((len(dirs), 3), dtype=np.float32)
        self._starts = np.empty((len(dirs), 3), dtype=np.float32)
        self._m_dir = np.zeros((4, 3), dtype=np.float32)
        self._m_start = np.zeros((4, 3), dtype=np.float32)

    def _fill_rays(self, origin: np.ndarray, quat_xyzw: np.ndarray) -> None:
        rot_t = quat_to_matrix(quat_xyzw).T
        self._m_dir[:3] = rot_t
        self._m_start[:3] = rot_t * self.pattern.min_range_m
        self._m_start[3] = origin
        np.dot(self._dirs_h, self._m_dir, out=self._dw)
        np.dot(self._dirs_h, self._m_start, out=self._starts)

    def rays(self, position: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame ray starts (N, 3) (``min_range_m`` out from the origin) and unit
        directions (N, 3), float32, in the pattern's ray order (copies)."""
        self._fill_rays(np.asarray(position, dtype=float).reshape(3), quat_xyzw)
        return self._starts.copy(), self._dw.copy()

    def scan(self, position: np.ndarray, quat_xyzw: np.ndarray, time_s: float) -> PointCloud:
        """Cast one revolution from the sensor pose (world frame) and return the returns.

        Args:
            position: (3,) sensor origin, world frame (m).
            quat_xyzw: (4,) sensor orientation (sensor frame x forward, z up), world frame.
            time_s: the scan's time stamp (s).

        The random draws per scan are: ``ray_count`` uniforms for dropouts (only when
        ``dropout_prob > 0``), then one normal per returned ray (only when the noise is > 0).
        """
        origin = np.array(position, dtype=float).reshape(3)
        self._fill_rays(origin, quat_xyzw)
        p = self.pattern
        hit, dist = self.backend.cast(self._starts, self._dw, p.max_range_m - p.min_range_m)
        if self.dropout_prob > 0:
            hit = hit & (self.rng.random(len(hit), dtype=np.float32) >= self.dropout_prob)
        idx = np.flatnonzero(hit)
        ranges = dist[idx]
        ranges += p.min_range_m
        if self.range_noise_std_m > 0:
            ranges += self.range_noise_std_m * self.rng.standard_normal(len(idx))
            np.maximum(ranges, p.min_range_m, out=ranges)
        points = np.empty((len(idx), 3))
        for k in range(3):  # column-wise: numpy's (N, 3) * (N, 1) broadcast is slower
            np.multiply(self._dw[:, k].take(idx), ranges, out=points[:, k])
            points[:, k] += origin[k]
        return PointCloud(points_world=points, origin=origin, time_s=float(time_s),
                          ring=self._rings[idx], ranges_m=ranges)
