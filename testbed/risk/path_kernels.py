"""Compiled (numba) core of :func:`testbed.risk.path.path_risk`: footprint cells and first visits.

Imported by :mod:`testbed.risk.path` only when numba is importable; the numpy code there stays
the reference (``tests/test_risk_path.py`` compares the two on random maps and paths, field by
field, exactly). The numpy version builds (samples x rows x lateral) arrays of points, cells and
keys and sorts the keys to find each cell's first visit; here one loop over the same points, in
the same order and with the same arithmetic, marks visited cells. The densification before it
(:func:`densify`) is the numpy code's arithmetic sample by sample; the reductions after
(cumulative sums, the dot product, the energies) stay numpy, so the results are the same
floats. Compiled on first call and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


# The off-window cells' keys already seen, as a set: open addressing (linear probing) in an
# int64 array, kept at most half full. A typed dict did the same, but compiling it (numba's
# hashing and dict code) cost a cold cache ~0.7 s of CPU; these are a few array operations.
@numba.njit(**_JIT)
def _added(keys: np.ndarray, used: np.ndarray, key: int) -> bool:
    """Put ``key`` in the set ``(keys, used)`` (a power-of-two size, never full): whether it
    was not in it yet."""
    mask = keys.size - 1
    slot = (key ^ (key >> np.int64(32))) & mask
    while used[slot]:
        if keys[slot] == key:
            return False
        slot = (slot + 1) & mask
    used[slot] = True
    keys[slot] = key
    return True


@numba.njit(**_JIT)
def _doubled(keys: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The set ``(keys, used)`` in twice the room."""
    new_keys = np.zeros(2 * keys.size, np.int64)
    new_used = np.zeros(2 * keys.size, np.bool_)
    for slot in range(keys.size):
        if used[slot]:
            _added(new_keys, new_used, keys[slot])
    return new_keys, new_used


