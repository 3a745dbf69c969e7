"""Closed-loop checks of the risk-constrained NMPC on synthetic Lambda-Field maps.

The loop integrates the NMPC's own kinematic model (testbed.control.simulate) with the first
control of each step; maps are hand-built MapSnapshots. Time budgets are generous so the
results do not depend on this machine's load (speed is measured by `testbed bench nmpc`).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from nmpc_scene import (
    BUMP_X,
    CAR,
    H_BORDER,
    REF,
    closed_lane,
    plan_crossing_speed,
    plan_is_safe,
    touches_hazard,
)
from nmpc_scene import config as _config
from nmpc_scene import drive as _run
from nmpc_scene import road_map as _map

from testbed.control import RiskNMPC, simulate
from testbed.control.ocp import FastOCP
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import Footprint, max_speed_for_energy_mps, path_risk

FOOT = Footprint.for_robot(CAR)


@pytest.fixture(scope="module")
def nmpc() -> RiskNMPC:
    # the other initial guesses are tried when the warm plan is rejected and every 10th step
    # near a hazard (default 5): halves the test time
    ctl = RiskNMPC(_config(multi_start_period=10), CAR)
    ctl.ensure_built(0.1)
    return ctl


def _touches_hazard(snap, pose) -> bool:
    return touches_hazard(snap, pose, FOOT)


def test_free_road_tracks_reference_at_vmax(nmpc):
    # start 20 cm beside the reference; after settling the lateral error is < 5 cm and the
    # speed is v_max within 1 % (Z3 against the tracking terms)
    snap = _map(hazard=False)
    hist, _ = _run(nmpc, snap, (2.0, 4.2, 0.0), 3.0, 45)
    lateral = [abs(s[1] - 4.0) for s, _ in hist[25:]]
    speeds = [r.speed_mps for _, r in hist[5:]]
    assert max(lateral) < 0.05
    assert min(speeds) >= 0.99 * CAR.max_speed_mps
    assert all(r.fallback is None for _, r in hist)


def test_zero_threshold_never_enters_a_hazard_cell(nmpc):
    # the border blocks the car's lane (y in [3, 5) m); the other lane is free
    snap = _map(lane_only=True)
    hist, st = _run(nmpc, snap, (11.0, 4.0, 0.0), 0.0, 30)
    for s, r in hist:
        # exact model: the plan sweeps no cell with lambda > 0 while moving (that would give
        # E[r] > 0), and the executed footprint never touches one
        pr = path_risk(snap, r.plan_xy_yaw, r.plan_speeds, CAR, FOOT)
        assert pr.expected_j == 0.0 and r.exact_risk_j == 0.0, r.fallback
        assert not _touches_hazard(snap, s)
    # it went around, or stopped in front (from 4 m away a 1.4 m lane change does not fit in
    # front of the border at |delta| <= 11 deg)
    passed = st[0] > BUMP_X[1]
    assert passed or (hist[-1][1].speed_mps < 0.5 and st[0] + CAR.wheelbase_m < BUMP_X[0])


def _crossing_speeds(hist, snap):
    return [r.speed_mps for s, r in hist if _touches_hazard(snap, s)]


def test_three_joules_crosses_at_the_analytic_speed(nmpc):
    snap = _map()
    v_max3 = float(
        max_speed_for_energy_mps(
            3.0, H_BORDER, stiffness_n_per_m=150_000.0, mass_kg=50.0, wheel_radius_m=0.25
        )
    )
    assert v_max3 == pytest.approx(0.499, abs=1e-3)  # notes' table
    hist, st = _run(nmpc, snap, (12.5, 4.0, 0.0), 3.0, 45)
    speeds = _crossing_speeds(hist, snap)
    assert speeds, "the car never reached the border"
    assert st[0] > BUMP_X[1], "the car did not cross"
    # the planned (and executed) speed on the border: <= the analytic limit, >= 80 % of it
    assert max(speeds) <= v_max3 * (1 + 1e-6)
    assert max(speeds) >= 0.8 * v_max3
    assert all(r.exact_risk_j <= 3.0 + 1e-9 for _, r in hist)


def test_crossing_speed_grows_with_the_threshold(nmpc):
    # one plan from the same state per threshold; crossing speed = largest planned speed on a
    # segment whose footprint touches the border (0 when the plan avoids or stops before it)
    snap = _map()
    crossing = []
    for thr in (0.0, 3.0, 10.0, 40.0):
        nmpc.reset()
        r = nmpc.step((12.8, 4.0, 0.0), snap, REF, thr, None)
        assert r.exact_risk_j <= thr + 1e-9
        crossing.append(plan_crossing_speed(r, snap, FOOT))
    assert all(b >= a - 1e-6 for a, b in itertools.pairwise(crossing)), crossing
    assert crossing[-1] > crossing[1]


def test_closed_lane_at_zero_joules_stops_before_the_hazard(nmpc):
    snap = _map()
    forbidden = closed_lane(snap)  # only the car's own lane is open
    hist, st = _run(nmpc, snap, (12.0, 4.0, 0.0), 0.0, 30, forbidden)
    for s, r in hist:
        assert r.exact_risk_j == 0.0
        assert not _touches_hazard(snap, s)
    last = hist[-1][1]
    # the last plan ends standing in front of the border, and the car has (almost) stopped
    front_end = last.plan_xy_yaw[-1, 0] + CAR.wheelbase_m
    assert front_end < BUMP_X[0]
    assert last.plan_speeds[-1] < 0.05
    assert st[0] - hist[-6][0][0] < 0.3  # < 0.3 m in the last half second
    front = st[0] + CAR.wheelbase_m
    assert front > BUMP_X[0] - 1.5  # it drove up to the hazard before stopping


def _safe(r, snap, thr):
    return plan_is_safe(r, snap, thr, FOOT)


def test_injected_solver_failure_falls_back_and_reports():
    ctl = RiskNMPC(_config(max_iter=1, max_outer=1, multi_start="never"), CAR)
    snap = _map()
    r = ctl.step((13.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r.fallback is not None and "solve failed" in r.fallback
    assert _safe(r, snap, 3.0)


def test_solver_exception_falls_back(monkeypatch):
    ctl = RiskNMPC(_config(multi_start="never"), CAR)
    ctl.ensure_built(0.1)
    snap = _map()
    r0 = ctl.step((12.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r0.fallback is None

    def boom(**kw):
        raise RuntimeError("injected")

    monkeypatch.setattr(ctl._ocp, "nlp", boom)
    st = simulate(np.array([12.0, 4.0, 0.0]), np.array([[r0.speed_mps, r0.steer_rad]]), 0.1, 0.9)
    r = ctl.step(st[1], snap, REF, 3.0, None)
    assert r.fallback is not None and "solver error" in r.fallback
    assert r.fallback.startswith("last good plan shifted")
    assert _safe(r, snap, 3.0)


def test_time_out_falls_back():
    ctl = RiskNMPC(_config(time_budget_ms=1e-3, multi_start="never"), CAR)
    snap = _map()
    r = ctl.step((13.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r.fallback is not None and "time budget" in r.fallback
    assert _safe(r, snap, 3.0)


def test_nan_map_is_unknown_reported_and_never_entered(nmpc):
    snap = _map()
    lam = np.array(snap.lambda_)
    lam[:, 130:140] = np.nan  # 2 m ahead of the car, across the road
    bad = MapSnapshot.synthetic(lam, snap.height_diff_m, resolution_m=0.1)
    nmpc.reset()
    r = nmpc.step((11.0, 4.0, 0.0), bad, REF, 40.0, None)
    assert "non-finite" in r.status or (r.fallback and "non-finite" in r.fallback)
    # the plan's footprint never reaches x = 13.0 m (the first NaN column)
    front = r.plan_xy_yaw[:, 0] + CAR.wheelbase_m * np.cos(r.plan_xy_yaw[:, 2])
    assert np.all(front < 13.0)
    # an all-NaN map: nothing is known, the only safe plan is to stand still
    allnan = MapSnapshot.synthetic(np.full(snap.shape, np.nan), 0.0, resolution_m=0.1)
    nmpc.reset()
    r2 = nmpc.step((11.0, 4.0, 0.0), allnan, REF, 40.0, None)
    # nothing is known: the plan may not leave the cells under the car (< one cell of travel)
    assert float(np.sum(r2.plan_speeds)) * 0.1 < 0.1
    assert "non-finite" in (r2.fallback or r2.status)


def test_bad_inputs_raise(nmpc):
    snap = _map()
    with pytest.raises(ValueError):
        nmpc.step((np.nan, 0.0, 0.0), snap, REF, 3.0, None)
    with pytest.raises(ValueError):
        nmpc.step((1.0, 4.0, 0.0), snap, REF, -1.0, None)
    with pytest.raises(ValueError):
        nmpc.step((1.0, 4.0, 0.0), snap, REF, 3.0, np.zeros((3, 3), bool))


def test_fast_ocp_rejects_unknown_solver():
    ctl = RiskNMPC(_config(), CAR)
    with pytest.raises(ValueError):
        FastOCP(ctl._spec(0.1), "nope")
