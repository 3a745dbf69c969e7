"""The discrete choice, outside the NLP: which way around, where to change lanes.

Cells are *blocked* when unknown, forbidden (closed lane, off the road), off-map, not climbable
(H >= R: walls, poles, cones) or, at a zero threshold, hazardous (lambda > 0); *hard*-blocked
when blocked by what is known (all but unknown). For each route policy ("reference", "left",
"right": which run to keep where the free band forks) the band of free footprint positions is
propagated forward from the robot over the hard-blocked cells only - unobserved cells may still
open up, so they do not steer the route - and a *route* is laid in it: pure pursuit (90 % of
the steering limit) of the point nearest the reference, moved early toward what the band
requires further on, so that a lane change starts as soon as it is seen to be needed. The
NLP's band ``lo(s)``, ``hi(s)`` is the free run (now with unknown cells blocked) around the
route; where there is none, the corridor ends and the plan must stop before it. The controller
ranks the corridors (:meth:`~testbed.control.corridor.CorridorNMPC.step`): not closed by a
known obstacle first, then the route being driven (no dithering between sides), then the
reference, then the longest reach.

The loops have compiled twins (:mod:`testbed.control.corridor_kernels`, the same indices and
floats); the Python versions here are the reference.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from testbed.control import route_pursuit
from testbed.control.corridor.profiles import _ck, _gradient


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """How the route keeps clear of blocked cells and how closely the rear axle follows it."""

    lateral_margin_m: float = 0.1  # clearance kept between the footprint and blocked cells
    # half-width of the band around the route that the rear axle must keep to (hard): the
    # route is the discrete choice, the NLP optimises speed and steering inside it
    route_tolerance_m: float = 0.3


@dataclasses.dataclass
class _Corridor:
    """One route policy's corridor: its band, route and hazard profiles along the stations."""

    stations: np.ndarray  # (S,) s of each station
    lo: np.ndarray  # (S,) lowest allowed d of the axle centres (hard)
    hi: np.ndarray  # (S,) highest allowed d (hard)
    route: np.ndarray  # (S,) d of the route the rear axle follows (kinematically feasible)
    lam_cum: np.ndarray  # (S,) cumulative da*lambda of the leading row
    h_max: np.ndarray  # (S,) largest H reachable by the row at the station
    s_end: float  # stations >= s_end are not reachable (corridor ends)
    hard_end: bool  # it ends at something known (a hazard at 0 J, forbidden, unclimbable)
    name: str


