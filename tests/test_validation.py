"""Validation pieces without the physics: cases and their worlds, fits, CSV store, closed-loop
check, executor, the selectable risk model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from testbed.config import from_mapping
from testbed.errors import ConfigError
from testbed.risk.energy import WheelModel
from testbed.robot import load_robot
from testbed.robot.config import RobotConfig
from testbed.sim.car import ObjectContact, WheelContact, WheelContacts
from testbed.sim.impacts import ImpactDetector, paper_energy_j
from testbed.sim.rigs import box_object
from testbed.validation import fit
from testbed.validation.cases import (
    NARROW_POTHOLE_DIAMETER_M,
    OBSTACLES,
    POTHOLE_DIAMETER_M,
    RAMP_RUN_M,
    TERRAIN_OBSTACLES,
    ValidationCase,
    build_scenario,
    build_world,
    face_x_m,
    full_sweep,
    quick_sweep,
    true_face_height_m,
)
from testbed.validation.closed_loop import ClosedLoopCache, ClosedLoopSpec, check_runs
from testbed.validation.executor import ExecutorError, execute
from testbed.validation.runner import ROW_COLUMNS, CaseResult
from testbed.validation.store import SweepStore
from testbed.world import terrain_height_m
from testbed.world.terrain import terrain_of

ROBOT = load_robot()
R = ROBOT.wheel_radius_m


def test_sweeps_cover_the_issue_ranges() -> None:
    everything = full_sweep()
    ids = [c.case_id for c in everything]
    assert len(set(ids)) == len(ids) == 372
    cases = [c for c in everything if c.obstacle not in TERRAIN_OBSTACLES]
    assert len(cases) == 312
    assert {c.obstacle for c in cases} == {"bump_rubber", "bump_block", "curb_step"}
    terrain = [c for c in everything if c.obstacle in TERRAIN_OBSTACLES]
    assert {c.obstacle for c in terrain} == set(TERRAIN_OBSTACLES)
    assert all(c.angle_deg == 0.0 for c in terrain) and len(terrain) == 60
    assert {c.obstacle for c in quick_sweep()} == set(OBSTACLES)
    assert min(c.height_m for c in cases) == 0.02
    assert max(c.height_m for c in cases) > R
    assert {min(c.speed_mps for c in cases), max(c.speed_mps for c in cases)} == {0.2, 1.5}
    assert {min(c.angle_deg for c in cases), max(c.angle_deg for c in cases)} == {0.0, 45.0}
    quick = quick_sweep()
    assert len({c.case_id for c in quick}) == len(quick) >= 6
    assert any(c.height_m > R for c in quick)


def test_case_id_and_seed_are_stable() -> None:
    c = ValidationCase("curb_step", 0.06, 0.5, 20.0)
    assert c.case_id == "curb_step-h060-v050-a20"
    assert c.rng_seed == ValidationCase("curb_step", 0.06, 0.5, 20.0).rng_seed
    assert c.rng_seed != ValidationCase("curb_step", 0.06, 0.5, 0.0).rng_seed
    assert ValidationCase("curb_step", 0.06, 0.5, seed=7).rng_seed == 7


@pytest.mark.parametrize(("kw", "field"), [
    ({"obstacle": "wall", "height_m": 0.1, "speed_mps": 1.0}, "obstacle"),
    ({"obstacle": "curb_step", "height_m": 0.0, "speed_mps": 1.0}, "height_m"),
    ({"obstacle": "curb_step", "height_m": 0.1, "speed_mps": -1.0}, "speed_mps"),
    ({"obstacle": "curb_step", "height_m": 0.1, "speed_mps": 1.0, "angle_deg": 80.0},
     "angle_deg"),
    ({"obstacle": "pothole", "height_m": 0.1, "speed_mps": 1.0, "angle_deg": 20.0},
     "angle_deg"),
])
def test_bad_case_is_a_config_error(kw, field) -> None:
    with pytest.raises(ConfigError) as err:
        ValidationCase(**kw)
    assert err.value.field == field


@pytest.mark.parametrize("obstacle", ["bump_rubber", "bump_block", "curb_step"])
@pytest.mark.parametrize("angle", [0.0, 45.0])
def test_world_face_is_where_and_as_high_as_stated(obstacle: str, angle: float) -> None:
    """The face crosses y = 0 at face_x_m (1 mm before it the road, 1 mm past the border's
    horizontal run the face height), at the case's angle; the scenario starts at the origin."""
    case = ValidationCase(obstacle, 0.09, 1.0, angle)  # type: ignore[arg-type]
    world = build_world(case, ROBOT)
    fx = face_x_m(case, ROBOT)
    a = math.radians(angle)
    n = np.array([math.cos(a), math.sin(a)])
    run = 0.02 if obstacle == "bump_rubber" else 0.0
    for s in (-0.5, 0.0, 0.5):  # along the face
        p = np.array([fx, 0.0]) + s * np.array([-n[1], n[0]])
        before = p - 0.001 * n
        after = p + (run + 0.001) * n
        assert terrain_height_m(world, before[:1], before[1:])[0] == pytest.approx(0.0, abs=1e-9)
        assert terrain_height_m(world, after[:1], after[1:])[0] == pytest.approx(
            true_face_height_m(case), abs=0.002)
    sc = build_scenario(case, ROBOT)
    assert (sc.start.x_m, sc.start.y_m, sc.start.yaw_rad) == (0.0, 0.0, 0.0)
    # The front wheels start APPROACH_GAP_M + offset (< 0.1 m) before their first contact.
    assert 1.5 <= fx - ROBOT.wheelbase_m - math.sqrt(R**2 - (R - min(0.09, R)) ** 2) < 1.6


