"""The closed loop's controller, :class:`~testbed.control.corridor.CorridorNMPC`, on synthetic
Lambda-Field maps, with the NMPC issue's checks; and the planner's map view (occlusion gaps).

The loop integrates the controller's own kinematic model
(testbed.control.kinematics.rollout) with the first control of each step. Time budgets are
generous so the results do not depend on this machine's load (speed is measured by
`testbed bench nmpc`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import casadi as ca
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
    shielded,
    touches_hazard,
)
from nmpc_scene import config as _config
from nmpc_scene import drive as _run
from nmpc_scene import road_map as _map

from testbed.control.corridor import CorridorNMPC, solve
from testbed.control.corridor.reference_nlp import whole_horizon_nlp
from testbed.control.kinematics import rollout
from testbed.control.map_view import fill_occlusion_gaps, fill_small_holes
from testbed.control.nlp_call import BufferedNLP
from testbed.control.shield import Shield
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import Footprint, max_speed_for_energy_mps, path_risk


@pytest.fixture(scope="module")
def ctl() -> CorridorNMPC:
    c = CorridorNMPC(_config(), CAR)
    c.ensure_built()
    return c


def _foot(c: CorridorNMPC) -> Footprint:
    return c.footprint  # rows at the tyres' contact points, as the exact check uses


def _touches_hazard(c, snap, pose) -> bool:
    return touches_hazard(snap, pose, _foot(c))


def _spy_corridors(mp: pytest.MonkeyPatch) -> list:
    """Record every corridor the controller builds (in build order) while ``mp`` is active."""
    seen: list = []
    orig = CorridorNMPC._corridor

    def spy(self, *args, **kwargs):
        cor = orig(self, *args, **kwargs)
        seen.append(cor)
        return cor

    mp.setattr(CorridorNMPC, "_corridor", spy)
    return seen


def test_free_road_tracks_reference_at_vmax(ctl) -> None:
    # 20 cm beside the reference at the start; after settling: lateral error < 5 cm, v_max
    snap = _map(hazard=False)
    hist, _ = _run(ctl, snap, (2.0, 4.2, 0.0), 3.0, 45)
    assert max(abs(s[1] - 4.0) for s, _ in hist[25:]) < 0.05
    assert min(r.speed_mps for _, r in hist[5:]) >= 0.99 * CAR.max_speed_mps
    assert all(r.no_plan is None for _, r in hist)


def test_zero_threshold_goes_around_a_lane_hazard(ctl) -> None:
    snap = _map(lane_only=True)  # the border blocks y in [3, 5); the rest of the road is free
    hist, st = _run(ctl, snap, (3.0, 4.0, 0.0), 0.0, 110)
    for s, r in hist:
        # exact model: no plan sweeps a cell with lambda > 0; the car never touches one
        pr = path_risk(snap, r.plan_xy_yaw, r.plan_speeds, CAR, _foot(ctl))
        assert pr.expected_j == 0.0 and r.exact_risk_j == 0.0, r.no_plan
        assert not _touches_hazard(ctl, snap, s)
    assert st[0] > BUMP_X[1] + 2.0, "it did not get past the border"
    assert all(r.no_plan is None for _, r in hist)


def test_three_joules_crosses_at_the_analytic_speed(ctl) -> None:
    snap = _map()
    v_max3 = float(max_speed_for_energy_mps(
        3.0, H_BORDER, stiffness_n_per_m=150_000.0, mass_kg=50.0, wheel_radius_m=0.25))
    assert v_max3 == pytest.approx(0.499, abs=1e-3)  # notes' table
    hist, st = _run(ctl, snap, (8.0, 4.0, 0.0), 3.0, 90)
    speeds = [r.speed_mps for s, r in hist if _touches_hazard(ctl, snap, s)]
    assert speeds, "the car never reached the border"
    assert st[0] > BUMP_X[1] + 1.0, "the car did not cross"
    # the speed on the border: <= the analytic limit, >= 80 % of it (the solver keeps a 5 %
    # risk margin: sqrt(0.95) = 97.5 % of the limit at best)
    assert max(speeds) <= v_max3 * (1 + 1e-6)
    assert min(speeds) >= 0.8 * v_max3
    assert all(r.exact_risk_j <= 3.0 + 1e-9 for _, r in hist)


def test_crossing_speed_grows_with_the_threshold(ctl) -> None:
    # one plan per threshold from the same state; crossing speed = the largest planned speed
    # on a segment whose footprint touches the border (0 when the plan avoids or stops)
    snap = _map()
    crossing = []
    for thr in (0.0, 3.0, 10.0, 40.0):
        ctl.reset()
        r = ctl.step((12.8, 4.0, 0.0), snap, REF, thr, None)
        assert r.exact_risk_j <= thr + 1e-9
        crossing.append(plan_crossing_speed(r, snap, _foot(ctl)))
    assert all(b >= a - 1e-6 for a, b in itertools.pairwise(crossing)), crossing
    assert crossing[0] == 0.0 and crossing[-1] > crossing[1] > 0.0, crossing


def test_closed_lane_at_zero_joules_stops_before_the_hazard(ctl) -> None:
    snap = _map()
    forbidden = closed_lane(snap)  # only the car's own lane is open
    # 6 s: it brakes smoothly onto the corridor's end, where it stands from about 5.5 s on
    hist, st = _run(ctl, snap, (10.0, 4.0, 0.0), 0.0, 60, forbidden)
    for s, r in hist:
        assert r.exact_risk_j == 0.0
        assert not _touches_hazard(ctl, snap, s)
    front = st[0] + CAR.wheelbase_m + ctl.lead_m  # the front tyres' contact points
    assert front < BUMP_X[0]
    assert front > BUMP_X[0] - 1.0  # it drove up to the hazard before stopping
    assert st[0] - hist[-6][0][0] < 0.05  # standing for the last half second


def _safe(c, r, snap, thr) -> bool:
    return plan_is_safe(r, snap, thr, _foot(c))


def test_injected_solver_failure_gives_no_plan_and_the_shield_stops() -> None:
    c = CorridorNMPC(_config(max_iter=1), CAR)
    snap = _map()
    r = c.step((13.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r.no_plan is not None and "solve failed" in r.no_plan and r.plan_xy_yaw is None
    d = shielded(c, r, (13.0, 4.0, 0.0), snap, 3.0)
    assert d.fallback == "stop here"  # no earlier plan: stopping is the safe one
    assert d.speed_mps == 0.0 and d.exact_risk_j <= 3.0


def test_solver_exception_falls_back_to_the_last_plan(monkeypatch) -> None:
    c = CorridorNMPC(_config(), CAR)
    snap = _map()
    r0 = c.step((10.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r0.no_plan is None
    shield = Shield(CAR)
    assert shielded(c, r0, (10.0, 4.0, 0.0), snap, 3.0, shield).verdict == "passed"

    def boom(**kw):
        raise RuntimeError("injected")

    monkeypatch.setattr(c, "_solver", boom)
    monkeypatch.setattr(c, "_solver_robust", boom)
    monkeypatch.setattr(c, "_solver_warm", boom)
    st = rollout(np.array([10.0, 4.0, 0.0]), np.array([[r0.speed_mps, r0.steer_rad]]), 0.1,
                  0.9)[1]
    r = c.step(st, snap, REF, 3.0, None)
    assert r.no_plan is not None and "injected" in " ".join(r.candidates)
    d = shielded(c, r, st, snap, 3.0, shield)
    assert d.fallback == "last plan shifted" and "injected" in d.reason
    assert d.speed_mps == float(r0.plan_speeds[1]) and d.exact_risk_j <= 3.0
    # the NMPC's next warm start is what was executed
    # the warm start is the executed plan cut to the horizon (the fallback's brake is longer)
    n = c.config.horizon_steps
    np.testing.assert_array_equal(c._last_plan[1], d.executed.controls[:n])


def test_time_out_falls_back() -> None:
    c = CorridorNMPC(_config(time_budget_ms=1e-3), CAR)
    snap = _map()
    r = c.step((13.0, 4.0, 0.0), snap, REF, 3.0, None)
    assert r.no_plan is not None and "time budget" in r.no_plan
    assert shielded(c, r, (13.0, 4.0, 0.0), snap, 3.0).speed_mps == 0.0


def test_nan_map_is_unknown_reported_and_never_entered(ctl) -> None:
    snap = _map()
    lam = np.array(snap.lambda_)
    lam[:, 130:140] = np.nan  # 2 m ahead of the car, across the road
    bad = MapSnapshot.synthetic(lam, snap.height_diff_m, resolution_m=0.1)
    ctl.reset()
    r = ctl.step((11.0, 4.0, 0.0), bad, REF, 40.0, None)
    assert "non-finite" in r.status or "non-finite" in (r.no_plan or "")
    front = r.plan_xy_yaw[:, 0] + (CAR.wheelbase_m + ctl.lead_m) * np.cos(r.plan_xy_yaw[:, 2])
    assert np.all(front < 13.0)  # the plan's footprint never reaches the first NaN column
    allnan = MapSnapshot.synthetic(np.full(snap.shape, np.nan), 0.0, resolution_m=0.1)
    ctl.reset()
    r2 = ctl.step((11.0, 4.0, 0.0), allnan, REF, 40.0, None)
    if r2.no_plan is None:  # it may not leave the cells it is on
        assert float(np.sum(r2.plan_speeds)) * 0.1 < 0.1
    else:
        assert shielded(ctl, r2, (11.0, 4.0, 0.0), allnan, 40.0).speed_mps == 0.0


def test_bad_inputs_raise(ctl) -> None:
    snap = _map()
    with pytest.raises(ValueError):
        ctl.step((np.nan, 0.0, 0.0), snap, REF, 3.0, None)
    with pytest.raises(ValueError):
        ctl.step((1.0, 4.0, 0.0), snap, REF, -1.0, None)
    with pytest.raises(ValueError):
        ctl.step((1.0, 4.0, 0.0), snap, REF, 3.0, np.zeros((3, 3), bool))


# -- the planner's map view ---------------------------------------------------------------------
def _row_map(elevation: list[float | None]) -> MapSnapshot:
    """A 3-row map whose middle row has the given elevations (None: never observed); the other
    rows are unknown. lambda and H are 0 where known."""
    nx = len(elevation)
    known = np.zeros((3, nx), bool)
    elev = np.zeros((3, nx))
    for j, z in enumerate(elevation):
        if z is not None:
            known[1, j] = True
            elev[1, j] = z
    snap = MapSnapshot.synthetic(np.zeros((3, nx)), 0.0, resolution_m=0.1)
    return dataclasses.replace(snap, known=known, elevation_m=elev)


def test_occlusion_gap_behind_a_bump_is_a_certain_hazard_of_the_drop() -> None:
    # bump top (9 cm) observed, 3 cells of shadow, then road: the shadow becomes known, with
    # H = 0.09 m and lambda = lambda_max * H / R (measured hazardous, never safe)
    snap = _row_map([0.0, 0.09, 0.09, None, None, None, 0.0, 0.0])
    out = fill_occlusion_gaps(snap, max_gap_m=0.6, h_safe_m=0.05, wheel_radius_m=0.25,
                              lambda_max_per_m2=1e5)
    assert out.known[1, 3:6].all() and not out.known[0].any() and not out.known[2].any()
    np.testing.assert_allclose(out.height_diff_m[1, 3:6], 0.09)
    np.testing.assert_allclose(out.lambda_[1, 3:6], 1e5 * 0.09 / 0.25)
    # observed cells are untouched
    np.testing.assert_array_equal(out.lambda_[1, [0, 1, 2, 6, 7]], 0.0)


def test_occlusion_gaps_fill_only_short_gaps_between_observed_cells() -> None:
    # a 7-cell gap is longer than 0.6 m; a gap open at the map's end has no far side; a gap
    # between equal elevations is filled as safe (lambda = H = 0)
    snap = _row_map([0.0, None, None, 0.0] + [None] * 7 + [0.0, None, None])
    out = fill_occlusion_gaps(snap, max_gap_m=0.6, h_safe_m=0.05, wheel_radius_m=0.25,
                              lambda_max_per_m2=1e5)
    assert out.known[1, 1:3].all()
    assert out.lambda_[1, 1:3].tolist() == [0.0, 0.0] and out.height_diff_m[1, 1:3].max() == 0.0
    assert not out.known[1, 4:11].any()
    assert not out.known[1, 12:].any()


def test_small_holes_take_the_worst_neighbour() -> None:
    lam = np.zeros((5, 5))
    lam[1, 1] = 7.0
    hgt = np.zeros((5, 5))
    hgt[3, 3] = 0.04
    snap = MapSnapshot.synthetic(lam, hgt, resolution_m=0.1)
    known = np.ones((5, 5), bool)
    known[2, 2] = False
    rule = {"h_safe_m": 0.05, "wheel_radius_m": 0.25, "lambda_max_per_m2": 1e5}
    out = fill_small_holes(dataclasses.replace(snap, known=known), **rule)
    assert out.known.all()
    assert out.lambda_[2, 2] == 7.0 and out.height_diff_m[2, 2] == pytest.approx(0.04)
    # a hole at the foot of a 6 cm drop (neighbours at 0.06 and 0 m): a certain 6 cm hazard
    elev = np.zeros((5, 5))
    elev[:, :2] = 0.06
    out = fill_small_holes(
        dataclasses.replace(snap, known=known, elevation_m=elev, lambda_=np.zeros((5, 5))),
        **rule)
    assert out.height_diff_m[2, 2] == pytest.approx(0.06)
    assert out.lambda_[2, 2] == pytest.approx(1e5 * 0.06 / 0.25)


def test_frame_sits_on_the_path_lattice_phased_onto_cell_centres() -> None:
    from testbed.control.corridor.profiles import ProfileConfig, _frame
    from testbed.control.reference import path_geometry

    knot_m = ProfileConfig().knot_m
    snap = _map(hazard=False)  # cells of 0.1 m from (0, 0): centres at 0.05 + 0.1 k
    for x in (10.0, 10.03, 10.07, 10.12, 10.19):
        origin, tangent = _frame(path_geometry(REF), np.array([x, 4.1, 0.0]), knot_m, snap)
        np.testing.assert_allclose(tangent, [1.0, 0.0])
        assert origin[1] == pytest.approx(4.0)  # on the reference
        s0 = x - origin[0]
        assert 0.0 <= s0 < knot_m + 1e-12  # the last lattice point behind the rear axle
        # on the lattice (0.2 m), phased onto a cell centre
        assert (origin[0] - 0.05) / knot_m == pytest.approx(round((origin[0] - 0.05) / knot_m))


def test_corridor_sees_a_one_cell_border_from_every_offset_on_the_lattice(ctl) -> None:
    # A border one cell deep: the corridor's stations, 0.1 m apart, must sample it once from
    # wherever the robot stands (stations on cell edges once skipped it: 26 J plans followed).
    ny, nx = 80, 400
    lam = np.zeros((ny, nx))
    lam[:, 150] = LAMBDA_ONE = 1000.0  # x in [15.0, 15.1)
    snap = MapSnapshot.synthetic(lam, np.where(lam > 0, 0.05, 0.0), resolution_m=0.1)
    seen = []
    with pytest.MonkeyPatch.context() as mp:
        captured = _spy_corridors(mp)
        for x in np.arange(10.0, 10.4, 0.05):
            captured.clear()
            ctl.reset()
            ctl.step((float(x), 4.0, 0.0), snap, REF, 3.0, None)
            seen.append(float(captured[0].lam_cum[-1]))
    # the row (half-width plus margin either side of its centre cell: 2 ceil(0.45 / 0.1) + 1
    # = 11 cells) sweeps the border's cells once: 11 * lambda * da, from every offset
    cells = 2 * math.ceil(ctl.half_width_m / 0.1 - 1e-9) + 1
    np.testing.assert_allclose(seen, LAMBDA_ONE * 0.01 * cells, rtol=1e-12)


def test_three_joules_meets_the_border_square(ctl) -> None:
    # Approaching a border at 3 J the car stays on its lane's centre line: a plan must not
    # yaw to hold its front row back on the border's steep profile (it once swerved 0.2 m
    # before every border, meeting it with one tyre first).
    snap = _map()
    hist, _ = _run(ctl, snap, (9.0, 4.0, 0.0), 3.0, 40)
    before = [s for s, _ in hist if s[0] + CAR.wheelbase_m + ctl.lead_m < BUMP_X[0]]
    assert len(before) > 20
    assert max(abs(s[1] - 4.0) for s in before) < 0.02
    assert max(abs(s[2]) for s in before) < 0.02


def test_a_warm_solve_stopped_at_the_acceptable_level_is_nearly_the_converged_plan(
    ctl, monkeypatch
) -> None:
    # The warm solver may stop after one iteration at IPOPT's acceptable level (a real-time
    # iteration). Each such solve of a 3 J crossing, solved again from the same primal-dual
    # start to IPOPT's full tolerance: the first command and the cost barely differ.
    warm = ctl._solver_warm
    calls: list[tuple[dict, dict, str]] = []

    def record(**inputs):
        out = type(warm).__call__(warm, **inputs)
        calls.append(({k: np.array(v, float) for k, v in inputs.items()}, out,
                      warm.stats()["return_status"]))
        return out

    monkeypatch.setattr(ctl, "_solver_warm", _Recording(warm, record))
    _run(ctl, _map(), (8.0, 4.0, 0.0), 3.0, 60)
    stopped = [(i, o) for i, o, status in calls if status == "Solved_To_Acceptable_Level"]
    assert len(stopped) >= 10, f"{len(stopped)} of {len(calls)} warm solves stopped early"
    full = {k: v for k, v in solve.IPOPT_WARM.items() if "acceptable" not in k}
    converged = BufferedNLP(
        ctl.nlpsol("converged", {**full, "ipopt.max_iter": 200}),
        {"lbx": ctl._lbx, "ubx": ctl._ubx, "lbg": ctl._lbg, "ubg": ctl._ubg})
    u0 = 3 * (ctl._n + 1)
    for inputs, out in stopped:
        ref = converged(**inputs)
        assert converged.stats()["return_status"] == "Solve_Succeeded"
        # here: at most 1.2e-3 m/s, 1.6e-6 rad and 1e-4 of cost (3 J replay: 4.6e-3 m/s,
        # 2.8e-4 rad, 0.009)
        assert abs(out["x"][u0] - ref["x"][u0]) < 5e-3  # first speed [m/s]
        assert abs(out["x"][u0 + 1] - ref["x"][u0 + 1]) < 5e-4  # first steering [rad]
        assert out["f"][0] <= ref["f"][0] * 1.01 + 0.01


@pytest.mark.parametrize("solver_options", ["first guess", "warm"])
def test_ipopt_starts_from_a_clipped_guess_where_it_is_given(solver_options) -> None:
    # IPOPT moves a starting point near a bound before iterating, after it has evaluated the
    # functions at the given one; the controller clips its guesses to where IPOPT would move
    # them (corridor.solve._inside_ipopt_push). With no iteration allowed, IPOPT returns the point
    # it would iterate from: the clipped guess itself, and the raw guess moved to ~it.
    c = CorridorNMPC(_config(horizon_steps=6), CAR, native="off")
    c.ensure_built()
    nlp, _, _, n = c._nlp()
    opts: dict = {"ipopt.max_iter": 0}
    if solver_options == "warm":
        opts.update(solve.IPOPT_WARM)
    probe = BufferedNLP(c.nlpsol("probe", opts),
                        {"lbx": c._lbx, "ubx": c._ubx, "lbg": c._lbg, "ubg": c._ubg})
    u0 = 3 * (n + 1)
    w = np.random.default_rng(3).normal(scale=0.1, size=nlp["x"].numel())
    w[u0::2] = [0.0, c.v_max, 0.7, c.v_max - 1e-3, 1e-3, c.v_max]  # speeds on, near bounds
    w[u0 + 1::2] = [c.steer_max, -c.steer_max, 0.0, 0.19, -0.1, 0.0]
    p = np.zeros(nlp["p"].numel())
    clipped = np.clip(w, c._guess_lo, c._guess_hi)
    assert np.count_nonzero(clipped != w) == 8  # the six bound-hugging controls, and 0.19 rad
    assert np.array_equal(probe(x0=clipped, p=p)["x"], clipped)
    moved = probe(x0=w, p=p)["x"]
    assert np.count_nonzero(moved != w) == 8
    assert np.max(np.abs(moved - clipped)) < 1e-8


class _Recording:
    """A solver whose calls go through ``call``; its other attributes are the solver's."""

    def __init__(self, solver, call) -> None:
        self._solver, self._call = solver, call

    def __call__(self, **inputs):
        return self._call(**inputs)

    def __getattr__(self, name):
        return getattr(self._solver, name)


