"""Compiled (numba) kernels of :class:`testbed.control.corridor.CorridorNMPC`'s discrete choice.

Imported by :mod:`testbed.control.corridor` only when numba is importable. The Python loops
there stay the reference and the fallback; these give the same indices and floats
(``tests/test_corridor_kernels.py`` compares the two on seeded random masks). The Python
versions walk lists of free runs per station and integrate the route's pursuit in ~200 small
steps: ~1.5 ms of every control step, a few microseconds here. The map's sampling onto the
station x lateral grid and the footprint's box sums (numpy, ~0.8 ms a step) are fused loops
here. The pursuit has one source,
:func:`testbed.control.route_pursuit.pursuit`, run interpreted or compiled here. Compiled on
first call (see :func:`warm_up`) and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba
import numpy as np

from testbed.control import kinematics, route_pursuit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

POLICY_CODES = {"reference": 0, "left": 1, "right": 2}

# the kinematic model's one step, compiled from its one source (inlined into the kernels)
_advance = numba.njit(cache=True, inline="always")(kinematics.advance)


# np.searchsorted, written out: numba compiles its own searchsorted anew for every array
# type, side and key type (~0.3 s of CPU each on a cold cache; these kernels needed four),
# these two in a fraction of that. The same indices: numba's halving with numpy's order,
# in which NaN sorts last.
@numba.njit(**_JIT)
def _search_left(a: np.ndarray, x: float) -> int:
    """``np.searchsorted(a, x)`` for a sorted ``a``: the first index whose value is not
    below ``x``."""
    lo, hi = 0, a.size
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        v = a[mid]
        if v < x or (x != x and v == v):
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(**_JIT)
def _search_right(a: np.ndarray, x: float) -> int:
    """``np.searchsorted(a, x, side="right")`` for a sorted ``a``: the first index whose
    value is above ``x``."""
    lo, hi = 0, a.size
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        if a[mid] <= x or x != x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(**_JIT)
def _run_around(row: np.ndarray, j: int) -> tuple[int, int]:
    """The True run of ``row`` that contains column ``j`` as (start, end), or (-1, -1)."""
    if j < 0 or j >= row.size or not row[j]:
        return -1, -1
    a = j
    while a > 0 and row[a - 1]:
        a -= 1
    b = j
    while b < row.size - 1 and row[b + 1]:
        b += 1
    return a, b


# called with np.int64(0), not 0, for the first run: numba compiles a call with a constant
# argument for the constant's literal type, a second compile beside _next_run(row, b + 1)
@numba.njit(**_JIT)
def _next_run(row: np.ndarray, start: int) -> tuple[int, int]:
    """The first True run of ``row`` at or after ``start`` as (first, last), or (-1, -1)."""
    a = start
    while a < row.size and not row[a]:
        a += 1
    if a >= row.size:
        return -1, -1
    b = a
    while b < row.size - 1 and row[b + 1]:
        b += 1
    return a, b


@numba.njit(**_JIT)
def _nearest_run(row: np.ndarray, j: int, reach: int) -> tuple[int, int]:
    """The True run of ``row`` nearest column ``j`` (not in one) within ``reach`` columns, the
    first of two equally near; or (-1, -1)."""
    best_a, best_b, best_d = -1, -1, reach + 1
    a, b = _next_run(row, np.int64(0))
    while a >= 0:
        d = a - j if j < a else j - b
        if d < best_d:
            best_a, best_b, best_d = a, b, d
        a, b = _next_run(row, b + 1)
    return best_a, best_b


@numba.njit(**_JIT)
def choose_band(
    ok_hard: np.ndarray, i0: int, j0: int, j_ref: np.ndarray, policy: int, reach: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """The free run kept at each station (the first loop of ``CorridorNMPC._corridor``).

    Behind and at the rear axle it is the run around ``j0``, or the nearest within ``reach``
    columns when the robot's own cell is in none (it stands inside an obstacle's margin).
    Returns ``(lo_j, hi_j, i_end)``: the run's first and last lateral index per station and the
    station where no run continues the previous one (-1 if the band reaches the end); from
    ``i_end`` on the indices repeat the last station's.
    """
    n_s = ok_hard.shape[0]
    lo_j = np.zeros(n_s, np.int64)
    hi_j = np.zeros(n_s, np.int64)
    cur_a, cur_b = j0, j0
    for i in range(n_s):
        row = ok_hard[i]
        if i <= i0:
            a, b = _run_around(row, j0)
            if a < 0:
                a, b = _nearest_run(row, j0, reach)
            if a < 0:
                a, b = j0, j0
            cur_a, cur_b = a, b
        else:
            best_a, best_b = -1, -1
            best_key = 0
            a, b = _next_run(row, np.int64(0))
            while a >= 0:  # the runs in order, keeping those that overlap the previous one
                if a <= cur_b and b >= cur_a:
                    if policy == 1:  # left: the largest end (runs are disjoint: unique)
                        key = -b
                    elif policy == 2:  # right: the smallest start
                        key = a
                    elif a <= j_ref[i] <= b:  # reference: the run nearest its column there
                        key = 0
                    else:
                        key = min(abs(a - j_ref[i]), abs(b - j_ref[i]))
                    if best_a < 0 or key < best_key:  # strict: the first of equals, as min()
                        best_a, best_b, best_key = a, b, key
                a, b = _next_run(row, b + 1)
            if best_a < 0:
                lo_j[i:] = lo_j[i - 1]
                hi_j[i:] = hi_j[i - 1]
                return lo_j, hi_j, i
            cur_a, cur_b = best_a, best_b
        lo_j[i], hi_j[i] = cur_a, cur_b
    return lo_j, hi_j, -1


@numba.njit(**_JIT)
def band_around_route(
    ok: np.ndarray, route_j: np.ndarray, off_band: np.ndarray, i0: int, j0: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """The free run around the route at each station (the second loop of ``_corridor``).

    A run is taken when the route's column is in it or next to it (the first such run);
    behind the rear axle, else the run around ``j0``, else ``j0`` alone. Returns
    ``(lo_j, hi_j, i_end)`` like :func:`choose_band`, ``i_end`` the first station ahead of the
    rear axle with no such run or where the route is off the known-free band.
    """
    n_s = ok.shape[0]
    lo_j = np.zeros(n_s, np.int64)
    hi_j = np.zeros(n_s, np.int64)
    for i in range(n_s):
        row = ok[i]
        j = route_j[i]
        pa, pb = -1, -1
        a, b = _next_run(row, np.int64(0))
        while a >= 0:
            if a - 1 <= j <= b + 1:
                pa, pb = a, b
                break
            a, b = _next_run(row, b + 1)
        if i <= i0 and pa < 0:
            pa, pb = _run_around(row, j0)
            if pa < 0:
                pa, pb = j0, j0
        if i > i0 and (pa < 0 or off_band[i]):
            lo_j[i:] = lo_j[i - 1]
            hi_j[i:] = hi_j[i - 1]
            return lo_j, hi_j, i
        lo_j[i], hi_j[i] = pa, pb
    return lo_j, hi_j, -1


@numba.njit(**_JIT)
def sample_grid(
    ss: np.ndarray, dd: np.ndarray, ox: float, oy: float, tx: float, ty: float,
    x0: float, y0: float, res: float, lam_map: np.ndarray, hgt_map: np.ndarray,
    known_map: np.ndarray, forbidden: np.ndarray, has_forbidden: bool,
    exempt_sorted: np.ndarray, wheel_radius_m: float, zero_hazards_block: bool,
    cell_area_m2: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``CorridorNMPC._sample`` in one pass: (blocked, hard, da*lambda, H) on the station x
    lateral grid ``(ss, dd)``, with the same arithmetic in the same order (so the same floats
    and cells). ``exempt_sorted``: the exempt cell keys, sorted."""
    S, D = ss.shape
    ny, nx = lam_map.shape
    blocked = np.empty((S, D), np.bool_)
    hard = np.empty((S, D), np.bool_)
    lam_da = np.empty((S, D))
    hgt = np.empty((S, D))
    nrm_x, nrm_y = -ty, tx
    n_ex = exempt_sorted.size
    # the exempt cells' bounding box: the key search only runs for cells inside it
    ey0, ey1, ex0, ex1 = 1, 0, 1, 0  # empty
    for k in range(n_ex):
        ey = exempt_sorted[k] // (1 << 21) - (1 << 20)
        ex = exempt_sorted[k] % (1 << 21) - (1 << 20)
        if k == 0:
            ey0, ey1, ex0, ex1 = ey, ey, ex, ex
        else:
            ey0, ey1 = min(ey0, ey), max(ey1, ey)
            ex0, ex1 = min(ex0, ex), max(ex1, ex)
    cx = np.empty(D, np.int64)
    cy = np.empty(D, np.int64)
    for i in range(S):
        # the cell indices of a row first: a branch-free loop the compiler vectorises
        for j in range(D):
            x = ox + ss[i, j] * tx + dd[i, j] * nrm_x
            y = oy + ss[i, j] * ty + dd[i, j] * nrm_y
            cx[j] = np.int64(np.floor((x - x0) / res))
            cy[j] = np.int64(np.floor((y - y0) / res))
        for j in range(D):
            ix = cx[j]
            iy = cy[j]
            inside = 0 <= iy < ny and 0 <= ix < nx
            lam = 0.0
            h = 0.0
            kn = False
            hd = False
            if inside:
                lam = lam_map[iy, ix]
                h = hgt_map[iy, ix]
                kn = known_map[iy, ix]
                hd = kn and h >= wheel_radius_m
                if has_forbidden and forbidden[iy, ix]:
                    hd = True
                if zero_hazards_block and kn and lam > 0.0:
                    hd = True
            bl = hd or not kn
            if ey0 <= iy <= ey1 and ex0 <= ix <= ex1:
                key = (iy + (1 << 20)) * (1 << 21) + ix + (1 << 20)  # verify.cell_keys
                k = _search_left(exempt_sorted, key)
                if k < n_ex and exempt_sorted[k] == key:  # under the car now
                    bl = False
                    hd = False
            blocked[i, j] = bl
            hard[i, j] = hd
            lam_da[i, j] = lam * cell_area_m2
            hgt[i, j] = h
    return blocked, hard, lam_da, hgt


