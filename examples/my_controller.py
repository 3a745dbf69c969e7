"""A complete custom controller: hold the reference lane, slow down where the map shows hazards.

    testbed run --controller examples.my_controller:MyController --risk 3
"""

import numpy as np

from testbed.control.api import Command, Observation, Plan, RunContext
from testbed.control.kinematics import rollout


class MyController:
    version = "1"

    def __init__(self, cruise_mps: float = 1.2, slow_mps: float = 0.4) -> None:
        self.cruise_mps, self.slow_mps = cruise_mps, slow_mps

    def reset(self, context: RunContext) -> None:
        self.robot, self.dt_s = context.robot, context.control_period_s

    def step(self, obs: Observation) -> Command:
        x, y, yaw = obs.pose_xy_yaw
        if np.hypot(obs.goal_xy[0] - x, obs.goal_xy[1] - y) < obs.goal_tolerance_m:
            return Command(0.0, 0.0)
        lane_y = float(obs.reference_xy[0, 1])  # a straight reference along x
        steer = float(np.clip(-0.8 * (y - lane_y) - 1.5 * yaw, -self.robot.max_steer_rad,
                              self.robot.max_steer_rad))
        ahead = np.arange(0.5, 4.0, 0.1)  # metres in front of the rear axle
        lam = obs.map.value_at("lambda_", x + ahead * np.cos(yaw), y + ahead * np.sin(yaw))
        speed = self.slow_mps if np.any(lam > 0) else self.cruise_mps
        controls = np.tile([speed, steer], (30, 1))
        poses = rollout(obs.pose_xy_yaw, controls, self.dt_s, self.robot.wheelbase_m)
        return Command(speed, steer, Plan(controls[:, 0], controls[:, 1], self.dt_s, poses),
                       diagnostics={"hazard_ahead": bool(np.any(lam > 0))})
