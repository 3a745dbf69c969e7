"""Footprint-aware expected wheel energy of a planned path over a Lambda-Field snapshot.

This is the EXACT discrete model the NMPC verifier uses. For a path given as poses
``(x_m, y_m, yaw_rad)`` of the rear-axle centre and speeds:

1. The path is densified: each segment between consecutive poses is split into
   ``ceil(sweep / step)`` equal parts, where ``sweep`` is the largest displacement of any
   footprint point over the segment (translation plus rotation) and ``step`` defaults to half the
   cell size; position and (wrapped) yaw are interpolated linearly.
2. At every sample the footprint is one or more transverse segments ("rows"): perpendicular to
   the heading, ``width_m`` long, centred ``offset`` metres ahead of the rear axle (default
   ``(0,)``; :meth:`Footprint.for_robot` uses the front and rear axles). Each row is sampled
   every ``step`` metres across its width, giving the cells it covers.
3. Each row gets ``H_row = max`` of the snapshot's ``H`` over its cells (paper: "the maximum
   difference in elevation H of the obstacles that lie in the transverse axis") and the energy
   ``r_row = r(v, H_row)`` at the sample speed.
4. Cells are taken in path order (sample, then row in footprint order, then left to right) and
   each cell counts ONCE, at its first visit, with the energy of the row that first visited it.
   ``P``, ``K_i``, ``E[r]`` and ``CVaR`` follow from :mod:`testbed.risk.field`. (Within one row
   all cells share ``r_row``, so their mutual order does not change ``E[r]``.)

Speeds: ``speeds`` has either one value per pose (speed AT the pose; samples inside a segment
take the larger of its two end speeds) or one per segment, ``len(poses) - 1`` (the NMPC's
piecewise-constant ``v_k`` applied from pose k to k+1; a pose between two segments takes the
larger of the two).

Unknown cells (``known = False``, or outside the window) take ``unknown_lambda_per_m2`` and
``unknown_height_m`` (defaults 0: the snapshot's finite fill values) and are always reported by
``enters_unknown`` / ``unknown_from_pose``.

With numba importable, step 1's densification and steps 2-4's walk over the footprint's points
run as compiled loops (:mod:`testbed.risk.path_kernels`) with the numpy code's arithmetic, and
every reduction stays numpy, so the result is the same, float for float (``use_numba=False``
runs the numpy code; the tests compare the two field by field).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from testbed.compiled import readonly, use_kernels
from testbed.config import param, validate_fields
from testbed.errors import ConfigError
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk.energy import WheelModel, wheel_energy_j
from testbed.risk.field import cvar_of_atoms

_kernels: ModuleType | None
try:  # numba is optional: without it the numpy code runs
    from testbed.risk import path_kernels as _kernels
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _kernels = None


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, so that the first path does not
    pay for them (about 1 s on a fresh install)."""
    if _kernels is not None:
        _kernels.warm_up()


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The robot's transverse footprint rows.

    Attributes:
        width_m: transverse extent swept by the wheels [m] (e.g. track + wheel width).
        row_offsets_m: longitudinal positions of the transverse rows ahead of the rear axle [m],
            in the order their cells are counted at one sample (put the leading row first).
    """

    width_m: float = param(gt=0.0, doc="transverse footprint width [m]")
    row_offsets_m: tuple[float, ...] = (0.0,)

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.row_offsets_m:
            raise ConfigError("", "row_offsets_m", "needs at least one row", self.row_offsets_m)

    @classmethod
    def for_robot(cls, robot: Any, wheel_width_m: float | None = None) -> Footprint:
        """Front and rear axles of a robot with ``track_m`` and ``wheelbase_m``.

        Width = ``track_m`` + wheel width (``wheel_width_m`` argument, else the robot's
        ``wheel_width_m`` attribute, else ``0.8 * wheel_radius_m``); rows at the front axle
        (first: it meets obstacles first) and the rear axle.
        """
        if wheel_width_m is None:
            wheel_width_m = getattr(robot, "wheel_width_m", None)
        if wheel_width_m is None:
            wheel_width_m = 0.8 * float(robot.wheel_radius_m)
        return cls(
            width_m=float(robot.track_m) + float(wheel_width_m),
            row_offsets_m=(float(robot.wheelbase_m), 0.0),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class PathRisk:
    """Result of :func:`path_risk` (arrays in first-visit path order).

    Attributes:
        expected_j: ``E[r]`` [J].
        probability: ``P(coll)`` over all swept cells, in [0, 1].
        cells: ``(n, 2)`` int64 ``(iy, ix)`` of the counted cells (may lie outside the window).
        k: ``(n,)`` first-event probabilities ``K_i``.
        r_j: ``(n,)`` energies assigned to the cells [J].
        lambdas: ``(n,)`` intensities used [1/m^2].
        max_height_m: the largest row ``H`` along the path [m].
        max_energy_j: the largest row energy along the path [J] (>= every ``r_j``).
        enters_unknown: the footprint touches an unknown or off-window cell.
        unknown_from_pose: smallest pose index ``i`` such that the footprint swept from pose 0 to
            pose ``i`` touches an unknown cell; -1 if none.
        pose_heights_m: ``(len(poses),)`` row-max ``H`` at each input pose (max over its rows).
        sample_count: number of densified samples.
    """

    expected_j: float
    probability: float
    cells: np.ndarray
    k: np.ndarray
    r_j: np.ndarray
    lambdas: np.ndarray
    max_height_m: float
    max_energy_j: float
    enters_unknown: bool
    unknown_from_pose: int
    pose_heights_m: np.ndarray
    sample_count: int

    def cvar_j(self, alpha: float) -> float:
        """CVaR_alpha [J] of the first-event energy (see :mod:`testbed.risk.field`)."""
        return cvar_of_atoms(self.r_j, self.k, alpha)


def _sample_speeds(speeds: np.ndarray, n_poses: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose and per-segment-interior speeds from either speed convention."""
    if speeds.size == n_poses:
        at_pose = speeds
        inside = np.maximum(speeds[:-1], speeds[1:])
    elif speeds.size == n_poses - 1:
        inside = speeds
        at_pose = np.empty(n_poses)
        at_pose[0] = speeds[0]
        at_pose[-1] = speeds[-1]
        at_pose[1:-1] = np.maximum(speeds[:-1], speeds[1:])
    else:
        raise ValueError(f"speeds must have {n_poses} or {n_poses - 1} values, got {speeds.size}")
    return at_pose, inside


