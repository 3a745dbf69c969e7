"""``testbed evaluate``'s work: load the suite, make the runs that are not recorded yet, write the
reports (:func:`evaluate`)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from testbed.evaluate import aggregate, report
from testbed.evaluate.executors import ExecutorError, execute, ray_available
from testbed.evaluate.matrix import build_matrix
from testbed.evaluate.store import Store
from testbed.evaluate.suite import Suite, load_suite

DEFINITIONS = {
    "success": "the run ended with the outcome its group expects (expect: goal by default; "
               "stopped where stopping is right)",
    "risk violation": "an impact in /impacts whose measured energy exceeds threshold x (1 + "
                      "violation_margin); a run with one is a violating run",
    "plans over threshold": "executed plans whose exact E[r] exceeds the threshold "
                            "(shield.over_threshold)",
    "success / violation CI": "Wilson score interval at 95 %",
    "time to goal": "simulated seconds until the rear axle is within the goal tolerance "
                    "(goal runs only)",
    "path efficiency": "reference length (start projection to goal) / rear-axle path length",
    "score": "per run: success x min(1, optimal time / time to goal) - violation_penalty x "
             "risk violations, clipped to [0, 1]; optimal time = reference length / v_max; a "
             "correct stop (expect = stopped) scores 1 before the penalty; the mean over runs",
    "forbidden entries": "entries of any wheel contact point into world.forbidden_mask (closed "
                         "lanes, polygons, off the drivable road), per /vehicle/state sample",
    "missed deadlines": "controller steps longer than the control period (/control solve_ms)",
    "paired comparison": "runs of A and B on the same scenario, threshold, seed, duration; "
                         "wins/losses on success, and on time among pairs both reached the "
                         "goal (ties dropped); two-sided exact sign test",
    "overhead_s": "the job's wall time for a run minus the loop's own (wall_time_s - setup_s)",
}


def _line(text: str, stream: Any = None) -> None:
    print(text, file=stream or sys.stdout, flush=True)


def _run_line(i: int, n: int, record: dict[str, Any], broke: list[str]) -> str:
    m, spec = record["metrics"], record["spec"]
    if m.get("outcome") == "error":
        return f"[{i}/{n}] {spec['run_id']}: ERROR {m.get('error')}"
    ttg = m.get("time_to_goal_s")
    text = (f"[{i}/{n}] {spec['run_id']}: {m['outcome']}"
            + (f" in {ttg:.1f} s" if ttg is not None else f" at {m['sim_time_s']:.1f} s")
            + f", {'success' if m['success'] else 'no success'}, max measured "
            f"{m['max_measured_j']:.2f} J, {m['risk_violations']} violation(s), "
            f"{m['shield_fallbacks']} fallback(s), {m['wall_time_s']:.1f} s wall")
    return text + (f"  FAIL: {'; '.join(broke)}" if broke else "")


def resolve_worker(suite: Suite, jobs: int, override: str | None = None) -> str:
    """The runs' ``worker``: the flag's, else the suite's (default ``inline``: one process per
    run; on two cores it gave more runs per hour than a worker process per run at --jobs 1 and
    2, see :mod:`testbed.bench.evaluate`). ``jobs`` is not used yet."""
    del jobs
    return override or suite.worker


def evaluate(suite_path: str | Path, out_dir: str | Path | None = None, *, jobs: int = 1,
             executor: str = "local", address: str | None = None, resume: bool = False,
             worker: str | None = None, quiet: bool = False,
             on_record: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the suite's unrecorded runs and write the reports; the summary (``summary.json``).

    Raises:
        ConfigError: a bad suite (before any run); ExecutorError: Ray missing, bad --jobs.
    """
    suite = load_suite(suite_path)
    specs = build_matrix(suite)
    if jobs < 1:
        raise ExecutorError(f"--jobs must be >= 1, got {jobs}")
    if executor == "ray" and not ray_available():
        raise ExecutorError("--executor ray needs Ray: pip install -e '.[ray]' "
                            "(or 'ray>=2.9,<3')")
    if executor not in ("local", "ray"):
        raise ExecutorError(f"unknown executor {executor!r} (local or ray)")
    out = Path(out_dir) if out_dir is not None else Path("logs") / "evaluate" / suite.name
    store = Store(out)
    store.prepare(suite.name, str(suite.path), specs, resume)
    done = store.finished(specs) if resume else {}
    todo = [s for s in specs if s.run_id not in done]
    mode = resolve_worker(suite, jobs, worker)
    say = (lambda *a, **k: None) if quiet else _line
    say(f"suite {suite.name}: {len(specs)} runs, {len(done)} recorded, {len(todo)} to run "
        f"({executor}, {jobs} job(s), worker {mode}); results in {out}", sys.stderr)
    tasks = [{"spec": s.to_json(), "out_dir": str(out.resolve()), "worker": mode,
              "margin": suite.violation_margin, "penalty": suite.violation_penalty}
             for s in todo]
    new: dict[str, dict[str, Any]] = {}
    state = {"running": 0, "failed": 0, "t0": time.perf_counter()}

    def on_start(running: int) -> None:
        state["running"] = running

    def on_result(record: dict[str, Any]) -> None:
        if record["result"].get("outcome") == "interrupted":  # Ctrl-C / SIGTERM in the run
            raise KeyboardInterrupt(record["spec"]["run_id"])
        store.save(record)
        new[record["spec"]["run_id"]] = record
        if on_record is not None:
            on_record(record)
        row = aggregate.flatten(record)
        _, broke = aggregate.check_criteria(suite.criteria, [row])
        errs = broke[row["run_id"]]
        if row.get("outcome") in ("error", "interrupted") or errs:
            state["failed"] += 1
        finished = len(new)
        state["running"] = max(0, min(state["running"], len(todo) - finished))
        say(_run_line(len(done) + finished, len(specs), record, errs))
        elapsed = time.perf_counter() - state["t0"]
        left = (len(todo) - finished) * elapsed / finished
        say(f"progress: {len(done) + finished}/{len(specs)} done, {state['running']} running, "
            f"{state['failed']} failed, ~{left:.0f} s left", sys.stderr)

    t0 = time.perf_counter()
    if todo:
        execute(tasks, jobs=jobs, executor=executor, address=address, on_start=on_start,
                on_result=on_result)
    elapsed = time.perf_counter() - t0
    records = [done.get(s.run_id) or new[s.run_id] for s in specs
               if s.run_id in done or s.run_id in new]
    summary = summarize_records(suite, records, out)
    summary["execution"] = {"executed": len(new), "skipped": len(done), "jobs": jobs,
                          "executor": executor, "worker": mode, "elapsed_s": elapsed}
    report.write_json(out / "summary.json", summary)
    say(f"suite criteria {'passed' if summary['passed'] else 'FAILED'}; "
        f"{summary['failed_runs']} run(s) failing a per-run criterion; reports in {out}",
        sys.stderr)
    return summary