@pytest.mark.parametrize("obstacle", TERRAIN_OBSTACLES)
def test_terrain_worlds_are_where_and_as_high_as_stated(obstacle: str) -> None:
    """Flat up to the face (1 mm before it); then: a pothole H deep under the right wheels'
    line, its far rim one diameter on (one 5 cm grid cell); a rock of height H there; a ramp
    rising H over 2 m; rough ground within +-H."""
    case = ValidationCase(obstacle, 0.08, 1.0)  # type: ignore[arg-type]
    world = build_world(case, ROBOT)
    fx = face_x_m(case, ROBOT)
    side = -ROBOT.track_m / 2
    assert 1.5 <= fx - ROBOT.wheelbase_m < 1.6

    def z(x: float, y: float = side) -> float:
        return float(terrain_height_m(world, np.array([x]), np.array([y]))[0])

    assert z(fx - 0.06) == 0.0 and z(fx - 0.06, -side) == 0.0
    if obstacle in ("pothole", "pothole_narrow"):
        d = POTHOLE_DIAMETER_M if obstacle == "pothole" else NARROW_POTHOLE_DIAMETER_M
        assert z(fx + d / 2) == pytest.approx(-0.08, abs=1e-9)
        assert z(fx + d + 0.06) == 0.0 and z(fx + d / 2, -side) == 0.0
    elif obstacle == "rock":
        terrain = terrain_of(world)
        rock, = terrain.features
        assert rock.height_m == 0.08
        assert abs(rock.x_m - (fx + 0.08)) <= 0.05 and abs(rock.y_m - side) <= 0.05
        # on the 5 cm grid the rock's top node is below its crest (6.7 cm here)
        assert 0.06 <= float(terrain.heights.max()) <= 0.08
    elif obstacle == "slope":
        assert z(fx + RAMP_RUN_M / 2) == pytest.approx(0.04, abs=1e-9)
        assert z(fx + RAMP_RUN_M + 1.0) == pytest.approx(0.08, abs=1e-9)
    else:
        xs = np.linspace(fx, fx + 3.0, 301)
        hs = terrain_height_m(world, xs, np.full(301, side))
        assert np.max(np.abs(hs)) <= 0.08 + 1e-9 and np.std(hs) > 0.005


