"""Run one open-loop validation case: the car at a fixed command across one obstacle, with the
lidar and the Lambda-Field mapper running, every wheel impact measured.

Per case (:func:`run_case`):

1. The scenario is built in code (:func:`testbed.validation.cases.build_scenario`), the car is
   spawned at rest and commanded ``speed_mps`` straight ahead (no planner, steering 0).
2. **Pre-approach scans.** The VLP-16 at 1 m height is blind within 3.7 m, so a car started
   1.5 m before a face has never seen it. Before the physics starts, the lidar scans from the
   poses it would have had while driving up on the flat road from 7 m before the face: the
   start pose's lidar pose translated back along x, one scan every ``v * lidar_period`` of
   travel, at most ``MAX_PRE_SCANS`` (evenly spread). The ground before the face is flat, so
   these poses are what the car's pose would have been (no pitch, the same height).
3. **Physics at 2 kHz**, one lidar scan (Embree backend, VLP-16, 1 cm range noise, the case's
   seeded generator) every ``lidar_period_s`` from the car's true lidar pose, integrated by the
   mapper; the impact detector runs every step.
4. **Mapped H at an impact**: the mapper's H as it was at the impact's first contact (the last
   scan before it), max over the 3 x 3 cells around the contact point (a face lies in, or on
   the border of, the cell flagged for it: see :mod:`testbed.mapping.mapper`); NaN if none of
   those cells was ever measured.
5. **End**: 1 s after the later rear-wheel impact, or when the car has stood still for 1.5 s
   after its first impact or a front wheel hit the face ``MAX_IMPACTS_PER_WHEEL`` times
   (bouncing back from a step it cannot climb), or 0.25 s after a collision (a chassis or
   non-wheel part touching anything), or at a time limit ((gap + L + 1.5 m) / v + 4 s).

The outcome of the case is one of ``crossed`` (all four wheels hit the face), ``stalled`` (the
car stopped against it), ``collision`` and ``incomplete`` (time limit with fewer impacts).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from testbed.mapping import LambdaFieldMapper, MapperConfig
from testbed.robot.config import DEFAULT_ROBOT_PATH, RobotConfig, load_robot
from testbed.sim.impacts import Impact, paper_energy_j
from testbed.validation.cases import (
    APPROACH_GAP_M,
    ValidationCase,
    build_scenario,
    face_x_m,
)

#: Lidar scan period of the cases (s), as in the shipped scenarios.
LIDAR_PERIOD_S = 0.1
#: Range noise sigma of the lidar (m), as in the shipped scenarios.
RANGE_NOISE_STD_M = 0.01
#: How far before the face the pre-approach scans start (lidar x, m).
PRE_APPROACH_M = 7.0
#: Most pre-approach scans per case (bounds the cost of the slow cases).
MAX_PRE_SCANS = 40
#: How long the case runs after the later rear-wheel impact (s).
AFTER_REAR_S = 1.0
#: A front wheel bouncing back against a face this often -> "stalled".
MAX_IMPACTS_PER_WHEEL = 3
#: Car at rest this long after its first impact -> "stalled" (s).
STALL_S = 1.5

#: The CSV columns of one impact row, in order (units in the names; see the README section).
ROW_COLUMNS: tuple[str, ...] = (
    "case_id", "obstacle", "nominal_height_m", "angle_deg", "commanded_speed_mps", "seed",
    "outcome", "wheel", "axle", "time_s", "speed_mps", "height_m", "mapped_height_m",
    "psi_rad", "paper_psi_rad", "predicted_j", "predicted_from_map_j", "measured_j",
    "raw_measured_j", "peak_compression_m", "static_compression_m", "static_load_n",
    "contact_x_m", "contact_y_m", "contact_z_m", "scans_before_impact",
)


@dataclasses.dataclass(frozen=True)
class CaseResult:
    """What one case produced: its outcome, its impact rows (dicts with :data:`ROW_COLUMNS`),
    simulated time, lidar scans, and, on collision, the collision text."""

    case_id: str
    outcome: str
    rows: tuple[dict[str, Any], ...]
    sim_time_s: float
    scans: int
    collision: str | None = None


def _mapped_height(H: np.ndarray, known: np.ndarray, origin_xy: tuple[float, float],
                   res: float, x: float, y: float) -> float:
    ny, nx = H.shape
    ix = math.floor((x - origin_xy[0]) / res)
    iy = math.floor((y - origin_xy[1]) / res)
    y0, y1 = max(iy - 1, 0), min(iy + 2, ny)
    x0, x1 = max(ix - 1, 0), min(ix + 2, nx)
    if y0 >= y1 or x0 >= x1:
        return math.nan
    k = known[y0:y1, x0:x1]
    if not k.any():
        return math.nan
    return float(np.max(np.where(k, H[y0:y1, x0:x1], -np.inf)))


def _row(case: ValidationCase, outcome: str, imp: Impact, mapped_h: float, scans: int,
         robot: RobotConfig) -> dict[str, Any]:
    point = imp.contact_point_m or (math.nan, math.nan, math.nan)
    from_map = paper_energy_j(imp.speed_mps, mapped_h, robot) if math.isfinite(mapped_h) \
        else math.nan
    return {
        "case_id": case.case_id, "obstacle": case.obstacle,
        "nominal_height_m": case.height_m, "angle_deg": case.angle_deg,
        "commanded_speed_mps": case.speed_mps, "seed": case.rng_seed, "outcome": outcome,
        "wheel": imp.wheel, "axle": "front" if imp.wheel.startswith("front") else "rear",
        "time_s": imp.time_s, "speed_mps": imp.speed_mps, "height_m": imp.height_m,
        "mapped_height_m": mapped_h, "psi_rad": imp.psi_rad, "paper_psi_rad": imp.paper_psi_rad,
        "predicted_j": imp.predicted_j, "predicted_from_map_j": from_map,
        "measured_j": imp.peak_energy_j, "raw_measured_j": imp.raw_peak_energy_j,
        "peak_compression_m": imp.peak_compression_m,
        "static_compression_m": imp.static_compression_m, "static_load_n": imp.static_load_n,
        "contact_x_m": point[0], "contact_y_m": point[1], "contact_z_m": point[2],
        "scans_before_impact": scans,
    }


def run_case(case: ValidationCase, robot_path: str | Path = DEFAULT_ROBOT_PATH, *,
             lidar: bool = True) -> CaseResult:
    """Run one case (see the module docstring); deterministic for a given case and robot file.

    Args:
        case: the case.
        robot_path: robot TOML (its URDF must be current).
        lidar: run the lidar and the mapper (False: ``mapped_height_m`` is NaN; for tests of the
            physics alone).

    Raises:
        SimulationError: non-finite car state.
    """
    from testbed.sensors import VLP16, EmbreeRayBackend, LidarSensor
    from testbed.sim.simulation import Simulation
    from testbed.world import build_static_objects

    robot = load_robot(robot_path)
    scenario = build_scenario(case, robot, Path(robot_path))
    fx = face_x_m(case, robot)
    mapper = sensor = None
    if lidar:
        rng = np.random.default_rng(case.rng_seed)
        backend = EmbreeRayBackend(build_static_objects(scenario.world))
        sensor = LidarSensor(VLP16, backend, range_noise_std_m=RANGE_NOISE_STD_M,
                             dropout_prob=0.0, rng=rng)
        mapper = LambdaFieldMapper(MapperConfig.for_robot(robot), (fx, 0.0))
    scan_times: list[float] = []
    h_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    v = case.speed_mps

    with Simulation(scenario, robot) as sim:
        car = sim.car
        ground = car.ground_body_ids
        ground_names = {sim.object_name(b) for b in ground}
        if sensor is not None and mapper is not None:
            pos0, quat0 = car.lidar_pose()
            dist = pos0[0] - (fx - PRE_APPROACH_M)
            if dist > 0:
                n = min(MAX_PRE_SCANS, max(1, math.ceil(dist / (v * LIDAR_PERIOD_S))))
                for k in range(n):
                    off = -dist + k * dist / n
                    pos = np.array([pos0[0] + off, pos0[1], pos0[2]])
                    cloud = sensor.scan(pos, quat0, off / v)
                    mapper.update(cloud.points_world, cloud.origin)
                    scan_times.append(off / v)
        det = sim.impact_detector()
        car.command(v, 0.0)
        steps_lidar = sim.steps_per_period(LIDAR_PERIOD_S)
        t_limit = (APPROACH_GAP_M + robot.wheelbase_m + 1.5) / v + 4.0
        first_impact_s: float | None = None
        rest_since: float | None = None
        rest_xy = (math.nan, math.nan)
        rear_times: dict[str, float] = {}
        collision: str | None = None
        collision_s = math.inf
        outcome = "incomplete"
        step = 0
        while True:
            if sensor is not None and mapper is not None and step % steps_lidar == 0:
                pos, quat = car.lidar_pose()
                cloud = sensor.scan(pos, quat, sim.time_s)
                mapper.update(cloud.points_world, cloud.origin)
                scan_times.append(sim.time_s)
            sim.step()
            step += 1
            t = sim.time_s
            contacts = car.wheel_contacts()
            if mapper is not None and len(scan_times) not in h_cache and any(
                    o.name not in ground_names for w in contacts.wheels for o in w.objects):
                h_cache[len(scan_times)] = (np.array(mapper.height_diff_m),
                                            np.array(mapper.known))
            for imp in det.update(t, contacts):
                del imp  # collected in det.impacts
            for ev_wheel in ("rear_left_wheel", "rear_right_wheel"):
                if ev_wheel not in rear_times:
                    hit = [i for i in det.impacts if i.wheel == ev_wheel]
                    if hit:
                        rear_times[ev_wheel] = hit[0].time_s
            if det.impacts and first_impact_s is None:
                first_impact_s = det.impacts[0].time_s
            if step % 10 == 0:
                if collision is None:
                    collision = sim.collision()
                    if collision is not None:
                        collision_s = t
                vs = car.state()
                # "at rest" = no progress: a car pushing against a face it cannot climb jitters
                # (its driven wheels slip), so its speed alone never settles to zero
                moved = math.hypot(vs.x_m - rest_xy[0], vs.y_m - rest_xy[1])
                if first_impact_s is not None and (rest_since is None or not moved <= 0.02):
                    rest_since, rest_xy = t, (vs.x_m, vs.y_m)
            if t >= collision_s + 0.25:
                outcome = "collision"
                break
            if len(rear_times) == 2 and t >= max(rear_times.values()) + AFTER_REAR_S:
                outcome = "crossed"
                break
            if (rest_since is not None and t - rest_since >= STALL_S) or any(
                    sum(1 for i in det.impacts if i.wheel == w) >= MAX_IMPACTS_PER_WHEEL
                    for w in ("front_left_wheel", "front_right_wheel")):
                outcome = "stalled"
                break
            if t >= t_limit:
                break
        det.flush()
        impacts = list(det.impacts)
        sim_time = sim.time_s
    origin = res = None
    if mapper is not None:
        snap = mapper.snapshot()
        origin, res = snap.origin_xy, snap.resolution_m
    rows = []
    for imp in impacts:
        scans = bisect.bisect_right(scan_times, imp.time_s)
        mapped = math.nan
        if origin is not None and res is not None and imp.contact_point_m is not None:
            cached = h_cache.get(scans)
            if cached is not None:
                mapped = _mapped_height(cached[0], cached[1], origin, res,
                                        imp.contact_point_m[0], imp.contact_point_m[1])
        rows.append(_row(case, outcome, imp, mapped, scans, robot))
    return CaseResult(case.case_id, outcome, tuple(rows), sim_time, len(scan_times), collision)
