"""Suite files: which runs an evaluation makes and what it must achieve.

A suite is a TOML file (paths in it are relative to the file)::

    name = "paper"                      # optional, default the file name without .toml
    description = "..."
    violation_margin = 0.0              # an impact violates when measured > thr * (1 + margin)
    violation_penalty = 0.5             # score penalty per violating impact (see aggregate)
    worker = "inline"                   # each run's recorder and perception: in the job's
                                        # process ("inline", default) or a worker process
                                        # beside it ("process"); same logs either way
    log_points_every = 0                # /lidar/points in the logs: 0 none, N every N-th scan
    nmpc_time_budget_ms = 5000.0        # optional: RunOptions.nmpc_time_budget_ms

    [defaults]                          # every [[runs]] group inherits what it does not set
    thresholds_j = [3.0]
    seeds = [0]
    controllers = ["nmpc"]
    duration_s = 30.0                   # optional: the scenario's run.duration_s otherwise
    shield = true
    expect = "goal"                     # the outcome that counts as success: goal or stopped

    [[controllers]]                     # optional named variants (else a name is the shipped
    id = "pp-1.5"                       # or installed controller with its default options)
    name = "pure-pursuit"
    options = { speed_mps = 1.5 }

    [[runs]]                            # a group: scenarios x controllers x thresholds x seeds
    scenarios = ["../worlds/speed_bump.toml", "worlds/bump_*.toml"]   # files or globs
    thresholds_j = [0.0, 3.0, 40.0]
    family = "speed_bump"               # optional: else each scenario's stem less a trailing
                                        # variant index (bump_moved_2 -> bump_moved)

    [[runs]]                            # scenario families (files with distributions): their
    scenarios = ["../worlds/families/slope_road_random.toml"]   # samples 0 .. samples - 1 of
    samples = 4                         # sample_seed (default 0), each a scenario of the
    sample_seed = 0                     # matrix (its name: <family name>-<index>)

    [[criteria]]                        # optional; selects runs, then states what they must do
    controller = "nmpc"                 # selectors (all optional): controller id, threshold_j,
    threshold_j = 3.0                   # family
    min_success_rate = 1.0              # suite-level: over the selected runs pooled
    max_violation_rate = 0.0            # suite-level: fraction of runs with a violation
    max_collision_rate = 0.0            # suite-level
    require_success = false             # per run: each selected run must succeed
    forbid_violations = true            # per run: no selected run may have a risk violation
    forbid_collisions = false           # per run: no selected run may collide

Everything is validated when the suite is loaded, before any run: a missing scenario file, a
glob that matches nothing, an unknown controller (:func:`testbed.controllers.resolve`), options
the controller refuses, a negative threshold or an empty list is one :class:`ConfigError` line
naming the suite file and the field.
"""

from __future__ import annotations

import dataclasses
import glob
import math
from pathlib import Path
from typing import Any, Literal

from testbed.config import from_mapping, load_toml, param, validate_fields
from testbed.errors import ConfigError

Expect = Literal["goal", "stopped"]
WorkerMode = Literal["inline", "process"]


