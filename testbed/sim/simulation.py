"""The simulation object: one Bullet client, the world's static objects and the car.

Every :class:`Simulation` owns its own ``BulletClient`` (never pybullet's module-level client),
so several simulations in one process are independent. Headless (``DIRECT``) by default.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from testbed.errors import ConfigError, SimulationError
from testbed.robot.config import RobotConfig
from testbed.robot.urdf import car_urdf
from testbed.sim.car import Car
from testbed.sim.impacts import ImpactDetector
from testbed.sim.physics import PhysicsConfig
from testbed.sim.static_objects import StaticObjectLike, load_static_objects

#: Half-size of the flat ground used when no scenario is given (m).
FLAT_GROUND_HALF_SIZE_M = 100.0


@contextlib.contextmanager
def _fd_to_devnull(fd: int):
    """The process's file descriptor ``fd`` (1 or 2) pointed at /dev/null for the block, then
    restored. pybullet's C code prints on the descriptors themselves (``printf``), past
    ``sys.stdout``/``sys.stderr``: Python's buffer is flushed first (nothing of ours is lost),
    and the C library's before restoring (a pipe's ``printf`` output waits in it). Whatever
    another thread of this process writes to ``fd`` meanwhile (a few ms) is dropped too."""
    stream = sys.stdout if fd == 1 else sys.stderr
    with contextlib.suppress(Exception):
        if stream is not None:
            stream.flush()
    try:
        saved = os.dup(fd)
    except OSError:  # the descriptor is closed: nothing to silence
        saved = None
    if saved is None:
        yield
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, fd)
        finally:
            os.close(devnull)
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, fd)
        os.close(saved)


def _flush_c_stdio() -> None:
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


def import_pybullet() -> Any:
    """``import pybullet``, without the ``pybullet build time: ...`` line it prints on stderr
    the first time."""
    if "pybullet" in sys.modules:
        import pybullet

        return pybullet
    with _fd_to_devnull(2):
        import pybullet
    return pybullet


def connect(gui: bool = False) -> Any:
    """A new ``BulletClient`` (``DIRECT``, or ``GUI``), without the ``argv[0]=`` line (and, with
    the GUI, the OpenGL report) pybullet prints on stdout for every connection: stdout stays for
    a command's result (``testbed run --json``). Errors are raised as usual."""
    p = import_pybullet()
    from pybullet_utils import bullet_client

    with _fd_to_devnull(1):
        return bullet_client.BulletClient(connection_mode=p.GUI if gui else p.DIRECT)


def _pose_on_terrain(world: Any, robot: RobotConfig, x: float, y: float, yaw: float,
                     up: float) -> tuple[list[float], list[float]]:
    """Base position and orientation of a car whose rear axle is at (x, y) with ``yaw``, tilted
    onto the plane fitted to the terrain under its four wheels (on a slope a level car would
    start with its front wheels in the ground), its axle ``up`` above that plane."""
    from scipy.spatial.transform import Rotation

    from testbed.world import terrain_height_m

    c, s = math.cos(yaw), math.sin(yaw)
    half = robot.track_m / 2
    fwd = np.array([0.0, 0.0, robot.wheelbase_m, robot.wheelbase_m])
    lat = np.array([half, -half, half, -half])
    px = x + fwd * c - lat * s
    py = y + fwd * s + lat * c
    pz = np.asarray(terrain_height_m(world, px, py), dtype=float)
    a, b, z0 = np.linalg.lstsq(np.column_stack([px - x, py - y, np.ones(4)]), pz, rcond=None)[0]
    n = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    heading = np.array([c, s, a * c + b * s])  # the yaw direction along the plane
    heading /= np.linalg.norm(heading)
    rot = np.column_stack([heading, np.cross(n, heading), n])
    pos = np.array([x, y, z0]) + n * up
    return pos.tolist(), Rotation.from_matrix(rot).as_quat().tolist()


class _FlatGround:
    """The ground used without a scenario: a 200 m x 200 m slab whose top face is z = 0."""

    name = "ground"
    kind = "ground"
    traversable = True
    height_m = 0.0

    def __init__(self) -> None:
        h = FLAT_GROUND_HALF_SIZE_M
        self.mesh = trimesh.creation.box(extents=(2 * h, 2 * h, 0.1))
        self.mesh.apply_translation((0.0, 0.0, -0.05))


