"""The one rule for optional numba kernels (lidar sensor, planner map view, corridor NMPC):
``use_numba`` None runs them when numba is importable, True requires them, False runs the
numpy/Python reference."""

from __future__ import annotations


def use_kernels(use_numba: bool | None, available: bool) -> bool:
    """Whether to run the compiled kernels; ImportError when they are required but
    ``available`` (numba importable) is False."""
    if use_numba and not available:
        raise ImportError("use_numba=True but numba is not importable")
    return available if use_numba is None else bool(use_numba)
