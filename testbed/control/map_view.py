"""The planner's view of the map: what a planner may assume about cells the lidar never saw.

Both functions are conservative completions of a :class:`~testbed.mapping.MapSnapshot` for the
NMPC and its exact check; the mapper's own arrays are never changed. Pure numpy.

- :func:`fill_small_holes`: isolated unobserved cells between lidar rings (after the gaps).
- :func:`fill_occlusion_gaps`: short unobserved runs between two observed cells on a grid line,
  such as the shadow a speed bump casts on the road right behind it. A roof lidar at 1 m never
  sees the 0.3-0.4 m of road behind a 9 cm bump (the lowest ring grazes the bump's top there),
  and the car has to cross those cells to get over the bump at all.

Assumption, stated because it is what makes the fill conservative: there is no unobserved
negative obstacle (a hole) shorter than the gap limit. A gap is filled with the worst of what
bounds it: the higher intensity and H of the two observed cells at its ends, and, when those two
differ in elevation by at least ``h_safe_m``, a hazard of that height measured with certainty.
A filled cell takes the elevation of its higher bound (the higher gap end, the highest known
neighbour), so that later fills compare real heights: the mapper reports 0 m where it has no
elevation, which on a raised platform made every hole next to a filled cell a 12 cm step.

On sloping ground elevations are compared along the ground's plane (the snapshot's
``grade_x``, ``grade_y``, the plane the mapper measures H from): the ends of a gap behind a bump
on a hill differ by the bump's border less (or plus) the hill's rise over the gap, which on a
6 deg hill took a 6 cm border below H_safe; a filled cell's elevation is its higher end's,
carried along the plane.

:func:`fill_window` does both, in that order, on a window of the map (the planner's): one
compiled pass with numba.

With numba importable, both run as compiled cell loops
(:mod:`testbed.control.map_view_kernels`) that give the same arrays as the numpy code here
(``use_numba=False`` selects the numpy code; the tests compare the two).
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np

from testbed.compiled import readonly, use_kernels
from testbed.mapping.snapshot import MapSnapshot, handed_over

_kernels: ModuleType | None
try:  # numba is optional: without it the numpy code runs
    from testbed.control import map_view_kernels as _kernels
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _kernels = None


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel a control step calls now, on a tiny
    map, so that the first control step does not pay for it (about 3 s of CPU on a fresh
    install). That is :func:`fill_window` only (the planner, the route layer and the shield
    fill windows); the whole-map fills' kernels are compiled where they are first called
    (tests, scripts): warming them too cost a cold run ~2.5 s of CPU for nothing."""
    if _kernels is None:
        return
    known = np.ones((6, 6), bool)
    known[2:4, 2:4] = False
    snap = MapSnapshot.synthetic(np.zeros((6, 6)), 0.0, known=known)
    rule = {"h_safe_m": 0.05, "wheel_radius_m": 0.25, "lambda_max_per_m2": 1.0}
    fill_window(snap, (slice(1, 5), slice(0, 6)), max_gap_m=0.2, **rule)


def covering_window(snapshot: MapSnapshot, x: np.ndarray, y: np.ndarray, max_gap_m: float
                    ) -> tuple[slice, slice] | None:
    """The window of cells to fill so that every cell in the bounding box of the points
    ``(x, y)`` is filled as on the whole map: that box widened by the farthest a fill can reach
    (an occlusion gap of ``max_gap_m`` and its two ends, two hole passes), clipped to the map;
    None when nothing of it is on the map."""
    res = snapshot.resolution_m
    reach = math.ceil(max_gap_m / res) + 4  # cells
    iy, ix = snapshot.world_to_cell(np.ravel(x), np.ravel(y))
    ny, nx = snapshot.shape
    y0, y1 = max(int(iy.min()) - reach, 0), min(int(iy.max()) + reach + 1, ny)
    x0, x1 = max(int(ix.min()) - reach, 0), min(int(ix.max()) + reach + 1, nx)
    if y0 >= y1 or x0 >= x1:
        return None
    return slice(y0, y1), slice(x0, x1)


