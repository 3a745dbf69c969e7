"""The ray-cast 3D lidar: a beam pattern, a pose, a ray backend, range noise and dropouts.

A scan is instantaneous (all rays of one revolution cast from one pose at ``time_s``); at the
speeds of this testbed (<= 1.5 m/s, 10 Hz) the motion during a real revolution is <= 15 cm.

Around the backend's ``cast`` the sensor computes the rays of the pose (:meth:`LidarSensor.rays`)
and, after it, hits -> ranges with dropouts and noise -> world points
(:meth:`LidarSensor.returns_points`). Both run as compiled kernels
(:mod:`testbed.sensors.lidar_kernels`, one call each) when numba is importable, else as a few
vectorised float32 numpy passes; the two paths give the same clouds from the same draws, within
float32 rounding. ``testbed bench lidar`` measures each part and the whole against the bare
``cast``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from testbed.compiled import use_kernels
from testbed.sensors.backends import RayBackend
from testbed.sensors.pattern import LidarPattern

try:  # numba is optional: without it the sensor runs its numpy path
    from testbed.sensors import lidar_kernels as _kernels
except ImportError:  # pragma: no cover - depends on the installation
    _kernels = None

#: True when the compiled kernels can be used (numba importable).
NUMBA_AVAILABLE = _kernels is not None

_TWO_PI_F32 = np.float32(2.0 * math.pi)
_NO_DRAWS = np.empty(0, dtype=np.float32)
_NO_PAIRS = np.empty(0, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """One scan's returns.

    Attributes:
        points_world: (N, 3) float32, world frame (m); only rays that returned. float32 is what
            the Embree backend computes in anyway (4 um resolution 50 m from the world origin,
            far below the range noise). It is the transposed view of a (3, N) array, so column
            access ``points_world[:, k]`` is contiguous; ``np.ascontiguousarray`` gives rows.
        origin: (3,) float64 sensor origin in the world frame (m).
        time_s: time of the scan (s).
        ranges_m: (N,) float32 measured range of each point from the origin (noise included).
        ray_mask: (rays,) bool over the pattern's rays, True for those that returned (the points
            are in ray order).
        channels: the pattern's channel count.

    ``ray_index`` and ``ring`` are derived from the mask on first access.
    """

    points_world: np.ndarray
    origin: np.ndarray
    time_s: float
    ranges_m: np.ndarray
    ray_mask: np.ndarray
    channels: int

    def __len__(self) -> int:
        return len(self.points_world)

    @functools.cached_property
    def ray_index(self) -> np.ndarray:
        """(N,) int64 increasing index of each point's ray in the pattern's ray order (ray ``k``
        is channel ``k % channels`` of column ``k // channels``)."""
        return np.flatnonzero(self.ray_mask)

    @functools.cached_property
    def ring(self) -> np.ndarray:
        """(N,) int16 channel of each point (0 = lowest elevation)."""
        return (self.ray_index % self.channels).astype(np.int16)


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) float64 of a quaternion (x, y, z, w) (normalised first)."""
    x, y, z, w = (float(v) for v in quat_xyzw)  # Python floats: ~5x faster than numpy scalars
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def box_muller_uniforms(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split float64 uniforms ``u`` (m,) of numpy's Generator (multiples of 2^-53 in [0, 1)) into
    the two independent 24-bit uniforms of each Box-Muller pair: (``1 - a`` in (0, 1] from the
    top 24 bits, ``b`` in [0, 1) from the next 24 bits), both (m,) float32 and exact (multiples
    of 2^-24). One float64 draw per pair costs half the generator time of two float32 draws."""
    v = u * 2.0**24  # exact
    top = np.floor(v)
    v -= top  # the low 29 bits, exact
    v *= 2.0**24
    np.floor(v, out=v)
    v *= 2.0**-24
    top *= -(2.0**-24)
    top += 1.0
    return top.astype(np.float32), v.astype(np.float32)


def add_gaussian_f32(rng: np.random.Generator, values: np.ndarray, sigma: float) -> None:
    """Add independent zero-mean Gaussian noise of std ``sigma`` to ``values`` (n,) float32 in
    place, by the Box-Muller transform.

    Draws exactly ``ceil(n / 2)`` float64 uniforms from ``rng`` in one call
    (``rng.random(m)``), one per pair of values, split by :func:`box_muller_uniforms` into the
    radius's uniform (top 24 bits) and the angle's (next 24); value ``i < m = ceil(n/2)`` gets
    the cosine part of pair ``i``, value ``m + i`` the sine part. Exact Gaussian up to float32
    rounding; the 24-bit uniforms bound |noise| by sqrt(2 ln 2^24) sigma = 5.77 sigma (a
    probability of 8e-9 is cut from each tail). About three times faster here than numpy's
    ziggurat (``rng.standard_normal(n, dtype=np.float32)``), which was the largest part of the
    sensor's cost. The numba kernel (:func:`testbed.sensors.lidar_kernels.gaussian_f32`) makes
    the same values from the same draws (within 2 float32 ulp of the radius and 2e-7 of the
    sine and cosine).
    """
    n = len(values)
    m = (n + 1) // 2
    radius, angle = box_muller_uniforms(rng.random(m))
    np.log(radius, out=radius)  # radius is in (0, 1]: the log is finite
    radius *= np.float32(-2.0 * sigma * sigma)
    np.sqrt(radius, out=radius)  # sigma * sqrt(-2 ln u1)
    angle *= _TWO_PI_F32
    part = np.cos(angle)
    part *= radius
    values[:m] += part
    np.sin(angle, out=angle)
    angle *= radius
    values[m:] += angle[: n - m]


