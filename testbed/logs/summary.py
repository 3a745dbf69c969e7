"""A run's log summarised: topics, counts, duration, outcome, peaks and the impacts table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from testbed.logs.reader import LogContents, read_log


def summarize(log: LogContents | str | Path) -> dict[str, Any]:
    """JSON-ready summary of a log (see ``testbed inspect``)."""
    if not isinstance(log, LogContents):
        log = read_log(log)
    t0, t1 = log.time_range_s
    result = log.metadata_json("result")
    controls = log.topic("/control")
    risks = [m.data["predicted_risk_j"] for m in controls
             if m.data.get("predicted_risk_j") is not None]
    wheel_peaks: dict[str, float] = {}
    for m in log.topic("/wheels/contact"):
        for name, w in m.data["wheels"].items():
            wheel_peaks[name] = max(wheel_peaks.get(name, 0.0), w["energy_j"] or 0.0)
    fallbacks: dict[str, int] = {}
    shield: dict[str, int] = {}  # verdicts: passed | fallback | bare (absent in older logs)
    for m in controls:
        fallback = m.data.get("fallback")
        if fallback:  # "name: reason": counted by name; /control has the full reasons
            kind = fallback.split(":")[0].strip()
            fallbacks[kind] = fallbacks.get(kind, 0) + 1
        verdict = m.data.get("shield")
        if verdict is not None:
            shield[verdict] = shield.get(verdict, 0) + 1
    return {
        "path": str(log.path),
        "finished": log.finished,
        "read_error": log.error,
        "duration_s": t1 - t0,
        "topics": {
            t: {"count": n, "schema": log.schemas.get(t, "")} for t, n in log.counts.items()
        },
        "outcome": result.get("outcome"),
        "result": result,
        "run": log.metadata_json("run"),
        "max_predicted_risk_j": max(risks) if risks else None,
        "max_wheel_energy_j": max(wheel_peaks.values()) if wheel_peaks else None,
        "wheel_peak_energy_j": wheel_peaks,
        "fallbacks": fallbacks,
        "shield": shield,
        "impacts": [m.data for m in log.topic("/impacts")],
    }


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable text of :func:`summarize`'s output."""
    lines = [f"log: {summary['path']}"]
    state = "finished" if summary["finished"] else f"NOT finished ({summary['read_error']})"
    lines.append(f"file: {state}; duration {summary['duration_s']:.2f} s")
    lines.append(f"outcome: {summary['outcome']}")
    lines.append("topics:")
    for topic, info in summary["topics"].items():
        lines.append(f"  {topic:<18} {info['count']:>7}  {info['schema']}")
    if summary["max_predicted_risk_j"] is not None:
        lines.append(f"max predicted risk: {summary['max_predicted_risk_j']:.3f} J")
    if summary["max_wheel_energy_j"] is not None:
        peaks = ", ".join(f"{k} {v:.3f}" for k, v in sorted(summary["wheel_peak_energy_j"].items()))
        lines.append(f"max measured wheel energy: {summary['max_wheel_energy_j']:.3f} J ({peaks})")
    if summary.get("shield"):
        counted = ", ".join(f"{k} x{v}" for k, v in sorted(summary["shield"].items()))
        lines.append(f"shield: {counted}")
    if summary["fallbacks"]:
        counted = ", ".join(f"{k} x{v}" for k, v in summary["fallbacks"].items())
        lines.append(f"fallbacks: {counted}")
    impacts = summary["impacts"]
    lines.append(f"impacts: {len(impacts)}")
    if impacts:
        lines.append(f"  {'t [s]':>7} {'wheel':<12} {'obstacle':<16} {'v [m/s]':>8} {'H [m]':>6} "
                     f"{'pred [J]':>9} {'meas [J]':>9}")
        for i in impacts:
            lines.append(
                f"  {i['time_s']:7.2f} {i['wheel']:<12} {i['obstacle']:<16} {i['speed_mps']:8.3f} "
                f"{i['height_m']:6.3f} {i['predicted_j']:9.3f} {i['measured_j']:9.3f}"
            )
    return "\n".join(lines)
