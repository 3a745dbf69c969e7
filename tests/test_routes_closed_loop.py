"""Scenes beyond the paper's straight two-lane road, closed in physics with the default
controller (the route search over the Lambda-Field, the corridor NMPC, the shield).

Each scene runs once per module and threshold, to its end, and is checked for what a user of
the testbed expects of it:

- a 40 deg bend with a bump after it on an open area: 0 J around, 3 J over within the
  threshold (every border met no faster than the analytic speed), 40 J over faster and sooner;
- a two-lane road with a 90 deg corner and a bump in lane 0 after it: 0 J around through lane 1,
  the wheels never off the road, 3 J over;
- an S-curve road with a bump in lane 0 on its last leg: 0 J around;
- a route along a diagonal (30 deg, open area): 0 J around, 3 J over;
- a 12 cm curb step across lane 0 with chamfers of 1 cm per 0.1 m cell (below H_safe): passable
  at 0 J and climbed; with chamfers of 2 cm per cell (an 11 deg slope) the down-chamfer beyond
  the platform's far edge is seen by few rays (the lidar's lowest ring is 15 deg down), its gaps
  are filled as a step, and at 0 J the car either passes or stops on the platform naming those
  cells;
- an obstacle seen late (a cone behind a building's corner): around, at 0 and 40 J;
- two bumps in a row, across lane 0 then lane 1: two lane changes at 0 J;
- a cone in the driving lane: around at 0, 3 and 40 J;
- a bump across both lanes: 0 J stops before it and says which cells close the way; 3 J
  crosses.
In none of them does a wheel touch a curb, sidewalk, cone, pole or wall, and no executed plan's
exact E[r] exceeds the threshold.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from run_checks import (
    RISK_TOLERANCE_J,
    assert_border_speeds_within,
    assert_footprint_allowed,
    assert_no_forbidden_contacts,
    hits_on,
    max_predicted_risk_j,
    touched,
)

from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop
from testbed.robot.config import load_robot
from testbed.world import load_scenario

pytestmark = pytest.mark.slow  # closed-loop runs: `pytest -m "not slow"` skips them

ROOT = Path(__file__).resolve().parents[1]
SCENES = {
    "bend_bump": ROOT / "tests" / "worlds" / "routes" / "bend_bump.toml",
    "corner_bump": ROOT / "worlds" / "corner_bump.toml",
    "s_curve": ROOT / "worlds" / "s_curve.toml",
    "diagonal_bump": ROOT / "suites" / "worlds" / "diagonal_bump.toml",
    "chamfered_curb": ROOT / "tests" / "worlds" / "routes" / "chamfered_curb.toml",
    "chamfered_curb_long": ROOT / "tests" / "worlds" / "routes" / "chamfered_curb_long.toml",
    "late_cone": ROOT / "tests" / "worlds" / "routes" / "late_cone.toml",
    "two_bumps": ROOT / "tests" / "worlds" / "routes" / "two_bumps.toml",
    "lane_cone": ROOT / "tests" / "worlds" / "routes" / "lane_cone.toml",
    "both_lanes_bump": ROOT / "tests" / "worlds" / "routes" / "both_lanes_bump.toml",
}
_RUNS: dict[tuple[str, float], tuple] = {}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """``run(scene, threshold) -> (result, log, scenario, robot)``, each run once."""

    def _run(scene: str, threshold_j: float) -> tuple:
        key = (scene, threshold_j)
        if key not in _RUNS:
            out = tmp_path_factory.mktemp("routes") / f"{scene}-{threshold_j:g}.mcap"
            options = RunOptions(scenario_path=SCENES[scene], out_path=out,
                                 risk_threshold_j=threshold_j, log_points_every=0)
            result = ClosedLoop(options).run()
            scenario = load_scenario(SCENES[scene])
            _RUNS[key] = (result, read_log(out), scenario, load_robot(scenario.robot_path))
        return _RUNS[key]

    return _run


def _states(log) -> np.ndarray:
    """(n, 4) x, y, z, yaw of the rear axle at every /vehicle/state sample."""
    return np.array([[m.data["x_m"], m.data["y_m"], m.data["z_m"], m.data["yaw_rad"]]
                     for m in log.topic("/vehicle/state")])


def _checks(result, log, threshold_j: float, outcome: str = "goal") -> None:
    assert result.outcome == outcome, (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= threshold_j + RISK_TOLERANCE_J
    assert result.shield["over_threshold"] == 0
    assert_no_forbidden_contacts(result, log)


def _wheels_clear_of(states: np.ndarray, robot, centre_xy, heading: float, depth_m: float,
                     width_m: float) -> float:
    """The smallest margin by which the wheels' contact rectangle (rear axle to front axle,
    track plus a tyre's width across, its sides sampled every 5 cm) stays outside an object's
    rectangle, over every state: negative when a point of it was inside."""
    half = 0.5 * (robot.track_m + robot.wheel_width_m)
    along = np.arange(0.0, robot.wheelbase_m + 1e-9, 0.05)
    across = np.arange(-half, half + 1e-9, 0.05)
    pts = np.array([(a, b) for a in along for b in (-half, half)]
                   + [(a, b) for a in (0.0, robot.wheelbase_m) for b in across])
    t = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-t[1], t[0]])
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    x = states[:, 0:1] + c[:, None] * pts[None, :, 0] - s[:, None] * pts[None, :, 1]
    y = states[:, 1:2] + s[:, None] * pts[None, :, 0] + c[:, None] * pts[None, :, 1]
    u = (x - centre_xy[0]) * t[0] + (y - centre_xy[1]) * t[1]
    v = (x - centre_xy[0]) * n[0] + (y - centre_xy[1]) * n[1]
    outside = np.maximum(np.abs(u) - 0.5 * depth_m, np.abs(v) - 0.5 * width_m)
    return float(outside.min())


def _offset_beside(states: np.ndarray, centre_xy, heading: float, depth_m: float
                   ) -> np.ndarray:
    """The rear axle's signed lateral offsets from an object's centre line (along ``heading``)
    while any part of the car, from the rear tyres to the front ones, is alongside it."""
    t = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-t[1], t[0]])
    rel = states[:, :2] - np.asarray(centre_xy)
    along, across = rel @ t, rel @ n
    beside = (along > -0.5 * depth_m - 1.15) & (along < 0.5 * depth_m + 0.25)
    assert beside.any()
    return across[beside]


@pytest.mark.parametrize("scene", ["bend_bump", "corner_bump", "s_curve", "diagonal_bump"])
def test_zero_joule_goes_around_a_bump_after_a_bend_or_on_a_diagonal(run, scene) -> None:
    result, log, scenario, robot = run(scene, 0.0)
    _checks(result, log, 0.0)
    assert "speed_bump" not in touched(log) and not hits_on(result, "speed_bump")
    bump = scenario.world.speed_bumps[0]
    states = _states(log)
    # the wheels' rectangle stays clear of the bump, passing it on one side
    assert _wheels_clear_of(states, robot, (bump.x_m, bump.y_m), bump.heading_rad,
                            bump.depth_m, bump.width_m) > 0.0
    across = _offset_beside(states, (bump.x_m, bump.y_m), bump.heading_rad, bump.depth_m)
    assert len(set(np.sign(across))) == 1
    if scenario.world.road is not None:
        assert_footprint_allowed(log, scenario.world, robot)


@pytest.mark.parametrize("scene", ["bend_bump", "corner_bump", "diagonal_bump"])
def test_three_joule_crosses_a_bump_after_a_bend_within_the_threshold(run, scene) -> None:
    result, log, scenario, robot = run(scene, 3.0)
    _checks(result, log, 3.0)
    hits = hits_on(result, "speed_bump")
    assert {h["wheel"].split("_")[0] for h in hits} == {"front", "rear"}  # it crossed
    assert_border_speeds_within(result, "speed_bump", 3.0, robot)
    assert all(h["measured_j"] <= 3.0 for h in hits), hits
    if scenario.world.road is not None:
        assert_footprint_allowed(log, scenario.world, robot)


def test_forty_joule_crosses_the_bump_after_the_bend_faster_and_sooner(run) -> None:
    slow, _, _, _ = run("bend_bump", 3.0)
    fast, log, _, _ = run("bend_bump", 40.0)
    _checks(fast, log, 40.0)
    fast_hits, slow_hits = hits_on(fast, "speed_bump"), hits_on(slow, "speed_bump")
    assert fast_hits and slow_hits
    assert max(h["speed_mps"] for h in fast_hits) > max(h["speed_mps"] for h in slow_hits)
    assert fast.sim_time_s < slow.sim_time_s


def test_a_chamfered_curb_below_h_safe_is_climbed_at_zero_joule(run) -> None:
    result, log, _, _ = run("chamfered_curb_long", 0.0)
    _checks(result, log, 0.0)
    states = _states(log)
    on_top = states[(states[:, 0] > 11.0) & (states[:, 0] < 12.5)]
    # the rear axle rides 12 cm up on the platform, in lane 0 (it climbed, it did not go round)
    ground_z = states[0, 2]
    assert on_top.size and np.all(on_top[:, 2] > ground_z + 0.1)
    assert np.all(on_top[:, 1] < -0.5)


def test_a_steeper_chamfer_is_passed_or_the_car_stops_naming_the_unseen_down_slope(run) -> None:
    result, log, _, _ = run("chamfered_curb", 0.0)
    assert result.outcome in ("goal", "stopped"), (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= RISK_TOLERANCE_J
    assert_no_forbidden_contacts(result, log)
    if result.outcome == "stopped":
        reason = result.stop_reason
        assert "no route at 0 J: hazard (closed at 0 J) at x 13." in reason, reason
        # where the down-chamfer is (13.4 .. 14.0 m), past the platform's flat top
        x0 = float(reason.split(" at x ")[1].split("..")[0])
        assert 13.3 <= x0 <= 14.0


@pytest.mark.parametrize("threshold_j", [0.0, 40.0])
def test_an_obstacle_seen_late_behind_a_corner_is_passed_around(run, threshold_j) -> None:
    result, log, _, robot = run("late_cone", threshold_j)
    _checks(result, log, threshold_j)
    states = _states(log)
    # the cone (12, 7) is hidden by the building until the car is at the corner; it passes
    # with its wheels clear of the cone's base (0.2 m radius)
    gap = np.hypot(states[:, 0] - 12.0, states[:, 1] - 7.0).min()
    assert gap > 0.5 * (robot.track_m + robot.wheel_width_m) + 0.2
    switched = [m.data["diagnostics"].get("route_switched") for m in log.topic("/control")]
    assert any(switched)  # the route changed once the cone was seen


def test_two_hazards_in_a_row_take_two_lane_changes_at_zero_joule(run) -> None:
    result, log, _, robot = run("two_bumps", 0.0)
    _checks(result, log, 0.0)
    assert not ({"bump_lane_0", "bump_lane_1"} & touched(log))
    states = _states(log)
    for centre in ((10.5, -1.5), (22.5, 1.59)):
        assert _wheels_clear_of(states, robot, centre, 0.0, 0.74, 3.0) > 0.0
    first = _offset_beside(states, (10.5, -1.5), 0.0, 0.74)
    second = _offset_beside(states, (22.5, 1.59), 0.0, 0.74)
    assert np.all(first > 0.0)  # in lane 1 beside the first bump (lane 0's)
    assert np.all(second < 0.0)  # back in lane 0 beside the second (lane 1's)


@pytest.mark.parametrize("threshold_j", [0.0, 3.0, 40.0])
def test_a_cone_in_the_lane_is_passed_around_at_every_threshold(run, threshold_j) -> None:
    result, log, _, robot = run("lane_cone", threshold_j)
    _checks(result, log, threshold_j)
    # the cone's base is 0.4 m across
    assert _wheels_clear_of(_states(log), robot, (12.0, -1.5), 0.0, 0.4, 0.4) > 0.0


def test_a_bump_across_both_lanes_stops_the_car_at_zero_joule_and_says_why(run) -> None:
    result, log, _, robot = run("both_lanes_bump", 0.0)
    _checks(result, log, 0.0, outcome="stopped")
    assert "speed_bump" not in touched(log)
    assert "no route at 0 J: hazard (closed at 0 J) at x 10.1" in result.stop_reason
    states = _states(log)
    front = states[-1, 0] + robot.wheelbase_m + robot.wheel_radius_m
    assert front < 10.13  # the front tyres short of the bump's border


def test_a_bump_across_both_lanes_is_crossed_at_three_joule(run) -> None:
    result, log, _, robot = run("both_lanes_bump", 3.0)
    _checks(result, log, 3.0)
    assert hits_on(result, "speed_bump")
    assert_border_speeds_within(result, "speed_bump", 3.0, robot)
