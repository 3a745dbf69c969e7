"""Configuration of the Lambda-Field mapper (frozen; loadable from TOML with ``from_mapping``)."""

from __future__ import annotations

import dataclasses
from typing import Any

from testbed.config import param, validate_fields
from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class MapperConfig:
    """Rolling elevation map + 3D Lambda-Field parameters (paper defaults, section VII).

    Attributes:
        size_x_cells, size_y_cells: window size ``nx``, ``ny`` (paper: 200 x 200).
        resolution_m: cell edge (paper: 0.10 m, so ``da = 0.01 m^2``).
        h_safe_m: a cell is measured hazardous when ``H_i >= h_safe_m`` (paper: 5 cm).
        error_area_m2: the lidar error-region area ``e`` (paper: 1 cm^2).
        wheel_radius_m: ``R`` in the severity ``p_i = min(|H_i| / R, 1)``; take it from the robot
            (:meth:`for_robot`).
        lambda_max_per_m2: cap on ``(1/e) ln(1 + h/s)``, used as its value when ``s = 0, h > 0``
            (the public 2D Lambda-Field code caps at 1e5 too; ``da * 1e5 = 1000`` already makes
            ``K_i = 1``).
        min_points_per_cell: a cell is *observed* in a scan only with at least this many points;
            its per-scan elevation is then the ``min_points_per_cell``-th highest point, so up to
            ``min_points_per_cell - 1`` stray points per cell and scan are ignored.
        max_height_above_sensor_m: points higher than this above the sensor origin are dropped
            (overhangs the robot passes under: canopies, signal arms, ceilings).
        min_known_neighbours: an observed cell is measured only with at least this many of its
            eight neighbours having an elevation (1: any comparison at all; higher values trade
            coverage for fewer measurements against a half-seen neighbourhood).
        ground_block_m: the local ground's grade is estimated per square block of this edge
            (:mod:`testbed.mapping.ground`: the median of the rises in it, then over a run of
            blocks), and H measured from it (:mod:`testbed.mapping.mapper`).
        min_ground_grade: a block whose grade (rise per run, both axes) is below this in each
            axis counts as level; on steeper ground H is measured from its plane.
    """

    size_x_cells: int = param(200, ge=3, doc="window width nx (cells)")
    size_y_cells: int = param(200, ge=3, doc="window height ny (cells)")
    resolution_m: float = param(0.10, gt=0.0, doc="cell edge (m)")
    h_safe_m: float = param(0.05, gt=0.0, doc="hazard threshold on H (m)")
    error_area_m2: float = param(1e-4, gt=0.0, doc="lidar error region e (m^2)")
    wheel_radius_m: float = param(0.25, gt=0.0, doc="wheel radius R for the severity (m)")
    lambda_max_per_m2: float = param(1e5, gt=0.0, doc="intensity cap (1/m^2)")
    min_points_per_cell: int = param(2, ge=1, le=64, doc="points needed to observe a cell")
    max_height_above_sensor_m: float = param(1.0, gt=0.0, doc="overhang cut-off (m)")
    min_known_neighbours: int = param(1, ge=1, le=8, doc="known neighbours needed to measure")
    ground_block_m: float = param(1.0, gt=0.0, doc="block edge of the ground grade (m)")
    min_ground_grade: float = param(0.04, ge=0.0, doc="grades below this are level (dz/dx)")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.size_x_cells * self.size_y_cells > 1 << 26:
            raise ConfigError(
                "", "size_x_cells", "window too large (at most 2^26 cells)", self.size_x_cells
            )

    @classmethod
    def for_robot(cls, robot: Any, **overrides: Any) -> MapperConfig:
        """Defaults with ``wheel_radius_m`` from ``robot`` (e.g. ``RobotConfig``)."""
        return cls(**{"wheel_radius_m": float(robot.wheel_radius_m), **overrides})

    @property
    def cell_area_m2(self) -> float:
        """``da`` (m^2)."""
        return self.resolution_m * self.resolution_m

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return (self.size_y_cells, self.size_x_cells)
