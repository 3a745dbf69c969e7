"""Reference states for the NMPC from the scenario's reference path (a polyline)."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class PathGeometry:
    """What the controllers derive from a reference polyline, once per path (the path does not
    change during a run; :func:`path_geometry` caches it by value).

    Attributes:
        start_xy: ``(M - 1, 2)`` segment start points of the polyline as given.
        seg_xy: ``(M - 1, 2)`` segment vectors [m].
        len2_m2: ``(M - 1,)`` squared segment lengths, at least 1e-18 [m^2].
        points_xy: ``(K, 2)`` the polyline without repeated consecutive points (K >= 2).
        d_xy: ``(K - 1, 2)`` its segment vectors [m].
        d_len2_m2: their squared lengths, at least 1e-18 [m^2].
        d_s_cum_m: ``(K,)`` arc length at its vertices from ``sqrt(d_len2_m2)`` [m].
        d_len_m: ``(K - 1,)`` segment lengths by ``hypot`` [m].
        s_cum_m: ``(K,)`` arc length at the vertices from ``d_len_m`` [m].
        d_heading_rad: ``(K - 1,)`` the segments' headings (``arctan2``) [rad].
    """

    start_xy: np.ndarray
    seg_xy: np.ndarray
    len2_m2: np.ndarray
    points_xy: np.ndarray
    d_xy: np.ndarray
    d_len2_m2: np.ndarray
    d_s_cum_m: np.ndarray
    d_len_m: np.ndarray
    s_cum_m: np.ndarray
    d_heading_rad: np.ndarray

    @property
    def length_m(self) -> float:
        return float(self.s_cum_m[-1])


def _squared_lengths(seg: np.ndarray) -> np.ndarray:
    return np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-18)


@functools.lru_cache(maxsize=8)
def _geometry(raw: bytes, n_points: int) -> PathGeometry:
    path = np.frombuffer(raw, float).reshape(n_points, 2)
    keep = np.concatenate(([True], np.any(np.diff(path, axis=0) != 0.0, axis=1)))
    p = path[keep]
    if p.shape[0] < 2:
        raise ValueError("reference path needs two distinct points")
    d = np.diff(p, axis=0)
    d_len2 = _squared_lengths(d)
    d_len = np.hypot(d[:, 0], d[:, 1])
    seg = np.diff(path, axis=0)
    arrays = {
        "start_xy": path[:-1], "seg_xy": seg, "len2_m2": _squared_lengths(seg),
        "points_xy": p, "d_xy": d, "d_len2_m2": d_len2,
        "d_s_cum_m": np.concatenate(([0.0], np.cumsum(np.sqrt(d_len2)))),
        "d_len_m": d_len, "s_cum_m": np.concatenate(([0.0], np.cumsum(d_len))),
        "d_heading_rad": np.arctan2(d[:, 1], d[:, 0]),
    }
    for a in arrays.values():
        a.flags.writeable = False
    return PathGeometry(**arrays)


def path_geometry(path_xy: np.ndarray) -> PathGeometry:
    """The (cached) :class:`PathGeometry` of a polyline ``(M, 2)``.

    Raises:
        ValueError: not a finite ``(M >= 2, 2)`` array, or fewer than two distinct points.
    """
    p = np.asarray(path_xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"reference path must be a finite (M >= 2, 2) array, got {p.shape}")
    return _geometry(np.ascontiguousarray(p).tobytes(), p.shape[0])


def nearest_segment(
    start_xy: np.ndarray, seg_xy: np.ndarray, len2_m2: np.ndarray, xy: np.ndarray
) -> tuple[int, float]:
    """Index of the segment nearest to the point ``xy`` and the fraction ``t`` in [0, 1] of
    its foot point along it (the first segment of equal distance)."""
    t = np.clip(np.einsum("ij,ij->i", xy - start_xy, seg_xy) / len2_m2, 0.0, 1.0)
    proj = start_xy + t[:, None] * seg_xy
    i = int(np.argmin(np.sum((proj - xy) ** 2, axis=1)))
    return i, float(t[i])


def arc_length_at(geo: PathGeometry, x: float, y: float) -> float:
    """Arc length [m] of the point of the path (geometry ``geo``) closest to ``(x, y)``."""
    i, t = nearest_segment(geo.points_xy[:-1], geo.d_xy, geo.d_len2_m2, np.array([x, y]))
    return float(geo.d_s_cum_m[i] + t * np.sqrt(geo.d_len2_m2[i]))


def project_onto_path(path_xy: np.ndarray, x: float, y: float) -> float:
    """Arc length [m] of the point of the polyline ``path_xy (M, 2)`` closest to ``(x, y)``."""
    return arc_length_at(path_geometry(path_xy), x, y)


KNOWN_SAMPLE_M = 0.05  # how often reference_states checks that the path is in the known map (m)


def reference_states(
    path_xy: np.ndarray,
    state: tuple[float, float, float],
    n_steps: int,
    step_m: float,
    is_known: Callable[[np.ndarray, np.ndarray], np.ndarray],
    sample_m: float = KNOWN_SAMPLE_M,
) -> tuple[np.ndarray, float]:
    """Desired states ``x^r_0 .. x^r_N`` (``(N+1, 3)``: x, y, heading) along the path.

    ``x^r_k`` is ``k * step_m`` of arc length ahead of the robot's projection onto the path,
    clamped to the farthest arc length up to which the path stays inside the known map
    (``is_known(x, y) -> bool array``, checked every ``sample_m``) and to the path's end. The
    paper's goal term thus pulls toward "the farthest reference goal located in the perceived
    area". Headings are the path's tangent, unwrapped to within pi of the robot's yaw.

    Returns:
        ``(states, s_known)``: the states and the known arc length ahead of the robot [m].

    Raises:
        ValueError: fewer than two distinct points, or non-finite values.
    """
    geo = path_geometry(path_xy)
    p, seg, seg_len, s_cum = geo.points_xy, geo.d_xy, geo.d_len_m, geo.s_cum_m
    heading = geo.d_heading_rad
    x, y, yaw = (float(v) for v in state)
    s_end = geo.length_m
    s0 = arc_length_at(geo, x, y)
    s_far = min(s0 + n_steps * step_m, s_end)

    def at(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, seg_len.size - 1)
        t = (s - s_cum[i]) / seg_len[i]
        xy = p[i] + t[:, None] * seg[i]
        return xy[:, 0], xy[:, 1], heading[i]

    ss = np.arange(s0, s_far + 1e-9, sample_m)
    if ss.size == 0:
        ss = np.array([s0])
    sx, sy, _ = at(ss)
    ok = np.asarray(is_known(sx, sy), bool)
    if ok.all():
        s_known = s_far
    else:
        first_bad = int(np.argmin(ok))
        s_known = float(ss[first_bad - 1]) if first_bad > 0 else s0
    s_k = np.minimum(s0 + step_m * np.arange(n_steps + 1), s_known)
    rx, ry, rh = at(s_k)
    # unwrap progressively, starting within pi of the current yaw (Python floats: the same
    # floor modulo as numpy's, without a numpy call per state)
    out_h = np.empty_like(rh)
    prev = yaw
    two_pi = 2.0 * math.pi
    for k, h in enumerate(rh.tolist()):
        prev = prev + ((h - prev + math.pi) % two_pi - math.pi)
        out_h[k] = prev
    return np.stack((rx, ry, out_h), axis=1), s_known - s0
