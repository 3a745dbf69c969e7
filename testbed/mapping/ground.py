"""The local ground's grade under an elevation map, per block of cells (pure numpy).

What H is measured from on sloping ground (:mod:`testbed.mapping.mapper`) and what the planner's
view of the map compares gap ends with (:mod:`testbed.control.map_view`).

1. A square block of ``block`` x ``block`` cells has, along x (along y), the median of the
   known rises between cells :data:`GRADE_SPAN_CELLS` apart in it, over their distance (a
   longer span than one cell averages range noise down); with fewer than a quarter of its
   samples known it has none.
2. The grade along x of a block is the median of those of the :data:`GRADE_RUN_BLOCKS` blocks
   centred on it along x, when at least :data:`GRADE_RUN_KNOWN` of them have one (along y
   likewise): a hill runs that far, while a bump's ramp, a chamfer or a curb face lies in at
   most two of them. One block alone is not enough: a 1 m block on the paper's bump, its far
   half in the bump's shadow, read the ramp's 0.15 as the ground's grade, and so did the
   median of it, its neighbour on the bump and one block of road before them.
3. A block whose grade is below ``min_grade`` in both axes is level (grade 0).
"""

from __future__ import annotations

import numpy as np

#: Cells between the two elevations of one grade sample.
GRADE_SPAN_CELLS = 2
#: Blocks along an axis whose medians give a block's grade along it (odd).
GRADE_RUN_BLOCKS = 5
#: Of those, how many must have a grade of their own (else the block is level): where only
#: the near half of a bump is seen, its ramp's blocks and one of road are all there are.
GRADE_RUN_KNOWN = 4


def _median_last(a: np.ndarray, least: int = 1) -> np.ndarray:
    """The lower median over the last axis, NaN ignored; NaN where fewer than ``least`` are
    not NaN."""
    known = np.count_nonzero(a == a, axis=-1)
    ordered = np.sort(a, axis=-1)  # NaN last
    mid = np.take_along_axis(ordered, (np.maximum(known - 1, 0) // 2)[..., None],
                             axis=-1)[..., 0]
    return np.where(known >= least, mid, np.nan)


def _run_median(grade: np.ndarray, axis: int) -> np.ndarray:
    """Median over the GRADE_RUN_BLOCKS blocks centred on each along ``axis`` (NaN ignored;
    NaN where fewer than GRADE_RUN_KNOWN of them have a grade)."""
    half = GRADE_RUN_BLOCKS // 2
    pad = [(0, 0), (0, 0)]
    pad[axis] = (half, half)
    padded = np.pad(grade, pad, constant_values=np.nan)
    n = grade.shape[axis]
    runs = [np.take(padded, range(k, k + n), axis=axis) for k in range(GRADE_RUN_BLOCKS)]
    return _median_last(np.stack(runs, axis=-1), GRADE_RUN_KNOWN)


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
    for axis, rise in ((1, e[:, span:] - e[:, :-span]), (0, e[span:, :] - e[:-span, :])):
        pad = np.full((nby * block, nbx * block), np.nan)
        pad[:rise.shape[0], :rise.shape[1]] = rise
        blocks = pad.reshape(nby, block, nbx, block).transpose(0, 2, 1, 3).reshape(
            nby, nbx, block * block)
        known = np.count_nonzero(blocks == blocks, axis=2)
        own = np.where(known * 4 >= block * block, _median_last(blocks), np.nan)
        grade = _run_median(own / (span * resolution_m), axis)
        grades.append(np.nan_to_num(grade, nan=0.0))
    gx, gy = grades
    level = (np.abs(gx) < min_grade) & (np.abs(gy) < min_grade)
    return np.where(level, 0.0, gx), np.where(level, 0.0, gy)


def per_cell(grade: np.ndarray, block: int, shape: tuple[int, int]) -> np.ndarray:
    """A per-block grade spread over the (ny, nx) cells of its blocks."""
    return np.repeat(np.repeat(grade, block, axis=0), block, axis=1)[:shape[0], :shape[1]]
