"""Map fields for the NMPC: numpy preparation of a local crop and its smooth CasADi evaluation.

The solver sees three fields on a square crop of the Lambda-Field snapshot centred on the robot
(``n x n`` cells, aligned with the snapshot's grid), stacked as one parameter vector of
``N_FIELDS * n * n`` control points:

0. ``lambda`` spread by a mass-preserving ``(2b+1)^2`` box filter (so that sample points a
   sub-step apart cannot straddle a thin hazard) and capped at ``lambda_cap_per_m2`` (a cell
   with ``da * lambda >= 5`` already has ``K ~ 1``; the cap keeps derivatives of a sane size),
1. ``H`` capped at the wheel radius (``r`` saturates there) and dilated by a ``(2d+1)^2`` max
   filter, so that the smooth field is never below the true ``H`` of the cell it is evaluated in
   (the spline is a convex combination of the control points within two cells),
2. ``blocked`` in {0, 1}: unknown, forbidden, off-window or non-finite cells (and, at a 0 J
   threshold, every cell with ``lambda > 0``).

Each field is a uniform bicubic B-spline whose control point ``[iy, ix]`` sits at the centre of
crop cell ``[iy, ix]``. It is C2, non-negative where the control points are, exactly 0 farther
than two cells from any non-zero control point, and it is evaluated with CasADi *parametric
indexing* (``C[idx]`` with a symbolic index): the 4 x 4 control points around a point are
gathered, and only the cubic basis weights depend on the point. This is cheap at any map size,
unlike ``casadi.bspline`` with parametric coefficients, whose derivatives cost O(map size) per
point (measured: 0.2 s for the Jacobian at 400 points on a 104 x 104 x 3 map).

Crop frame ("local"): world coordinates minus the crop origin (lower-left corner of crop cell
``[0, 0]``); no rotation.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np
from scipy.ndimage import maximum_filter, uniform_filter

from testbed.mapping.snapshot import MapSnapshot

N_FIELDS = 3
LAMBDA, HEIGHT, BLOCKED = 0, 1, 2


def cubic_basis(t: Any) -> tuple[Any, Any, Any, Any]:
    """Uniform cubic B-spline weights of the four control points around fraction ``t`` in [0, 1).

    Works on floats, numpy arrays, ``casadi.SX`` and ``casadi.MX``; the weights sum to 1.
    """
    t2 = t * t
    t3 = t2 * t
    return (
        (1.0 - t) * (1.0 - t) * (1.0 - t) / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    )


def spline_base(px: Any, py: Any, n: int, res: float, floor: Any = np.floor) -> tuple:
    """Base control index ``(iu, iv)`` (clamped to [1, n-3]) and fractions ``(tu, tv)``.

    ``px, py`` are local coordinates [m]; control point ``i`` is at ``(i + 0.5) res``.
    """
    u = px / res - 0.5
    v = py / res - 0.5
    if floor is np.floor:
        iu = np.clip(np.floor(u), 1, n - 3)
        iv = np.clip(np.floor(v), 1, n - 3)
    else:
        iu = ca.fmin(ca.fmax(ca.floor(u), 1), n - 3)
        iv = ca.fmin(ca.fmax(ca.floor(v), 1), n - 3)
    return iu, iv, u - iu, v - iv


def gather_indices(iu: Any, iv: Any, n: int) -> list[Any]:
    """The 16 flat control-point indices ``(iv - 1 + b) * n + (iu - 1 + a)``, a-major."""
    return [(iv - 1 + b) * n + (iu - 1 + a) for a in range(4) for b in range(4)]


def combine(tu: Any, tv: Any, vals: list[Any]) -> Any:
    """Spline value from the 16 gathered control points (order of :func:`gather_indices`)."""
    bu = cubic_basis(tu)
    bv = cubic_basis(tv)
    acc = 0
    k = 0
    for a in range(4):
        for b in range(4):
            acc = acc + bu[a] * bv[b] * vals[k]
            k += 1
    return acc


def evaluate_numpy(coeffs: np.ndarray, px: np.ndarray, py: np.ndarray, res: float) -> np.ndarray:
    """The same spline in numpy: ``coeffs (F, n, n)`` at local points -> ``(F,) + px.shape``."""
    n = coeffs.shape[-1]
    iu, iv, tu, tv = spline_base(np.asarray(px, float), np.asarray(py, float), n, res)
    idx = gather_indices(iu.astype(np.int64), iv.astype(np.int64), n)
    flat = coeffs.reshape(coeffs.shape[0], -1)
    return np.stack([combine(tu, tv, [flat[f][i] for i in idx]) for f in range(flat.shape[0])])


@dataclasses.dataclass(frozen=True, eq=False)
class FieldCrop:
    """The solver's view of the map around the robot.

    Attributes:
        origin_xy: world position of the crop's lower-left corner [m] (local frame origin).
        resolution_m: cell size [m].
        coeffs: ``(N_FIELDS, n, n)`` control points, indexed ``[field, iy, ix]``.
        nonfinite_cells: number of NaN/inf cells of the snapshot inside the crop.
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    coeffs: np.ndarray
    nonfinite_cells: int

    @property
    def size(self) -> int:
        return int(self.coeffs.shape[-1])

    def parameter(self) -> np.ndarray:
        """Flat control points in the solver's layout ``field * n * n + iy * n + ix``."""
        return self.coeffs.reshape(-1)


