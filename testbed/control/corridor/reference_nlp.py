"""The tested reference: the controller's NLP as one SX graph of the whole horizon.

The controller solves the staged NLP (:meth:`~testbed.control.corridor.nlp.NLPPart._nlp`). This
module writes the same stages' terms (:meth:`~testbed.control.corridor.nlp.NLPPart._stage_terms`)
into one graph of the whole horizon, for the tests and the baseline of ``testbed bench nmpc``
only:

- with the spline reads as placeholders and derivative functions taken with the read points as
  constants (:func:`_lookup_derivatives`): what the staged NLP is tested against (the same
  constraints bit for bit, derivatives within 5e-13 relative);
- ``naive``: the profiles evaluated as plain sums of every basis function a stage can reach
  (the same spline, the textbook way): the bench's plain Opti + IPOPT baseline.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import casadi as ca

from testbed.control.corridor.nlp import _merged_reads, _StageView
from testbed.control.corridor.profiles import _interval_points

if TYPE_CHECKING:
    from testbed.control.corridor.controller import CorridorNMPC


def _lookup_derivatives(
    w: Any, p: Any, f: Any, g: Any, lookups: list[tuple[Any, Any]]
) -> tuple[dict[str, Any], dict[str, ca.Function]]:
    """The NLP ``{x, p, f, g}`` and IPOPT's derivative functions for an NLP whose spline
    control points stand as placeholders in ``f`` and ``g``: ``lookups`` pairs each placeholder
    with the indexed read it stands for (``_interval_points`` at ``i = floor(t)``).

    The interval index is piecewise constant in the variables, so the control points it reads
    are constants to every derivative. The gradient, the Jacobian and the Lagrangian's Hessian
    are therefore taken with the placeholders as constants, and the reads put in afterwards:
    the derivative graphs only contain the cubics. (CasADi's own derivatives of the graph with
    the calls in it differentiate through the reads: a Hessian of 110 000 instructions with
    2 600 calls of the reads' derivatives, against 47 000 here; declaring the reads not
    differentiable makes CasADi put NaN there.) The names and signatures are those ``nlpsol``
    gives its own functions, so that the native library exports them under the names IPOPT's
    interface loads.
    """
    held = ca.vertcat(*[ph for ph, _ in lookups])
    read = ca.vertcat(*[call for _, call in lookups])
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", g.shape[0])
    grad_f = ca.gradient(f, w)
    jac_g = ca.jacobian(g, w)
    hess = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0])
    f_r, g_r, grad_r, jac_r, hess_r = ca.substitute([f, g, grad_f, jac_g, hess], [held], [read])
    hess_r = ca.cse(hess_r)  # 9 % fewer instructions (none fewer in the others)
    xp, names = [w, p], ["x", "p"]
    derivatives = {
        "grad_f": ca.Function("nlp_grad_f", xp, [f_r, grad_r], names, ["f", "grad_f_x"]),
        "jac_g": ca.Function("nlp_jac_g", xp, [g_r, jac_r], names, ["g", "jac_g_x"]),
        "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess_r],
                                [*names, "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
    }
    return {"x": w, "p": p, "f": f_r, "g": g_r}, derivatives


def whole_horizon_nlp(
    ctl: CorridorNMPC, naive: bool = False
) -> tuple[dict, list, list, dict[str, ca.Function] | None]:
    """The controller's NLP ``{x, p, f, g}`` as one SX graph of the whole horizon, its row
    bounds (lbg, ubg) and IPOPT's derivative functions (:func:`_lookup_derivatives`; None when
    ``naive``: then the profiles are plain sums of basis functions and CasADi's own
    derivatives apply). The same variables, parameters and rows, in the same order, as the
    staged NLP's."""
    n = ctl.config.horizon_steps
    p, P = ctl._parameters()
    X = ca.SX.sym("X", 3, n + 1)
    U = ca.SX.sym("U", 2, n)
    lookups: list[tuple[Any, Any, Any]] | None = None if naive else []

    view = _StageView(ctl, lambda j: X[:, j], lambda j: U[:, j], lambda j: P["xr"][:, j],
                      P, ctl._stage_clamp, ctl._fade, lookups)
    shared = ctl._shared_terms(P, lookups)
    g: list[Any] = []
    lbg: list[float] = []
    ubg: list[float] = []
    J: Any = 0
    risk: Any = None
    for k in range(n + 1):
        stage = ctl._stage_terms(k, view, P, shared)
        g += stage.rows
        lbg += [lo for lo, _ in stage.bounds]
        ubg += [hi for _, hi in stage.bounds]
        for term in stage.cost:
            J += term
        risk = stage.risk if risk is None else risk + stage.risk
    g.append(ctl._risk_row(P, risk))
    lbg.append(-ca.inf)
    ubg.append(0.0)
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    gv = ca.vertcat(*g)
    if lookups is None:
        return {"x": w, "p": p, "f": J, "g": gv}, lbg, ubg, None
    merged, reads = _merged_reads(ca.vertcat(J, gv), lookups,
                                  _interval_points(ctl._knots.size))
    nlp, derivatives = _lookup_derivatives(w, p, merged[0], merged[1:], reads)
    return nlp, lbg, ubg, derivatives
