"""Open-loop validation cases: one obstacle, one height, one speed, one approach angle.

A :class:`ValidationCase` is built into a :class:`~testbed.world.Scenario` in code (no TOML file
per case): flat ground, no road, and a single obstacle whose near face crosses the car's path
``APPROACH_GAP_M`` ahead of the front wheels' first contact. The car starts at rest with its
rear-axle centre at the origin, yaw 0 (driving towards +x). The obstacle's heading is the
approach angle: ``angle_deg = 0`` meets the face square on, 45 deg at a slant (the left front
wheel first).

Obstacle types (``height_m`` is the nominal top height H):

- ``bump_rubber``: a rubber speed bump like the paper's (``worlds/speed_bump.toml`` scaled by H):
  border rising 2/3 H over 2 cm, ramps to H, a 30 cm flat top, 0.74 m deep. The wheel meets the
  border, so the impact's true H is 2/3 of the nominal height.
- ``bump_block``: a flat-topped block 0.5 m deep with vertical borders (true H = H).
- ``curb_step``: a raised platform 4 m deep with a vertical face (a curb step; the car stays on
  top until the case ends). Above the wheel radius a step cannot be climbed.

Terrain obstacle types (``[world.terrain]`` on a 5 cm grid, flat before ``face_x_m``; straight
approach only, ``angle_deg = 0``; the wheel impacts are the detector's terrain features, see
:mod:`testbed.sim.impacts`):

- ``pothole``: a round hole ``height_m`` deep and ``POTHOLE_DIAMETER_M`` (0.6 m, wider than the
  wheel) across, its near rim at the face, under the right wheels: a wheel can drop to its
  floor and then meets the far rim. The paper's H for the far rim is the depth.
- ``pothole_narrow``: the same, ``NARROW_POTHOLE_DIAMETER_M`` (0.25 m) across: the wheel
  bridges it and drops at most R - sqrt(R^2 - (D/2)^2) (3.35 cm).
- ``rock``: one dome of height (and radius) ``height_m`` under the right wheels (the rocks
  generator with its mean and maximum height both H; the first terrain seed giving the
  maximum is used).
- ``slope``: a ramp rising ``height_m`` over ``RAMP_RUN_M`` (2 m: 0.35 m is 10 deg), then level.
- ``rough``: rough ground of amplitude ``height_m`` (3 octaves of value noise, 1 m largest
  wavelength, the case's seed) over ``ROUGH_LENGTH_M`` after the face.

The face position along x gets a per-case offset in [0, 0.1) m (one map cell) from the case seed,
so that the sweep samples how the face falls on the mapper's 10 cm lattice. Everything is
deterministic given the case (its seed is a hash of its id).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from pathlib import Path
from typing import Literal

import numpy as np

from testbed.config import param, validate_fields
from testbed.errors import ConfigError
from testbed.robot.config import DEFAULT_ROBOT_PATH, RobotConfig
from testbed.world import Curb, Pose2D, RunSettings, Scenario, SpeedBump, WorldConfig
from testbed.world.schema import TerrainConfig

ObstacleType = Literal["bump_rubber", "bump_block", "curb_step", "pothole", "pothole_narrow",
                       "rock", "slope", "rough"]
#: The obstacle types built from terrain (see the module docstring).
TERRAIN_OBSTACLES: tuple[str, ...] = ("pothole", "pothole_narrow", "rock", "slope", "rough")
OBSTACLES: tuple[str, ...] = ("bump_rubber", "bump_block", "curb_step", *TERRAIN_OBSTACLES)

#: Distance (m) from the front wheels' contact point at the start to the face (along x, at y = 0).
APPROACH_GAP_M = 1.5
#: Depth (m) of the curb-step platform.
CURB_DEPTH_M = 4.0
#: Depth (m) of the block bump.
BLOCK_DEPTH_M = 0.5
#: Across-path width (m) of every obstacle (covers the car's track at 45 deg over the platform).
OBSTACLE_WIDTH_M = 9.0
#: Diameters (m) of the two potholes.
POTHOLE_DIAMETER_M = 0.6
NARROW_POTHOLE_DIAMETER_M = 0.25
#: Horizontal run (m) of the slope's ramp.
RAMP_RUN_M = 2.0
#: Length (m) of the rough ground along the path.
ROUGH_LENGTH_M = 3.0
#: Grid spacing (m) of the terrain cases.
TERRAIN_RESOLUTION_M = 0.05


@dataclasses.dataclass(frozen=True)
class ValidationCase:
    """One open-loop case (see the module docstring).

    Attributes:
        obstacle: ``bump_rubber``, ``bump_block`` or ``curb_step``.
        height_m: nominal obstacle height H (m), 0 < H <= 0.5.
        speed_mps: commanded constant speed (m/s).
        angle_deg: approach angle between the car's heading and the face normal (deg).
        seed: seed of the case's generator (lidar noise, face offset); default: from the id.
    """

    obstacle: ObstacleType
    height_m: float = param(gt=0.0, le=0.5, doc="nominal height H (m)")
    speed_mps: float = param(gt=0.0, le=3.0, doc="commanded speed (m/s)")
    angle_deg: float = param(0.0, ge=0.0, le=60.0, doc="approach angle (deg)")
    seed: int | None = param(None, ge=0)

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.obstacle not in OBSTACLES:
            raise ConfigError("", "obstacle", f"must be one of {', '.join(OBSTACLES)}",
                              self.obstacle)
        if self.obstacle in TERRAIN_OBSTACLES and self.angle_deg != 0.0:
            raise ConfigError("", "angle_deg", "must be 0 for a terrain obstacle (straight "
                              "approach)", self.angle_deg)

    @property
    def case_id(self) -> str:
        """Stable key of the case (the CSV's ``case_id``): type, H in mm, v in cm/s, angle."""
        return (f"{self.obstacle}-h{round(self.height_m * 1000):03d}"
                f"-v{round(self.speed_mps * 100):03d}-a{round(self.angle_deg):02d}")

    @property
    def rng_seed(self) -> int:
        """The seed actually used: ``seed`` or a CRC32 of the case id (stable across runs)."""
        return self.seed if self.seed is not None else zlib.crc32(self.case_id.encode())

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_deg)


