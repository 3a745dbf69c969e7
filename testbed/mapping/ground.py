"""The local ground's grade under an elevation map, per block of cells (pure numpy).

What H is measured from on sloping ground (:mod:`testbed.mapping.mapper`) and what the planner's
view of the map compares gap ends with (:mod:`testbed.control.map_view`): the grade of a square
block of ``block`` x ``block`` cells is the median of the known rises between cells
:data:`GRADE_SPAN_CELLS` apart along x (along y) in it, over their distance. A curb face or a
bump's border in the block moves fewer than half of those samples, so the median stays the
ground's; a longer span than one cell averages range noise down. A block with fewer than a
quarter of its samples known, or whose grade is below ``min_grade`` in both axes, is level
(grade 0).
"""

from __future__ import annotations

import numpy as np

#: Cells between the two elevations of one grade sample.
GRADE_SPAN_CELLS = 2


def block_grades(elevation_m: np.ndarray, resolution_m: float, block: int, min_grade: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(dz/dx, dz/dy) per block, each of shape (ceil(ny / block), ceil(nx / block)).

    Args:
        elevation_m: (ny, nx) cell elevations (m), NaN where unknown.
        resolution_m: cell edge (m).
        block: block edge (cells).
        min_grade: grades below this in both axes are level.
    """
    ny, nx = elevation_m.shape
    nby, nbx = -(-ny // block), -(-nx // block)
    span = GRADE_SPAN_CELLS
    grades = []
    e = elevation_m
    for rise in (e[:, span:] - e[:, :-span], e[span:, :] - e[:-span, :]):
        pad = np.full((nby * block, nbx * block), np.nan)
        pad[:rise.shape[0], :rise.shape[1]] = rise
        blocks = pad.reshape(nby, block, nbx, block).transpose(0, 2, 1, 3).reshape(
            nby, nbx, block * block)
        known = np.count_nonzero(blocks == blocks, axis=2)
        ordered = np.sort(blocks, axis=2)  # NaN last
        median = np.take_along_axis(ordered, (np.maximum(known - 1, 0) // 2)[..., None],
                                    axis=2)[..., 0]
        grades.append(np.where(known * 4 >= block * block, median, 0.0) / (span * resolution_m))
    gx, gy = grades
    level = (np.abs(gx) < min_grade) & (np.abs(gy) < min_grade)
    return np.where(level, 0.0, gx), np.where(level, 0.0, gy)


def per_cell(grade: np.ndarray, block: int, shape: tuple[int, int]) -> np.ndarray:
    """A per-block grade spread over the (ny, nx) cells of its blocks."""
    return np.repeat(np.repeat(grade, block, axis=0), block, axis=1)[:shape[0], :shape[1]]
