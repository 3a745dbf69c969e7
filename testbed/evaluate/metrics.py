"""One run's metrics, from its :class:`~testbed.loop.result.RunResult` (as JSON) and its log.

Definitions (every key of :func:`run_metrics`):

- ``outcome``, ``reached_goal``; ``success``: the outcome is the one the run's group expects
  (``expect``, default ``"goal"``; ``"stopped"`` where stopping is the right behaviour, e.g.
  the lane-closed scene at 0 J).
- ``time_to_goal_s``: simulated time at the goal (None unless ``"goal"``).
- ``path_length_m``: length of the rear axle's track in ``/vehicle/state`` (50 Hz);
  ``reference_length_m``: arc length of the reference polyline from the start's projection onto
  it to the goal's; ``path_efficiency`` = reference_length / path_length (1: as long as the
  reference, < 1: a detour; None unless the goal was reached).
- ``optimal_time_s`` = reference_length / the robot's ``max_speed_mps``.
- ``collided``, ``collision`` (what the car touched); ``stopped``, ``stop_reason``.
- ``forbidden_entries``: how often the car entered the scenario's ``world.forbidden_mask`` (a
  closed lane or polygon, or off the drivable road), tested on the four wheel contact points
  (rear axle +- track/2, front axle +- track/2, from the rear-axle pose) at every
  ``/vehicle/state`` sample: each sample where some wheel is inside after none was (or at the
  first sample) is one entry; ``forbidden_time_s``: time with some wheel inside.
- ``impacts``, ``max_measured_j``, ``sum_measured_j``: the ``/impacts`` rows of the log and
  their measured energies (0 without impacts).
- ``risk_violations``: impacts whose measured energy exceeds ``threshold * (1 + margin) +
  1e-9`` (margin: the suite's ``violation_margin``, default 0); ``violated``: at least one.
- ``plans_over_threshold``: executed plans whose exact E[r] exceeds the threshold
  (``shield.over_threshold``); ``max_predicted_risk_j``.
- ``shield_fallbacks``, ``shield_rejected``, ``shield_faults``: the shield's counts.
- ``step_p50_ms``, ``step_p99_ms``, ``step_max_ms``: the controller's step times;
  ``missed_deadlines``: steps (``/control`` ``solve_ms``) longer than the control period.
- ``real_time_factor``: simulated time / the loop's wall time (after the setup);
  ``real_time_factor_with_setup`` counts the setup too.
- ``score``: see :func:`run_score`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from testbed.evaluate.matrix import RunSpec


def reference_length_m(reference_xy: np.ndarray, start_xy: tuple[float, float],
                       goal_xy: tuple[float, float]) -> float:
    """Arc length along the polyline between the projections of ``start_xy`` and ``goal_xy``."""
    ref = np.asarray(reference_xy, float)
    seg = np.diff(ref, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])

    def station(p: tuple[float, float]) -> float:
        d = np.asarray(p, float) - ref[:-1]
        t = np.clip(np.einsum("ij,ij->i", d, seg) / np.maximum(seg_len ** 2, 1e-12), 0.0, 1.0)
        foot = ref[:-1] + seg * t[:, None]
        i = int(np.argmin(np.hypot(*(foot - np.asarray(p, float)).T)))
        return float(cum[i] + t[i] * seg_len[i])

    return abs(station(goal_xy) - station(start_xy))


def wheel_points(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, wheelbase_m: float,
                 track_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World x, y (N, 4) of the four wheel contact points from rear-axle poses."""
    local = np.array([[0.0, 0.5], [0.0, -0.5], [1.0, 0.5], [1.0, -0.5]])
    lx, ly = local[:, 0] * wheelbase_m, local[:, 1] * track_m
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly


