"""The run matrix: a suite expanded into one :class:`RunSpec` per run.

Each ``[[runs]]`` group gives scenarios x controllers x thresholds x seeds, in that nesting
order; a run that two groups both give is made once. A run's ``run_id`` is readable
(``<scenario>__<controller>__<threshold>J__s<seed>``) plus a short hash of everything that
defines it (scenario path, controller options, duration, shield, ...), so that two runs never
share an id and a changed suite never resumes from a record of a different run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any

from testbed.evaluate.suite import Suite

_INDEX = re.compile(r"[_-]?\d+$")
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def family_of(scenario_path: str | Path) -> str:
    """The scenario file's stem without a trailing variant index (``bump_moved_2`` ->
    ``bump_moved``; a stem that is only digits stays as it is)."""
    stem = Path(scenario_path).stem
    return _INDEX.sub("", stem) or stem


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of an evaluation (plain values only: it is pickled to the jobs and stored)."""

    run_id: str
    scenario_path: str
    scenario: str  # the file's stem
    family: str
    controller_id: str
    controller_name: str
    controller_options_json: str  # the options as sorted JSON (hashable)
    threshold_j: float
    seed: int
    duration_s: float | None
    shield: bool
    expect: str
    log_points_every: int
    nmpc_time_budget_ms: float | None

    @property
    def controller_options(self) -> dict[str, Any]:
        return json.loads(self.controller_options_json)

    @property
    def pair_key(self) -> tuple[str, float, int, float | None]:
        """What two controllers' runs must share to be compared pairwise."""
        return (self.scenario_path, self.threshold_j, self.seed, self.duration_s)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunSpec:
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls)})


def _run_id(fields: dict[str, Any]) -> str:
    digest = hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:8]
    thr = f"{fields['threshold_j']:g}"
    name = f"{fields['scenario']}__{fields['controller_id']}__{thr}J__s{fields['seed']}"
    return f"{_SAFE.sub('-', name)}__{digest}"


def build_matrix(suite: Suite) -> list[RunSpec]:
    """Every run of ``suite``, in suite order, without duplicates."""
    specs: list[RunSpec] = []
    seen: set[str] = set()
    for group in suite.groups:
        for scenario in group.scenarios:
            for cid in group.controllers:
                entry = suite.controllers[cid]
                for thr in group.thresholds_j:
                    for seed in group.seeds:
                        fields = {
                            "scenario_path": str(scenario), "scenario": scenario.stem,
                            "family": group.family or family_of(scenario),
                            "controller_id": cid, "controller_name": entry.name,
                            "controller_options_json": json.dumps(entry.options,
                                                                  sort_keys=True),
                            "threshold_j": float(thr), "seed": int(seed),
                            "duration_s": group.duration_s, "shield": group.shield,
                            "expect": group.expect,
                            "log_points_every": suite.log_points_every,
                            "nmpc_time_budget_ms": suite.nmpc_time_budget_ms,
                        }
                        run_id = _run_id(fields)
                        if run_id in seen:
                            continue
                        seen.add(run_id)
                        specs.append(RunSpec(run_id=run_id, **fields))
    return specs
