"""Exact verification of a plan with the discrete path-risk model (:func:`testbed.risk.path_risk`).

A plan passes when its exact ``E[r]`` is within the threshold and its footprint never touches an
unknown, off-window or forbidden cell, except the cells under the footprint at the current pose
(the robot already stands there; a roof lidar cannot see them).
"""

from __future__ import annotations

import dataclasses
import math
from types import ModuleType
from typing import Any

import numpy as np

from testbed.compiled import readonly, use_kernels
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk.path import Footprint, PathRisk, StandingCells, footprint_at, path_risk

_kernels: ModuleType | None
try:  # numba is optional: without it the numpy check runs
    from testbed.control import verify_kernels as _kernels
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _kernels = None


def warm_up() -> None:
    """Compile (or load from numba's cache) the cell check now (see verify_kernels)."""
    if _kernels is not None:
        _kernels.warm_up()


def check_step_inputs(
    state: Any, threshold_j: float, snapshot: MapSnapshot, forbidden: Any
) -> tuple[np.ndarray, float, np.ndarray | None]:
    """The validated inputs of a control step: ``(x, y, yaw)``, the threshold, the mask.

    Raises:
        ValueError: non-finite state, negative or non-finite threshold, mask not map-shaped.
    """
    st = np.asarray(state, float).reshape(-1)[:3]
    if st.size != 3 or not np.all(np.isfinite(st)):
        raise ValueError(f"state must be finite (x, y, yaw), got {state!r}")
    thr = float(threshold_j)
    if not (math.isfinite(thr) and thr >= 0.0):
        raise ValueError(f"threshold_j must be finite and >= 0, got {threshold_j!r}")
    if forbidden is not None:
        forbidden = np.asarray(forbidden, bool)
        if forbidden.shape != snapshot.shape:
            raise ValueError(f"forbidden has shape {forbidden.shape}, map {snapshot.shape}")
    return st, thr, forbidden


def sanitize(snapshot: MapSnapshot) -> tuple[MapSnapshot, int]:
    """A copy in which non-finite ``lambda_`` / ``H`` cells are unknown (lambda = H = 0).

    Returns the snapshot (the same object when everything is finite) and the count of bad cells.
    """
    lam = np.asarray(snapshot.lambda_, float)
    hgt = np.asarray(snapshot.height_diff_m, float)
    # a finite sum means every value is finite (NaN and inf propagate; an overflowing sum of
    # finite values only sends it to the full check): one reduction instead of two masks
    with np.errstate(over="ignore", invalid="ignore"):
        finite = math.isfinite(float(lam.sum())) and math.isfinite(float(hgt.sum()))
    if finite:
        return snapshot, 0
    good = np.isfinite(lam)
    good &= np.isfinite(hgt)
    count = good.size - int(np.count_nonzero(good))  # count_nonzero: ~10x a bool sum
    if count == 0:
        return snapshot, 0
    bad = ~good
    fixed = dataclasses.replace(
        snapshot,
        lambda_=np.where(bad, 0.0, lam),
        height_diff_m=np.where(bad, 0.0, hgt),
        known=np.asarray(snapshot.known, bool) & ~bad,
    )
    return fixed, count


@dataclasses.dataclass(frozen=True)
class Verdict:
    """Outcome of :func:`verify_plan`: ``ok``, the reason when not, and the exact risk."""

    ok: bool
    reason: str
    exact_risk_j: float
    risk: PathRisk | None


