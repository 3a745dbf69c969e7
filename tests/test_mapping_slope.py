"""H on sloping ground, from exact points: a raised slab 6 cm thick lying on a 10 deg hill, its
surface sampled every 2 cm (top, faces and the hill around it), integrated by the mapper.

The slab's faces are 6 cm steps above the hill: the lower one faces downhill, the upper one
uphill. Measured from the lowest neighbour (the paper's H), the hill's rise per 10 cm cell
(1.76 cm) adds to the first and takes from the second, and the bare hill reads that rise; the
mapper measures H from the local ground plane (:mod:`testbed.mapping.mapper`). Expected values
follow from where each cell's highest point lies (its uphill edge, or the face's top).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.mapping import LambdaFieldMapper, MapperConfig

GRADE = math.tan(math.radians(10.0))
STEP_M = 0.06
LOWER_FACE_X = 4.04  # both 4 cm into their 0.1 m cells
UPPER_FACE_X = 6.04
SPACING_M = 0.02
HALF_WIDTH_M = 2.0


def _surface_points() -> np.ndarray:
    x, y = np.meshgrid(np.arange(-3.0, 12.0, SPACING_M) + 0.001,
                       np.arange(-4.0, 4.0, SPACING_M) + 0.001)
    on = (x > LOWER_FACE_X) & (x < UPPER_FACE_X) & (np.abs(y) < HALF_WIDTH_M)
    z = GRADE * x + STEP_M * on
    faces = []
    for fx in (LOWER_FACE_X, UPPER_FACE_X):
        fy, fz = np.meshgrid(np.arange(-HALF_WIDTH_M, HALF_WIDTH_M, SPACING_M) + 0.001,
                             np.arange(0.0, STEP_M + 1e-9, SPACING_M))
        faces.append(np.column_stack([np.full(fy.size, fx), fy.ravel(),
                                      GRADE * fx + fz.ravel()]))
    return np.vstack([np.column_stack([x.ravel(), y.ravel(), z.ravel()]), *faces])


def _mapped(config: MapperConfig) -> LambdaFieldMapper:
    mapper = LambdaFieldMapper(config, (4.0, 0.0))
    mapper.update(_surface_points(), np.array([4.0, 0.0, 3.0]))
    return mapper


def _heights(mapper: LambdaFieldMapper) -> tuple[float, float, float]:
    """(H of the lower face's cell, of the upper face's cell, the bare hill's largest H)."""
    H = mapper.height_diff_m
    iy, ix = mapper.world_to_cell(np.array([LOWER_FACE_X, UPPER_FACE_X]), np.zeros(2))
    row = int(iy[0])
    cx, cy = mapper.cell_center(*np.mgrid[0:H.shape[0], 0:H.shape[1]])
    bare = (np.abs(cy) > HALF_WIDTH_M + 0.3) & (cx > -2.0) & (cx < 11.0)
    return float(H[row, ix[0]]), float(H[row, ix[1]]), float(np.nanmax(H[bare]))


def test_steps_on_a_hill_read_their_height_above_it() -> None:
    rise = GRADE * 0.1
    lower, upper, bare = _heights(_mapped(MapperConfig()))
    # lower face cell: its top at its uphill edge (x 4.08 + 0.02), the foot cell's at 3.98
    # (+0.02): the step plus the hill between, less the plane's rise per cell
    assert lower == pytest.approx(STEP_M, abs=0.003)
    # upper face cell: the face's top (x 6.04) against the next cell's uphill edge (6.18):
    # the step less the hill over 0.14 m, plus the plane's rise per cell
    assert upper == pytest.approx(STEP_M - GRADE * 0.14 + rise, abs=0.003)
    assert upper >= MapperConfig().h_safe_m
    assert bare < 0.003  # the hill is level ground


def test_without_the_ground_plane_the_uphill_facing_step_is_missed() -> None:
    rise = GRADE * 0.1
    lower, upper, bare = _heights(_mapped(MapperConfig(min_ground_grade=1.0)))
    assert lower == pytest.approx(STEP_M + rise, abs=0.003)
    assert upper == pytest.approx(STEP_M - GRADE * 0.14, abs=0.003)
    assert upper < MapperConfig().h_safe_m  # a 6 cm step read below H_safe
    assert bare == pytest.approx(rise, abs=0.003)  # the hill's rise to the lower neighbour


def test_a_level_map_is_the_papers_h_bit_for_bit() -> None:
    """Below min_ground_grade the ground plane is not used at all: on a 2 deg hill the H of
    the default mapper and of one that never uses the plane are identical."""
    pts = _surface_points()
    pts[:, 2] = pts[:, 2] * math.tan(math.radians(2.0)) / GRADE
    a = LambdaFieldMapper(MapperConfig(), (4.0, 0.0))
    b = LambdaFieldMapper(MapperConfig(min_ground_grade=1.0), (4.0, 0.0))
    for m in (a, b):
        m.update(pts, np.array([4.0, 0.0, 3.0]))
    assert np.array_equal(a.height_diff_m, b.height_diff_m, equal_nan=True)
    assert np.array_equal(a.lambda_, b.lambda_)
