"""Scenario files: a world, the robot file, the start pose, the route and default run settings.

File layout (TOML; every table is validated, unknown keys are errors)::

    name = "speed_bump"                  # optional, defaults to the file name without .toml
    description = "..."
    extends = "base.toml"                # optional: start from another scenario file (see below)
    robot = "../robots/ackermann_car.toml"   # relative to this file; must exist

    [start]   x_m, y_m, yaw_rad          # rear-axle centre
    [route]   reference_xy = [[x, y], ...] (>= 2 points) or lane = K (the reference is road lane
              K's centre line: from x_start_m to x_end_m at its centre y on a straight road, its
              sampled offset polyline along a centre line), goal_xy = [x, y], goal_tolerance_m
    [run]     duration_s, risk_threshold_j, seed, control_period_s, lidar_period_s,
              lidar_pattern, range_noise_std_m, dropout_prob
    [world]   bounds, [world.road], [[world.speed_bumps]], [[world.curbs]], [[world.sidewalks]],
              [[world.cones]], [[world.poles]], [[world.walls]], [[world.buildings]],
              [[world.custom_obstacles]] (mesh_file relative to the file), [[world.forbidden_areas]]
    [world.road]  either x_start_m, x_end_m, center_y_m (straight along +x) or
              centerline_xy = [[x, y], ...] (>= 2 points) with corner_radius_m (each interior
              vertex rounded by an arc of that radius; required when there is a corner; larger
              than the half width + curb_width_m + sidewalk_width_m, the arcs fitting on the
              segments); lane_count, lane_width_m (lane 0 the right-most along the direction of
              the centre line), curb_height_m, curb_width_m, curb_edge_run_m, sidewalk_width_m

``extends``: the base file is read first (recursively, cycles are errors); then the tables of this
file are merged into it key by key (a table merges into a table, any other value, arrays of tables
included, replaces the base's). Relative paths (``robot``, ``mesh_file``, ``lidar_pattern`` files)
are resolved against the file that wrote them. ``name`` and ``description`` are never inherited.
Errors in the base file name the base file; errors in the merged result name this file. The
two forms of ``[route]`` (``reference_xy`` / ``lane``) and of ``[world.road]`` (straight /
``centerline_xy``) replace each other: a file giving keys of one form only drops the base's other.

Scenario families (:mod:`testbed.world.families`): a file giving at least one value as a
distribution (``{uniform = [a, b]}``, ``{normal = [mu, sigma]}``, ``{choice = [...]}``) is a
family, not a scenario: :func:`load_scenario` refuses it with a :class:`~testbed.world.families.
FamilyError` (a ConfigError) saying how to sample it (``testbed generate`` or ``testbed run
--sample K``); it never picks a value silently. A family may extend a scenario or a family.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from testbed.config import from_mapping, load_toml, param, validate_fields
from testbed.errors import ConfigError
from testbed.world.geometry import custom_mesh
from testbed.world.schema import Pose2D, RoadConfig, WorldConfig


@dataclass(frozen=True)
class RunSettings:
    """Default settings of a run in this scenario (the CLI may override them)."""

    duration_s: float = param(40.0, gt=0.0, doc="simulated duration of a run (s)")
    risk_threshold_j: float = param(3.0, ge=0.0, doc="E[r] limit of the NMPC (J)")
    seed: int = param(0, ge=0, doc="seed of the run's numpy Generator")
    control_period_s: float = param(0.1, gt=0.0, doc="NMPC period (s)")
    lidar_period_s: float = param(0.1, gt=0.0, doc="lidar scan period (s)")
    lidar_pattern: str = "vlp16"  # a preset name or a pattern TOML path relative to the file
    range_noise_std_m: float = param(0.01, ge=0.0, doc="lidar range noise sigma (m)")
    dropout_prob: float = param(0.0, ge=0.0, lt=1.0, doc="probability a lidar ray is lost")


@dataclass(frozen=True)
class Route:
    """The reference path (a polyline, or a road lane whose centre line it is) and the goal."""

    goal_xy: tuple[float, float]
    reference_xy: tuple[tuple[float, float], ...] = ()
    lane: int | None = param(None, ge=0, doc="road lane whose centre line is the reference")
    goal_tolerance_m: float = param(0.5, gt=0.0)

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.lane is not None:
            if self.reference_xy:
                raise ConfigError("", "lane", "give either reference_xy or lane, not both",
                                  self.lane)
            return  # resolved against the world's road by the loader
        if not self.reference_xy:
            raise ConfigError("", "reference_xy", "missing required key (or give lane)")
        if len(self.reference_xy) < 2:
            raise ConfigError("", "reference_xy", "needs at least 2 points", self.reference_xy)
        for i in range(1, len(self.reference_xy)):
            if math.dist(self.reference_xy[i - 1], self.reference_xy[i]) <= 0:
                raise ConfigError("", f"reference_xy[{i}]", "repeats the previous point",
                                  self.reference_xy[i])


@dataclass(frozen=True)
class _ScenarioFile:
    """The top level of a scenario file as written (paths still relative)."""

    robot: str
    start: Pose2D
    route: Route
    world: WorldConfig
    name: str = ""
    description: str = ""
    run: RunSettings = RunSettings()


@dataclass(frozen=True, eq=False)
class Scenario:
    """A loaded scenario (see the module docstring). Paths are absolute and exist."""

    name: str
    description: str
    source_path: Path
    world: WorldConfig
    robot_path: Path
    start: Pose2D
    reference_xy: tuple[tuple[float, float], ...]
    goal_xy: tuple[float, float]
    goal_tolerance_m: float
    run: RunSettings
    lidar_pattern_path: Path | None = None  # set when run.lidar_pattern names a file

    @property
    def reference_path_xy(self) -> np.ndarray:
        """The reference polyline, shape (N, 2), world frame (m)."""
        arr = np.asarray(self.reference_xy, dtype=float)
        arr.setflags(write=False)
        return arr

    @property
    def obstacle_count(self) -> int:
        """Number of objects besides the ground (road curbs and sidewalks included)."""
        return len(self.world.object_specs())


_PATH_KEYS = ("robot",)


def _resolve_path(value: Any, base_dir: Path, only_toml: bool = False) -> Any:
    """A file-relative path made absolute; in a family, each string of a ``{choice = [...]}``
    of paths too (preset names, which do not end in .toml, are kept when ``only_toml``)."""
    if isinstance(value, str):
        if only_toml and not value.endswith(".toml"):
            return value
        return str((base_dir / value).resolve())
    if isinstance(value, dict) and list(value) == ["choice"] and isinstance(value["choice"], list):
        return {"choice": [_resolve_path(v, base_dir, only_toml) for v in value["choice"]]}
    return value


def _resolve_relative(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """Make the file-relative paths of a raw scenario mapping absolute (copying what changes)."""
    data = dict(data)
    for key in _PATH_KEYS:
        if key in data:
            data[key] = _resolve_path(data[key], base_dir)
    run = data.get("run")
    if isinstance(run, dict) and "lidar_pattern" in run:
        data["run"] = {**run, "lidar_pattern": _resolve_path(run["lidar_pattern"], base_dir,
                                                             only_toml=True)}
    world = data.get("world")
    if isinstance(world, dict) and isinstance(world.get("custom_obstacles"), list):
        items = []
        for item in world["custom_obstacles"]:
            if isinstance(item, dict) and "mesh_file" in item:
                item = {**item, "mesh_file": _resolve_path(item["mesh_file"], base_dir)}
            items.append(item)
        data["world"] = world = {**world, "custom_obstacles": items}
    terrain = world.get("terrain") if isinstance(world, dict) else None
    if isinstance(terrain, dict) and "heightmap" in terrain:
        data["world"] = {**world, "terrain": {
            **terrain, "heightmap": _resolve_path(terrain["heightmap"], base_dir)}}
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _load_raw(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    data = load_toml(path)
    data = _resolve_relative(data, path.parent)
    if "extends" not in data:
        return data
    ext = data.pop("extends")
    if not isinstance(ext, str):
        raise ConfigError(str(path), "extends", "must be a string (a scenario file path)", ext)
    base_path = (path.parent / ext).resolve()
    if base_path in chain or base_path == path.resolve():
        raise ConfigError(str(path), "extends", "circular extends chain", ext)
    if not base_path.is_file():
        raise ConfigError(str(path), "extends", "base scenario file not found", ext)
    chain = (*chain, path.resolve())
    from testbed.world.families import FamilyError

    # errors in the base name the base file; a family base: its distributions are checked here,
    # its samples are validated whole
    with contextlib.suppress(FamilyError):
        _load_scenario(base_path, chain)
    base = _load_raw(base_path, chain)
    base.pop("name", None)
    base.pop("description", None)
    return _drop_replaced_forms(_merge(base, data), data)


#: Tables with two exclusive forms: a file giving keys of one form only replaces the base's other.
_EXCLUSIVE_FORMS: tuple[tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]], ...] = (
    (("route",), ("reference_xy",), ("lane",)),
    (("world", "road"), ("x_start_m", "x_end_m", "center_y_m"), ("centerline_xy",
                                                                 "corner_radius_m")),
)


def _drop_replaced_forms(merged: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    for path, form_a, form_b in _EXCLUSIVE_FORMS:
        table, own = merged, over
        for key in path:
            table = table.get(key) if isinstance(table, dict) else None
            own = own.get(key) if isinstance(own, dict) else None
        if not (isinstance(table, dict) and isinstance(own, dict)):
            continue
        for mine, other in ((form_a, form_b), (form_b, form_a)):
            if any(k in own for k in mine) and not any(k in own for k in other):
                for k in other:
                    table.pop(k, None)  # a copy: _merge built every table it merged
    return merged


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file.

    Raises:
        ConfigError: one line naming the file, the dotted field and the value, for: unparsable
            TOML, unknown keys, wrong types, NaN / out-of-range values (negative heights...),
            objects outside the world bounds, a missing robot, mesh or lidar-pattern file, an
            unreadable or non-watertight mesh, a start pose or route outside the world.
    """
    return _load_scenario(Path(path), ())


