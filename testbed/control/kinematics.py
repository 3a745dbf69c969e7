"""The paper's discrete Ackermann model at the rear axle (eq:discrete_model), written once.

State ``(x, y, yaw)`` of the rear-axle centre, controls ``(v, delta)``, wheelbase ``L``, step
``dt``::

    x'   = x   + dt v cos(yaw)
    y'   = y   + dt v sin(yaw)
    yaw' = yaw + dt v tan(delta) / L

:func:`advance` is the only place these equations are written. The NMPC's NLP, the rollouts of
plans and commands, the initial guesses and the shield's verification all go through it:

- numerically, as it is (Python floats and ``math``): :func:`rollout`;
- compiled: :func:`rollout`'s loop and the numba kernels call ``numba.njit(advance)`` (the
  same libm functions, so the same floats);
- symbolically: :func:`advance_symbolic` is the same code object with CasADi's ``cos``, ``sin``
  and ``tan`` in place of ``math``'s, so the NLP's dynamics are the model's own expression.

The model stops at once (``v`` is commanded directly) and is planar: it neglects the tyres'
slip, the drive's torque limit and the body's pitch and roll.
"""

from __future__ import annotations

import math
import types
from typing import Any

import numpy as np


def advance(
    x: float, y: float, yaw: float, v: float, delta: float, dt_s: float, wheelbase_m: float
) -> tuple[float, float, float]:
    """One model step from ``(x, y, yaw)`` under ``(v, delta)`` held for ``dt_s``."""
    return (
        x + dt_s * v * math.cos(yaw),
        y + dt_s * v * math.sin(yaw),
        yaw + dt_s * v * math.tan(delta) / wheelbase_m,
    )


def _symbolic(fn: types.FunctionType) -> types.FunctionType:
    import casadi

    return types.FunctionType(fn.__code__, {**fn.__globals__, "math": casadi}, fn.__name__)


def advance_symbolic(x: Any, u: Any, dt_s: float, wheelbase_m: float) -> Any:
    """:func:`advance` on CasADi expressions: ``x`` the state (3,), ``u`` the control (2,);
    returns the next state as a column."""
    import casadi

    global _advance_casadi
    if _advance_casadi is None:
        _advance_casadi = _symbolic(advance)
    return casadi.vertcat(*_advance_casadi(x[0], x[1], x[2], u[0], u[1], dt_s, wheelbase_m))


_advance_casadi: Any = None


def _rollout_into(out: np.ndarray, controls: np.ndarray, dt_s: float,
                  wheelbase_m: float) -> None:
    """Fill ``out[1:]`` from ``out[0]`` (the loop of :func:`rollout`, compiled or not)."""
    for k in range(controls.shape[0]):
        x, y, yaw = advance(out[k, 0], out[k, 1], out[k, 2], controls[k, 0], controls[k, 1],
                            dt_s, wheelbase_m)
        out[k + 1, 0] = x
        out[k + 1, 1] = y
        out[k + 1, 2] = yaw


def _compiled_rollout() -> Any:
    """:func:`_rollout_into` compiled with numba, calling the compiled :func:`advance` (the
    same code objects; None without numba)."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; the Python loop runs
        return None
    jit_advance = numba.njit(cache=True)(advance)
    loop = types.FunctionType(_rollout_into.__code__,
                              {**_rollout_into.__globals__, "advance": jit_advance},
                              "_rollout_into")
    return numba.njit(cache=True)(loop)


_rollout_kernel: Any = None


def rollout(state: Any, controls: Any, dt_s: float, wheelbase_m: float,
            use_numba: bool | None = None) -> np.ndarray:
    """Roll the model: ``(N, 2)`` controls ``(v, delta)`` from ``state`` -> ``(N+1, 3)`` poses,
    the first being ``state``. ``use_numba``: the compiled loop (default when numba is
    importable; the same floats) or the Python one (False)."""
    global _rollout_kernel
    controls = np.ascontiguousarray(controls, dtype=float).reshape(-1, 2)
    out = np.empty((controls.shape[0] + 1, 3))
    out[0] = np.asarray(state, float).reshape(-1)[:3]
    if use_numba is not False:
        if _rollout_kernel is None:
            _rollout_kernel = _compiled_rollout() or False
        if _rollout_kernel:
            _rollout_kernel(out, controls, float(dt_s), float(wheelbase_m))
            return out
        if use_numba:
            raise ImportError("use_numba=True but numba is not importable")
    _rollout_into(out, controls, float(dt_s), float(wheelbase_m))
    return out


def steer_for_curvature(curvature_per_m: float, wheelbase_m: float) -> float:
    """The steering angle whose rear-axle path has this curvature (1/m, left positive)."""
    return math.atan(wheelbase_m * curvature_per_m)
