"""The planner's map-view fills: the compiled kernels give the numpy reference's arrays.

The hand-computed cases of the fills are in ``test_corridor_nmpc.py`` (they run the default
path, the kernels); here both paths run on seeded random maps with unobserved rings, shadows,
steps and hazards, and must agree exactly.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from testbed.control import map_view
from testbed.control.map_view import fill_occlusion_gaps, fill_small_holes
from testbed.mapping.snapshot import MapSnapshot

pytestmark = pytest.mark.skipif(map_view._kernels is None, reason="numba not importable")

RULE = {"h_safe_m": 0.05, "wheel_radius_m": 0.25, "lambda_max_per_m2": 1e4}


def _random_map(rng: np.random.Generator, sloped: bool = False) -> MapSnapshot:
    """A random map; ``sloped``: on ground rising in x and y at grades changing per 10-cell
    block (up to 0.2), the elevations with it."""
    ny, nx = rng.integers(20, 60, size=2)
    known = rng.random((ny, nx)) < rng.uniform(0.3, 0.95)
    known[:, : rng.integers(0, 5)] = False  # an unobserved margin
    elev = np.where(rng.random((ny, nx)) < 0.1, rng.uniform(0.0, 0.15, (ny, nx)), 0.0)
    elev[:, nx // 2 :] += rng.choice([0.0, 0.06, 0.12])  # a step across the map
    hgt = np.where(rng.random((ny, nx)) < 0.2, rng.uniform(0.0, 0.3, (ny, nx)), 0.0)
    lam = np.where(rng.random((ny, nx)) < 0.15, rng.uniform(0.0, 1e4, (ny, nx)), 0.0)
    grades: dict[str, np.ndarray] = {}
    if sloped:
        for name in ("grade_x", "grade_y"):
            blocks = rng.uniform(-0.2, 0.2, (-(-ny // 10), -(-nx // 10)))
            grades[name] = np.repeat(np.repeat(blocks, 10, 0), 10, 1)[:ny, :nx]
        iy, ix = np.mgrid[0:ny, 0:nx] * 0.1
        elev = elev + grades["grade_x"] * ix + grades["grade_y"] * iy
    return MapSnapshot.synthetic(lam, hgt, resolution_m=0.1, known=known, elevation_m=elev,
                                 **grades)


def _same(a: MapSnapshot, b: MapSnapshot) -> None:
    for name in ("lambda_", "height_diff_m", "known", "elevation_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("sloped", [False, True])
@pytest.mark.parametrize("seed", range(12))
def test_kernels_fill_exactly_as_the_numpy_code(seed: int, sloped: bool) -> None:
    snap = _random_map(np.random.default_rng(seed), sloped)
    for max_gap_m in (0.0, 0.3, 0.6):
        ref = fill_occlusion_gaps(snap, max_gap_m=max_gap_m, use_numba=False, **RULE)
        out = fill_occlusion_gaps(snap, max_gap_m=max_gap_m, use_numba=True, **RULE)
        _same(ref, out)
    for passes, min_nb in ((1, 5), (2, 5), (3, 3)):
        ref = fill_small_holes(snap, passes=passes, min_known_neighbours=min_nb,
                               use_numba=False, **RULE)
        out = fill_small_holes(snap, passes=passes, min_known_neighbours=min_nb,
                               use_numba=True, **RULE)
        _same(ref, out)
    # as the planner chains them: gaps first, then holes
    ref = fill_small_holes(fill_occlusion_gaps(snap, max_gap_m=0.6, use_numba=False, **RULE),
                           use_numba=False, **RULE)
    out = fill_small_holes(fill_occlusion_gaps(snap, max_gap_m=0.6, use_numba=True, **RULE),
                           use_numba=True, **RULE)
    _same(ref, out)
    assert not np.array_equal(out.known, snap.known)  # the case filled something


def test_fully_known_and_never_observed_maps_are_returned_unchanged() -> None:
    snap = _random_map(np.random.default_rng(0))
    full = dataclasses.replace(snap, known=np.ones(snap.shape, bool))
    empty = dataclasses.replace(snap, known=np.zeros(snap.shape, bool))
    for use_numba in (False, True):
        assert fill_small_holes(full, use_numba=use_numba, **RULE) is full
        assert fill_occlusion_gaps(full, max_gap_m=0.6, use_numba=use_numba, **RULE) is full
        assert fill_occlusion_gaps(empty, max_gap_m=0.6, use_numba=use_numba, **RULE) is empty
        out = fill_small_holes(empty, use_numba=use_numba, **RULE)  # no known neighbour
        assert not out.known.any()


@pytest.mark.parametrize("use_numba", [False, True])
def test_filled_cells_carry_an_elevation_so_a_platform_stays_flat(use_numba: bool) -> None:
    # A 12 cm platform with an unobserved 3 x 3 block (the mapper stores 0 m where it has no
    # elevation). Pass 1 fills the block's corners (5 known neighbours each), pass 2 its edges
    # from those corners: the corners must count at the platform's height, or each edge would
    # see a 12 cm step and become a certain hazard on flat ground.
    known = np.ones((7, 7), bool)
    known[2:5, 2:5] = False
    elev = np.where(known, 0.12, 0.0)
    snap = MapSnapshot.synthetic(np.zeros((7, 7)), 0.0, known=known, elevation_m=elev)
    out = fill_small_holes(snap, use_numba=use_numba, **RULE)
    edges = [(2, 3), (3, 2), (3, 4), (4, 3)]
    assert all(out.known[c] for c in edges) and not out.known[3, 3]
    assert all(out.lambda_[c] == 0.0 and out.height_diff_m[c] == 0.0 for c in edges)
    np.testing.assert_allclose(out.elevation_m[out.known], 0.12)
    # a gap across the platform: filled at the higher end's elevation
    known = np.ones((3, 9), bool)
    known[1, 3:6] = False
    elev = np.where(known, 0.12, 0.0)
    elev[1, 6:] = 0.0  # the platform ends at the gap's far side: a real 12 cm drop
    snap = MapSnapshot.synthetic(np.zeros((3, 9)), 0.0, known=known, elevation_m=elev)
    out = fill_occlusion_gaps(snap, max_gap_m=0.6, use_numba=use_numba, **RULE)
    np.testing.assert_allclose(out.elevation_m[1, 3:6], 0.12)
    np.testing.assert_allclose(out.height_diff_m[1, 3:6], 0.12)  # the drop is still a hazard


@pytest.mark.parametrize("use_numba", [False, True])
def test_a_gap_behind_a_border_on_a_hill_is_measured_along_the_hill(use_numba: bool) -> None:
    """A 6 cm border on a 6 deg hill, then a 4-cell unobserved gap behind it up to the hill's
    ground (a bump's shadow, the car driving uphill): the gap's ends, five cells apart, differ
    by 6 cm less the hill's 5.3 cm of rise between them, below H_safe; along the hill's plane the gap is a 6 cm
    step, and is filled as a hazard. On level ground the same map without its grade is the
    paper's fill, unchanged."""
    grade = math.tan(math.radians(6.0))
    nx, ny = 30, 12
    x = (np.arange(nx) + 0.5) * 0.1
    elev = np.tile(grade * x, (ny, 1))
    elev[:, 10:14] += 0.06  # the bump's top, its far border at cell 13
    known = np.ones((ny, nx), bool)
    known[:, 14:18] = False  # the shadow behind it
    base = {"known": known, "elevation_m": elev, "resolution_m": 0.1}
    sloped = MapSnapshot.synthetic(np.zeros((ny, nx)), 0.0, **base,
                                   grade_x=np.full((ny, nx), grade))
    flat = MapSnapshot.synthetic(np.zeros((ny, nx)), 0.0, **base)
    on_hill = fill_occlusion_gaps(sloped, max_gap_m=0.6, use_numba=use_numba, **RULE)
    level = fill_occlusion_gaps(flat, max_gap_m=0.6, use_numba=use_numba, **RULE)
    gap = (slice(None), slice(14, 18))
    assert np.all(on_hill.known[gap]) and np.all(level.known[gap])
    # along the hill: the border's 6 cm (its top 13, the ground at 18: 5 cells of the plane)
    assert np.allclose(on_hill.height_diff_m[gap], 0.06, atol=1e-9)
    assert np.all(on_hill.lambda_[gap] > 0)
    # taken level: 6 cm less 5 cells of 1.05 cm, no hazard
    assert np.allclose(level.height_diff_m[gap], 0.06 - 5 * 0.1 * grade, atol=1e-9)
    assert np.all(level.lambda_[gap] == 0)


def test_warm_up_compiles_every_kernel_the_control_step_calls() -> None:
    # A kernel left out of the warm-up is compiled inside the first control step (~1 s on a
    # fresh install, 7 ms from numba's disk cache), which a real-time budget then rejects. In
    # a fresh interpreter (the other tests compiled the kernels in this one): the warm-up
    # compiles fill_window, the one kernel a control step calls, and the planner's view - a
    # strided window of the snapshot - adds no signature to any kernel. (The whole-map fills'
    # kernels are not warmed: no control step calls them. The counts themselves are not
    # asserted: compiling fill_window afresh also registers the in-kernel calls'
    # specialisations of the gap fill.)
    probe = textwrap.dedent("""
        import numpy as np
        from nmpc_scene import CAR
        from testbed.control import NMPCConfig, corridor, map_view as m
        from testbed.mapping import MapSnapshot
        m.warm_up()
        k = m._kernels
        kernels = (k.occlusion_gaps, k.small_holes, k.fill_window)
        print(*(len(f.signatures) for f in kernels))
        rng = np.random.default_rng(3)
        known = rng.random((300, 300)) > 0.05  # isolated holes and short gaps everywhere
        snap = MapSnapshot.synthetic(np.zeros((300, 300)), 0.0, known=known)
        ctl = corridor.CorridorNMPC(NMPCConfig(), CAR, use_numba=True)
        view = ctl._planner_view(snap, np.array([10.0, 15.0]), np.array([1.0, 0.0]))
        assert view is not snap and view.known.sum() > snap.known.sum()
        print(*(len(f.signatures) for f in kernels))
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).parent).stdout.split()
    after_warm_up, after_step = out[:3], out[3:]
    assert int(after_warm_up[2]) >= 1 and after_step == after_warm_up


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_window_fill_gives_the_numpy_fills(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for trial in range(12):
        ny, nx = 90, 110
        known = rng.random((ny, nx)) > [0.03, 0.15, 0.4][trial % 3]
        if trial % 4 == 0:  # an occlusion shadow behind a step, 3 cells long
            known[30:60, 40:43] = False
        lam = np.where(rng.random((ny, nx)) < 0.1, rng.uniform(0, 200, (ny, nx)), 0.0)
        hgt = np.where(rng.random((ny, nx)) < 0.2, rng.uniform(0, 0.3, (ny, nx)), 0.0)
        elev = np.where(known, rng.choice([0.0, 0.12], (ny, nx)), 0.0)
        grade = {} if trial % 2 else {"grade_x": np.full((ny, nx), 0.1),
                                      "grade_y": np.full((ny, nx), -0.05)}
        snap = MapSnapshot.synthetic(lam, hgt, known=known, elevation_m=elev, **grade)
        y0, x0 = int(rng.integers(0, 40)), int(rng.integers(0, 40))
        window = (slice(y0, y0 + int(rng.integers(10, 50))),
                  slice(x0, x0 + int(rng.integers(10, 70))))
        kw = {"max_gap_m": [0.6, 0.0, 0.3][trial % 3], **RULE}
        ref = map_view.fill_window(snap, window, use_numba=False, **kw)
        out = map_view.fill_window(snap, window, use_numba=True, **kw)
        assert (out is snap) == (ref is snap)
        for name in ("lambda_", "height_diff_m", "known", "elevation_m"):
            np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=name)
        outside = np.ones((ny, nx), bool)
        outside[window] = False
        np.testing.assert_array_equal(ref.known[outside], known[outside])  # only the window
    # all known: nothing to fill, the same snapshot
    full = MapSnapshot.synthetic(np.zeros((20, 20)), 0.0)
    assert map_view.fill_window(full, (slice(0, 20), slice(0, 20)), max_gap_m=0.6,
                                use_numba=True, **RULE) is full