def fill_window(
    snapshot: MapSnapshot,
    window: tuple[slice, slice],
    *,
    max_gap_m: float,
    h_safe_m: float,
    wheel_radius_m: float,
    lambda_max_per_m2: float,
    use_numba: bool | None = None,
) -> MapSnapshot:
    """``snapshot`` with the occlusion gaps and then the small holes of ``window`` (a pair
    of slices with steps of 1) filled as :func:`fill_occlusion_gaps` and
    :func:`fill_small_holes` fill them on that window; lambda, H and known change there, the
    rest is the snapshot's. The same snapshot when nothing is filled. With numba, one
    compiled pass (no intermediate snapshots); the same arrays."""
    rule = {"h_safe_m": h_safe_m, "wheel_radius_m": wheel_radius_m,
            "lambda_max_per_m2": lambda_max_per_m2}
    ys, xs = window
    y0, y1, x0, x1 = ys.start, ys.stop, xs.start, xs.stop
    if _use_kernels(use_numba):
        assert _kernels is not None
        max_gap_cells = int(np.floor(max_gap_m / snapshot.resolution_m + 1e-9))
        rise_x, rise_y = _rises(snapshot)
        changed, lam, hgt, known = _kernels.fill_window(
            readonly(snapshot.known, bool), readonly(snapshot.lambda_, float),
            readonly(snapshot.height_diff_m, float), readonly(snapshot.elevation_m, float),
            rise_x, rise_y, y0, y1, x0, x1, max_gap_cells, h_safe_m, wheel_radius_m,
            lambda_max_per_m2, _HOLE_NEIGHBOURS, _HOLE_PASSES)
        if not changed:
            return snapshot
        return snapshot.derive(lambda_=handed_over(lam), height_diff_m=handed_over(hgt),
                               known=handed_over(known))
    # views of the snapshot's read-only arrays: shared, not copied
    part = snapshot.window(ys, xs)
    # gaps first: a hole on a step must get the step, not its neighbours' flat values
    filled = fill_small_holes(
        fill_occlusion_gaps(part, max_gap_m=max_gap_m, use_numba=False, **rule),
        use_numba=False, **rule)
    if filled is part:
        return snapshot
    out = {}
    for name in ("lambda_", "height_diff_m", "known"):
        full = np.array(getattr(snapshot, name))
        full[y0:y1, x0:x1] = getattr(filled, name)
        out[name] = handed_over(full)
    return snapshot.derive(**out)


def _use_kernels(use_numba: bool | None) -> bool:
    return use_kernels(use_numba, _kernels is not None)


def _rises(snapshot: MapSnapshot) -> tuple[np.ndarray, np.ndarray]:
    """The ground's rise per cell along x and y under each cell (m), read-only C arrays."""
    res = snapshot.resolution_m
    if snapshot.level:  # the snapshot's shared zeros: nothing to multiply
        zero = readonly(snapshot.grade_x, float)
        return zero, zero
    return (readonly(np.asarray(snapshot.grade_x) * res, float),
            readonly(np.asarray(snapshot.grade_y) * res, float))


_HOLE_NEIGHBOURS = 5  # fill_small_holes' defaults, used by fill_window
_HOLE_PASSES = 2


