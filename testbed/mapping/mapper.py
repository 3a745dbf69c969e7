"""Rolling elevation map and 3D Lambda-Field mapper (pure numpy; no pybullet).

Per scan (:meth:`LambdaFieldMapper.update`):

1. **Per-scan cell statistic.** Points are binned into the window's cells. A cell is *observed*
   in this scan when it holds at least ``k = min_points_per_cell`` points (default 2); its
   per-scan elevation is the ``k``-th highest point z. Using a high order statistic (not the mean
   or median) is what makes vertical surfaces visible: a cell containing a pole, a wall, a cone
   or a curb face holds points all the way up that surface, and its top is what a wheel hits,
   whereas a mean would dilute it with the ground points of the same cell. Taking the k-th
   instead of the 1st highest rejects up to ``k - 1`` stray points per cell and scan.
2. **Aggregation over scans: per-cell running maximum** of the per-scan statistic. Static
   obstacles seen from far away (few points, often only their lower part) or from close (their
   top above the beams) are represented by the best view so far; the max never "forgets" an
   obstacle. Range noise of sigma on a flat road moves ground points vertically by only
   ``sigma sin(beam elevation)`` (<= 0.26 sigma for +-15 deg beams, about 5 mm for 2 cm
   noise), and the running max shifts all road cells alike, so neighbour differences stay far
   below ``H_safe`` (tested with 2 cm noise). Points above ``max_height_above_sensor_m`` over the
   sensor are dropped (overhangs the robot passes under). Stored elevations are quantised to
   0.1 mm (they pass through an integer sort key).
3. **H_i** = ``max(0, max_j (elev_i - elev_j))`` over the *known* (having an elevation) cells
   among the eight neighbours: the height of cell i above its lowest known neighbour. Only the
   upper side of a discontinuity is hazardous, and that is exactly the cell holding the face:
   a cell's elevation is the top of what it contains, so a step, curb face, pole or wall lies in
   (or on the border of) the higher cell, and a wheel meets it, from below or rolling off the
   top, only when its footprint enters that cell. A symmetric ``|elev_i - elev_j|`` would also
   flag the cell at the foot of every face, doubling the hazard band (a ring of free road around
   every pole). Cells with no known neighbour have no H. (A face lying exactly on a cell
   border, with range noise, puts points in both cells; then the foot cell may be the one
   flagged: the hazard is still within one cell of the face.)
   **On sloping ground** the difference to a neighbour is taken from the local ground plane:
   ``elev_i - elev_j - g . (p_i - p_j)``, ``g`` the ground's gradient where cell i lies. A step
   facing uphill would otherwise read the slope's rise per cell too low (a 6 cm border on a
   6 deg hill: 5 cm), and one facing downhill too high. ``g`` is estimated per block of
   ``ground_block_m`` (default 1 m: 10 x 10 cells) by :mod:`testbed.mapping.ground`; a block
   whose grade is below ``min_ground_grade`` in both axes counts as level (g = 0: the paper's
   H exactly; flat worlds give the same numbers as without this). The default 0.04 (2.3 deg) is
   1.6 times the largest grade 2 cm range noise gave a level block in tests; below it, the
   slope moves H by at most 4 mm per cell.
4. **Measurement.** Every cell observed in this scan that has an H counts one measurement: safe
   (``s_i += 1``) if ``H_i < h_safe_m``, else hazardous (``h_i += 1``), with H taken from the
   aggregated map after this scan's update. A cell observed with fewer than
   ``min_known_neighbours`` (default 1) known neighbours is not measured (with none it would be
   called safe for lack of comparison: an isolated pole top seen from afar).
5. **Intensity** ``lambda_i = min((1/e) ln(1 + h_i/s_i), lambda_max) p_i``,
   ``p_i = min(|H_i|/R, 1)``; ``h_i = 0`` gives exactly 0; ``s_i = 0 < h_i`` gives
   ``lambda_max p_i`` (finite cap). Never-measured cells (``s_i + h_i = 0``) have
   ``known = False`` and ``lambda = 0``: planners must use ``known``.

Steps 1-4 touch only the observed cells (the measurement gathers their eight neighbours). The
full H and lambda arrays are recomputed lazily, once, when they are next read (array properties,
:meth:`LambdaFieldMapper.snapshot`): a scan changes elevations, and through ``p_i`` the
intensities, of cells it did not observe.

Rolling window: cell ``[iy, ix]`` is the world cell ``(gy0 + iy, gx0 + ix)`` of the global
lattice of pitch ``resolution_m`` anchored at world (0, 0), so the window origin is always a
multiple of the resolution and moving it (:meth:`recenter`) is an integer shift that keeps every
cell still inside; cells entering the window are unknown.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.mapping.config import MapperConfig
from testbed.mapping.ground import block_grades, per_cell
from testbed.mapping.snapshot import MapSnapshot

_Z_BITS = 28  # sort key = (cell << _Z_BITS) | quantised depth below the cut-off height
_Z_QUANTUM_M = 1e-4
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@dataclasses.dataclass(frozen=True)
class ScanUpdate:
    """What one :meth:`LambdaFieldMapper.update` did (counts)."""

    points_in: int
    points_used: int
    cells_observed: int
    cells_measured: int
    cells_hazardous: int


def intensity_per_m2(
    safe_count: Any,
    hazard_count: Any,
    height_diff_m: Any,
    *,
    error_area_m2: float,
    wheel_radius_m: float,
    lambda_max_per_m2: float,
) -> np.ndarray:
    """3D Lambda-Field intensity (paper eq:3D_lambda_field) with the testbed's finite handling.

    ``lambda = min((1/e) ln(1 + h/s), lambda_max) * min(|H|/R, 1)``; exactly 0 where ``h = 0``
    (including never-measured cells), ``lambda_max * p`` where ``s = 0 < h``; a NaN ``H``
    (undefined) counts as 0. Broadcasts; returns float64, always finite and >= 0.
    """
    s = np.asarray(safe_count, dtype=float)
    h = np.asarray(hazard_count, dtype=float)
    H = np.nan_to_num(np.abs(np.asarray(height_diff_m, dtype=float)), nan=0.0)
    p = np.minimum(H / wheel_radius_m, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.log1p(h / s) / error_area_m2  # s = 0 < h: +inf; s = h = 0: NaN
    lam = np.minimum(lam, lambda_max_per_m2)
    return np.where(h > 0, lam * p, 0.0)


def _shifted(arr: np.ndarray, dy: int, dx: int, fill: Any) -> np.ndarray:
    """``out[iy, ix] = arr[iy + dy, ix + dx]``, ``fill`` where that is outside ``arr``."""
    out = np.full_like(arr, fill)
    ny, nx = arr.shape
    if abs(dy) >= ny or abs(dx) >= nx:
        return out
    sy = slice(max(dy, 0), ny + min(dy, 0))
    dy_ = slice(max(-dy, 0), ny + min(-dy, 0))
    sx = slice(max(dx, 0), nx + min(dx, 0))
    dx_ = slice(max(-dx, 0), nx + min(-dx, 0))
    out[dy_, dx_] = arr[sy, sx]
    return out


class LambdaFieldMapper:
    """Elevation map + 3D Lambda-Field in a window that follows the robot (see module docstring).

    Args:
        config: the mapper parameters.
        center_xy: world position (m) the window is initially centred on.
    """

    def __init__(self, config: MapperConfig, center_xy: tuple[float, float] = (0.0, 0.0)):
        self.config = config
        ny, nx = config.shape
        self._ny, self._nx = ny, nx
        self._gx0, self._gy0 = self._anchor(*center_xy)
        # elevation padded by one NaN ring so that neighbour slices never leave the array
        self._E = np.full((ny + 2, nx + 2), np.nan)
        self._H = np.full((ny, nx), np.nan)  # NaN: no elevation or no known neighbour
        self._s = np.zeros((ny, nx), np.int64)
        self._h = np.zeros((ny, nx), np.int64)
        self._lam = np.zeros((ny, nx))
        self._dirty = False  # H and lambda are recomputed lazily (see _ensure_fields)
        w = nx + 2
        self._nb_offsets = np.array([dy * w + dx for dy, dx in _NEIGHBOURS], dtype=np.int64)
        res = config.resolution_m
        self._nb_dx = np.array([dx * res for _, dx in _NEIGHBOURS])
        self._nb_dy = np.array([dy * res for dy, _ in _NEIGHBOURS])
        self._block = max(2, round(config.ground_block_m / res))
        nby, nbx = -(-ny // self._block), -(-nx // self._block)
        self._grade_x = np.zeros((nby, nbx))
        self._grade_y = np.zeros((nby, nbx))
        self._sloped = False
        self._grade_stale = False  # the elevation moved or changed since the grade was taken
        self.scan_count = 0

    # ----------------------------------------------------------------------------- geometry
    def _anchor(self, x: float, y: float) -> tuple[int, int]:
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"window centre must be finite, got ({x!r}, {y!r})")
        res = self.config.resolution_m
        return (math.floor(x / res) - self._nx // 2, math.floor(y / res) - self._ny // 2)

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return (self._ny, self._nx)

    @property
    def origin_xy(self) -> tuple[float, float]:
        """World position (m) of the lower-left corner of cell ``[0, 0]``."""
        res = self.config.resolution_m
        return (self._gx0 * res, self._gy0 * res)

    def world_to_cell(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices ``(iy, ix)`` (int64, floor; may be outside the window)."""
        res = self.config.resolution_m
        ix = np.floor(np.asarray(x, dtype=float) / res).astype(np.int64) - self._gx0
        iy = np.floor(np.asarray(y, dtype=float) / res).astype(np.int64) - self._gy0
        return iy, ix

    def cell_center(self, iy: Any, ix: Any) -> tuple[np.ndarray, np.ndarray]:
        """World ``(x, y)`` (m) of the centres of cells ``[iy, ix]``."""
        res = self.config.resolution_m
        x = (np.asarray(ix, dtype=float) + self._gx0 + 0.5) * res
        y = (np.asarray(iy, dtype=float) + self._gy0 + 0.5) * res
        return x, y

    # ------------------------------------------------------------------------------- arrays
    @property
    def elevation_m(self) -> np.ndarray:
        """Aggregated elevation (m), NaN where the cell has none; a read-only view."""
        return self._ro(self._E[1:-1, 1:-1])

    @property
    def height_diff_m(self) -> np.ndarray:
        """H (m) >= 0, NaN where undefined (no elevation or no known neighbour); read-only."""
        self._ensure_fields()
        return self._ro(self._H)

    @property
    def lambda_(self) -> np.ndarray:
        """Intensity (1/m^2), 0 where never measured; read-only view."""
        self._ensure_fields()
        return self._ro(self._lam)

    @property
    def safe_count(self) -> np.ndarray:
        """s_i; read-only view."""
        return self._ro(self._s)

    @property
    def hazard_count(self) -> np.ndarray:
        """h_i; read-only view."""
        return self._ro(self._h)

    @property
    def known(self) -> np.ndarray:
        """True where the cell has at least one measurement (``s_i + h_i > 0``); a new array."""
        return (self._s + self._h) > 0

    @staticmethod
    def _ro(a: np.ndarray) -> np.ndarray:
        v = a.view()
        v.flags.writeable = False
        return v

    def snapshot(self) -> MapSnapshot:
        """An immutable copy; undefined H / elevation are reported as 0 (all arrays finite)."""
        self._ensure_fields()
        return MapSnapshot(
            origin_xy=self.origin_xy,
            resolution_m=self.config.resolution_m,
            lambda_=self._lam,
            height_diff_m=np.nan_to_num(self._H, nan=0.0),
            elevation_m=np.nan_to_num(self._E[1:-1, 1:-1], nan=0.0),
            safe_count=self._s,
            hazard_count=self._h,
            known=self.known,
            scan_count=self.scan_count,
            **self._grades(),
        )

    def _grades(self) -> dict[str, np.ndarray]:
        """The ground's grade per cell for a snapshot (none on level ground: the default)."""
        if not self._sloped:
            return {}
        b, shape = self._block, (self._ny, self._nx)
        return {"grade_x": per_cell(self._grade_x, b, shape),
                "grade_y": per_cell(self._grade_y, b, shape)}

    def reset(self) -> None:
        """Forget everything (keeps the window position)."""
        self._E.fill(np.nan)
        self._H.fill(np.nan)
        self._s.fill(0)
        self._h.fill(0)
        self._lam.fill(0.0)
        self._grade_x.fill(0.0)
        self._grade_y.fill(0.0)
        self._sloped = False
        self._grade_stale = False
        self._dirty = False
        self.scan_count = 0

    def seed_flat_ground(
        self, center_xy: tuple[float, float], radius_m: float, elevation_m: float = 0.0,
        gradient: tuple[float, float] = (0.0, 0.0),
    ) -> int:
        """Opt-in prior: cells (centres) within ``radius_m`` of ``center_xy`` that have no
        elevation yet become ground at ``elevation_m`` (at ``center_xy``; rising by
        ``gradient`` = (dz/dx, dz/dy), the plane the robot stands on) with one *safe*
        measurement.

        For the start of a run: a spinning lidar never sees the disk around itself (VLP-16 at
        1 m: radius ``1 / tan 15 deg = 3.7 m``), so a planner that refuses unknown cells could
        not move. Calling this states that the robot was placed on free flat ground; observed
        cells are never changed, and later scans update seeded cells like any other (running
        max, new measurements). Returns the number of cells seeded.

        Raises:
            ValueError: on a negative or non-finite radius or a non-finite elevation.
        """
        if not (math.isfinite(radius_m) and radius_m >= 0 and math.isfinite(elevation_m)
                and all(math.isfinite(g) for g in gradient)):
            raise ValueError("radius_m must be finite and >= 0, elevation_m and gradient finite")
        x, y = self.cell_center(*np.mgrid[0 : self._ny, 0 : self._nx])
        inside = np.hypot(x - center_xy[0], y - center_xy[1]) <= radius_m
        interior = self._E[1:-1, 1:-1]
        seed = inside & np.isnan(interior) & (self._s + self._h == 0)
        plane = (elevation_m + gradient[0] * (x - center_xy[0])
                 + gradient[1] * (y - center_xy[1]))
        interior[seed] = plane[seed]
        self._s[seed] += 1
        self._dirty = True
        self._grade_stale = True
        return int(seed.sum())

    # ------------------------------------------------------------------------------ moving
    def recenter(self, x: float, y: float) -> None:
        """Move the window so that it is centred on world ``(x, y)`` (integer-cell shift).

        Cells that stay inside keep all their data; cells entering are unknown. H and lambda of
        every cell are recomputed from the shifted elevation (cells at the new edges lose their
        outside neighbours).
        """
        gx0, gy0 = self._anchor(float(x), float(y))
        dx, dy = gx0 - self._gx0, gy0 - self._gy0
        if dx == 0 and dy == 0:
            return
        self._E[1:-1, 1:-1] = _shifted(self._E[1:-1, 1:-1], dy, dx, np.nan)
        self._s = _shifted(self._s, dy, dx, 0)
        self._h = _shifted(self._h, dy, dx, 0)
        self._lam = _shifted(self._lam, dy, dx, 0.0)
        self._gx0, self._gy0 = gx0, gy0
        self._dirty = True
        self._grade_stale = True

    # ------------------------------------------------------------------------------ update
    def update(
        self,
        points_world: Any,
        sensor_origin: Any,
        robot_xy: tuple[float, float] | None = None,
    ) -> ScanUpdate:
        """Integrate one scan.

        Args:
            points_world: ``(N, 3)`` hit points in the world frame (m), float32 or float64;
                non-finite points and points outside the window are ignored.
            sensor_origin: ``(3,)`` sensor position in the world frame (m).
            robot_xy: if given, the window is first recentred on it.

        Raises:
            ValueError: on a wrongly shaped cloud or a non-finite sensor origin.
        """
        pts = np.asarray(points_world)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {pts.shape}")
        if pts.dtype not in (np.float32, np.float64):
            pts = pts.astype(np.float64)
        origin = np.asarray(sensor_origin, dtype=float).reshape(-1)
        if origin.size != 3 or not np.all(np.isfinite(origin)):
            raise ValueError(f"sensor_origin must be 3 finite numbers, got {sensor_origin!r}")
        if robot_xy is not None:
            self.recenter(*robot_xy)
        self.scan_count += 1
        cfg = self.config
        ny, nx = self._ny, self._nx
        n_in = pts.shape[0]
        inv = 1.0 / cfg.resolution_m
        x0, y0 = self.origin_xy
        z_top = float(origin[2]) + cfg.max_height_above_sensor_m
        z_low = z_top - 0.99 * (1 << _Z_BITS) * _Z_QUANTUM_M

        # ---- bin: all per-point work is a handful of vectorised passes
        fx = (pts[:, 0] - x0) * inv
        fy = (pts[:, 1] - y0) * inv
        z = pts[:, 2]
        ok = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny) & (z <= z_top) & (z > z_low)
        sel = np.flatnonzero(ok)
        n_used = sel.size
        if n_used == 0:
            return ScanUpdate(n_in, 0, 0, 0, 0)
        cell = fy[sel].astype(np.int64) * nx + fx[sel].astype(np.int64)
        depth = ((z_top - z[sel]) * (1.0 / _Z_QUANTUM_M)).astype(np.int64)
        key = np.sort((cell << _Z_BITS) | depth)  # per cell: highest point first

        # ---- per-cell k-th highest point
        k = cfg.min_points_per_cell
        cells_sorted = key >> _Z_BITS
        starts = np.flatnonzero(cells_sorted[1:] != cells_sorted[:-1]) + 1
        starts = np.concatenate(([0], starts))
        counts = np.diff(starts, append=n_used)
        keep = counts >= k
        first = starts[keep]
        c_obs = cells_sorted[first]
        if c_obs.size == 0:
            return ScanUpdate(n_in, n_used, 0, 0, 0)
        depth_k = key[first + (k - 1)] & ((1 << _Z_BITS) - 1)
        z_obs = z_top - (depth_k + 0.5) * _Z_QUANTUM_M
        iy = c_obs // nx
        ix = c_obs - iy * nx

        # ---- running max of elevation (padded array)
        E_flat = self._E.reshape(-1)
        pidx = (iy + 1) * (nx + 2) + ix + 1
        E_flat[pidx] = np.fmax(E_flat[pidx], z_obs)  # fmax: a NaN (first visit) is replaced

        # ---- H of the observed cells from the aggregated map (gather the 8 neighbours)
        self._update_ground_grade()
        nb = E_flat[pidx[:, None] + self._nb_offsets]
        np.subtract(E_flat[pidx][:, None], nb, out=nb)  # elev_i - elev_j
        if self._sloped:
            b = self._block
            gx = self._grade_x[iy // b, ix // b]
            gy = self._grade_y[iy // b, ix // b]
            nb += np.outer(gx, self._nb_dx) + np.outer(gy, self._nb_dy)  # + g . (p_j - p_i)
        H_obs = np.fmax.reduce(nb, axis=1)  # NaN only if no neighbour is known
        np.maximum(H_obs, 0.0, out=H_obs)  # (keeps NaN)
        measured = H_obs == H_obs
        if cfg.min_known_neighbours > 1:
            measured &= (nb == nb).sum(axis=1) >= cfg.min_known_neighbours
            H_obs = np.where(measured, H_obs, np.nan)
        hazardous = H_obs >= cfg.h_safe_m
        self._s.reshape(-1)[c_obs] += measured & ~hazardous
        self._h.reshape(-1)[c_obs] += hazardous
        self._dirty = True
        return ScanUpdate(n_in, n_used, int(c_obs.size), int(measured.sum()), int(hazardous.sum()))

    # ----------------------------------------------------------------------------- helpers
    def _update_ground_grade(self) -> None:
        """The ground's grade per block (:func:`testbed.mapping.ground.block_grades`):
        ``_grade_x``, ``_grade_y`` and ``_sloped`` (some block is not level)."""
        cfg = self.config
        self._grade_x, self._grade_y = block_grades(
            self._E[1:-1, 1:-1], cfg.resolution_m, self._block, cfg.min_ground_grade)
        self._sloped = bool(np.any(self._grade_x) or np.any(self._grade_y))
        self._grade_stale = False

    def _ensure_fields(self) -> None:
        """Recompute H and lambda on the whole window if the map changed since last time."""
        if not self._dirty:
            return
        if self._grade_stale:
            self._update_ground_grade()
        cfg = self.config
        E = self._E
        ny, nx = self._ny, self._nx
        centre = E[1:-1, 1:-1]
        out = np.full((ny, nx), np.nan)
        d = np.empty_like(out)
        res = cfg.resolution_m
        if self._sloped:
            b = self._block
            gx = per_cell(self._grade_x, b, (ny, nx)) * res
            gy = per_cell(self._grade_y, b, (ny, nx)) * res
        for dy, dx in _NEIGHBOURS:
            np.subtract(centre, E[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx], out=d)
            if self._sloped:
                d += dx * gx + dy * gy
            np.fmax(out, d, out=out)  # fmax ignores NaN (unknown neighbour)
        np.maximum(out, 0.0, out=out)  # (keeps NaN)
        self._H = out
        self._lam = intensity_per_m2(
            self._s,
            self._h,
            out,
            error_area_m2=cfg.error_area_m2,
            wheel_radius_m=cfg.wheel_radius_m,
            lambda_max_per_m2=cfg.lambda_max_per_m2,
        )
        self._dirty = False
