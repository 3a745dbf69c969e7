"""Controllers other than the NMPC in the physics loop, with and without the shield.

The paper's scene (worlds/speed_bump.toml): the 9 cm bump's 6 cm near border at x = 10.13 m
lies across the reference lane, 10 m ahead of the start. At 3 J the analytic speed for a 6 cm
border is 0.53 m/s (r = 1/2 m v^2 cos^2 Psi, m = 50 kg, R = 0.25 m).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from testbed.control import kinematics
from testbed.control.api import Command, Observation, Plan, RunContext
from testbed.controllers import build
from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop
from testbed.risk import max_speed_for_energy_mps
from testbed.robot.config import load_robot
from testbed.world import load_scenario

pytestmark = pytest.mark.slow  # closed-loop runs: `pytest -m "not slow"` skips them

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
SCENE = WORLDS / "speed_bump.toml"
BUMP = "speed_bump"
#: physical speed tracking of the commanded speed (motor lag, pitch on the ramp)
SPEED_TOLERANCE = 0.05
ROBOT = load_robot(load_scenario(SCENE).robot_path)


def _run(tmp_path: Path, risk: float, controller=None, name: str = "nmpc", **kw):
    out = tmp_path / f"{name}-{risk:g}-{'bare' if kw.get('shield') is False else 'shield'}.mcap"
    options = RunOptions(scenario_path=SCENE, out_path=out, risk_threshold_j=risk,
                         log_points_every=0, controller=name, **kw)
    result = ClosedLoop(options, controller=controller).run()
    return result, read_log(out)


def _limit(threshold_j: float, height_m: float) -> float:
    return float(max_speed_for_energy_mps(
        threshold_j, height_m, stiffness_n_per_m=ROBOT.tyre_stiffness_n_per_m,
        mass_kg=ROBOT.mass_kg, wheel_radius_m=ROBOT.wheel_radius_m))


class LaneFollower:
    """A test's own controller: holds the reference lane at a fixed speed, with a plan."""

    def __init__(self, speed_mps: float) -> None:
        self.speed_mps = speed_mps

    def reset(self, context: RunContext) -> None:
        self.wheelbase_m = context.robot.wheelbase_m
        self.dt_s = context.control_period_s

    def step(self, observation: Observation) -> Command:
        x, y, yaw = observation.pose_xy_yaw
        lane_y = float(observation.reference_xy[0, 1])
        gx, gy = observation.goal_xy
        speed = 0.0 if math.hypot(gx - x, gy - y) < observation.goal_tolerance_m else \
            self.speed_mps
        steer = float(np.clip(-0.8 * (y - lane_y) - 1.5 * yaw, -0.19, 0.19))
        controls = np.tile([speed, steer], (30, 1))
        poses = kinematics.rollout(observation.pose_xy_yaw, controls, self.dt_s,
                                   self.wheelbase_m)
        return Command(speed, steer, Plan(controls[:, 0], controls[:, 1], self.dt_s, poses))


def test_a_controller_of_ones_own_reaches_the_goal_through_the_api(tmp_path) -> None:
    # 1 m/s over the bump: each 6 cm border hit is r = 10.6 J, the plans' E[r] within 40 J
    result, log = _run(tmp_path, 40.0, LaneFollower(1.0), name="test")
    assert result.outcome == "goal", result
    assert result.controller["target"].endswith(":LaneFollower")
    assert result.shield["fallbacks"] == 0 and result.max_predicted_risk_j <= 40.0
    assert log.metadata_json("run")["controller"]["name"] == "LaneFollower"


@pytest.fixture(scope="module")
def reckless(tmp_path_factory):
    """Shipped pure pursuit at full speed (1.5 m/s) into the bump at 3 J, shielded and bare."""
    tmp = tmp_path_factory.mktemp("reckless")
    opts = {"speed_mps": 1.5}
    shielded = _run(tmp, 3.0, build("pure-pursuit", opts)[0], name="pure-pursuit",
                    duration_s=14.0)
    bare = _run(tmp, 3.0, build("pure-pursuit", opts)[0], name="pure-pursuit", shield=False,
                duration_s=10.0)
    return shielded, bare


def test_the_shield_keeps_a_reckless_controller_within_the_threshold(reckless) -> None:
    (result, log), _ = reckless
    controls = [m.data for m in log.topic("/control")]
    assert max(c["predicted_risk_j"] for c in controls) <= 3.0 + 1e-9
    assert result.shield["over_threshold"] == 0 and result.shield["fallbacks"] > 0
    fallbacks = [c for c in controls if c["shield"] == "fallback"]
    # before the first scans the road ahead is unknown; then the bump is over 3 J at 1.5 m/s
    assert all("over the threshold" in c["rejected"] or "unknown" in c["rejected"]
               for c in fallbacks)
    assert any("over the threshold" in c["rejected"] for c in fallbacks)
    assert all(c["controller_speed_mps"] == 1.5 for c in fallbacks)
    # the shield brings the car to rest in front of the bump: no tyre ever meets it
    assert result.outcome == "stopped" and BUMP not in result.obstacle_speeds_mps, result
    assert not [i for i in result.impacts if i["obstacle"] == BUMP]