def fill_small_holes(
    snapshot: MapSnapshot,
    *,
    h_safe_m: float,
    wheel_radius_m: float,
    lambda_max_per_m2: float,
    min_known_neighbours: int = _HOLE_NEIGHBOURS,
    passes: int = _HOLE_PASSES,
    use_numba: bool | None = None,
) -> MapSnapshot:
    """Never-observed cells with at least ``min_known_neighbours`` known 8-neighbours become
    known, with the largest lambda and H of those neighbours, and - when the neighbours'
    elevations differ by at least ``h_safe_m`` (the hole is on a step: a border's foot, the
    drop behind a bump) - H at least that difference, measured hazardous with certainty
    (``lambda_max * min(H / R, 1)``), as :func:`fill_occlusion_gaps` does.

    A 16-channel lidar leaves isolated unobserved cells between its rings and where a cell got
    fewer than ``min_points_per_cell`` returns; an obstacle there would be hit by the
    neighbouring beams too. Larger unknown areas (occlusions, the far field) stay unknown.
    """
    known = np.asarray(snapshot.known, bool)
    if known.all():
        return snapshot
    lam = np.asarray(snapshot.lambda_, float).copy()
    hgt = np.asarray(snapshot.height_diff_m, float).copy()
    elev = np.asarray(snapshot.elevation_m, float).copy()
    known = known.copy()
    rise_x, rise_y = _rises(snapshot)
    if _use_kernels(use_numba):
        assert _kernels is not None
        if not _kernels.small_holes(known, lam, hgt, elev, rise_x, rise_y, h_safe_m,
                                    wheel_radius_m, lambda_max_per_m2, min_known_neighbours,
                                    passes):
            return snapshot
        return _filled(snapshot, lam, hgt, elev, known)
    ny, nx = known.shape
    for _ in range(passes):
        kp = np.pad(known, 1)
        lp = np.pad(np.where(known, lam, 0.0), 1)
        hp = np.pad(np.where(known, hgt, 0.0), 1)
        zhi = np.pad(np.where(known, elev, -np.inf), 1, constant_values=-np.inf)
        zlo = np.pad(np.where(known, elev, np.inf), 1, constant_values=np.inf)
        count = np.zeros(known.shape, int)
        lmax = np.zeros(known.shape)
        hmax = np.zeros(known.shape)
        top = np.full(known.shape, -np.inf)
        bottom = np.full(known.shape, np.inf)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                sl = (slice(1 + dy, 1 + dy + ny), slice(1 + dx, 1 + dx + nx))
                count += kp[sl]
                lmax = np.maximum(lmax, lp[sl])
                hmax = np.maximum(hmax, hp[sl])
                along = rise_x * dx + rise_y * dy  # the plane's rise to that neighbour
                top = np.maximum(top, zhi[sl] - along)
                bottom = np.minimum(bottom, zlo[sl] - along)
        fill = ~known & (count >= min_known_neighbours)
        if not fill.any():
            break
        step = np.where(fill, top - bottom, 0.0)
        certain = lambda_max_per_m2 * np.minimum(step / wheel_radius_m, 1.0)
        lmax = np.where(step >= h_safe_m, np.maximum(lmax, certain), lmax)
        hmax = np.maximum(hmax, step)
        lam[fill], hgt[fill] = lmax[fill], hmax[fill]
        elev[fill] = top[fill]  # the next pass (and the caller) sees the higher neighbour
        known |= fill
    return _filled(snapshot, lam, hgt, elev, known)


def _gap_brackets(known: np.ndarray, max_gap_cells: int) -> tuple[np.ndarray, ...]:
    """Along axis 1: for every unknown cell in a run of at most ``max_gap_cells`` unknown cells
    with known cells at both ends, the column indices of those two ends.

    Returns ``(fill, left, right)``: a bool mask and two int arrays (valid where ``fill``).
    """
    nx = known.shape[1]
    cols = np.broadcast_to(np.arange(nx), known.shape)
    left = np.maximum.accumulate(np.where(known, cols, -1), axis=1)
    right = np.minimum.accumulate(np.where(known, cols, nx)[:, ::-1], axis=1)[:, ::-1]
    fill = ~known & (left >= 0) & (right < nx) & (right - left - 1 <= max_gap_cells)
    return fill, np.clip(left, 0, nx - 1), np.clip(right, 0, nx - 1)