def summarize_records(suite: Suite, records: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Aggregates, criteria and every report file of ``records`` in ``out``."""
    rows = [aggregate.flatten(r) for r in records]
    criteria, per_run = aggregate.check_criteria(suite.criteria, rows)
    controllers = list(dict.fromkeys(r["controller_id"] for r in rows))
    by_ct = aggregate.grouped(rows, ("controller_id", "threshold_j"))
    summary: dict[str, Any] = {
        "suite": suite.name,
        "description": suite.description,
        "suite_path": str(suite.path),
        "runs": len(rows),
        "errors": sum(1 for r in rows if r.get("outcome") == "error"),
        "failed_runs": sum(1 for r in rows if per_run.get(r["run_id"])
                           or r.get("outcome") == "error"),
        "passed": all(c["passed"] for c in criteria),
        "criteria": criteria,
        "run_failures": {k: v for k, v in per_run.items() if v},
        "overall": aggregate.summarize(rows),
        "by_controller_threshold": by_ct,
        "by_family": aggregate.grouped(rows, ("family", "controller_id", "threshold_j")),
        "paired": aggregate.paired_comparisons(rows, controllers),
        "definitions": DEFINITIONS,
    }
    report.write_csv(out / "runs.csv", rows)
    summary["parquet"] = report.write_parquet(out / "runs.parquet", rows)
    (out / "summary.md").write_text(report.markdown(summary), encoding="utf-8")
    summary["plots"] = report.plots(out, rows, by_ct) if rows else []
    report.junit(out / "junit.xml", summary, rows, per_run)
    report.write_json(out / "summary.json", summary)
    return summary