def test_without_the_shield_the_reckless_controller_hits_the_bump_at_full_speed(reckless
                                                                                ) -> None:
    _, (result, log) = reckless
    assert result.shield["enabled"] is False and result.shield["fallbacks"] == 0
    assert result.shield["over_threshold"] > 0  # the executed plans were over 3 J
    assert result.max_predicted_risk_j > 3.0
    hits = [i for i in result.impacts if i["obstacle"] == BUMP]
    # pure pursuit crosses at its constant speed: the front tyres meet the near border at it
    front = [h for h in hits if h["wheel"].startswith("front")][:2]
    assert len(front) == 2
    for h in front:
        assert h["speed_mps"] == pytest.approx(1.5, rel=SPEED_TOLERANCE), h
    assert hits and max(h["measured_j"] for h in hits) > 3.0
    assert all(h["speed_mps"] > _limit(3.0, h["height_m"]) for h in hits)
    assert {m.data["shield"] for m in log.topic("/control")} <= {"bare", "passed"}


@pytest.mark.parametrize("shield", [False, True])
def test_speed_cap_crosses_at_most_at_the_analytic_speed(tmp_path, shield) -> None:
    # bare: the heuristic itself; shielded: its plans as the shield let them through
    result, log = _run(tmp_path, 3.0, build("speed-cap")[0], name="speed-cap", shield=shield)
    assert result.outcome == "goal", result
    hits = [i for i in result.impacts if i["obstacle"] == BUMP]
    assert {h["wheel"].split("_")[0] for h in hits} == {"front", "rear"}  # it crossed
    for hit in hits:
        assert hit["speed_mps"] <= _limit(3.0, hit["height_m"]) * (1 + SPEED_TOLERANCE), hit
        assert hit["measured_j"] <= 3.0, hit
    caps = {m.data["diagnostics"].get("cap_mps") for m in log.topic("/control")} - {None}
    assert caps and max(caps) <= _limit(3.0, 0.05) * 0.9 + 1e-9  # 0.9 x the analytic speed
    if shield:
        assert result.max_predicted_risk_j <= 3.0 and result.shield["over_threshold"] == 0


class _Faulty:
    """Drives at 1 m/s along x for ``good_steps`` steps, then fails as ``how`` says."""

    def __init__(self, how: str, good_steps: int = 15) -> None:
        self.how, self.good_steps, self.n = how, good_steps, 0

    def reset(self, context: RunContext) -> None:
        self.n = 0

    def step(self, observation: Observation) -> Command:
        self.n += 1
        if self.n <= self.good_steps:
            return Command(1.0, 0.0, Plan(np.full(30, 1.0), np.zeros(30), 0.1))
        if self.how == "raise":
            raise RuntimeError("planner exploded")
        return Command(math.nan, 0.0)


@pytest.mark.parametrize("how, fault", [("raise", "planner exploded"), ("nan", "not finite")])
def test_a_controller_that_fails_is_a_logged_fault_and_the_shield_stops_the_car(
        tmp_path, how, fault) -> None:
    result, log = _run(tmp_path, 3.0, _Faulty(how), name=how, stop_patience_s=1.0,
                       duration_s=12.0)
    assert result.error is None and result.outcome == "stopped", result
    assert fault in result.stop_reason
    assert result.shield["faults"] > 0 and result.max_predicted_risk_j <= 3.0
    controls = [m.data for m in log.topic("/control")]
    faulty = [c for c in controls if c["fault"]]
    assert faulty and all(fault in c["fault"] for c in faulty)
    assert all(c["shield"] == "fallback" for c in faulty)
    events = [m.data for m in log.topic("/run/events") if m.data["kind"] == "controller fault"]
    assert len(events) == len(faulty)
    # the first fault walks along the last verified plan, and the car comes to rest
    assert faulty[0]["fallback"].startswith("last plan shifted")
    assert log.topic("/vehicle/state")[-1].data["speed_mps"] < 0.05
    assert log.metadata_json("result")["outcome"] == "stopped"


@pytest.mark.parametrize("how, fault", [("raise", "planner exploded"), ("nan", "not finite")])
def test_without_the_shield_a_failing_controller_is_stopped_at_once(tmp_path, how, fault
                                                                    ) -> None:
    # bare, a fault can only be a stop (nothing else can be sent to the car): no walk along
    # the last plan, the car commanded to rest from the first faulty step
    result, log = _run(tmp_path, 3.0, _Faulty(how), name=how, stop_patience_s=1.0,
                       duration_s=12.0, shield=False)
    assert result.error is None and result.outcome == "stopped", result
    assert result.shield["faults"] > 0 and result.shield["fallbacks"] == 0
    faulty = [m.data for m in log.topic("/control") if m.data["fault"]]
    assert faulty and all(fault in c["fault"] and c["shield"] == "bare" for c in faulty)
    assert all(c["speed_cmd_mps"] == 0.0 and c["fallback"].startswith("stop here")
               for c in faulty)