class RoutePart:
    """The discrete route choice: a part of :class:`~testbed.control.corridor.CorridorNMPC`
    (its state: ``route_config``, ``half_width_m`` - half the footprint's width plus the
    margin -, the profiles' stations and lateral samples, the robot's limits)."""

    route_config: RouteConfig

    def _corridor(
        self, ok: np.ndarray, ok_hard: np.ndarray, lam_da: np.ndarray, hgt: np.ndarray,
        s0: float, d0: float, psi0: float, policy: str, cache: dict | None = None,
        ref_d: np.ndarray | None = None, ref_end_s: float = math.inf,
    ) -> _Corridor:
        """The free band of one route policy, the route inside it and its hazard profiles.

        ``policy`` decides at forks: "reference" keeps the run nearest the reference, "left" /
        "right" the leftmost / rightmost run. ``s0``, ``d0``, ``psi0``: the rear axle's
        station, lateral offset and heading in the frame. ``ok`` / ``ok_hard``: where a
        footprint centred on the station x lateral cell is clear of blocked / of hard-blocked
        cells
        (:meth:`_footprint_free`). ``cache``: a dict shared by the calls of one control step
        (the free runs of each station, and corridors already built for the same band).
        ``ref_d``: the reference's lateral offset at each station (None: 0, a reference along
        the frame), which the "reference" policy keeps nearest and the route is drawn to;
        ``ref_end_s``: the station of the reference's end (the band beyond does not steer the
        route).
        """
        cache = {} if cache is None else cache
        stations, lat = self._stations, self._lat
        step_s, step_d = self.profile_config.station_m, self.profile_config.lateral_m
        k_lat = math.ceil(self.half_width_m / step_d)
        D = ok.shape[1]
        i0 = int(np.argmin(np.abs(stations - s0)))
        if ref_d is None:
            ref_d = np.zeros(stations.size)
        # the reference's own lateral cell at each station
        j_ref = np.abs(lat[None, :] - ref_d[:, None]).argmin(axis=1).astype(np.int64)
        j0 = int(np.argmin(np.abs(lat - d0)))
        # 1. the route is chosen among what is known to be passable: unobserved cells may
        #    still open up, so they end the corridor (below) but do not steer the route
        lo_j, hi_j, i_end = self._choose_band(ok_hard, i0, j0, j_ref, policy, cache)
        lo_o, hi_o = lat[lo_j], lat[hi_j]
        hard_end = i_end >= 0
        s_end = float(stations[i_end]) - step_s if hard_end else float(stations[-1])
        key = (s_end, hard_end, lo_o.tobytes(), hi_o.tobytes())
        if key in cache:  # another policy made the same choices: the same corridor
            return dataclasses.replace(cache[key], name=policy)
        # a band that ends at something known and squeezes the reference out on its way there
        # (an edge at an angle across it): the plan stops before the end, so the route does
        # not swerve into the last sliver of band; it ignores the band from where the
        # reference leaves it for good
        s_steer = min(s_end, ref_end_s)
        if hard_end:
            inside = (lo_o[:i_end] <= ref_d[:i_end] + 1e-9) & (ref_d[:i_end] <= hi_o[:i_end] + 1e-9)
            if inside[: i0 + 1].all() and not inside[-1]:
                k = i_end - int(np.argmax(inside[::-1]))  # first station of the last outside run
                s_steer = min(s_steer, float(stations[k]))
        route = self._route(stations, lo_o, hi_o, s_steer, s0, d0, psi0, ref_d)
        # 2. the band the NLP may use: the free run (unobserved cells blocked) around the
        #    route at each station; where there is none, or the route leaves the known-free
        #    band, the corridor ends and the plan must stop before it
        # A robot inside the band's margin heading out of it cannot turn back without drifting
        # a little further out: near it the route may use the NLP's band grace (_nlp), the
        # share of the margin plus how far outside it is now, fading over the grace's reach.
        excess = max(float(lo_o[i0]) - d0, d0 - float(hi_o[i0]), 0.0)
        reach_m = self.v_max * self.nlp_config.grace_steps * self.config.dt_s
        fade = np.clip(1.0 - (stations - s0) / reach_m, 0.0, 1.0)
        grace_m = self.nlp_config.grace_share * self.route_config.lateral_margin_m
        tol = 0.5 * step_d + fade * (grace_m + excess)
        route_j = np.clip(np.rint((route - lat[0]) / step_d), 0, D - 1).astype(np.int64)
        off_band = (route < lo_o - tol) | (route > hi_o + tol)
        lo_j, hi_j, i_end = self._band_around_route(ok, route_j, off_band, i0, j0, cache)
        lo, hi = lat[lo_j], lat[hi_j]
        if i_end >= 0:
            s_end = min(s_end, float(stations[i_end]) - step_s)
        # hazard the leading row can meet: worst lateral placement near the route, in the band
        # the front axle runs slightly off the route
        spread = self.route_config.route_tolerance_m + 0.15
        if self._kernels_on and _ck is not None:
            row_mass, row_h = _ck.hazard_rows(
                np.ascontiguousarray(lam_da, float), np.ascontiguousarray(hgt, float),
                np.ascontiguousarray(lat, float), np.ascontiguousarray(lo, float),
                np.ascontiguousarray(hi, float), np.ascontiguousarray(route, float), spread,
                self.half_width_m, k_lat)
        else:
            row_mass, row_h = self._hazard_rows(lam_da, hgt, lo, hi, route, spread, k_lat)
        cor = _Corridor(stations, lo, hi, route, np.cumsum(row_mass), row_h, s_end, hard_end,
                        policy)
        cache[key] = cor
        return cor

    def _hazard_rows(
        self, lam_da: np.ndarray, hgt: np.ndarray, lo: np.ndarray, hi: np.ndarray,
        route: np.ndarray, spread: float, k_lat: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per station, the largest ``da * lambda`` a footprint row can sweep near the route in
        the band, and the largest H there (numpy reference of
        :func:`~testbed.control.corridor_kernels.hazard_rows`; vectorised over the stations:
        for each, the cells [a, b) a row can cover)."""
        lat = self._lat
        S, D = lam_da.shape
        c_lo = np.maximum(lo, route - spread)
        c_hi = np.minimum(hi, route + spread)
        swap = c_hi < c_lo
        c_lo, c_hi = np.where(swap, lo, c_lo), np.where(swap, hi, c_hi)
        a = np.searchsorted(lat, c_lo - self.half_width_m)
        b = np.minimum(np.searchsorted(lat, c_hi + self.half_width_m, side="right"), D)
        csum = np.concatenate([np.zeros((S, 1)), np.cumsum(lam_da, axis=1)], axis=1)
        rows = np.arange(S)
        w = 2 * k_lat + 1
        narrow = b - a <= w  # the row spans all of it: one sum
        row_mass = np.where(narrow, csum[rows, b] - csum[rows, np.minimum(a, b)], 0.0)
        if not narrow.all() and w <= D:
            # wider: the largest sum of a row-wide window inside [a, b)
            sums = csum[:, w:] - csum[:, :-w]  # (S, D - w + 1), window starting at j
            j = np.arange(sums.shape[1])
            inside = (j[None, :] >= a[:, None]) & (j[None, :] <= (b - w)[:, None])
            best = np.where(inside, sums, -np.inf).max(axis=1)
            row_mass = np.where(narrow, row_mass, best)
        cols = np.arange(D)
        cover = (cols[None, :] >= a[:, None]) & (cols[None, :] < b[:, None])
        row_h = np.where(cover, hgt, -np.inf).max(axis=1)
        empty = b <= a
        row_mass[empty] = 0.0
        row_h[empty] = 0.0
        return row_mass, row_h

    def _choose_band(
        self, ok_hard: np.ndarray, i0: int, j0: int, j_ref: np.ndarray, policy: str,
        cache: dict,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The free run (over ``ok_hard``) kept at each station by ``policy``: its first and
        last lateral index per station, and the station where no run continues the previous
        one (-1 if none; from there on the indices repeat). Behind and at the rear axle
        (``i <= i0``) it is the run around the robot (``j0``), or, when the robot stands inside
        an obstacle's lateral margin (its own cell in no run), the nearest run within the
        margin. Without that the corridor ended at the robot, and only a stop in place was
        feasible; the NLP's band grace lets the first stages return into the band."""
        reach = self._margin_cells
        if self._kernels_on:
            assert _ck is not None
            return _ck.choose_band(ok_hard, i0, j0, j_ref, _ck.POLICY_CODES[policy], reach)
        if "runs_hard" not in cache:
            cache["runs_hard"] = _runs(ok_hard)
        S = ok_hard.shape[0]
        lo_j = np.zeros(S, np.int64)
        hi_j = np.zeros(S, np.int64)
        cur: tuple[int, int] = (j0, j0)
        for i in range(S):
            runs = cache["runs_hard"][i]
            if i <= i0:
                pick = [r for r in runs if r[0] <= j0 <= r[1]]
                if not pick:  # the robot stands inside a margin: the nearest run in reach
                    near = [(r[0] - j0 if j0 < r[0] else j0 - r[1], r) for r in runs]
                    near = [(d, r) for d, r in near if d <= reach]
                    pick = [min(near, key=lambda dr: dr[0])[1]] if near else []
                cur = pick[0] if pick else (j0, j0)
            else:
                prev = cur
                cand = [r for r in runs if r[0] <= prev[1] and r[1] >= prev[0]]
                if not cand:
                    lo_j[i:], hi_j[i:] = lo_j[i - 1], hi_j[i - 1]
                    return lo_j, hi_j, i
                if policy == "left":
                    cur = max(cand, key=lambda r: r[1])
                elif policy == "right":
                    cur = min(cand, key=lambda r: r[0])
                else:
                    jr = int(j_ref[i])
                    cur = min(cand, key=lambda r: 0 if r[0] <= jr <= r[1]
                              else min(abs(r[0] - jr), abs(r[1] - jr)))
            lo_j[i], hi_j[i] = cur
        return lo_j, hi_j, -1

    def _band_around_route(
        self, ok: np.ndarray, route_j: np.ndarray, off_band: np.ndarray, i0: int, j0: int,
        cache: dict,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The free run (over ``ok``) at or next to the route's column at each station, as
        :meth:`_choose_band` returns it; ahead of the rear axle it ends where there is none or
        where the route is ``off_band``."""
        if self._kernels_on:
            assert _ck is not None
            return _ck.band_around_route(ok, route_j, off_band, i0, j0)
        if "runs" not in cache:
            cache["runs"] = _runs(ok)
        S = ok.shape[0]
        lo_j = np.zeros(S, np.int64)
        hi_j = np.zeros(S, np.int64)
        for i, (j, off) in enumerate(zip(route_j.tolist(), off_band.tolist(), strict=True)):
            runs = cache["runs"][i]
            pick = [r for r in runs if r[0] - 1 <= j <= r[1] + 1]
            if i <= i0:
                pick = pick or [r for r in runs if r[0] <= j0 <= r[1]] or [(j0, j0)]
            if i > i0 and (not pick or off):
                lo_j[i:], hi_j[i:] = lo_j[i - 1], hi_j[i - 1]
                return lo_j, hi_j, i
            lo_j[i], hi_j[i] = pick[0]
        return lo_j, hi_j, -1


    def _footprint_free(self, free: np.ndarray) -> np.ndarray:
        """Where a footprint (half-width plus margin across, a wheel radius along) centred on
        the station x lateral cell covers only ``free`` cells: a box sum of the blocked ones."""
        k_lat = math.ceil(self.half_width_m / self.profile_config.lateral_m)
        k_s = math.ceil(self.wheel.wheel_radius_m / self.profile_config.station_m)
        if self._kernels_on and _ck is not None:
            return _ck.footprint_free(np.ascontiguousarray(free, bool), k_s, k_lat)
        bad = np.pad((~free).astype(np.int32), ((k_s + 1, k_s), (k_lat + 1, k_lat)),
                     constant_values=1)
        c = bad.cumsum(axis=0).cumsum(axis=1)
        S, D = free.shape
        hs, hd = 2 * k_s + 1, 2 * k_lat + 1
        box = c[hs:hs + S, hd:hd + D] - c[:S, hd:hd + D] - c[hs:hs + S, :D] + c[:S, :D]
        return box == 0

    def _route(
        self, stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, s_end: float, s0: float,
        d0: float, psi0: float, ref_d: np.ndarray | None = None,
    ) -> np.ndarray:
        """Lateral offset of a kinematically feasible route from the rear axle's pose.

        The target at station s is the point nearest the reference (``ref_d``) in the band, moved
        early toward what the band requires further on (within ``(s' - s)^2 / (4 R)`` of it,
        with R three times the smallest turning radius, so a lane change starts as soon as it
        is seen to be needed, not at the last moment). The route is pure pursuit of that
        target with the model's steering limit (90 %), integrated along the path.
        """
        if ref_d is None:
            ref_d = np.zeros(stations.size)
        r_ant = 3.0 * self._r_min_m
        L = self.wheelbase
        look = max(1.5, 1.5 * L)
        # pursuit aims ``look`` ahead and so cuts corners: hold each requirement that long
        # (plus half a metre) after the band stops making it, or the route leaves too early
        hold = look + 0.5
        if self._kernels_on and _ck is not None:
            target = _ck.route_target(np.ascontiguousarray(stations, float),
                                      np.ascontiguousarray(lo, float),
                                      np.ascontiguousarray(hi, float), float(s_end), r_ant, hold,
                                      np.ascontiguousarray(ref_d, float))
        else:
            target = self._route_target(stations, lo, hi, s_end, r_ant, hold, ref_d)
        steer = 0.9 * self.steer_max
        ds = 0.05
        s_stop = float(stations[-1]) + look
        run = _ck.pursuit if self._kernels_on and _ck is not None else route_pursuit.pursuit
        s_path, d_path = run(stations, target, s0, d0, psi0, look, steer, L, ds, s_stop)
        route = np.interp(stations, s_path, d_path)
        back = stations < s0
        route[back] = d0 + (stations[back] - s0) * math.tan(psi0)
        return route

    @staticmethod
    def _route_target(stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, s_end: float,
                      r_ant: float, hold: float, pref: np.ndarray) -> np.ndarray:
        """The pursuit's target at each station (numpy reference of
        :func:`~testbed.control.corridor_kernels.route_target`)."""
        ahead = (stations[None, :] >= stations[:, None]) & (stations[None, :] < s_end)
        reach = (stations[None, :] - stations[:, None]) ** 2 / (4.0 * r_ant)
        lo_need = np.where(ahead, lo[None, :] - reach, -np.inf).max(axis=1)
        hi_need = np.where(ahead, hi[None, :] + reach, np.inf).min(axis=1)
        behind = (stations[None, :] <= stations[:, None]) & (
            stations[None, :] >= stations[:, None] - hold) & (stations[None, :] < s_end)
        lo_back = np.where(behind, lo[None, :], -np.inf).max(axis=1)
        hi_back = np.where(behind, hi[None, :], np.inf).min(axis=1)
        lo_t = np.maximum(np.maximum(lo, lo_need), lo_back)
        hi_t = np.maximum(np.minimum(np.minimum(hi, hi_need), hi_back), lo_t)
        return np.minimum(np.maximum(pref, lo_t), hi_t)


def _onto_route(
    xr: np.ndarray, cor: _Corridor, origin: np.ndarray, tangent: np.ndarray
) -> np.ndarray:
    """The reference states ``(n + 1, 3)`` moved sideways onto the corridor's route, at the
    same stations, heading along the route. Where the route is the reference, unchanged."""
    nrm = np.array([-tangent[1], tangent[0]])
    s_ref = (xr[:, :2] - origin) @ tangent
    d_route = np.interp(s_ref, cor.stations, cor.route)
    slope = np.interp(s_ref, cor.stations, _gradient(cor.route, cor.stations))
    out = xr.copy()
    out[:, :2] = origin + s_ref[:, None] * tangent + d_route[:, None] * nrm
    frame_yaw = math.atan2(tangent[1], tangent[0])
    yaw = frame_yaw + np.arctan(slope)
    # keep the reference's yaw branch (continuous with the robot's)
    out[:, 2] = xr[:, 2] + (yaw - xr[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def _runs(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """For each row of a 2-D bool array, the inclusive index ranges of its True runs."""
    rows, cols = mask.shape
    padded = np.zeros((rows, cols + 2), np.int8)
    padded[:, 1:-1] = mask
    step = np.diff(padded, axis=1)
    r_start, c_start = np.nonzero(step == 1)  # row-major: runs in order within each row
    c_end = np.nonzero(step == -1)[1] - 1
    out: list[list[tuple[int, int]]] = [[] for _ in range(rows)]
    for r, a, b in zip(r_start.tolist(), c_start.tolist(), c_end.tolist(), strict=True):
        out[r].append((a, b))
    return out
