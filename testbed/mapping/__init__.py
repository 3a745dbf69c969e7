"""Elevation map and 3D Lambda-Field mapper (pure numpy; never imports pybullet)."""

from testbed.mapping.config import MapperConfig
from testbed.mapping.mapper import LambdaFieldMapper, ScanUpdate, intensity_per_m2
from testbed.mapping.snapshot import MapSnapshot

__all__ = ["LambdaFieldMapper", "MapSnapshot", "MapperConfig", "ScanUpdate", "intensity_per_m2"]