@numba.njit(**_JIT)
def footprint_free(free: np.ndarray, k_s: int, k_lat: int) -> np.ndarray:
    """``CorridorNMPC._footprint_free``: True where the (2 k_s + 1) x (2 k_lat + 1) box centred
    on the cell holds only ``free`` cells (cells off the grid count as blocked)."""
    S, D = free.shape
    # prefix sums of the blocked cells over the grid padded with blocked cells
    P, Q = S + 2 * k_s + 1, D + 2 * k_lat + 1
    c = np.zeros((P + 1, Q + 1), np.int64)
    for a in range(P):
        for b in range(Q):
            i, j = a - k_s, b - k_lat
            bad = 1 if (i < 0 or i >= S or j < 0 or j >= D or not free[i, j]) else 0
            c[a + 1, b + 1] = bad + c[a, b + 1] + c[a + 1, b] - c[a, b]
    out = np.empty((S, D), np.bool_)
    hs, hd = 2 * k_s + 1, 2 * k_lat + 1
    for i in range(S):
        for j in range(D):
            box = c[i + hs, j + hd] - c[i, j + hd] - c[i + hs, j] + c[i, j]
            out[i, j] = box == 0
    return out


# the route's pursuit: the one interpreted function, compiled (see route_pursuit)
pursuit = numba.njit(**_JIT)(route_pursuit.pursuit)