def _non_empty(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is not None and len(value) == 0:
            raise ConfigError("", name, "must not be empty", [])


@dataclasses.dataclass(frozen=True)
class GroupSettings:
    """A ``[[runs]]`` group or the ``[defaults]`` table (None: inherited)."""

    scenarios: tuple[str, ...] | None = None
    thresholds_j: tuple[float, ...] | None = param(None, ge=0.0)
    seeds: tuple[int, ...] | None = param(None, ge=0)
    controllers: tuple[str, ...] | None = None
    duration_s: float | None = param(None, gt=0.0)
    shield: bool | None = None
    expect: Expect | None = None
    family: str | None = None
    samples: int | None = param(None, ge=1, le=10_000, doc="samples of each family scenario")
    sample_seed: int | None = param(None, ge=0, doc="the families' seed")

    def __post_init__(self) -> None:
        validate_fields(self)
        _non_empty(self, "scenarios", "thresholds_j", "seeds", "controllers")


@dataclasses.dataclass(frozen=True)
class ControllerVariant:
    """A ``[[controllers]]`` entry without its options (they are checked apart)."""

    id: str
    name: str

    def __post_init__(self) -> None:
        if not self.id.strip():
            raise ConfigError("", "id", "must not be empty", self.id)


@dataclasses.dataclass(frozen=True)
class Criterion:
    """A ``[[criteria]]`` entry (see the module docstring)."""

    controller: str | None = None
    threshold_j: float | None = param(None, ge=0.0)
    family: str | None = None
    min_success_rate: float | None = param(None, ge=0.0, le=1.0)
    max_violation_rate: float | None = param(None, ge=0.0, le=1.0)
    max_collision_rate: float | None = param(None, ge=0.0, le=1.0)
    require_success: bool = False
    forbid_violations: bool = False
    forbid_collisions: bool = False

    def selects(self, controller_id: str, threshold_j: float, family: str) -> bool:
        return ((self.controller is None or self.controller == controller_id)
                and (self.threshold_j is None or math.isclose(self.threshold_j, threshold_j))
                and (self.family is None or self.family == family))

    def label(self) -> str:
        parts = [f"controller={self.controller}" if self.controller else "",
                 f"threshold={self.threshold_j:g}J" if self.threshold_j is not None else "",
                 f"family={self.family}" if self.family else ""]
        return ", ".join(p for p in parts if p) or "all runs"


@dataclasses.dataclass(frozen=True)
class _SuiteFile:
    name: str = ""
    description: str = ""
    violation_margin: float = param(0.0, ge=0.0)
    violation_penalty: float = param(0.5, ge=0.0)
    worker: WorkerMode = "inline"
    log_points_every: int = param(0, ge=0)
    nmpc_time_budget_ms: float | None = param(None, gt=0.0)
    defaults: GroupSettings = GroupSettings()
    controllers: tuple[ControllerVariant, ...] = ()
    runs: tuple[GroupSettings, ...] = ()
    criteria: tuple[Criterion, ...] = ()

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.runs:
            raise ConfigError("", "runs", "needs at least one [[runs]] group", [])


@dataclasses.dataclass(frozen=True)
class ControllerEntry:
    """A controller of the suite: its id in reports, the name it is built by, its options."""

    id: str
    name: str
    options: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class RunGroup:
    """A ``[[runs]]`` group with the defaults filled in and the scenarios resolved."""

    scenarios: tuple[Path, ...]  # scenario files, and family files (see ``samples``)
    thresholds_j: tuple[float, ...]
    seeds: tuple[int, ...]
    controllers: tuple[str, ...]  # controller ids
    duration_s: float | None
    shield: bool
    expect: Expect
    family: str | None
    samples: int = 0  # of each family in ``scenarios``
    sample_seed: int = 0
    families: frozenset[Path] = frozenset()  # the scenarios that are families


@dataclasses.dataclass(frozen=True, eq=False)
class Suite:
    """A loaded, validated suite (see the module docstring)."""

    name: str
    description: str
    path: Path
    controllers: dict[str, ControllerEntry]
    groups: tuple[RunGroup, ...]
    criteria: tuple[Criterion, ...]
    violation_margin: float
    violation_penalty: float
    worker: WorkerMode
    log_points_every: int
    nmpc_time_budget_ms: float | None


def _controller_entry(source: str, where: str, ref: str,
                      variants: dict[str, ControllerEntry]) -> ControllerEntry:
    if ref in variants:
        return variants[ref]
    from testbed.controllers import resolve

    try:
        resolve(ref)
    except ConfigError as exc:
        raise ConfigError(source, where, exc.reason, ref) from None
    return ControllerEntry(ref, ref, {})


def _check_options(source: str, where: str, entry: ControllerEntry) -> None:
    """The options against the controller's ``config_class`` (naming the key), or its
    constructor's keywords; nothing is built."""
    import inspect

    from testbed.controllers import resolve

    try:
        cls, _, _ = resolve(entry.name)
    except ConfigError as exc:
        raise ConfigError(source, f"{where}.name", exc.reason, entry.name) from None
    config_class = getattr(cls, "config_class", None)
    if config_class is not None and dataclasses.is_dataclass(config_class):
        from_mapping(config_class, entry.options, source=source, prefix=f"{where}.options")
        return
    try:
        inspect.signature(cls).bind(**entry.options)
    except TypeError as exc:
        raise ConfigError(source, f"{where}.options", str(exc), entry.options) from None


def _is_family(path: Path) -> bool:
    from testbed.world.families import find_distributions
    from testbed.world.scenario import _load_raw

    return bool(find_distributions(_load_raw(path, ()), str(path)))


def _check_samples(source: str, where: str, samples: int | None, seed: int,
                   scenarios: list[Path]) -> frozenset[Path]:
    """The families among ``scenarios``, each sample loaded (a bad draw is its error line);
    a family needs ``samples`` and ``samples`` needs a family."""
    from testbed.world.families import load_family

    families = frozenset(p for p in scenarios if _is_family(p))
    if families and samples is None:
        raise ConfigError(source, f"{where}.samples", "the group has scenario families "
                          "(files with distributions): give samples = N", None)
    if samples is not None and not families:
        raise ConfigError(source, f"{where}.samples", "only for scenario families (files with "
                          "distributions); the group has none", samples)
    for path in sorted(families):
        family = load_family(path)
        for k in range(samples or 0):
            family.sample(k, seed)  # a draw the scenario rules refuse: its own error line
    return families


def _scenarios(source: str, where: str, patterns: tuple[str, ...], base: Path) -> list[Path]:
    from testbed.world import load_scenario

    out: list[Path] = []
    for i, pattern in enumerate(patterns):
        field = f"{where}.scenarios[{i}]"
        full = Path(pattern) if Path(pattern).is_absolute() else base / pattern
        if glob.has_magic(pattern):
            found = sorted(Path(p) for p in glob.glob(str(full)))
            if not found:
                raise ConfigError(source, field, "no scenario file matches", pattern)
        else:
            if not full.is_file():
                raise ConfigError(source, field, "scenario file not found", pattern)
            found = [full]
        for path in found:
            if not _is_family(path):
                load_scenario(path)  # a bad scenario: its own one-line error, naming its file
            resolved = path.resolve()
            if resolved not in out:
                out.append(resolved)
    return out


def load_suite(path: str | Path) -> Suite:
    """Load and validate a suite file (see the module docstring).

    Raises:
        ConfigError: one line naming the file and the field, for any problem.
    """
    path = Path(path)
    source = str(path)
    data = load_toml(path)
    options: dict[int, dict[str, Any]] = {}
    entries = data.get("controllers")
    if isinstance(entries, list):
        stripped = []
        for i, item in enumerate(entries):
            if isinstance(item, dict):
                opts = item.get("options", {})
                if not isinstance(opts, dict):
                    raise ConfigError(source, f"controllers[{i}].options", "must be a table", opts)
                options[i] = dict(opts)
                item = {k: v for k, v in item.items() if k != "options"}
            stripped.append(item)
        data = {**data, "controllers": stripped}
    sf = from_mapping(_SuiteFile, data, source=source)
    variants: dict[str, ControllerEntry] = {}
    for i, v in enumerate(sf.controllers):
        if v.id in variants:
            raise ConfigError(source, f"controllers[{i}].id", "repeats an earlier id", v.id)
        entry = ControllerEntry(v.id, v.name, options.get(i, {}))
        _check_options(source, f"controllers[{i}]", entry)
        variants[v.id] = entry
    d = sf.defaults
    base = path.parent
    groups: list[RunGroup] = []
    used: dict[str, ControllerEntry] = {}
    for g_index, g in enumerate(sf.runs):
        where = f"runs[{g_index}]"

        def pick(name: str, default: Any, g: GroupSettings = g, where: str = where) -> Any:
            value = getattr(g, name)
            value = getattr(d, name) if value is None else value
            if value is None and default is dataclasses.MISSING:
                raise ConfigError(source, f"{where}.{name}",
                                  "missing (give it in the group or in [defaults])")
            return default if value is None else value

        scenarios = _scenarios(source, where, pick("scenarios", dataclasses.MISSING), base)
        samples, sample_seed = pick("samples", None), int(pick("sample_seed", 0))
        families = _check_samples(source, where, samples, sample_seed, scenarios)
        ids = []
        for c_index, ref in enumerate(pick("controllers", ("nmpc",))):
            entry = _controller_entry(source, f"{where}.controllers[{c_index}]", ref, variants)
            used[entry.id] = entry
            ids.append(entry.id)
        groups.append(RunGroup(
            scenarios=tuple(scenarios), thresholds_j=tuple(pick("thresholds_j", (3.0,))),
            seeds=tuple(pick("seeds", (0,))), controllers=tuple(ids),
            duration_s=pick("duration_s", None), shield=bool(pick("shield", True)),
            expect=pick("expect", "goal"), family=g.family, samples=int(samples or 0),
            sample_seed=sample_seed, families=families))
    for i, c in enumerate(sf.criteria):
        if c.controller is not None and c.controller not in used:
            raise ConfigError(source, f"criteria[{i}].controller",
                              "names no controller of the suite's runs", c.controller)
    return Suite(
        name=sf.name or path.stem, description=sf.description, path=path.resolve(),
        controllers=used, groups=tuple(groups), criteria=sf.criteria,
        violation_margin=sf.violation_margin, violation_penalty=sf.violation_penalty,
        worker=sf.worker, log_points_every=sf.log_points_every,
        nmpc_time_budget_ms=sf.nmpc_time_budget_ms)