class Simulation:
    """A PyBullet world with the scenario's static objects and one car.

    Args:
        scenario: a :class:`testbed.world.Scenario`, or None for flat ground (the start pose
            is then the origin unless ``start`` is given).
        robot: the car's parameters. If it was loaded from a file, the committed URDF next to
            it is loaded (and must equal the one generated from the config); otherwise a URDF
            is generated into a temporary file.
        physics: engine settings (default :class:`PhysicsConfig`).
        gui: open the PyBullet GUI instead of running headless.
        start: (x_m, y_m, yaw_rad) of the rear-axle centre, overriding the scenario's start.
        extra_objects: more static objects (same interface as ``StaticObject``), e.g. test rigs.

    Attributes: ``client``, ``dt_s``, ``time_s``, ``car``, ``static_objects``
    (``{body_id: StaticObject}``), ``scenario``, ``robot``, ``physics``.

    Raises:
        ConfigError: stale URDF, duplicate object names.
    """

    def __init__(
        self,
        scenario: Any | None,
        robot: RobotConfig,
        physics: PhysicsConfig | None = None,
        *,
        gui: bool = False,
        start: tuple[float, float, float] | None = None,
        extra_objects: Iterable[StaticObjectLike] = (),
    ) -> None:
        p = import_pybullet()

        self.scenario = scenario
        self.robot = robot
        self.physics = physics or PhysicsConfig()
        self.dt_s = self.physics.timestep_s
        self._steps = 0
        self.client = connect(gui)
        self._closed = False
        try:
            self._setup(p, scenario, start, list(extra_objects), gui)
        except BaseException:
            self.close()
            raise

    def _setup(self, p, scenario, start, extra, gui) -> None:
        c, ph = self.client, self.physics
        c.setGravity(0.0, 0.0, -ph.gravity_mps2)
        c.setPhysicsEngineParameter(
            fixedTimeStep=ph.timestep_s, numSubSteps=0, numSolverIterations=ph.solver_iterations,
            contactSlop=ph.contact_slop_m, deterministicOverlappingPairs=1,
        )
        if scenario is None:
            objects: list[StaticObjectLike] = [_FlatGround()]
            pose = (0.0, 0.0, 0.0)
        else:
            from testbed.world import build_static_objects

            objects = list(build_static_objects(scenario.world))
            s = scenario.start
            pose = (s.x_m, s.y_m, s.yaw_rad)
        if start is not None:
            pose = tuple(float(v) for v in start)
        self.static_objects = load_static_objects(
            c, [*objects, *extra], friction=ph.static_friction, visual=gui
        )
        self._names = {b: o.name for b, o in self.static_objects.items()}
        self._static_poses = {
            b: c.getBasePositionAndOrientation(b) for b in self.static_objects
        }
        body = self._load_car(pose)
        # BulletClient builds a functools.partial on every attribute access (~1 us); bind the
        # per-step calls once.
        self._step_fn = c.stepSimulation
        self._pose_fn = c.getBasePositionAndOrientation
        self.car = Car(c, body, self.robot, self._names, lambda: self.time_s)
        self.terrain_contacts = self._attach_terrain(ph)
        self.car.ground_body_ids = frozenset(
            b for b, o in self.static_objects.items() if o.kind == "ground"
        )

    def _attach_terrain(self, ph: PhysicsConfig) -> Any:
        """The wheels' proxies on a terrain ground (:mod:`testbed.sim.terrain_contact`), or
        None. The proxies are the ground's bodies (its name, kind and object) from here on."""
        grounds = [(b, o) for b, o in self.static_objects.items()
                   if getattr(o, "terrain", None) is not None]
        if not grounds:
            return None
        from testbed.sim.terrain_contact import TerrainContacts

        (ground_body, ground), = grounds
        tc = TerrainContacts(self.client, ground.terrain, ground_body, self.car.body_id,
                             self.car.wheel_links, self.robot.wheel_radius_m,
                             ph.static_friction)
        for b in tc.body_ids:
            self.static_objects[b] = ground
            self._names[b] = ground.name
        self.car.terrain_body_ids = tc.body_ids  # its kinematics rule for terrain features
        tc.update()
        return tc

    def _urdf_file(self) -> tuple[str, bool]:
        text = car_urdf(self.robot)
        path = self.robot.urdf_path
        if path is not None:
            if not path.exists():
                raise ConfigError(str(path), "", "URDF missing; generate it with testbed urdf "
                                  f"{self.robot.source_path}")
            if path.read_text(encoding="utf-8") != text:
                raise ConfigError(
                    str(path), "", "URDF differs from the robot TOML; regenerate it with "
                    f"testbed urdf {self.robot.source_path}",
                )
            return str(path), False
        fd, name = tempfile.mkstemp(suffix=".urdf", prefix="testbed_car_")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        return name, True

    def _load_car(self, pose: tuple[float, float, float]) -> int:
        c, r = self.client, self.robot
        x, y, yaw = pose
        ground = 0.0
        if self.scenario is not None:
            from testbed.world import terrain_height_m

            ground = float(np.max(terrain_height_m(self.scenario.world, np.array([x]),
                                                   np.array([y]))))
        # Start in static equilibrium: the tyres already compressed by their share of the load.
        up = r.wheel_radius_m - r.static_wheel_load_n / r.tyre_stiffness_n_per_m
        pos = [x, y, ground + up]
        orn = c.getQuaternionFromEuler([0.0, 0.0, yaw])
        if self.scenario is not None and self.scenario.world.terrain is not None:
            pos, orn = _pose_on_terrain(self.scenario.world, r, x, y, yaw, up)
        path, temporary = self._urdf_file()
        try:
            body = c.loadURDF(
                path, basePosition=pos, baseOrientation=orn,
                flags=c.URDF_USE_INERTIA_FROM_FILE,
            )
        finally:
            if temporary:
                Path(path).unlink(missing_ok=True)
        return body

    # --- stepping ---------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time (s) = steps taken * dt_s (no accumulated rounding)."""
        return self._steps * self.dt_s

    @property
    def steps(self) -> int:
        return self._steps

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps. Raises SimulationError if the car's state goes NaN/inf."""
        step_fn, pose_fn, body = self._step_fn, self._pose_fn, self.car.body_id
        before = self.terrain_contacts.update if self.terrain_contacts is not None else None
        for _ in range(n):
            if before is not None:
                before()  # the tyres' terrain contacts, from this step's poses
            step_fn()
            self._steps += 1
            pos, orn = pose_fn(body)
            # NaN and inf propagate through the sum (inf - inf is NaN too).
            if not math.isfinite(sum(pos) + sum(orn)):
                raise SimulationError(
                    f"non-finite car state at t = {self.time_s:.4f} s: pos={pos}, orn={orn}"
                )

    def check_finite(self) -> None:
        """Raise SimulationError if any joint or base quantity of the car is NaN or inf."""
        c, body = self.client, self.car.body_id
        pos, orn = c.getBasePositionAndOrientation(body)
        lin, ang = c.getBaseVelocity(body)
        vals = [*pos, *orn, *lin, *ang]
        for js in c.getJointStates(body, list(range(c.getNumJoints(body)))):
            vals.extend(js[:2])
        if not all(math.isfinite(v) for v in vals):
            raise SimulationError(f"non-finite car state at t = {self.time_s:.4f} s")

    def steps_per_period(self, period_s: float) -> int:
        """Number of physics steps in ``period_s``. Raises ConfigError unless it is a positive
        integer multiple of ``dt_s`` (relative tolerance 1e-9)."""
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError("", "period_s", "must be a positive number", period_s)
        n = round(period_s / self.dt_s)
        if n < 1 or abs(n * self.dt_s - period_s) > 1e-9 * period_s:
            raise ConfigError(
                "", "period_s", f"not an integer multiple of the physics step {self.dt_s:g} s",
                period_s,
            )
        return n

    def static_object_drift_m(self) -> float:
        """Largest displacement (m) of any static object since loading (0 for a sane engine)."""
        worst = 0.0
        for b, (pos0, _) in self._static_poses.items():
            pos, _ = self.client.getBasePositionAndOrientation(b)
            worst = max(worst, float(np.linalg.norm(np.subtract(pos, pos0))))
        return worst

    def collision(self) -> str | None:
        """What the car touches that it must not, this step, as one line; None if nothing.

        A collision is a penetrating contact of any non-wheel link (chassis, knuckle, lidar)
        with anything, or of a wheel with a non-traversable object (cone, pole, wall, building,
        custom obstacle). Wheels on the ground, bumps, curbs and sidewalks are not collisions.
        """
        car = self.car
        wheels = car.wheel_links
        for cp in car.contact_points():
            if cp[8] >= 0.0:
                continue
            link, body = cp[3], cp[2]
            obj = self.static_objects.get(body)
            if link in wheels and obj is not None and obj.traversable:
                continue
            link_name = car.link_name(link)
            what = obj.name if obj is not None else f"body:{body}"
            return (f"{link_name} hit {what} at t = {self.time_s:.3f} s "
                    f"(penetration {-cp[8] * 1e3:.1f} mm)")
        return None

    def impact_detector(self, **kwargs: Any) -> ImpactDetector:
        """An :class:`ImpactDetector` for this simulation: the scenario's world (true terrain
        heights) when there is one, plus every loaded static object; ``kwargs`` are passed on."""
        world = self.scenario.world if self.scenario is not None else None
        return ImpactDetector(self.robot, world, objects=self.static_objects.values(),
                              dt_s=self.dt_s, **kwargs)

    def object_name(self, body_id: int) -> str:
        return self._names.get(body_id, f"body:{body_id}")

    # --- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):  # already gone (e.g. GUI window closed)
                self.client.disconnect()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