class LidarSensor:
    """A spinning lidar.

    Args:
        pattern: the beam pattern (directions, range limits).
        backend: a :class:`~testbed.sensors.backends.RayBackend`.
        range_noise_std_m: sigma of the zero-mean Gaussian noise added to every returned range.
        dropout_prob: probability that a ray which hit something returns nothing.
        rng: the generator all noise and dropouts are drawn from (same seed, same clouds).
        use_numba: run the compiled kernels (True; ImportError without numba), the numpy path
            (False), or the kernels when numba is importable (None, the default). Both draw the
            same numbers and give the same clouds within float32 rounding.

    Rays start ``pattern.min_range_m`` from the origin along their direction and reach
    ``pattern.max_range_m`` from it. A noisy range is clipped at ``min_range_m``.
    """

    def __init__(self, pattern: LidarPattern, backend: RayBackend, *,
                 range_noise_std_m: float = 0.0, dropout_prob: float = 0.0,
                 rng: np.random.Generator, use_numba: bool | None = None) -> None:
        if not range_noise_std_m >= 0:
            raise ValueError(f"range_noise_std_m must be >= 0, got {range_noise_std_m}")
        if not 0 <= dropout_prob < 1:
            raise ValueError(f"dropout_prob must be in [0, 1), got {dropout_prob}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        #: True when scans run the compiled kernels of :mod:`testbed.sensors.lidar_kernels`
        self.use_numba = use_kernels(use_numba, NUMBA_AVAILABLE)
        self.pattern = pattern
        self.backend = backend
        self.range_noise_std_m = float(range_noise_std_m)
        self.dropout_prob = float(dropout_prob)
        self.rng = rng
        # float32 throughout: what Embree consumes; 1e-7 relative error (10 um at 100 m) is far
        # below the lidar's noise. Per scan the sensor touches as little memory as it can (after
        # the backend's cast the caches are cold: memory traffic is most of its cost).
        # Ray (column c, channel j) has direction cos(e_j) (cos a_c, sin a_c, 0) + sin(e_j) z, so
        # in the world frame R d = [cos a_c, sin a_c, 1] @ M with a (3, 3 * channels) matrix M of
        # the pose: the (N, 3) rays are one (columns, 3) @ (3, 3 * channels) product that reads a
        # 22 kB table (VLP-16) instead of the (N, 3) sensor-frame directions (numpy: two matrix
        # products; numba: both in one pass, the same float32 arithmetic).
        az, el = pattern.azimuths_rad(), pattern.elevations_rad()
        n = pattern.ray_count
        self._basis = np.stack([np.cos(az), np.sin(az), np.ones_like(az)], axis=1).astype(
            np.float32)  # (columns, 3)
        self._cos_el, self._sin_el = np.cos(el), np.sin(el)
        # scratch buffers reused by every scan (fresh large arrays cost page faults each time)
        self._dw = np.empty((n, 3), dtype=np.float32)  # world-frame directions
        self._starts = np.empty((n, 3), dtype=np.float32)
        self._m = np.empty((3, pattern.channels, 3))  # the pose matrix M, float64
        # M of the directions and M of the starts, float32
        self._m32 = np.empty((2, 3, 3 * pattern.channels), dtype=np.float32)

    def _fill_rays(self, origin: np.ndarray, quat_xyzw: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """World rays of the pose (origin (3,) float64, quaternion (4,)) into the scratch
        buffers: (starts, directions), both (N, 3) C-contiguous float32 (the Embree backend's
        input as is, no copy)."""
        if self.use_numba:  # the rotation too: the Python one costs ~20 us of cold code here
            _kernels.fill_rays(self._basis, self._cos_el, self._sin_el,
                               np.asarray(quat_xyzw, dtype=np.float64).reshape(4), origin,
                               self.pattern.min_range_m, self._m32, self._starts, self._dw)
            return self._starts, self._dw
        rot = quat_to_matrix(quat_xyzw)
        m = self._m  # M[i, j, k]: row i of the basis, channel j, world axis k
        np.multiply(self._cos_el[:, None], rot[:, 0], out=m[0])
        np.multiply(self._cos_el[:, None], rot[:, 1], out=m[1])
        np.multiply(self._sin_el[:, None], rot[:, 2], out=m[2])
        cols, width = self._basis.shape[0], self._m32.shape[2]
        self._m32[0] = m.reshape(3, width)
        # starts = origin + min_range * R d: the constant 1 of the basis carries the origin
        m *= self.pattern.min_range_m
        m[2] += origin
        self._m32[1] = m.reshape(3, width)
        np.dot(self._basis, self._m32[0], out=self._dw.reshape(cols, width))
        np.dot(self._basis, self._m32[1], out=self._starts.reshape(cols, width))
        return self._starts, self._dw

    def rays(self, position: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame ray starts (N, 3) (``min_range_m`` out from the origin) and unit
        directions (N, 3), float32 C-contiguous, in the pattern's ray order: copies of exactly
        what :meth:`scan` passes to the backend."""
        starts, dirs = self._fill_rays(np.asarray(position, dtype=float).reshape(3), quat_xyzw)
        return starts.copy(), dirs.copy()

    def returns_points(self, hit: np.ndarray, distance_m: np.ndarray, origin: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A backend's answer for the rays of the last pose passed to :meth:`rays` or
        :meth:`scan` (origin (3,) float64) -> (mask (N,) bool of the rays that return, their
        measured ranges (n,) float32 and world points (n, 3) float32 (a transposed (3, n)
        array), in ray order), drawing as described in :meth:`scan`.

        With numba, the draws are made first (their counts need only the hit count and the
        dropout uniforms) and one compiled pass does the rest; without, :meth:`returns` then
        :meth:`points`.
        """
        if not self.use_numba:
            mask, ranges = self.returns(hit, distance_m)
            return mask, ranges, self.points(mask, ranges, origin)
        hit = np.ascontiguousarray(hit, dtype=np.bool_)  # no copies of a backend's answer
        n = int(np.count_nonzero(hit))
        drops = _NO_DRAWS
        if self.dropout_prob > 0:
            drops = self.rng.random(n, dtype=np.float32)
            n -= int(np.count_nonzero(drops < np.float32(self.dropout_prob)))
        noise = _NO_PAIRS
        if self.range_noise_std_m > 0:
            noise = self.rng.random((n + 1) // 2)
        mask, ranges, world = _kernels.returns_points(
            hit, np.ascontiguousarray(distance_m, dtype=np.float64), self._dw, origin,
            self.pattern.min_range_m, drops, self.dropout_prob, noise, n, self.range_noise_std_m)
        return mask, ranges, world.T

    def returns(self, hit: np.ndarray, distance_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The numpy path's first half: a backend's answer -> (mask (N,) bool of the rays that
        return, their measured ranges (n,) float32 in ray order): hits minus dropouts, with
        range noise (draws as in :meth:`scan`)."""
        p = self.pattern
        mask = np.asarray(hit, dtype=bool)
        if self.dropout_prob > 0:
            mask = mask.copy()
            mask[mask] = self.rng.random(int(mask.sum()), dtype=np.float32) >= self.dropout_prob
        # boolean selection reads the 29 kB mask, not a 230 kB index array (the caches are cold
        # after the backend's cast)
        picked = distance_m[mask]
        ranges = np.empty(len(picked), dtype=np.float32)
        np.add(picked, p.min_range_m, out=ranges, casting="same_kind")
        if self.range_noise_std_m > 0:
            add_gaussian_f32(self.rng, ranges, self.range_noise_std_m)
            np.maximum(ranges, np.float32(p.min_range_m), out=ranges)
        return mask, ranges

    def points(self, ray_mask: np.ndarray, ranges_m: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """The numpy path's second half: world points (n, 3) float32 (a transposed (3, n)
        array) at ``ranges_m`` along the rays selected by ``ray_mask`` of the last pose passed
        to :meth:`rays` or :meth:`scan` (origin (3,))."""
        # origin + range * direction, coordinate by coordinate: every pass writes contiguously
        world = np.empty((3, len(ranges_m)), dtype=np.float32)
        for k in range(3):
            row = world[k]
            np.multiply(self._dw[:, k][ray_mask], ranges_m, out=row)
            row += np.float32(origin[k])
        return world.T

    def scan(self, position: np.ndarray, quat_xyzw: np.ndarray, time_s: float) -> PointCloud:
        """Cast one revolution from the sensor pose (world frame) and return the returns.

        Args:
            position: (3,) sensor origin, world frame (m).
            quat_xyzw: (4,) sensor orientation (sensor frame x forward, z up), world frame.
            time_s: the scan's time stamp (s).

        The random draws per scan, in this order: one ``rng.random(hits, dtype=np.float32)``
        call, one uniform per ray that hit something in ray order, for dropouts (only when
        ``dropout_prob > 0``; a hit whose uniform is < ``dropout_prob`` is dropped); then one
        ``rng.random(ceil(n / 2))`` call (float64, one per pair) for the Box-Muller noise of the
        ``n`` returned rays as in :func:`add_gaussian_f32` (only when the noise is > 0). Both
        paths (numba or numpy) draw exactly this. Same generator state and pose: the same
        cloud.
        """
        origin = np.array(position, dtype=float).reshape(3)
        starts, dirs = self._fill_rays(origin, quat_xyzw)
        p = self.pattern
        hit, dist = self.backend.cast(starts, dirs, p.max_range_m - p.min_range_m)
        mask, ranges, points = self.returns_points(hit, dist, origin)
        return PointCloud(points_world=points, origin=origin,
                          time_s=float(time_s), ranges_m=ranges, ray_mask=mask,
                          channels=p.channels)
