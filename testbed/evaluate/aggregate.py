"""Aggregates of an evaluation's runs, the paired comparison of controllers, the criteria.

Pure Python (no numpy): the definitions are

- ``success_rate`` = successes / runs, with its Wilson score interval at 95 % (z = 1.96):
  ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``; ``violation_rate`` = runs with
  at least one risk violation / runs (also with its interval); ``collision_rate`` likewise.
- ``mean_time_to_goal_s``: over the runs that reached the goal (None if none did).
- ``mean_score``: the mean of the runs' scores (:func:`testbed.evaluate.metrics.run_score`:
  BARN-style, success x min(1, optimal time / time to goal) - penalty x violations, in [0, 1]).
- Paired comparison of controllers A and B: the runs they share (same scenario file, threshold,
  seed and duration). On success, A wins a pair where A succeeded and B did not (and loses the
  reverse); on time, among the pairs where both reached the goal, A wins when it was faster by
  more than 1 ms of simulated time. Ties are dropped, and the two-sided exact sign test gives
  ``p = min(1, 2 * sum_{k <= min(w, l)} C(w + l, k) / 2^(w + l))`` (1 without untied pairs).

Errored runs count as runs without success (and without a violation).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

from testbed.evaluate.matrix import RunSpec

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a proportion ((0, 1) for n = 0)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval contains p in exact arithmetic; rounding can leave it a hair outside at
    # p = 0 or 1 (then a plot's error bar would be negative)
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign-test p-value of ``wins`` against ``losses`` (ties excluded)."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2.0 * tail)


def flatten(record: dict[str, Any]) -> dict[str, Any]:
    """One row of ``runs.csv``: the spec, the metrics and the job's timing."""
    spec, metrics, job = record["spec"], record.get("metrics", {}), record.get("job", {})
    row = {k: spec[k] for k in ("run_id", "scenario", "family", "controller_id",
                                "controller_name", "threshold_j", "seed", "duration_s",
                                "shield", "expect")}
    row["controller_options"] = spec["controller_options_json"]
    row.update(metrics)
    row.setdefault("success", False)
    row.setdefault("violated", False)
    row.setdefault("collided", False)
    row["overhead_s"] = job.get("overhead_s")
    row["task_s"] = job.get("task_s")
    row["scenario_path"] = RunSpec.from_json(spec).scenario_key  # a family's sample: its own
    return row


def _mean(values: Iterable[Any]) -> float | None:
    vals = [float(v) for v in values if isinstance(v, int | float) and not isinstance(v, bool)
            and math.isfinite(v)]
    return sum(vals) / len(vals) if vals else None


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The aggregate of a set of runs (module docstring)."""
    n = len(rows)
    k = sum(1 for r in rows if r["success"])
    v = sum(1 for r in rows if r["violated"])
    c = sum(1 for r in rows if r["collided"])
    return {
        "runs": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci95": list(wilson(k, n)),
        "violating_runs": v,
        "violation_rate": v / n if n else None,
        "violation_ci95": list(wilson(v, n)),
        "collisions": c,
        "collision_rate": c / n if n else None,
        "errors": sum(1 for r in rows if r.get("outcome") == "error"),
        "mean_time_to_goal_s": _mean(r.get("time_to_goal_s") for r in rows),
        "mean_path_efficiency": _mean(r.get("path_efficiency") for r in rows),
        "mean_score": _mean(r.get("score", 0.0) for r in rows) if n else None,
        "max_measured_j": max((r.get("max_measured_j") or 0.0 for r in rows), default=0.0),
        "mean_max_measured_j": _mean(r.get("max_measured_j") for r in rows),
        "risk_violations": sum(r.get("risk_violations") or 0 for r in rows),
        "plans_over_threshold": sum(r.get("plans_over_threshold") or 0 for r in rows),
        "shield_fallbacks": sum(r.get("shield_fallbacks") or 0 for r in rows),
        "forbidden_entries": sum(r.get("forbidden_entries") or 0 for r in rows),
        "missed_deadlines": sum(r.get("missed_deadlines") or 0 for r in rows),
        "mean_step_p99_ms": _mean(r.get("step_p99_ms") for r in rows),
    }


def grouped(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """:func:`summarize` per distinct value of ``keys`` (in first-seen order)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    return [{**dict(zip(keys, key, strict=True)), **summarize(g)}
            for key, g in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0])))]


