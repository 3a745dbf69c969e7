"""The NMPC's NLP functions as native code (testbed.control.native): the same plans, bit for
bit, as the expression graphs; and every way the build can fail falls back to the graphs."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from nmpc_scene import CAR, config, drive, road_map

from testbed.control import native
from testbed.control.corridor import CorridorNMPC

# a 6-step horizon: the C code of the 30-step NLP takes a minute to compile, this one seconds
_HORIZON = 6


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path))
    return tmp_path


def _built(mode: str, **kw) -> CorridorNMPC:
    c = CorridorNMPC(config(horizon_steps=_HORIZON), CAR, native=mode, **kw)
    c.ensure_built()
    return c


@pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")
def test_native_functions_give_the_graphs_plans_bit_for_bit(cache) -> None:
    notes: list[str] = []
    fast = _built("build", on_native_build=notes.append)
    assert fast.native_library is not None and fast.native_build_s > 0
    assert len(notes) == 1 and "compiling" in notes[0]
    graphs = _built("off")
    assert graphs.native_library is None
    snap = road_map()
    # up to the border at 3 J: its last plans bind the risk constraint (2.85 J = 95 % of 3 J)
    a, _ = drive(fast, snap, [11.0, 4.0, 0.0], 3.0, 30)
    b, _ = drive(graphs, snap, [11.0, 4.0, 0.0], 3.0, 30)
    assert sum(r.exact_risk_j > 2.8 for _, r in a) >= 5
    assert max(r.iterations for _, r in a) >= 10  # not only one-iteration warm solves
    for (_, ra), (_, rb) in zip(a, b, strict=True):
        assert ra.speed_mps == rb.speed_mps and ra.steer_rad == rb.steer_rad
        assert np.array_equal(ra.plan_xy_yaw, rb.plan_xy_yaw)
        assert ra.iterations == rb.iterations and ra.exact_risk_j == rb.exact_risk_j
    # a second controller loads the library without compiling
    again = _built("cached", on_native_build=notes.append)
    assert again.native_library == fast.native_library and again.native_build_s == 0.0
    assert len(notes) == 1


@pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")
def test_the_constraint_memo_answers_every_point_from_its_own_evaluation(cache) -> None:
    """nlp_g and nlp_jac_g share one evaluation per (x, p) (native.memoize_constraints): each
    call must give the graphs' floats at its own point, whatever was asked before."""
    c = _built("build")
    assert c.native_library is not None
    nlp = c._nlp()[0]
    graphs = ca.nlpsol("graphs", "ipopt", nlp, c.native_options)
    g_vm, jac_vm = graphs.get_function("nlp_g"), graphs.get_function("nlp_jac_g")
    g_lib = ca.external("nlp_g", c.native_library)
    jac_lib = ca.external("nlp_jac_g", c.native_library)
    rng = np.random.default_rng(7)
    x1 = rng.normal(size=nlp["x"].numel())
    p1 = rng.normal(size=nlp["p"].numel())
    x2 = x1.copy()
    x2[3] = np.nextafter(x2[3], np.inf)  # one ulp in one entry is another point
    p2 = p1.copy()
    p2[-1] += 1.0
    n_zero = np.zeros_like(x1)

    def same_g(x: np.ndarray, p: np.ndarray) -> None:
        assert np.array_equal(np.asarray(g_lib(x, p)), np.asarray(g_vm(x, p)))

    def same_jac(x: np.ndarray, p: np.ndarray) -> None:
        g_a, j_a = jac_lib(x, p)
        g_b, j_b = jac_vm(x, p)
        assert np.array_equal(np.asarray(g_a), np.asarray(g_b))
        assert j_a.sparsity() == j_b.sparsity()
        assert np.array_equal(np.asarray(j_a.nonzeros()), np.asarray(j_b.nonzeros()))

    # g then the Jacobian at the same point (the memo's hit), then every kind of change
    for step in ((same_g, x1, p1), (same_jac, x1, p1), (same_g, x2, p1), (same_jac, x2, p1),
                 (same_jac, x2, p2), (same_g, x2, p2), (same_g, x1, p1), (same_jac, n_zero, p1),
                 (same_g, -n_zero, p1), (same_jac, x1, p2)):
        check, x, p = step
        check(x, p)
    # and the source had the shape the memo is written for (or it would silently be gone)
    source = native.generated_source(graphs, cache / "probe.c")
    assert native.memoize_constraints(source, jac_vm) is not None


