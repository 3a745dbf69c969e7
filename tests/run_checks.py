"""Checks on a closed-loop run's result and log that several test modules share."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from testbed.risk import max_speed_for_energy_mps

#: physical speed tracking of the commanded speed (motor lag, pitch on the ramp)
SPEED_TOLERANCE = 0.05
#: the verifier's threshold is exact; logging rounds nothing, so only float noise is allowed
RISK_TOLERANCE_J = 1e-6
#: what no wheel may touch on any run (the hazards a threshold allows are not among them)
NEVER_TOUCHED = ("curb", "cone", "light_pole", "building", "sidewalk", "hidden_cone",
                 "lane_cone", "corner_building")


def touched(log: Any) -> set[str]:
    """Every object any wheel touched, from the 200 Hz /wheels/contact log."""
    names = set()
    for m in log.topic("/wheels/contact"):
        names |= {w["touching"] for w in m.data["wheels"].values()}
    return names - {"", "ground"}


def assert_no_forbidden_contacts(result: Any, log: Any) -> None:
    assert result.collision is None, result.collision
    hit = {n for n in touched(log) if n.startswith(NEVER_TOUCHED)}
    assert not hit, hit


def max_predicted_risk_j(log: Any) -> float:
    """The largest exact E[r] of an executed plan, from /control."""
    risks = [m.data["predicted_risk_j"] for m in log.topic("/control")]
    assert risks
    return max(risks)


def hits_on(result: Any, obstacle: str) -> list[dict]:
    return [i for i in result.impacts if i["obstacle"] == obstacle]


def assert_border_speeds_within(result: Any, obstacle: str, threshold_j: float,
                                robot: Any) -> None:
    """Every wheel met ``obstacle`` no faster than the analytic speed for ``threshold_j`` at
    the height it met (within the speed tracking tolerance)."""
    for hit in hits_on(result, obstacle):
        limit = max_speed_for_energy_mps(
            threshold_j, hit["height_m"], stiffness_n_per_m=robot.tyre_stiffness_n_per_m,
            mass_kg=robot.mass_kg, wheel_radius_m=robot.wheel_radius_m,
        )
        assert hit["speed_mps"] <= limit * (1 + SPEED_TOLERANCE), (hit, limit)


def assert_footprint_allowed(log: Any, world: Any, robot: Any) -> None:
    """The wheels' contact rectangle never enters a forbidden cell (a closed lane, off the
    road), at every /vehicle/state sample."""
    half = 0.5 * (robot.track_m + robot.wheel_width_m)
    for m in log.topic("/vehicle/state"):
        s = m.data
        c, si = math.cos(s["yaw_rad"]), math.sin(s["yaw_rad"])
        for dx in (0.0, robot.wheelbase_m):
            for dy in (-half, half):
                x = s["x_m"] + c * dx - si * dy
                y = s["y_m"] + si * dx + c * dy
                assert not world.forbidden_mask(np.array([x]), np.array([y]))[0], s