def fill_occlusion_gaps(
    snapshot: MapSnapshot,
    *,
    max_gap_m: float,
    h_safe_m: float,
    wheel_radius_m: float,
    lambda_max_per_m2: float,
    use_numba: bool | None = None,
) -> MapSnapshot:
    """Unknown runs of at most ``max_gap_m`` along a grid row or column, with observed cells at
    both ends, become known with the worst of their two ends (see the module docstring).

    For each filled cell: ``lambda`` = the larger end intensity, ``H`` = the larger of the end
    H values and of the elevation step ``|z_a - z_b|`` between the ends; if that step is at least
    ``h_safe_m`` the intensity is at least ``lambda_max_per_m2 * min(step / R, 1)`` (the mapper's
    value for a cell measured hazardous and never safe). A cell filled along both axes takes the
    worse of the two. Cells already known are unchanged.
    """
    known = np.asarray(snapshot.known, bool)
    if known.all() or not known.any():
        return snapshot
    max_gap_cells = int(np.floor(max_gap_m / snapshot.resolution_m + 1e-9))
    if max_gap_cells <= 0:
        return snapshot
    # read-only and C-contiguous, as the kernel is compiled for (a planner's window of a
    # snapshot is a strided view: copied here, once)
    known = readonly(known, bool)
    lam = readonly(snapshot.lambda_, float)
    hgt = readonly(snapshot.height_diff_m, float)
    elev = np.where(known, np.asarray(snapshot.elevation_m, float), 0.0)
    out_lam = lam.copy()
    out_h = hgt.copy()
    out_e = np.asarray(snapshot.elevation_m, float).copy()
    filled = np.zeros(known.shape, bool)
    rise_x, rise_y = _rises(snapshot)
    if _use_kernels(use_numba):
        assert _kernels is not None
        _kernels.occlusion_gaps(known, lam, hgt, elev, rise_x, rise_y, max_gap_cells, h_safe_m,
                                wheel_radius_m, lambda_max_per_m2, out_lam, out_h, out_e,
                                filled)
        if not filled.any():
            return snapshot
        return _filled(snapshot, out_lam, out_h, out_e, known | filled)
    for transpose in (False, True):
        k = known.T if transpose else known
        fill, a, b = _gap_brackets(k, max_gap_cells)
        if not fill.any():
            continue
        rows = np.broadcast_to(np.arange(k.shape[0])[:, None], k.shape)
        la = lam.T if transpose else lam
        ha = hgt.T if transpose else hgt
        ea = elev.T if transpose else elev
        ra = rise_y.T if transpose else rise_x  # the ground's rise per cell along the line
        lb = np.maximum(la[rows, a], la[rows, b])
        hb = np.maximum(ha[rows, a], ha[rows, b])
        g = 0.5 * (ra[rows, a] + ra[rows, b])
        step = np.abs(ea[rows, a] - ea[rows, b] + g * (b - a))
        hb = np.maximum(hb, step)
        certain = lambda_max_per_m2 * np.minimum(step / wheel_radius_m, 1.0)
        lb = np.where(step >= h_safe_m, np.maximum(lb, certain), lb)
        # a filled cell lies at the higher end, carried along the ground's plane
        cols = np.broadcast_to(np.arange(k.shape[1]), k.shape)
        eb = np.maximum(ea[rows, a] + g * (cols - a), ea[rows, b] - g * (b - cols))
        if transpose:
            fill, lb, hb, eb = fill.T, lb.T, hb.T, eb.T
        # a cell filled along both axes keeps the worse value of the two
        first = fill & ~filled
        again = fill & filled
        out_lam[first], out_h[first], out_e[first] = lb[first], hb[first], eb[first]
        out_lam[again] = np.maximum(out_lam[again], lb[again])
        out_h[again] = np.maximum(out_h[again], hb[again])
        out_e[again] = np.maximum(out_e[again], eb[again])
        filled |= fill
    if not filled.any():
        return snapshot
    return _filled(snapshot, out_lam, out_h, out_e, known | filled)


def _filled(snapshot: MapSnapshot, lam: np.ndarray, hgt: np.ndarray, elev: np.ndarray,
            known: np.ndarray) -> MapSnapshot:
    """``snapshot`` with the filled arrays (this module's own, handed over without a copy)."""
    return snapshot.derive(lambda_=handed_over(lam), height_diff_m=handed_over(hgt),
                           elevation_m=handed_over(elev), known=handed_over(known))
