"""The exact-risk shield on synthetic maps (no physics): what passes, what is replaced, by what.

The map is tests/nmpc_scene.py's road: an 8 m x 40 m known map with a 7 cm hazardous border
(lambda 1941 per m^2) across the road at x = 15 m; the paper's car.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from nmpc_scene import CAR, REF, road_map

from testbed.control import kinematics
from testbed.control.api import Command, Controller, Observation, Plan
from testbed.control.shield import STOP, Shield, ShieldConfig
from testbed.control.verify import plan_footprint, start_risk, verify_plan
from testbed.risk.energy import WheelModel

DT = 0.1


def _obs(pose, snap, thr: float, forbidden=None, executed=None) -> Observation:
    return Observation(
        time_s=0.0, step=0, pose_xy_yaw=tuple(pose), speed_mps=0.0, steer_rad=0.0, map=snap,
        forbidden=forbidden, reference_xy=REF, goal_xy=(39.0, 4.0), goal_tolerance_m=0.5,
        risk_threshold_j=thr, robot=CAR, executed=executed)


def _straight(speed: float, n: int = 30) -> Plan:
    return Plan(np.full(n, speed), np.zeros(n), DT)


def _exact(snap, pose, plan: Plan) -> float:
    """The exact E[r] of the plan's rollout, computed here without the shield."""
    fp = plan_footprint(CAR, 0.2)
    poses = kinematics.rollout(pose, plan.controls, plan.dt_s, CAR.wheelbase_m)
    exempt, _ = start_risk(snap, np.asarray(pose, float), fp)
    return verify_plan(snap, poses, plan.speeds_mps, 1e9, WheelModel.from_robot(CAR), fp,
                       None, exempt).exact_risk_j


def test_a_plan_within_the_threshold_passes_and_is_executed_as_commanded() -> None:
    snap = road_map()
    pose = (13.5, 4.0, 0.0)
    plan = _straight(0.3)
    risk = _exact(snap, pose, plan)
    assert 0.0 < risk < 3.0  # it crosses the border, slowly
    d = Shield(CAR).decide(_obs(pose, snap, 3.0), Command(0.3, 0.0, plan))
    assert d.verdict == "passed" and d.reason is None and d.fallback is None
    assert (d.speed_mps, d.steer_rad) == (0.3, 0.0)
    assert d.exact_risk_j == pytest.approx(risk, abs=1e-12)
    np.testing.assert_array_equal(
        d.executed.poses_xy_yaw, kinematics.rollout(pose, plan.controls, DT, CAR.wheelbase_m))


def test_a_plan_over_the_threshold_is_cut_to_its_longest_verified_prefix() -> None:
    snap = road_map()
    pose = (11.0, 4.0, 0.0)
    fast = _straight(1.5)
    assert _exact(snap, pose, fast) > 3.0
    d = Shield(CAR).decide(_obs(pose, snap, 3.0), Command(1.5, 0.0, fast))
    assert d.verdict == "fallback" and "over the threshold" in d.reason
    assert d.fallback.startswith("command, stopping after ")
    keep = int(d.fallback.split()[3])
    # then braking at 2 m/s^2: 0.2 m/s less each period, to rest
    braking = np.r_[np.full(keep, 1.5), np.maximum(1.5 - 0.2 * np.arange(1, 9), 0.0)]
    np.testing.assert_allclose(d.executed.speeds_mps, braking, rtol=0, atol=1e-12)
    assert d.speed_mps == 1.5 and d.exact_risk_j <= 3.0
    # the longest: one period more is over the threshold
    longer = Plan(np.r_[1.5, braking], np.zeros(braking.size + 1), DT)
    assert _exact(snap, pose, longer) > 3.0
    # not even one period verifies (the front tyres 5 cm short of the border): a stop
    d0 = Shield(CAR).decide(_obs((13.85, 4.0, 0.0), snap, 0.0), Command(1.5, 0.0, fast))
    assert d0.verdict == "fallback" and d0.fallback == STOP and d0.speed_mps == 0.0


def test_a_run_of_faults_walks_along_the_last_plan_to_its_stop() -> None:
    snap = road_map()
    shield = Shield(CAR)
    pose = (10.0, 4.0, 0.0)
    first = shield.decide(_obs(pose, snap, 0.0), Command(1.0, 0.0, _straight(1.0)))
    assert first.verdict == "passed"  # 3 m ahead: the front row stays short of the border
    speeds = []
    for _ in range(40):
        pose = tuple(shield._last.poses_xy_yaw[1])
        d = shield.decide(_obs(pose, snap, 0.0), Command.none("lost"))
        assert d.verdict == "fallback" and d.exact_risk_j == 0.0
        speeds.append(d.speed_mps)
    # the car keeps to the verified plan, one period less each step, then brakes at 2 m/s^2
    # (0.2 m/s a period) and stops short of the border
    assert speeds[:29] == [1.0] * 29
    np.testing.assert_allclose(speeds[29:34], [0.8, 0.6, 0.4, 0.2, 0.0], atol=1e-12)
    assert speeds[34:] == [0.0] * 6
    assert pose[0] + CAR.wheelbase_m + 0.2 < 15.0


