"""BufferedNLP (testbed.control.nlp_call): an nlpsol through bound numpy buffers gives the
dict call's results exactly, and keeps its contract (defaults, fixed inputs, errors, stats)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from testbed.control.nlp_call import BufferedNLP

_OPTS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}


def _solver(**extra) -> ca.Function:
    # Rosenbrock with a parameter and a disc constraint: a few iterations, active constraint
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": (1 - x[0]) ** 2 + p * (x[1] - x[0] ** 2) ** 2,
           "g": x[0] ** 2 + x[1] ** 2}
    return ca.nlpsol("rosen", "ipopt", nlp, {**_OPTS, **extra})


BOUNDS = {"lbx": [-2.0, -2.0], "ubx": [2.0, 2.0], "lbg": [-np.inf], "ubg": [0.8]}


def test_same_results_as_the_dict_call_and_the_stats_of_the_last_call() -> None:
    f = _solver()
    fast = BufferedNLP(f, BOUNDS)
    for p, x0 in ((100.0, [-1.0, 1.0]), (10.0, [0.5, 0.0]), (1.0, [0.0, 0.0])):
        ref = f(x0=x0, p=p, **BOUNDS)
        ref_iters = f.stats()["iter_count"]
        out = fast(x0=x0, p=p)
        for name in ("x", "f", "g", "lam_x", "lam_g", "lam_p"):
            np.testing.assert_array_equal(out[name], np.asarray(ref[name]).reshape(-1))
        assert fast.stats()["iter_count"] == ref_iters > 0
        assert fast.stats()["success"]
    assert out["g"][0] <= 0.8 + 1e-6  # the disc constraint bound is the fixed one


def test_inputs_not_given_again_return_to_the_defaults() -> None:
    f = _solver(**{"ipopt.warm_start_init_point": "yes"})
    fast = BufferedNLP(f, BOUNDS)
    first = fast(x0=[-1.0, 1.0], p=100.0)
    fast(x0=[-1.0, 1.0], p=100.0, lam_x0=first["lam_x"], lam_g0=first["lam_g"] + 5.0)
    again = fast(x0=[-1.0, 1.0], p=100.0)  # the multipliers are 0 again, as in a fresh call
    np.testing.assert_array_equal(again["x"], first["x"])
    returned = fast(x0=[0.0, 0.0], p=1.0)
    returned["x"][:] = 99.0  # outputs are copies: the next call is not affected
    np.testing.assert_array_equal(fast(x0=[0.0, 0.0], p=1.0)["x"], f(
        x0=[0.0, 0.0], p=1.0, **BOUNDS)["x"].full().reshape(-1))


def test_bad_inputs_and_solver_errors() -> None:
    fast = BufferedNLP(_solver(), BOUNDS)
    with pytest.raises(ValueError, match="fixed"):
        fast(x0=[0.0, 0.0], lbx=[0.0, 0.0])
    with pytest.raises(ValueError, match="x0 has 3 values"):
        fast(x0=[0.0, 0.0, 0.0])
    with pytest.raises(KeyError, match="lam_z"):
        fast(lam_z=[0.0])
    # an ill-posed problem raises inside the solver: a RuntimeError, as with the dict call
    bad = BufferedNLP(_solver(), {**BOUNDS, "lbg": [1.0], "ubg": [0.0]})
    with pytest.raises(RuntimeError):
        bad(x0=[0.0, 0.0], p=1.0)