def path_risk(
    snapshot: MapSnapshot,
    poses: Any,
    speeds: Any,
    robot: Any,
    footprint: Footprint,
    *,
    sample_step_m: float | None = None,
    unknown_lambda_per_m2: float = 0.0,
    unknown_height_m: float = 0.0,
    use_numba: bool | None = None,
) -> PathRisk:
    """Expected wheel energy and collision probability of a path (see the module docstring).

    Args:
        snapshot: the Lambda-Field map.
        poses: ``(N, 3)`` rear-axle poses ``(x_m, y_m, yaw_rad)``, N >= 1, in path order.
        speeds: ``(N,)`` speeds at the poses or ``(N - 1,)`` per-segment speeds [m/s].
        robot: a :class:`WheelModel` or any object with ``mass_kg``, ``wheel_radius_m`` and
            ``tyre_stiffness_n_per_m`` (e.g. ``RobotConfig``).
        footprint: the transverse rows swept by the wheels.
        sample_step_m: sampling distance along and across the path [m]; default half a cell.
        unknown_lambda_per_m2, unknown_height_m: values used for unknown/off-window cells.
        use_numba: find the cells with the compiled kernel (:mod:`testbed.risk.path_kernels`;
            default when numba is importable) or with numpy (False); same results.

    Raises:
        ValueError: on bad shapes, non-finite poses or speeds, or a non-positive step.
    """
    wheel = WheelModel.from_robot(robot)
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"poses must have shape (N, 3) with N >= 1, got {p.shape}")
    v = np.abs(np.asarray(speeds, dtype=float).reshape(-1))
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError("poses and speeds must be finite")
    n_poses = p.shape[0]
    if n_poses == 1:
        if v.size != 1:
            raise ValueError("a single pose needs exactly one speed")
        v_pose, v_inside = v, np.empty(0)
    else:
        v_pose, v_inside = _sample_speeds(v, n_poses)
    res = snapshot.resolution_m
    step = 0.5 * res if sample_step_m is None else float(sample_step_m)
    if not (math.isfinite(step) and step > 0):
        raise ValueError("sample_step_m must be finite and > 0")
    offsets = np.asarray(footprint.row_offsets_m, dtype=float)
    half_w = 0.5 * footprint.width_m

    # 1. densify: n_k sub-steps per segment, samples at t = j / n_k, j = 1..n_k (+ pose 0)
    reach = math.hypot(float(np.max(np.abs(offsets))), half_w)
    kernels = use_kernels(use_numba, _kernels is not None)
    if kernels:
        assert _kernels is not None
        sx, sy, syaw, sv, spose, is_end = _kernels.densify(
            readonly(p, float), readonly(v_pose, float), readonly(v_inside, float), step, reach)
    else:
        sx, sy, syaw, sv, spose, is_end = _densify(p, v_pose, v_inside, step, reach)

    lat = _lateral_offsets(footprint.width_m, step)
    cells, row_of, lam_c, row_h, unknown_any = _footprint_walk(
        snapshot, sx, sy, syaw, offsets, lat, float(unknown_lambda_per_m2),
        float(unknown_height_m), kernels)
    return _path_risk(snapshot, wheel, sv, cells, lam_c, row_of, row_h, unknown_any, spose,
                      is_end)


