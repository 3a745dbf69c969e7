"""``speed-cap``: pure pursuit slowed to the paper's analytic speed for the known hazard ahead.

A baseline between risk-unaware pure pursuit and the NMPC: it follows the reference exactly as
``pure-pursuit`` does (it never goes around anything) and only chooses its speed. The speed that
makes a wheel's impact energy ``r(v, H) = 1/2 m v^2 cos^2(Psi)`` (:mod:`testbed.risk.energy`)
equal to the threshold is :func:`max_speed_for_risk`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import numpy as np

from testbed.config import param
from testbed.control.api import Observation
from testbed.control.kinematics import advance
from testbed.controllers._pursuit import (
    PursuitConfig,
    PursuitController,
    SpeedLaw,
    Tracker,
    at_goal,
)
from testbed.mapping.config import MapperConfig
from testbed.risk.energy import WheelModel
from testbed.risk.path import Footprint


def max_speed_for_risk(threshold_j: float, height_m: float, wheel: Any) -> float:
    """The highest speed whose wheel impact energy on a step of height ``H`` is the threshold.

    Closed form (the inverse of ``r(v, H) = 1/2 m v^2 cos^2(Psi)``,
    ``sin(Psi) = (R - min(|H|, R)) / R``): ``v = sqrt(2 threshold / (m cos^2(Psi)))``, through
    :meth:`testbed.risk.energy.WheelModel.max_speed_mps`.

    Args:
        threshold_j: the energy threshold [J], >= 0.
        height_m: the step height ``H`` [m] (``|H|`` is used; ``H >= R`` saturates).
        wheel: a :class:`~testbed.risk.energy.WheelModel` or a robot configuration
            (:meth:`WheelModel.from_robot <testbed.risk.energy.WheelModel.from_robot>`).

    Returns:
        the speed [m/s]: 0 for a 0 J threshold on any ``H > 0``; ``inf`` for ``H = 0``.

    Raises:
        ValueError: a negative threshold.
    """
    return float(WheelModel.from_robot(wheel).max_speed_mps(float(threshold_j), float(height_m)))


@dataclasses.dataclass(frozen=True)
class SpeedCapConfig(PursuitConfig):
    """Options of ``speed-cap`` (``--controller-option KEY=VALUE``).

    Attributes:
        speed_mps: the cruise speed away from hazards [m/s], > 0; None (default): the robot's
            ``max_speed_mps``; values above it are clipped to it.
        lookahead_m: arc length from the robot's projection onto the reference to the pursued
            point [m], > 0 (default 2.0).
        horizon_steps: intervals of the plan returned with each command, >= 1 (default 30).
        dt_s: length of one plan interval [s], > 0 (default 0.1).
        speed_factor: the cap is this times the analytic speed, in (0, 1] (default 0.9: the
            energy at the cap is 0.81 x the threshold).
        decel_mps2: the deceleration the planned speeds brake toward a cap with [m/s^2], > 0
            (default 1.0).
        h_safe_m: a cell is hazardous when its ``H >= h_safe_m`` [m], > 0; None (default): the
            mapper's default for the robot (``MapperConfig.for_robot(robot).h_safe_m``, 5 cm).
        approach_m: the cap holds from this far (of rear-axle arc) before a capped sample [m],
            >= 0 (default 0.5): a tyre meets a border ~0.2 m ahead of its axle, and the car
            tracks a commanded speed drop with a lag.

    Raises:
        ConfigError (a ValueError): at construction, for a value out of range, naming the field
            and the value.
    """

    speed_factor: float = param(0.9, gt=0.0, le=1.0, doc="cap / analytic speed")
    decel_mps2: float = param(1.0, gt=0.0, doc="braking deceleration toward a cap (m/s^2)")
    h_safe_m: float | None = param(None, gt=0.0, doc="hazard threshold on H (m); None: mapper's")
    approach_m: float = param(0.5, ge=0.0, doc="the cap holds from this far before a hazard (m)")


class SpeedCap(PursuitController):
    """Pure pursuit of the reference, slowed to the analytic speed of the known hazard ahead.

    Rule, each step (``L`` the wheelbase, ``a = decel_mps2``, ``thr`` the observation's risk
    threshold, ``v_nom`` the cruise speed):

    1. Steering: the pure-pursuit law of :class:`~testbed.controllers.pure_pursuit.PurePursuit`
       (same options, same clipping, same stop within the goal tolerance).
    2. Its own path ahead: the law rolled forward in rear-axle arc-length steps
       ``ds = resolution / 2`` over ``v_nom dt_s (horizon_steps + 1) + v_nom^2 / (2 a)``
       (the plan's reach plus its braking distance).
    3. Hazards on it: at each sample the footprint of :meth:`Footprint.for_robot
       <testbed.risk.path.Footprint.for_robot>` (the front and the rear axle's tyre rows,
       ``track_m`` + wheel width wide, sampled every ``ds`` across) covers cells; a cell is a
       hazard when it is known, ``lambda > 0`` and ``H >= h_safe_m``. A sample whose rows
       cover hazards gets the cap ``speed_factor * max_speed_for_risk(thr, H_max)``, ``H_max``
       the largest ``H`` of those hazard cells; the cap holds from ``approach_m`` before it to a
       wheelbase and a sample after it (until the rear tyres have crossed what the front ones
       met there).
    4. Speeds: each plan interval starting ``s`` metres (of rear-axle arc) from the robot gets
       the largest speed ``v <= v_nom`` that satisfies, for every capped sample at ``s_j``
       ahead, ``v <= cap``, or ``v <= sqrt(cap^2 + 2 a (s_j - ds - s))`` with the interval
       ending short of the cap's start (``s + v dt_s <= s_j - ds``); within a cap's span
       ``v <= cap``. So the planned speeds brake toward the cap at ``a`` and are at the cap
       (never below it) in the interval in which the front tyres reach the hazard.

    At a 0 J threshold every cap is 0: it stops before the hazard (and stays stopped; it never
    goes around). Cells that are unknown, and cells off the map (unknown too), are NOT hazards
    for this heuristic: it drives into unobserved ground at its cruise speed (a shield that
    rejects unknown cells is what stops it there). Cells with ``lambda > 0`` but ``H < h_safe``
    are not hazards either (the exact ``E[r]`` of the shield counts them).

    Input: an :class:`~testbed.control.api.Observation` (pose, reference, goal, map, risk
    threshold, robot). Output: a :class:`~testbed.control.api.Command` with a
    :class:`~testbed.control.api.Plan` of ``horizon_steps`` intervals of ``dt_s``: the rule
    rolled forward with :func:`~testbed.control.kinematics.advance` from the observed pose (its
    first control is the command; its poses are the model's rollout of its controls). Its
    diagnostics: ``hazard_ahead_m`` (arc length of the first capped sample, or None),
    ``hazard_height_m`` and ``cap_mps`` (the largest ``H`` and the lowest cap ahead, or None).
    Units SI. Stateless: ``reset`` builds nothing and ``step`` needs no earlier call.
    """

    config_class: ClassVar[type[SpeedCapConfig]] = SpeedCapConfig
    version: ClassVar[str] = "1"


    def _speed_law(self, observation: Observation, tracker: Tracker,
                   v_nom: float) -> tuple[SpeedLaw, dict[str, Any]]:
        c = self.config
        assert isinstance(c, SpeedCapConfig)
        robot = observation.robot
        ds = 0.5 * float(observation.map.resolution_m)
        s_j, h_j = self._hazards_ahead(observation, tracker, v_nom, ds)
        thr = max(float(observation.risk_threshold_j), 0.0)
        wheel = WheelModel.from_robot(robot)
        caps = c.speed_factor * np.array([max_speed_for_risk(thr, h, wheel) for h in h_j])
        caps2 = caps * caps
        lead = max(ds, c.approach_m)
        # each cap holds on [s_j - lead, s_j + L + ds]: a hazard under the front tyres at s_j
        # is under the rear ones a wheelbase later
        tail = float(robot.wheelbase_m) + ds
        starts = s_j - lead
        a2, dt = 2.0 * c.decel_mps2, c.dt_s

        def law(_k: int, travelled: float) -> float:
            g = starts - travelled
            ahead = g > 0.0
            on = (~ahead) & (g >= -(lead + tail))
            v = v_nom
            if np.any(on):
                v = min(v, float(np.min(caps[on])))
            if np.any(ahead):
                ga = g[ahead]
                short = np.minimum(np.sqrt(caps2[ahead] + a2 * ga), ga / dt)
                v = min(v, float(np.min(np.maximum(short, caps[ahead]))))
            return v

        diagnostics = {
            "hazard_ahead_m": float(s_j[0]) if s_j.size else None,
            "hazard_height_m": float(np.max(h_j)) if h_j.size else None,
            "cap_mps": float(np.min(caps)) if caps.size and math.isfinite(np.min(caps)) else None,
        }
        return law, diagnostics

    def _hazards_ahead(self, observation: Observation, tracker: Tracker, v_nom: float,
                       ds: float) -> tuple[np.ndarray, np.ndarray]:
        """``(s_j, H_j)``: the arc lengths [m] of the samples of the own path ahead whose
        footprint covers hazard cells, and the largest ``H`` [m] of those cells."""
        c = self.config
        assert isinstance(c, SpeedCapConfig)
        robot = observation.robot
        snap = observation.map
        h_safe = (MapperConfig.for_robot(robot).h_safe_m if c.h_safe_m is None
                  else float(c.h_safe_m))
        reach = v_nom * c.dt_s * (c.horizon_steps + 1) + v_nom * v_nom / (2.0 * c.decel_mps2)
        n = math.ceil(reach / ds) + 1
        after_goal = math.ceil(v_nom * c.dt_s / ds) + 1
        poses = []
        x, y, yaw = (float(v) for v in observation.pose_xy_yaw)
        goal_at: int | None = None
        for j in range(n + 1):
            poses.append((x, y, yaw))
            if goal_at is None and at_goal(x, y, observation):
                goal_at = j
            if goal_at is not None and j >= goal_at + after_goal:
                break  # the plan stops at the goal: nothing further matters
            x, y, yaw = advance(x, y, yaw, ds, tracker.steer(x, y, yaw), 1.0,
                                tracker.wheelbase_m)
        p = np.array(poses)
        fp = Footprint.for_robot(robot)
        rows = np.asarray(fp.row_offsets_m, dtype=float)[None, :, None]
        lat = np.linspace(-0.5 * fp.width_m, 0.5 * fp.width_m,
                          math.ceil(fp.width_m / ds) + 1)[None, None, :]
        cos, sin = np.cos(p[:, 2])[:, None, None], np.sin(p[:, 2])[:, None, None]
        px = p[:, 0, None, None] + rows * cos - lat * sin
        py = p[:, 1, None, None] + rows * sin + lat * cos
        iy, ix = snap.world_to_cell(px, py)
        inside = snap.inside(iy, ix)
        iy, ix = np.where(inside, iy, 0), np.where(inside, ix, 0)
        hgt = snap.height_diff_m[iy, ix]
        hazard = inside & snap.known[iy, ix] & (snap.lambda_[iy, ix] > 0.0) & (hgt >= h_safe)
        h_max = np.max(np.where(hazard, hgt, -np.inf), axis=(1, 2))
        hit = np.flatnonzero(np.isfinite(h_max))
        return hit * ds, h_max[hit]