def impact_reach_m(robot: RobotConfig, height_m: float) -> float:
    """Horizontal distance (m) from a wheel's centre to a face of height H at first contact."""
    r = robot.wheel_radius_m
    h = min(height_m, r)
    return math.sqrt(r * r - (r - h) ** 2)


def face_offset_m(case: ValidationCase) -> float:
    """The case's face offset along x in [0, 0.1) m (see the module docstring)."""
    return float(np.random.default_rng([case.rng_seed, 1]).uniform(0.0, 0.1))


def face_x_m(case: ValidationCase, robot: RobotConfig) -> float:
    """World x (m) where the obstacle's near face crosses y = 0 (a terrain obstacle: where the
    terrain starts, a pothole's near rim, a rock's foot)."""
    reach = 0.0 if case.obstacle in TERRAIN_OBSTACLES else impact_reach_m(robot, case.height_m)
    return robot.wheelbase_m + reach + APPROACH_GAP_M + face_offset_m(case)


def terrain_end_x_m(case: ValidationCase, robot: RobotConfig) -> float:
    """World x (m) where a terrain obstacle ends (its far rim, the rock's far foot, the ramp's
    top, the rough ground's end); the case ends once the rear wheels are a radius past it."""
    fx = face_x_m(case, robot)
    return fx + {"pothole": POTHOLE_DIAMETER_M, "pothole_narrow": NARROW_POTHOLE_DIAMETER_M,
                 "rock": 2.0 * case.height_m, "slope": RAMP_RUN_M,
                 "rough": ROUGH_LENGTH_M}[case.obstacle]


