"""``pure-pursuit``: risk-unaware pure pursuit of the reference path at a constant speed.

A baseline: it does not read the map at all, so it drives over whatever lies on the reference
at its cruise speed (the shield, when on, is what stops it from taking an unacceptable risk).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from testbed.control.api import Observation
from testbed.controllers._pursuit import PursuitConfig, PursuitController, SpeedLaw, Tracker


@dataclasses.dataclass(frozen=True)
class PurePursuitConfig(PursuitConfig):
    """Options of ``pure-pursuit`` (``--controller-option KEY=VALUE``).

    Attributes:
        speed_mps: the constant speed [m/s], > 0; None (default): the robot's
            ``max_speed_mps``; values above it are clipped to it.
        lookahead_m: arc length from the robot's projection onto the reference to the pursued
            point [m], > 0 (default 2.0).
        horizon_steps: intervals of the plan returned with each command, >= 1 (default 30).
        dt_s: length of one plan interval [s], > 0 (default 0.1).

    Raises:
        ConfigError (a ValueError): at construction, for a value out of range, naming the field
            and the value (e.g. ``speed_mps: must be > 0 (got -1)``).
    """


class PurePursuit(PursuitController):
    """Pure pursuit of ``observation.reference_xy`` at a constant speed.

    Rule, each step:

    - steering: the pure-pursuit law at the rear axle (:mod:`testbed.controllers._pursuit`):
      curvature ``2 sin(alpha) / l_d`` toward the reference point ``lookahead_m`` of arc length
      ahead of the robot's projection onto the reference, converted with
      :func:`~testbed.control.kinematics.steer_for_curvature` and clipped to the robot's
      ``max_steer_rad``;
    - speed: ``speed_mps`` (default the robot's ``max_speed_mps``), and 0 once the rear axle is
      within ``observation.goal_tolerance_m`` of ``observation.goal_xy``.

    Input: an :class:`~testbed.control.api.Observation` (pose, reference, goal, robot; the map
    and the risk threshold are ignored). Output: a :class:`~testbed.control.api.Command` with a
    :class:`~testbed.control.api.Plan` of ``horizon_steps`` intervals of ``dt_s``: this rule
    rolled forward with :func:`~testbed.control.kinematics.advance` from the observed pose (its
    first control is the command; its poses are the model's rollout of its controls). Units SI.
    Stateless: ``reset`` builds nothing and ``step`` needs no earlier call.
    """

    config_class: ClassVar[type[PurePursuitConfig]] = PurePursuitConfig
    version: ClassVar[str] = "1"


    def _speed_law(self, observation: Observation, tracker: Tracker,
                   v_nom: float) -> tuple[SpeedLaw, dict[str, Any]]:
        return (lambda _k, _travelled: v_nom), {}