def test_cached_mode_never_compiles(cache, monkeypatch) -> None:
    monkeypatch.setattr(native.subprocess, "run", _forbidden_run)
    monkeypatch.setattr(native, "_compiler_id", lambda compiler: "cc 0")
    c = _built("cached")
    assert c.native_library is None and "testbed compile" in c.native_note
    assert list(cache.iterdir()) == []


def _forbidden_run(*args, **kwargs):
    raise AssertionError("compiled in cached mode")


def test_no_compiler_falls_back_to_the_graphs(cache, monkeypatch) -> None:
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    c = _built("build")
    assert c.native_library is None and "no C compiler" in c.native_note
    assert c.step([0.0, 4.0, 0.0], road_map(False), np.array([[0, 4], [40, 4]]), 3.0).no_plan \
        is None


def test_a_failed_build_falls_back_and_says_why(cache, monkeypatch) -> None:
    monkeypatch.setenv("CC", "false")  # exits 1 without a word
    c = _built("build")
    assert c.native_library is None and "C build failed" in c.native_note
    assert list(cache.glob("*.so")) == []  # nothing half-built is left to be loaded


@pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")
def test_a_library_that_does_not_load_falls_back(cache) -> None:
    probe = CorridorNMPC(config(horizon_steps=_HORIZON), CAR, native="off")
    key = native.library_key(probe._nlp()[0], native._compiler_id(native.find_compiler()),
                             probe.native_options)
    (cache / f"corridor_nmpc-{key}.so").write_bytes(b"not a shared library")
    c = _built("cached")
    assert c.native_library is None and "did not load" in c.native_note
    r = c.step([0.0, 4.0, 0.0], road_map(False), np.array([[0, 4], [40, 4]]), 3.0)
    assert r.no_plan is None and r.speed_mps > 0


def test_the_key_follows_the_nlp() -> None:
    def key(**kw) -> str:
        c = CorridorNMPC(config(horizon_steps=_HORIZON, **kw), CAR, native="off")
        return native.library_key(c._nlp()[0], "cc 0")

    assert key() == key()
    assert key() != key(w_v=0.2)  # a cost weight is in the graph
    assert key() != native.library_key(
        CorridorNMPC(config(horizon_steps=_HORIZON), CAR, native="off")._nlp()[0], "cc 1")


def test_the_key_follows_the_options_that_shape_the_generated_code() -> None:
    nlp = CorridorNMPC(config(horizon_steps=_HORIZON), CAR, native="off")._nlp()[0]

    def key(options: dict) -> str:
        return native.library_key(nlp, "cc 0", options)

    base = {"calc_lam_p": False, "print_time": False, "ipopt.tol": 1e-4}
    assert key(base) == key(dict(reversed(list(base.items()))))  # order does not matter
    # CasADi's options and the Hessian approximation decide which functions are generated
    assert key(base) != key({**base, "calc_lam_p": True})
    assert key(base) != key({**base, "ipopt.hessian_approximation": "limited-memory"})
    assert key(base) != key({**base, "ipopt": {"hessian_approximation": "limited-memory"}})
    # IPOPT's run-time options do not
    assert key(base) == key({**base, "ipopt.tol": 1e-8, "ipopt.max_iter": 3})
    assert key(base) == key({**base, "ipopt": {"mu_init": 1e-5}})


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path / "a"))
    assert native.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("TESTBED_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert native.cache_dir() == tmp_path / "x" / "testbed"
