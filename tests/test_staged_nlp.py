"""The stage-by-stage NLP (testbed.control.staged_nlp) against CasADi's own derivatives of the
same NLP written as one graph: values, Jacobian and Hessian, on a small optimal-control-like
problem with every feature the corridor NMPC uses (blocks of one and of many stages, per-stage
constants and parameters, shared derived values, a summed row, a placeholder for a read)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from testbed.control import staged_nlp as staged

N = 5  # stages 0..N; variables x_0..x_N then u_0..u_{N-1}
N_W = 2 * N + 1
N_P = 2 + N + 1  # a, b, then a reference per stage
CONSTS = np.linspace(0.5, 1.5, N - 2)  # per-stage constants of stages 2..N-1 (else 1)


def _x(k: int) -> int:
    return k


def _u(k: int) -> int:
    return N + 1 + k


def _terms(k: int, x: dict, u: dict, q: object, c: object, p: object, d: object, read: object):
    """Stage k's (cost, rows, sum term), written once for both formulations."""
    if k == 0:
        return ((x[0] - q) ** 2 + u[0] ** 2, [x[0] - p[0]], x[0] ** 2 * u[0])
    step = x[k] - x[k - 1] - c * ca.sin(u[k - 1])
    if k == N:
        return 10.0 * (x[k] - q) ** 2, [step], x[k] ** 3 * read
    return ((x[k] - q) ** 2 + c * u[k] ** 4,
            [step, ca.exp(x[k]) * u[k] * read - d[0]], x[0] * x[k] * u[k - 1] ** 2)


def _read_of(x_k: object, p: object) -> object:
    # piecewise constant in the variables, like a spline's control points read by index
    return ca.floor(x_k) * p[1] + 1.0


def _whole() -> tuple[dict, object]:
    w = ca.SX.sym("w", N_W)
    p = ca.SX.sym("p", N_P)
    d = ca.vertcat(p[1] ** 2)
    x = {k: w[_x(k)] for k in range(N + 1)}
    u = {k: w[_u(k)] for k in range(N)}
    f, g, s = 0, [], 0
    for k in range(N + 1):
        c = CONSTS[k - 2] if 1 < k < N else 1.0
        fk, rows, sk = _terms(k, x, u, p[2 + k], c, p, d, _read_of(x[k], p))
        f, g, s = f + fk, g + rows, s + sk
    g.append(p[0] * s - 1.0)
    return {"x": w, "p": p, "f": f, "g": ca.vertcat(*g)}, p


def _blocks(p: object, d: object) -> list[staged.StageBlock]:
    blocks = []
    # stage 1 apart: its predecessor is the first stage (one variable, not two)
    for stages in ([0], [1], list(range(2, N)), [N]):
        k = stages[0]
        refs = [0] if k == 0 else sorted({0, k - 1, k})
        xs = {j: ca.SX.sym(f"x{j}") for j in refs}
        us = {j: ca.SX.sym(f"u{j}") for j in refs if j < N and j in (k, k - 1)}
        q = ca.SX.sym("q")
        c = ca.SX.sym("c") if len(stages) > 1 else ca.SX(0, 1)
        held = ca.SX.sym("held")
        fk, rows, sk = _terms(k, xs, us, q, c if len(stages) > 1 else 1.0, p, d, held)
        z_slots = [("x", j) for j in refs] + [("u", j) for j in sorted(us)]
        z = ca.vertcat(*[(xs if kind == "x" else us)[j] for kind, j in z_slots])

        def index(s: int, k: int = k, z_slots: list = z_slots) -> list[int]:
            return [(_x if kind == "x" else _u)(j if j == 0 else j - k + s) for kind, j in z_slots]

        blocks.append(staged.StageBlock(
            name=f"toy{k}", z=z, c=c, q=q, f=fk, rows=ca.vertcat(*rows), sums=ca.vertcat(sk),
            lookups=((held, _read_of(xs[k], p)),),
            var_index=np.array([index(s) for s in stages], int),
            param_index=np.array([[2 + s] for s in stages], int),
            consts=(CONSTS[[s - 2 for s in stages]].reshape(-1, 1) if len(stages) > 1
                    else np.zeros((1, 0)))))
    return blocks


