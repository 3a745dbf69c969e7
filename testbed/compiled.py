"""The one rule for optional numba kernels (lidar sensor, planner map view, corridor NMPC):
``use_numba`` None runs them when numba is importable, True requires them, False runs the
numpy/Python reference. And the modes of the NMPC's native NLP functions
(:mod:`testbed.control.native`), here so that the command line and the run options name them
without importing CasADi."""

from __future__ import annotations

import typing
from typing import Any, Literal

import numpy as np

# "off": never; "cached": a library built before; "build": compile it when missing
NativeMode = Literal["off", "cached", "build"]
NATIVE_MODES: tuple[str, ...] = typing.get_args(NativeMode)


def use_kernels(use_numba: bool | None, available: bool) -> bool:
    """Whether to run the compiled kernels; ImportError when they are required but
    ``available`` (numba importable) is False."""
    if use_numba and not available:
        raise ImportError("use_numba=True but numba is not importable")
    return available if use_numba is None else bool(use_numba)


def readonly(a: Any, dtype: Any) -> np.ndarray:
    """A read-only C-contiguous view of ``a`` (a copy only if needed): kernels that take a map
    snapshot's arrays are compiled for read-only arrays, and numba types writable ones apart
    (a writable argument would compile a second version in the middle of a run)."""
    v = np.ascontiguousarray(a, dtype).view()
    v.flags.writeable = False
    return v
