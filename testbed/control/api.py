"""The controller API: what any controller in the closed loop sees, returns and promises.

A controller is any object with two methods (:class:`Controller`, a Protocol, so no base class
is needed)::

    class MyController:
        def reset(self, context: RunContext) -> None: ...      # once per run: set-up, builds
        def step(self, observation: Observation) -> Command: ...  # every control period

The closed loop (:mod:`testbed.loop.runner`) calls ``reset`` once before the simulated clock
starts and ``step`` every ``context.control_period_s``; the returned :class:`Command` is held
until the next step. A controller never touches the simulator: it sees the car only through
the :class:`Observation` (the measured state and the map the lidar built).

Every command passes the exact-risk shield (:mod:`testbed.control.shield`) before it reaches
the car, unless the run is bare (``testbed run --no-shield``):

- a command with a :class:`Plan` has the plan's controls rolled out with the paper's kinematic
  model (:mod:`testbed.control.kinematics`) from the observed pose, and that rollout is checked
  with the exact discrete ``E[r]`` (:func:`testbed.risk.path_risk`) against the threshold,
  unknown and forbidden cells;
- a command without a plan is checked as that command held for the shield's whole horizon
  (``ShieldConfig.horizon_steps``, 3 s by default): the controller's later commands are not
  known, so the shield assumes it keeps doing what it does now;
- a rejected command is replaced by the shield's fallback (the last verified plan shifted, its
  longest verified prefix followed by a stop, or stopping now) and ``/control`` says why.

A controller that has no acceptable command returns :meth:`Command.none`: the shield falls back
as for a rejected command. A controller that raises, or returns something that is not a
finite :class:`Command`, is a *fault*: logged, and the shield's fallback drives.

Units are SI; poses are the rear-axle centre ``(x_m, y_m, yaw_rad)`` in the world frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from testbed.mapping.snapshot import MapSnapshot


def _frozen_array(value: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(value, dtype=float, copy=True)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {n}" for n in shape_tail) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """A planned trajectory: ``N`` control intervals of ``dt_s`` each.

    Attributes:
        speeds_mps: ``(N,)`` speed commanded over each interval.
        steers_rad: ``(N,)`` steering angle over each interval.
        dt_s: the interval [s].
        poses_xy_yaw: ``(N+1, 3)`` the controller's own predicted poses, the first being the
            observed pose; optional. The shield verifies the controls' rollout with the
            kinematic model, not these poses; it logs how far these are from that rollout.
    """

    speeds_mps: np.ndarray
    steers_rad: np.ndarray
    dt_s: float
    poses_xy_yaw: np.ndarray | None = None

    def __post_init__(self) -> None:
        speeds = _frozen_array(self.speeds_mps, (), "Plan.speeds_mps")
        steers = _frozen_array(self.steers_rad, (), "Plan.steers_rad")
        if speeds.shape != steers.shape or speeds.shape[0] < 1:
            raise ValueError(f"Plan: speeds {speeds.shape} and steers {steers.shape} must be "
                             "non-empty and of one length")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f"Plan.dt_s must be > 0, got {self.dt_s!r}")
        object.__setattr__(self, "speeds_mps", speeds)
        object.__setattr__(self, "steers_rad", steers)
        if self.poses_xy_yaw is not None:
            poses = _frozen_array(self.poses_xy_yaw, (3,), "Plan.poses_xy_yaw")
            if poses.shape[0] != speeds.shape[0] + 1:
                raise ValueError(f"Plan.poses_xy_yaw has {poses.shape[0]} poses for "
                                 f"{speeds.shape[0]} intervals (want N + 1)")
            object.__setattr__(self, "poses_xy_yaw", poses)

    @property
    def controls(self) -> np.ndarray:
        """``(N, 2)`` columns ``(v, delta)``."""
        return np.column_stack([self.speeds_mps, self.steers_rad])

    @property
    def steps(self) -> int:
        return int(self.speeds_mps.shape[0])

    def is_finite(self) -> bool:
        ok = bool(np.all(np.isfinite(self.speeds_mps)) and np.all(np.isfinite(self.steers_rad)))
        return ok and (self.poses_xy_yaw is None or bool(np.all(np.isfinite(self.poses_xy_yaw))))


@dataclasses.dataclass(frozen=True, eq=False)
class Command:
    """What a controller returns each control period.

    Attributes:
        speed_mps: speed to command now (>= 0: the car drives forward).
        steer_rad: steering angle to command now (left positive).
        plan: the planned trajectory, whose first control is (``speed_mps``, ``steer_rad``);
            optional (see the module docstring for how a command without one is checked).
        predicted_risk_j: the controller's own estimate of its plan's ``E[r]`` [J]; logged
            beside the shield's exact value, never trusted.
        diagnostics: free-form, JSON-serialisable values that go into ``/control`` under
            ``diagnostics`` (solver status, iterations, ...). One key is read: ``"no_route"``,
            a controller's sentence on why no way is open (the cells that close it); a run
            that ends "stopped" gives it in its stop reason.
        none_reason: set by :meth:`none`: the controller has no acceptable command; the shield
            falls back and logs this reason.
        route_xy: optional ``(K, 2)`` polyline the controller follows beyond its plan (a
            searched route); logged on ``/route`` whenever it changes (the scenario's reference
            is logged there at the start). Not checked: the plan is what is executed.
    """

    speed_mps: float
    steer_rad: float
    plan: Plan | None = None
    predicted_risk_j: float | None = None
    diagnostics: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    none_reason: str | None = None
    route_xy: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "speed_mps", float(self.speed_mps))
        object.__setattr__(self, "steer_rad", float(self.steer_rad))
        object.__setattr__(self, "diagnostics", dict(self.diagnostics))

    @classmethod
    def none(cls, reason: str, diagnostics: Mapping[str, Any] | None = None) -> Command:
        """No acceptable command this period: the shield's fallback drives (without a shield:
        a stop)."""
        return cls(0.0, 0.0, None, None, diagnostics or {}, none_reason=str(reason))

    def problem(self) -> str | None:
        """Why this command cannot be executed as it is (None when it can)."""
        if self.none_reason is not None:
            return None
        if not (math.isfinite(self.speed_mps) and math.isfinite(self.steer_rad)):
            return f"command is not finite (speed {self.speed_mps!r}, steer {self.steer_rad!r})"
        if self.plan is not None:
            if not self.plan.is_finite():
                return "plan is not finite"
            first = self.plan.controls[0]
            if abs(first[0] - self.speed_mps) > 1e-9 or abs(first[1] - self.steer_rad) > 1e-9:
                return (f"command ({self.speed_mps:.4g} m/s, {self.steer_rad:.4g} rad) is not "
                        f"its plan's first control ({first[0]:.4g}, {first[1]:.4g})")
        return None


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
    """What a controller sees at one control step (everything read-only).

    Attributes:
        time_s: simulation time.
        step: index of this control step in the run (0, 1, ...).
        pose_xy_yaw: measured rear-axle pose ``(x_m, y_m, yaw_rad)``.
        speed_mps: measured forward speed of the rear axle.
        steer_rad: measured (mean Ackermann) steering angle.
        map: the Lambda-Field map the planner may use (:class:`~testbed.mapping.MapSnapshot`:
            elevation, H, lambda, known), built by the lidar and the mapper only.
        forbidden: ``map``-shaped mask of cells the car must not enter (closed lanes, off the
            road), or None.
        reference_xy: ``(K, 2)`` the scenario's reference path.
        goal_xy: the goal the rear axle must reach.
        goal_tolerance_m: how close counts as reached.
        risk_threshold_j: the run's risk threshold ``r_threshold`` [J].
        robot: the robot's parameters (:class:`~testbed.robot.config.RobotConfig`).
        executed: the plan that was executed at the previous control step (the controller's
            own, or the shield's fallback), rolled out from the previous pose; None at the
            first step. A controller that warm-starts from its last plan should start from
            this one when the shield replaced it.
    """

    time_s: float
    step: int
    pose_xy_yaw: tuple[float, float, float]
    speed_mps: float
    steer_rad: float
    map: MapSnapshot
    forbidden: np.ndarray | None
    reference_xy: np.ndarray
    goal_xy: tuple[float, float]
    goal_tolerance_m: float
    risk_threshold_j: float
    robot: Any
    executed: Plan | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class RunContext:
    """What :meth:`Controller.reset` gets once per run.

    Attributes:
        robot: the robot's parameters (:class:`~testbed.robot.config.RobotConfig`).
        scenario: the loaded scenario (:class:`~testbed.world.scenario.Scenario`).
        control_period_s: how often ``step`` is called (and how long a command is held).
        lidar_period_s: how often the map is updated.
        risk_threshold_j: the run's threshold.
        seed: the run's seed.
        rng: a generator of the controller's own (seeded from the run's seed, independent of
            the sensor noise's), for controllers that draw random numbers.
        time_budget_ms: the wall-clock budget of one step the controller should respect (the
            simulation waits for it either way; a solver may use it as its deadline).
        on_note: one-line notes to the user during the set-up (a long build, ...).
    """

    robot: Any
    scenario: Any
    control_period_s: float
    lidar_period_s: float
    risk_threshold_j: float
    seed: int
    rng: np.random.Generator
    time_budget_ms: float = 5000.0
    on_note: Callable[[str], None] | None = None


@runtime_checkable
class Controller(Protocol):
    """The contract of a closed-loop controller (see the module docstring).

    Optional: ``describe() -> dict`` (a few JSON values about how it was set up, recorded in
    the run's result as ``controller_info``) and ``close()`` (called once after the run).
    """

    def reset(self, context: RunContext) -> None:
        """Prepare a run: expensive set-up (solver builds) happens here, not in ``step``."""

    def step(self, observation: Observation) -> Command:
        """The command for the next control period."""
