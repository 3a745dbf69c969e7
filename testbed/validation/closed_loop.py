"""Closed-loop runs of the shipped scenarios at several thresholds, cached, and their safety
check against the risk threshold.

Each run goes through the lead's runner (:class:`testbed.loop.runner.ClosedLoop`) and writes
its MCAP log to ``DIR/closed_loop/<key>.mcap``. Results are cached in
``DIR/closed_loop.json`` keyed by :attr:`ClosedLoopSpec.key` (scenario file name, threshold,
seed, duration): a run whose key is cached is not repeated (``--fresh-closed-loop`` reruns
it), so a second ``--quick`` costs nothing. Runs that ended in an exception are reported but
not cached.

Safety check (:func:`check_runs`): the *measured* energy of a run is the largest dynamic impact
energy of its wheel impacts (``measured_j``, the simulator's counterpart of r; 0 without
impacts). A run is listed as a violation when it exceeds ``threshold * (1 + error)``, with the
selected risk model's stated error. The raw ``max_wheel_energy_j`` of the runner (largest
energy ever stored in a tyre, static load and driving included) is reported alongside.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from testbed.world import WORLDS_DIR


@dataclasses.dataclass(frozen=True)
class ClosedLoopSpec:
    """One closed-loop run: scenario file, NMPC threshold (J), seed, simulated duration (s,
    None = the scenario's), and the output directory of the MCAP log."""

    scenario_path: str
    risk_threshold_j: float
    seed: int = 0
    duration_s: float | None = None
    log_dir: str = "."

    @property
    def key(self) -> str:
        dur = "default" if self.duration_s is None else f"{self.duration_s:g}s"
        return f"{Path(self.scenario_path).stem}-thr{self.risk_threshold_j:g}-s{self.seed}-{dur}"


def full_specs(log_dir: Path) -> list[ClosedLoopSpec]:
    """The paper's thresholds on its scene (0, 3, 40 J), the lane-closed scene (0, 3 J) and the
    curb scene (3, 40 J), seed 0, scenario durations."""
    runs = [("speed_bump.toml", 0.0), ("speed_bump.toml", 3.0), ("speed_bump.toml", 40.0),
            ("speed_bump_lane_closed.toml", 0.0), ("speed_bump_lane_closed.toml", 3.0),
            ("curb.toml", 3.0), ("curb.toml", 40.0)]
    return [ClosedLoopSpec(str(WORLDS_DIR / name), thr, 0, None, str(log_dir))
            for name, thr in runs]


def quick_specs(log_dir: Path) -> list[ClosedLoopSpec]:
    """One short run: the paper's scene at 40 J for 14 s (the car crosses the bump fast)."""
    return [ClosedLoopSpec(str(WORLDS_DIR / "speed_bump.toml"), 40.0, 0, 14.0, str(log_dir))]


def run_closed_loop(spec: ClosedLoopSpec) -> dict[str, Any]:
    """Run one closed loop; returns the runner's result as a JSON-able dict plus ``key``. An
    exception inside the run gives ``outcome = "error"`` with the message in ``error``.

    Raises:
        ImportError: the closed loop (``testbed.loop``) is not available.
    """
    from testbed.loop.config import RunOptions
    from testbed.loop.runner import ClosedLoop

    log_dir = Path(spec.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    opts = RunOptions(scenario_path=Path(spec.scenario_path),
                      out_path=log_dir / f"{spec.key}.mcap",
                      risk_threshold_j=spec.risk_threshold_j, seed=spec.seed,
                      duration_s=spec.duration_s)
    try:
        res = ClosedLoop(opts).run()
    except Exception as exc:  # a failing run is reported (and not cached), not fatal
        return {"key": spec.key, "scenario": Path(spec.scenario_path).stem, "outcome": "error",
                "error": f"{type(exc).__name__}: {exc}", "risk_threshold_j":
                spec.risk_threshold_j, "max_wheel_energy_j": math.nan, "impacts": []}
    out = res.to_json() if hasattr(res, "to_json") else dict(vars(res))
    out = json.loads(json.dumps(out, default=str))
    out["key"] = spec.key
    return out


class ClosedLoopCache:
    """``closed_loop.json``: {key: result dict}."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.results: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            self.results = json.loads(self.path.read_text(encoding="utf-8"))

    def add(self, result: dict[str, Any]) -> None:
        self.results[result["key"]] = result
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.results, indent=1, sort_keys=True), encoding="utf-8")
        tmp.replace(self.path)


@dataclasses.dataclass(frozen=True)
class RunCheck:
    """The safety check of one closed-loop run (see the module docstring)."""

    key: str
    scenario: str
    outcome: str
    threshold_j: float
    measured_j: float
    max_wheel_energy_j: float
    impacts: int
    limit_j: float
    exceeds: bool


def check_runs(results: list[dict[str, Any]], error: float) -> list[RunCheck]:
    """:class:`RunCheck` per run; ``error`` is the selected model's stated relative error."""
    checks = []
    for r in results:
        thr = float(r["risk_threshold_j"])
        measured = [float(i["measured_j"]) for i in r.get("impacts", [])
                    if i.get("measured_j") is not None and math.isfinite(float(i["measured_j"]))]
        peak = max(measured, default=0.0)
        limit = thr * (1.0 + error)
        checks.append(RunCheck(str(r.get("key", "")), str(r.get("scenario", "")),
                               str(r.get("outcome", "")), thr, peak,
                               float(r.get("max_wheel_energy_j", math.nan)),
                               len(r.get("impacts", [])), limit, peak > limit))
    return checks
