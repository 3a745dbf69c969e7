"""Pure pursuit of a lateral target along a straight frame: the route integrator of
:meth:`testbed.control.corridor.route.RoutePart._route`.

Plain numpy and math, written so that it runs both interpreted (without numba, or with
``use_numba=False``) and compiled: :mod:`testbed.control.corridor_kernels` compiles this very
function, so the two paths cannot drift apart.
"""

from __future__ import annotations

import math

import numpy as np


def pursuit(
    xs: np.ndarray, ys: np.ndarray, s0: float, d0: float, psi0: float, look: float,
    steer: float, wheelbase: float, ds: float, s_stop: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pure pursuit of the piecewise-linear target ``ys(xs)`` (``xs`` increasing) from the pose
    (s0, d0, psi0), aiming ``look`` ahead, steering clipped at ``steer`` (rad), integrated in
    arc-length steps of ``ds`` (m) until ``s >= s_stop``. Returns the path's (s, d) samples."""
    cap = 16
    s_path = np.empty(cap)
    d_path = np.empty(cap)
    s, d, psi = s0, d0, psi0
    s_path[0], d_path[0] = s, d
    n = 1
    last = xs.size - 1
    while s < s_stop:
        s_look = s + look
        j = np.searchsorted(xs, s_look, side="right") - 1
        if j < 0:
            d_look = ys[0]
        elif j >= last:
            d_look = ys[last]
        else:
            d_look = ys[j] + (ys[j + 1] - ys[j]) * (s_look - xs[j]) / (xs[j + 1] - xs[j])
        alpha = math.atan2(d_look - d, look) - psi
        delta = max(-steer, min(steer, math.atan2(2.0 * wheelbase * math.sin(alpha), look)))
        s += ds * math.cos(psi)
        d += ds * math.sin(psi)
        psi += ds * math.tan(delta) / wheelbase
        if n == cap:  # grow by doubling (no lists: the compiled version has none)
            cap *= 2
            s_new = np.empty(cap)
            d_new = np.empty(cap)
            # element by element: a compiled slice copy also compiles numba's message for
            # mismatched shapes (string formatting, ~2.4 s CPU on a cold cache)
            for k in range(n):
                s_new[k] = s_path[k]
                d_new[k] = d_path[k]
            s_path, d_path = s_new, d_new
        s_path[n], d_path[n] = s, d
        n += 1
    return s_path[:n], d_path[:n]
