"""The baseline controllers ``pure-pursuit`` and ``speed-cap``: kinematic facts only.

No physics: the closed loops roll each command with the paper's kinematic model
(:func:`testbed.control.kinematics.rollout`) for one 0.1 s control period, on hand-built
observations with synthetic maps (the paper's robot: R = 0.25 m, m = 50 kg, L = 0.9 m,
track 0.6 m + 0.1 m tyres, v_max = 1.5 m/s, |delta| <= 11 deg).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from testbed.config import from_mapping
from testbed.control.api import Command, Controller, Observation, RunContext
from testbed.control.kinematics import rollout
from testbed.controllers.pure_pursuit import PurePursuit, PurePursuitConfig
from testbed.controllers.speed_cap import SpeedCap, SpeedCapConfig, max_speed_for_risk
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk.energy import WheelModel
from testbed.risk.path import Footprint, footprint_at, path_risk
from testbed.robot.config import RobotConfig

ROBOT = RobotConfig()
FOOTPRINT = Footprint.for_robot(ROBOT)
DT = 0.1
LANE_Y = 4.0
STRAIGHT = np.array([[0.0, LANE_Y], [60.0, LANE_Y]])
BUMP_X = (15.0, 15.2)  # two 0.1 m cells deep, across the lane y in [3, 5)
H_BUMP = 0.06
LAMBDA_BUMP = 1663.0  # (1/e) ln 2 * p with p = H / R = 0.24


def road(hazard: bool = True, known_bump: bool = True) -> MapSnapshot:
    """An 8 m x 40 m map of 0.1 m cells, all known and flat, with the bump row (or not)."""
    ny, nx = 80, 400
    lam, hgt = np.zeros((ny, nx)), np.zeros((ny, nx))
    known = np.ones((ny, nx), bool)
    if hazard:
        cols = slice(round(BUMP_X[0] / 0.1), round(BUMP_X[1] / 0.1))
        lam[30:50, cols] = LAMBDA_BUMP
        hgt[30:50, cols] = H_BUMP
        known[30:50, cols] = known_bump
    return MapSnapshot.synthetic(lam, hgt, resolution_m=0.1, known=known)


FLAT = road(hazard=False)


def observe(pose, snap: MapSnapshot = FLAT, ref=STRAIGHT, goal=(59.0, LANE_Y),
            threshold_j: float = 3.0, tolerance_m: float = 0.5) -> Observation:
    return Observation(
        time_s=0.0, step=0, pose_xy_yaw=tuple(float(v) for v in pose), speed_mps=0.0,
        steer_rad=0.0, map=snap, forbidden=None, reference_xy=np.asarray(ref, float),
        goal_xy=goal, goal_tolerance_m=tolerance_m, risk_threshold_j=threshold_j, robot=ROBOT)


def context() -> RunContext:
    return RunContext(robot=ROBOT, scenario=None, control_period_s=DT, lidar_period_s=DT,
                      risk_threshold_j=3.0, seed=0, rng=np.random.default_rng(0))


def drive(ctl, start, steps: int, **obs_kw) -> tuple[np.ndarray, list[Command]]:
    """The kinematic closed loop: ``(steps + 1, 3)`` poses and the ``steps`` commands."""
    ctl.reset(context())
    poses = [np.asarray(start, float)]
    commands = []
    for _ in range(steps):
        cmd = ctl.step(observe(poses[-1], **obs_kw))
        assert cmd.problem() is None
        commands.append(cmd)
        poses.append(rollout(poses[-1], [[cmd.speed_mps, cmd.steer_rad]], DT,
                             ROBOT.wheelbase_m)[1])
    return np.array(poses), commands


def analytic_speed(threshold_j: float, h: float) -> float:
    """v = sqrt(2 thr / (m cos^2 Psi)), sin Psi = (R - H) / R, written out for the test."""
    r = ROBOT.wheel_radius_m
    cos2 = 1.0 - ((r - h) / r) ** 2
    return math.sqrt(2.0 * threshold_j / (ROBOT.mass_kg * cos2))


def touches_bump(snap: MapSnapshot, pose) -> bool:
    """The risk module's footprint (both axles' rows) at ``pose`` covers a cell with
    lambda > 0."""
    return bool(np.any(footprint_at(snap, pose, FOOTPRINT).lambdas > 0))


# --- the contract -------------------------------------------------------------------------------


def test_both_are_controllers_with_versioned_validated_options():
    for cls, cfg in ((PurePursuit, PurePursuitConfig), (SpeedCap, SpeedCapConfig)):
        ctl = cls()
        assert isinstance(ctl, Controller)
        assert cls.config_class is cfg and cls.version == "1"
        info = ctl.describe()
        assert info == dataclasses.asdict(cfg())
        json.dumps(info)  # JSON values
    assert PurePursuit().describe() == {"speed_mps": None, "lookahead_m": 2.0,
                                        "horizon_steps": 30, "dt_s": 0.1}
    assert SpeedCap(SpeedCapConfig(decel_mps2=2.0)).describe()["decel_mps2"] == 2.0
    # the registry builds the options with from_mapping (TOML values)
    assert from_mapping(SpeedCapConfig, {"speed_mps": 1, "speed_factor": 0.8}) == \
        SpeedCapConfig(speed_mps=1.0, speed_factor=0.8)


@pytest.mark.parametrize(("cls", "field", "value"), [
    (PurePursuitConfig, "speed_mps", -1),
    (PurePursuitConfig, "lookahead_m", 0.0),
    (PurePursuitConfig, "horizon_steps", 0),
    (PurePursuitConfig, "dt_s", -0.1),
    (SpeedCapConfig, "speed_factor", 1.5),
    (SpeedCapConfig, "decel_mps2", 0.0),
    (SpeedCapConfig, "h_safe_m", -0.05),
])
def test_bad_options_raise_value_error_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=field) as err:
        cls(**{field: value})
    assert repr(value) in str(err.value)


def test_a_config_of_the_other_controller_is_refused():
    with pytest.raises(TypeError, match="PurePursuitConfig"):
        PurePursuit(SpeedCapConfig())  # type: ignore[arg-type]


@pytest.mark.parametrize("ctl", [PurePursuit(), SpeedCap()], ids=["pure-pursuit", "speed-cap"])
@pytest.mark.parametrize("pose", [(0.3, 4.4, 0.2), (12.0, 3.8, -0.1)])
def test_plan_first_control_is_the_command_and_poses_are_the_model_rollout(ctl, pose):
    # the second pose has the bump inside speed-cap's horizon: its speeds vary along the plan
    snap = road()
    cmd = ctl.step(observe(pose, snap))
    plan = cmd.plan
    assert plan is not None and plan.steps == 30 and plan.dt_s == 0.1
    assert (plan.speeds_mps[0], plan.steers_rad[0]) == (cmd.speed_mps, cmd.steer_rad)
    expected = rollout(pose, plan.controls, plan.dt_s, ROBOT.wheelbase_m)
    assert np.array_equal(plan.poses_xy_yaw, expected)  # exactly, float for float
    assert np.all(np.abs(plan.steers_rad) <= ROBOT.max_steer_rad)
    assert np.all((plan.speeds_mps >= 0) & (plan.speeds_mps <= ROBOT.max_speed_mps))


def test_speed_cap_plan_speeds_vary_before_the_bump():
    cmd = SpeedCap().step(observe((12.0, LANE_Y, 0.0), road()))
    v = cmd.plan.speeds_mps
    # the front row reaches the bump 2.1 m ahead: sqrt(cap^2 + 2 a 2.05) > 1.5, so it starts at
    # the cruise speed, brakes, and is at the cap on the bump
    assert v[0] == 1.5 and np.any(np.diff(v) < 0)
    assert v.min() == pytest.approx(0.9 * analytic_speed(3.0, H_BUMP), rel=1e-12)


# --- pure pursuit ---------------------------------------------------------------------------------


def test_pure_pursuit_converges_onto_a_straight_line_at_the_constant_speed():
    poses, cmds = drive(PurePursuit(PurePursuitConfig(speed_mps=1.2)), (0.0, LANE_Y + 0.5, 0.0),
                        steps=200)  # 20 s
    assert abs(poses[-1, 1] - LANE_Y) < 0.02
    assert abs(poses[-1, 2]) < 0.01
    assert all(c.speed_mps == 1.2 for c in cmds)  # exactly the constant speed
    assert poses[-1, 0] == pytest.approx(1.2 * 20.0, abs=0.1)  # it drove, not steered only
    # linearised, the lateral offset is a second-order system with omega = sqrt(2) v / l_d and
    # damping 1/sqrt(2): one overshoot of exp(-pi) = 4.3 % of 0.5 m = 2.2 cm
    overshoot = LANE_Y - poses[:, 1].min()
    assert 0.01 < overshoot < 0.03


def test_pure_pursuit_defaults_to_the_robot_speed_and_clips_faster_requests():
    assert PurePursuit().step(observe((0.0, LANE_Y, 0.0))).speed_mps == ROBOT.max_speed_mps
    fast = PurePursuit(PurePursuitConfig(speed_mps=9.0))
    assert fast.step(observe((0.0, LANE_Y, 0.0))).speed_mps == ROBOT.max_speed_mps


def test_pure_pursuit_tracks_an_arc_of_radius_8_m():
    # a polyline every 0.01 rad (chord sag 8 (1 - cos 0.005) = 0.1 mm); 1.5 m/s for 20 s = 30 m
    r, centre = 8.0, np.array([0.0, 8.0])
    th = np.arange(0.0, 1.5 * math.pi, 0.01)
    arc = np.column_stack([r * np.sin(th), r - r * np.cos(th)])
    snap = MapSnapshot.synthetic(np.zeros((10, 10)), 0.0)  # the law ignores the map
    poses, cmds = drive(PurePursuit(), (0.0, 0.0, 0.0), steps=200, snap=snap, ref=arc,
                        goal=tuple(arc[-1]))
    radial = np.hypot(poses[:, 0] - centre[0], poses[:, 1] - centre[1]) - r
    # continuous rear-axle pure pursuit has no steady-state error on a circle; the model's
    # forward-Euler step moves along the heading at the step's start, a heading lag of half a
    # step's turn, v dt / (2 R), which the law sees as an angle to its target l_d ahead: an
    # offset of about l_d v dt / (2 R) = 2 x 0.15 / 16 = 1.9 cm (outward)
    offset = 2.0 * 1.5 * DT / (2.0 * r)
    assert np.max(np.abs(radial)) < 1.2 * offset
    assert np.mean(radial[100:]) == pytest.approx(offset, rel=0.1)
    # the steady steer is the circle's: atan(L / R) = 6.42 deg (< 11 deg, unclipped)
    steady = np.array([c.steer_rad for c in cmds[50:]])
    assert np.max(np.abs(steady - math.atan(ROBOT.wheelbase_m / r))) < 0.005
    assert np.unwrap(poses[:, 2])[-1] == pytest.approx(1.5 * 20.0 / r, abs=0.02)


def test_pure_pursuit_clips_the_steering_to_the_robot_limit():
    for yaw in (math.pi / 2, -math.pi / 2):
        cmd = PurePursuit().step(observe((5.0, LANE_Y, yaw)))
        assert cmd.steer_rad == -math.copysign(ROBOT.max_steer_rad, yaw)


def test_stops_within_the_goal_tolerance():
    goal = (20.0, LANE_Y)
    for ctl in (PurePursuit(), SpeedCap()):
        cmd = ctl.step(observe((19.6, LANE_Y + 0.2, 0.0), goal=goal))  # 0.447 m < 0.5 m
        assert cmd.speed_mps == 0.0 and np.all(cmd.plan.speeds_mps == 0.0)
        poses, _ = drive(ctl, (10.0, LANE_Y, 0.0), steps=100, goal=goal)
        d = np.hypot(poses[:, 0] - goal[0], poses[:, 1] - goal[1])
        assert d[-1] <= 0.5 and np.all(poses[-5:] == poses[-1])  # stopped there
        # its plan drives up to the tolerance and stops: the last interval moves <= 0.15 m in
        plan = ctl.step(observe((18.0, LANE_Y, 0.0), goal=goal)).plan
        stopped = np.flatnonzero(plan.speeds_mps == 0.0)
        first = stopped[0]
        assert np.all(plan.speeds_mps[first:] == 0.0)
        assert 0.35 <= goal[0] - plan.poses_xy_yaw[first, 0] <= 0.5


# --- the analytic speed --------------------------------------------------------------------------


@pytest.mark.parametrize(("thr", "h", "v"), [
    (3.0, 0.07, 0.499), (40.0, 0.07, 1.823), (3.0, 0.10, 0.433), (40.0, 0.10, 1.581)])
def test_max_speed_for_risk_matches_the_check_values(thr, h, v):
    wheel = WheelModel(150_000.0, 50.0, 0.25)
    assert max_speed_for_risk(thr, h, wheel) == pytest.approx(v, abs=5e-4)  # 3 decimals given
    assert max_speed_for_risk(thr, h, ROBOT) == pytest.approx(analytic_speed(thr, h), rel=1e-12)
    # and it is the inverse: r(v, H) = thr
    assert wheel.energy_j(max_speed_for_risk(thr, h, wheel), h) == pytest.approx(thr, rel=1e-12)


def test_max_speed_for_risk_limits():
    wheel = WheelModel.from_robot(ROBOT)
    assert max_speed_for_risk(0.0, 0.06, wheel) == 0.0
    assert max_speed_for_risk(3.0, 0.0, wheel) == math.inf
    assert max_speed_for_risk(0.0, 0.0, wheel) == math.inf  # H = 0: no impact at any speed
    assert max_speed_for_risk(25.0, 0.5, wheel) == pytest.approx(1.0, rel=1e-12)  # H >= R
    with pytest.raises(ValueError):
        max_speed_for_risk(-1.0, 0.06, wheel)


# --- speed cap in front of a bump ----------------------------------------------------------------


def test_speed_cap_crosses_the_bump_at_the_capped_speed_at_3_j():
    snap = road()
    cap = 0.9 * analytic_speed(3.0, H_BUMP)  # 0.4797 m/s (analytic 0.5330 m/s)
    poses, cmds = drive(SpeedCap(), (8.0, LANE_Y, 0.0), steps=120, snap=snap, threshold_j=3.0)
    speeds = np.array([c.speed_mps for c in cmds])
    # the intervals whose end pose has a tyre row on the bump, or whose start pose has one
    on = np.array([touches_bump(snap, poses[k]) or touches_bump(snap, poses[k + 1])
                   for k in range(len(cmds))])
    assert on.any()
    assert np.all(speeds[on] <= cap + 1e-9)
    first = int(np.argmax(on))  # the interval in which the front tyres reach the bump
    assert not touches_bump(snap, poses[first])
    assert poses[first + 1, 0] + ROBOT.wheelbase_m >= BUMP_X[0]  # it is the front row
    assert speeds[first] > 0.5 * cap  # it does not crawl: at the cap (it brakes at 1 m/s^2)
    assert speeds[first] == pytest.approx(cap, rel=1e-12)
    # before it, the speeds brake from 1.5 m/s on the profile v^2 <= cap^2 + 2 a (gap left)
    gap = BUMP_X[0] - (poses[:first, 0] + ROBOT.wheelbase_m)
    assert speeds[0] == 1.5 and np.all(speeds[:first] ** 2 <= cap**2 + 2.0 * 1.0 * gap + 1e-9)
    assert poses[-1, 0] > BUMP_X[1] + 1.0  # and it crossed the bump whole
    assert np.all(np.abs(poses[:, 1] - LANE_Y) < 1e-12)  # it followed the reference
    # the exact discrete model on what it drove: no row met the bump above the capped energy
    pr = path_risk(snap, poses, speeds, ROBOT, FOOTPRINT)
    assert np.any(pr.lambdas > 0)
    assert pr.max_energy_j <= 0.81 * 3.0 + 1e-9


def test_speed_cap_stops_before_the_bump_at_0_j():
    snap = road()
    poses, cmds = drive(SpeedCap(), (8.0, LANE_Y, 0.0), steps=120, snap=snap, threshold_j=0.0)
    speeds = np.array([c.speed_mps for c in cmds])
    assert not any(touches_bump(snap, p) for p in poses)
    pr = path_risk(snap, poses, speeds, ROBOT, FOOTPRINT)
    assert not np.any(pr.lambdas > 0)  # the swept footprint never entered a hazard cell
    assert np.all(speeds[-20:] == 0.0)  # stopped, and stays stopped (never goes around)
    front = poses[-1, 0] + ROBOT.wheelbase_m
    # in front of it, not farther than the cap's approach margin (0.5 m) and a sample
    assert BUMP_X[0] - 0.15 - SpeedCapConfig().approach_m < front < BUMP_X[0]


@pytest.mark.parametrize("snap", [road(hazard=False), road(known_bump=False)],
                         ids=["no hazard", "unknown bump"])
def test_speed_cap_drives_at_the_constant_speed_without_a_known_hazard(snap):
    # unknown cells are not hazards for this heuristic
    poses, cmds = drive(SpeedCap(SpeedCapConfig(speed_mps=1.3)), (8.0, LANE_Y, 0.0), steps=80,
                        snap=snap, threshold_j=0.0)
    assert all(c.speed_mps == 1.3 for c in cmds)
    assert all(np.all(c.plan.speeds_mps == 1.3) for c in cmds)
    assert poses[-1, 0] == pytest.approx(8.0 + 1.3 * 8.0, abs=1e-9)


def test_speed_cap_ignores_hazards_below_h_safe_and_beyond_its_braking_reach():
    low = road()
    low = low.derive(height_diff_m=np.where(low.height_diff_m > 0, 0.04, 0.0))  # H < 5 cm
    assert SpeedCap().step(observe((12.0, LANE_Y, 0.0), low, threshold_j=0.0)).speed_mps == 1.5
    # reach: 1.5 m/s x 3.1 s + 1.5^2 / 2 = 5.775 m from the rear axle, + L for the front row
    far = SpeedCap().step(observe((BUMP_X[0] - 0.9 - 6.0, LANE_Y, 0.0), road(), threshold_j=0.0))
    assert far.diagnostics["hazard_ahead_m"] is None and far.speed_mps == 1.5
    near = SpeedCap().step(observe((BUMP_X[0] - 0.9 - 5.0, LANE_Y, 0.0), road(), threshold_j=0.0))
    assert near.diagnostics["hazard_ahead_m"] == pytest.approx(5.0, abs=0.051)
    assert near.diagnostics["cap_mps"] == 0.0
    # the plan brakes at 1 m/s^2 toward 0 at the bump: v^2 <= 2 a (distance left)
    assert np.all(near.plan.speeds_mps ** 2 <= 2.0 * 1.0 * 5.0 + 1e-9)
