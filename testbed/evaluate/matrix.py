"""The run matrix: a suite expanded into one :class:`RunSpec` per run.

Each ``[[runs]]`` group gives scenarios x controllers x thresholds x seeds, in that nesting
order (a scenario family gives its ``samples``, each a scenario named ``<family>-<index>``); a
run that two groups both give is made once. A run's ``run_id`` is readable
(``<scenario>__<controller>__<threshold>J__s<seed>``) plus a short hash of everything that
defines it (scenario path, sample, controller options, duration, shield, ...), so that two runs
never share an id and a changed suite never resumes from a record of a different run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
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
    sample: int | None = None  # scenario_path is a family: run this sample of it
    sample_seed: int = 0

    @property
    def controller_options(self) -> dict[str, Any]:
        return json.loads(self.controller_options_json)

    @property
    def scenario_key(self) -> str:
        """The scenario's identity: its file, and ``#<index>`` for a family's sample."""
        return self.scenario_path if self.sample is None else f"{self.scenario_path}#{self.sample}"

    @property
    def pair_key(self) -> tuple[str, float, int, float | None]:
        """What two controllers' runs must share to be compared pairwise."""
        return (self.scenario_key, self.threshold_j, self.seed, self.duration_s)

    def load_scenario(self) -> Any:
        """The run's :class:`~testbed.world.Scenario` (a family's sample drawn again)."""
        if self.sample is None:
            from testbed.world import load_scenario

            return load_scenario(self.scenario_path)
        from testbed.world.families import load_family

        return load_family(self.scenario_path).sample(self.sample, self.sample_seed)

    def scenario_file(self, out_dir: Path) -> Path:
        """The scenario file to run: the scenario's own, or the family's sample written to
        ``out_dir/scenarios/<scenario>.toml`` (as ``testbed generate`` writes it)."""
        if self.sample is None:
            return Path(self.scenario_path)
        from testbed.world.families import load_family

        text = load_family(self.scenario_path).sample_toml(self.sample, self.sample_seed)
        path = Path(out_dir) / "scenarios" / f"{self.scenario}.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, path)  # two jobs writing the same sample: either whole file
        return path

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunSpec:
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls) if f.name in data})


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
        for scenario, sample in _scenarios(group):
            name = scenario.stem if sample is None else f"{_family_name(scenario)}-{sample}"
            for cid in group.controllers:
                entry = suite.controllers[cid]
                for thr in group.thresholds_j:
                    for seed in group.seeds:
                        fields = {
                            "scenario_path": str(scenario), "scenario": name,
                            "family": group.family or family_of(name),
                            "controller_id": cid, "controller_name": entry.name,
                            "controller_options_json": json.dumps(entry.options,
                                                                  sort_keys=True),
                            "threshold_j": float(thr), "seed": int(seed),
                            "duration_s": group.duration_s, "shield": group.shield,
                            "expect": group.expect,
                            "log_points_every": suite.log_points_every,
                            "nmpc_time_budget_ms": suite.nmpc_time_budget_ms,
                        }
                        if sample is not None:  # plain scenarios keep their ids as before
                            fields.update(sample=sample, sample_seed=group.sample_seed)
                        run_id = _run_id(fields)
                        if run_id in seen:
                            continue
                        seen.add(run_id)
                        specs.append(RunSpec(run_id=run_id, **fields))
    return specs


def _scenarios(group: Any) -> list[tuple[Path, int | None]]:
    """(file, sample index or None) of each scenario of a group: a family's samples."""
    out: list[tuple[Path, int | None]] = []
    for path in group.scenarios:
        if path in group.families:
            out.extend((path, k) for k in range(group.samples))
        else:
            out.append((path, None))
    return out


def _family_name(path: Path) -> str:
    from testbed.world.families import load_family

    return load_family(path).name