@numba.njit(**_JIT)
def route_target(
    stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, s_end: float, r_ant: float,
    hold: float, pref: np.ndarray,
) -> np.ndarray:
    """``CorridorNMPC._route``'s target: at each station the offset nearest ``pref`` (the
    reference's own offset there) within the band
    [lo, hi], tightened by what the band requires ahead (within ``(s' - s)^2 / (4 r_ant)``)
    and by what it required up to ``hold`` behind; stations at or past ``s_end`` do not
    count. The numpy version's floats: the same subtractions, squares and divisions, and
    maxima and minima (exact)."""
    n = stations.size
    four_r = 4.0 * r_ant
    out = np.empty(n)
    for i in range(n):
        si = stations[i]
        lo_need, hi_need = -np.inf, np.inf
        lo_back, hi_back = -np.inf, np.inf
        for j in range(n):
            sj = stations[j]
            if sj >= s_end:
                continue
            if sj >= si:
                dd = sj - si
                reach = dd * dd / four_r
                lo_need = max(lo_need, lo[j] - reach)
                hi_need = min(hi_need, hi[j] + reach)
            if sj <= si and sj >= si - hold:
                lo_back = max(lo_back, lo[j])
                hi_back = min(hi_back, hi[j])
        lo_t = max(max(lo[i], lo_need), lo_back)
        hi_t = max(min(min(hi[i], hi_need), hi_back), lo_t)
        out[i] = min(max(pref[i], lo_t), hi_t)
    return out


