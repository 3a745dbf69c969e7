"""Lidar beam patterns: which directions a spinning lidar samples in one revolution.

Sensor frame: x forward, y left, z up (the lidar link's frame). A ray of elevation ``e`` (positive
up) and azimuth ``a`` (from +x towards +y) has direction (cos e cos a, cos e sin a, sin e).
Ray order is column-major, like the firing order of a spinning lidar: all channels of column 0,
then all channels of column 1, ...; ray ``k`` is channel ``k % channels`` of column
``k // channels``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from testbed.config import load_dataclass, param, validate_fields
from testbed.errors import ConfigError


@dataclass(frozen=True)
class LidarPattern:
    """A spinning lidar's beam pattern (TOML-loadable with :func:`load_pattern`).

    Channels are evenly spaced from ``vertical_min_deg`` to ``vertical_max_deg`` (inclusive) unless
    ``vertical_angles_deg`` lists them explicitly. Columns are evenly spaced over
    ``horizontal_fov_deg`` centred on +x (a full 360 deg revolution starts at azimuth -180 deg).
    Rays start ``min_range_m`` from the sensor origin (nothing closer is seen, as on a real lidar,
    and the rays begin outside the sensor's own housing); ranges are measured from the origin.
    """

    name: str = "custom"
    channels: int = param(16, ge=1, le=1024)
    vertical_min_deg: float = param(-15.0, ge=-90.0, le=90.0)
    vertical_max_deg: float = param(15.0, ge=-90.0, le=90.0)
    vertical_angles_deg: tuple[float, ...] = ()
    columns: int = param(1800, ge=1, le=100_000, doc="azimuth samples per revolution")
    horizontal_fov_deg: float = param(360.0, gt=0.0, le=360.0)
    rate_hz: float = param(10.0, gt=0.0, doc="revolutions per second")
    max_range_m: float = param(100.0, gt=0.0)
    min_range_m: float = param(0.3, ge=0.0)

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.vertical_max_deg < self.vertical_min_deg:
            raise ConfigError("", "vertical_max_deg", "must be >= vertical_min_deg",
                              self.vertical_max_deg)
        if self.vertical_angles_deg:
            if len(self.vertical_angles_deg) != self.channels:
                raise ConfigError("", "vertical_angles_deg",
                                  f"must list exactly channels = {self.channels} angles",
                                  len(self.vertical_angles_deg))
            if any(abs(a) > 90.0 for a in self.vertical_angles_deg):
                raise ConfigError("", "vertical_angles_deg", "angles must be within +-90 deg",
                                  self.vertical_angles_deg)
        if self.min_range_m >= self.max_range_m:
            raise ConfigError("", "min_range_m", "must be < max_range_m", self.min_range_m)

    @property
    def ray_count(self) -> int:
        """Rays per scan (= per revolution)."""
        return self.channels * self.columns

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def rays_per_s(self) -> float:
        return self.ray_count * self.rate_hz

    def elevations_rad(self) -> np.ndarray:
        """Channel elevations (channels,), radians, in channel order."""
        if self.vertical_angles_deg:
            return np.radians(np.asarray(self.vertical_angles_deg, dtype=float))
        return np.radians(np.linspace(self.vertical_min_deg, self.vertical_max_deg, self.channels))

    def azimuths_rad(self) -> np.ndarray:
        """Column azimuths (columns,), radians."""
        fov = math.radians(self.horizontal_fov_deg)
        if self.horizontal_fov_deg >= 360.0:
            return -math.pi + fov * np.arange(self.columns) / self.columns
        if self.columns == 1:
            return np.zeros(1)
        return np.linspace(-fov / 2, fov / 2, self.columns)

    def directions(self) -> np.ndarray:
        """Unit ray directions (ray_count, 3) in the sensor frame, column-major (read-only)."""
        return _directions(self)

    def channel_of_ray(self) -> np.ndarray:
        """Channel index (ray_count,) int16 of every ray (read-only)."""
        return _channels(self)


@functools.lru_cache(maxsize=16)
def _directions(pattern: LidarPattern) -> np.ndarray:
    el = pattern.elevations_rad()[None, :]
    az = pattern.azimuths_rad()[:, None]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                  np.broadcast_to(np.sin(el), (az.shape[0], el.shape[1]))], axis=-1)
    d = np.ascontiguousarray(d.reshape(-1, 3))
    d.setflags(write=False)
    return d


@functools.lru_cache(maxsize=16)
def _channels(pattern: LidarPattern) -> np.ndarray:
    ch = np.tile(np.arange(pattern.channels, dtype=np.int16), pattern.columns)
    ch.setflags(write=False)
    return ch


#: Velodyne VLP-16-like: 16 channels over +-15 deg, 1800 columns (0.2 deg), 10 Hz, 100 m.
VLP16 = LidarPattern(name="vlp16", channels=16, vertical_min_deg=-15.0, vertical_max_deg=15.0,
                     columns=1800, rate_hz=10.0, max_range_m=100.0, min_range_m=0.3)

#: Ouster OS1-64-like: 64 channels over +-16.6 deg, 1024 columns, 10 Hz, 120 m.
OS1_64 = LidarPattern(name="os1_64", channels=64, vertical_min_deg=-16.6, vertical_max_deg=16.6,
                      columns=1024, rate_hz=10.0, max_range_m=120.0, min_range_m=0.3)

PRESETS: dict[str, LidarPattern] = {p.name: p for p in (VLP16, OS1_64)}


def load_pattern(spec: str | Path) -> LidarPattern:
    """A preset by name (``"vlp16"``, ``"os1_64"``) or a pattern TOML file (top-level keys are the
    :class:`LidarPattern` fields).

    Raises:
        ConfigError: unknown preset, missing/unparsable file, or invalid field (naming it).
    """
    text = str(spec)
    if text in PRESETS:
        return PRESETS[text]
    if not text.endswith(".toml"):
        raise ConfigError("", "lidar_pattern",
                          f"unknown preset (known: {', '.join(sorted(PRESETS))}) and not a .toml "
                          "file", text)
    return load_dataclass(LidarPattern, Path(text))
