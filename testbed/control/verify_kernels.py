"""Compiled (numba) cell check of :func:`testbed.control.verify.verify_plan`.

Imported by :mod:`testbed.control.verify` only when numba is importable; the numpy code there
stays the reference (``tests/test_control_parts.py`` compares the two on random maps and
plans). Compiled on first call (see :func:`warm_up`) and cached on disk.
"""

from __future__ import annotations

import numba
import numpy as np

from testbed.control import kinematics

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def first_bad_cell(
    cells: np.ndarray, known: np.ndarray, forbidden: np.ndarray, has_forbidden: bool,
    exempt_sorted: np.ndarray,
) -> tuple[int, bool]:
    """The first of ``cells (n, 2)`` (iy, ix) that is unknown, off the window or forbidden and
    not exempt (its ``verify.cell_keys`` key not in ``exempt_sorted``), and whether it is
    forbidden; ``(-1, False)`` when every cell may be entered."""
    ny, nx = known.shape
    n_ex = exempt_sorted.size
    for i in range(cells.shape[0]):
        iy, ix = cells[i, 0], cells[i, 1]
        inside = 0 <= iy < ny and 0 <= ix < nx
        banned = has_forbidden and inside and forbidden[iy, ix]
        if inside and known[iy, ix] and not banned:
            continue
        key = (iy + (1 << 20)) * (1 << 21) + ix + (1 << 20)
        k = np.searchsorted(exempt_sorted, key)
        if k < n_ex and exempt_sorted[k] == key:
            continue
        return i, banned
    return -1, False


def warm_up() -> None:
    """Compile (or load from the disk cache) the kernel for the argument types verify_plan
    passes: read-only masks and keys, the path model's cells. And the shield's rollout
    (:func:`testbed.control.kinematics.rollout`, compiled on its first call), which every
    check starts from: here it is compiled with the other kernels, on a cold cache in the
    compile helper's share too (:mod:`testbed.startup`), not in the first control step."""
    mask = np.ones((2, 2), bool)
    keys = np.zeros(1, np.int64)
    mask.flags.writeable = keys.flags.writeable = False
    first_bad_cell(np.zeros((1, 2), np.int64), mask, mask, False, keys)
    kinematics.rollout(np.zeros(3), np.zeros((1, 2)), 0.1, 1.0)
