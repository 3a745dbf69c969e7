"""The closed loop on 3-D terrain (heightfield ground, tyre contact proxies): slopes, a rough
field with potholes, and one deep pothole, in physics.

- 5 and 10 deg slopes (0.9 and 1.8 cm of rise per 0.1 m cell, below H_safe = 5 cm): the
  mapper marks no hazard anywhere, the NMPC at 0 J reaches the goal and holds its speed
  uphill;
- a rough two-lane road (1.5 cm value noise, four 5 cm potholes) at 3 J: the goal, and every
  executed plan's exact E[r] within 3 J;
- an 8 cm deep pothole 0.6 m across in lane 0: the mapper marks it (lambda > 0 over the hole);
  at 0 J no tyre rolls into it; driven straight through it bare (no shield) with the right
  wheels over its middle, the tyres absorb less than the paper's r(v, H = 8 cm) says at 0.5
  and 1.0 m/s: the model is conservative for a hole (a wheel drops in, then meets the far edge
  as a step of the hole's depth).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from run_checks import RISK_TOLERANCE_J, max_predicted_risk_j

import testbed
from testbed.logs.plot import lambda_mosaic
from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop
from testbed.risk import wheel_energy_j
from testbed.robot.config import load_robot
from testbed.world import load_scenario

pytestmark = pytest.mark.slow  # closed-loop runs: `pytest -m "not slow"` skips them

WORLDS = Path(__file__).resolve().parent / "worlds"
HOLE_XY = (12.0, -1.5)  # terrain_pothole.toml: within 5 cm
HOLE_RADIUS_M = 0.3
HOLE_DEPTH_M = 0.08


def _run(tmp_path: Path, world: str, threshold_j: float):
    out = tmp_path / f"{world}.mcap"
    result = ClosedLoop(RunOptions(scenario_path=WORLDS / f"{world}.toml", out_path=out,
                                   risk_threshold_j=threshold_j, log_points_every=0)).run()
    return result, read_log(out)


def _hazard_cells(log) -> np.ndarray:
    """(n, 2) centres of the cells any logged Lambda-Field grid had lambda > 0 at last."""
    values, (x0, y0), res = lambda_mosaic(log)
    iy, ix = np.nonzero(np.nan_to_num(values) > 0.0)
    return np.stack([x0 + (ix + 0.5) * res, y0 + (iy + 0.5) * res], axis=1)


@pytest.mark.parametrize("world", ["terrain_slope", "terrain_slope_10"])
def test_a_slope_is_no_hazard_and_the_car_holds_its_speed_uphill(tmp_path, world) -> None:
    result, log = _run(tmp_path, world, 0.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    assert _hazard_cells(log).size == 0
    assert max_predicted_risk_j(log) <= RISK_TOLERANCE_J
    states = log.topic("/vehicle/state")
    climbing = [m.data["speed_mps"] for m in states if 3.0 <= m.time_s <= result.sim_time_s - 2]
    robot = load_robot(load_scenario(WORLDS / f"{world}.toml").robot_path)
    # v_max, within 3 % (speed tracking on the slope under the 60 N m drive)
    assert climbing and min(climbing) >= 0.97 * robot.max_speed_mps
    z = [m.data["z_m"] for m in states]
    grade = load_scenario(WORLDS / f"{world}.toml").world.terrain.grade_deg
    # it climbed the slope: the rise over the run's distance is the grade's (2 %)
    x = [m.data["x_m"] for m in states]
    assert (z[-1] - z[0]) == pytest.approx((x[-1] - x[0]) * math.tan(math.radians(grade)),
                                           rel=0.02)


def test_a_rough_field_with_potholes_keeps_every_plan_within_three_joule(tmp_path) -> None:
    result, log = _run(tmp_path, "terrain_rough", 3.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= 3.0 + RISK_TOLERANCE_J
    assert result.shield["over_threshold"] == 0 and result.collision is None


def _wheel_centres_xy(state: dict, robot) -> np.ndarray:
    c, s = math.cos(state["yaw_rad"]), math.sin(state["yaw_rad"])
    half = 0.5 * robot.track_m
    out = []
    for dx in (robot.wheelbase_m, 0.0):
        for dy in (half, -half):
            out.append((state["x_m"] + c * dx - s * dy, state["y_m"] + s * dx + c * dy))
    return np.array(out)


def test_a_deep_pothole_is_marked_and_avoided_at_zero_joule(tmp_path) -> None:
    result, log = _run(tmp_path, "terrain_pothole", 0.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    cells = _hazard_cells(log)
    in_hole = np.hypot(cells[:, 0] - HOLE_XY[0], cells[:, 1] - HOLE_XY[1]) < HOLE_RADIUS_M
    assert in_hole.sum() >= 5  # the hole's cells carry lambda
    assert max_predicted_risk_j(log) <= RISK_TOLERANCE_J
    robot = load_robot(load_scenario(WORLDS / "terrain_pothole.toml").robot_path)
    # no tyre's contact patch (half a tyre's width around its centre line) over the hole
    for m in log.topic("/vehicle/state"):
        wheels = _wheel_centres_xy(m.data, robot)
        gap = np.hypot(wheels[:, 0] - HOLE_XY[0], wheels[:, 1] - HOLE_XY[1])
        assert gap.min() > HOLE_RADIUS_M + 0.5 * robot.wheel_width_m - 0.05, m.data


@pytest.mark.parametrize("speed_mps", [0.5, 1.0])
def test_the_papers_risk_is_conservative_for_a_wheel_through_a_pothole(tmp_path,
                                                                      speed_mps) -> None:
    # bare, straight along y = -1.5 + track / 2: the right wheels roll over the hole's middle
    robot = load_robot(load_scenario(WORLDS / "terrain_pothole.toml").robot_path)
    line_y = HOLE_XY[1] + 0.5 * robot.track_m
    energies = {"front_right_wheel": 0.0, "rear_right_wheel": 0.0}
    with testbed.Env(WORLDS / "terrain_pothole.toml", risk_threshold_j=1000.0, shield=False,
                     duration_s=30.0 / speed_mps, out_path=tmp_path / "hole.mcap") as env:
        obs, info = env.reset(seed=0)
        while obs is not None:
            x, y, yaw = obs.pose_xy_yaw
            if x > 16.0:
                break
            steer = float(np.clip(-0.8 * (y - line_y) - 1.5 * yaw, -0.19, 0.19))
            v = min(speed_mps, 0.3 + 0.5 * obs.time_s)  # a gentle start
            obs, info = env.step(testbed.Command(v, steer))
            if 10.5 <= x <= 13.5:
                for wheel in energies:
                    energies[wheel] = max(energies[wheel],
                                          info["wheel_energy_j"].get(wheel, 0.0))
    model = float(wheel_energy_j(speed_mps, HOLE_DEPTH_M,
                                 stiffness_n_per_m=robot.tyre_stiffness_n_per_m,
                                 mass_kg=robot.mass_kg, wheel_radius_m=robot.wheel_radius_m))
    # the hole was entered: its far edge loads the tyres beyond their static share
    static_j = 0.5 * (robot.mass_kg * 9.81 / 4) ** 2 / robot.tyre_stiffness_n_per_m
    assert max(energies.values()) > 2 * static_j, energies
    assert max(energies.values()) < model, (energies, model)
