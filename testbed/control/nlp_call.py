"""An ``nlpsol`` called through CasADi's zero-copy function buffers.

``solver(x0=..., p=..., ...)`` converts every input to a CasADi matrix and returns every output
as one (eight inputs and six outputs for the corridor NMPC, about 0.15-0.3 ms a solve, element
by element). :class:`BufferedNLP` instead binds numpy arrays to the solver's inputs and outputs
once (``Function.buffer``): a call copies the given inputs into them, runs the solver, and
returns copies of the outputs. The solver computes the same thing; exceptions raised inside it
still arrive as ``RuntimeError``.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


class BufferedNLP:
    """``nlpsol`` ``solver`` with persistent input and output arrays.

    Args:
        solver: the ``nlpsol`` Function.
        fixed: inputs that never change (e.g. the bounds ``lbx``, ``ubx``, ``lbg``, ``ubg``),
            bound once.

    Calling it with keyword inputs (``x0``, ``p``, ``lam_x0``, ``lam_g0``...) returns a dict
    of every output as a new 1-D array; inputs neither given nor fixed take ``nlpsol``'s
    defaults (0). :meth:`stats` are the last call's.
    """

    def __init__(self, solver: ca.Function, fixed: dict[str, Any] | None = None) -> None:
        self.solver = solver
        self._buffer, self._eval = solver.buffer()
        self._inputs = {name: np.zeros(solver.size1_in(i) * solver.size2_in(i))
                        for i, name in enumerate(solver.name_in())}
        self._outputs = {name: np.zeros(solver.size1_out(i) * solver.size2_out(i))
                         for i, name in enumerate(solver.name_out())}
        for i, name in enumerate(solver.name_in()):
            self._buffer.set_arg(i, memoryview(self._inputs[name]))
        for i, name in enumerate(solver.name_out()):
            self._buffer.set_res(i, memoryview(self._outputs[name]))
        self._fixed = frozenset(fixed or ())
        for name, value in (fixed or {}).items():
            self._set(name, value)
        self._given: set[str] = set()

    def _set(self, name: str, value: Any) -> None:
        if name not in self._inputs:
            raise KeyError(f"{name!r} is not an input of {self.solver.name()}")
        target = self._inputs[name]
        flat = np.asarray(value, float).reshape(-1)
        if flat.size != target.size:
            raise ValueError(f"{name} has {flat.size} values, {self.solver.name()} takes "
                             f"{target.size}")
        target[:] = flat

    def __call__(self, **inputs: Any) -> dict[str, np.ndarray]:
        for name in self._given - inputs.keys():
            self._inputs[name][:] = 0.0  # not given this time: nlpsol's default
        for name, value in inputs.items():
            if name in self._fixed:
                raise ValueError(f"{name} is fixed at construction")
            self._set(name, value)
        self._given = set(inputs)
        self._eval()
        return {name: out.copy() for name, out in self._outputs.items()}

    def stats(self) -> dict[str, Any]:
        """The last call's statistics (the buffer's own memory, not the solver's)."""
        return self._buffer.stats()
