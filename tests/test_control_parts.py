"""Unit checks of the NMPC's parts: the kinematic model, reference states, verification."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from testbed.control.kinematics import rollout
from testbed.control.reference import path_geometry, project_onto_path, reference_states
from testbed.control.verify import sanitize, start_risk, verify_plan
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import Footprint, WheelModel

WHEEL = WheelModel(150_000.0, 50.0, 0.25)
FOOT = Footprint(width_m=0.7, row_offsets_m=(0.9, 0.0))


def test_reference_states_follow_the_path_and_stop_at_the_unknown():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert project_onto_path(path, 3.0, 0.4) == pytest.approx(3.0)
    assert project_onto_path(path, 10.4, 2.0) == pytest.approx(12.0)
    ref, ahead = reference_states(path, (2.0, 0.1, 0.0), 10, 0.15, lambda x, y: x < 1e9)
    np.testing.assert_allclose(ref[:, 0], 2.0 + 0.15 * np.arange(11), atol=1e-12)
    np.testing.assert_allclose(ref[:, 1:], 0.0, atol=1e-12)
    assert ahead == pytest.approx(1.5)
    # known only for x < 2.8: the goal term pulls to the farthest known reference point
    ref, ahead = reference_states(path, (2.0, 0.0, 0.0), 10, 0.15, lambda x, y: x < 2.8)
    assert ref[-1, 0] == pytest.approx(2.75, abs=0.051)
    assert np.all(np.diff(ref[:, 0]) >= 0)
    # around the corner: heading pi/2, unwrapped near the robot's yaw (2 pi + ...)
    ref, _ = reference_states(path, (10.0, 1.0, 2 * math.pi + 1.5), 5, 0.5, lambda x, y: x < 1e9)
    np.testing.assert_allclose(ref[:, 2], 2 * math.pi + math.pi / 2, atol=1e-12)
    # a full circle (the path's heading crosses +-pi): unwrapped continuously from the yaw
    ang = np.linspace(0.0, 2 * math.pi, 73)
    circle = np.column_stack((5 * np.cos(ang), 5 * np.sin(ang)))
    ref, _ = reference_states(circle, (5.0, 0.0, math.pi / 2 - 4 * math.pi), 60, 0.5,
                              lambda x, y: x < 1e9)
    tangent = math.pi / 2 - 4 * math.pi + np.arange(61) * 0.5 / 5  # d(heading)/ds = 1/R
    np.testing.assert_allclose(ref[:, 2], tangent, atol=2 * math.pi / 72)
    assert np.all(np.abs(np.diff(ref[:, 2])) < 0.2)
    with pytest.raises(ValueError):
        reference_states(np.array([[0.0, 0.0]]), (0, 0, 0), 5, 0.1, lambda x, y: x < 1)


def test_path_geometry_is_cached_by_value_and_skips_repeated_points():
    path = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]])
    geo = path_geometry(path)
    assert geo is path_geometry(path.copy())  # same values: the cached geometry
    assert geo.points_xy.shape == (3, 2) and geo.length_m == pytest.approx(11.0, abs=1e-12)
    np.testing.assert_allclose(geo.s_cum_m, [0.0, 5.0, 11.0], atol=1e-12)
    assert geo.seg_xy.shape == (3, 2) and geo.len2_m2[1] == 1e-18  # the path as given
    assert not geo.points_xy.flags.writeable
    # a repeated point no longer offsets the arc length (it used to add t * 1e-9 m)
    assert project_onto_path(path, 4.0, 6.0) == 7.0
    moved = path.copy()
    moved[-1, 1] = 20.0  # another path: another geometry, not the cached one
    assert path_geometry(moved).length_m == pytest.approx(21.0, abs=1e-12)
    for bad in (np.zeros((1, 2)), np.array([[0.0, 0.0], [0.0, 0.0]]),
                np.array([[0.0, 0.0], [np.nan, 1.0]])):
        with pytest.raises(ValueError):
            path_geometry(bad)


def test_kinematic_model_closed_form():
    # constant v and delta: a circle of radius L / tan(delta) through the start
    L, v, d, dt = 0.9, 1.0, 0.15, 0.001
    poses = rollout(np.zeros(3), np.tile([v, d], (2000, 1)), dt, L)
    radius = L / math.tan(d)
    centre = np.array([0.0, radius])
    dist = np.hypot(poses[:, 0] - centre[0], poses[:, 1] - centre[1])
    assert np.max(np.abs(dist - radius)) < 5e-3  # explicit Euler, 2 m arc, dt = 1 ms
    assert poses[-1, 2] == pytest.approx(2000 * dt * v * math.tan(d) / L, rel=1e-12)


def test_sanitize_and_verify():
    lam = np.zeros((40, 40))
    lam[:, 32] = np.nan
    snap, bad = sanitize(MapSnapshot.synthetic(lam, 0.0))
    assert bad == 40 and not snap.known[:, 32].any() and np.all(np.isfinite(snap.lambda_))
    # finite values whose sum overflows are not bad cells; an inf H alone is one
    huge = MapSnapshot.synthetic(np.full((40, 40), 1e307), 0.0)
    assert sanitize(huge) == (huge, 0)
    hgt = np.zeros((40, 40))
    hgt[3, 4] = -np.inf
    one, bad = sanitize(MapSnapshot.synthetic(np.zeros((40, 40)), hgt))
    assert bad == 1 and not one.known[3, 4] and one.height_diff_m[3, 4] == 0.0
    st = np.array([1.0, 2.0, 0.0])
    exempt, _ = start_risk(snap, st, FOOT)
    u = np.tile([1.0, 0.0], (10, 1))
    poses = rollout(st, u, 0.1, 0.9)  # front axle reaches x = 2.9 m, before column 32 (x = 3.2 m)
    ok = verify_plan(snap, poses, u[:, 0], 0.0, WHEEL, FOOT, None, exempt)
    assert ok.ok and ok.exact_risk_j == 0.0
    far = rollout(st, np.tile([1.5, 0.0], (10, 1)), 0.1, 0.9)  # front axle to x = 3.4 m
    v = verify_plan(snap, far, np.full(10, 1.5), 0.0, WHEEL, FOOT, None, exempt)
    assert not v.ok and "unknown" in v.reason
    forb = np.zeros((40, 40), bool)
    forb[:, 22] = True
    v = verify_plan(snap, poses, u[:, 0], 0.0, WHEEL, FOOT, forb, exempt)
    assert not v.ok and "forbidden" in v.reason
    haz = MapSnapshot.synthetic(np.where(np.arange(40) == 24, 500.0, 0.0)[None].repeat(40, 0), 0.07)
    v = verify_plan(haz, poses, u[:, 0], 3.0, WHEEL, FOOT, None, exempt)
    assert not v.ok and "over the threshold" in v.reason


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_cell_check_gives_the_numpy_verdicts(seed: int) -> None:
    from testbed.control import verify

    if verify._kernels is None:
        pytest.skip("numba not importable")
    rng = np.random.default_rng(seed)
    reasons = set()
    for trial in range(30):
        ny, nx = 40, 60
        known = rng.random((ny, nx)) > [0.0, 0.01, 0.05][trial % 3]
        lam = np.where(rng.random((ny, nx)) < 0.05, rng.uniform(0, 800, (ny, nx)), 0.0)
        snap = MapSnapshot.synthetic(lam, 0.06, known=known, origin_xy=(-0.5, -2.0))
        forbidden = (rng.random((ny, nx)) < 0.01) if trial % 2 else None
        st = np.array([rng.uniform(0.0, 2.0), rng.uniform(-0.5, 0.5), rng.normal(0.0, 0.3)])
        u = np.column_stack((rng.uniform(0.0, 1.5, 12), rng.uniform(-0.2, 0.2, 12)))
        poses = rollout(st, u, 0.1, 0.9)  # some run off the map's end
        exempt, _ = start_risk(snap, st, FOOT)
        thr = float(rng.choice([0.0, 3.0, 40.0]))
        ref = verify_plan(snap, poses, u[:, 0], thr, WHEEL, FOOT, forbidden, exempt,
                          use_numba=False)
        out = verify_plan(snap, poses, u[:, 0], thr, WHEEL, FOOT, forbidden, exempt,
                          use_numba=True)
        assert (out.ok, out.reason, out.exact_risk_j) == (ref.ok, ref.reason, ref.exact_risk_j)
        reasons.add("ok" if ref.ok else next(
            (w for w in ("unknown", "forbidden", "threshold") if w in ref.reason), ref.reason))
    # verified; refused for an unknown cell, for a forbidden one, for the risk
    assert reasons == {"ok", "unknown", "forbidden", "threshold"}, reasons


def test_warm_up_compiles_the_cell_check_verify_plan_calls() -> None:
    # a fresh interpreter: one signature from the warm-up, none added by verify_plan's calls
    from testbed.control import verify

    if verify._kernels is None:
        pytest.skip("numba not importable")
    probe = textwrap.dedent("""
        import numpy as np
        from testbed.control import verify
        from testbed.control.kinematics import rollout
        from testbed.mapping.snapshot import MapSnapshot
        from testbed.risk import Footprint, WheelModel
        verify.warm_up()
        k = verify._kernels.first_bad_cell
        print(len(k.signatures))
        wheel, foot = WheelModel(150_000.0, 50.0, 0.25), Footprint(0.7, (0.9, 0.0))
        snap = MapSnapshot.synthetic(np.zeros((40, 40)), 0.0)
        st = np.array([1.0, 2.0, 0.0])
        u = np.tile([1.0, 0.0], (10, 1))
        exempt, _ = verify.start_risk(snap, st, foot)
        for forbidden in (None, np.zeros((40, 40), bool)):
            verify.verify_plan(snap, rollout(st, u, 0.1, 0.9), u[:, 0], 3.0, wheel, foot,
                               forbidden, exempt)
        print(len(k.signatures))
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["1", "1"]


@pytest.mark.parametrize("seed", range(3))
def test_the_route_slope_is_numpys_gradient_float_for_float(seed: int) -> None:
    from testbed.control.corridor.profiles import _gradient

    rng = np.random.default_rng(seed)
    for n in (2, 3, 17, 116):
        uniform = np.arange(n) * 0.25  # exactly uniform: numpy's scalar-spacing branch
        lattice = np.arange(-1.0, -1.0 + 0.1 * n - 1e-9, 0.1)[:n]  # arange: not exactly
        uneven = np.cumsum(rng.uniform(0.05, 0.2, n))
        for x in (uniform, lattice, uneven):
            for _ in range(20):
                f = rng.normal(size=n) * rng.uniform(0.0, 5.0)
                assert np.array_equal(_gradient(f, x), np.gradient(f, x))
