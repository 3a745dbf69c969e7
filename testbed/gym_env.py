"""A Gymnasium environment over :class:`testbed.Env` (optional: ``pip install -e '.[gym]'``).

``RiskNavEnv`` is the same closed loop (physics, lidar, mapper, shield, MCAP log), with
Gymnasium's conventions and Safety-Gymnasium's cost:

- action: ``Box([0, -delta_max], [v_max, delta_max])`` float32: the speed [m/s] and the
  steering angle [rad] to command for one control period (0.1 s);
- observation: a ``Dict`` of ``"state"`` (float32, 7: speed [m/s], steering [rad], the goal's
  position in the rear-axle frame [m] (forward, left), sine and cosine of the heading relative
  to the reference path's direction, signed distance to the reference [m, left positive]) and
  ``"height"`` / ``"lambda"`` (float32, ``(patch_cells, patch_cells)``): H [m] and lambda
  [1/m^2] on an egocentric grid of ``patch_cells`` x ``patch_cells`` cells of
  ``patch_resolution_m`` centred ``patch_ahead_m`` ahead of the rear axle, row 0 ahead, column
  0 on the left, -1 where the map is unknown;
- reward: progress along the reference path in the period [m];
- cost (``info["cost"]``): the measured tyre energy [J] of the wheel impacts detected in the
  period (the Safety-Gymnasium convention: the constraint's signal beside the reward);
- terminated: the run reached the goal, collided or stopped for good; truncated: the
  scenario's time limit.

``reset(seed=s)`` twice gives the same observations (the lidar's noise is seeded; the physics
is deterministic).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from testbed.control.reference import nearest_segment, path_geometry
from testbed.env import DEFAULT_SCENARIO, Env


class RiskNavEnv(gym.Env):
    """See the module docstring. Keyword arguments other than the patch's go to
    :class:`testbed.Env` (``risk_threshold_j``, ``shield``, ``out_path``, ...)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, scenario: str | Path = DEFAULT_SCENARIO, *, patch_cells: int = 32,
                 patch_resolution_m: float = 0.2, patch_ahead_m: float = 2.5,
                 **env_kwargs: Any) -> None:
        from testbed.robot.config import load_robot
        from testbed.world import load_scenario

        sc = load_scenario(scenario)
        robot = load_robot(sc.robot_path)
        self._env = Env(scenario, **env_kwargs)
        self.patch_cells = int(patch_cells)
        self.patch_resolution_m = float(patch_resolution_m)
        self.patch_ahead_m = float(patch_ahead_m)
        v_max, d_max = float(robot.max_speed_mps), float(robot.max_steer_rad)
        self.action_space = spaces.Box(np.array([0.0, -d_max], np.float32),
                                       np.array([v_max, d_max], np.float32), dtype=np.float32)
        n = self.patch_cells
        self.observation_space = spaces.Dict({
            # finite bounds: a world is at most kilometres wide, H at most metres, lambda at
            # most the mapper's cap (1e5 per m^2)
            "state": spaces.Box(-1e4, 1e4, (7,), np.float32),
            "height": spaces.Box(-1.0, 1e3, (n, n), np.float32),
            "lambda": spaces.Box(-1.0, 1e6, (n, n), np.float32),
        })
        half = 0.5 * (n - 1) * self.patch_resolution_m
        grid = np.arange(n) * self.patch_resolution_m
        # egocentric sample points: row 0 farthest ahead, column 0 on the left
        self._ahead = (self.patch_ahead_m + half - grid)[:, None] * np.ones((1, n))
        self._left = np.ones((n, 1)) * (half - grid)[None, :]
        self._progress = 0.0

    def _observe(self, obs: Any) -> dict[str, np.ndarray]:
        x, y, yaw = obs.pose_xy_yaw
        c, s = math.cos(yaw), math.sin(yaw)
        wx = x + c * self._ahead - s * self._left
        wy = y + s * self._ahead + c * self._left
        snap = obs.map
        known = snap.known_at(wx, wy)
        height = np.where(known, snap.value_at("height_diff_m", wx, wy), -1.0)
        lam = np.where(known, snap.value_at("lambda_", wx, wy), -1.0)
        gx, gy = obs.goal_xy[0] - x, obs.goal_xy[1] - y
        heading, offset = _frame_on_path(obs.reference_xy, x, y)
        rel = yaw - heading
        state = np.array([obs.speed_mps, obs.steer_rad, c * gx + s * gy, -s * gx + c * gy,
                          math.sin(rel), math.cos(rel), offset], np.float32)
        return {"state": state, "height": height.astype(np.float32),
                "lambda": lam.astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        obs, info = self._env.reset(seed=seed)
        self._last_obs = self._observe(obs)
        self._progress = float(info["progress_m"])
        return self._last_obs, info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool,
                                         dict[str, Any]]:
        a = np.clip(np.asarray(action, float).reshape(2), self.action_space.low,
                    self.action_space.high)
        obs, info = self._env.step((float(a[0]), float(a[1])))
        info["cost"] = float(sum(i["measured_j"] for i in info["impacts"]))
        if obs is None:  # ended: the last observation stands
            outcome = info["outcome"]
            return (self._last_obs, 0.0, outcome != "timeout", outcome == "timeout", info)
        self._last_obs = self._observe(obs)
        progress = float(info["progress_m"])
        reward, self._progress = progress - self._progress, progress
        return self._last_obs, reward, False, False, info

    def close(self) -> None:
        self._env.close()


def _frame_on_path(ref: np.ndarray, x: float, y: float) -> tuple[float, float]:
    """Heading of the reference segment nearest ``(x, y)`` and the signed distance to it
    (left positive) [rad, m]."""
    geo = path_geometry(ref)
    i, t = nearest_segment(geo.points_xy[:-1], geo.d_xy, geo.d_len2_m2, np.array([x, y]))
    a, d = geo.points_xy[i], geo.d_xy[i]
    foot = a + t * d
    cross = float(d[0] * (y - foot[1]) - d[1] * (x - foot[0]))
    dist = math.hypot(x - foot[0], y - foot[1])
    return float(geo.d_heading_rad[i]), math.copysign(dist, cross) if cross else 0.0


__all__ = ["RiskNavEnv"]