@pytest.fixture(scope="module")
def both() -> tuple[dict, dict, ca.Function]:
    whole, _ = _whole()
    p = ca.SX.sym("p", N_P)
    d = ca.SX.sym("d", 1)
    S = ca.SX.sym("S")
    nlp, derivatives = staged.staged_nlp(N_W, N_P, p, _blocks(p, d), (d, ca.vertcat(p[1] ** 2)),
                                         (S, p[0] * S - 1.0))
    own = ca.nlpsol("own", "ipopt", whole, {"ipopt.print_level": 0, "print_time": False})
    return nlp, derivatives, own


def test_the_stages_give_the_whole_graphs_values_and_derivatives(both) -> None:
    nlp, derivatives, own = both
    fg = ca.Function("fg", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    rng = np.random.default_rng(0)
    for _ in range(5):
        w = rng.uniform(-1.5, 1.5, N_W)
        p = rng.uniform(0.5, 2.0, N_P)
        lam_g = rng.normal(size=nlp["g"].numel())
        f, g = (np.asarray(v).ravel() for v in fg(w, p))
        f_ref = float(own.get_function("nlp_f")(w, p))
        g_ref = np.asarray(own.get_function("nlp_g")(w, p)).ravel()
        np.testing.assert_allclose(f, f_ref, rtol=1e-14)
        np.testing.assert_allclose(g, g_ref, rtol=1e-14, atol=1e-14)
        for option, name, args in (("grad_f", "nlp_grad_f", (w, p)),
                                   ("jac_g", "nlp_jac_g", (w, p)),
                                   ("hess_lag", "nlp_hess_l", (w, p, 0.7, lam_g))):
            ours, theirs = derivatives[option](*args), own.get_function(name)(*args)
            ours = ours if isinstance(ours, tuple) else (ours,)
            theirs = theirs if isinstance(theirs, tuple) else (theirs,)
            for x, y in zip(ours, theirs, strict=True):
                np.testing.assert_allclose(np.asarray(ca.DM(x)), np.asarray(ca.DM(y)),
                                           rtol=1e-13, atol=1e-13, err_msg=name)
        hess = derivatives["hess_lag"](w, p, 0.7, lam_g)
        assert ca.DM(hess).sparsity().is_triu()  # IPOPT's convention


def test_a_read_is_a_constant_to_the_derivatives(both) -> None:
    # the read (floor of a variable) is piecewise constant: across a step of its floor the
    # values jump, but the derivatives see none of it, as CasADi's own see none of floor's
    _, derivatives, _ = both
    p = np.full(N_P, 1.0)
    w = np.full(N_W, 0.3)
    lam = np.zeros(2 * N + 1)
    lam[-1] = 1.0  # the summed row alone
    h = ca.DM(derivatives["hess_lag"](w, p, 0.0, lam)).full()
    # the last stage's sum term is x_N^3 * read: its second derivative 6 x_N * read (read = 1)
    assert h[_x(N), _x(N)] == pytest.approx(p[0] * 6.0 * w[_x(N)] * 1.0, rel=1e-14)


def test_blocks_check_their_shapes() -> None:
    z = ca.SX.sym("z", 2)
    with pytest.raises(ValueError, match="var_index"):
        staged.StageBlock(name="bad", z=z, c=ca.SX(0, 1), q=ca.SX(0, 1), f=z[0], rows=z,
                          sums=ca.SX(0, 1), lookups=(), var_index=np.zeros((3, 1), int),
                          param_index=np.zeros((3, 0), int), consts=np.zeros((3, 0)))


def test_a_block_may_not_repeat_a_variable() -> None:
    # the Hessian's assembly keeps one of each symmetric pair by the NLP's order of variables
    z = ca.SX.sym("z", 2)
    with pytest.raises(ValueError, match="repeats a variable"):
        staged.StageBlock(name="twice", z=z, c=ca.SX(0, 1), q=ca.SX(0, 1), f=z[0] * z[1],
                          rows=z, sums=ca.SX(0, 1), lookups=(),
                          var_index=np.array([[0, 1], [2, 2]]),
                          param_index=np.zeros((2, 0), int), consts=np.zeros((2, 0)))
