"""The corridor NMPC's discrete choice: the compiled kernels give the Python reference's results.

The behaviour itself (which side, where the corridor ends, the route's lane change) is tested in
``test_corridor_nmpc.py`` on the default path, the kernels; here both paths run on seeded
random free-space masks (forks, dead ends, narrow gaps) and must agree exactly.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from nmpc_scene import CAR

from testbed.control import NMPCConfig, corridor
from testbed.control.corridor import profiles, route
from testbed.control.reference import nearest_segment, path_geometry

pytestmark = pytest.mark.skipif(profiles._ck is None, reason="numba not importable")


def _controllers() -> tuple[corridor.CorridorNMPC, corridor.CorridorNMPC]:
    # the discrete choice needs no solver: nothing is built
    return (corridor.CorridorNMPC(NMPCConfig(), CAR, use_numba=False),
            corridor.CorridorNMPC(NMPCConfig(), CAR, use_numba=True))


def _random_free(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Free space with obstacles of random size, and now and then a wall with gaps."""
    free = np.ones(shape, bool)
    for _ in range(rng.integers(0, 25)):
        i, j = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        free[i : i + rng.integers(1, 15), j : j + rng.integers(1, 30)] = False
    if rng.random() < 0.5:  # a wall across with one or two gaps: forks and dead ends
        i = rng.integers(shape[0] // 3, shape[0])
        free[i : i + 3] = False
        for _ in range(rng.integers(0, 3)):
            j = rng.integers(0, shape[1])
            free[i : i + 3, j : j + rng.integers(3, 20)] = True
    return free


@pytest.mark.parametrize("seed", range(10))
def test_band_choice_and_band_around_route_match_the_python_loops(seed: int) -> None:
    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    shape = (py._stations.size, py._lat.size)
    for _ in range(6):
        ok_hard = _random_free(rng, shape)
        ok = ok_hard & (rng.random(shape) > 0.02)  # unobserved cells too
        i0 = int(rng.integers(0, 15))
        j0 = int(rng.integers(0, shape[1]))
        # a reference that wanders across the frame (a curved one), per station
        j_ref = np.clip(int(rng.integers(0, shape[1])) + np.cumsum(rng.integers(-1, 2, shape[0])),
                        0, shape[1] - 1).astype(np.int64)
        for policy in ("reference", "left", "right"):
            ref = py._choose_band(ok_hard, i0, j0, j_ref, policy, {})
            out = nb._choose_band(ok_hard, i0, j0, j_ref, policy, {})
            np.testing.assert_array_equal(ref[0], out[0])
            np.testing.assert_array_equal(ref[1], out[1])
            assert ref[2] == out[2]
        route_j = np.clip(j0 + np.cumsum(rng.integers(-1, 2, shape[0])), 0, shape[1] - 1)
        off_band = rng.random(shape[0]) < 0.03
        ref = py._band_around_route(ok, route_j, off_band, i0, j0, {})
        out = nb._band_around_route(ok, route_j, off_band, i0, j0, {})
        np.testing.assert_array_equal(ref[0], out[0])
        np.testing.assert_array_equal(ref[1], out[1])
        assert ref[2] == out[2]


@pytest.mark.parametrize("seed", range(5))
def test_the_compiled_route_matches_the_interpreted_one(seed: int) -> None:
    # one pursuit source (route_pursuit), run by numba and by the interpreter
    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    st = py._stations
    for _ in range(8):
        # a band that moves sideways (a lane change, a swerve) and may end early
        centre = np.cumsum(rng.normal(0.0, 0.05, st.size))
        half = rng.uniform(0.3, 1.5)
        s_end = float(st[-1]) if rng.random() < 0.5 else float(rng.uniform(2.0, st[-1]))
        args = (st, centre - half, centre + half, s_end, float(rng.uniform(0.0, 0.2)),
                float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.15, 0.15)),
                np.cumsum(rng.normal(0.0, 0.03, st.size)))
        np.testing.assert_allclose(nb._route(*args), py._route(*args), rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_the_compiled_route_target_and_rollout_give_numpys_floats(seed: int) -> None:
    from testbed.control import corridor_kernels as k
    from testbed.control.kinematics import rollout

    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    st = py._stations
    for _ in range(8):
        centre = np.cumsum(rng.normal(0.0, 0.08, st.size))
        lo = centre - rng.uniform(0.2, 1.5, st.size)
        hi = np.maximum(centre + rng.uniform(-0.3, 1.5, st.size), lo)  # some zero-width
        s_end = float(st[-1]) if rng.random() < 0.3 else float(rng.uniform(0.0, st[-1]))
        r_ant, hold = float(rng.uniform(5.0, 20.0)), float(rng.uniform(0.5, 3.0))
        pref = np.cumsum(rng.normal(0.0, 0.05, st.size))  # a curved reference's offsets
        ref = py._route_target(st, lo, hi, s_end, r_ant, hold, pref)
        np.testing.assert_array_equal(k.route_target(st, lo, hi, s_end, r_ant, hold, pref), ref)
        controls = np.column_stack((rng.uniform(0.0, 1.5, 30), rng.uniform(-0.2, 0.2, 30)))
        state = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-4, 4)])
        np.testing.assert_array_equal(nb._simulate(state, controls),
                                      rollout(state, controls, 0.1, CAR.wheelbase_m))
        assert py._simulate(state, controls) is not None  # the reference path runs too