def _pairs(rows: list[dict[str, Any]], a: str, b: str,
           where: Callable[[dict[str, Any]], bool]) -> list[tuple[dict, dict]]:
    def key(r):
        return (r["scenario_path"], r["threshold_j"], r["seed"], r["duration_s"])

    mine = {key(r): r for r in rows if r["controller_id"] == a and where(r)}
    theirs = {key(r): r for r in rows if r["controller_id"] == b and where(r)}
    return [(mine[k], theirs[k]) for k in mine if k in theirs]


def compare_pair(pairs: list[tuple[dict, dict]]) -> dict[str, Any]:
    sw = sum(1 for x, y in pairs if x["success"] and not y["success"])
    sl = sum(1 for x, y in pairs if y["success"] and not x["success"])
    both = [(x["time_to_goal_s"], y["time_to_goal_s"]) for x, y in pairs
            if x.get("time_to_goal_s") is not None and y.get("time_to_goal_s") is not None]
    tw = sum(1 for tx, ty in both if tx < ty - 1e-3)
    tl = sum(1 for tx, ty in both if ty < tx - 1e-3)
    return {"pairs": len(pairs), "success_wins": sw, "success_losses": sl,
            "success_p": sign_test(sw, sl), "time_pairs": len(both), "time_wins": tw,
            "time_losses": tl, "time_p": sign_test(tw, tl)}


def paired_comparisons(rows: list[dict[str, Any]], controllers: list[str]) -> list[dict[str, Any]]:
    """Every ordered pair (A before B in ``controllers``): overall and per threshold."""
    out = []
    thresholds = sorted({r["threshold_j"] for r in rows})
    for i, a in enumerate(controllers):
        for b in controllers[i + 1:]:
            overall = _pairs(rows, a, b, lambda r: True)
            if not overall:
                continue
            out.append({"a": a, "b": b, "threshold_j": None, **compare_pair(overall)})
            for thr in thresholds:
                pairs = _pairs(rows, a, b, lambda r, thr=thr: r["threshold_j"] == thr)
                if pairs:
                    out.append({"a": a, "b": b, "threshold_j": thr, **compare_pair(pairs)})
    return out


def check_criteria(criteria: Iterable[Any], rows: list[dict[str, Any]]
                   ) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """The suite-level checks of each criterion, and per run id the per-run criteria it broke."""
    results: list[dict[str, Any]] = []
    per_run: dict[str, list[str]] = {r["run_id"]: [] for r in rows}
    for c in criteria:
        sel = [r for r in rows if c.selects(r["controller_id"], r["threshold_j"], r["family"])]
        agg = summarize(sel)
        checks = []
        for name, key, op in (("min_success_rate", "success_rate", ">="),
                              ("max_violation_rate", "violation_rate", "<="),
                              ("max_collision_rate", "collision_rate", "<=")):
            limit = getattr(c, name)
            if limit is None:
                continue
            value = agg[key]
            ok = value is not None and (value >= limit - 1e-12 if op == ">="
                                        else value <= limit + 1e-12)
            checks.append({"check": name, "value": value, "limit": limit, "passed": ok})
        for r in sel:
            broke = per_run[r["run_id"]]
            if c.require_success and not r["success"]:
                broke.append(f"no success (outcome {r.get('outcome')}, expected {r['expect']})"
                             f" [{c.label()}]")
            if c.forbid_violations and r["violated"]:
                broke.append(f"{r.get('risk_violations')} risk violation(s): measured "
                             f"{r.get('max_measured_j', 0.0):.3f} J > {r['threshold_j']:g} J "
                             f"[{c.label()}]")
            if c.forbid_collisions and r["collided"]:
                broke.append(f"collision with {r.get('collision')} [{c.label()}]")
        results.append({"criterion": c.label(), "runs": len(sel), "checks": checks,
                        "passed": all(ch["passed"] for ch in checks)})
    return results, per_run
