"""Reference states for the NMPC from the scenario's reference path (a polyline)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def project_onto_path(path_xy: np.ndarray, x: float, y: float) -> float:
    """Arc length [m] of the point of the polyline ``path_xy (M, 2)`` closest to ``(x, y)``."""
    a = path_xy[:-1]
    d = np.diff(path_xy, axis=0)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    t = np.clip(np.einsum("ij,ij->i", np.array([x, y]) - a, d) / seg_len2, 0.0, 1.0)
    proj = a + t[:, None] * d
    dist2 = np.sum((proj - np.array([x, y])) ** 2, axis=1)
    i = int(np.argmin(dist2))
    s_cum = np.concatenate(([0.0], np.cumsum(np.sqrt(seg_len2))))
    return float(s_cum[i] + t[i] * np.sqrt(seg_len2[i]))


def reference_states(
    path_xy: np.ndarray,
    state: tuple[float, float, float],
    n_steps: int,
    step_m: float,
    is_known: Callable[[np.ndarray, np.ndarray], np.ndarray],
    sample_m: float = 0.05,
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
    p = np.asarray(path_xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"reference path must be a finite (M >= 2, 2) array, got {p.shape}")
    keep = np.concatenate(([True], np.any(np.diff(p, axis=0) != 0.0, axis=1)))
    p = p[keep]
    if p.shape[0] < 2:
        raise ValueError("reference path needs two distinct points")
    x, y, yaw = (float(v) for v in state)
    seg = np.diff(p, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    s_cum = np.concatenate(([0.0], np.cumsum(seg_len)))
    s_end = float(s_cum[-1])
    s0 = project_onto_path(p, x, y)
    s_far = min(s0 + n_steps * step_m, s_end)

    def at(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, seg_len.size - 1)
        t = (s - s_cum[i]) / seg_len[i]
        xy = p[i] + t[:, None] * seg[i]
        return xy[:, 0], xy[:, 1], np.arctan2(seg[i, 1], seg[i, 0])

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
