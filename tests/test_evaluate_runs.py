"""``testbed evaluate`` end to end on a two-run suite (9 s simulated each, shield off):

- ``pp-fast``: pure pursuit at 1.5 m/s into the 9 cm bump at 3 J: its border hits measure
  ~6 J, over the threshold (a risk violation: its JUnit testcase must fail);
- ``pp-slow``: pure pursuit at 0.5 m/s: 4.5 m in 9 s, nowhere near the bump (clean).

The evaluation runs with ``--jobs 2`` (the local pool); the other tests read its directory.
"""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from testbed.cli.main import main
from testbed.evaluate.executors import ray_available
from testbed.logs.reader import read_log

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "worlds" / "speed_bump.toml"
SUITE = f"""
name = "two"
log_points_every = 0
[[controllers]]
id = "pp-fast"
name = "pure-pursuit"
options = {{ speed_mps = 1.5 }}
[[controllers]]
id = "pp-slow"
name = "pure-pursuit"
options = {{ speed_mps = 0.5 }}
[[runs]]
scenarios = ["{SCENE}"]
controllers = ["pp-fast", "pp-slow"]
thresholds_j = [3.0]
duration_s = 9.0
shield = false
[[criteria]]
forbid_violations = true
max_violation_rate = 0.0
"""
#: timing fields and paths, which differ between two evaluations of the same runs
TIMINGS = ("wall_time_s", "setup_s", "real_time_factor", "real_time_factor_with_setup",
           "step_p50_ms", "step_p99_ms", "step_max_ms", "missed_deadlines")


def _records(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))}


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("evaluate")
    suite = tmp / "two.toml"
    suite.write_text(SUITE, encoding="utf-8")
    out = tmp / "out"
    code = main(["evaluate", str(suite), "--out", str(out), "--jobs", "2"])
    return suite, out, code


@pytest.mark.slow
def test_the_metrics_agree_with_the_runs_own_logs(evaluation) -> None:
    _, out, code = evaluation
    assert code == 1  # a per-run criterion and the violation rate fail
    records = _records(out)
    assert len(records) == 2
    by_controller = {r["spec"]["controller_id"]: r for r in records.values()}
    for cid, record in by_controller.items():
        m = record["metrics"]
        log = read_log(out / "logs" / f"{record['spec']['run_id']}.mcap")
        assert log.finished
        measured = [msg.data["measured_j"] for msg in log.topic("/impacts")]
        assert m["impacts"] == len(measured)
        assert m["risk_violations"] == sum(1 for e in measured if e > 3.0), cid
        assert m["max_measured_j"] == max(measured, default=0.0)
        states = log.topic("/vehicle/state")
        assert m["sim_time_s"] == pytest.approx(9.0, abs=0.05)
        assert m["outcome"] == "timeout" and not m["success"]
        assert m["path_length_m"] == pytest.approx(states[-1].data["x_m"] - states[0].data["x_m"],
                                                   rel=0.02)
        assert m["plans_over_threshold"] == record["result"]["shield"]["over_threshold"]
    assert by_controller["pp-fast"]["metrics"]["risk_violations"] >= 1
    assert by_controller["pp-slow"]["metrics"]["impacts"] == 0
    pids = {r["job"]["pid"] for r in records.values()}
    assert len(pids) == 2  # --jobs 2: the two runs in two job processes
    summary = json.loads((out / "summary.json").read_text())
    assert summary["passed"] is False and summary["failed_runs"] == 1
    (agg,) = [a for a in summary["by_controller_threshold"] if a["controller_id"] == "pp-fast"]
    assert agg["violation_rate"] == 1.0 and agg["runs"] == 1
    assert {"runs.csv", "summary.md", "rates_vs_threshold.png", "energy_vs_threshold.png",
            "time_vs_threshold.png"} <= {p.name for p in out.iterdir()}


@pytest.mark.slow
def test_junit_fails_exactly_the_run_that_broke_a_criterion(evaluation) -> None:
    _, out, _ = evaluation
    root = ET.parse(out / "junit.xml").getroot()
    cases = {c.get("name"): c for c in root.iter("testcase")}
    assert len(cases) == 3 and root.get("tests") == "3"
    failing = {name for name, c in cases.items() if c.find("failure") is not None}
    fast = next(n for n in cases if "__pp-fast__" in n)
    assert failing == {fast, "suite-criteria"}
    assert "risk violation" in cases[fast].find("failure").get("message")
    assert root.get("failures") == "2"


@pytest.mark.slow
def test_resume_runs_only_what_is_not_recorded_and_repeats_its_metrics(evaluation, capsys,
                                                                       tmp_path) -> None:
    suite, first, _ = evaluation
    out = tmp_path / "out"
    shutil.copytree(first, out)
    before = _records(out)
    gone, kept = sorted(before)
    (out / "runs" / f"{gone}.json").unlink()
    kept_log = out / "logs" / f"{kept}.mcap"
    mtime = kept_log.stat().st_mtime_ns
    capsys.readouterr()
    # without --resume, a directory with results is refused before anything runs
    assert main(["evaluate", str(suite), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    main(["evaluate", str(suite), "--out", str(out), "--resume", "--worker", "process"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert len(lines) == 1 and gone in lines[0]  # one run made, the recorded one skipped
    assert kept_log.stat().st_mtime_ns == mtime
    after = _records(out)
    assert after[kept] == before[kept]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["execution"]["executed"] == 1 and summary["execution"]["skipped"] == 1
    # same suite and seed: the same metrics (timings aside), here in another worker mode
    again, then = after[gone]["metrics"], before[gone]["metrics"]
    for key in TIMINGS:
        again.pop(key), then.pop(key)
    assert again == then


@pytest.mark.slow
def test_compare_puts_two_evaluations_side_by_side(evaluation, capsys) -> None:
    _, out, _ = evaluation
    capsys.readouterr()
    assert main(["evaluate", "--compare", str(out), str(out), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {r["controller_id"] for r in rows} == {"pp-fast", "pp-slow"}
    assert all(r["violation_rate_diff"] == 0 and r["success_rate_diff"] == 0 for r in rows)


@pytest.mark.skipif(not ray_available(), reason="ray is not installed")
@pytest.mark.slow
def test_the_ray_executor_runs_the_suite(evaluation, tmp_path) -> None:
    suite, _, _ = evaluation
    out = tmp_path / "ray"
    main(["evaluate", str(suite), "--out", str(out), "--executor", "ray", "--jobs", "2"])
    records = _records(out)
    assert len(records) == 2
    assert sum(r["metrics"]["risk_violations"] > 0 for r in records.values()) == 1
