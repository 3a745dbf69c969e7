"""The closed loop: lidar -> Lambda-Field mapper -> NMPC -> car in PyBullet, logged to MCAP.

This module is the only place where the simulator, the sensor, the mapper, the planner and the
recorder meet. Per physics step the wheel contacts are measured and handed to the recorder
(:mod:`testbed.loop.recorder`: ``/wheels/contact`` interval peaks, impact detection, the MCAP
log). Every ``lidar_period_s`` the lidar's pose goes to the perception
(:mod:`testbed.loop.perception`: the scan, the Lambda-Field mapper, ``/lidar/points`` and the
map grids); every ``control_period_s`` the NMPC plans on the map of the scan taken
``map_latency_scans`` lidar periods earlier, and its command is held until the next control
step, applied through the car's joints with true Ackermann steering.

By default the recorder and the perception run in a worker process
(:mod:`testbed.loop.worker`), on the second core, while this process steps the physics and
solves the NMPC; with ``worker="inline"`` they run here, and the log is the same.

The run ends with one of these outcomes:

- ``"goal"``: the rear axle is within the scenario's goal tolerance;
- ``"stopped"``: the car rests with a zero speed command for ``stop_patience_s`` short of the goal
  (the planner may not cross what is in front of it);
- ``"collision"``: any part of the car touches a non-traversable object (wall, pole, cone,
  building), the chassis touches anything, or a wheel hits a curb higher than the wheel radius;
- ``"timeout"``: the simulated-time limit is reached;
- ``"interrupted"`` (SIGINT/SIGTERM) or ``"error"`` (an exception inside the loop; re-raised
  after the log is finished).

Whatever happens, the MCAP file is finished (summary + index) with the run's result as the
``result`` metadata record.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from testbed import __version__
from testbed.config import to_mapping
from testbed.control.corridor import CorridorNMPC
from testbed.control.nmpc import NMPCConfig, RiskNMPC
from testbed.logs.writer import BASE_FRAME, LIDAR_FRAME, WORLD_FRAME, SceneMesh
from testbed.loop.config import RunOptions
from testbed.loop.perception import InlinePerception, MapLatency, PerceptionSpec, make_sensor
from testbed.loop.recorder import ContactSpec, InlineRecorder, ObjectInfo
from testbed.loop.worker import LoopWorker
from testbed.mapping import MapperConfig
from testbed.robot.config import load_robot
from testbed.robot.urdf import BASE_LINK
from testbed.sensors import PyBulletRayBackend
from testbed.sim.simulation import Simulation
from testbed.timing import step_stats
from testbed.world import build_static_objects, load_scenario

#: Radius of the start-area prior (m): the VLP-16's blind disk at 1 m height is 3.7 m.
START_CLEAR_RADIUS_M = 4.0


class _InterruptedError(Exception):
    """Raised from the SIGTERM handler so that the loop unwinds through ``finally``."""


@dataclass
class RunResult:
    """What ``testbed run --json`` prints (see :meth:`to_json`)."""

    outcome: str
    reached_goal: bool
    sim_time_s: float
    wall_time_s: float
    max_predicted_risk_j: float
    max_wheel_energy_j: float
    impacts: list[dict[str, Any]]
    log_path: str
    risk_threshold_j: float
    seed: int
    scenario: str
    obstacle_speeds_mps: dict[str, float] = field(default_factory=dict)
    collision: str | None = None
    error: str | None = None
    fallbacks: dict[str, int] = field(default_factory=dict)
    breakdown_s: dict[str, float] = field(default_factory=dict)
    stop_reason: str | None = None  # why "stopped": the planner stopped, or the car stalled
    setup_s: float = 0.0  # wall time before the first physics step (world, solver build, ...)
    # wall time of the worker process per part (recorder, lidar, mapping, logging), beside the
    # loop; breakdown_s has what the loop itself spends (with a worker: handing work over and
    # waiting for maps under "perception"). Empty without a worker.
    worker_busy_s: dict[str, float] = field(default_factory=dict)
    # how the NMPC evaluated its NLP: native functions (which library) or expression graphs
    nmpc_functions: str = ""
    # wall time of the NMPC's control steps in this run [ms]: p50, p99, max, mean, n (the
    # per-step values are in /control)
    nmpc_step_ms: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class _Timers:
    totals: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + (now - since)
        return now


class ClosedLoop:
    """One closed-loop run; build it, then call :meth:`run` once.

    Args:
        options: the resolved run options (flags + scenario defaults).
        progress: optional callback ``progress(sim_time_s, duration_s, status_text)`` called a few
            times per simulated second (the CLI draws a progress bar with it).
        on_note: optional callback for one-line notes during the set-up (a native NMPC build
            that is about to take ~10 s).
    """

    def __init__(
        self,
        options: RunOptions,
        progress: Callable[[float, float, str], None] | None = None,
        on_note: Callable[[str], None] | None = None,
    ) -> None:
        self.options = options
        self.progress = progress
        self.on_note = on_note
        self.start_clear_radius_m = START_CLEAR_RADIUS_M
        self.scenario = load_scenario(options.scenario_path)
        self.robot = load_robot(self.scenario.robot_path)
        run_defaults = self.scenario.run
        self.threshold_j = (
            options.risk_threshold_j
            if options.risk_threshold_j is not None
            else run_defaults.risk_threshold_j
        )
        self.seed = options.seed if options.seed is not None else run_defaults.seed
        self.duration_s = (
            options.duration_s if options.duration_s is not None else run_defaults.duration_s
        )

    # -- set-up -------------------------------------------------------------------------------
    def _metadata(self) -> dict[str, Any]:
        sc = self.scenario
        return {
            "scenario": sc.name,
            "scenario_path": str(sc.source_path),
            "risk_threshold_j": self.threshold_j,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "testbed_version": __version__,
            "reference_path_xy": np.asarray(sc.reference_path_xy).tolist(),
            "goal_xy": list(sc.goal_xy),
            "options": to_mapping(self.options),
            "robot": to_mapping(self.robot),
            "world": to_mapping(sc.world),
        }

    def run(self) -> RunResult:
        """Run to an outcome; the log is finished whatever happens (see module docstring)."""
        opts = self.options
        rates = opts.rates
        wall_start = time.perf_counter()
        timers = _Timers()
        rng = np.random.default_rng(self.seed)  # the run's only generator: the lidar's noise
        static_objects = build_static_objects(self.scenario.world)

        # the worker process starts first: it imports and builds its part meanwhile
        worker = LoopWorker(opts.out_path) if opts.worker == "process" else None
        recorder = worker if worker is not None else InlineRecorder(opts.out_path)
        sim = None
        perception: Any = None
        state = _RunState()
        # SIGINT/SIGTERM only set a flag, checked between physics steps: raising from the
        # handler could land inside a C extension (CasADi, PyBullet) and corrupt its state.
        stop_signal: list[str] = []
        previous_handlers: dict[int, Any] = {}

        def _on_signal(signum: int, frame: Any) -> None:
            stop_signal.append(signal.Signals(signum).name)

        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                previous_handlers[sig] = signal.signal(sig, _on_signal)
            except ValueError:  # not in the main thread: signals stay the caller's business
                break
        try:
            recorder.add_metadata("run", self._metadata())
            sim = Simulation(self.scenario, self.robot, gui=opts.gui)
            car = sim.car
            dt = sim.dt_s
            run_cfg = self.scenario.run
            steps_control = sim.steps_per_period(run_cfg.control_period_s)
            steps_lidar = sim.steps_per_period(run_cfg.lidar_period_s)
            steps_state = sim.steps_per_period(rates.state_log_period_s)
            steps_wheels = sim.steps_per_period(rates.wheel_log_period_s)
            steps_grid = sim.steps_per_period(rates.grid_log_period_s)
            max_steps = math.ceil(self.duration_s / dt - 1e-9)

            start = self.scenario.start
            mapper_config = MapperConfig.for_robot(self.robot)
            # The lidar never sees the disk around itself (VLP-16 at 1 m: 3.7 m radius), and the
            # planner refuses unknown cells: state the prior that the car was placed on free flat
            # ground at the height its own pose gives (observed cells are never overwritten).
            vs0 = car.state()
            lidar_xy = car.lidar_pose()[0][:2]
            perception_spec = PerceptionSpec(
                world=self.scenario.world, cast_rays=opts.lidar_backend == "embree",
                lidar_pattern=str(self.scenario.lidar_pattern_path or run_cfg.lidar_pattern),
                range_noise_std_m=run_cfg.range_noise_std_m, dropout_prob=run_cfg.dropout_prob,
                rng=rng, mapper=mapper_config, map_center_xy=(start.x_m, start.y_m),
                prior_center_xy=(float(lidar_xy[0]), float(lidar_xy[1])),
                prior_radius_m=self.start_clear_radius_m,
                prior_elevation_m=vs0.z_m - self.robot.wheel_radius_m,
                dt_s=dt, steps_per_grid_log=steps_grid, log_point_clouds=opts.log_point_clouds,
            )
            latency = MapLatency(opts.map_latency_scans, steps_lidar)
            if worker is not None:
                worker.start_perception(perception_spec, latency,
                                        scans_per_control=-(-steps_control // steps_lidar))
                perception = worker
            else:
                perception = InlinePerception(perception_spec, recorder, latency)
            # PyBullet rays need the physics client: that scan is cast here, mapped there
            sensor = None
            if not perception_spec.cast_rays:
                sensor = make_sensor(perception_spec, PyBulletRayBackend(
                    sim.client, ignore_body_ids=[car.body_id]), rng)
            nmpc_config = NMPCConfig(time_budget_ms=opts.nmpc_time_budget_ms)
            planner = (
                CorridorNMPC(nmpc_config, self.robot, native=opts.nmpc_native,
                             on_native_build=self.on_note)
                if opts.controller == "corridor"
                else RiskNMPC(nmpc_config, self.robot)
            )
            # the solver is built once per run, before the clock of the loop starts
            if isinstance(planner, CorridorNMPC):
                planner.ensure_built()
                state.nmpc_functions = planner.native_note
            else:
                planner.ensure_built(mapper_config.resolution_m)
            recorder.start_contacts(ContactSpec(
                robot=self.robot, world=self.scenario.world,
                objects=tuple(ObjectInfo(o.name, o.kind, float(o.height_m), bool(o.traversable))
                              for o in sim.static_objects.values()),
                decoder=car.contact_decoder(), dt_s=dt, steps_per_wheel_log=steps_wheels,
            ))
            reference = np.asarray(self.scenario.reference_path_xy, dtype=float)
            goal = np.asarray(self.scenario.goal_xy, dtype=float)

            recorder.log_scene(
                0.0,
                [SceneMesh(o.name, o.kind, o.mesh.vertices, o.mesh.faces) for o in static_objects],
            )
            lidar_offset = None
            last_speed_cmd = 0.0
            raw_contacts, record_contacts = car.raw_contacts, recorder.contacts  # per step
            if worker is not None:
                worker.wait_perception()  # built meanwhile; setup, not the first step's time
            state.setup_s = time.perf_counter() - wall_start
            for step in range(max_steps + 1):
                if stop_signal:
                    raise _InterruptedError(stop_signal[0])
                t = step * dt
                if step % steps_lidar == 0:
                    t0 = time.perf_counter()
                    pos, quat = car.lidar_pose()
                    cloud = None
                    if sensor is not None:
                        scan = sensor.scan(pos, quat, t)
                        cloud = (scan.points_world, scan.origin)
                        t0 = timers.add("lidar", t0)
                    vs = car.state()
                    perception.submit(step, pos, quat, (vs.x_m, vs.y_m), cloud)
                    timers.add("perception", t0)
                if step % steps_control == 0:
                    t0 = time.perf_counter()
                    vs = car.state()
                    snapshot, forbidden = perception.map_for(step)
                    t0 = timers.add("perception", t0)
                    result = planner.step(
                        (vs.x_m, vs.y_m, vs.yaw_rad), snapshot, reference, self.threshold_j,
                        forbidden=forbidden,
                    )
                    t0 = timers.add("nmpc", t0)
                    car.command(result.speed_mps, result.steer_rad)
                    last_speed_cmd = result.speed_mps
                    state.record_control(result)
                    recorder.log_json("/control", t, {
                        "time_s": t,
                        "speed_cmd_mps": result.speed_mps,
                        "steer_cmd_rad": result.steer_rad,
                        "solve_ms": result.solve_ms,
                        "solver_ms": result.solver_ms,  # inside the NLP solver
                        "iterations": result.iterations,
                        "guess": result.guess,  # the initial guess of the executed plan
                        "attempts": "; ".join(result.candidates),  # each solve and its verdict
                        "status": result.status,
                        "fallback": result.fallback,
                        "predicted_risk_j": result.exact_risk_j,
                        "risk_threshold_j": self.threshold_j,
                    })
                    recorder.log_plan(t, result.plan_xy_yaw)
                    timers.add("logging", t0)
                if step % steps_state == 0:
                    t0 = time.perf_counter()
                    vs = car.state()
                    recorder.log_json("/vehicle/state", t, {
                        "time_s": t, "x_m": vs.x_m, "y_m": vs.y_m, "z_m": vs.z_m,
                        "yaw_rad": vs.yaw_rad, "roll_rad": vs.roll_rad, "pitch_rad": vs.pitch_rad,
                        "speed_mps": vs.speed_mps, "steer_rad": vs.steer_rad,
                    })
                    base_pos, base_quat = car.link_pose(BASE_LINK)
                    recorder.log_transform(t, WORLD_FRAME, BASE_FRAME, base_pos, base_quat)
                    if lidar_offset is None:
                        lidar_offset = _relative_pose(base_pos, base_quat, *car.lidar_pose())
                        recorder.log_transform(t, BASE_FRAME, LIDAR_FRAME, *lidar_offset)
                    recorder.vehicle_speed(abs(vs.speed_mps))
                    timers.add("logging", t0)
                    outcome = self._check_end(vs, goal, t, last_speed_cmd, state)
                    if outcome is not None:
                        state.outcome = outcome
                        break
                if step == max_steps:
                    state.outcome = "timeout"
                    break

                t0 = time.perf_counter()
                sim.step()
                t0 = timers.add("physics", t0)
                # measured here, analysed by the recorder (/wheels/contact peaks, /impacts)
                points, wheel_states = raw_contacts()
                record_contacts(step + 1, points, wheel_states)
                timers.add("contacts", t0)
                collision = sim.collision() if (step + 1) % steps_wheels == 0 else None
                if collision is not None:
                    state.outcome = "collision"
                    state.collision = collision
                    recorder.event(sim.time_s, "collision", collision)
                    break
                if self.progress is not None and step % (steps_control * 5) == 0:
                    self.progress(sim.time_s, self.duration_s,
                                  state.status_text(recorder.impact_count))
            state.sim_time_s = sim.time_s
        except (KeyboardInterrupt, _InterruptedError) as exc:
            state.outcome = "interrupted"
            state.error = f"interrupted ({exc or 'SIGINT'})"
            _safe_event(recorder, state.sim_time_s, "interrupted", state.error)
        except Exception as exc:
            state.outcome = "error"
            state.error = f"{type(exc).__name__}: {exc}"
            _safe_event(recorder, state.sim_time_s, "error", state.error)
            raise
        finally:
            if sim is not None:
                state.sim_time_s = sim.time_s
                sim.close()
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
            measured = recorder.summary()  # waits for the recorder to catch up
            if measured.error is not None and state.error is None:
                state.outcome, state.error = "error", measured.error
            breakdown, worker_busy = dict(timers.totals), {}
            if isinstance(perception, InlinePerception):  # its parts, named as the loop's
                breakdown.pop("perception", None)
                for part, seconds in perception.perception.timings.items():
                    breakdown[part] = breakdown.get(part, 0.0) + seconds
            elif worker is not None:
                worker_busy = {"recorder": measured.busy_s, **measured.perception_timings}
            result = RunResult(
                outcome=state.outcome or "error",
                reached_goal=state.outcome == "goal",
                sim_time_s=state.sim_time_s,
                wall_time_s=time.perf_counter() - wall_start,
                max_predicted_risk_j=state.max_predicted_risk_j,
                max_wheel_energy_j=measured.max_wheel_energy_j,
                impacts=measured.impacts,
                log_path=str(opts.out_path),
                risk_threshold_j=self.threshold_j,
                seed=self.seed,
                scenario=self.scenario.name,
                obstacle_speeds_mps=measured.obstacle_speeds_mps,
                collision=state.collision,
                error=state.error,
                fallbacks=state.fallbacks,
                breakdown_s=breakdown,
                stop_reason=state.stop_reason if state.outcome == "stopped" else None,
                setup_s=state.setup_s,
                worker_busy_s=worker_busy,
                nmpc_functions=state.nmpc_functions,
                nmpc_step_ms=step_stats(state.step_ms) if state.step_ms else {},
            )
            try:
                recorder.add_metadata("result", result.to_json())
            finally:
                recorder.close()
        return result

    def _check_end(
        self, vs: Any, goal: np.ndarray, t: float, speed_cmd: float, state: _RunState
    ) -> str | None:
        if math.hypot(vs.x_m - goal[0], vs.y_m - goal[1]) <= self.scenario.goal_tolerance_m:
            return "goal"
        at_rest = abs(vs.speed_mps) < 0.02 and speed_cmd < 0.05
        if at_rest and t > 1.0:
            if state.rest_since is None:
                state.rest_since = t
            elif t - state.rest_since >= self.options.stop_patience_s:
                state.stop_reason = "at rest with a zero speed command (the planner stopped)"
                return "stopped"
        else:
            state.rest_since = None
        # Commanded forward but not moving: the car is stalled against something it may cross
        # by the risk threshold but cannot climb (a 12 cm step from the speed 3 J allows).
        # Progress, not the speed estimate, decides: a wheel spinning against a step jitters.
        if speed_cmd >= 0.05 and t > 1.0:
            anchor = state.stall_anchor
            if anchor is None or math.hypot(vs.x_m - anchor[0], vs.y_m - anchor[1]) > 0.05:
                state.stall_anchor = (vs.x_m, vs.y_m, t)
            elif t - anchor[2] >= 2.0 * self.options.stop_patience_s:
                state.stop_reason = (f"stalled: commanded {speed_cmd:.2f} m/s but moved less "
                                     f"than 5 cm in {t - anchor[2]:.1f} s")
                return "stopped"
        else:
            state.stall_anchor = None
        return None


@dataclass
class _RunState:
    outcome: str | None = None
    sim_time_s: float = 0.0
    max_predicted_risk_j: float = 0.0
    fallbacks: dict[str, int] = field(default_factory=dict)
    collision: str | None = None
    error: str | None = None
    rest_since: float | None = None
    stall_anchor: tuple[float, float, float] | None = None  # (x, y, t) where progress last was
    stop_reason: str | None = None
    last_status: str = ""
    setup_s: float = 0.0
    nmpc_functions: str = ""
    step_ms: list[float] = field(default_factory=list)

    def record_control(self, result: Any) -> None:
        self.step_ms.append(float(result.solve_ms))
        if result.exact_risk_j is not None and math.isfinite(result.exact_risk_j):
            self.max_predicted_risk_j = max(self.max_predicted_risk_j, result.exact_risk_j)
        if result.fallback:
            kind = result.fallback.split(":")[0]  # counted by kind; the full reason is logged
            self.fallbacks[kind] = self.fallbacks.get(kind, 0) + 1
        self.last_status = result.status

    def status_text(self, impact_count: int) -> str:
        return f"max risk {self.max_predicted_risk_j:.2f} J  impacts {impact_count}"


def _safe_event(recorder: Any, t: float, kind: str, message: str) -> None:
    # The log must still be finished; the original error matters more than this event.
    with contextlib.suppress(Exception):
        recorder.event(t, kind, message)


def _relative_pose(p0, q0, p1, q1):
    """Pose of frame 1 in frame 0 (positions (3,), quaternions xyzw)."""
    from scipy.spatial.transform import Rotation

    r0 = Rotation.from_quat(q0)
    rel_p = r0.inv().apply(np.asarray(p1) - np.asarray(p0))
    rel_q = (r0.inv() * Rotation.from_quat(q1)).as_quat()
    return tuple(rel_p), tuple(rel_q)