def _terrain(case: ValidationCase, robot: RobotConfig, x_max_m: float) -> TerrainConfig:
    fx = face_x_m(case, robot)
    h = case.height_m
    side = -robot.track_m / 2  # the right wheels' line
    if case.obstacle in ("pothole", "pothole_narrow"):
        # one hole: the generator places it wholly inside its area, 2 mm wider than it
        r = (POTHOLE_DIAMETER_M if case.obstacle == "pothole" else NARROW_POTHOLE_DIAMETER_M) / 2
        cx = fx + r
        return TerrainConfig(generator="potholes", depth_m=h, diameter_m=2 * r, count=1,
                             area_xy_m=(cx - r - 0.001, side - r - 0.001, cx + r + 0.001,
                                        side + r + 0.001), resolution_m=TERRAIN_RESOLUTION_M)
    if case.obstacle == "rock":
        # one rock (100 per m^2 on 0.01 m^2) centred within 5 cm of (fx + h, side)
        from testbed.world.terrain import grid_heights

        area = (fx + h - 0.05, side - 0.05, fx + h + 0.05, side + 0.05)
        for seed in range(64):
            cfg = TerrainConfig(generator="rocks", seed=seed, density_per_m2=100.0,
                                rock_height_mean_m=h, rock_height_max_m=h, area_xy_m=area,
                                resolution_m=TERRAIN_RESOLUTION_M)
            world = WorldConfig(x_min_m=-7.0, x_max_m=x_max_m, y_min_m=-4.0, y_max_m=4.0)
            feats = grid_heights(dataclasses.replace(world, terrain=cfg)).features
            if feats and feats[0].height_m == h:
                return cfg
        raise ConfigError("", "height_m", "no terrain seed gives a rock of this height", h)
    if case.obstacle == "slope":
        return TerrainConfig(generator="ramp", ramp_start_x_m=fx, ramp_end_x_m=fx + RAMP_RUN_M,
                             rise_m=h, resolution_m=TERRAIN_RESOLUTION_M)
    return TerrainConfig(generator="rough", amplitude_m=h, wavelength_m=1.0, octaves=3,
                         seed=case.rng_seed % (2**31), resolution_m=TERRAIN_RESOLUTION_M,
                         area_xy_m=(fx, -4.0, fx + ROUGH_LENGTH_M, 4.0))


def true_face_height_m(case: ValidationCase) -> float:
    """The height (m) of the face the wheel meets first (the border of a rubber bump)."""
    if case.obstacle == "bump_rubber":
        return case.height_m * 2.0 / 3.0
    return case.height_m


def obstacle_depth_m(case: ValidationCase) -> float:
    return {"bump_rubber": 0.74, "bump_block": BLOCK_DEPTH_M,
            "curb_step": CURB_DEPTH_M}[case.obstacle]


def build_world(case: ValidationCase, robot: RobotConfig) -> WorldConfig:
    """Flat ground with the case's one obstacle (named after its type; a terrain obstacle: the
    terrain). Bounds leave 6 m behind the start (for the lidar's pre-approach, see
    :mod:`testbed.validation.runner`)."""
    if case.obstacle in TERRAIN_OBSTACLES:
        x_max = terrain_end_x_m(case, robot) + robot.wheelbase_m + 3.0
        return WorldConfig(x_min_m=-7.0, x_max_m=x_max, y_min_m=-4.0, y_max_m=4.0,
                           terrain=_terrain(case, robot, x_max))
    a = case.angle_rad
    depth = obstacle_depth_m(case)
    fx = face_x_m(case, robot)
    cx, cy = fx + depth / 2 * math.cos(a), depth / 2 * math.sin(a)
    common = {"x_m": cx, "y_m": cy, "heading_rad": a, "width_m": OBSTACLE_WIDTH_M,
              "name": case.obstacle}
    bumps: tuple[SpeedBump, ...] = ()
    curbs: tuple[Curb, ...] = ()
    h = case.height_m
    if case.obstacle == "bump_rubber":
        bumps = (SpeedBump(height_m=h, depth_m=depth, edge_height_m=2.0 * h / 3.0,
                           edge_run_m=0.02, top_depth_m=0.30, **common),)
    elif case.obstacle == "bump_block":
        bumps = (SpeedBump(height_m=h, depth_m=depth, edge_height_m=h, edge_run_m=0.0,
                           top_depth_m=depth, **common),)
    else:
        curbs = (Curb(height_m=h, depth_m=depth, edge_run_m=0.0, **common),)
    obj = (bumps or curbs)[0]
    corners = obj.corners_xy()
    margin = 1.0
    return WorldConfig(
        x_min_m=min(-7.0, float(corners[:, 0].min()) - margin),
        x_max_m=float(corners[:, 0].max()) + margin,
        y_min_m=min(-4.0, float(corners[:, 1].min()) - margin),
        y_max_m=max(4.0, float(corners[:, 1].max()) + margin),
        speed_bumps=bumps, curbs=curbs,
    )