@numba.njit(**_JIT)
def footprint_cells(
    sx: np.ndarray, sy: np.ndarray, cos_yaw: np.ndarray, sin_yaw: np.ndarray,
    offsets: np.ndarray, lat: np.ndarray,
    x0: float, y0: float, res: float, known_map: np.ndarray, lam_map: np.ndarray,
    hgt_map: np.ndarray, unknown_lambda: float, unknown_height: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cells of the footprint rows along the samples, each at its first visit.

    ``cos_yaw``/``sin_yaw`` come from numpy (its vectorised cos and sin may differ from the
    scalar ones in the last bit, and a cell on an edge would then differ).

    Returns ``(cells (n, 2), row_of (n,), lam_c (n,), row_h (n_s, n_rows), unknown_any
    (n_s,))`` and the count ``n`` in a 1-element array: the first-visit cells in path order,
    the flat (sample, row) index that first visited each, its lambda (unknown value where
    unknown), the row heights, and which samples touch an unknown or off-window cell.
    """
    n_s, n_rows, n_lat = sx.size, offsets.size, lat.size
    ny, nx = lam_map.shape
    seen = np.zeros(ny * nx, np.bool_)
    # off-window cells (rare): the set of their keys, as in the numpy code (see _added)
    out_keys = np.zeros(16, np.int64)
    out_used = np.zeros(16, np.bool_)
    n_out = 0
    max_cells = n_s * n_rows * n_lat
    cells = np.empty((max_cells, 2), np.int64)
    row_of = np.empty(max_cells, np.int64)
    lam_c = np.empty(max_cells)
    row_h = np.empty((n_s, n_rows))
    unknown_any = np.zeros(n_s, np.bool_)
    n = 0
    off = np.int64(1) << np.int64(31)
    for i in range(n_s):
        c = cos_yaw[i]
        s = sin_yaw[i]
        for r in range(n_rows):
            h_max = -np.inf
            for j in range(n_lat):
                px = sx[i] + offsets[r] * c - lat[j] * s
                py = sy[i] + offsets[r] * s + lat[j] * c
                ix = np.int64(np.floor((px - x0) / res))
                iy = np.int64(np.floor((py - y0) / res))
                inside = 0 <= iy < ny and 0 <= ix < nx
                kn = inside and known_map[iy, ix]
                if kn:
                    lam = lam_map[iy, ix]
                    h = hgt_map[iy, ix]
                else:
                    lam = unknown_lambda
                    h = unknown_height
                    unknown_any[i] = True
                if h > h_max:
                    h_max = h
                first = False
                if inside:
                    flat = iy * nx + ix
                    if not seen[flat]:
                        seen[flat] = True
                        first = True
                else:
                    key = ((iy + off) << np.int64(32)) | (ix + off)
                    if _added(out_keys, out_used, key):
                        first = True
                        n_out += 1
                        if 2 * n_out >= out_keys.size:
                            out_keys, out_used = _doubled(out_keys, out_used)
                if first:
                    cells[n, 0] = iy
                    cells[n, 1] = ix
                    row_of[n] = i * n_rows + r
                    lam_c[n] = lam
                    n += 1
            row_h[i, r] = h_max
    return cells[:n], row_of[:n], lam_c[:n], row_h, unknown_any, np.array([n])


@numba.njit(**_JIT)
def densify(
    p: np.ndarray, v_pose: np.ndarray, v_inside: np.ndarray, step: float, reach: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``path_risk``'s step 1: the poses ``p (N, 3)`` densified into samples ``j / n_k`` of
    each segment (``n_k`` sub-steps of at most ``step`` of sweep), after the first pose.

    Returns ``(sx, sy, syaw, sv, spose, is_end)`` as the numpy code builds them: the same
    subtractions, divisions and products per sample, Python's float modulo (numpy's
    remainder) for the yaw change, so the same floats.
    """
    n_seg = p.shape[0] - 1
    n_sub = np.empty(n_seg, np.int64)
    dyaw = np.empty(n_seg)
    total = 1
    for i in range(n_seg):
        dx = p[i + 1, 0] - p[i, 0]
        dy = p[i + 1, 1] - p[i, 1]
        dyaw[i] = (p[i + 1, 2] - p[i, 2] + np.pi) % (2.0 * np.pi) - np.pi
        sweep = np.hypot(dx, dy) + np.abs(dyaw[i]) * reach
        n_sub[i] = max(1, np.int64(np.ceil(sweep / step)))
        total += n_sub[i]
    sx = np.empty(total)
    sy = np.empty(total)
    syaw = np.empty(total)
    sv = np.empty(total)
    spose = np.empty(total, np.int64)
    is_end = np.empty(total - 1, np.bool_)
    sx[0], sy[0], syaw[0], sv[0], spose[0] = p[0, 0], p[0, 1], p[0, 2], v_pose[0], 0
    k = 1
    for i in range(n_seg):
        dx = p[i + 1, 0] - p[i, 0]
        dy = p[i + 1, 1] - p[i, 1]
        n = n_sub[i]
        for j in range(1, n + 1):
            t = j / n
            sx[k] = p[i, 0] + t * dx
            sy[k] = p[i, 1] + t * dy
            syaw[k] = p[i, 2] + t * dyaw[i]
            end = j == n
            sv[k] = v_pose[i + 1] if end else v_inside[i]
            spose[k] = i + 1
            is_end[k - 1] = end
            k += 1
    return sx, sy, syaw, sv, spose, is_end


def warm_up() -> None:
    """Compile (or load from numba's disk cache) the kernel with the argument types
    ``path_risk`` passes (the snapshot's read-only arrays)."""
    one = np.zeros(1)
    fixed = np.zeros((2, 2))
    fixed_mask = np.ones((2, 2), bool)
    fixed.flags.writeable = fixed_mask.flags.writeable = False
    footprint_cells(one, one, one, one, one, one, 0.0, 0.0, 0.1, fixed_mask, fixed, fixed, 0.0,
                    0.0)
    poses, speeds = np.zeros((2, 3)), np.zeros(2)  # path_risk passes read-only views
    poses.flags.writeable = speeds.flags.writeable = False
    densify(poses, speeds, speeds[:1], 0.05, 1.0)
