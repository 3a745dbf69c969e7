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

**Terrain cases** (:data:`~testbed.validation.cases.TERRAIN_OBSTACLES`): the impacts are the
detector's terrain features (``hit`` names the feature); the case is ``crossed`` once the rear
axle is a wheel radius past the terrain's end. The map is kept after every scan. Besides its
impacts a terrain case gives one ``wheel`` row per wheel (``row_kind``): the tyre's largest
dynamic energy while the wheel is over the terrain, 1/2 k_r (peak compression - median
compression there)^2 (a slope or rough ground has no impact, and a rigid car rocking over a
pothole loads the wheels beside it too), at the wheel's mean speed there, against the paper's r
with the feature's H (a pothole's depth, a rock's height) or, for a slope and rough ground,
the largest true H along the wheel's track (:func:`true_height_lattice`, the paper's H of the
exact surface on the map's lattice), and with the largest mapped H along its track.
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
from testbed.sim.impacts import Impact, paper_energy_j, paper_psi_rad
from testbed.validation.cases import (
    APPROACH_GAP_M,
    TERRAIN_OBSTACLES,
    ValidationCase,
    build_scenario,
    face_x_m,
    terrain_end_x_m,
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
    "contact_x_m", "contact_y_m", "contact_z_m", "scans_before_impact", "row_kind", "hit",
)
#: Wheel samples of a terrain case's ``wheel`` rows: one every this many physics steps.
WHEEL_SAMPLE_STEPS = 40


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


def true_height_lattice(world: Any, origin_xy: tuple[float, float], res: float,
                        shape: tuple[int, int], samples: int = 5) -> np.ndarray:
    """The paper's H of the exact surface on a map lattice (ny, nx): each cell's height is the
    highest of ``samples`` x ``samples`` points of :func:`~testbed.world.terrain_height_m` in
    it (the mapper keeps a cell's highest returns), H its height above its lowest
    8-neighbour (edge cells: their neighbours in the lattice)."""
    from testbed.world import terrain_height_m

    ny, nx = shape
    frac = (np.arange(samples) + 0.5) / samples
    xs = origin_xy[0] + (np.arange(nx)[:, None] + frac[None, :]).ravel() * res
    ys = origin_xy[1] + (np.arange(ny)[:, None] + frac[None, :]).ravel() * res
    gx, gy = np.meshgrid(xs, ys)
    z = np.asarray(terrain_height_m(world, gx, gy), dtype=float)
    z = np.nan_to_num(z, nan=0.0).reshape(ny, samples, nx, samples).max(axis=(1, 3))
    pad = np.pad(z, 1, mode="edge")
    low = np.min([pad[1 + dy:ny + 1 + dy, 1 + dx:nx + 1 + dx] for dy in (-1, 0, 1)
                  for dx in (-1, 0, 1) if dy or dx], axis=0)
    return z - low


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
        "scans_before_impact": scans, "row_kind": "impact", "hit": imp.obstacle,
    }