@pytest.mark.parametrize("seed", range(5))
def test_the_compiled_hazard_rows_give_numpys_floats(seed: int) -> None:
    from testbed.control import corridor_kernels as k

    rng = np.random.default_rng(seed)
    py, _ = _controllers()
    lat = py._lat
    S, D = py._stations.size, lat.size
    for trial in range(10):
        lam_da = np.where(rng.random((S, D)) < 0.1, rng.uniform(0.0, 2.0, (S, D)), 0.0)
        hgt = np.where(rng.random((S, D)) < 0.2, rng.uniform(0.0, 0.3, (S, D)), 0.0)
        centre = np.cumsum(rng.normal(0.0, 0.1, S))
        lo = centre - rng.uniform(0.0, 3.0, S)
        hi = centre + rng.uniform(-1.0, 3.0, S)  # some bands empty or inverted
        route = centre + rng.normal(0.0, 0.5, S)
        spread = float(rng.uniform(0.0, 0.6))
        # narrow and wide rows; a row wider than the grid (no window fits: 0, as numpy)
        k_lat = [math.ceil(py.half_width_m / 0.1), 2, D][trial % 3]
        ref = py._hazard_rows(lam_da, hgt, lo, hi, route, spread, k_lat)
        out = k.hazard_rows(lam_da, hgt, lat, lo, hi, route, spread, py.half_width_m, k_lat)
        np.testing.assert_array_equal(out[0], ref[0])
        np.testing.assert_array_equal(out[1], ref[1])
        assert (ref[0] > 0).any() and (ref[1] == 0).any()


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_knot_windows_give_numpys_control_points(seed: int) -> None:
    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    for trial in range(8):
        # with fewer stations than knots (odd trials), the end knots' windows hold no station
        # and take the nearest one's value
        st = py._stations if trial % 2 == 0 else py._stations[15:-20]
        centre = np.cumsum(rng.normal(0.0, 0.1, st.size))
        lo, hi = centre - rng.uniform(0.3, 2.0, st.size), centre + rng.uniform(0.3, 2.0, st.size)
        lam_cum = np.cumsum(np.where(rng.random(st.size) < 0.1, rng.uniform(0, 2, st.size), 0))
        h_max = np.where(rng.random(st.size) < 0.2, rng.uniform(0.0, 0.3, st.size), 0.0)
        cor = route._Corridor(st, lo, hi, centre, lam_cum, h_max, float(st[-1]), False,
                                 "reference")
        for a, b in zip(py._coefficients(cor), nb._coefficients(cor), strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_map_sampling_and_box_sums_match_numpy(seed: int) -> None:
    from testbed.control.verify import cell_keys
    from testbed.mapping import MapSnapshot

    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    for trial in range(6):
        ny, nx = 80, 120
        lam = np.where(rng.random((ny, nx)) < 0.1, rng.uniform(0, 20, (ny, nx)), 0.0)
        hgt = np.where(rng.random((ny, nx)) < 0.15, rng.uniform(0, 0.4, (ny, nx)), 0.0)
        known = rng.random((ny, nx)) > 0.2
        snap = MapSnapshot.synthetic(lam, hgt, resolution_m=0.1,
                                     origin_xy=(rng.uniform(-5, 0), rng.uniform(-5, 0)),
                                     known=known)
        forbidden = rng.random((ny, nx)) < 0.05 if trial % 2 else None
        heading = rng.uniform(-np.pi, np.pi)
        tangent = np.array([np.cos(heading), np.sin(heading)])
        origin = np.array(snap.cell_center(ny // 2, nx // 2)) + rng.normal(0, 0.3, 2)
        # the cells under the car: scattered (some off the map), a footprint's block (here
        # partly off the map: the kernel searches only inside the block's bounding box), none
        if trial % 3 == 0:
            exempt = cell_keys(rng.integers(-5, ny + 5, 30), rng.integers(-5, nx + 5, 30))
        elif trial % 3 == 1:
            cy, cx = snap.world_to_cell(origin[0], origin[1])  # under the grid's origin
            iy0, ix0 = int(cy) - 3, int(cx) - 6
            by, bx = np.meshgrid(np.arange(iy0, iy0 + 7), np.arange(ix0, ix0 + 12),
                                 indexing="ij")
            exempt = cell_keys(by.ravel(), bx.ravel())
        else:
            exempt = np.zeros(0, np.int64)
        threshold = 0.0 if trial % 3 == 0 else 3.0
        ref = py._sample(snap, forbidden, origin, tangent, exempt, threshold)
        out = nb._sample(snap, forbidden, origin, tangent, exempt, threshold)
        for a, b in zip(ref, out, strict=True):
            np.testing.assert_array_equal(a, b)
        assert ref[0].any() and not ref[0].all()  # the grid does cross the map's edges
        if trial % 3 == 1:  # the block frees cells the map blocks
            plain = py._sample(snap, forbidden, origin, tangent, np.zeros(0, np.int64),
                               threshold)
            assert (plain[0] & ~ref[0]).any()
        for free in (~ref[0], ~ref[1], _random_free(rng, ref[0].shape)):
            np.testing.assert_array_equal(py._footprint_free(free), nb._footprint_free(free))


@pytest.mark.parametrize("seed", range(3))
def test_the_kernels_binary_searches_are_numpys_searchsorted(seed: int) -> None:
    # written out in corridor_kernels (numba's searchsorted compiles anew for every type):
    # numpy's indices, with duplicates, keys off both ends, NaN keys and NaN last in the array
    ck = profiles._ck
    rng = np.random.default_rng(seed)
    for trial in range(60):
        n = int(rng.integers(0, 12))
        a = np.sort(rng.choice(np.arange(-3.0, 4.0, 0.5), n))
        if trial % 5 == 4 and n:
            a[-int(rng.integers(1, n + 1)):] = np.nan
        keys = [*rng.choice(np.arange(-4.0, 5.0, 0.25), 6), np.nan, -np.inf, np.inf]
        for arr in (a, a.astype(np.int64) if not np.isnan(a).any() else a):
            fixed = arr.copy()
            fixed.flags.writeable = False  # the path geometry's arrays are read-only
            for key in keys:
                if arr.dtype == np.int64 and not np.isfinite(key):
                    continue
                key = arr.dtype.type(key)
                for side, fn in (("left", ck._search_left), ("right", ck._search_right)):
                    want = int(np.searchsorted(arr, key, side=side))
                    assert fn(arr, key) == want == fn(fixed, key), (arr, key, side)


def test_warm_up_compiles_every_corridor_kernel() -> None:
    # in a fresh interpreter, as the other tests compiled them in this one
    # and the controller's calls use those signatures (no compile in the first step)
    probe = textwrap.dedent("""
        import numpy as np
        from nmpc_scene import CAR
        from testbed.control import NMPCConfig, corridor
        from testbed.control.corridor import profiles
        from testbed.control import corridor_kernels as k
        from testbed.control.reference import path_geometry
        from testbed.mapping import MapSnapshot
        k.warm_up()
        kernels = (k.choose_band, k.band_around_route, k.pursuit, k.sample_grid,
                   k.footprint_free, k.route_target, k.rollout, k.hazard_rows,
                   k.knot_windows, k.reference_states, k.nearest_segment)
        print(*(len(f.signatures) for f in kernels))  # all compiled by the warm-up
        ctl = corridor.CorridorNMPC(NMPCConfig(), CAR, use_numba=True)
        snap = MapSnapshot.synthetic(np.zeros((50, 60)), 0.0, origin_xy=(-1.0, -2.5))
        for forbidden in (None, np.zeros((50, 60), bool)):
            blocked, hard, _, _ = ctl._sample(snap, forbidden, np.zeros(2), np.array([1.0, 0]),
                                              np.zeros(1, np.int64), 3.0)
            ctl._footprint_free(~blocked)
        st = ctl._stations
        ctl._route(st, st * 0.0 - 1.0, st * 0.0 + 1.0, 5.0, 0.0, 0.1, 0.02)
        ok = ctl._footprint_free(~blocked)
        cache = {}
        for policy in ("reference", "left"):
            cor = ctl._corridor(ok, ok, np.zeros(blocked.shape), np.zeros(blocked.shape), 0.0,
                                0.0, 0.0, policy, cache)
        ctl._coefficients(cor)
        plan = ctl._simulate(np.zeros(3), np.zeros((30, 2)))
        ctl._simulate(plan[-1], np.vstack([np.zeros((29, 2))[1:], np.zeros((1, 2))]))
        ref = np.array([[0.0, 0.0], [5.0, 0.0]])
        ctl._reference_states(ref, path_geometry(ref), np.zeros(3), snap)
        profiles._frame(path_geometry(ref), np.zeros(3), 0.2, snap, True)
        print(*(len(f.signatures) for f in kernels))  # and no other signature since
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).parent).stdout.split()
    assert out == ["1"] * 22


@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_reference_states_give_numpys_floats(seed: int) -> None:
    # random polylines (repeated points, sharp turns, headings across +-pi), robots on, off,
    # before and past the path, maps with unknown patches and edges: the same states
    from testbed.mapping import MapSnapshot

    rng = np.random.default_rng(seed)
    py, nb = _controllers()
    n_pts = int(rng.integers(2, 9))
    path = np.cumsum(rng.normal(0.0, 3.0, (n_pts, 2)), axis=0)
    if n_pts > 2 and rng.random() < 0.5:
        path[1] = path[0]  # a repeated point
    known = rng.random((120, 140)) > 0.02
    for _ in range(rng.integers(0, 6)):
        i, j = rng.integers(0, 120), rng.integers(0, 140)
        known[i : i + rng.integers(2, 30), j : j + rng.integers(2, 30)] = False
    origin = (float(path[:, 0].min() - rng.uniform(0, 4)), float(path[:, 1].min() - 3.0))
    snap = MapSnapshot.synthetic(np.zeros(known.shape), 0.0, origin_xy=origin)
    snap = snap.derive(known=known)
    for _ in range(20):
        s = rng.integers(0, n_pts - 1)
        st = np.array([*(path[s] + rng.uniform(0, 1) * (path[s + 1] - path[s])
                         + rng.normal(0, 2.0, 2)), rng.uniform(-7.0, 7.0)])
        if rng.random() < 0.1:
            st[:2] = path[0] - 5.0 * (path[1] - path[0])  # before the start
        a = py._reference_states(path, path_geometry(path), st, snap)
        b = nb._reference_states(path, path_geometry(path), st, snap)
        np.testing.assert_array_equal(a, b)
        # and the frame's nearest segment (on the polyline as given, repeats included)
        geo = path_geometry(path)
        i_np, t_np = nearest_segment(geo.start_xy, geo.seg_xy, geo.len2_m2, st[:2])
        got = profiles._ck.nearest_segment(geo.start_xy, geo.seg_xy, geo.len2_m2, st[0], st[1])
        assert got == (i_np, t_np)


def test_the_route_turns_no_tighter_than_the_steering_limit() -> None:
    # a 2 m lane change seen at once: the pursuit's heading rate keeps to 90 % of the limit
    _, nb = _controllers()
    st = nb._stations
    lo, hi = np.where(st > 3.0, 1.8, -0.2), np.where(st > 3.0, 2.2, 0.2)
    route = nb._route(st, lo, hi, float(st[-1]), 0.0, 0.0, 0.0)
    slope = np.gradient(route, st)
    curvature = np.gradient(slope, st) / (1.0 + slope**2) ** 1.5
    k_max = math.tan(0.9 * nb.steer_max) / nb.wheelbase
    assert np.max(np.abs(curvature[st > 0.5])) <= 1.05 * k_max
    assert abs(route[-1] - 2.0) < 0.25  # and it gets there


def test_a_fork_equidistant_from_the_reference_keeps_the_first_run_on_both_paths() -> None:
    # min() keeps the first of equal keys: the run on the right (lower lateral index)
    py, nb = _controllers()
    shape = (py._stations.size, py._lat.size)
    j_ref = shape[1] // 2
    ok_hard = np.ones(shape, bool)
    ok_hard[10:, :] = False
    ok_hard[10:, j_ref - 8 : j_ref - 2] = True  # ends 3 cells right of the reference
    ok_hard[10:, j_ref + 3 : j_ref + 9] = True  # starts 3 cells left of it
    for ctl in (py, nb):
        lo_j, hi_j, i_end = ctl._choose_band(ok_hard, 5, j_ref,
                                             np.full(shape[0], j_ref, np.int64), "reference", {})
        assert (lo_j[10], hi_j[10], i_end) == (j_ref - 8, j_ref - 3, -1)
