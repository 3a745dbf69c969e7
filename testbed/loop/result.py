"""What a closed-loop run reports (:class:`RunResult`) and the tallies the loop keeps for it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from testbed.timing import step_stats


@dataclass
class RunResult:
    """What ``testbed run --json`` prints (see :meth:`to_json`).

    ``max_predicted_risk_j`` is the largest exact ``E[r]`` of an executed plan (the shield's
    check, made bare too); ``shield`` counts its interventions: ``checked`` control steps,
    ``fallbacks`` (a rejected command, a fault or no command replaced by a fallback),
    ``rejected`` (commands over the threshold or into unknown / forbidden cells: in a bare run
    they were executed anyway), ``faults`` (the controller raised or returned a non-finite
    command), ``over_threshold`` (executed plans whose exact E[r] exceeds the threshold).
    """

    outcome: str
    reached_goal: bool
    sim_time_s: float
    wall_time_s: float
    max_predicted_risk_j: float
    max_wheel_energy_j: float
    impacts: list[dict[str, Any]]
    log_path: str
    risk_threshold_j: float
    seed: int
    scenario: str
    controller: dict[str, Any] = field(default_factory=dict)  # name, target, version, options
    controller_info: dict[str, Any] = field(default_factory=dict)  # its describe()
    shield: dict[str, Any] = field(default_factory=dict)
    obstacle_speeds_mps: dict[str, float] = field(default_factory=dict)
    collision: str | None = None
    error: str | None = None
    fallbacks: dict[str, int] = field(default_factory=dict)  # executed fallbacks, by kind
    breakdown_s: dict[str, float] = field(default_factory=dict)
    stop_reason: str | None = None  # why "stopped": the planner stopped, or the car stalled
    setup_s: float = 0.0  # wall time before the first physics step (world, solver build, ...)
    # wall time of the worker process per part (recorder, lidar, mapping, logging), beside the
    # loop; breakdown_s has what the loop itself spends (with a worker: handing work over and
    # waiting for maps under "perception"). Empty without a worker.
    worker_busy_s: dict[str, float] = field(default_factory=dict)
    # wall time of the controller's steps and of the shield's decisions [ms]: p50, p99, max,
    # mean, n (the per-step values are in /control)
    controller_step_ms: dict[str, float] = field(default_factory=dict)
    shield_ms: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class RunTally:
    """What the loop counts while it runs (it becomes part of the :class:`RunResult`)."""

    outcome: str | None = None
    sim_time_s: float = 0.0
    max_predicted_risk_j: float = 0.0
    fallbacks: dict[str, int] = field(default_factory=dict)
    collision: str | None = None
    error: str | None = None
    rest_since: float | None = None
    stall_anchor: tuple[float, float, float] | None = None  # (x, y, t) where progress last was
    stop_reason: str | None = None
    last_fault: str | None = None
    no_route: str | None = None  # the controller's last "no_route" note (why the way is closed)
    setup_s: float = 0.0
    step_ms: list[float] = field(default_factory=list)
    shield_ms: list[float] = field(default_factory=list)
    shield_counts: dict[str, int] = field(default_factory=lambda: {
        "checked": 0, "fallbacks": 0, "rejected": 0, "faults": 0, "over_threshold": 0})

    def record(self, decision: Any, controller_ms: float, threshold_j: float) -> None:
        self.step_ms.append(float(controller_ms))
        self.shield_ms.append(float(decision.shield_ms))
        counts = self.shield_counts
        counts["checked"] += 1
        risk = decision.exact_risk_j
        if risk is not None and math.isfinite(risk):
            self.max_predicted_risk_j = max(self.max_predicted_risk_j, risk)
            if risk > threshold_j + 1e-9:
                counts["over_threshold"] += 1
        if decision.reason is not None and decision.fault is None:
            counts["rejected"] += 1
        if decision.fault is not None:
            counts["faults"] += 1
            self.last_fault = decision.fault
        if decision.verdict == "fallback":
            counts["fallbacks"] += 1
        if decision.fallback is not None:
            self.fallbacks[decision.fallback] = self.fallbacks.get(decision.fallback, 0) + 1

    def status_text(self, impact_count: int) -> str:
        return f"max risk {self.max_predicted_risk_j:.2f} J  impacts {impact_count}"

    def timing(self) -> tuple[dict[str, float], dict[str, float]]:
        return (step_stats(self.step_ms) if self.step_ms else {},
                step_stats(self.shield_ms) if self.shield_ms else {})