def build_scenario(case: ValidationCase, robot: RobotConfig,
                   robot_path: Path = DEFAULT_ROBOT_PATH) -> Scenario:
    """The case as a :class:`~testbed.world.Scenario` (start at the origin, straight route)."""
    world = build_world(case, robot)
    end = (world.x_max_m - 0.5, 0.0)
    return Scenario(
        name=case.case_id, description=f"validation case {case.case_id}",
        source_path=Path(f"<validation:{case.case_id}>"), world=world,
        robot_path=Path(robot_path), start=Pose2D(0.0, 0.0, 0.0),
        reference_xy=((0.0, 0.0), end), goal_xy=end, goal_tolerance_m=0.5,
        run=RunSettings(seed=case.rng_seed % (2**31)),
    )


# --- sweeps ----------------------------------------------------------------------------------
BUMP_HEIGHTS_M = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12, 0.15)
CURB_HEIGHTS_M = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.18, 0.21, 0.24, 0.27, 0.30)
SPEEDS_MPS = (0.2, 0.6, 1.0, 1.5)
ANGLES_DEG = (0.0, 20.0, 45.0)


#: Terrain cases of the full sweep: obstacle -> heights (m); each at every speed, straight.
TERRAIN_HEIGHTS_M: dict[str, tuple[float, ...]] = {
    "pothole": (0.04, 0.06, 0.08, 0.10, 0.12),
    "pothole_narrow": (0.06, 0.10),
    "rock": (0.04, 0.06, 0.08, 0.12),
    "slope": (0.175, 0.353),  # 5 and 10 deg over the 2 m ramp
    "rough": (0.02, 0.04),
}


def full_sweep() -> list[ValidationCase]:
    """The full sweep: 2 bump profiles x 7 heights (2-15 cm) and the curb step x 12 heights
    (2-30 cm, above R = 25 cm), each x 4 speeds (0.2-1.5 m/s) x 3 angles (0, 20, 45 deg):
    312 cases; then the terrain obstacles of :data:`TERRAIN_HEIGHTS_M` x 4 speeds, straight:
    60 cases."""
    out = []
    for obstacle in OBSTACLES:
        if obstacle in TERRAIN_OBSTACLES:
            for h in TERRAIN_HEIGHTS_M[obstacle]:
                for v in SPEEDS_MPS:
                    out.append(ValidationCase(obstacle, h, v, 0.0))  # type: ignore[arg-type]
            continue
        heights = CURB_HEIGHTS_M if obstacle == "curb_step" else BUMP_HEIGHTS_M
        for h in heights:
            for v in SPEEDS_MPS:
                for a in ANGLES_DEG:
                    out.append(ValidationCase(obstacle, h, v, a))  # type: ignore[arg-type]
    return out


def quick_sweep() -> list[ValidationCase]:
    """A small sweep (21 cases, about 90 impacts) spanning every obstacle type, H 2-30 cm (two
    above R), v 0.2-1.5 m/s and angles 0-45 deg. It leaves out the slow (0.2 m/s) slanted
    approaches, where the full sweep finds the drive torque pushing a wheel into the face
    beyond the paper's bound (see the README section)."""
    spec = [
        ("bump_rubber", 0.09, 1.0, 0.0),   # the paper's bump
        ("bump_rubber", 0.09, 0.5, 30.0),
        ("bump_rubber", 0.06, 1.5, 45.0),
        ("bump_rubber", 0.12, 0.2, 0.0),
        ("bump_block", 0.02, 0.6, 0.0),
        ("bump_block", 0.04, 1.5, 0.0),
        ("bump_block", 0.12, 0.8, 45.0),
        ("bump_block", 0.08, 1.2, 20.0),
        ("curb_step", 0.02, 1.5, 0.0),
        ("curb_step", 0.06, 0.5, 0.0),
        ("curb_step", 0.10, 0.2, 0.0),
        ("curb_step", 0.12, 1.2, 20.0),
        ("curb_step", 0.15, 1.5, 45.0),
        ("curb_step", 0.18, 1.0, 0.0),
        ("curb_step", 0.27, 0.6, 0.0),     # above R: not climbable
        ("curb_step", 0.30, 1.5, 0.0),     # above R, full speed
        ("pothole", 0.08, 0.6, 0.0),
        ("pothole_narrow", 0.08, 1.0, 0.0),
        ("rock", 0.08, 1.0, 0.0),
        ("slope", 0.353, 1.0, 0.0),        # 10 deg
        ("rough", 0.03, 1.0, 0.0),
    ]
    return [ValidationCase(o, h, v, a) for o, h, v, a in spec]  # type: ignore[arg-type]
