"""A road on a hill in closed loop: the road's curbs and sidewalks and a speed bump standing on
the hill's plane (:mod:`testbed.world.placement`), H measured from the local ground
(:mod:`testbed.mapping.mapper`).

- 6 deg uphill at 0 J (worlds/slope_road.toml): the goal, no tyre on the bump or a curb, no
  executed plan with risk; at 3 J over the bump, and off it slowly (no tyre over 3 J);
- 10 deg downhill at 3 J (tests/worlds/slope_road_down.toml): the goal, every executed plan
  within 3 J, the bump met at its border's height above the hill, every wheel's measured
  energy within 3 J. The planar kinematic model neglects the grade: downhill the car brakes
  ~1.7 m/s^2 less than on the flat, so it meets the bump faster than its plan said (about
  0.7 m/s for the plan's 0.45 m/s; the README states this limit).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from run_checks import RISK_TOLERANCE_J, assert_no_forbidden_contacts, hits_on, max_predicted_risk_j

from testbed.logs.reader import read_log
from testbed.loop.config import RunOptions
from testbed.loop.runner import ClosedLoop

pytestmark = pytest.mark.slow  # closed-loop runs

ROOT = Path(__file__).resolve().parents[1]
BORDER_M = 0.06  # the bump's border above the hill


def _run(tmp_path: Path, scenario: Path, threshold_j: float):
    out = tmp_path / f"{scenario.stem}.mcap"
    result = ClosedLoop(RunOptions(scenario_path=scenario, out_path=out,
                                   risk_threshold_j=threshold_j, log_points_every=0)).run()
    return result, read_log(out)


def test_uphill_at_zero_joule_the_car_goes_round_the_bump(tmp_path) -> None:
    result, log = _run(tmp_path, ROOT / "worlds" / "slope_road.toml", 0.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= RISK_TOLERANCE_J
    assert_no_forbidden_contacts(result, log)
    assert not hits_on(result, "speed_bump")


def test_uphill_at_three_joule_the_car_crosses_the_bump_and_leaves_it_slowly(tmp_path) -> None:
    """The gap behind the bump's far border is measured along the hill (map_view): the car
    stays slow until its rear wheels are off the bump, and no tyre takes more than 3 J, rolling
    off the border included (6.4 J when the gap was compared level)."""
    result, log = _run(tmp_path, ROOT / "worlds" / "slope_road.toml", 3.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= 3.0 + RISK_TOLERANCE_J
    assert_no_forbidden_contacts(result, log)
    hits = hits_on(result, "speed_bump")
    assert len(hits) == 4 and all(h["measured_j"] <= 3.0 for h in hits)
    assert result.max_wheel_energy_j <= 3.0


def test_downhill_at_three_joule_every_plan_and_impact_within_the_threshold(tmp_path) -> None:
    result, log = _run(tmp_path, ROOT / "tests" / "worlds" / "slope_road_down.toml", 3.0)
    assert result.outcome == "goal", (result.outcome, result.stop_reason)
    assert max_predicted_risk_j(log) <= 3.0 + RISK_TOLERANCE_J
    assert_no_forbidden_contacts(result, log)
    hits = hits_on(result, "speed_bump")
    assert len(hits) == 4
    for hit in hits:
        assert hit["height_m"] == pytest.approx(BORDER_M, abs=0.005), hit
        assert hit["measured_j"] <= 3.0, hit
