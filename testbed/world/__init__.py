"""Scenario worlds: TOML schema, analytic terrain geometry and trimesh meshes (no pybullet).

Public API: :func:`load_scenario` -> :class:`Scenario`; :class:`WorldConfig` (with
``forbidden_mask``); :func:`build_static_objects` -> :class:`StaticObject` meshes;
:func:`terrain_height_m` and :func:`obstacle_at` (vectorised ground truth).
"""

from testbed.world.geometry import obstacle_at, terrain_height_m
from testbed.world.meshes import StaticObject, build_static_objects, combined_mesh
from testbed.world.scenario import (
    WORLDS_DIR,
    RunSettings,
    Scenario,
    list_scenarios,
    load_scenario,
)
from testbed.world.schema import (
    Building,
    Cone,
    Curb,
    CustomObstacle,
    ForbiddenArea,
    Pole,
    Pose2D,
    RoadConfig,
    Sidewalk,
    SpeedBump,
    Wall,
    WorldConfig,
)

__all__ = [
    "WORLDS_DIR",
    "Building",
    "Cone",
    "Curb",
    "CustomObstacle",
    "ForbiddenArea",
    "Pole",
    "Pose2D",
    "RoadConfig",
    "RunSettings",
    "Scenario",
    "Sidewalk",
    "SpeedBump",
    "StaticObject",
    "Wall",
    "WorldConfig",
    "build_static_objects",
    "combined_mesh",
    "list_scenarios",
    "load_scenario",
    "obstacle_at",
    "terrain_height_m",
]
