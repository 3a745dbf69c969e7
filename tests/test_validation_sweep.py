"""`testbed validate --quick` end to end (the quick sweep with lidar and mapper, 2 processes):
the relations the issue asks for, the CSV's columns, plots, summary, resume, determinism."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from testbed.cli.main import main
from testbed.robot import load_robot
from testbed.sim.impacts import paper_energy_j
from testbed.validation.cases import TERRAIN_OBSTACLES, ValidationCase, quick_sweep
from testbed.validation.closed_loop import ClosedLoopCache, quick_specs
from testbed.validation.report import MAPPED_H_TOLERANCE_M
from testbed.validation.runner import run_case
from testbed.validation.sweep import ValidateOptions, validate

ROBOT = load_robot()


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("validate_quick")
    argv = ["validate", "--quick", "--out", str(out), "--jobs", "2", "--no-closed-loop",
            "--json"]
    return out, argv


def _run_json(argv, capsys) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _rows(path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_quick_sweep_findings_and_resume(quick, capsys) -> None:
    out, argv = quick
    f = _run_json(argv, capsys)
    assert f["computed_cases"] == len(quick_sweep()) and f["reused_cases"] == 0
    # At least 20 impacts; the paper's model is conservative for >= 90 % of them; every ratio
    # finite and in [0, 1.5) (0: the second wheel of a slanted approach may stay below its
    # static share).
    assert f["impacts"] >= 20
    p = f["paper"]
    assert p["n"] == f["impacts"]
    assert p["conservative_share"] >= 0.9
    assert 0.0 <= p["p5"] <= p["median"] <= p["p95"] <= p["max"] < 1.5
    every_row = _rows(out / "impacts.csv")
    rows = [r for r in every_row if r["obstacle"] not in TERRAIN_OBSTACLES]
    assert len(rows) == f["impacts"]
    for col in ("case_id", "obstacle", "angle_deg", "commanded_speed_mps", "speed_mps",
                "height_m", "mapped_height_m", "predicted_j", "predicted_from_map_j",
                "measured_j", "wheel", "fitted_j", "ratio", "impact_order"):
        assert col in rows[0], col
    ratios = np.array([float(r["ratio"]) for r in rows])
    assert np.all(np.isfinite(ratios)) and np.all((ratios >= 0) & (ratios < 1.5))
    for r in every_row:
        v, h, mh = float(r["speed_mps"]), float(r["height_m"]), float(r["mapped_height_m"])
        # Predictions are the paper's r for the row's speed and true / mapped H (1e-9).
        assert float(r["predicted_j"]) == pytest.approx(paper_energy_j(v, h, ROBOT), rel=1e-9)
        assert float(r["predicted_from_map_j"]) == pytest.approx(
            paper_energy_j(v, mh, ROBOT), rel=1e-9)
        assert float(r["fitted_j"]) == pytest.approx(
            float(r["predicted_j"]) * ROBOT.risk_fitted_mass_kg / ROBOT.mass_kg, rel=1e-9)
    # Mapped H at border impacts: all known, >= 90 % within the stated tolerance of true H.
    m = f["mapped_height"]
    assert m["unknown"] == 0 and m["with_map"] == m["border_impacts"] >= 20
    assert m["share_within_tolerance"] >= 0.9 and m["tolerance_m"] == MAPPED_H_TOLERANCE_M
    # The fit: a real mass between the smallest and the whole mass, conservative for ~95 %.
    ff = f["fresh_fit"]
    assert 5.0 < ff["mass_kg"] < ROBOT.mass_kg
    assert ff["conservative_share"] >= 0.9
    assert f["fit_drift"]["mass_rel"] == pytest.approx(
        (ff["mass_kg"] - ROBOT.risk_fitted_mass_kg) / ROBOT.risk_fitted_mass_kg, rel=1e-9)
    # Outputs.
    for name in ("predicted_vs_measured.png", "ratio_vs_height.png", "ratio_vs_speed.png",
                 "mapped_vs_true_height.png", "predicted_vs_measured_terrain.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    summary = (out / "summary.md").read_text()
    assert f"| all, true H | {p['n']} | {p['median']:.3f} |" in summary
    # Resume: nothing recomputed, identical rows.
    before = _rows(out / "impacts.csv")
    f2 = _run_json(argv, capsys)
    assert f2["computed_cases"] == 0 and f2["reused_cases"] == len(quick_sweep())
    assert _rows(out / "impacts.csv") == before
    assert f2["paper"] == p


def test_cached_closed_loop_result_is_reused_and_checked(quick, capsys) -> None:
    """A cached closed-loop result (closed_loop.json, keyed by scenario/threshold/seed/duration)
    is not rerun; it is checked against threshold x (1 + the selected model's error)."""
    out, argv = quick
    if not (out / "impacts.csv").exists():
        _run_json(argv, capsys)
    spec = quick_specs(out / "closed_loop")[0]
    fake = {"key": spec.key, "scenario": "speed_bump", "outcome": "goal",
            "risk_threshold_j": spec.risk_threshold_j, "max_wheel_energy_j": 50.0,
            "impacts": [{"measured_j": 1.5 * spec.risk_threshold_j}]}
    ClosedLoopCache(out / "closed_loop.json").add(fake)
    f = validate(ValidateOptions(out_dir=out, quick=True, progress=False))
    assert f["computed_cases"] == 0 and f["computed_runs"] == 0 and f["reused_runs"] == 1
    cl = f["closed_loop"]
    assert cl["selected_model"] == "paper"
    assert cl["violations"] == [spec.key]  # 1.5 x threshold > threshold x (1 + error)
    assert cl["error"] == f["paper_error"] < 0.5
    assert spec.key in (out / "summary.md").read_text()


def test_quick_sweep_physics_relations(quick, capsys) -> None:
    """Per-case relations (reading the CSV of the quick sweep, running it if needed)."""
    out, argv = quick
    if not (out / "impacts.csv").exists():
        _run_json(argv, capsys)
    rows = _rows(out / "impacts.csv")
    cases = {r["case_id"]: r for r in _rows(out / "cases.csv")}
    by_case: dict[str, list[dict]] = {}
    for r in rows:
        by_case.setdefault(r["case_id"], []).append(r)
    # Straight, climbable approaches: both front wheels, then both rear wheels, L / v later
    # (10 %), at the commanded speed (5 %).
    straight = ValidationCase("curb_step", 0.06, 0.5, 0.0).case_id
    imps = by_case[straight]
    assert cases[straight]["outcome"] == "crossed"
    assert sorted(r["axle"] for r in imps) == ["front", "front", "rear", "rear"]
    t_front = min(float(r["time_s"]) for r in imps if r["axle"] == "front")
    t_rear = min(float(r["time_s"]) for r in imps if r["axle"] == "rear")
    assert t_rear - t_front == pytest.approx(ROBOT.wheelbase_m / 0.5, rel=0.1)
    for r in imps:
        assert float(r["speed_mps"]) == pytest.approx(0.5, rel=0.05)
    # Above the wheel radius the step is not climbable: the car stalls (or collides), the rear
    # wheels never reach it; the first contact is horizontal (Psi ~ 0, 3 deg) and the paper's
    # prediction is the whole kinetic energy 1/2 m v^2 (1e-9).
    high = ValidationCase("curb_step", 0.27, 0.6, 0.0).case_id
    assert cases[high]["outcome"] in ("stalled", "collision")
    assert all(r["axle"] == "front" for r in by_case[high])
    first = [r for r in by_case[high] if r["impact_order"] == "first"]
    assert len(first) == 2
    for r in first:
        assert abs(math.degrees(float(r["psi_rad"]))) < 3.0
        v = float(r["speed_mps"])
        assert float(r["predicted_j"]) == pytest.approx(0.5 * ROBOT.mass_kg * v * v, rel=1e-9)


def test_quick_sweep_terrain_features(quick, capsys) -> None:
    """The terrain cases of the quick sweep: impacts on a pothole's far rim and a rock (the
    right wheels' line) named after the feature, none on a slope; four wheel rows a case; the
    paper's model conservative for each feature's impacts with the feature's H (measured:
    0.07-0.74 for the pothole, 0.37-0.39 for the rock) and on the slope, where the tyres take
    ~0.05 J and the car holds its speed (3 %)."""
    out, argv = quick
    if not (out / "impacts.csv").exists():
        _run_json(argv, capsys)
    rows = [r for r in _rows(out / "impacts.csv") if r["obstacle"] in TERRAIN_OBSTACLES]
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["obstacle"], []).append(r)
    assert set(by) == set(TERRAIN_OBSTACLES)
    for feature, rs in by.items():
        wheels = [r for r in rs if r["row_kind"] == "wheel"]
        assert sorted(r["wheel"] for r in wheels) == sorted(
            ["front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel"])
        impacts = [r for r in rs if r["row_kind"] == "impact"]
        if feature in ("pothole", "pothole_narrow", "rock"):
            kind = "rock" if feature == "rock" else "pothole"
            assert impacts and all(r["hit"] == f"{kind}_0" for r in impacts)
            assert all(r["wheel"].endswith("right_wheel") for r in impacts)
            assert all(0.0 < float(r["height_m"]) <= float(r["nominal_height_m"]) + 0.002
                       for r in impacts)
        if feature == "slope":
            assert impacts == []
            for r in wheels:
                assert float(r["measured_j"]) < 0.1
                assert float(r["speed_mps"]) == pytest.approx(
                    float(r["commanded_speed_mps"]), rel=0.03)
    f = json.loads((out / "findings.json").read_text())
    for feature in ("pothole", "pothole_narrow", "rock"):
        assert f["terrain"][feature]["feature_h"]["conservative_share"] == 1.0
    assert f["terrain"]["slope"]["wheels"]["conservative_share"] == 1.0
    assert "## terrain features" in (out / "summary.md").read_text()


def test_case_is_deterministic() -> None:
    """Same case, same rows (lidar noise and face offset from the case's seed)."""
    case = ValidationCase("bump_block", 0.04, 1.5, 0.0)
    a, b = run_case(case), run_case(case)
    assert a.rows == b.rows and a.outcome == b.outcome and len(a.rows) == 4