def test_a_command_without_a_plan_is_checked_held_over_the_horizon() -> None:
    snap = road_map()
    shield = Shield(CAR, ShieldConfig(horizon_steps=30))
    # 1 m/s held for 3 s reaches 3 m ahead: from 10.5 m the front row stays short of 15 m
    ok = shield.decide(_obs((10.5, 4.0, 0.0), snap, 0.0), Command(1.0, 0.0))
    assert ok.verdict == "passed" and ok.executed.steps == 30
    np.testing.assert_array_equal(ok.executed.speeds_mps, np.full(30, 1.0))
    # from 11.5 m the held command sweeps the border: rejected at 0 J
    bad = Shield(CAR).decide(_obs((11.5, 4.0, 0.0), snap, 0.0), Command(1.0, 0.0))
    assert bad.verdict == "fallback" and "over the threshold" in bad.reason


def test_unknown_and_forbidden_cells_are_refused() -> None:
    snap = road_map(hazard=False)
    known = snap.known.copy()
    known[:, 200:] = False  # x >= 20 m never observed
    unknown = snap.derive(known=known)
    d = Shield(CAR).decide(_obs((16.0, 4.0, 0.0), unknown, 40.0), Command(1.5, 0.0,
                                                                          _straight(1.5)))
    assert d.verdict == "fallback" and "unknown" in d.reason
    forbidden = np.zeros(snap.shape, bool)
    forbidden[:, 180:] = True
    d = Shield(CAR).decide(_obs((14.0, 4.0, 0.0), snap, 40.0, forbidden),
                           Command(1.5, 0.0, _straight(1.5)))
    assert d.verdict == "fallback" and "forbidden" in d.reason


@pytest.mark.parametrize("command, fault", [
    (Command(math.nan, 0.0), "not finite"),
    (Command(1.0, 0.0, _straight(0.5)), "first control"),
    ("go", "not a Command"),
    (None, "not a Command"),
])
def test_a_faulty_command_is_a_fault_and_the_shield_drives(command, fault) -> None:
    d = Shield(CAR).decide(_obs((5.0, 4.0, 0.0), road_map(), 3.0), command)
    assert d.fault is not None and fault in d.fault
    assert d.verdict == "fallback" and d.fallback == STOP and d.speed_mps == 0.0


def test_command_none_falls_back_and_says_why() -> None:
    d = Shield(CAR).decide(_obs((5.0, 4.0, 0.0), road_map(), 3.0),
                           Command.none("solver failed"))
    assert d.fault is None and d.reason == "no command: solver failed"
    assert d.verdict == "fallback" and d.speed_mps == 0.0


def test_bare_mode_executes_the_rejected_command_and_reports_its_exact_risk() -> None:
    snap = road_map()
    pose = (12.0, 4.0, 0.0)
    fast = _straight(1.5)
    d = Shield(CAR, ShieldConfig(enabled=False)).decide(_obs(pose, snap, 3.0),
                                                        Command(1.5, 0.0, fast))
    assert d.verdict == "bare" and d.speed_mps == 1.5 and "over the threshold" in d.reason
    assert d.exact_risk_j == pytest.approx(_exact(snap, pose, fast), abs=1e-12)
    assert d.exact_risk_j > 3.0
    # a fault is still a stop: nothing else can be sent to the car
    f = Shield(CAR, ShieldConfig(enabled=False)).decide(_obs(pose, snap, 3.0),
                                                        Command(math.inf, 0.0))
    assert f.fault is not None and f.speed_mps == 0.0


def test_the_plans_own_poses_are_compared_with_their_rollout() -> None:
    plan = _straight(1.0)
    poses = kinematics.rollout((5.0, 4.0, 0.0), plan.controls, DT, CAR.wheelbase_m)
    claimed = poses.copy()
    claimed[:, 1] += 0.25  # the controller believes it drives 25 cm to the left
    d = Shield(CAR).decide(_obs((5.0, 4.0, 0.0), road_map(hazard=False), 3.0),
                           Command(1.0, 0.0, Plan(plan.speeds_mps, plan.steers_rad, DT,
                                                  claimed)))
    assert d.verdict == "passed" and d.plan_deviation_m == pytest.approx(0.25, abs=1e-12)


def test_plan_and_command_validate_their_shapes() -> None:
    with pytest.raises(ValueError, match="one length"):
        Plan(np.ones(3), np.zeros(4), DT)
    with pytest.raises(ValueError, match="N \\+ 1"):
        Plan(np.ones(3), np.zeros(3), DT, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="dt_s"):
        Plan(np.ones(3), np.zeros(3), 0.0)


def test_a_class_with_reset_and_step_is_a_controller() -> None:
    class Mine:
        def reset(self, context) -> None: ...

        def step(self, observation) -> Command:
            return Command(0.0, 0.0)

    class NotOne:
        def step(self, observation) -> Command:
            return Command(0.0, 0.0)

    assert isinstance(Mine(), Controller) and not isinstance(NotOne(), Controller)
