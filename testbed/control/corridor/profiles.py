"""The map reduced to corridor profiles: the frame, the station x lateral sampling, the
B-spline knots and the profiles' control points.

The frame is a straight line laid on the reference path at the robot (s ahead, d to the left);
its origin is on a ``knot_m`` lattice along the path, the last lattice point behind the rear
axle's projection, so that the profiles of an unchanged map do not move from one step to the
next (:func:`_frame`). The map is sampled on a station x lateral grid around it
(:meth:`ProfilesPart._sample`), seen through :mod:`testbed.control.map_view` (isolated holes
and short occlusion gaps filled conservatively, :meth:`ProfilesPart._planner_view`). A
corridor (:mod:`testbed.control.corridor.route`) becomes uniform cubic B-splines of the arc
length whose control points are the NLP's parameters (:meth:`ProfilesPart._coefficients`),
dilated so that the splines are conservative.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from types import ModuleType
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from testbed.compiled import readonly
from testbed.control import map_view
from testbed.control.reference import PathGeometry, arc_length_at, nearest_segment
from testbed.control.verify import cell_keys
from testbed.mapping.snapshot import MapSnapshot

if TYPE_CHECKING:
    from testbed.control.corridor.route import _Corridor

_ck: ModuleType | None
try:  # numba is optional: without it the Python loops run
    from testbed.control import corridor_kernels as _ck
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _ck = None


@dataclasses.dataclass(frozen=True)
class ProfileConfig:
    """Where the map is sampled and how finely the profiles follow it."""

    knot_m: float = 0.2  # B-spline knot spacing of the profiles (and the frame's lattice)
    station_m: float = 0.1  # sampling of the map along s
    lateral_m: float = 0.1  # sampling of the map across d
    half_width_m: float = 6.0  # lateral extent of the sampled corridor
    lookahead_m: float = 9.5  # stations sampled ahead of the rear axle (the map reaches 10 m)
    behind_m: float = 1.0  # stations kept behind the rear axle
    # how far ahead of an axle the tyre meets a border: the footprint rows of the surrogate and
    # of the exact check sit there (for R = 0.25 m a 9 cm border is met 0.19 m ahead)
    contact_lead_m: float = 0.2
    # unobserved runs up to this long between observed cells are filled conservatively for
    # the planner (testbed.control.map_view.fill_occlusion_gaps)
    occlusion_gap_m: float = 0.6


def _bspline_kernel(t: Any) -> Any:
    """Uniform cubic B-spline basis centred on 0 (support [-2, 2]); C2 in t."""
    a = ca.fabs(t)
    return (ca.fmax(2.0 - a, 0.0) ** 3 - 4.0 * ca.fmax(1.0 - a, 0.0) ** 3) / 6.0


def _interval_points(n_coeffs: int) -> ca.Function:
    """``(coef[n], i) -> coef[i - 1 : i + 3]``: a cubic B-spline interval's four control points,
    read by index (CasADi's dynamic indexing, an MX function; never inlined, so that SX graphs
    call it and the generated C indexes the parameter vector in place)."""
    coef = ca.MX.sym("coef", n_coeffs)
    i = ca.MX.sym("i")
    return ca.Function("interval_points", [coef, i], [coef[i + ca.DM([-1.0, 0.0, 1.0, 2.0])]],
                       {"never_inline": True})


class ProfilesPart:
    """The map as corridor profiles: a part of
    :class:`~testbed.control.corridor.CorridorNMPC` (its state: ``profile_config``, the
    robot's ``wheel``, ``wheelbase``, the grid set by :meth:`_init_profiles`)."""

    profile_config: ProfileConfig

    def _init_profiles(self, s_max: float) -> None:
        """The knots, the stations and the lateral samples, for rows reaching ``s_max``."""
        pc = self.profile_config
        self._s_min = -pc.behind_m
        self._s_max = s_max
        self._knots = np.arange(self._s_min - 2 * pc.knot_m, self._s_max + 3 * pc.knot_m,
                                pc.knot_m)
        self._stations = np.arange(
            self._s_min, max(self._s_max + 4 * pc.knot_m, pc.lookahead_m), pc.station_m
        )
        self._lat = np.arange(-pc.half_width_m, pc.half_width_m + 1e-9, pc.lateral_m)
        self._grid = np.meshgrid(self._stations, self._lat, indexing="ij")  # (s, d) per sample
        # (s, d) of the sampled area's corners, (2, 2) each (see _planner_view)
        self._view_corners = np.meshgrid(self._stations[[0, -1]], self._lat[[0, -1]],
                                         indexing="ij")

    def _basis_range(self, s_lo: float, s_hi: float) -> tuple[int, int]:
        """The first and last control point whose basis function is non-zero on [s_lo, s_hi]."""
        nk = self._knots.size
        lo_j = max(0, math.floor((s_lo - self._knots[0]) / self.profile_config.knot_m) - 2)
        hi_j = min(nk - 1, math.ceil((s_hi - self._knots[0]) / self.profile_config.knot_m) + 2)
        return lo_j, hi_j

    def _interval_clamp(self, s_lo: float, s_hi: float) -> tuple[float, float]:
        """The knot coordinate's clamp: the intervals whose four points are in range."""
        lo_j, hi_j = self._basis_range(s_lo, s_hi)
        return float(lo_j + 1), hi_j - 2 + 1 - 1e-9

    def _sample(
        self, snapshot: MapSnapshot, forbidden: np.ndarray | None, origin: np.ndarray,
        tangent: np.ndarray, exempt: np.ndarray, threshold_j: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(blocked, hard, da*lambda, H) on the station x lateral grid (S, D); ``hard`` marks
        the blocked cells that are blocked by what is known (forbidden, not climbable, a hazard
        at a zero threshold, off the map), not merely by being unobserved."""
        zero_hazards_block = threshold_j <= self.config.zero_threshold_j
        if self._kernels_on and _ck is not None:
            known = readonly(snapshot.known, bool)
            return _ck.sample_grid(
                *self._grid, float(origin[0]), float(origin[1]), float(tangent[0]),
                float(tangent[1]), float(snapshot.origin_xy[0]), float(snapshot.origin_xy[1]),
                float(snapshot.resolution_m), readonly(snapshot.lambda_, float),
                readonly(snapshot.height_diff_m, float), known,
                known if forbidden is None else readonly(forbidden, bool),
                forbidden is not None, np.unique(np.asarray(exempt, np.int64)),
                float(self.wheel.wheel_radius_m), zero_hazards_block,
                float(snapshot.cell_area_m2))
        nrm = np.array([-tangent[1], tangent[0]])
        ss, dd = self._grid
        x = origin[0] + ss * tangent[0] + dd * nrm[0]
        y = origin[1] + ss * tangent[1] + dd * nrm[1]
        iy, ix = snapshot.world_to_cell(x, y)
        inside = snapshot.inside(iy, ix)
        iyc = np.clip(iy, 0, snapshot.shape[0] - 1)
        ixc = np.clip(ix, 0, snapshot.shape[1] - 1)
        lam = np.where(inside, snapshot.lambda_[iyc, ixc], 0.0)
        hgt = np.where(inside, snapshot.height_diff_m[iyc, ixc], 0.0)
        known = inside & snapshot.known[iyc, ixc]
        hard = known & (hgt >= self.wheel.wheel_radius_m)  # walls, poles, cones
        if forbidden is not None:
            hard |= inside & np.asarray(forbidden, bool)[iyc, ixc]
        if zero_hazards_block:
            hard |= known & (lam > 0.0)
        blocked = hard | ~known
        # the robot stands on the cells under it now: a roof lidar cannot see them
        free_now = np.isin(cell_keys(iy, ix), exempt)
        blocked &= ~free_now
        hard &= ~free_now
        return blocked, hard, lam * snapshot.cell_area_m2, hgt


    def _planner_view(
        self, snapshot: MapSnapshot, origin: np.ndarray, tangent: np.ndarray
    ) -> MapSnapshot:
        """The map as the planner sees it (:mod:`testbed.control.map_view`), filled only where
        the corridor can sample it: the bounding box of the station x lateral grid, widened by
        the farthest a fill can reach (an occlusion gap and its two ends, two hole passes), so
        every cell the step reads is filled exactly as on the whole map."""
        nrm = np.array([-tangent[1], tangent[0]])
        ss, dd = self._view_corners
        x = origin[0] + ss * tangent[0] + dd * nrm[0]
        y = origin[1] + ss * tangent[1] + dd * nrm[1]
        window = map_view.covering_window(snapshot, x, y, self.profile_config.occlusion_gap_m)
        if window is None:
            return snapshot
        return map_view.fill_window(
            snapshot, window, max_gap_m=self.profile_config.occlusion_gap_m,
            h_safe_m=self._h_safe_m, wheel_radius_m=self.wheel.wheel_radius_m,
            lambda_max_per_m2=self._lambda_max_per_m2, use_numba=self._kernels_on)


    def _coefficients(self, cor: _Corridor) -> tuple[np.ndarray, ...]:
        """Knot control points: the obstacle band, the hazard and the height are dilated two
        knots so the spline, which never leaves the hull of its local control points, is
        conservative; the route band is a plain sampling (a guide, not a safety bound)."""
        kn = self._knots
        st = cor.stations

        def window(values: np.ndarray, reduce: Any, ahead: float = 2 * self.profile_config.knot_m,
                   behind: float = 2 * self.profile_config.knot_m) -> np.ndarray:
            # the stations in [knot - behind, knot + ahead] (sorted: a slice), else the nearest
            if self._kernels_on and _ck is not None:
                return _ck.knot_windows(np.ascontiguousarray(st, float), kn,
                                        np.ascontiguousarray(values, float), ahead, behind,
                                        reduce is np.max)
            first = np.searchsorted(st, kn - behind, side="left")
            last = np.searchsorted(st, kn + ahead, side="right")
            nearest = np.abs(st[None, :] - kn[:, None]).argmin(axis=1)
            empty = last <= first
            first = np.where(empty, nearest, first)
            last = np.where(empty, nearest + 1, last)
            # every window as one padded row of station indices (repeating its first one)
            idx = first[:, None] + np.arange(int((last - first).max()))[None, :]
            idx = np.where(idx < last[:, None], idx, first[:, None])
            return reduce(values[idx], axis=1)

        lo = window(cor.lo, np.max)
        hi = window(cor.hi, np.min)
        # Lam is sampled at the knots, not ahead of them: the spline then rises over two knots
        # either side of a border, so the stages whose own collision term is bounded (see
        # _nlp) bracket the true border. (Sampling ahead made the rise end before it, and a
        # plan could cross the border itself at full speed after the rise.)
        lam = np.interp(kn, st, cor.lam_cum)
        # H must be there wherever Lam rises: two knots of spline support, one for the step
        h = window(cor.h_max, np.max, ahead=3 * self.profile_config.knot_m)
        route = np.interp(kn, st, cor.route)
        tol = self.route_config.route_tolerance_m
        # at the front row's station: the largest H back to the rear row (see _nlp)
        h_span = window(cor.h_max, np.max, ahead=3 * self.profile_config.knot_m,
                        behind=self.wheelbase + 2 * self.profile_config.knot_m)
        # The rear axle's band is the route band inside the free band, as one profile: a
        # spline is a convex combination of its control points, so the spline of the
        # pointwise max (min) is above (below) both splines. Two rows and two profile
        # evaluations a stage fewer than bounding the axle by each band, and at most a few cm
        # more conservative where the two bands cross.
        return (lo, hi, np.maximum(lo, route - tol), np.minimum(hi, route + tol), lam, h,
                h_span)

    def _hazard_caps(self, cor: _Corridor, threshold_j: float) -> np.ndarray:
        """Per station: the speed at which a row meeting the corridor's hazards there stays
        within the threshold (v_max where there is none). The solver's profiles spread a
        hazard over two knots either side, so the stations there are capped too, at the
        solver's threshold with a 10 % margin, for the largest H of the neighbourhood."""
        c = self.config
        hazard = np.diff(cor.lam_cum, prepend=0.0) > 0.0
        caps = np.full(cor.stations.size, self.v_max)
        if hazard.any():
            spread = math.ceil(2 * self.profile_config.knot_m / self.profile_config.station_m) + 1
            h_near = np.array([cor.h_max[max(i - spread, 0) : i + spread + 1].max()
                               for i in range(cor.stations.size)])
            near = np.convolve(hazard, np.ones(2 * spread + 1), mode="same") > 0
            if threshold_j > c.zero_threshold_j:
                thr = threshold_j * (1.0 - c.risk_margin) * 0.9
                caps[near] = np.minimum(self.wheel.max_speed_mps(thr, h_near[near]), self.v_max)
            else:
                caps[near] = 0.0
        return caps


@functools.lru_cache(maxsize=4)
def _gradient_weights(stations: bytes) -> tuple[Any, ...]:
    x = np.frombuffer(stations, float)
    dx = np.diff(x)
    if (dx == dx[0]).all():
        return (float(dx[0]),)
    dx1, dx2 = dx[0:-1], dx[1:]
    return (-(dx2) / (dx1 * (dx1 + dx2)), (dx2 - dx1) / (dx1 * dx2), dx1 / (dx2 * (dx1 + dx2)),
            float(dx[0]), float(dx[-1]))


def _gradient(f: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``np.gradient(f, x)`` of a 1-D ``f`` (first-order edges), the same floats, with the
    weights of the fixed stations ``x`` computed once (np.gradient's checks and weights took
    ~80 us a step)."""
    w = _gradient_weights(np.ascontiguousarray(x, float).tobytes())
    out = np.empty_like(f, dtype=float)
    if len(w) == 1:
        out[1:-1] = (f[2:] - f[:-2]) / (2.0 * w[0])
        dx0 = dxn = w[0]
    else:
        a, b, c, dx0, dxn = w
        out[1:-1] = a * f[:-2] + b * f[1:-1] + c * f[2:]
    out[0] = (f[1] - f[0]) / dx0
    out[-1] = (f[-1] - f[-2]) / dxn
    return out


def _frame(
    geo: PathGeometry, st: np.ndarray, lattice_m: float, snapshot: MapSnapshot,
    kernels: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Origin and unit tangent of the frame: on the segment of the reference path (geometry
    ``geo``, :func:`~testbed.control.reference.path_geometry`) nearest the rear axle,
    on a lattice of pitch ``lattice_m`` along the segment, the last lattice point behind the
    axle's projection. Anchored to the path, not to the robot, the knots and stations stay
    where they were from one step to the next, so the profiles of an unchanged map are
    unchanged and the shifted last plan stays near the optimum (a frame that moved with the
    robot re-sampled every border differently each step, and IPOPT needed 20-50 iterations to
    follow). The lattice's phase puts the origin on a map cell's centre along the tangent: on a
    path along the grid, stations spaced by the cell size then sample cell centres (on cell
    edges, rounding could skip a one-cell border and read its neighbour twice). ``kernels``:
    the nearest segment found by the compiled twin (the same index and fraction)."""
    a, seg = geo.start_xy, geo.seg_xy
    if kernels and _ck is not None:
        i, t = _ck.nearest_segment(a, seg, geo.len2_m2, float(st[0]), float(st[1]))
    else:
        i, t = nearest_segment(a, seg, geo.len2_m2, st[:2])
    length = math.sqrt(geo.len2_m2[i])
    tangent = seg[i] / length
    along = t * length
    res = snapshot.resolution_m
    centre = np.asarray(snapshot.origin_xy, float) + 0.5 * res  # a cell centre (world lattice)
    phase = float((centre - a[i]) @ tangent) % res
    k = math.floor((along - phase) / lattice_m + 1e-9)
    return a[i] + (k * lattice_m + phase) * tangent, tangent


def reference_offsets(geo: PathGeometry, origin: np.ndarray, tangent: np.ndarray,
                      stations: np.ndarray, sample_m: float = 0.1) -> np.ndarray | None:
    """The reference's lateral offset ``d`` at each station of the frame, or None where the
    reference is the frame's own line along all of them (a straight reference: the frame is
    laid on it, so nothing moves a float of the paper's corridor).

    The reference is sampled every ``sample_m`` from the frame's origin both ways for as long
    as its station keeps increasing ahead (decreasing behind): a route that turns by more than
    90 degrees from the frame holds its last offset beyond that point (the next frames,
    laid further along it, take the rest)."""
    nrm = np.array([-tangent[1], tangent[0]])
    s_o = arc_length_at(geo, float(origin[0]), float(origin[1]))
    span = float(stations[-1] - stations[0]) + 2.0
    arc = np.arange(max(s_o - span, 0.0), min(s_o + span, geo.length_m) + 1e-9, sample_m)
    if arc.size < 2:
        return None
    px = np.interp(arc, geo.s_cum_m, geo.points_xy[:, 0]) - origin[0]
    py = np.interp(arc, geo.s_cum_m, geo.points_xy[:, 1]) - origin[1]
    sk = px * tangent[0] + py * tangent[1]
    dk = px * nrm[0] + py * nrm[1]
    k0 = int(np.searchsorted(arc, s_o))
    k0 = min(k0, arc.size - 1)
    fwd = np.diff(sk[k0:]) > 0.0
    k1 = k0 + 1 + (int(np.argmin(fwd)) if not fwd.all() else fwd.size)
    back = np.diff(sk[:k0 + 1]) > 0.0
    ka = k0 - (int(np.argmin(back[::-1])) if not back.all() else back.size)
    sk, dk = sk[ka:k1], dk[ka:k1]
    if sk.size < 2 or float(np.abs(dk).max()) < 1e-9:
        return None
    return np.interp(stations, sk, dk)
