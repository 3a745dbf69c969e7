"""The loop's perception: lidar scan -> Lambda-Field mapper -> the map the planner gets.

:class:`Perception` does the work of one scan (cast the rays unless a cloud is given, update
the mapper, log the cloud and, once per grid period, the map grids) and returns the map
snapshot. :class:`MapLatency` decides which scan's map the planner may use at a control step:
with ``latency_scans = 1`` (the default of a run) the planner at time t plans on the map of the
scan taken one lidar period before t, as on a robot whose mapper runs beside its planner; that
is what lets the mapper run in the worker process while the planner solves (see
:mod:`testbed.loop.worker`). With 0 it plans on the map of the scan taken at t itself.

No pybullet here: a scan through the PyBullet backend is cast by the loop and passed in.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from testbed.errors import ConfigError
from testbed.mapping import LambdaFieldMapper, MapperConfig, MapSnapshot


@dataclass(frozen=True)
class PerceptionSpec:
    """Everything :class:`Perception` needs, picklable (the worker process builds it).

    Attributes:
        world: the scenario's ``WorldConfig`` (the Embree backend's meshes), used when
            ``cast_rays``.
        cast_rays: True: cast each scan here with the Embree backend; False: the loop passes
            every cloud in (PyBullet backend).
        lidar_pattern: a preset name or pattern TOML path (``load_pattern``).
        range_noise_std_m, dropout_prob: the sensor's noise.
        rng: the generator the sensor draws its noise and dropouts from: the run's only one,
            seeded with the run's seed (the worker process gets a copy in the same state).
        mapper: the mapper's configuration.
        map_center_xy: where the mapper's window starts (m).
        prior_center_xy, prior_radius_m, prior_elevation_m, prior_gradient: the ground prior
            around the start (:meth:`LambdaFieldMapper.seed_flat_ground`): the plane the car
            stands on, ``prior_gradient`` its (dz/dx, dz/dy) from the car's attitude.
        dt_s: physics step (s): scan times are ``step * dt_s``.
        steps_per_grid_log: physics steps per ``/map/lambda`` + ``/map/elevation`` message; the
            grids are logged with the first scan of each such period (the map changes only at
            scans).
        log_points_every: log the cloud of every N-th scan to ``/lidar/points`` (the first
            scan, then every N-th after it; 1: all, 0: none).
    """

    world: Any
    cast_rays: bool
    lidar_pattern: str
    range_noise_std_m: float
    dropout_prob: float
    rng: np.random.Generator
    mapper: MapperConfig
    map_center_xy: tuple[float, float]
    prior_center_xy: tuple[float, float]
    prior_radius_m: float
    prior_elevation_m: float
    dt_s: float
    steps_per_grid_log: int
    log_points_every: int = 1
    prior_gradient: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        n = self.log_points_every
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ConfigError("", "log_points_every", "must be an integer >= 0", n)


def make_sensor(spec: PerceptionSpec, backend: Any, rng: np.random.Generator) -> Any:
    """The run's lidar on ``backend``, with the spec's noise, drawing from ``rng``."""
    from testbed.sensors import LidarSensor, load_pattern

    return LidarSensor(
        load_pattern(spec.lidar_pattern), backend, range_noise_std_m=spec.range_noise_std_m,
        dropout_prob=spec.dropout_prob, rng=rng,
    )


class Perception:
    """One run's sensor (when it casts the rays) and mapper.

    Args:
        spec: see :class:`PerceptionSpec`.
        logger: where clouds and grids go (an :class:`~testbed.logs.writer.McapLogger`).
    """

    def __init__(self, spec: PerceptionSpec, logger: Any) -> None:
        self.spec = spec
        self.logger = logger
        self.sensor = None
        if spec.cast_rays:
            from testbed.sensors import EmbreeRayBackend
            from testbed.world import build_static_objects

            backend = EmbreeRayBackend(build_static_objects(spec.world))
            self.sensor = make_sensor(spec, backend, spec.rng)
        self.mapper = LambdaFieldMapper(spec.mapper, spec.map_center_xy)
        self._warm_up()
        self.mapper.seed_flat_ground(spec.prior_center_xy, spec.prior_radius_m,
                                     elevation_m=spec.prior_elevation_m,
                                     gradient=spec.prior_gradient)
        self._last_grid_period = -1
        self._scans_logged = 0  # scans passed through log_scan (which clouds are logged)
        self._unlogged: tuple[int, np.ndarray, MapSnapshot] | None = None
        self._forbidden: tuple[tuple[float, float], np.ndarray] | None = None
        # wall time per part (s), named as the loop's breakdown
        self.timings: dict[str, float] = {"lidar": 0.0, "mapping": 0.0, "logging": 0.0}

    def _warm_up(self) -> None:
        """One throw-away scan and map update, so that the first real one does not pay for
        loading the compiled kernels and first-touch caches (0.1-0.3 s): a separate sensor
        and mapper, so the run's random draws and map are untouched."""
        spec = self.spec
        cx, cy = spec.prior_center_xy
        pose = ((cx, cy, spec.prior_elevation_m + 1.0), (0.0, 0.0, 0.0, 1.0))
        if self.sensor is not None:
            # a generator of its own: the run's draws stay untouched
            scan = make_sensor(spec, self.sensor.backend, np.random.default_rng(0)).scan(*pose,
                                                                                         0.0)
            points, origin = scan.points_world, scan.origin
        else:
            points = np.array([[cx + 2.0, cy, spec.prior_elevation_m]], np.float32)
            origin = np.asarray(pose[0])
        scratch = LambdaFieldMapper(spec.mapper, spec.map_center_xy)
        scratch.update(points, origin, robot_xy=(cx, cy))
        scratch.snapshot()

    def perceive(
        self, step: int, lidar_position: Any, lidar_quat: Any, robot_xy: tuple[float, float],
        cloud: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> MapSnapshot:
        """The scan at physics step ``step``: its map snapshot (log it with :meth:`log_scan`).

        Args:
            step: physics step of the scan (time ``step * dt_s``).
            lidar_position, lidar_quat: the sensor's world pose (m; x, y, z, w).
            robot_xy: the car's rear-axle position (m), for the mapper's rolling window.
            cloud: (points_world (N, 3), origin (3,)) of a scan cast elsewhere; required
                unless the spec casts the rays.
        """
        spec, timings = self.spec, self.timings
        t = step * spec.dt_s
        t0 = time.perf_counter()
        if cloud is None:
            if self.sensor is None:
                raise ConfigError("", "cloud", "this perception does not cast rays: pass a cloud")
            scan = self.sensor.scan(lidar_position, lidar_quat, t)
            points, origin = scan.points_world, scan.origin
            t1 = time.perf_counter()
            timings["lidar"] += t1 - t0
            t0 = t1
        else:
            points, origin = cloud
        self.mapper.update(points, origin, robot_xy=robot_xy)
        snapshot = self.mapper.snapshot()
        self.forbidden(snapshot)  # for the planner, with the map
        timings["mapping"] += time.perf_counter() - t0
        self._unlogged = (step, points, snapshot)
        return snapshot

    def forbidden(self, snapshot: MapSnapshot) -> np.ndarray:
        """The world's forbidden cells (closed lanes, off the road) in the map's window, (ny,
        nx) bool; computed once per window position (the world is static)."""
        if self._forbidden is None or self._forbidden[0] != snapshot.origin_xy:
            mask = np.asarray(self.spec.world.forbidden_mask(*snapshot.cell_centers()), bool)
            self._forbidden = (snapshot.origin_xy, mask)
        return self._forbidden[1]

    def log_scan(self) -> None:
        """Log the last scan's cloud and, once per grid period, the map grids. Apart from
        :meth:`perceive` so that the worker hands the map over first: the loop waits for the
        map, not for the log (whose chunks are compressed as they fill)."""
        if self._unlogged is None:
            return
        step, points, snapshot = self._unlogged
        self._unlogged = None
        spec, t0 = self.spec, time.perf_counter()
        t = step * spec.dt_s
        every = spec.log_points_every
        if every and self._scans_logged % every == 0:
            self.logger.log_point_cloud(t, points)
        self._scans_logged += 1
        period = step // spec.steps_per_grid_log
        if period != self._last_grid_period:
            self._last_grid_period = period
            origin_xy = tuple(float(v) for v in snapshot.origin_xy)
            res = snapshot.resolution_m
            self.logger.log_grid("/map/lambda", t, origin_xy, res, snapshot.lambda_, "lambda")
            elevation = np.where(snapshot.known, snapshot.elevation_m, np.nan)
            self.logger.log_grid("/map/elevation", t, origin_xy, res, elevation, "elevation")
        self.timings["logging"] += time.perf_counter() - t0


class MapLatency:
    """Which scan's map the planner uses at a control step.

    The planner at physics step ``k`` gets the map of the newest scan taken at or before
    ``k - latency_scans * steps_per_scan``; before any scan is that old (the start), the map of
    the first scan.

    Args:
        latency_scans: how many lidar periods the planner's map lags behind (>= 0).
        steps_per_scan: physics steps per lidar period.
    """

    def __init__(self, latency_scans: int, steps_per_scan: int) -> None:
        if latency_scans < 0:
            raise ConfigError("", "map_latency_scans", "must be >= 0", latency_scans)
        self.latency_scans, self.steps_per_scan = latency_scans, steps_per_scan
        self.lag_steps = latency_scans * steps_per_scan
        self.scans: list[int] = []  # steps of the scans taken so far (increasing)

    def taken(self, step: int) -> None:
        """A scan was taken at physics step ``step``."""
        self.scans.append(step)

    def scan_for(self, step: int) -> int:
        """The step of the scan whose map the planner uses at physics step ``step``."""
        if not self.scans:
            raise ConfigError("", "map_latency_scans", "no scan taken before the control step")
        newest_allowed = step - self.lag_steps
        chosen = self.scans[0]
        for s in self.scans:
            if s > newest_allowed:
                break
            chosen = s
        # scans older than the one chosen are never needed again
        del self.scans[: self.scans.index(chosen)]
        return chosen


class InlinePerception:
    """:class:`Perception` in the loop's process, behind the same calls as the worker's.

    Args:
        spec: see :class:`PerceptionSpec`.
        logger: where clouds and grids go.
        latency: see :class:`MapLatency`.
    """

    def __init__(self, spec: PerceptionSpec, logger: Any, latency: MapLatency) -> None:
        self.perception = Perception(spec, logger)
        self.latency = latency
        self._maps: dict[int, tuple[MapSnapshot, np.ndarray]] = {}

    def submit(self, step: int, lidar_position: Any, lidar_quat: Any,
               robot_xy: tuple[float, float],
               cloud: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Take the scan at ``step`` (see :meth:`Perception.perceive`)."""
        snapshot = self.perception.perceive(step, lidar_position, lidar_quat, robot_xy, cloud)
        self._maps[step] = (snapshot, self.perception.forbidden(snapshot))
        self.perception.log_scan()
        self.latency.taken(step)

    def map_for(self, step: int) -> tuple[MapSnapshot, np.ndarray]:
        """The map the planner uses at physics step ``step`` (see :class:`MapLatency`), and
        the forbidden cells of its window (:meth:`Perception.forbidden`)."""
        chosen = self.latency.scan_for(step)
        for s in [s for s in self._maps if s < chosen]:
            del self._maps[s]
        return self._maps[chosen]
