"""Elevation map and 3D Lambda-Field mapper (pure numpy; never imports pybullet)."""

from testbed.mapping.snapshot import MapSnapshot

__all__ = ["MapSnapshot"]