class StandingCells(NamedTuple):
    """The cells under a footprint at one pose (:func:`footprint_at`)."""

    cells: np.ndarray  # (n, 2) (iy, ix) in the order path_risk counts them
    lambdas: np.ndarray  # (n,) their lambda [1/m^2] (the unknown value where unknown)
    max_height_m: float  # the largest H under the rows


def footprint_at(
    snapshot: MapSnapshot, pose: Any, footprint: Footprint, *,
    unknown_lambda_per_m2: float = 0.0, unknown_height_m: float = 0.0,
    use_numba: bool | None = None,
) -> StandingCells:
    """The cells, lambdas and largest H under ``footprint`` at one pose ``(x, y, yaw)``: what
    :func:`path_risk` of that single pose finds (its ``cells``, ``lambdas`` and
    ``max_height_m``, the same floats), without its energies and validation of a path (a
    control step asks for it every period; ~0.1 ms less)."""
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.size != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"pose must be a finite (x, y, yaw), got {pose!r}")
    step = 0.5 * snapshot.resolution_m
    kernels = use_kernels(use_numba, _kernels is not None)
    # fresh writable samples, as densify makes them (the kernel is compiled for those)
    cells, _, lam_c, row_h, _ = _footprint_walk(
        snapshot, np.array([p[0]]), np.array([p[1]]), np.array([p[2]]),
        np.asarray(footprint.row_offsets_m, dtype=float),
        _lateral_offsets(footprint.width_m, step), float(unknown_lambda_per_m2),
        float(unknown_height_m), kernels)
    return StandingCells(cells, lam_c, float(row_h.max()))


