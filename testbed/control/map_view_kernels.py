"""Compiled (numba) kernels of :mod:`testbed.control.map_view`: the same fills, as cell loops.

Imported by :mod:`testbed.control.map_view` only when numba is importable; the numpy functions
there stay the reference, and the kernels give identical arrays (``tests/test_map_view.py``
checks it on random maps). The numpy code makes ~80 whole-array passes per fill on the
planner's ~130 x 130 cell window, ~3 ms of every control step; these loops scan the window
for the gap fill and visit only the unobserved cells in the hole passes (~0.14 ms). Compiled on
first call and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def _gaps_along_lines(
    known: np.ndarray, lam: np.ndarray, hgt: np.ndarray, elev: np.ndarray, rise: np.ndarray,
    max_gap_cells: int, h_safe_m: float, wheel_radius_m: float, lambda_max_per_m2: float,
    out_lam: np.ndarray, out_h: np.ndarray, out_e: np.ndarray, filled: np.ndarray,
    along_columns: bool,
) -> None:
    """One axis of :func:`occlusion_gaps`: along the rows, or with ``along_columns`` the
    columns (position ``c`` on line ``r`` is the cell ``(c, r)``, as on the transposed view).
    ``rise``: the ground's rise per cell along that axis under each cell (m). The arrays are
    indexed as they are, not through transposed views: a transposed C array is an F array,
    which numba compiles a second version of this function for."""
    ny, nx = known.shape
    lines, cols = (nx, ny) if along_columns else (ny, nx)
    for r in range(lines):
        left = -1
        c = 0
        while c < cols:
            y, x = (c, r) if along_columns else (r, c)
            if known[y, x]:
                left = c
                c += 1
                continue
            start = c  # an unknown run [start, end)
            while c < cols:
                y, x = (c, r) if along_columns else (r, c)
                if known[y, x]:
                    break
                c += 1
            end = c
            if left < 0 or end >= cols or end - start > max_gap_cells:
                continue
            ly, lx = (left, r) if along_columns else (r, left)
            ry, rx = (end, r) if along_columns else (r, end)  # the run's right end
            lb = max(lam[ly, lx], lam[ry, rx])
            hb = max(hgt[ly, lx], hgt[ry, rx])
            g = 0.5 * (rise[ly, lx] + rise[ry, rx])  # the ground's rise per cell between
            step = abs(elev[ly, lx] - elev[ry, rx] + g * (end - left))
            hb = max(hb, step)
            if step >= h_safe_m:
                lb = max(lb, lambda_max_per_m2 * min(step / wheel_radius_m, 1.0))
            for j in range(start, end):
                # a filled cell lies at the higher end, carried along the ground's plane
                eb = max(elev[ly, lx] + g * (j - left), elev[ry, rx] - g * (end - j))
                y, x = (j, r) if along_columns else (r, j)
                if filled[y, x]:  # filled along the other axis: the worse of the two
                    out_lam[y, x] = max(out_lam[y, x], lb)
                    out_h[y, x] = max(out_h[y, x], hb)
                    out_e[y, x] = max(out_e[y, x], eb)
                else:
                    out_lam[y, x] = lb
                    out_h[y, x] = hb
                    out_e[y, x] = eb
                    filled[y, x] = True


@numba.njit(**_JIT)
def occlusion_gaps(
    known: np.ndarray, lam: np.ndarray, hgt: np.ndarray, elev: np.ndarray, rise_x: np.ndarray,
    rise_y: np.ndarray, max_gap_cells: int, h_safe_m: float, wheel_radius_m: float,
    lambda_max_per_m2: float, out_lam: np.ndarray, out_h: np.ndarray, out_e: np.ndarray,
    filled: np.ndarray,
) -> None:
    """:func:`~testbed.control.map_view.fill_occlusion_gaps` into ``out_lam``, ``out_h``,
    ``out_e`` (copies of ``lam``, ``hgt`` and the elevation) and ``filled`` (all False on
    entry): rows, then columns; ``rise_x``, ``rise_y`` the ground's rise per cell (m)."""
    # np.bool_, not a bare False/True: numba compiles a call with a constant argument for
    # that constant's literal type, and the two calls would be two compiles (~0.6 s of CPU)
    _gaps_along_lines(known, lam, hgt, elev, rise_x, max_gap_cells, h_safe_m, wheel_radius_m,
                      lambda_max_per_m2, out_lam, out_h, out_e, filled, np.bool_(False))
    _gaps_along_lines(known, lam, hgt, elev, rise_y, max_gap_cells, h_safe_m, wheel_radius_m,
                      lambda_max_per_m2, out_lam, out_h, out_e, filled, np.bool_(True))


