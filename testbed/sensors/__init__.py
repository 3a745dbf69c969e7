"""The ray-cast 3D lidar: beam patterns, the sensor, and its two ray backends.

- :class:`LidarPattern` with presets :data:`VLP16`, :data:`OS1_64` and :func:`load_pattern`;
- :class:`LidarSensor` ``.scan(position, quat_xyzw, time_s) -> PointCloud``;
- :class:`PyBulletRayBackend` (reference, every body of a client) and :class:`EmbreeRayBackend`
  (static meshes only, fast); both ``cast(origins, directions, max_range_m) -> (hit, distance)``.

Importing this package does not import pybullet (the PyBullet backend imports it lazily).
"""

from testbed.sensors.backends import EmbreeRayBackend, RayBackend
from testbed.sensors.lidar import LidarSensor, PointCloud, quat_to_matrix
from testbed.sensors.pattern import OS1_64, PRESETS, VLP16, LidarPattern, load_pattern
from testbed.sensors.pybullet_backend import MAX_BATCH, PyBulletRayBackend, add_static_objects

__all__ = [
    "MAX_BATCH",
    "OS1_64",
    "PRESETS",
    "VLP16",
    "EmbreeRayBackend",
    "LidarPattern",
    "LidarSensor",
    "PointCloud",
    "PyBulletRayBackend",
    "RayBackend",
    "add_static_objects",
    "load_pattern",
    "quat_to_matrix",
]
