"""``testbed evaluate``: suite validation, the shipped suites, the statistics (no runs here)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from testbed.cli.main import main
from testbed.evaluate.aggregate import check_criteria, paired_comparisons, sign_test, wilson
from testbed.evaluate.executors import ray_available
from testbed.evaluate.matrix import build_matrix, family_of
from testbed.evaluate.metrics import reference_length_m, run_score
from testbed.evaluate.suite import Criterion, load_suite

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "worlds" / "speed_bump.toml"

GOOD = f"""
name = "t"
[[controllers]]
id = "pp"
name = "pure-pursuit"
options = {{ speed_mps = 1.0 }}
[[runs]]
scenarios = ["{SCENE}"]
controllers = ["pp", "speed-cap"]
thresholds_j = [0.0, 3.0]
seeds = [0, 1]
duration_s = 2.0
"""


def _suite(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "suite.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_suite_expands_to_its_run_matrix(tmp_path) -> None:
    suite = load_suite(_suite(tmp_path, GOOD))
    specs = build_matrix(suite)
    assert len(specs) == 2 * 2 * 2
    assert len({s.run_id for s in specs}) == len(specs)
    assert {s.controller_id for s in specs} == {"pp", "speed-cap"}
    pp = next(s for s in specs if s.controller_id == "pp")
    assert pp.controller_name == "pure-pursuit" and pp.controller_options == {"speed_mps": 1.0}
    assert all(s.duration_s == 2.0 and s.shield and s.expect == "goal" for s in specs)


@pytest.mark.parametrize(("change", "field"), [
    (("thresholds_j = [0.0, 3.0]", "thresholds_j = [0.0, -3.0]"), "runs[0].thresholds_j[1]"),
    (("thresholds_j = [0.0, 3.0]", "thresholds_j = []"), "runs[0].thresholds_j"),
    (("seeds = [0, 1]", "seeds = []"), "runs[0].seeds"),
    (("\"pp\", \"speed-cap\"", "\"pp\", \"no-such-planner\""), "runs[0].controllers[1]"),
    ((str(SCENE), str(SCENE.with_name("missing.toml"))), "runs[0].scenarios[0]"),
    (("speed_mps = 1.0", "speed_mps = -1.0"), "controllers[0].options.speed_mps"),
    (("duration_s = 2.0", "duration_s = 2.0\nbogus = 1"), "runs[0].bogus"),
])
def test_a_bad_suite_is_one_error_line_naming_the_field_before_any_run(tmp_path, capsys, change,
                                                                       field) -> None:
    path = _suite(tmp_path, GOOD.replace(*change))
    out = tmp_path / "out"
    assert main(["evaluate", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("testbed: error: "), err
    assert field in err[0] and str(path) in err[0]
    assert not out.exists()  # nothing ran, nothing was written


def test_an_empty_run_list_and_a_glob_matching_nothing_are_refused(tmp_path, capsys) -> None:
    path = _suite(tmp_path, 'name = "t"\n')
    assert main(["evaluate", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "runs: needs at least one [[runs]] group" in capsys.readouterr().err
    path = _suite(tmp_path, GOOD.replace(str(SCENE), str(tmp_path / "nothing_*.toml")))
    assert main(["evaluate", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "no scenario file matches" in capsys.readouterr().err


@pytest.mark.skipif(ray_available(), reason="ray is installed")
def test_the_ray_executor_without_ray_is_one_error_line(tmp_path, capsys) -> None:
    path = _suite(tmp_path, GOOD)
    assert main(["evaluate", str(path), "--executor", "ray", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs Ray" in err[0]
    assert not (tmp_path / "o").exists()


def test_the_shipped_suites_load() -> None:
    paper = build_matrix(load_suite(ROOT / "suites" / "paper.toml"))
    assert sorted((s.scenario, s.threshold_j, s.expect) for s in paper) == [
        ("speed_bump", 0.0, "goal"), ("speed_bump", 3.0, "goal"), ("speed_bump", 40.0, "goal"),
        ("speed_bump_lane_closed", 0.0, "stopped")]
    assert {s.controller_id for s in paper} == {"nmpc"}
    gen = build_matrix(load_suite(ROOT / "suites" / "generalization.toml"))
    assert len(gen) >= 40
    assert {s.controller_id for s in gen} == {"nmpc", "pure-pursuit", "speed-cap"}
    assert {"bump_moved", "bump_resized", "bump_doubled", "noisy_lidar"} <= {s.family for s in gen}
    terrain = build_matrix(load_suite(ROOT / "suites" / "terrain.toml"))
    assert len(terrain) == 2 * 4 * 2
    assert {s.family for s in terrain} == {"rough_field_random", "slope_road_random"}


FAMILY = ROOT / "worlds" / "families" / "slope_road_random.toml"


def test_a_family_in_a_suite_runs_its_samples(tmp_path) -> None:
    """A family file with ``samples = 3`` is three scenarios ``<family>-0 .. 2``: each spec's
    scenario is the family's sample of the suite's seed, written as a scenario file for the
    run, with its own pair key; plain scenarios keep their run ids."""
    from testbed.world import load_scenario
    from testbed.world.families import load_family

    text = GOOD + f"""