@numba.njit(**_JIT)
def hazard_rows(
    lam_da: np.ndarray, hgt: np.ndarray, lat: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    route: np.ndarray, spread: float, half_width: float, k_lat: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``CorridorNMPC._corridor``'s hazard per station: the largest ``da * lambda`` a
    footprint row (2 k_lat + 1 cells) covers inside the cells [a, b) it can reach near the
    route and in the band, and the largest H there (0 where it reaches none). The numpy
    version's floats: row prefix sums added in order, their differences, maxima."""
    S, D = lam_da.shape
    w = 2 * k_lat + 1
    row_mass = np.zeros(S)
    row_h = np.zeros(S)
    csum = np.empty(D + 1)
    for i in range(S):
        c_lo = max(lo[i], route[i] - spread)
        c_hi = min(hi[i], route[i] + spread)
        if c_hi < c_lo:
            c_lo, c_hi = lo[i], hi[i]
        a = _search_left(lat, c_lo - half_width)
        b = min(_search_right(lat, c_hi + half_width), D)
        if b <= a:
            continue  # empty: 0 and 0
        csum[0] = 0.0
        for j in range(D):
            csum[j + 1] = csum[j] + lam_da[i, j]
        if b - a <= w:
            row_mass[i] = csum[b] - csum[a]
        elif w <= D:  # the largest sum of a row-wide window inside [a, b)
            best = -np.inf
            for j in range(a, b - w + 1):
                best = max(best, csum[j + w] - csum[j])
            row_mass[i] = best
        h = -np.inf
        for j in range(a, b):
            h = max(h, hgt[i, j])
        row_h[i] = h
    return row_mass, row_h


@numba.njit(**_JIT)
def knot_windows(
    st: np.ndarray, kn: np.ndarray, values: np.ndarray, ahead: float, behind: float,
    take_max: bool,
) -> np.ndarray:
    """``CorridorNMPC._coefficients``' windows: per knot, the largest (``take_max``) or
    smallest of ``values`` over the stations in [knot - behind, knot + ahead] (``st``
    increasing), else at the station nearest the knot (the first of equals)."""
    out = np.empty(kn.size)
    for k in range(kn.size):
        first = _search_left(st, kn[k] - behind)
        last = _search_right(st, kn[k] + ahead)
        if last <= first:
            best, first = np.inf, 0
            for i in range(st.size):
                gap = np.abs(st[i] - kn[k])
                if gap < best:
                    best, first = gap, i
            last = first + 1
        acc = values[first]
        for i in range(first + 1, last):
            acc = max(acc, values[i]) if take_max else min(acc, values[i])
        out[k] = acc
    return out


@numba.njit(**_JIT)
def rollout(state: np.ndarray, controls: np.ndarray, dt: float, wheelbase: float) -> np.ndarray:
    """:func:`testbed.control.kinematics.rollout` compiled: the model's own step
    (:func:`testbed.control.kinematics.advance`, compiled, the same libm functions), so the
    same poses."""
    n = controls.shape[0]
    out = np.empty((n + 1, 3))
    x, y, yaw = state[0], state[1], state[2]
    out[0, 0], out[0, 1], out[0, 2] = x, y, yaw
    for k in range(n):
        x, y, yaw = _advance(x, y, yaw, controls[k, 0], controls[k, 1], dt, wheelbase)
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2] = x, y, yaw
    return out


@numba.njit(**_JIT)
def nearest_segment(
    start: np.ndarray, seg: np.ndarray, len2: np.ndarray, x: float, y: float
) -> tuple[int, float]:
    """:func:`testbed.control.reference.nearest_segment` of the point ``(x, y)`` (segments
    from ``start`` along ``seg``, squared lengths ``len2``): the same index and fraction."""
    best, i_best, t_best = np.inf, 0, 0.0
    for i in range(seg.shape[0]):
        t = ((x - start[i, 0]) * seg[i, 0] + (y - start[i, 1]) * seg[i, 1]) / len2[i]
        t = min(max(t, 0.0), 1.0)
        ex = start[i, 0] + t * seg[i, 0] - x
        ey = start[i, 1] + t * seg[i, 1] - y
        d2 = ex * ex + ey * ey
        if d2 < best:
            best, i_best, t_best = d2, i, t
    return i_best, t_best