def _load_scenario(path: Path, chain: tuple[Path, ...]) -> Scenario:
    data = _load_raw(path, chain)
    from testbed.world.families import refuse_family

    refuse_family(data, str(path))  # a family is sampled, never loaded as one scenario
    return _build_scenario(data, path)


def _lane_reference(lane: int, road: RoadConfig | None, source: str
                    ) -> tuple[tuple[float, float], ...]:
    """``[route] lane = K``: the reference is lane K's centre line (see
    :meth:`~testbed.world.schema.RoadConfig.lane_centerline_xy`)."""
    if road is None:
        raise ConfigError(source, "route.lane", "needs a road ([world.road])", lane)
    if lane >= road.lane_count:
        raise ConfigError(source, "route.lane",
                          f"must be < world.road.lane_count ({road.lane_count})", lane)
    return tuple((float(x), float(y)) for x, y in road.lane_centerline_xy(lane))


def _build_scenario(data: dict[str, Any], path: Path) -> Scenario:
    """Validate a raw scenario mapping (paths already absolute) read from, or sampled from,
    ``path``; errors name ``path``."""
    source = str(path)
    sf = from_mapping(_ScenarioFile, data, source=source)
    robot_path = Path(sf.robot)
    if not robot_path.is_file():
        raise ConfigError(source, "robot", "robot file not found", sf.robot)
    world = sf.world
    resolved = []
    for i, obs in enumerate(world.custom_obstacles):
        try:
            mesh = custom_mesh(obs)
        except ConfigError as exc:
            raise ConfigError(source, f"world.custom_obstacles[{i}].{exc.field}", exc.reason,
                              exc.value) from None
        lo, hi = mesh.bounds
        if not world.contains_box(lo[0], lo[1], hi[0], hi[1]):
            raise ConfigError(source, f"world.custom_obstacles[{i}]",
                              "lies (partly) outside the world bounds",
                              tuple(round(float(v), 6) for v in (lo[0], lo[1], hi[0], hi[1])))
        resolved.append(obs)
    w = world
    checks: list[tuple[str, tuple[float, float]]] = [("start", (sf.start.x_m, sf.start.y_m)),
                                                     ("route.goal_xy", sf.route.goal_xy)]
    reference = sf.route.reference_xy
    if sf.route.lane is None:
        checks += [(f"route.reference_xy[{i}]", p) for i, p in enumerate(reference)]
    else:
        reference = _lane_reference(sf.route.lane, world.road, source)
        checks += [("route.lane", p) for p in reference]
    for field, (x, y) in checks:
        if not bool(w.contains_xy(x, y)):
            raise ConfigError(source, field, "lies outside the world bounds", (x, y))
    pattern_path = None
    if sf.run.lidar_pattern.endswith(".toml"):
        pattern_path = Path(sf.run.lidar_pattern)
        if not pattern_path.is_file():
            raise ConfigError(source, "run.lidar_pattern", "lidar pattern file not found",
                              sf.run.lidar_pattern)
    from testbed.sensors.pattern import load_pattern  # numpy only; validates preset or file

    try:
        load_pattern(sf.run.lidar_pattern)
    except ConfigError as exc:
        if exc.source:  # an error inside the pattern file names that file
            raise
        raise ConfigError(source, "run.lidar_pattern", exc.reason, exc.value) from None
    return Scenario(
        name=sf.name or path.stem,
        description=sf.description,
        source_path=path.resolve(),
        world=dataclasses.replace(world, custom_obstacles=tuple(resolved)),
        robot_path=robot_path,
        start=sf.start,
        reference_xy=reference,
        goal_xy=sf.route.goal_xy,
        goal_tolerance_m=sf.route.goal_tolerance_m,
        run=sf.run,
        lidar_pattern_path=pattern_path,
    )


#: The directory of the shipped scenario files (``worlds/`` next to the package).
WORLDS_DIR = Path(__file__).resolve().parents[2] / "worlds"


def list_scenarios(directory: str | Path = WORLDS_DIR) -> list[Path]:
    """The scenario files (``*.toml``) of a directory, sorted by name."""
    return sorted(Path(directory).glob("*.toml"))