@pytest.mark.parametrize(("inside_m", "heading_rad"), [(0.0, -0.09), (0.045, -0.045),
                                                     (0.08, -0.045)])
def test_a_car_at_or_inside_its_bands_edge_heading_out_of_it_gets_a_plan(
    ctl, inside_m: float, heading_rad: float,
) -> None:
    # Off the road below y = 3.3 m (forbidden).
    # - On the edge of the band its rear axle may use (inside_m = 0), heading 0.09 rad out of
    #   it: it cannot turn back without drifting 2 cm further out (psi^2 / (2 kappa_max)), so
    #   with the band hard from the first stage only standing still is feasible and every
    #   solve failed. The first stages may use part of the lateral margin.
    # - 4.5 or 8 cm further out, inside the margin of the forbidden edge (not on the forbidden
    #   cells), as the OS1-64 car at 0 J once stood beside the bump's far end: its
    #   pure-pursuit route drifts 2 mm further out before it turns back, and the corridor
    #   ended there (the route "off the band"). Near the car the route may use the same
    #   grace, and at 8 cm, where the car's own cell is in no free run, the band starts from
    #   the nearest one.
    # Each time a plan is found, and the exact check still finds the footprint clear.
    snap = _map(hazard=False)
    forbidden = np.zeros(snap.shape, bool)
    forbidden[:33, :] = True
    with pytest.MonkeyPatch.context() as mp:
        seen = _spy_corridors(mp)
        ctl.reset()
        ctl.step((5.0, 4.0, 0.0), snap, REF, 3.0, forbidden)
    lo = seen[0].lo[np.searchsorted(seen[0].stations, 0.0)]  # the band's edge, d (m)
    assert -0.4 < lo < 0.0  # the forbidden edge at d = -0.7 plus the half-width and margin
    start = (5.0, 4.0 + lo - inside_m, heading_rad)
    hist, _ = _run(ctl, snap, start, 3.0, 15, forbidden=forbidden)
    assert all(r.no_plan is None for _, r in hist), [r.no_plan for _, r in hist]
    for _, r in hist:
        pr = path_risk(snap, r.plan_xy_yaw, r.plan_speeds, CAR, _foot(ctl))
        assert not forbidden[pr.cells[:, 0], pr.cells[:, 1]].any()
    assert hist[-1][0][0] > 6.5  # and it drives on


