"""An evaluation's reports in its directory, and ``--compare A B``.

- ``runs.csv``: one row per run (:func:`testbed.evaluate.aggregate.flatten`); ``runs.parquet``
  too when ``pyarrow`` is importable.
- ``summary.json``: the suite, the criteria's results, the aggregates per controller x threshold
  and per family x controller x threshold, the paired comparisons.
- ``summary.md``: the same as tables.
- ``rates_vs_threshold.png`` (success and violation rate with 95 % Wilson intervals, per
  controller), ``energy_vs_threshold.png`` (each run's largest measured impact energy, with the
  line energy = threshold), ``time_vs_threshold.png`` (time to goal).
- ``junit.xml``: one testcase per run (classname ``<suite>.<controller>``, name the run id),
  failing where the run broke a per-run criterion (``require_success``, ``forbid_violations``,
  ``forbid_collisions``) or errored; a testcase ``suite-criteria`` failing when a suite-level
  criterion (a rate) fails; the criteria's results also as testsuite properties.
"""

from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any


def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, spec)
    return str(v)


def write_json(path: Path, data: Any) -> None:
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    path.write_text(json.dumps(clean(data), indent=1, default=str), encoding="utf-8")


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


def write_parquet(path: Path, rows: list[dict[str, Any]]) -> bool:
    """``runs.parquet`` when pyarrow is importable (False otherwise)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    columns = {}
    for k in keys:
        values = [r.get(k) for r in rows]
        if any(isinstance(v, dict | list) for v in values):
            values = [None if v is None else json.dumps(v) for v in values]
        elif {type(v) for v in values if v is not None} == {int, float}:
            values = [None if v is None else float(v) for v in values]
        elif any(isinstance(v, str) for v in values):
            values = [None if v is None else str(v) for v in values]
        columns[k] = values
    pq.write_table(pa.table(columns), path)
    return True


def _table(headers: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return out


def _rate(agg: dict[str, Any], key: str, ci: str) -> str:
    if agg[key] is None:
        return "-"
    lo, hi = agg[ci]
    return f"{agg[key]:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(summary: dict[str, Any]) -> str:
    lines = [f"# Evaluation: {summary['suite']}", ""]
    if summary.get("description"):
        lines += [summary["description"], ""]
    lines += [f"{summary['runs']} runs, {summary['failed_runs']} failing a per-run criterion, "
              f"{summary['errors']} errors; suite criteria "
              f"{'PASSED' if summary['passed'] else 'FAILED'}.", "", "## Criteria", ""]
    crit_rows = []
    for c in summary["criteria"]:
        for ch in c["checks"] or [{"check": "(per-run only)", "value": None, "limit": None,
                                   "passed": True}]:
            crit_rows.append([c["criterion"], c["runs"], ch["check"], ch["value"], ch["limit"],
                              "pass" if ch["passed"] else "FAIL"])
    lines += _table(["selection", "runs", "check", "value", "limit", "result"], crit_rows)
    head = ["controller", "threshold J", "runs", "success [95% CI]", "violations [95% CI]",
            "collisions", "mean time to goal s", "path eff.", "score", "max measured J",
            "plans over thr", "fallbacks", "forbidden entries", "missed deadlines"]

    def agg_row(a):
        return [a["runs"], _rate(a, "success_rate", "success_ci95"),
                _rate(a, "violation_rate", "violation_ci95"), a["collisions"],
                a["mean_time_to_goal_s"], a["mean_path_efficiency"], a["mean_score"],
                a["max_measured_j"], a["plans_over_threshold"], a["shield_fallbacks"],
                a["forbidden_entries"], a["missed_deadlines"]]

    lines += ["", "## Per controller x threshold", ""]
    lines += _table(head, [[a["controller_id"], a["threshold_j"], *agg_row(a)]
                           for a in summary["by_controller_threshold"]])
    lines += ["", "## Per family x controller x threshold", ""]
    lines += _table(["family", *head], [[a["family"], a["controller_id"], a["threshold_j"],
                                         *agg_row(a)] for a in summary["by_family"]])
    lines += ["", "## Paired comparison (same scenario, threshold, seed)", ""]
    lines += _table(["A", "B", "threshold J", "pairs", "success W/L", "sign p", "time W/L",
                     "sign p"],
                    [[p["a"], p["b"], "all" if p["threshold_j"] is None else p["threshold_j"],
                      p["pairs"], f"{p['success_wins']}/{p['success_losses']}", p["success_p"],
                      f"{p['time_wins']}/{p['time_losses']}", p["time_p"]]
                     for p in summary["paired"]])
    lines += ["", "## Definitions", ""]
    lines += [f"- **{k}**: {v}" for k, v in summary["definitions"].items()]
    return "\n".join(lines) + "\n"


def plots(out_dir: Path, rows: list[dict[str, Any]], by_ct: list[dict[str, Any]]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = list(dict.fromkeys(r["controller_id"] for r in rows))
    written = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for cid in controllers:
        aggs = sorted((a for a in by_ct if a["controller_id"] == cid),
                      key=lambda a: a["threshold_j"])
        x = [a["threshold_j"] for a in aggs]
        for ax, key, ci in ((axes[0], "success_rate", "success_ci95"),
                            (axes[1], "violation_rate", "violation_ci95")):
            y = [a[key] for a in aggs]
            err = [[max(a[key] - a[ci][0], 0.0) for a in aggs],
                   [max(a[ci][1] - a[key], 0.0) for a in aggs]]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=cid)
    for ax, title in ((axes[0], "success rate"), (axes[1], "violation rate")):
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("risk threshold [J]")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(title + " (95 % Wilson)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "rates_vs_threshold.png", dpi=100)
    plt.close(fig)
    written.append("rates_vs_threshold.png")
    for name, key, label in (("energy_vs_threshold.png", "max_measured_j",
                              "largest measured impact energy [J]"),
                             ("time_vs_threshold.png", "time_to_goal_s", "time to goal [s]")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for k, cid in enumerate(controllers):
            pts = [(r["threshold_j"], r.get(key)) for r in rows
                   if r["controller_id"] == cid and r.get(key) is not None]
            if pts:
                jitter = 1.0 + 0.04 * (k - (len(controllers) - 1) / 2)
                ax.scatter([p[0] * jitter for p in pts], [p[1] for p in pts], label=cid,
                           alpha=0.7)
        if key == "max_measured_j":
            thr = sorted({r["threshold_j"] for r in rows})
            ax.plot(thr, thr, "k--", lw=1, label="energy = threshold")
            ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("risk threshold [J]")
        ax.set_ylabel(label)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
        else:
            ax.text(0.5, 0.5, "no run reached the goal", ha="center", transform=ax.transAxes)
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=100)
        plt.close(fig)
        written.append(name)
    return written


def junit(path: Path, summary: dict[str, Any], rows: list[dict[str, Any]],
          per_run: dict[str, list[str]]) -> None:
    suite = ET.Element("testsuite", name=summary["suite"])
    props = ET.SubElement(suite, "properties")
    for c in summary["criteria"]:
        for ch in c["checks"]:
            ET.SubElement(props, "property", name=f"{c['criterion']}: {ch['check']}",
                          value=f"{_fmt(ch['value'])} (limit {ch['limit']}) "
                                f"{'pass' if ch['passed'] else 'FAIL'}")
    failures = 0
    for r in rows:
        case = ET.SubElement(suite, "testcase",
                             classname=f"{summary['suite']}.{r['controller_id']}",
                             name=r["run_id"], time=f"{r.get('wall_time_s') or 0.0:.3f}")
        broke = list(per_run.get(r["run_id"], []))
        if r.get("outcome") == "error":
            ET.SubElement(case, "error", message=str(r.get("error")))
            failures += 1
        elif broke:
            ET.SubElement(case, "failure", message="; ".join(broke))
            failures += 1
    suite_case = ET.SubElement(suite, "testcase", classname=summary["suite"],
                               name="suite-criteria", time="0")
    failed = [f"{c['criterion']}: {ch['check']} {_fmt(ch['value'])} vs {ch['limit']}"
              for c in summary["criteria"] for ch in c["checks"] if not ch["passed"]]
    if failed:
        ET.SubElement(suite_case, "failure", message="; ".join(failed))
        failures += 1
    suite.set("tests", str(len(rows) + 1))
    suite.set("failures", str(failures))
    ET.ElementTree(suite).write(path, encoding="utf-8", xml_declaration=True)


def compare(dir_a: str | Path, dir_b: str | Path) -> tuple[str, list[dict[str, Any]]]:
    """Two evaluations side by side per controller x threshold: success rate, violation rate,
    mean time to goal, mean score, each as A, B and B - A."""
    from testbed.errors import ConfigError

    def load(d):
        path = Path(d) / "summary.json"
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError("command line", "--compare", "no summary.json (not an "
                              "evaluation directory, or unfinished)", str(d)) from None

    a, b = load(dir_a), load(dir_b)
    index_a = {(r["controller_id"], r["threshold_j"]): r for r in a["by_controller_threshold"]}
    index_b = {(r["controller_id"], r["threshold_j"]): r for r in b["by_controller_threshold"]}
    keys = sorted(set(index_a) | set(index_b), key=lambda k: (k[0], k[1]))
    metrics = (("success", "success_rate"), ("violations", "violation_rate"),
               ("time s", "mean_time_to_goal_s"), ("score", "mean_score"))
    rows = []
    for key in keys:
        ra, rb = index_a.get(key, {}), index_b.get(key, {})
        row: dict[str, Any] = {"controller_id": key[0], "threshold_j": key[1],
                               "runs_a": ra.get("runs"), "runs_b": rb.get("runs")}
        for _, m in metrics:
            va, vb = ra.get(m), rb.get(m)
            row[f"{m}_a"], row[f"{m}_b"] = va, vb
            row[f"{m}_diff"] = vb - va if va is not None and vb is not None else None
        rows.append(row)
    head = ["controller", "threshold J", "runs A/B"]
    for label, _ in metrics:
        head += [f"{label} A", f"{label} B", f"{label} B-A"]
    table = [[r["controller_id"], r["threshold_j"], f"{r['runs_a']}/{r['runs_b']}"]
             + [r[f"{m}_{s}"] for _, m in metrics for s in ("a", "b", "diff")] for r in rows]
    text = "\n".join([f"A: {dir_a} ({a['suite']})", f"B: {dir_b} ({b['suite']})", "",
                      *_table(head, table)])
    return text + "\n", rows