def cell_keys(iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
    """One int64 key per cell index pair (indices may lie off the window, down to -2^20)."""
    return (np.asarray(iy).astype(np.int64) + (1 << 20)) * (1 << 21) + ix + (1 << 20)


def _cell_keys(cells: np.ndarray, nx: int) -> np.ndarray:
    return cell_keys(cells[:, 0], cells[:, 1])


def start_risk(
    snapshot: MapSnapshot, pose: np.ndarray, fp: Footprint
) -> tuple[np.ndarray, StandingCells]:
    """The footprint at ``pose``: keys of its cells (exempt from the unknown check) and what
    the exact model counts of standing there (its cells, lambdas and largest H, as
    :func:`~testbed.risk.path.path_risk` of that pose has them)."""
    standing = footprint_at(snapshot, pose, fp)
    return _cell_keys(standing.cells, snapshot.shape[1]), standing


def plan_footprint(robot: Any, contact_lead_m: float, wheel_width_m: float | None = None
                   ) -> Footprint:
    """The footprint plans are verified with: the robot's width across, one row at each axle's
    tyre contact (``contact_lead_m`` ahead of the front, then of the rear axle)."""
    base = Footprint.for_robot(robot, wheel_width_m)
    wheelbase = float(robot.wheelbase_m)
    return Footprint(width_m=base.width_m,
                     row_offsets_m=(wheelbase + contact_lead_m, contact_lead_m))


def verify_plan(
    snapshot: MapSnapshot,
    poses: np.ndarray,
    speeds: np.ndarray,
    threshold_j: float,
    wheel: Any,
    footprint: Footprint,
    forbidden: np.ndarray | None,
    exempt_keys: np.ndarray,
    *,
    atol_j: float = 1e-9,
    use_numba: bool | None = None,
) -> Verdict:
    """Check a plan ``poses (N+1, 3)`` with per-segment ``speeds (N,)`` against the exact model.

    ``use_numba``: check the cells with the compiled kernel
    (:mod:`testbed.control.verify_kernels`; default when numba is importable) or with numpy
    (False); the same verdicts.
    """
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(speeds))):
        return Verdict(False, "plan is not finite", float("nan"), None)
    pr = path_risk(snapshot, poses, speeds, wheel, footprint)
    cells = pr.cells
    if use_kernels(use_numba, _kernels is not None):
        assert _kernels is not None
        known = readonly(snapshot.known, bool)
        i_bad, banned = _kernels.first_bad_cell(
            np.ascontiguousarray(cells, np.int64), known,
            known if forbidden is None else readonly(forbidden, bool), forbidden is not None,
            readonly(np.sort(np.asarray(exempt_keys, np.int64)), np.int64))
    else:
        i_bad, banned = _first_bad_cell(snapshot, cells, forbidden, exempt_keys)
    if i_bad >= 0:
        what = "forbidden" if banned else "unknown"
        return Verdict(False, f"enters an {what} cell {tuple(int(c) for c in cells[i_bad])}",
                       pr.expected_j, pr)
    if not np.isfinite(pr.expected_j):
        return Verdict(False, "exact risk is not finite", pr.expected_j, pr)
    if pr.expected_j > threshold_j + atol_j:
        return Verdict(
            False,
            f"exact risk {pr.expected_j:.3f} J over the threshold {threshold_j:.3f} J",
            pr.expected_j,
            pr,
        )
    return Verdict(True, "", pr.expected_j, pr)


def _first_bad_cell(
    snapshot: MapSnapshot, cells: np.ndarray, forbidden: np.ndarray | None,
    exempt_keys: np.ndarray,
) -> tuple[int, bool]:
    """The first of ``cells`` that is unknown, off the window or forbidden and not exempt, and
    whether it is forbidden; ``(-1, False)`` when every cell may be entered (the numpy
    reference of :func:`~testbed.control.verify_kernels.first_bad_cell`)."""
    iy, ix = cells[:, 0], cells[:, 1]
    inside = snapshot.inside(iy, ix)
    ok_cell = np.zeros(cells.shape[0], bool)
    ok_cell[inside] = snapshot.known[iy[inside], ix[inside]]
    fb = np.zeros(cells.shape[0], bool)
    if forbidden is not None:
        fb[inside] = np.asarray(forbidden, bool)[iy[inside], ix[inside]]
        ok_cell &= ~fb
    bad = ~ok_cell & ~np.isin(_cell_keys(cells, snapshot.shape[1]), exempt_keys)
    if not bad.any():
        return -1, False
    i = int(np.argmax(bad))
    return i, bool(fb[i])
