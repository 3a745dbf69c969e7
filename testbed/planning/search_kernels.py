"""The compiled route search: :mod:`testbed.planning.search_core`'s functions under
``numba.njit``, from the same code objects (nothing is written twice).

Each function is rebuilt over one shared namespace in which the names of the others are their
compiled versions, so a compiled function calls compiled functions. Compiled on first call and
cached on disk (``cache=True``).
"""

from __future__ import annotations

import types
from typing import Any

import numba

from testbed.planning import search_core

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
_namespace: dict[str, Any] = dict(vars(search_core))


def _compiled(fn: types.FunctionType) -> Any:
    rebuilt = types.FunctionType(fn.__code__, _namespace, fn.__name__, fn.__defaults__)
    rebuilt.__qualname__ = fn.__qualname__
    dispatcher = numba.njit(**_JIT)(rebuilt)
    _namespace[fn.__name__] = dispatcher
    return dispatcher


arc_pose = _compiled(search_core.arc_pose)
pose_status = _compiled(search_core.pose_status)
disc_hit = _compiled(search_core.disc_hit)
first_hit = _compiled(search_core.first_hit)
sample_cost = _compiled(search_core.sample_cost)
hybrid_astar = _compiled(search_core.hybrid_astar)
route_cost = _compiled(search_core.route_cost)
polyline_distance = _compiled(search_core.polyline_distance)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel now with the argument types the route
    layer passes, on a tiny open map, so that the first control step does not pay for it."""
    import numpy as np

    grid = np.full((12, 12), 5.0)
    mask = np.zeros((12, 12), bool)
    discs = np.array([0.0, 0.5])
    curvatures = np.array([-0.2, 0.0, 0.2])
    hybrid_astar(grid, grid, np.zeros((12, 12)), np.zeros((12, 12)), 0.0, 0.0, 0.1, 0.3, 0.6,
                 0.0, 0.9, 0.6, 0.2, discs, 0.2, 0.1, 0.5, 0.5, curvatures, 0.3, 3, 0.25, 16,
                 0.5, 0.5, 2.0, 50, 151, 1.5)
    poses = np.array([[0.3, 0.6, 0.0], [0.5, 0.6, 0.0]])
    route_cost(poses, grid, grid, np.zeros((12, 12)), np.zeros((12, 12)), 0.0, 0.0, 0.1, discs,
               0.2, 0.5, 0.3, 0.6, 0.5)
    polyline_distance(np.array([[0.0, 0.6], [1.2, 0.6]]), 0.0, 0.0, 0.1, 12, 12, 2.0)
    first_hit(mask, poses, 0.0, 0.0, 0.1, discs, 0.2, False)
    disc_hit(mask, 0.3, 0.6, 0.0, 0.0, 0.0, 0.1, discs, 0.2, True)
    arc_pose(0.0, 0.0, 0.0, 0.1, 0.5)
