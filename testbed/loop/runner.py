"""The closed loop: lidar -> Lambda-Field mapper -> controller -> shield -> car in PyBullet,
logged to MCAP.

This module is the only place where the simulator, the sensor, the mapper, the controller, the
shield and the recorder meet. Per physics step the wheel contacts are measured and handed to
the recorder (:mod:`testbed.loop.recorder`: ``/wheels/contact`` interval peaks, impact
detection, the MCAP log). Every ``lidar_period_s`` the lidar's pose goes to the perception
(:mod:`testbed.loop.perception`: the scan, the Lambda-Field mapper, ``/lidar/points`` and the
map grids); every ``control_period_s`` the controller (any :class:`~testbed.control.api.
Controller`) gets an :class:`~testbed.control.api.Observation` with the map of the scan taken
``map_latency_scans`` lidar periods earlier, the shield (:mod:`testbed.control.shield`)
verifies its command with the exact risk model or falls back, and the executed command is held
until the next control step, applied through the car's joints with true Ackermann steering.

:class:`Episode` is one run stepped one control period at a time; :class:`ClosedLoop` drives an
episode with a controller to its outcome (``testbed run``), and :class:`testbed.env.Env` lets a
user's own code drive it.

By default the recorder and the perception run in a worker process
(:mod:`testbed.loop.worker`), on the second core, while this process steps the physics and
runs the controller; with ``worker="inline"`` they run here, and the log is the same.

The run ends with one of these outcomes:

- ``"goal"``: the rear axle is within the scenario's goal tolerance;
- ``"stopped"``: the car rests with a zero speed command for ``stop_patience_s`` short of the
  goal, or is stalled (commanded forward, no progress); ``stop_reason`` says which;
- ``"collision"``: any part of the car touches a non-traversable object (wall, pole, cone,
  building), the chassis touches anything, or a wheel hits a curb higher than the wheel radius;
- ``"timeout"``: the simulated-time limit is reached;
- ``"interrupted"`` (SIGINT/SIGTERM) or ``"error"`` (an exception inside the loop or the
  controller's ``reset``; re-raised after the log is finished). A controller whose ``step``
  raises is not an error: the fault is logged and the shield's fallback drives.

Whatever happens, the MCAP file is finished (summary + index) with the run's result as the
``result`` metadata record.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from testbed import __version__, startup
from testbed.config import to_mapping
from testbed.control.api import Command, Observation, Plan, RunContext
from testbed.control.shield import Shield, ShieldConfig, ShieldDecision
from testbed.errors import TestbedError
from testbed.logs.live import parse_live_address
from testbed.logs.writer import BASE_FRAME, LIDAR_FRAME, WORLD_FRAME, SceneMesh, jsonable
from testbed.loop.config import RunOptions
from testbed.loop.perception import InlinePerception, MapLatency, PerceptionSpec, make_sensor
from testbed.loop.recorder import ContactSpec, InlineRecorder, ObjectInfo
from testbed.loop.result import RunResult, RunTally
from testbed.loop.worker import LoopWorker
from testbed.mapping import MapperConfig
from testbed.robot.config import load_robot
from testbed.robot.urdf import BASE_LINK
from testbed.sensors import PyBulletRayBackend
from testbed.sensors.lidar import quat_to_matrix
from testbed.sim.simulation import Simulation
from testbed.world import build_static_objects, load_scenario

__all__ = ["ClosedLoop", "ControllerError", "Episode", "RunResult", "StepReport"]

#: Radius of the start-area prior (m): the VLP-16's blind disk at 1 m height is 3.7 m.
START_CLEAR_RADIUS_M = 4.0


class ControllerError(TestbedError):
    """The controller failed before the run (its ``reset``): one line, exit 2."""


class _InterruptedError(Exception):
    """Raised from the SIGTERM handler so that the loop unwinds through ``finally``."""


@dataclass
class _Timers:
    totals: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + (now - since)
        return now


@dataclass(frozen=True, eq=False)
class StepReport:
    """One control period as :meth:`Episode.advance` ran it.

    Attributes:
        decision: what the shield executed (:class:`~testbed.control.shield.ShieldDecision`).
        outcome: the run's outcome when it ended in this period, else None.
        impacts: impacts detected in this period (``/impacts`` rows; inline recorder only,
            else empty).
        wheel_energy_j: each wheel's largest tyre energy in this period (inline only).
        wheel_contacts: each wheel's contact at the period's end: normal force, compression,
            energy, what it touches (inline only).
    """

    decision: ShieldDecision
    outcome: str | None
    impacts: list[dict[str, Any]]
    wheel_energy_j: dict[str, float]
    wheel_contacts: dict[str, dict[str, Any]]


class Episode:
    """One run, stepped one control period at a time; build it, :meth:`start`, then
    :meth:`advance` until :attr:`done`, then :meth:`finish` (always, also after an error).

    Args:
        options: the resolved run options (flags + scenario defaults).
        controller_spec: what to record about the controller (a mapping), or None.
        progress: ``progress(sim_time_s, duration_s, status_text)``, a few times per simulated
            second.
    """

    def __init__(self, options: RunOptions, controller_spec: dict[str, Any] | None = None,
                 progress: Callable[[float, float, str], None] | None = None) -> None:
        self.options = options
        self.progress = progress
        self.controller_spec = dict(controller_spec or {})
        self.controller_info: dict[str, Any] = {}
        self.scenario = load_scenario(options.scenario_path)
        self.robot = load_robot(self.scenario.robot_path)
        run_defaults = self.scenario.run
        self.threshold_j = (options.risk_threshold_j if options.risk_threshold_j is not None
                            else run_defaults.risk_threshold_j)
        self.seed = options.seed if options.seed is not None else run_defaults.seed
        self.duration_s = (options.duration_s if options.duration_s is not None
                           else run_defaults.duration_s)
        self.shield = Shield(self.robot, ShieldConfig(enabled=options.shield))
        self.tally = RunTally()
        self.timers = _Timers()
        self.done = False
        self._wall_start = time.perf_counter()
        self._step = 0
        self._sim: Any = None
        self._recorder: Any = None
        self._worker: LoopWorker | None = None
        self._perception: Any = None
        self._last_speed_cmd = 0.0
        self._executed: Plan | None = None
        self._finished: RunResult | None = None

    # -- set-up -------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        sc = self.scenario
        return {
            "scenario": sc.name,
            "scenario_path": str(sc.source_path),
            "risk_threshold_j": self.threshold_j,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "testbed_version": __version__,
            "controller": self.controller_spec,
            "shield": to_mapping(self.shield.config),
            "reference_path_xy": np.asarray(sc.reference_path_xy).tolist(),
            "goal_xy": list(sc.goal_xy),
            "options": to_mapping(self.options),
            "robot": to_mapping(self.robot),
            "world": to_mapping(sc.world),
        }

    def context(self, on_note: Callable[[str], None] | None = None) -> RunContext:
        """What the controller's ``reset`` gets; its generator is the run seed's second
        stream (the sensor noise draws from the first)."""
        run = self.scenario.run
        return RunContext(
            robot=self.robot, scenario=self.scenario, control_period_s=run.control_period_s,
            lidar_period_s=run.lidar_period_s, risk_threshold_j=self.threshold_j,
            seed=self.seed,
            rng=np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(1,))),
            time_budget_ms=self.options.nmpc_time_budget_ms, on_note=on_note)

    def start(self) -> None:
        """Build the world, the car, the sensor, the mapper and the log (before the controller's
        ``reset``; :meth:`first_observation` ends the set-up)."""
        opts = self.options
        rates = opts.rates
        rng = np.random.default_rng(self.seed)  # the sensor's noise: the run's first stream
        static_objects = build_static_objects(self.scenario.world)
        # the worker process starts first: it imports and builds its part meanwhile
        live = None if opts.live is None else parse_live_address(opts.live)
        self._worker = (LoopWorker(opts.out_path, live=live) if opts.worker == "process"
                        else None)
        self._recorder = recorder = (self._worker if self._worker is not None
                                     else InlineRecorder(opts.out_path, live=live))
        recorder.add_metadata("run", self.metadata())
        self._sim = sim = Simulation(self.scenario, self.robot, gui=opts.gui)
        car = sim.car
        dt = sim.dt_s
        run_cfg = self.scenario.run
        self.steps_control = sim.steps_per_period(run_cfg.control_period_s)
        self.steps_lidar = sim.steps_per_period(run_cfg.lidar_period_s)
        self.steps_state = sim.steps_per_period(rates.state_log_period_s)
        self.steps_wheels = sim.steps_per_period(rates.wheel_log_period_s)
        steps_grid = sim.steps_per_period(rates.grid_log_period_s)
        self.max_steps = math.ceil(self.duration_s / dt - 1e-9)
        start = self.scenario.start
        mapper_config = MapperConfig.for_robot(self.robot)
        # The lidar never sees the disk around itself (VLP-16 at 1 m: 3.7 m radius), and the
        # planners refuse unknown cells: state the prior that the car was placed on free ground,
        # the plane its own pose gives (its height and its attitude: on a slope, a flat prior
        # ends in a step at the disk's edge), observed cells never overwritten.
        vs0 = car.state()
        lidar_pos, lidar_quat = car.lidar_pose()
        lidar_xy = lidar_pos[:2]
        up = quat_to_matrix(lidar_quat)[:, 2]  # the body's z axis in the world
        gradient = (float(-up[0] / up[2]), float(-up[1] / up[2]))
        ground_z = vs0.z_m - self.robot.wheel_radius_m / up[2]  # under the rear axle
        spec = PerceptionSpec(
            world=self.scenario.world, cast_rays=opts.lidar_backend == "embree",
            lidar_pattern=str(self.scenario.lidar_pattern_path or run_cfg.lidar_pattern),
            range_noise_std_m=run_cfg.range_noise_std_m, dropout_prob=run_cfg.dropout_prob,
            rng=rng, mapper=mapper_config, map_center_xy=(start.x_m, start.y_m),
            prior_center_xy=(float(lidar_xy[0]), float(lidar_xy[1])),
            prior_radius_m=START_CLEAR_RADIUS_M,
            prior_elevation_m=ground_z + gradient[0] * (float(lidar_xy[0]) - vs0.x_m)
            + gradient[1] * (float(lidar_xy[1]) - vs0.y_m),
            prior_gradient=gradient, dt_s=dt, steps_per_grid_log=steps_grid,
            log_points_every=opts.log_points_every,
        )
        latency = MapLatency(opts.map_latency_scans, self.steps_lidar)
        if self._worker is not None:
            self._worker.start_perception(
                spec, latency, scans_per_control=-(-self.steps_control // self.steps_lidar))
            self._perception = self._worker
        else:
            self._perception = InlinePerception(spec, recorder, latency)
        # PyBullet rays need the physics client: that scan is cast here, mapped there
        self._sensor = None
        if not spec.cast_rays:
            # the rays see the terrain's heightfield, not the tyres' contact proxies under it
            proxies = [] if sim.terrain_contacts is None else sorted(sim.terrain_contacts.body_ids)
            self._sensor = make_sensor(spec, PyBulletRayBackend(
                sim.client, ignore_body_ids=[car.body_id, *proxies]), rng)
        recorder.start_contacts(ContactSpec(
            robot=self.robot, world=self.scenario.world,
            objects=tuple(ObjectInfo(o.name, o.kind, float(o.height_m), bool(o.traversable))
                          for o in sim.static_objects.values()),
            decoder=car.contact_decoder(), dt_s=dt, steps_per_wheel_log=self.steps_wheels,
        ))
        self.reference = np.asarray(self.scenario.reference_path_xy, dtype=float)
        self.goal = np.asarray(self.scenario.goal_xy, dtype=float)
        recorder.log_route(0.0, self.reference)
        self._route_logged: np.ndarray | None = self.reference
        recorder.log_scene(
            0.0,
            [SceneMesh(o.name, o.kind, o.mesh.vertices, o.mesh.faces) for o in static_objects],
        )
        self._lidar_offset = None
        self.shield.reset()
        # a cold numba cache: this process's share of the kernels (the worker builds meanwhile)
        startup.compile_kernels()

    def first_observation(self) -> Observation:
        """End the set-up (waits for the worker's scene) and observe the first control step."""
        if self._worker is not None:
            self._worker.wait_perception()  # built meanwhile; setup, not the first step's time
        self.tally.setup_s = time.perf_counter() - self._wall_start
        return self._observe()

    # -- one control period -------------------------------------------------------------------
    def _scan(self, step: int) -> None:
        t0 = time.perf_counter()
        car = self._sim.car
        pos, quat = car.lidar_pose()
        cloud = None
        if self._sensor is not None:
            scan = self._sensor.scan(pos, quat, step * self._sim.dt_s)
            cloud = (scan.points_world, scan.origin)
            t0 = self.timers.add("lidar", t0)
        vs = car.state()
        self._perception.submit(step, pos, quat, (vs.x_m, vs.y_m), cloud)
        self.timers.add("perception", t0)

    def _observe(self) -> Observation:
        """The observation at the current control step (its scan is submitted first)."""
        step = self._step
        if step % self.steps_lidar == 0:
            self._scan(step)
        t0 = time.perf_counter()
        vs = self._sim.car.state()
        snapshot, forbidden = self._perception.map_for(step)
        self.timers.add("perception", t0)
        return Observation(
            time_s=step * self._sim.dt_s, step=step // self.steps_control,
            pose_xy_yaw=(vs.x_m, vs.y_m, vs.yaw_rad), speed_mps=vs.speed_mps,
            steer_rad=vs.steer_rad, map=snapshot, forbidden=forbidden,
            reference_xy=self.reference, goal_xy=(float(self.goal[0]), float(self.goal[1])),
            goal_tolerance_m=self.scenario.goal_tolerance_m, risk_threshold_j=self.threshold_j,
            robot=self.robot, executed=self._executed)

    def advance(self, observation: Observation, command: Any, fault: str | None = None,
                controller_ms: float = 0.0) -> tuple[Observation | None, StepReport]:
        """Execute ``command`` (what the controller returned for ``observation``; ``fault`` if
        it failed) through the shield, and simulate until the next control step or the end.

        Returns the next observation (None when the run ended) and the period's report."""
        if self.done:
            raise RuntimeError("the episode has ended")
        t0 = time.perf_counter()
        decision = self.shield.decide(observation, command, fault)
        self.timers.add("shield", t0)
        t0 = time.perf_counter()
        car, recorder = self._sim.car, self._recorder
        car.command(decision.speed_mps, decision.steer_rad)
        self._last_speed_cmd = decision.speed_mps
        self._executed = decision.executed
        self.tally.record(decision, controller_ms, self.threshold_j)
        note = command.diagnostics.get("no_route") if isinstance(command, Command) else None
        self.tally.no_route = None if note is None else str(note)
        t = self._step * self._sim.dt_s
        self._log_control(t, command, decision, controller_ms)
        if decision.fault is not None:
            recorder.event(t, "controller fault", decision.fault)
        recorder.log_plan(t, decision.executed.poses_xy_yaw)
        route = command.route_xy if isinstance(command, Command) else None
        if route is not None and route is not self._route_logged and not (
                np.shape(route) == np.shape(self._route_logged)
                and np.array_equal(route, self._route_logged)):
            recorder.log_route(t, np.asarray(route, float))
            self._route_logged = route
        self.timers.add("logging", t0)
        monitor = getattr(recorder, "monitor", None)
        n_impacts = 0 if monitor is None else len(monitor.impacts)
        if monitor is not None:
            monitor.take_period_energy()
        outcome = self._simulate_period()
        impacts = [] if monitor is None else list(monitor.impacts[n_impacts:])
        energy = {} if monitor is None else monitor.take_period_energy()
        contacts = {} if monitor is None else monitor.last_contacts()
        report = StepReport(decision, outcome, impacts, energy, contacts)
        if outcome is not None:
            self.tally.outcome = outcome
            self.done = True
            return None, report
        return self._observe(), report

    def _log_control(self, t: float, command: Any, decision: ShieldDecision,
                     controller_ms: float) -> None:
        proposed = command if isinstance(command, Command) else None
        # diagnostics are untyped: as JSON values (the log refuses what it cannot encode); the
        # log itself writes NaN and inf as null
        diagnostics = {} if proposed is None else jsonable(proposed.diagnostics)
        fallback = (f"{decision.fallback}: {decision.reason}" if decision.fallback is not None
                    else None)
        self._recorder.log_json("/control", t, {
            "time_s": t,
            "speed_cmd_mps": decision.speed_mps,
            "steer_cmd_rad": decision.steer_rad,
            "controller_speed_mps": proposed.speed_mps if proposed else None,
            "controller_steer_rad": proposed.steer_rad if proposed else None,
            "solve_ms": controller_ms,
            "shield_ms": decision.shield_ms,
            "shield": decision.verdict,
            "rejected": decision.reason,
            "fallback": fallback,
            "fault": decision.fault,
            "predicted_risk_j": decision.exact_risk_j,
            "controller_risk_j": proposed.predicted_risk_j if proposed else None,
            "plan_deviation_m": decision.plan_deviation_m,
            "risk_threshold_j": self.threshold_j,
            "diagnostics": diagnostics,
        })

    def _simulate_period(self) -> str | None:
        """Physics steps up to the next control step; the outcome if the run ends."""
        sim, car, recorder, timers = self._sim, self._sim.car, self._recorder, self.timers
        raw_contacts, record_contacts = car.raw_contacts, recorder.contacts  # per step
        dt = sim.dt_s
        first = self._step
        for step in range(first, first + self.steps_control):
            if step != first and step % self.steps_lidar == 0:
                self._scan(step)
            t = step * dt
            if step % self.steps_state == 0:
                t0 = time.perf_counter()
                vs = car.state()
                recorder.log_json("/vehicle/state", t, {
                    "time_s": t, "x_m": vs.x_m, "y_m": vs.y_m, "z_m": vs.z_m,
                    "yaw_rad": vs.yaw_rad, "roll_rad": vs.roll_rad, "pitch_rad": vs.pitch_rad,
                    "speed_mps": vs.speed_mps, "steer_rad": vs.steer_rad,
                })
                base_pos, base_quat = car.link_pose(BASE_LINK)
                recorder.log_transform(t, WORLD_FRAME, BASE_FRAME, base_pos, base_quat)
                if self._lidar_offset is None:
                    self._lidar_offset = _relative_pose(base_pos, base_quat, *car.lidar_pose())
                    recorder.log_transform(t, BASE_FRAME, LIDAR_FRAME, *self._lidar_offset)
                recorder.vehicle_speed(abs(vs.speed_mps))
                timers.add("logging", t0)
                outcome = self._check_end(vs, t)
                if outcome is not None:
                    self._step = step
                    return outcome
            if step == self.max_steps:
                self._step = step
                return "timeout"
            t0 = time.perf_counter()
            sim.step()
            t0 = timers.add("physics", t0)
            # measured here, analysed by the recorder (/wheels/contact peaks, /impacts)
            points, wheel_states = raw_contacts()
            record_contacts(step + 1, points, wheel_states)
            timers.add("contacts", t0)
            collision = sim.collision() if (step + 1) % self.steps_wheels == 0 else None
            if collision is not None:
                self.tally.collision = collision
                recorder.event(sim.time_s, "collision", collision)
                self._step = step + 1
                return "collision"
            if self.progress is not None and step % (self.steps_control * 5) == 0:
                self.progress(sim.time_s, self.duration_s,
                              self.tally.status_text(recorder.impact_count))
        self._step = first + self.steps_control
        return None

    def _check_end(self, vs: Any, t: float) -> str | None:
        tally, goal, speed_cmd = self.tally, self.goal, self._last_speed_cmd
        if math.hypot(vs.x_m - goal[0], vs.y_m - goal[1]) <= self.scenario.goal_tolerance_m:
            return "goal"
        at_rest = abs(vs.speed_mps) < 0.02 and speed_cmd < 0.05
        if at_rest and t > 1.0:
            if tally.rest_since is None:
                tally.rest_since = t
            elif t - tally.rest_since >= self.options.stop_patience_s:
                tally.stop_reason = "at rest with a zero speed command (the planner stopped)"
                if tally.no_route is not None:
                    tally.stop_reason += f"; {tally.no_route}"
                if tally.last_fault is not None:
                    tally.stop_reason += f"; last controller fault: {tally.last_fault}"
                return "stopped"
        else:
            tally.rest_since = None
        # Commanded forward but not moving: the car is stalled against something it may cross
        # by the risk threshold but cannot climb (a 12 cm step from the speed 3 J allows).
        # Progress, not the speed estimate, decides: a wheel spinning against a step jitters.
        if speed_cmd >= 0.05 and t > 1.0:
            anchor = tally.stall_anchor
            if anchor is None or math.hypot(vs.x_m - anchor[0], vs.y_m - anchor[1]) > 0.05:
                tally.stall_anchor = (vs.x_m, vs.y_m, t)
            elif t - anchor[2] >= 2.0 * self.options.stop_patience_s:
                tally.stop_reason = (f"stalled: commanded {speed_cmd:.2f} m/s but moved less "
                                     f"than 5 cm in {t - anchor[2]:.1f} s")
                return "stopped"
        else:
            tally.stall_anchor = None
        return None

    @property
    def time_s(self) -> float:
        """Simulation time now."""
        return self.tally.sim_time_s if self._sim is None else float(self._sim.time_s)

    # -- the end ------------------------------------------------------------------------------
    def fail(self, outcome: str, message: str) -> None:
        """Mark the run as ended by ``outcome`` ("interrupted", "error") with ``message``."""
        self.tally.outcome, self.tally.error = outcome, message
        self.done = True
        t = self.tally.sim_time_s if self._sim is None else self._sim.time_s
        if self._recorder is not None:
            _safe_event(self._recorder, t, outcome, message)

    def finish(self) -> RunResult:
        """Close the simulation and finish the log; the run's result (idempotent)."""
        if self._finished is not None:
            return self._finished
        tally = self.tally
        sim, recorder, perception = self._sim, self._recorder, self._perception
        if sim is not None:
            tally.sim_time_s = sim.time_s
            sim.close()
        if recorder is None:  # failed before the log existed
            recorder = InlineRecorder(self.options.out_path)
            recorder.add_metadata("run", self.metadata())
        measured = recorder.summary()  # waits for the recorder to catch up
        if measured.error is not None and tally.error is None:
            tally.outcome, tally.error = "error", measured.error
        breakdown, worker_busy = dict(self.timers.totals), {}
        if isinstance(perception, InlinePerception):  # its parts, named as the loop's
            breakdown.pop("perception", None)
            for part, seconds in perception.perception.timings.items():
                breakdown[part] = breakdown.get(part, 0.0) + seconds
        elif self._worker is not None:
            worker_busy = {"recorder": measured.busy_s, **measured.perception_timings}
        controller_ms, shield_ms = tally.timing()
        result = RunResult(
            outcome=tally.outcome or "error",
            reached_goal=tally.outcome == "goal",
            sim_time_s=tally.sim_time_s,
            wall_time_s=time.perf_counter() - self._wall_start,
            max_predicted_risk_j=tally.max_predicted_risk_j,
            max_wheel_energy_j=measured.max_wheel_energy_j,
            impacts=measured.impacts,
            log_path=str(self.options.out_path),
            risk_threshold_j=self.threshold_j,
            seed=self.seed,
            scenario=self.scenario.name,
            controller=self.controller_spec,
            controller_info=self.controller_info,
            shield={"enabled": self.shield.config.enabled, **tally.shield_counts},
            obstacle_speeds_mps=measured.obstacle_speeds_mps,
            collision=tally.collision,
            error=tally.error,
            fallbacks=tally.fallbacks,
            breakdown_s=breakdown,
            stop_reason=tally.stop_reason if tally.outcome == "stopped" else None,
            setup_s=tally.setup_s,
            worker_busy_s=worker_busy,
            controller_step_ms=controller_ms,
            shield_ms=shield_ms,
        )
        try:
            recorder.add_metadata("result", result.to_json())
        finally:
            recorder.close()
        self._finished = result
        return result


class ClosedLoop:
    """One closed-loop run of a controller; build it, then call :meth:`run` once.

    Args:
        options: the resolved run options (flags + scenario defaults); ``options.controller``
            and ``options.controller_options`` name the controller
            (:func:`testbed.controllers.build`).
        progress: optional callback ``progress(sim_time_s, duration_s, status_text)`` called a
            few times per simulated second (the CLI draws a progress bar with it).
        on_note: optional callback for one-line notes during the set-up (a native NMPC build
            that is about to take ~10 s).
        controller: a controller object to use instead of building ``options.controller``
            (a test's or a notebook's own); its spec is recorded as ``name``/``target``.

    Raises:
        ConfigError: the controller cannot be found or built (before anything runs).
    """

    def __init__(
        self,
        options: RunOptions,
        progress: Callable[[float, float, str], None] | None = None,
        on_note: Callable[[str], None] | None = None,
        controller: Any = None,
    ) -> None:
        from testbed.controllers import build, spec_of

        if controller is None:
            controller, spec = build(options.controller, options.controller_options)
        else:
            spec = spec_of(controller)
        self.controller = controller
        self.on_note = on_note
        self.episode = Episode(options, to_mapping(spec), progress)
        self.options = options
        self.scenario = self.episode.scenario
        self.robot = self.episode.robot
        self.threshold_j = self.episode.threshold_j
        self.seed = self.episode.seed
        self.duration_s = self.episode.duration_s

    def run(self) -> RunResult:
        """Run to an outcome; the log is finished whatever happens (see module docstring)."""
        episode, controller = self.episode, self.controller
        # SIGINT/SIGTERM only set a flag, checked between control periods: raising from the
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
            episode.start()
            try:
                controller.reset(episode.context(self.on_note))
            except Exception as exc:
                raise ControllerError(
                    f"controller {episode.controller_spec.get('name', '?')}: reset failed: "
                    f"{type(exc).__name__}: {exc}") from exc
            describe = getattr(controller, "describe", None)
            if callable(describe):
                with contextlib.suppress(Exception):
                    episode.controller_info = jsonable(dict(describe()))
            obs: Observation | None = episode.first_observation()
            step_controller = controller.step
            while obs is not None:
                if stop_signal:
                    raise _InterruptedError(stop_signal[0])
                t0 = time.perf_counter()
                fault = None
                command: Any = None
                try:
                    command = step_controller(obs)
                except Exception as exc:  # a fault of the controller's, never the run's end
                    fault = f"step raised {type(exc).__name__}: {exc}"
                    fault += " at " + _where(exc)
                controller_ms = (time.perf_counter() - t0) * 1e3
                episode.timers.add("controller", t0)
                obs, _ = episode.advance(obs, command, fault, controller_ms)
        except (KeyboardInterrupt, _InterruptedError) as exc:
            episode.fail("interrupted", f"interrupted ({exc or 'SIGINT'})")
        except Exception as exc:
            episode.fail("error", f"{type(exc).__name__}: {exc}")
            raise
        finally:
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
            try:
                result = episode.finish()
            finally:
                close = getattr(controller, "close", None)
                if callable(close):
                    with contextlib.suppress(Exception):
                        close()
        return result


def _where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return "?"
    last = frames[-1]
    return f"{last.filename.rsplit('/', 1)[-1]}:{last.lineno}"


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