def _wheel_rows(case: ValidationCase, outcome: str, robot: RobotConfig,
                samples: dict[str, list[tuple[float, float, float, float, float, int]]],
                compressions: dict[str, list[tuple[float, float]]], x_range: tuple[float, float],
                true_h: Any, mapped_h: Any) -> list[dict[str, Any]]:
    """The ``wheel`` rows of a terrain case (see the module docstring). ``samples``: per wheel
    (time, x, y, z, horizontal speed, scans) of its centre; ``compressions``: per wheel (time,
    compression) of every step; ``true_h`` / ``mapped_h``: H at (x, y[, scans])."""
    k = robot.tyre_stiffness_n_per_m
    lo, hi = x_range
    rows = []
    for wheel, smp in samples.items():
        over = [s for s in smp if lo <= s[1] <= hi]
        if not over:
            continue
        t0, t1 = over[0][0], over[-1][0]
        comp = [(t, c) for t, c in compressions[wheel] if t0 <= t <= t1]
        median = float(np.median([c for _, c in comp]))
        t_peak, peak = max(comp, key=lambda tc: tc[1])
        at = min(over, key=lambda s: abs(s[0] - t_peak))
        speed = float(np.mean([s[4] for s in over]))
        if case.obstacle in ("slope", "rough"):
            h = max(true_h(s[1], s[2]) for s in over)
        else:
            h = case.height_m  # the feature's: a pothole's depth, a rock's height
        mh = [m for m in (mapped_h(s[1], s[2], s[5]) for s in over) if math.isfinite(m)]
        mapped = max(mh) if mh else math.nan
        dyn = max(peak - median, 0.0)
        rows.append({
            "case_id": case.case_id, "obstacle": case.obstacle,
            "nominal_height_m": case.height_m, "angle_deg": case.angle_deg,
            "commanded_speed_mps": case.speed_mps, "seed": case.rng_seed, "outcome": outcome,
            "wheel": wheel, "axle": "front" if wheel.startswith("front") else "rear",
            "time_s": t_peak, "speed_mps": speed, "height_m": h, "mapped_height_m": mapped,
            "psi_rad": math.nan, "paper_psi_rad": paper_psi_rad(h, robot.wheel_radius_m),
            "predicted_j": paper_energy_j(speed, h, robot),
            "predicted_from_map_j": (paper_energy_j(speed, mapped, robot)
                                     if math.isfinite(mapped) else math.nan),
            "measured_j": 0.5 * k * dyn * dyn, "raw_measured_j": 0.5 * k * peak * peak,
            "peak_compression_m": peak, "static_compression_m": median,
            "static_load_n": k * median, "contact_x_m": at[1], "contact_y_m": at[2],
            "contact_z_m": at[3] - robot.wheel_radius_m, "scans_before_impact": at[5],
            "row_kind": "wheel", "hit": "",
        })
    return rows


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
    terrain = case.obstacle in TERRAIN_OBSTACLES
    end_x = terrain_end_x_m(case, robot) if terrain else math.inf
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
                    if terrain:
                        h_cache[len(scan_times)] = (np.array(mapper.height_diff_m),
                                                    np.array(mapper.known))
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
        wheel_samples: dict[str, list[tuple[float, float, float, float, float, int]]] = {}
        wheel_comp: dict[str, list[tuple[float, float]]] = {}
        wheel_links = list(car.wheel_links)
        while True:
            if sensor is not None and mapper is not None and step % steps_lidar == 0:
                pos, quat = car.lidar_pose()
                cloud = sensor.scan(pos, quat, sim.time_s)
                mapper.update(cloud.points_world, cloud.origin)
                scan_times.append(sim.time_s)
                if terrain:
                    h_cache[len(scan_times)] = (np.array(mapper.height_diff_m),
                                                np.array(mapper.known))
            sim.step()
            step += 1
            t = sim.time_s
            contacts = car.wheel_contacts()
            if terrain:
                for w in contacts.wheels:
                    wheel_comp.setdefault(w.name, []).append((t, w.compression_m))
                if step % WHEEL_SAMPLE_STEPS == 0:
                    # a query of its own: the contacts' kinematics stay the detector's rule's
                    states = sim.client.getLinkStates(car.body_id, wheel_links,
                                                      computeLinkVelocity=1)
                    for w, ls in zip(contacts.wheels, states, strict=True):
                        (x, y, z), (vx, vy, _) = ls[0], ls[6]
                        wheel_samples.setdefault(w.name, []).append(
                            (t, x, y, z, math.hypot(vx, vy), len(scan_times)))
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
                if vs.x_m > end_x + robot.wheel_radius_m:  # the rear axle is past the terrain
                    outcome = "crossed"
                    break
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
    if terrain:
        rows += _terrain_wheel_rows(case, outcome, robot, scenario, fx, end_x, wheel_samples,
                                    wheel_comp, h_cache, origin, res, mapper)
    return CaseResult(case.case_id, outcome, tuple(rows), sim_time, len(scan_times), collision)


def _terrain_wheel_rows(case: ValidationCase, outcome: str, robot: RobotConfig, scenario: Any,
                        fx: float, end_x: float, samples: dict, compressions: dict,
                        h_cache: dict, origin: Any, res: Any, mapper: Any
                        ) -> list[dict[str, Any]]:
    """:func:`_wheel_rows` of a terrain case, with the true and the mapped H looked up on the
    mapper's lattice (the true H on the default one when the lidar was off)."""
    if origin is None or res is None:
        cfg = MapperConfig.for_robot(robot)
        res = cfg.resolution_m
        ny, nx = cfg.shape
        origin = (fx - nx * res / 2, -ny * res / 2)
        shape = (ny, nx)
    else:
        shape = mapper.snapshot().height_diff_m.shape
    true = true_height_lattice(scenario.world, origin, res, shape)

    def true_h(x: float, y: float) -> float:
        return _mapped_height(true, np.ones(true.shape, bool), origin, res, x, y)

    def mapped_h(x: float, y: float, scans: int) -> float:
        cached = h_cache.get(scans)
        if cached is None:
            return math.nan
        return _mapped_height(cached[0], cached[1], origin, res, x, y)

    return _wheel_rows(case, outcome, robot, samples, compressions, (fx - 0.3, end_x + 0.3),
                       true_h, mapped_h)