@numba.njit(**_JIT)
def reference_states(
    points: np.ndarray, d_xy: np.ndarray, d_len2: np.ndarray, d_s_cum: np.ndarray,
    d_len: np.ndarray, s_cum: np.ndarray, d_heading: np.ndarray, x: float, y: float,
    yaw: float, n_steps: int, step_m: float, sample_m: float, known: np.ndarray, x0: float,
    y0: float, res: float,
) -> tuple[np.ndarray, float]:
    """:func:`testbed.control.reference.reference_states` with ``is_known`` the map's known
    grid (``known``, origin ``(x0, y0)``, cell ``res``), on a
    :class:`~testbed.control.reference.PathGeometry`'s arrays: the same floats (numpy's
    arange included: its values are ``start + i * ((start + step) - start)``)."""
    # the robot's projection: the nearest segment's foot point (first of equal distance)
    i_best, t_best = nearest_segment(points, d_xy, d_len2, x, y)
    s0 = d_s_cum[i_best] + t_best * np.sqrt(d_len2[i_best])
    s_end = s_cum[-1]
    s_far = min(s0 + n_steps * step_m, s_end)
    n_seg = d_len.size
    ny, nx = known.shape
    # the known arc length: samples every sample_m from s0 (np.arange's values)
    count = int(np.ceil((s_far + 1e-9 - s0) / sample_m))
    delta = (s0 + sample_m) - s0
    s_known = s_far
    prev_s = s0
    for j in range(max(count, 1)):
        s = s0 if j == 0 else (s0 + sample_m if j == 1 else s0 + j * delta)
        i = min(max(_search_right(s_cum, s) - 1, 0), n_seg - 1)
        t = (s - s_cum[i]) / d_len[i]
        px = points[i, 0] + t * d_xy[i, 0]
        py = points[i, 1] + t * d_xy[i, 1]
        ix = int(np.floor((px - x0) / res))
        iy = int(np.floor((py - y0) / res))
        if not (0 <= iy < ny and 0 <= ix < nx and known[iy, ix]):
            s_known = prev_s if j > 0 else s0
            break
        prev_s = s
    out = np.empty((n_steps + 1, 3))
    prev = yaw
    two_pi = 2.0 * np.pi
    for k in range(n_steps + 1):
        s = min(s0 + step_m * k, s_known)
        i = min(max(_search_right(s_cum, s) - 1, 0), n_seg - 1)
        t = (s - s_cum[i]) / d_len[i]
        out[k, 0] = points[i, 0] + t * d_xy[i, 0]
        out[k, 1] = points[i, 1] + t * d_xy[i, 1]
        prev = prev + ((d_heading[i] - prev + np.pi) % two_pi - np.pi)
        out[k, 2] = prev
    return out, s_known - s0


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel now, with the argument types the
    controller passes, so that the first control step does not pay for it."""
    ok = np.ones((3, 4), bool)
    choose_band(ok, 0, 1, np.ones(3, np.int64), 0, 1)
    band_around_route(ok, np.ones(3, np.int64), np.zeros(3, bool), 0, 1)
    xs = np.arange(3.0)
    pursuit(xs, np.zeros(3), 0.0, 0.0, 0.0, 1.5, 0.17, 0.9, 0.05, 1.0)
    grid = np.zeros((3, 4))
    fixed, fixed_mask = grid.copy(), ok.copy()  # the map's arrays are read-only
    fixed.flags.writeable = fixed_mask.flags.writeable = False
    sample_grid(grid, grid, 0.0, 0.0, 1.0, 0.0, -1.0, -1.0, 0.1, fixed, fixed, fixed_mask,
                fixed_mask, False, np.zeros(1, np.int64), 0.25, False, 0.01)
    footprint_free(ok, 1, 1)
    route_target(xs, np.zeros(3), np.ones(3), 2.0, 10.0, 2.0, np.zeros(3))
    hazard_rows(grid, grid, np.arange(4.0), xs, xs, xs, 0.3, 0.5, 1)
    knot_windows(xs, xs, xs, 0.4, 0.4, True)
    rollout(np.zeros(3), np.zeros((2, 2)), 0.1, 0.9)
    pts = np.array([[0.0, 0.0], [1.0, 0.0]])
    arrays = [pts, pts[1:] - pts[:1], xs[1:2], xs[:2], xs[1:2], xs[:2], xs[:1]]
    for a in arrays:  # a PathGeometry's arrays are read-only
        a.flags.writeable = False
    reference_states(*arrays, 0.0, 0.0, 0.0, 2, 0.1, 0.05, fixed_mask, -1.0, -1.0, 0.1)
    nearest_segment(arrays[0], arrays[1], arrays[2], 0.0, 0.0)  # as _frame calls it