def test_the_nlp_reads_the_spline_and_differentiates_it_as_casadi_would() -> None:
    # The NLP reads each spline interval's control points by index and takes its derivatives
    # with the read points as constants; the controller's NLP is written stage by stage
    # (testbed.control.staged_nlp), with derivative functions assembled from the stages'.
    # On the problems of a drive up to and over the border at 3 J (guesses and solutions):
    # - the constraints are the textbook spline (every basis function summed, the bench's
    #   baseline), to 1e-12 relative, and the whole-horizon graph's bit for bit;
    # - the gradient, Jacobian and Hessian, of the whole-horizon graph
    #   (corridor.reference_nlp._lookup_derivatives) and of the stages, are CasADi's own
    #   derivatives of the whole-horizon graph (through the reads), to 1e-12 relative, with the
    #   same sparsity.
    c = CorridorNMPC(_config(horizon_steps=6), CAR, native="off")
    c.ensure_built()
    points: list[tuple[np.ndarray, np.ndarray]] = []
    st = np.array([BUMP_X[0] - 4.0, 4.0, 0.0])
    for _ in range(40):
        r = c.step(st, _map(), REF, 3.0)
        assert c.last_problem is not None and c._last_w is not None
        points += [c.last_problem, (c._last_w.copy(), c.last_problem[1])]
        st = rollout(st, np.array([[r.speed_mps, r.steer_rad]]), 0.1, CAR.wheelbase_m)[1]
    assert st[0] + CAR.wheelbase_m > BUMP_X[1]  # the front axle is over the border
    nlp = c._nlp()[0]
    whole, _, _, reference_derivatives = whole_horizon_nlp(c)
    naive = whole_horizon_nlp(c, naive=True)[0]
    g = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    g_whole = ca.Function("g_whole", [whole["x"], whole["p"]], [whole["g"]])
    g_sum = ca.Function("g_sum", [naive["x"], naive["p"]], [naive["g"]])
    own = ca.nlpsol("own", "ipopt", whole, solve.IPOPT_OPTIONS)  # CasADi's derivatives
    assert reference_derivatives is not None
    rng = np.random.default_rng(5)
    largest_hessian = 0.0
    for w, p in points[::3]:
        a, b = np.asarray(g(w, p)).ravel(), np.asarray(g_sum(w, p)).ravel()
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
        assert np.array_equal(a, np.asarray(g_whole(w, p)).ravel())
        lam_g = rng.normal(size=a.size)
        for mine in (reference_derivatives, c.native_options):
            for option, name, args in (("grad_f", "nlp_grad_f", (w, p)),
                                       ("jac_g", "nlp_jac_g", (w, p)),
                                       ("hess_lag", "nlp_hess_l", (w, p, 1.0, lam_g))):
                ours, theirs = mine[option](*args), own.get_function(name)(*args)
                for x, y in zip(ours if isinstance(ours, tuple) else (ours,),
                                theirs if isinstance(theirs, tuple) else (theirs,), strict=True):
                    assert x.sparsity() == y.sparsity(), name
                    xv, yv = np.asarray(x.nonzeros()), np.asarray(y.nonzeros())
                    np.testing.assert_allclose(xv, yv, rtol=1e-12, atol=1e-12 * np.abs(yv).max())
                    if name == "nlp_hess_l":
                        largest_hessian = max(largest_hessian, float(np.abs(yv).max()))
    assert largest_hessian > 100.0  # the border's steep profiles were in the Hessian