def prepare_crop(
    snapshot: MapSnapshot,
    center_xy: tuple[float, float],
    n: int,
    *,
    forbidden: np.ndarray | None,
    lambda_cap_per_m2: float,
    height_cap_m: float,
    dilate_cells: int,
    block_hazards: bool,
    blur_cells: int = 0,
) -> FieldCrop:
    """Crop ``n x n`` cells of ``snapshot`` around ``center_xy`` and build the three fields.

    Cells of the crop outside the snapshot are blocked. Non-finite ``lambda_``/``H`` cells are
    blocked and counted. ``forbidden`` (same shape as the snapshot, True = may not be entered)
    is optional.
    """
    res = snapshot.resolution_m
    ny, nx = snapshot.shape
    x0, y0 = snapshot.origin_xy
    cx = int(np.floor((center_xy[0] - x0) / res)) - n // 2
    cy = int(np.floor((center_xy[1] - y0) / res)) - n // 2
    lam = np.zeros((n, n))
    hgt = np.zeros((n, n))
    blk = np.ones((n, n))
    # overlap of the crop [cy, cy+n) x [cx, cx+n) with the window
    sy0, sy1 = max(cy, 0), min(cy + n, ny)
    sx0, sx1 = max(cx, 0), min(cx + n, nx)
    nonfinite = 0
    if sy0 < sy1 and sx0 < sx1:
        win = (slice(sy0, sy1), slice(sx0, sx1))
        dst = (slice(sy0 - cy, sy1 - cy), slice(sx0 - cx, sx1 - cx))
        l_src = np.asarray(snapshot.lambda_[win], float)
        h_src = np.abs(np.asarray(snapshot.height_diff_m[win], float))
        ok = np.isfinite(l_src) & np.isfinite(h_src)
        nonfinite = int((~ok).sum())
        known = np.asarray(snapshot.known[win], bool) & ok
        if forbidden is not None:
            known &= ~np.asarray(forbidden, bool)[win]
        l_src = np.where(ok, l_src, 0.0)
        lam[dst] = l_src
        hgt[dst] = np.where(ok, np.minimum(h_src, height_cap_m), 0.0)
        free = known & ~((l_src > 0.0) if block_hazards else False)
        blk[dst] = np.where(free, 0.0, 1.0)
    if dilate_cells > 0:
        hgt = maximum_filter(hgt, size=2 * dilate_cells + 1, mode="nearest")
    if blur_cells > 0:
        # spread lambda (mass-preserving) so that samples a sub-step apart cannot straddle a
        # thin hazard, then cap
        lam = uniform_filter(lam, size=2 * blur_cells + 1, mode="constant")
    lam = np.minimum(lam, lambda_cap_per_m2)
    coeffs = np.stack((lam, hgt, blk))
    return FieldCrop(
        origin_xy=(x0 + cx * res, y0 + cy * res),
        resolution_m=res,
        coeffs=coeffs,
        nonfinite_cells=nonfinite,
    )


def gather_mx(C: ca.MX, idx: ca.MX, n: int) -> ca.MX:
    """Gather the control points of every field at flat indices ``idx`` (a column).

    Returns ``N_FIELDS * len(idx)`` values, field-major.
    """
    return ca.vertcat(*[C[idx + f * n * n] for f in range(N_FIELDS)])