def _footprint_walk(
    snapshot: MapSnapshot, sx: np.ndarray, sy: np.ndarray, syaw: np.ndarray,
    offsets: np.ndarray, lat: np.ndarray, unknown_lambda: float, unknown_height: float,
    kernels: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps 2-4 of :func:`path_risk`: ``(cells, row_of, lam_c, row_h, unknown_any)`` of the
    footprint rows at the samples (compiled or numpy, the same results)."""
    res = snapshot.resolution_m
    # 2. rows x lateral sample points -> cells; shape (n_s, n_rows, n_lat)
    c, s = np.cos(syaw), np.sin(syaw)
    if kernels:
        assert _kernels is not None
        x0, y0 = snapshot.origin_xy
        cells, row_of, lam_c, row_h, unknown_any, _ = _kernels.footprint_cells(
            sx, sy, c, s, offsets, lat, float(x0), float(y0), float(res),
            readonly(snapshot.known, bool), readonly(snapshot.lambda_, float),
            readonly(snapshot.height_diff_m, float), unknown_lambda, unknown_height)
        return cells, row_of, lam_c, row_h, unknown_any
    n_s = sx.size
    px = sx[:, None, None] + offsets[None, :, None] * c[:, None, None] - lat * s[:, None, None]
    py = sy[:, None, None] + offsets[None, :, None] * s[:, None, None] + lat * c[:, None, None]
    iy, ix = snapshot.world_to_cell(px, py)
    ny, nx = snapshot.shape
    inside = (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)
    flat = np.where(inside, iy * nx + ix, 0)
    known = snapshot.known.reshape(-1)[flat] & inside
    lam = np.where(known, snapshot.lambda_.reshape(-1)[flat], unknown_lambda)
    hgt = np.where(known, snapshot.height_diff_m.reshape(-1)[flat], unknown_height)

    # 3. row heights (their energies: _path_risk)
    row_h = hgt.max(axis=2)  # (n_s, n_rows)

    # 4. first visit of every cell in path order (off-window cells get unique keys too)
    off = np.int64(1 << 31)
    key = ((iy + off) << np.int64(32)) | (ix + off)
    key_f = key.reshape(-1)
    _, first = np.unique(key_f, return_index=True)
    first.sort()
    n_lat_rows = lat.size * offsets.size
    row_of = first // lat.size  # flat (sample, row) index
    lam_c = lam.reshape(-1)[first]
    unknown_any = ~known.reshape(n_s, n_lat_rows).all(axis=1)
    cells = np.stack((iy.reshape(-1)[first], ix.reshape(-1)[first]), axis=1)
    return cells, row_of, lam_c, row_h, unknown_any


@functools.lru_cache(maxsize=16)
def _lateral_offsets(width_m: float, step_m: float) -> np.ndarray:
    """The lateral sample offsets across a footprint row ``width_m`` wide, every ``step_m`` at
    most, ends included; made once per footprint and step (linspace costs ~20 us, a tenth of a
    one-pose path risk). Shared: never written to (it stays writable because the kernel is
    compiled for a writable array there)."""
    half_w = 0.5 * width_m
    return np.linspace(-half_w, half_w, math.ceil(width_m / step_m) + 1)


def _densify(
    p: np.ndarray, v_pose: np.ndarray, v_inside: np.ndarray, step: float, reach: float,
) -> tuple[np.ndarray, ...]:
    """Step 1 of :func:`path_risk` in numpy (the reference of the compiled
    :func:`~testbed.risk.path_kernels.densify`): ``(sx, sy, syaw, sv, spose, is_end)``."""
    n_poses = p.shape[0]
    d = np.diff(p, axis=0)
    dyaw = (d[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    sweep = np.hypot(d[:, 0], d[:, 1]) + np.abs(dyaw) * reach
    n_sub = np.maximum(1, np.ceil(sweep / step)).astype(np.int64)
    seg = np.repeat(np.arange(n_poses - 1), n_sub)
    ends = np.cumsum(n_sub)
    j = np.arange(seg.size) - np.repeat(ends - n_sub, n_sub) + 1
    t = j / n_sub[seg]
    is_end = j == n_sub[seg]
    sx = np.concatenate(([p[0, 0]], p[seg, 0] + t * d[seg, 0]))
    sy = np.concatenate(([p[0, 1]], p[seg, 1] + t * d[seg, 1]))
    syaw = np.concatenate(([p[0, 2]], p[seg, 2] + t * dyaw[seg]))
    sv = np.concatenate(([v_pose[0]], np.where(is_end, v_pose[seg + 1], v_inside[seg])))
    # pose index each sample "belongs to" for unknown_from_pose: the end pose of its segment
    spose = np.concatenate(([0], seg + 1))
    return sx, sy, syaw, sv, spose, is_end


def _path_risk(
    snapshot: MapSnapshot, wheel: WheelModel, sv: np.ndarray, cells: np.ndarray,
    lam_c: np.ndarray, row_of: np.ndarray, row_h: np.ndarray, unknown_any: np.ndarray,
    spose: np.ndarray, is_end: np.ndarray,
) -> PathRisk:
    """The rows' energies, then P, K_i and E[r] from the first-visit cells (``row_of``: the
    flat (sample, row) index that first visited each); both paths, numpy reductions."""
    row_r = wheel_energy_j(
        sv[:, None],
        row_h,
        stiffness_n_per_m=wheel.stiffness_n_per_m,
        mass_kg=wheel.mass_kg,
        wheel_radius_m=wheel.wheel_radius_m,
    )
    r_c = row_r.reshape(-1)[row_of]
    mu = snapshot.cell_area_m2 * lam_c
    before = np.cumsum(mu) - mu
    k = np.exp(-before) * -np.expm1(-mu)
    total = float(mu.sum())
    enters_unknown = bool(unknown_any.any())
    unknown_from = int(spose[np.argmax(unknown_any)]) if enters_unknown else -1
    row_max = row_h.max(axis=1)
    pose_idx = np.concatenate(([0], np.flatnonzero(is_end) + 1))
    return PathRisk(
        expected_j=float(np.dot(k, r_c)),
        probability=float(-np.expm1(-total)),
        cells=cells,
        k=k,
        r_j=r_c,
        lambdas=lam_c,
        max_height_m=float(row_h.max()),
        max_energy_j=float(row_r.max()),
        enters_unknown=enters_unknown,
        unknown_from_pose=unknown_from,
        pose_heights_m=row_max[pose_idx],
        sample_count=sv.size,
    )