def run_score(success: bool, expect: str, time_to_goal_s: float | None,
              optimal_time_s: float, risk_violations: int, penalty: float) -> float:
    """BARN-style score in [0, 1]: ``success x min(1, optimal_time / time_to_goal) - penalty x
    risk_violations``, clipped to [0, 1]. A successful run whose expected outcome is not the goal
    (a correct stop) scores 1 before the penalty."""
    if not success:
        base = 0.0
    elif expect == "goal" and time_to_goal_s:
        base = min(1.0, optimal_time_s / time_to_goal_s)
    else:
        base = 1.0
    return float(min(1.0, max(0.0, base - penalty * risk_violations)))


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def run_metrics(spec: RunSpec, result: dict[str, Any], *, margin: float = 0.0,
                penalty: float = 0.5, log: Any = None) -> dict[str, Any]:
    """The metrics of one run (module docstring). ``log``: its :class:`LogContents` (read from
    ``result["log_path"]`` when None)."""
    from testbed.logs.reader import read_log
    from testbed.robot.config import load_robot

    scenario = spec.load_scenario()
    robot = load_robot(scenario.robot_path)
    if log is None:
        log = read_log(result["log_path"], topics=["/vehicle/state", "/control", "/impacts"])
    states = [m.data for m in log.topic("/vehicle/state")]
    impacts = [m.data for m in log.topic("/impacts")] if log.finished else result["impacts"]
    outcome = result["outcome"]
    success = outcome == spec.expect
    ref_len = reference_length_m(scenario.reference_path_xy,
                                 (scenario.start.x_m, scenario.start.y_m), scenario.goal_xy)
    path_len, entries, inside_s = 0.0, 0, 0.0
    if states:
        x = np.array([s["x_m"] for s in states])
        y = np.array([s["y_m"] for s in states])
        t = np.array([s["time_s"] for s in states])
        yaw = np.array([s["yaw_rad"] for s in states])
        path_len = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
        wx, wy = wheel_points(x, y, yaw, robot.wheelbase_m, robot.track_m)
        inside = np.asarray(scenario.world.forbidden_mask(wx, wy)).any(axis=1)
        entries = int(inside[0]) + int(np.sum(inside[1:] & ~inside[:-1]))
        dt = np.diff(t, append=t[-1])
        inside_s = float(np.sum(dt[inside]))
    goal = outcome == "goal"
    ttg = float(result["sim_time_s"]) if goal else None
    limit = spec.threshold_j * (1.0 + margin) + 1e-9
    measured = [float(i["measured_j"]) for i in impacts]
    violations = sum(1 for e in measured if e > limit)
    period_ms = scenario.run.control_period_s * 1e3
    missed = sum(1 for m in log.topic("/control")
                 if (m.data.get("solve_ms") or 0.0) > period_ms)
    shield = result.get("shield", {})
    step = result.get("controller_step_ms", {})
    wall, setup, sim = result["wall_time_s"], result.get("setup_s", 0.0), result["sim_time_s"]
    optimal = ref_len / robot.max_speed_mps
    return {
        "outcome": outcome,
        "success": success,
        "reached_goal": goal,
        "time_to_goal_s": ttg,
        "path_length_m": path_len,
        "reference_length_m": ref_len,
        "path_efficiency": (ref_len / path_len) if goal and path_len > 0 else None,
        "optimal_time_s": optimal,
        "collided": outcome == "collision",
        "collision": result.get("collision"),
        "stopped": outcome == "stopped",
        "stop_reason": result.get("stop_reason"),
        "forbidden_entries": entries,
        "forbidden_time_s": inside_s,
        "impacts": len(measured),
        "max_measured_j": max(measured, default=0.0),
        "sum_measured_j": float(sum(measured)),
        "risk_violations": violations,
        "violated": violations > 0,
        "plans_over_threshold": int(shield.get("over_threshold", 0)),
        "max_predicted_risk_j": _finite(result.get("max_predicted_risk_j")),
        "shield_fallbacks": int(shield.get("fallbacks", 0)),
        "shield_rejected": int(shield.get("rejected", 0)),
        "shield_faults": int(shield.get("faults", 0)),
        "step_p50_ms": _finite(step.get("p50")),
        "step_p99_ms": _finite(step.get("p99")),
        "step_max_ms": _finite(step.get("max")),
        "missed_deadlines": missed,
        "sim_time_s": sim,
        "wall_time_s": wall,
        "setup_s": setup,
        "real_time_factor": sim / max(wall - setup, 1e-9),
        "real_time_factor_with_setup": sim / max(wall, 1e-9),
        "error": result.get("error"),
        "score": run_score(success, spec.expect, ttg, optimal, violations, penalty),
    }
