"""An immutable copy of the Lambda-Field map, handed to planners and loggers.

Grid convention (team rule): arrays of shape ``(ny, nx)`` indexed ``[iy, ix]``; cell ``(0, 0)``
has its lower-left corner at ``origin_xy``; cell ``[iy, ix]`` covers
``[x0 + ix res, x0 + (ix + 1) res) x [y0 + iy res, y0 + (iy + 1) res)`` in the world frame.

Never-measured cells have ``known = False``, ``lambda_ = 0`` and zero counts; so that every array
is finite, ``height_diff_m`` and ``elevation_m`` are 0 wherever they are undefined (no elevation
yet, or no known neighbour). A planner MUST consult ``known`` (or ``PathRisk.enters_unknown``) to
tell unknown from safe.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

_ARRAYS = ("lambda_", "height_diff_m", "elevation_m", "safe_count", "hazard_count", "known",
           "grade_x", "grade_y")
_OPTIONAL = ("grade_x", "grade_y")  # zeros when not given (level ground)
_DTYPES: dict[str, Any] = {"safe_count": np.int64, "hazard_count": np.int64, "known": bool}


def _frozen(name: str, value: Any, shape: tuple[int, ...], take: bool = False) -> np.ndarray:
    """Field ``name`` as a read-only array of its dtype and ``shape`` (ValueError otherwise): a
    copy, or with ``take`` the array itself when it is already read-only and of that dtype."""
    dtype = _DTYPES.get(name, np.float64)
    if (take and isinstance(value, np.ndarray) and value.dtype == dtype
            and not value.flags.writeable):
        arr = value
    else:
        arr = np.array(value, dtype=dtype, copy=True)
        arr.flags.writeable = False
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


@functools.lru_cache(maxsize=8)
def _level(shape: tuple[int, ...]) -> np.ndarray:
    """A read-only zero grade of ``shape``, shared (snapshots of one shape are many)."""
    zeros = np.zeros(shape)
    zeros.flags.writeable = False
    return zeros


def handed_over(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only, for :meth:`MapSnapshot.derive` to take without a copy: the caller
    gives the array up (keeps no writable reference to it or to its base)."""
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class MapSnapshot:
    """Frozen Lambda-Field map; all arrays are read-only copies of shape ``(ny, nx)``.

    Attributes:
        origin_xy: world position (x, y) [m] of the lower-left corner of cell ``[0, 0]``.
        resolution_m: cell edge length [m]; the cell area is ``resolution_m ** 2``.
        lambda_: intensity [1/m^2] (float64, finite, >= 0).
        height_diff_m: H, the height above the lowest known of the eight neighbours [m] (>= 0).
        elevation_m: aggregated cell elevation (world z) [m].
        safe_count, hazard_count: the s_i and h_i measurement counts (int64).
        known: True where the cell has at least one safe/hazardous measurement.
        scan_count: number of scans integrated so far.
        grade_x, grade_y: the local ground's grade dz/dx, dz/dy under each cell, the plane H
            is measured from (:mod:`testbed.mapping.ground`); 0 on level ground (default).
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    lambda_: np.ndarray
    height_diff_m: np.ndarray
    elevation_m: np.ndarray
    safe_count: np.ndarray
    hazard_count: np.ndarray
    known: np.ndarray
    scan_count: int = 0
    grade_x: np.ndarray | None = None
    grade_y: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"resolution_m must be finite and > 0, got {self.resolution_m!r}")
        ox, oy = (float(v) for v in self.origin_xy)
        object.__setattr__(self, "origin_xy", (ox, oy))
        shape = np.shape(self.lambda_)
        if len(shape) != 2:
            raise ValueError(f"lambda_ must be 2-D (ny, nx), got shape {shape}")
        for name in _OPTIONAL:
            if getattr(self, name) is None:
                object.__setattr__(self, name, _level(shape))
        for name in _ARRAYS:
            object.__setattr__(self, name, _frozen(name, getattr(self, name), shape,
                                                   take=name in _OPTIONAL))

    def derive(
        self, *, origin_xy: tuple[float, float] | None = None, **arrays: np.ndarray
    ) -> MapSnapshot:
        """This snapshot with ``origin_xy`` and some of its arrays replaced (planners' derived
        views make several a control step; the constructor would copy all six arrays each time).

        Arrays not given are shared: they are read-only. A given array that is read-only and
        of its field's dtype is taken as it is - the caller hands it over and keeps no writable
        reference to it (see :func:`handed_over`); any other is copied, as the constructor does.
        The arrays must all have one 2-D shape (ValueError otherwise).
        """
        unknown = set(arrays) - set(_ARRAYS)
        if unknown:
            raise TypeError(f"derive() got unknown arrays {sorted(unknown)}")
        out = object.__new__(MapSnapshot)
        xy = self.origin_xy if origin_xy is None else tuple(float(v) for v in origin_xy)
        object.__setattr__(out, "origin_xy", xy)
        object.__setattr__(out, "resolution_m", self.resolution_m)
        object.__setattr__(out, "scan_count", self.scan_count)
        shape = np.shape(arrays.get("lambda_", self.lambda_))
        if len(shape) != 2:
            raise ValueError(f"lambda_ must be 2-D (ny, nx), got shape {shape}")
        for name in _ARRAYS:
            arr = arrays.get(name)
            if arr is None:
                arr = getattr(self, name)  # read-only: shared
                if name in _OPTIONAL and arr.shape != shape:
                    arr = _level(shape)  # a map of another shape: its grade not given
            object.__setattr__(out, name, _frozen(name, arr, shape, take=True))
        return out

    def window(self, rows: slice, cols: slice) -> MapSnapshot:
        """The cells ``[rows, cols]`` (slices with steps of 1) as a snapshot of their own, its
        origin at the window's corner; the arrays are views of this one's (read-only)."""
        res = self.resolution_m
        return self.derive(
            origin_xy=(self.origin_xy[0] + (cols.start or 0) * res,
                       self.origin_xy[1] + (rows.start or 0) * res),
            **{name: getattr(self, name)[rows, cols] for name in _ARRAYS})

    def __reduce__(self) -> tuple:
        # through the constructor, so that an unpickled snapshot is read-only too
        first = [getattr(self, name) for name in _ARRAYS if name not in _OPTIONAL]
        return (MapSnapshot, (self.origin_xy, self.resolution_m, *first, self.scan_count,
                              self.grade_x, self.grade_y))

    @property
    def level(self) -> bool:
        """True when the ground is level under every cell (both grades 0 everywhere)."""
        return not (np.any(self.grade_x) or np.any(self.grade_y))

    @classmethod
    def synthetic(
        cls,
        lambda_: Any,
        height_diff_m: Any,
        *,
        resolution_m: float = 0.1,
        origin_xy: tuple[float, float] = (0.0, 0.0),
        known: Any = None,
        elevation_m: Any = None,
        grade_x: Any = None,
        grade_y: Any = None,
    ) -> MapSnapshot:
        """A hand-built snapshot (tests, planners' unit tests): counts are zero, ``known``
        defaults to all True, ``elevation_m`` and the grades to zeros."""
        lam = np.asarray(lambda_, dtype=float)
        zeros = np.zeros(lam.shape)
        return cls(
            origin_xy=origin_xy,
            resolution_m=resolution_m,
            lambda_=lam,
            height_diff_m=np.broadcast_to(np.asarray(height_diff_m, dtype=float), lam.shape),
            elevation_m=zeros if elevation_m is None else elevation_m,
            safe_count=zeros.astype(np.int64),
            hazard_count=zeros.astype(np.int64),
            known=np.ones(lam.shape, bool) if known is None else known,
            grade_x=grade_x, grade_y=grade_y,
        )

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return self.lambda_.shape  # type: ignore[return-value]

    @property
    def cell_area_m2(self) -> float:
        """``da = resolution_m ** 2`` [m^2]."""
        return self.resolution_m * self.resolution_m

    @property
    def extent_xy(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the window [m]."""
        ny, nx = self.shape
        x0, y0 = self.origin_xy
        return (x0, x0 + nx * self.resolution_m, y0, y0 + ny * self.resolution_m)

    def world_to_cell(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Integer cell indices ``(iy, ix)`` containing world points (broadcast, floor).

        Indices may lie outside the window; check them with :meth:`inside`.
        """
        x0, y0 = self.origin_xy
        ix = np.floor((np.asarray(x, dtype=float) - x0) / self.resolution_m).astype(np.int64)
        iy = np.floor((np.asarray(y, dtype=float) - y0) / self.resolution_m).astype(np.int64)
        return iy, ix

    def inside(self, iy: Any, ix: Any) -> np.ndarray:
        """Boolean mask: which ``(iy, ix)`` are within the window."""
        ny, nx = self.shape
        iy = np.asarray(iy)
        ix = np.asarray(ix)
        return (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)

    def known_at(self, x: Any, y: Any) -> np.ndarray:
        """Boolean mask (broadcast shape of ``x``, ``y``): which world points lie in a known
        cell of the window (False outside it)."""
        iy, ix = self.world_to_cell(x, y)
        inside = self.inside(iy, ix)
        out = np.zeros(inside.shape, bool)
        out[inside] = np.asarray(self.known)[iy[inside], ix[inside]]
        return out

    def cell_center(self, iy: Any, ix: Any) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates ``(x, y)`` [m] of the centres of cells ``[iy, ix]`` (broadcast)."""
        x0, y0 = self.origin_xy
        x = x0 + (np.asarray(ix, dtype=float) + 0.5) * self.resolution_m
        y = y0 + (np.asarray(iy, dtype=float) + 0.5) * self.resolution_m
        return x, y

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Meshgrids ``(X, Y)`` of all cell centres, each of shape ``(ny, nx)``."""
        ny, nx = self.shape
        iy, ix = np.mgrid[0:ny, 0:nx]
        return self.cell_center(iy, ix)

    def value_at(self, name: str, x: Any, y: Any, outside: float = 0.0) -> np.ndarray:
        """Values of array ``name`` (e.g. ``"lambda_"``) at world points; ``outside`` off-window."""
        if name not in _ARRAYS:
            raise ValueError(f"unknown array {name!r}; one of {', '.join(_ARRAYS)}")
        arr = getattr(self, name)
        iy, ix = self.world_to_cell(x, y)
        ok = self.inside(iy, ix)
        out = np.full(np.shape(ok), outside, dtype=float)
        out[ok] = arr[iy[ok], ix[ok]]
        return out
