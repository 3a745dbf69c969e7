"""The paper's scenarios, closed in physics: lidar -> mapper -> NMPC -> PyBullet car.

Each scenario runs once per module, to its end (goal, stopped for good, or the scenario's
40 s timeout), and is checked against the paper's outcomes (section VII):

- 0 J: reaches the goal through the other lane (lane 1, y > 0) and no wheel ever touches the
  bump; every executed plan has E[r] = 0;
- 3 J: reaches the goal over the bump; every executed plan has an exact E[r] within 3 J; every
  wheel meets the bump's borders no faster than the analytic speed for 3 J at the border height
  it met (5 % for speed tracking), and the tyre energy it measures is within the threshold;
- 40 J: reaches the goal over the bump, meets it faster than at 3 J and arrives sooner;
- lane closed, 0 J: stops for good in front of the bump, never touches it, and the footprint
  never enters the closed lane;
- the 12 cm curb step at 3 J: the planner allows the step at <= 0.41 m/s, every impact within
  3 J. At that speed the rear (driven) wheels climb the step at the limit of the 60 N m drive's
  grip: depending on the angle the car meets it at, the run stalls there ("stopped", stalled)
  or climbs and reaches the goal. Both were seen after small planner changes, so the outcome
  is asserted to be one of the two, and the numbers are asserted either way.
In none of them does any part of the car touch a curb, cone, pole or wall.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from run_checks import (
    RISK_TOLERANCE_J,
    assert_border_speeds_within,
    assert_footprint_allowed,
    assert_no_forbidden_contacts,
    hits_on,
    touched,
)

from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop, RunResult
from testbed.robot.config import load_robot
from testbed.world import load_scenario

pytestmark = pytest.mark.slow  # closed-loop runs: `pytest -m "not slow"` skips them

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
BUMP = "speed_bump"


def _run(tmp_path_factory, scenario: str, risk: float, seed: int = 0, **kw) -> tuple:
    out = tmp_path_factory.mktemp("runs") / f"{scenario}-{risk}.mcap"
    options = RunOptions(scenario_path=WORLDS / f"{scenario}.toml", out_path=out,
                         risk_threshold_j=risk, seed=seed, log_points_every=0, **kw)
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
def run_curb_3j(tmp_path_factory):
    return _run(tmp_path_factory, "curb", 3.0)


@pytest.fixture(scope="module")
def run_closed(tmp_path_factory):
    return _run(tmp_path_factory, "speed_bump_lane_closed", 0.0)


def _touched(log) -> set[str]:
    return touched(log)


def _assert_no_forbidden_contacts(result: RunResult, log) -> None:
    assert_no_forbidden_contacts(result, log)


def _bump_hits(result: RunResult) -> list[dict]:
    return hits_on(result, BUMP)


def _assert_border_speeds_within(result: RunResult, threshold_j: float) -> None:
    robot = load_robot(load_scenario(WORLDS / "speed_bump.toml").robot_path)
    assert_border_speeds_within(result, BUMP, threshold_j, robot)


def test_zero_joule_goes_around_the_bump_through_the_other_lane(run_0j) -> None:
    result, log = run_0j
    assert result.outcome == "goal", result
    assert BUMP not in _touched(log)
    assert not _bump_hits(result)
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks and max(risks) <= RISK_TOLERANCE_J
    states = [m.data for m in log.topic("/vehicle/state")]
    # alongside the bump (x 10.13-10.87 m) the rear axle is in lane 1 (y > 0)
    beside = [s for s in states if 10.0 <= s["x_m"] <= 11.0]
    assert beside and min(s["y_m"] for s in beside) > 0.0
    assert abs(states[-1]["y_m"] - (-1.5)) < 0.5  # and back on the reference at the goal
    _assert_no_forbidden_contacts(result, log)


def test_three_joule_crosses_the_bump_slowly_within_the_threshold(run_3j) -> None:
    result, log = run_3j
    assert result.outcome == "goal", result
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks and max(risks) <= 3.0 + RISK_TOLERANCE_J
    hits = _bump_hits(result)
    assert {h["wheel"].split("_")[0] for h in hits} == {"front", "rear"}  # it crossed
    _assert_border_speeds_within(result, 3.0)
    for hit in hits:
        assert hit["measured_j"] <= 3.0, hit
    _assert_no_forbidden_contacts(result, log)


def test_the_run_reports_the_percentiles_of_the_logged_controller_steps(run_3j) -> None:
    result, log = run_3j
    ms = np.array([m.data["solve_ms"] for m in log.topic("/control")])
    stats = result.controller_step_ms
    assert stats["n"] == ms.size > 200  # one per control period of the ~25 s run
    assert stats["p50"] == pytest.approx(np.percentile(ms, 50), rel=1e-12)
    assert stats["p99"] == pytest.approx(np.percentile(ms, 99), rel=1e-12)
    assert stats["max"] == ms.max() and stats["mean"] == pytest.approx(ms.mean(), rel=1e-12)
    assert result.to_json()["controller_step_ms"] == stats
    shield_ms = np.array([m.data["shield_ms"] for m in log.topic("/control")])
    assert result.shield_ms["p50"] == pytest.approx(np.percentile(shield_ms, 50), rel=1e-12)


@pytest.mark.parametrize("name", ["run_0j", "run_3j", "run_40j", "run_closed", "run_curb_3j"])
def test_the_shield_agrees_with_the_nmpcs_own_verification(name, request) -> None:
    # the NMPC verifies its plans with the same exact model on the same view of the map: the
    # shield around it re-checks every command and never has to step in
    result, log = request.getfixturevalue(name)
    assert result.shield["checked"] == log.counts["/control"] > 0
    assert result.shield["rejected"] == result.shield["faults"] == 0, result.shield
    assert result.shield["over_threshold"] == 0
    verdicts = {m.data["shield"] for m in log.topic("/control")}
    assert verdicts <= {"passed", "fallback"}
    # a fallback happens only where the NMPC itself found no verified plan
    for m in log.topic("/control"):
        if m.data["shield"] == "fallback":
            assert m.data["rejected"].startswith("no command"), m.data
    assert result.controller["name"] == "nmpc"
    assert log.metadata_json("run")["controller"]["target"].endswith(":NMPCController")


def test_forty_joule_crosses_faster_and_arrives_sooner(run_3j, run_40j) -> None:
    slow, _ = run_3j
    result, log = run_40j
    assert result.outcome == "goal", result
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks and max(risks) <= 40.0 + RISK_TOLERANCE_J
    _assert_border_speeds_within(result, 40.0)
    fast_hits, slow_hits = _bump_hits(result), _bump_hits(slow)
    assert fast_hits and slow_hits
    assert max(h["speed_mps"] for h in fast_hits) > max(h["speed_mps"] for h in slow_hits)
    assert result.sim_time_s < slow.sim_time_s
    _assert_no_forbidden_contacts(result, log)


def test_closed_lane_at_zero_joule_keeps_out_of_the_lane_and_off_the_bump(run_closed) -> None:
    result, log = run_closed
    assert result.outcome in ("stopped", "timeout"), result
    assert BUMP not in _touched(log)
    scenario = load_scenario(WORLDS / "speed_bump_lane_closed.toml")
    robot = load_robot(scenario.robot_path)
    states = [m.data for m in log.topic("/vehicle/state")]
    # The car's whole footprint (wheel contact rectangle) stays out of the closed lane.
    assert_footprint_allowed(log, scenario.world, robot)
    final_x = states[-1]["x_m"] + robot.wheelbase_m + robot.wheel_radius_m
    assert final_x < 10.13  # the front of the front wheels is short of the bump's border
    assert result.stop_reason is not None and result.stop_reason.startswith("at rest")
    _assert_no_forbidden_contacts(result, log)


def test_curb_at_three_joules_climbs_or_stalls_within_the_threshold(run_curb_3j) -> None:
    result, log = run_curb_3j
    assert result.outcome in ("goal", "stopped"), result
    if result.outcome == "stopped":
        assert result.stop_reason is not None and result.stop_reason.startswith("stalled")
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks and max(risks) <= 3.0 + RISK_TOLERANCE_J
    hits = [i for i in result.impacts if i["obstacle"] == "curb_step"]
    assert hits and max(h["measured_j"] for h in hits) <= 3.0, hits
    assert result.collision is None


def _messages(path: Path) -> dict[str, list]:
    """Every message of a log as (log time, payload bytes) per topic, in file order; /control
    without its wall-clock times (the only fields allowed to differ between two runs: the
    step's and the shield's, and the diagnostics' ``*_ms``)."""
    with path.open("rb") as fh:
        per_topic: dict[str, list] = {}
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            data = message.data
            if channel.topic == "/control":
                payload = json.loads(data)
                del payload["solve_ms"], payload["shield_ms"]
                payload["diagnostics"] = {k: v for k, v in payload["diagnostics"].items()
                                          if not k.endswith("_ms")}
                data = payload
            per_topic.setdefault(channel.topic, []).append((message.log_time, data))
    return per_topic


def test_same_seed_gives_identical_logs_whether_recorded_in_a_process_or_inline(
    tmp_path,
) -> None:
    # 9 s: past the four wheels' impacts on the bump (6.5 and 8.6 s), so /impacts is compared
    logs = []
    for k, worker in enumerate(("process", "inline")):
        out = tmp_path / f"det{k}.mcap"
        result = ClosedLoop(RunOptions(
            scenario_path=WORLDS / "speed_bump.toml", out_path=out, risk_threshold_j=3.0,
            seed=11, duration_s=9.0, worker=worker,
        )).run()
        logs.append(_messages(out))
    assert len(logs[0]["/vehicle/state"]) == 451 and len(logs[0]["/control"]) == 91
    assert len(logs[0]["/impacts"]) == len(result.impacts) == 4
    assert sorted(logs[0]) == sorted(logs[1])
    for topic in logs[0]:
        assert logs[0][topic] == logs[1][topic], topic
    assert read_log(tmp_path / "det0.mcap").metadata_json("run")["seed"] == 11


def test_pybullet_lidar_scans_are_cast_in_the_loop_and_mapped_by_the_worker(tmp_path) -> None:
    # the PyBullet backend needs the physics client: the loop casts, the worker maps and logs
    out = tmp_path / "pybullet.mcap"
    result = ClosedLoop(RunOptions(
        scenario_path=WORLDS / "speed_bump.toml", out_path=out, risk_threshold_j=3.0,
        duration_s=1.0, lidar_backend="pybullet",
    )).run()
    assert result.outcome == "timeout" and result.error is None
    log = read_log(out)
    assert log.counts["/lidar/points"] == 11 and log.counts["/control"] == 11  # t = 0 ... 1 s
    assert log.counts["/map/lambda"] == 3  # t = 0, 0.5 and 1 s
    # the car drives off: the planner had maps to plan on
    assert log.topic("/vehicle/state")[-1].data["speed_mps"] > 0.3
    assert set(result.worker_busy_s) == {"recorder", "mapping", "logging", "lidar"}
