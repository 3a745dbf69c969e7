"""testbed: a physics-validated simulation testbed for risk-aware navigation of wheeled robots.

Layers (each a sub-package, wired together only by :mod:`testbed.loop`):

- :mod:`testbed.world`    scenario files (TOML) and the terrain meshes they describe;
- :mod:`testbed.robot`    the Ackermann car's parameters, URDF and steering geometry;
- :mod:`testbed.sim`      the PyBullet simulation (one owned client), wheel contacts, impacts;
- :mod:`testbed.sensors`  the ray-cast 3D lidar;
- :mod:`testbed.mapping`  elevation map and Lambda-Field (pure numpy);
- :mod:`testbed.risk`     Joule risk of a wheel impact and of a path (pure numpy);
- :mod:`testbed.control`  the risk-constrained NMPC (CasADi; never touches the simulator);
- :mod:`testbed.logs`     MCAP writing and reading;
- :mod:`testbed.cli`      the ``testbed`` command.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("testbed")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