def _synthetic_rows(mass: float, n: int = 40) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        v, h = rng.uniform(0.2, 1.5), rng.uniform(0.02, 0.3)
        e = 0.5 * mass * v * v * fit.cos2_psi(np.array(h), R)
        rows.append({"case_id": f"c{i // 2}", "axle": "front" if i % 4 < 2 else "rear",
                     "wheel": ("left", "right")[i % 2], "time_s": float(i % 4 // 2),
                     "speed_mps": v, "height_m": h, "measured_j": float(e),
                     "predicted_j": paper_energy_j(v, h, ROBOT)})
    return rows


def test_effective_mass_fit_recovers_a_known_mass() -> None:
    """Impacts generated with m = 20 kg: every effective mass, the quantile fit, the paper's
    ratio (20 / 50) are exact (1e-9); the fitted model is then exact (error 0)."""
    rows = _synthetic_rows(20.0)
    m = fit.effective_mass_kg(fit.column(rows, "measured_j"), fit.column(rows, "speed_mps"),
                              fit.column(rows, "height_m"), R)
    np.testing.assert_allclose(m, 20.0, rtol=1e-9)
    f = fit.fit_effective_mass(rows, R)
    assert f.mass_kg == pytest.approx(20.0, rel=1e-9)
    assert f.error == pytest.approx(0.0, abs=1e-9)
    s = fit.ratio_stats(fit.column(rows, "measured_j"), fit.column(rows, "predicted_j"))
    assert s.n == 40 and s.median == pytest.approx(0.4, rel=1e-9)
    assert s.max == pytest.approx(0.4, rel=1e-9) and s.conservative_share == 1.0


def test_ratio_stats_percentiles_and_stated_error() -> None:
    pred = np.ones(101)
    meas = np.linspace(0.0, 2.0, 101)
    s = fit.ratio_stats(meas, pred)
    assert (s.median, s.p5, s.p95, s.max) == pytest.approx((1.0, 0.1, 1.9, 2.0), abs=1e-12)
    assert s.conservative_share == pytest.approx(51 / 101)
    assert fit.stated_error(meas, pred) == pytest.approx(0.98, abs=1e-12)  # q99 = 1.98
    assert fit.stated_error(0.5 * meas, pred) == 0.0  # 0.99 <= 1: floored
    # Zero / NaN predictions are left out.
    s2 = fit.ratio_stats(np.array([1.0, 1.0, np.nan]), np.array([0.0, 2.0, 1.0]))
    assert s2.n == 1 and s2.median == 0.5


def test_cos2_fit_recovers_a_and_b() -> None:
    rows = _synthetic_rows(1.0)
    for r in rows:  # measured with m_eff = 5 + 20 cos^2 Psi
        c = float(fit.cos2_psi(np.array(r["height_m"]), R))
        r["measured_j"] = 0.5 * (5.0 + 20.0 * c) * r["speed_mps"] ** 2 * c
    f = fit.fit_cos2_mass(rows, R, "front")
    assert f is not None
    assert (f.a_kg, f.b_kg) == pytest.approx((5.0, 20.0), rel=1e-9)
    assert f.rms_relative_error == pytest.approx(0.0, abs=1e-9)


def test_wheel_order() -> None:
    rows = [
        {"case_id": "a", "axle": "front", "wheel": "fl", "time_s": 1.0},
        {"case_id": "a", "axle": "front", "wheel": "fr", "time_s": 1.2},
        {"case_id": "a", "axle": "front", "wheel": "fl", "time_s": 2.0},
        {"case_id": "b", "axle": "front", "wheel": "fr", "time_s": 1.0},
        {"case_id": "b", "axle": "front", "wheel": "fl", "time_s": 1.001},
    ]
    assert fit.wheel_order(rows) == ["first", "second", "repeat", "first", "first"]


def _result(case_id: str, n: int) -> CaseResult:
    rows = tuple({**{k: 0.0 for k in ROW_COLUMNS}, "case_id": case_id, "wheel": f"w{i}",
                  "mapped_height_m": math.nan} for i in range(n))
    return CaseResult(case_id, "crossed", rows, 1.0, 3)


def test_store_resumes_and_drops_unfinished_rows(tmp_path) -> None:
    s = SweepStore(tmp_path).open()
    s.add(_result("a", 2))
    s.add(_result("b", 0))  # a case without impacts is still done
    s2 = SweepStore(tmp_path).open()
    assert s2.done("a") and s2.done("b") and not s2.done("c")
    assert [r["wheel"] for r in s2.rows] == ["w0", "w1"]
    assert s2.rows[0]["mapped_height_m"] == ""  # NaN written as an empty cell
    # A crash after the impact rows of "c" but before its case row: "c" is dropped.
    SweepStore._append(s2.impacts_path, ROW_COLUMNS,
                       [{k: 1 for k in ROW_COLUMNS} | {"case_id": "c"}])
    s3 = SweepStore(tmp_path).open()
    assert not s3.done("c") and len(s3.rows) == 2
    # Derived columns are written, then dropped again on the next open.
    s3.write_derived([{"ratio": 0.5, "fitted_j": 1.0, "fitted_from_map_j": math.nan,
                       "impact_order": "first"}] * 2)
    assert "impact_order" in s3.impacts_path.read_text().splitlines()[0]
    s4 = SweepStore(tmp_path).open()
    assert set(s4.rows[0]) == set(ROW_COLUMNS) and len(s4.rows) == 2
    s4.add(_result("d", 1))
    assert len(SweepStore(tmp_path).open().rows) == 3


def test_closed_loop_check_and_cache(tmp_path) -> None:
    runs = [
        {"key": "a", "scenario": "s", "outcome": "goal", "risk_threshold_j": 3.0,
         "max_wheel_energy_j": 4.0, "impacts": [{"measured_j": 2.0}, {"measured_j": 3.2}]},
        {"key": "b", "scenario": "s", "outcome": "goal", "risk_threshold_j": 0.0,
         "max_wheel_energy_j": 0.06, "impacts": []},
        {"key": "c", "scenario": "s", "outcome": "goal", "risk_threshold_j": 3.0,
         "max_wheel_energy_j": 1.0, "impacts": [{"measured_j": 3.4}]},
    ]
    checks = check_runs(runs, error=0.1)  # limit 3.3 J for the 3 J runs
    assert [c.exceeds for c in checks] == [False, False, True]
    assert checks[0].measured_j == 3.2 and checks[1].measured_j == 0.0
    assert [c.exceeds for c in check_runs(runs, error=0.0)] == [True, False, True]
    cache = ClosedLoopCache(tmp_path / "cl.json")
    cache.add(runs[0])
    assert ClosedLoopCache(tmp_path / "cl.json").results == {"a": runs[0]}
    spec = ClosedLoopSpec("/x/speed_bump.toml", 3.0, 0, 14.0)
    assert spec.key == "speed_bump-thr3-s0-14s"
    assert ClosedLoopSpec("/x/curb.toml", 40.0).key == "curb-thr40-s0-default"


def test_local_executor_keeps_task_order() -> None:
    seen = []
    assert execute(abs, [-3, -1, -2], jobs=2, on_result=lambda t, r: seen.append(r)) == [3, 1, 2]
    assert sorted(seen) == [1, 2, 3]
    assert execute(abs, [-1], jobs=1) == [1]
    with pytest.raises(ExecutorError):
        execute(abs, [1], jobs=0)
    with pytest.raises(ExecutorError):
        execute(abs, [1], address="auto")
    with pytest.raises(ExecutorError):
        execute(abs, [1], executor="slurm")  # type: ignore[arg-type]


def test_risk_model_is_selectable_and_paper_by_default() -> None:
    assert ROBOT.risk_model == "paper"
    assert ROBOT.risk_mass_kg == ROBOT.mass_kg == 50.0
    assert WheelModel.from_robot(ROBOT).mass_kg == 50.0
    # The shipped fitted parameters are a real fit (see testbed validate), not the placeholder.
    assert 5.0 < ROBOT.risk_fitted_mass_kg < ROBOT.mass_kg
    assert ROBOT.risk_fitted_error > 0.0
    fitted = dataclasses.replace(ROBOT, risk_model="fitted")
    wm = WheelModel.from_robot(fitted)
    assert wm.mass_kg == ROBOT.risk_fitted_mass_kg
    # r(1 m/s, H >= R) = 1/2 m_fit v^2 (was 25 J with 50 kg).
    assert wm.energy_j(1.0, 0.3) == pytest.approx(0.5 * ROBOT.risk_fitted_mass_kg, rel=1e-12)
    with pytest.raises(ConfigError) as err:
        from_mapping(RobotConfig, {"risk_model": "magic"}, source="t.toml")
    assert err.value.field == "risk_model"
    with pytest.raises(ConfigError):
        from_mapping(RobotConfig, {"risk_fitted_mass_kg": -1.0}, source="t.toml")


def test_impact_records_its_contact_point() -> None:
    objects = [box_object("ground", "ground", (-1, -1, -1), (1, 1, 0)),
               box_object("step", "curb", (0, -1, -1), (1, 1, 0.06))]
    det = ImpactDetector(ROBOT, objects=objects, dt_s=0.0005)
    psi = math.radians(50.0)
    normal = (-math.cos(psi), 0.0, math.sin(psi))
    t = 0.0
    for k, pen in enumerate([0.0] * 5 + [0.001, 0.004, 0.002] + [0.0] * 60):
        t += 0.0005
        objs = [ObjectContact("ground", 1, 120.0, 0.0008, 0.0, (0, 0, 1), (0, 0, 0), 1)]
        if pen > 0:
            objs.append(ObjectContact("step", 2, 150_000 * pen, pen, 0.0, normal,
                                      (0.01 * k, 0.2, 0.06), 1))
        w = WheelContact("front_left_wheel", 120.0, pen, 0.0, "ground", tuple(objs),
                         (0, 0, 0.25), (1.0, 0, 0))
        det.update(t, WheelContacts(t, (w,)))
    det.flush()
    assert len(det.impacts) == 1
    assert det.impacts[0].contact_point_m == pytest.approx((0.05, 0.2, 0.06))


@pytest.mark.parametrize("argv", [
    ["validate", "--jobs", "0"],
    ["validate", "--robot", "/nonexistent/robot.toml"],
    ["validate", "--obstacles", "pothole,rocks"],
    ["validate", "--obstacles", ","],
])
def test_cli_bad_flags_exit_2(argv, capsys) -> None:
    from testbed.cli.main import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "testbed: error:" in err and len(err.strip().splitlines()) == 1
    if "--obstacles" in argv:
        assert "--obstacles" in err


def test_cli_address_needs_ray_executor(tmp_path, capsys) -> None:
    from testbed.cli.main import main

    argv = ["validate", "--out", str(tmp_path), "--address", "auto", "--no-closed-loop",
            "--quiet"]
    assert main(argv) == 2
    assert "--address needs --executor ray" in capsys.readouterr().err


def test_write_fit_replaces_the_two_lines(tmp_path) -> None:
    from testbed.cli.commands.validate import write_fit

    p = tmp_path / "r.toml"
    p.write_text('mass_kg = 50.0\nrisk_fitted_mass_kg = 50.0   # kg\nrisk_fitted_error = 0.0\n')
    write_fit(p, 31.234, 0.5871)
    assert p.read_text() == ('mass_kg = 50.0\nrisk_fitted_mass_kg = 31.23   # kg\n'
                             'risk_fitted_error = 0.587\n')
    q = tmp_path / "q.toml"
    q.write_text("mass_kg = 50.0\n")
    with pytest.raises(ConfigError):
        write_fit(q, 30.0, 0.1)


def test_failing_closed_loop_run_is_reported_not_raised(tmp_path) -> None:
    """A scenario the runner cannot load gives outcome "error" with the message."""
    from testbed.validation.closed_loop import run_closed_loop

    pytest.importorskip("testbed.loop.runner", reason="the closed loop is not in this tree")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is not toml [")
    res = run_closed_loop(ClosedLoopSpec(str(bad), 3.0, 0, 1.0, str(tmp_path)))
    assert res["outcome"] == "error" and res["key"] == "bad-thr3-s0-1s"
    assert res["error"] and res["impacts"] == []