[[runs]]
scenarios = ["{FAMILY}"]
controllers = ["speed-cap"]
thresholds_j = [3.0]
samples = 3
sample_seed = 7
"""
    specs = build_matrix(load_suite(_suite(tmp_path, text)))
    plain = build_matrix(load_suite(_suite(tmp_path, GOOD)))
    assert [s.run_id for s in specs[:len(plain)]] == [s.run_id for s in plain]
    samples = [s for s in specs if s.sample is not None]
    assert [s.scenario for s in samples] == [f"slope_road_random-{k}" for k in range(3)]
    assert {s.family for s in samples} == {"slope_road_random"}
    assert len({s.pair_key for s in samples}) == 3
    family = load_family(FAMILY)
    for k, spec in enumerate(samples):
        drawn = family.sample(k, 7)
        assert spec.load_scenario().world == drawn.world
        written = spec.scenario_file(tmp_path / "out")
        assert written == tmp_path / "out" / "scenarios" / f"slope_road_random-{k}.toml"
        assert load_scenario(written).world == drawn.world


@pytest.mark.parametrize(("extra", "needle"), [
    (f'[[runs]]\nscenarios = ["{FAMILY}"]\n', "runs[1].samples: the group has scenario "
     "families"),
    ("[[runs]]\nscenarios = [\"" + str(SCENE) + "\"]\nsamples = 2\n",
     "runs[1].samples: only for scenario families"),
    (f'[[runs]]\nscenarios = ["{FAMILY}"]\nsamples = 0\n', "runs[1].samples"),
])
def test_family_groups_without_samples_or_samples_without_families_are_refused(
        tmp_path, capsys, extra, needle) -> None:
    path = _suite(tmp_path, GOOD + extra)
    assert main(["evaluate", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_statistics_against_hand_values() -> None:
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(0, 1)
    assert lo == 0.0 and math.isclose(hi, 0.7935, abs_tol=1e-4)
    lo, hi = wilson(8, 10)
    assert math.isclose(lo, 0.4902, abs_tol=1e-4) and math.isclose(hi, 0.9433, abs_tol=1e-4)
    assert sign_test(0, 0) == 1.0
    assert sign_test(5, 0) == sign_test(0, 5) == 0.0625
    assert math.isclose(sign_test(9, 1), 22 / 1024)
    assert family_of("bump_moved_2.toml") == "bump_moved" and family_of("curb.toml") == "curb"
    assert math.isclose(reference_length_m([[0, -1.5], [36, -1.5]], (0, -1.5), (32, -1.5)), 32)
    assert run_score(True, "goal", 40.0, 20.0, 0, 0.5) == 0.5
    assert run_score(True, "goal", 40.0, 20.0, 1, 0.5) == 0.0
    assert run_score(True, "stopped", None, 20.0, 0, 0.5) == 1.0
    assert run_score(False, "goal", None, 20.0, 0, 0.5) == 0.0


def test_paired_comparison_and_criteria_on_rows() -> None:
    def row(cid, seed, success, ttg, violated=False):
        return {"run_id": f"{cid}{seed}", "controller_id": cid, "threshold_j": 3.0,
                "family": "f", "scenario_path": "s", "seed": seed, "duration_s": None,
                "success": success, "time_to_goal_s": ttg, "violated": violated,
                "collided": False, "expect": "goal", "outcome": "goal" if success else "stopped",
                "risk_violations": int(violated), "max_measured_j": 5.0 if violated else 0.0}

    rows = [row("a", s, True, 20.0) for s in range(6)] + \
        [row("b", s, s < 1, 25.0 if s < 1 else None, violated=s == 2) for s in range(6)]
    (overall, per_thr) = paired_comparisons(rows, ["a", "b"])
    assert overall["pairs"] == 6 and overall["success_wins"] == 5 and overall["success_losses"] == 0
    assert overall["success_p"] == 0.0625 and overall["time_wins"] == 1
    assert per_thr["threshold_j"] == 3.0
    results, per_run = check_criteria(
        [Criterion(controller="b", min_success_rate=0.5, forbid_violations=True)], rows)
    assert results[0]["passed"] is False and results[0]["checks"][0]["value"] == 1 / 6
    assert [k for k, v in per_run.items() if v] == ["b2"]


def test_the_cli_module_imports_nothing_heavy() -> None:
    code = ("import sys, testbed.cli.commands.evaluate; "
            "print([m for m in ('numpy', 'pybullet', 'casadi', 'matplotlib') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().replace("'", '"')) == []


def test_parquet_is_written_only_when_pyarrow_is_importable(tmp_path) -> None:
    from testbed.evaluate.report import write_parquet

    rows = [{"run_id": "a", "seed": 0, "max_measured_j": 1.5, "success": True, "collision": None},
            {"run_id": "b", "seed": 1, "max_measured_j": 0, "success": False, "collision": "wall"}]
    path = tmp_path / "runs.parquet"
    try:
        import pyarrow.parquet as pq
    except ImportError:
        assert write_parquet(path, rows) is False and not path.exists()
        return
    assert write_parquet(path, rows) is True
    table = pq.read_table(path).to_pylist()
    assert [r["max_measured_j"] for r in table] == [1.5, 0.0] and table[1]["collision"] == "wall"


def test_the_wilson_interval_always_contains_the_rate() -> None:
    # at p = 0 or 1 rounding could leave the bound a hair past p (a negative error bar)
    for n in range(1, 120):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
