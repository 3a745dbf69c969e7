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
sample_cost = _compiled(search_core.sample_cost)
hybrid_astar = _compiled(search_core.hybrid_astar)
route_cost = _compiled(search_core.route_cost)
polyline_distance = _compiled(search_core.polyline_distance)
