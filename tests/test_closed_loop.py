"""The paper's speed-bump scenarios reproduced in physics (end to end), and determinism.

Each scenario is run once per module (closed loop: lidar -> mapper -> NMPC -> PyBullet car) and
its result and MCAP log are checked against what the paper shows (section VII, Fig. 2):

- 0 J: the car goes around the bump through the other lane and reaches the goal; no wheel
  touches the bump.
- 3 J: it crosses the bump slowly; every executed plan is within 3 J and the wheels reach the
  bump no faster than the analytic speed for 3 J at the bump's true border height.
- 40 J: it crosses faster than at 3 J and arrives sooner.
- Lane closed, 0 J: it stops in front of the bump, never touches it, never enters the closed
  lane.
None of the runs touches a curb, cone, pole or wall.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop, RunResult
from testbed.risk import max_speed_for_energy_mps
from testbed.robot.config import load_robot
from testbed.world import load_scenario

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
BUMP = "speed_bump"
#: physical speed tracking of the commanded speed (motor lag, pitch on the ramp)
SPEED_TOLERANCE = 0.05
#: the verifier's threshold is exact; logging rounds nothing, so only float noise is allowed
RISK_TOLERANCE_J = 1e-6


def _run(tmp_path_factory, scenario: str, risk: float, seed: int = 0, **kw) -> tuple:
    out = tmp_path_factory.mktemp("runs") / f"{scenario}-{risk}.mcap"
    options = RunOptions(scenario_path=WORLDS / f"{scenario}.toml", out_path=out,
                         risk_threshold_j=risk, seed=seed, **kw)
    result = ClosedLoop(options).run()
    return result, read_log(out)


@pytest.fixture(scope="module")
def run_0j(tmp_path_factory):
    return _run(tmp_path_factory, "speed_bump", 0.0)


@pytest.fixture(scope="module")
def run_3j(tmp_path_factory):
    return _run(tmp_path_factory, "speed_bump", 3.0)


@pytest.fixture(scope="module")
def run_40j(tmp_path_factory):
    return _run(tmp_path_factory, "speed_bump", 40.0)


@pytest.fixture(scope="module")
def run_closed(tmp_path_factory):
    return _run(tmp_path_factory, "speed_bump_lane_closed", 0.0)


def _touched(log) -> set[str]:
    """Every object any wheel touched, from the 200 Hz /wheels/contact log."""
    names = set()
    for m in log.topic("/wheels/contact"):
        names |= {w["touching"] for w in m.data["wheels"].values()}
    return names - {"", "ground"}


def _assert_no_forbidden_contacts(result: RunResult, log) -> None:
    assert result.collision is None, result.collision
    touched = _touched(log)
    assert not {n for n in touched if n.startswith(("curb", "cone", "light_pole", "building",
                                                    "sidewalk"))}, touched


def test_zero_joule_goes_around_through_the_other_lane(run_0j) -> None:
    result, log = run_0j
    assert result.outcome == "goal", result
    assert BUMP not in _touched(log)
    assert not [i for i in result.impacts if i["obstacle"] == BUMP]
    # Passing the bump (x in [10.13, 10.87] m plus the car's length) in lane 1 (y > 0).
    states = [m.data for m in log.topic("/vehicle/state")]
    abreast = [s["y_m"] for s in states if 9.0 <= s["x_m"] <= 11.5]
    assert abreast and min(abreast) > 0.0, min(abreast)
    assert result.max_predicted_risk_j <= RISK_TOLERANCE_J
    _assert_no_forbidden_contacts(result, log)


def test_three_joule_crosses_slowly_within_the_threshold(run_3j) -> None:
    result, log = run_3j
    assert result.outcome == "goal", result
    assert BUMP in _touched(log)
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks and max(risks) <= 3.0 + RISK_TOLERANCE_J
    robot = load_robot(load_scenario(WORLDS / "speed_bump.toml").robot_path)
    bump_hits = [i for i in result.impacts if i["obstacle"] == BUMP]
    assert bump_hits, result.impacts
    for hit in bump_hits:
        limit = max_speed_for_energy_mps(
            3.0, hit["height_m"], stiffness_n_per_m=robot.tyre_stiffness_n_per_m,
            mass_kg=robot.mass_kg, wheel_radius_m=robot.wheel_radius_m,
        )
        assert hit["speed_mps"] <= limit * (1 + SPEED_TOLERANCE), (hit, limit)
    assert result.obstacle_speeds_mps[BUMP] < 0.9  # "slowly": well below v_max = 1.5 m/s
    _assert_no_forbidden_contacts(result, log)


def test_forty_joule_crosses_faster_and_arrives_sooner(run_3j, run_40j) -> None:
    slow, _ = run_3j
    fast, log = run_40j
    assert fast.outcome == "goal", fast
    assert BUMP in _touched(log)
    assert fast.obstacle_speeds_mps[BUMP] > slow.obstacle_speeds_mps[BUMP]
    assert fast.sim_time_s < slow.sim_time_s
    assert fast.max_predicted_risk_j <= 40.0 + RISK_TOLERANCE_J
    _assert_no_forbidden_contacts(fast, log)


def test_closed_lane_at_zero_joule_stops_in_front_of_the_bump(run_closed) -> None:
    result, log = run_closed
    assert result.outcome == "stopped", result
    assert BUMP not in _touched(log)
    scenario = load_scenario(WORLDS / "speed_bump_lane_closed.toml")
    robot = load_robot(scenario.robot_path)
    states = [m.data for m in log.topic("/vehicle/state")]
    # The car's whole footprint (wheel contact rectangle) stays out of the closed lane.
    half = 0.5 * (robot.track_m + robot.wheel_width_m)
    for s in states:
        c, si = math.cos(s["yaw_rad"]), math.sin(s["yaw_rad"])
        for dx in (0.0, robot.wheelbase_m):
            for dy in (-half, half):
                x = s["x_m"] + c * dx - si * dy
                y = s["y_m"] + si * dx + c * dy
                assert not scenario.world.forbidden_mask(np.array([x]), np.array([y]))[0], s
    final_x = states[-1]["x_m"] + robot.wheelbase_m + robot.wheel_radius_m
    assert final_x < 10.13  # the front of the front wheels is short of the bump's border
    _assert_no_forbidden_contacts(result, log)


def test_same_seed_gives_identical_state_and_control_logs(tmp_path) -> None:
    def payloads(path: Path) -> tuple[list, list]:
        log = read_log(path)
        states = [(m.time_s, m.data) for m in log.topic("/vehicle/state")]
        controls = []
        for m in log.topic("/control"):
            data = dict(m.data)
            data.pop("solve_ms")  # wall-clock time: the only field allowed to differ
            controls.append((m.time_s, data))
        return states, controls

    runs = []
    for k in range(2):
        out = tmp_path / f"det{k}.mcap"
        ClosedLoop(RunOptions(scenario_path=WORLDS / "speed_bump.toml", out_path=out,
                              risk_threshold_j=3.0, seed=11, duration_s=6.0)).run()
        runs.append(payloads(out))
    assert len(runs[0][0]) == 301 and len(runs[0][1]) == 61
    assert runs[0] == runs[1]
    # and the seed is recorded in the log
    assert read_log(tmp_path / "det0.mcap").metadata_json("run")["seed"] == 11