@numba.njit(**_JIT)
def _unobserved(known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the cells of ``known`` that are False, in row-major order."""
    ny, nx = known.shape
    n = 0
    for iy in range(ny):
        for ix in range(nx):
            n += not known[iy, ix]
    ys = np.empty(n, np.int64)
    xs = np.empty(n, np.int64)
    k = 0
    for iy in range(ny):
        for ix in range(nx):
            if not known[iy, ix]:
                ys[k] = iy
                xs[k] = ix
                k += 1
    return ys, xs


@numba.njit(**_JIT)
def _small_holes_at(
    known: np.ndarray, lam: np.ndarray, hgt: np.ndarray, elev: np.ndarray, rise_x: np.ndarray,
    rise_y: np.ndarray, ys: np.ndarray, xs: np.ndarray, h_safe_m: float,
    wheel_radius_m: float, lambda_max_per_m2: float, min_known_neighbours: int, passes: int,
) -> bool:
    """The hole passes over the unobserved cells ``(ys, xs)`` (every unobserved cell of
    ``known``), in place: a cell with at least ``min_known_neighbours`` observed neighbours
    takes their worst lambda and H (a step between them counts as H, and as a hazard from
    ``h_safe_m`` on) and their highest elevation, the neighbours' elevations taken from the
    ground's plane under the cell (``rise_x``, ``rise_y``: its rise per cell, m). Each pass
    reads the map as it was at its start (the fills are written after the sweep); returns
    whether any cell was filled."""
    ny, nx = known.shape
    n = ys.size
    open_ = np.ones(n, np.bool_)  # still unobserved
    fill = np.zeros(n, np.bool_)
    new_lam = np.empty(n)
    new_h = np.empty(n)
    new_e = np.empty(n)
    any_fill = False
    for _ in range(passes):
        n_fill = 0
        for k in range(n):
            fill[k] = False
            if not open_[k]:
                continue
            iy, ix = ys[k], xs[k]
            gx, gy = rise_x[iy, ix], rise_y[iy, ix]
            count = 0
            lmax = 0.0
            hmax = 0.0
            top = -np.inf
            bottom = np.inf
            for dy in range(-1, 2):
                y = iy + dy
                if y < 0 or y >= ny:
                    continue
                for dx in range(-1, 2):
                    x = ix + dx
                    if (dy == 0 and dx == 0) or x < 0 or x >= nx or not known[y, x]:
                        continue
                    count += 1
                    lmax = max(lmax, lam[y, x])
                    hmax = max(hmax, hgt[y, x])
                    z = elev[y, x] - (gx * dx + gy * dy)  # at the cell, along the plane
                    top = max(top, z)
                    bottom = min(bottom, z)
            if count < min_known_neighbours:
                continue
            step = top - bottom
            if step >= h_safe_m:
                lmax = max(lmax, lambda_max_per_m2 * min(step / wheel_radius_m, 1.0))
            fill[k] = True
            new_lam[k] = lmax
            new_h[k] = max(hmax, step)
            new_e[k] = top  # a filled cell lies at its highest known neighbour
            n_fill += 1
        if n_fill == 0:
            break
        any_fill = True
        for k in range(n):
            if fill[k]:
                iy, ix = ys[k], xs[k]
                lam[iy, ix] = new_lam[k]
                hgt[iy, ix] = new_h[k]
                elev[iy, ix] = new_e[k]
                known[iy, ix] = True
                open_[k] = False
    return any_fill


@numba.njit(**_JIT)
def small_holes(
    known: np.ndarray, lam: np.ndarray, hgt: np.ndarray, elev: np.ndarray, rise_x: np.ndarray,
    rise_y: np.ndarray, h_safe_m: float, wheel_radius_m: float, lambda_max_per_m2: float,
    min_known_neighbours: int, passes: int,
) -> bool:
    """:func:`~testbed.control.map_view.fill_small_holes` in place on ``known``, ``lam``,
    ``hgt``, ``elev`` (copies owned by the caller); returns whether any cell was filled."""
    ys, xs = _unobserved(known)
    if ys.size == 0:
        return False
    return _small_holes_at(known, lam, hgt, elev, rise_x, rise_y, ys, xs, h_safe_m,
                           wheel_radius_m, lambda_max_per_m2, min_known_neighbours, passes)


@numba.njit(**_JIT)
def fill_window(
    known_map: np.ndarray, lam_map: np.ndarray, hgt_map: np.ndarray, elev_map: np.ndarray,
    rise_x_map: np.ndarray, rise_y_map: np.ndarray, y0: int, y1: int, x0: int, x1: int,
    max_gap_cells: int, h_safe_m: float, wheel_radius_m: float, lambda_max_per_m2: float,
    min_known_neighbours: int, passes: int,
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray]:
    """The occlusion gaps, then the small holes, filled on the window ``[y0:y1, x0:x1]`` of
    the map, as :func:`~testbed.control.map_view.fill_occlusion_gaps` then
    :func:`~testbed.control.map_view.fill_small_holes` on that window would (the same
    arrays): returns whether a cell was filled, and then whole-map copies of lambda, H and
    known with the window's filled values (the elevation is only used inside).

    The whole-map copies are filled in place through their windows: the gap fill reads
    observed cells only and writes unobserved ones, and the hole passes visit only the
    unobserved cells (a few percent of the window; the planner's ~140 x 120 window took
    ~190 us, with a pass over every cell for each step and copies for the gaps' output).
    Copies of the windows, written back afterwards, cost 15-55 us more a call when the caches
    are cold (the 150 calls of the 3 J replay, the same arrays)."""
    # the whole-map copies, filled in place through their windows (no copies of the windows
    # to write back); the elevation is only read outside the window's copy
    known_out = known_map.copy()
    lam_out = lam_map.copy()
    hgt_out = hgt_map.copy()
    known = known_out[y0:y1, x0:x1]
    lam = lam_out[y0:y1, x0:x1]
    hgt = hgt_out[y0:y1, x0:x1]
    elev = elev_map[y0:y1, x0:x1].copy()
    rise_x = rise_x_map[y0:y1, x0:x1]
    rise_y = rise_y_map[y0:y1, x0:x1]
    ys, xs = _unobserved(known)
    changed = False
    if 0 < ys.size < known.size and max_gap_cells > 0:
        filled = np.zeros(known.shape, np.bool_)
        occlusion_gaps(known, lam, hgt, elev, rise_x, rise_y, max_gap_cells, h_safe_m,
                       wheel_radius_m, lambda_max_per_m2, lam, hgt, elev, filled)
        # only unobserved cells are filled: the list keeps the rest, in order, for the holes
        n_open = 0
        for k in range(ys.size):
            y, x = ys[k], xs[k]
            if filled[y, x]:
                known[y, x] = True
            else:
                ys[n_open], xs[n_open] = y, x
                n_open += 1
        changed = n_open < ys.size
        ys, xs = ys[:n_open], xs[:n_open]
    if ys.size > 0:
        changed |= _small_holes_at(known, lam, hgt, elev, rise_x, rise_y, ys, xs, h_safe_m,
                                   wheel_radius_m, lambda_max_per_m2, min_known_neighbours,
                                   passes)
    if not changed:  # the map as it is (empty arrays: the caller keeps its own)
        return False, np.empty((0, 0)), np.empty((0, 0)), np.empty((0, 0), np.bool_)
    return True, lam_out, hgt_out, known_out
