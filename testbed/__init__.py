"""testbed: a physics-validated simulation testbed for risk-aware navigation of wheeled robots.

Layers (each a sub-package, wired together only by :mod:`testbed.loop`):

- :mod:`testbed.world`    scenario files (TOML) and the terrain meshes they describe;
- :mod:`testbed.robot`    the Ackermann car's parameters, URDF and steering geometry;
- :mod:`testbed.sim`      the PyBullet simulation (one owned client), wheel contacts, impacts;
- :mod:`testbed.sensors`  the ray-cast 3D lidar;
- :mod:`testbed.mapping`  elevation map and Lambda-Field (pure numpy);
- :mod:`testbed.risk`     Joule risk of a wheel impact and of a path (pure numpy);
- :mod:`testbed.control`  the controller API, the exact-risk shield and the risk-constrained
  NMPC (CasADi; never touches the simulator);
- :mod:`testbed.controllers` the shipped controllers and how ``--controller NAME`` finds one;
- :mod:`testbed.logs`     MCAP writing and reading;
- :mod:`testbed.cli`      the ``testbed`` command;
- :mod:`testbed.env`      :class:`Env`: the closed loop stepped by the caller's own code.

``testbed.Env``, ``testbed.Command``, ``testbed.Plan`` and ``testbed.Observation`` are imported
on first use (``import testbed`` stays light for the command line).
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("testbed")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["Command", "Env", "Observation", "Plan", "__version__"]

_LAZY = {"Env": "testbed.env", "Command": "testbed.control.api",
         "Plan": "testbed.control.api", "Observation": "testbed.control.api"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'testbed' has no attribute {name!r}")
