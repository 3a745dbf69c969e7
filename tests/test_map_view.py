"""The planner's map-view fills: the compiled kernels give the numpy reference's arrays.

The hand-computed cases of the fills are in ``test_corridor_nmpc.py`` (they run the default
path, the kernels); here both paths run on seeded random maps with unobserved rings, shadows,
steps and hazards, and must agree exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from testbed.control import map_view
from testbed.control.map_view import fill_occlusion_gaps, fill_small_holes
from testbed.mapping.snapshot import MapSnapshot

pytestmark = pytest.mark.skipif(map_view._kernels is None, reason="numba not importable")

RULE = {"h_safe_m": 0.05, "wheel_radius_m": 0.25, "lambda_max_per_m2": 1e4}


def _random_map(rng: np.random.Generator) -> MapSnapshot:
    ny, nx = rng.integers(20, 60, size=2)
    known = rng.random((ny, nx)) < rng.uniform(0.3, 0.95)
    known[:, : rng.integers(0, 5)] = False  # an unobserved margin
    elev = np.where(rng.random((ny, nx)) < 0.1, rng.uniform(0.0, 0.15, (ny, nx)), 0.0)
    elev[:, nx // 2 :] += rng.choice([0.0, 0.06, 0.12])  # a step across the map
    hgt = np.where(rng.random((ny, nx)) < 0.2, rng.uniform(0.0, 0.3, (ny, nx)), 0.0)
    lam = np.where(rng.random((ny, nx)) < 0.15, rng.uniform(0.0, 1e4, (ny, nx)), 0.0)
    snap = MapSnapshot.synthetic(lam, hgt, resolution_m=0.1, known=known, elevation_m=elev)
    return snap


def _same(a: MapSnapshot, b: MapSnapshot) -> None:
    for name in ("lambda_", "height_diff_m", "known", "elevation_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("seed", range(12))
def test_kernels_fill_exactly_as_the_numpy_code(seed: int) -> None:
    snap = _random_map(np.random.default_rng(seed))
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
