"""The pure-pursuit law and the plan rollout shared by ``pure-pursuit`` and ``speed-cap``.

Pure pursuit (rear-axle form): the robot at ``(x, y, yaw)`` is projected onto the reference
polyline (arc length ``s0``); the target is the point ``lookahead_m`` further along the polyline
(beyond its last vertex: on the extension of its last segment); with ``alpha`` the bearing of
the target in the robot frame and ``l_d`` its distance, the rear axle's arc through the target
has the curvature ``kappa = 2 sin(alpha) / l_d`` and the steering is
``steer_for_curvature(kappa, L)`` clipped to ``[-max_steer_rad, max_steer_rad]``.

The law depends on the pose only, so a plan is the law rolled forward with the kinematic model
(:func:`testbed.control.kinematics.advance`): poses, steers and speeds of one piece. Plain
Python floats and :mod:`math`, so :func:`~testbed.control.kinematics.rollout` of a plan's
controls from its first pose gives its poses float for float.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from testbed.config import param, validate_fields
from testbed.control.api import Command, Observation, Plan, RunContext
from testbed.control.kinematics import advance, steer_for_curvature
from testbed.control.reference import nearest_segment, path_geometry


@dataclasses.dataclass(frozen=True)
class PursuitConfig:
    """The options both pursuit controllers share (``--controller-option KEY=VALUE``).

    Attributes:
        speed_mps: the constant cruise speed [m/s]; None (default): the robot's
            ``max_speed_mps``. A value above ``max_speed_mps`` is clipped to it.
        lookahead_m: arc length from the robot's projection onto the reference to the pursued
            point [m].
        horizon_steps: number of control intervals of the plan returned with each command.
        dt_s: length of one plan interval [s].

    Raises:
        ConfigError (a ValueError): a value out of range, naming the field and the value.
    """

    speed_mps: float | None = param(None, gt=0.0, doc="cruise speed (m/s); None: v_max")
    lookahead_m: float = param(2.0, gt=0.0, doc="pure-pursuit lookahead arc length (m)")
    horizon_steps: int = param(30, ge=1, le=10_000, doc="plan intervals")
    dt_s: float = param(0.1, gt=0.0, doc="plan interval (s)")

    def __post_init__(self) -> None:
        validate_fields(self)


class Tracker:
    """The pure-pursuit law on one reference polyline (see the module docstring).

    Args:
        reference_xy: ``(K, 2)`` reference polyline [m].
        lookahead_m: pursued arc length ahead of the projection [m].
        wheelbase_m: ``L`` [m].
        max_steer_rad: steering limit [rad].
    """

    def __init__(self, reference_xy: Any, lookahead_m: float, wheelbase_m: float,
                 max_steer_rad: float) -> None:
        self.geo = path_geometry(np.asarray(reference_xy, dtype=float))
        self.lookahead_m = float(lookahead_m)
        self.wheelbase_m = float(wheelbase_m)
        self.max_steer_rad = float(max_steer_rad)
        self._seg_len = np.sqrt(self.geo.d_len2_m2)

    def project(self, x: float, y: float) -> tuple[float, float]:
        """``(s, d)``: arc length of the closest polyline point [m] and the signed distance to
        it (left of the path positive) [m]."""
        g = self.geo
        i, t = nearest_segment(g.points_xy[:-1], g.d_xy, g.d_len2_m2, np.array([x, y]))
        seg_len = float(self._seg_len[i])
        px = float(g.points_xy[i, 0] + t * g.d_xy[i, 0])
        py = float(g.points_xy[i, 1] + t * g.d_xy[i, 1])
        ux, uy = float(g.d_xy[i, 0]) / seg_len, float(g.d_xy[i, 1]) / seg_len
        return float(g.d_s_cum_m[i]) + t * seg_len, ux * (y - py) - uy * (x - px)

    def point_at(self, s: float) -> tuple[float, float]:
        """The polyline's point at arc length ``s`` [m] (extended past both ends along the end
        segments)."""
        g = self.geo
        cum = g.d_s_cum_m
        i = min(max(int(np.searchsorted(cum, s, side="right")) - 1, 0), cum.size - 2)
        t = (s - float(cum[i])) / float(self._seg_len[i])
        return (float(g.points_xy[i, 0] + t * g.d_xy[i, 0]),
                float(g.points_xy[i, 1] + t * g.d_xy[i, 1]))

    def steer(self, x: float, y: float, yaw: float) -> float:
        """The pure-pursuit steering angle at the rear-axle pose ``(x, y, yaw)`` [rad]."""
        s0, _ = self.project(x, y)
        tx, ty = self.point_at(s0 + self.lookahead_m)
        dx, dy = tx - x, ty - y
        l_d = math.hypot(dx, dy)
        if l_d < 1e-9:
            return 0.0
        alpha = math.atan2(dy, dx) - yaw
        delta = steer_for_curvature(2.0 * math.sin(alpha) / l_d, self.wheelbase_m)
        return max(-self.max_steer_rad, min(self.max_steer_rad, delta))


def at_goal(x: float, y: float, observation: Observation) -> bool:
    """Whether the rear axle at ``(x, y)`` is within the goal tolerance of the goal."""
    gx, gy = observation.goal_xy
    return math.hypot(x - float(gx), y - float(gy)) <= float(observation.goal_tolerance_m)


def nominal_speed(config: PursuitConfig, robot: Any) -> float:
    """The cruise speed: ``config.speed_mps`` (default the robot's ``max_speed_mps``), at most
    ``max_speed_mps`` [m/s]."""
    v_max = float(robot.max_speed_mps)
    return v_max if config.speed_mps is None else min(float(config.speed_mps), v_max)


#: ``speed_law(k, travelled_m) -> speed [m/s]`` for plan interval ``k`` whose start lies
#: ``travelled_m`` of rear-axle arc length from the observed pose.
SpeedLaw = Callable[[int, float], float]


def roll_plan(observation: Observation, tracker: Tracker, speed_law: SpeedLaw,
              steps: int, dt_s: float) -> Plan:
    """The pursuit law rolled forward ``steps`` intervals from the observed pose.

    Each interval's steer is :meth:`Tracker.steer` at its start pose and its speed is
    ``speed_law`` (0 once the start pose is within the goal tolerance); the poses are
    :func:`~testbed.control.kinematics.advance` of those controls, the first being the observed
    pose.
    """
    x, y, yaw = (float(v) for v in observation.pose_xy_yaw)
    speeds = np.empty(steps)
    steers = np.empty(steps)
    poses = np.empty((steps + 1, 3))
    poses[0] = (x, y, yaw)
    travelled = 0.0
    for k in range(steps):
        delta = tracker.steer(x, y, yaw)
        v = 0.0 if at_goal(x, y, observation) else float(speed_law(k, travelled))
        speeds[k], steers[k] = v, delta
        x, y, yaw = advance(x, y, yaw, v, delta, dt_s, tracker.wheelbase_m)
        poses[k + 1] = (x, y, yaw)
        travelled += v * dt_s
    return Plan(speeds, steers, dt_s, poses)


class PursuitController:
    """What the two pursuit controllers share: construction, ``reset``, ``describe`` and the
    command built from a plan. Subclasses set ``config_class`` and implement
    :meth:`_speed_law`."""

    config_class: ClassVar[type[PursuitConfig]] = PursuitConfig
    version: ClassVar[str] = "1"

    def __init__(self, config: PursuitConfig | None = None) -> None:
        if config is None:
            config = self.config_class()
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, "
                            f"got {type(config).__name__}")
        self.config = config
        self.context: RunContext | None = None

    def reset(self, context: RunContext) -> None:
        """Start a run (nothing to build: the law has no state between steps)."""
        self.context = context

    def describe(self) -> dict[str, Any]:
        """The options, as a dict of JSON values."""
        return dataclasses.asdict(self.config)

    def step(self, observation: Observation) -> Command:
        """The first control of the plan rolled from ``observation`` (with that plan)."""
        robot = observation.robot
        c = self.config
        tracker = Tracker(observation.reference_xy, c.lookahead_m, robot.wheelbase_m,
                          robot.max_steer_rad)
        v_nom = nominal_speed(c, robot)
        law, diagnostics = self._speed_law(observation, tracker, v_nom)
        plan = roll_plan(observation, tracker, law, c.horizon_steps, c.dt_s)
        x, y, _ = observation.pose_xy_yaw
        diagnostics = {"cruise_speed_mps": v_nom,
                       "cross_track_m": tracker.project(float(x), float(y))[1], **diagnostics}
        return Command(float(plan.speeds_mps[0]), float(plan.steers_rad[0]), plan,
                       diagnostics=diagnostics)

    def _speed_law(self, observation: Observation, tracker: Tracker,
                   v_nom: float) -> tuple[SpeedLaw, dict[str, Any]]:
        raise NotImplementedError
