"""Scenario families: scenario files whose values may be distributions, and their samples.

Syntax. Anywhere a scenario file expects a value (a number, a string, an array, an element of an
array, e.g. ``world.speed_bumps[0].height_m``, ``start.x_m``, ``route.goal_xy[1]``,
``run.duration_s``), a family may give a one-key TOML inline table instead:

- ``{uniform = [a, b]}``: a number drawn uniformly in ``[a, b]`` (``a <= b``, both finite numbers).
  On an integer field (``run.seed``) both bounds must be integers and the draw is an integer in
  ``a..b`` (both included).
- ``{normal = [mu, sigma]}``: a number drawn from N(mu, sigma^2) (``sigma > 0``); float fields only.
- ``{choice = [v1, v2, ...]}``: one of the values, each with the same probability (non-empty; the
  values may be of any type the field accepts: numbers, strings, arrays, tables). Relative paths
  in a choice of ``robot``, ``mesh_file`` or a ``lidar_pattern`` file resolve against the file that
  wrote them, as plain paths do.

A file with at least one distribution (after ``extends`` merging: a family may extend a shipped
world and randomise a few keys, or extend another family) is a *family*.
:func:`testbed.world.load_scenario` refuses a family with a :class:`FamilyError` (a ConfigError)
naming ``testbed generate`` and ``testbed run --sample K``: it never picks a value silently.

Rules, checked when the family is read (one :class:`~testbed.errors.ConfigError` naming the file
and the dotted field): a distribution table has exactly one key, one of ``uniform``, ``normal``,
``choice``; its value is an array of the right arity (2, 2, >= 1) of finite numbers (uniform,
normal); ``low <= high``; ``sigma > 0``; a uniform bound or a numeric choice value outside the
field's declared range (``gt``/``ge``/``lt``/``le``, e.g. a height <= 0) is refused at once.

Sampling. Sample ``k`` of seed ``s`` draws with ``np.random.default_rng(np.random.SeedSequence(
[s, k]))``, one draw per distribution, in the order of the sorted dotted paths: sample ``k`` is the
same whatever the number of samples generated. The sample is then validated as any scenario
(field ranges, cross-field rules, objects inside the world...); an invalid draw refuses that
sample with one error line naming the field, the drawn value and the sample. In particular a
``normal`` on a bounded field (e.g. a height, ``gt=0``) is never clipped: a draw out of range
refuses the sample. The sample's ``name`` is the family's name (default: the file name) + ``-k``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from testbed.config import _check_bounds
from testbed.errors import ConfigError

KINDS = ("choice", "normal", "uniform")
_SYNTAX = "{uniform = [a, b]}, {normal = [mu, sigma]} or {choice = [v1, ...]}"


class FamilyError(ConfigError):
    """:func:`~testbed.world.load_scenario` was given a family (sample it instead)."""


@dataclass(frozen=True)
class Distribution:
    """One randomised value of a family: where it is and how it is drawn."""

    field: str  # dotted path, e.g. "world.speed_bumps[0].height_m"
    path: tuple[str | int, ...]  # the keys and indices leading to it in the raw mapping
    kind: str  # "uniform", "normal" or "choice"
    args: tuple[Any, ...]
    integer: bool = False  # uniform on an integer field: integer draws, both bounds included

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "uniform":
            low, high = self.args
            if self.integer:
                return int(rng.integers(low, high, endpoint=True))
            return float(rng.uniform(low, high))
        if self.kind == "normal":
            return float(rng.normal(*self.args))
        return copy.deepcopy(self.args[int(rng.integers(len(self.args)))])

    def describe(self) -> str:
        return f"{self.kind} {list(self.args)!r}"


# -- detection and validation ----------------------------------------------------------------------


def _join(prefix: str, name: str) -> str:
    if not prefix:
        return name
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


def _unwrap(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        non_none = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(non_none) == 1:
            return non_none[0]
    return tp


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _parse(tp: Any, value: dict, path: tuple, field: str, meta: Mapping[str, Any],
           source: str) -> Distribution:
    if len(value) != 1:
        raise ConfigError(source, field, f"a distribution is one of {_SYNTAX} (one key)", value)
    kind, args = next(iter(value.items()))
    if kind not in KINDS:
        raise ConfigError(source, field, f"unknown distribution {kind!r} (known: "
                          f"{', '.join(KINDS)})", value)
    if not isinstance(args, list):
        raise ConfigError(source, field, f"{kind} takes an array", value)
    if kind == "choice":
        if not args:
            raise ConfigError(source, field, "choice needs at least one value", value)
        for i, v in enumerate(args):
            if _is_number(v):
                _in_range(v, meta, source, field, f"choice value [{i}] {v!r}", value)
        return Distribution(field, path, kind, tuple(args))
    a_name, b_name = ("low", "high") if kind == "uniform" else ("mu", "sigma")
    if len(args) != 2:
        raise ConfigError(source, field, f"{kind} takes 2 numbers [{a_name}, {b_name}], not "
                          f"{len(args)}", value)
    for name, v in zip((a_name, b_name), args, strict=True):
        if not _is_number(v):
            raise ConfigError(source, field, f"{kind} {name} must be a number", value)
        if not math.isfinite(v):
            raise ConfigError(source, field, f"{kind} {name} must be finite", value)
    a, b = args
    if tp not in (int, float):
        raise ConfigError(source, field, f"{kind} needs a number field (use choice)", value)
    if kind == "normal":
        if b <= 0:
            raise ConfigError(source, field, f"normal sigma {b!r} must be > 0", value)
        if tp is int:
            raise ConfigError(source, field, "normal on an integer field (use uniform or "
                              "choice)", value)
        return Distribution(field, path, kind, (float(a), float(b)))
    if a > b:
        raise ConfigError(source, field, f"uniform low {a!r} > high {b!r}", value)
    _in_range(a, meta, source, field, f"uniform low {a!r}", value)
    _in_range(b, meta, source, field, f"uniform high {b!r}", value)
    if tp is int:
        if not all(isinstance(v, int) for v in args):
            raise ConfigError(source, field, "uniform on an integer field needs integer bounds",
                              value)
        return Distribution(field, path, kind, (a, b), integer=True)
    return Distribution(field, path, kind, (float(a), float(b)))


def _in_range(v: Any, meta: Mapping[str, Any], source: str, field: str, what: str,
              shown: Any) -> None:
    try:
        _check_bounds(v, meta, source, field)
    except ConfigError as exc:
        raise ConfigError(source, field, f"{what} outside the field's range: {exc.reason}",
                          shown) from None


def _walk(tp: Any, value: Any, path: tuple, field: str, meta: Mapping[str, Any], source: str,
          out: list[Distribution]) -> None:
    tp = _unwrap(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, dict):
            hints = typing.get_type_hints(tp)
            fields = {f.name: f for f in dataclasses.fields(tp) if f.init}
            for key, v in value.items():
                if key in fields:  # an unknown key: the scenario validation names it
                    _walk(hints[key], v, (*path, key), _join(field, key), fields[key].metadata,
                          source, out)
        return
    if isinstance(value, dict):
        origin = typing.get_origin(tp) or tp
        if tp is Any or (isinstance(origin, type) and issubclass(origin, Mapping)):
            return  # a field that is a free-form table (none today)
        out.append(_parse(tp, value, path, field, meta, source))
        return
    if typing.get_origin(tp) is tuple and isinstance(value, list):
        args = typing.get_args(tp)
        for i, v in enumerate(value):
            if len(args) == 2 and args[1] is Ellipsis:
                et = args[0]
            elif i < len(args):
                et = args[i]
            else:
                continue  # wrong length: the scenario validation says so
            _walk(et, v, (*path, i), f"{field}[{i}]", meta, source, out)


def find_distributions(data: Mapping[str, Any], source: str = "") -> list[Distribution]:
    """The distributions of a raw scenario mapping (after ``extends`` merging), validated, sorted
    by dotted path; empty for a plain scenario.

    Raises:
        ConfigError: naming ``source`` and the field, for a malformed distribution.
    """
    from testbed.world.scenario import _ScenarioFile

    out: list[Distribution] = []
    _walk(_ScenarioFile, dict(data), (), "", {}, source, out)
    return sorted(out, key=lambda d: d.field)


def refuse_family(data: Mapping[str, Any], source: str) -> None:
    """Raise :class:`FamilyError` when the raw mapping holds distributions (see the module doc)."""
    dists = find_distributions(data, source)
    if dists:
        raise FamilyError(
            source, "", f"is a scenario family ({len(dists)} distribution(s), e.g. "
            f"{dists[0].field} = {dists[0].describe()}), not one scenario: write samples with "
            f"`testbed generate {source} --count N --out DIR` or run one with `testbed run "
            f"{source} --sample K`")


# -- sampling --------------------------------------------------------------------------------------


def _set(data: Any, path: tuple[str | int, ...], value: Any) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def _check_seed(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError("", name, "must be an integer >= 0", value)
    return value


@dataclass(frozen=True, eq=False)
class Family:
    """A scenario family read from ``source`` (see the module docstring)."""

    source: Path
    name: str
    data: dict[str, Any]  # the raw merged mapping, paths absolute, distributions in place
    distributions: tuple[Distribution, ...]

    def sample_mapping(self, index: int, seed: int = 0) -> dict[str, Any]:
        """The raw mapping of sample ``index`` of ``seed`` (not yet validated)."""
        index, seed = _check_seed("index", index), _check_seed("seed", seed)
        rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
        out = copy.deepcopy(self.data)
        for dist in self.distributions:  # sorted by dotted path: a stable order of the draws
            _set(out, dist.path, dist.draw(rng))
        out = {"name": f"{self.name}-{index}", **{k: v for k, v in out.items() if k != "name"}}
        return out

    def sample(self, index: int, seed: int = 0):
        """Sample ``index`` of ``seed`` as a validated :class:`~testbed.world.Scenario`.

        Raises:
            ConfigError: naming the family file, the field, the sample and the drawn value.
        """
        from testbed.world.scenario import _build_scenario

        data = self.sample_mapping(index, seed)
        try:
            return _build_scenario(data, self.source)
        except ConfigError as exc:
            drawn = next((d for d in self.distributions
                          if exc.field == d.field or exc.field.startswith(d.field + ".")
                          or exc.field.startswith(d.field + "[")), None)
            how = f" (drawn from {drawn.describe()})" if drawn is not None else ""
            raise ConfigError(exc.source, exc.field, f"sample {index} of seed {seed}{how}: "
                              f"{exc.reason}", exc.value) from None

    def sample_toml(self, index: int, seed: int = 0) -> str:
        """Sample ``index`` of ``seed`` as the text of a scenario file (validated first)."""
        self.sample(index, seed)
        header = (f"# Sample {index} of the scenario family {self.source} (seed {seed}), written "
                  f"by `testbed generate`.\n# Paths are absolute; every value is concrete.\n")
        return header + to_toml(self.sample_mapping(index, seed))


def load_family(path: str | Path) -> Family:
    """Read a family file (``extends`` merged, distributions validated).

    Raises:
        ConfigError: the file is not readable, has malformed distributions, or has none (a plain
            scenario: load it with :func:`~testbed.world.load_scenario`).
    """
    from testbed.world.scenario import _load_raw

    path = Path(path)
    data = _load_raw(path, ())
    dists = find_distributions(data, str(path))
    if not dists:
        raise ConfigError(str(path), "", f"is not a scenario family (no value is a distribution: "
                          f"{_SYNTAX}); load or run it as a scenario")
    name = data.get("name") if isinstance(data.get("name"), str) and data.get("name") else path.stem
    return Family(source=path.resolve(), name=name, data=data, distributions=tuple(dists))


def generate(path: str | Path, count: int, seed: int, out_dir: str | Path) -> list[Path]:
    """Write samples ``0..count-1`` of seed ``seed`` as ``out_dir/<name>-<k>.toml``; every
    sample is validated before any file is written. Returns the paths written."""
    family = load_family(path)
    texts = [family.sample_toml(k, seed) for k in range(_check_seed("count", count))]
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(str(out), "", f"cannot create the directory: {exc.strerror}") from None
    paths = []
    for k, text in enumerate(texts):
        p = out / f"{family.name}-{k}.toml"
        try:
            p.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise ConfigError(str(p), "", f"cannot write: {exc.strerror}") from None
        paths.append(p)
    return paths


# -- TOML writer -----------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys are strings, not {k!r}")
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that reads back as the same float
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list | tuple) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _table(table: Mapping[str, Any], prefix: str, lines: list[str]) -> None:
    nested = []
    for k, v in table.items():
        if isinstance(v, Mapping) or _is_table_array(v):
            nested.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in nested:
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, Mapping):
            lines.extend(["", f"[{name}]"])
            _table(v, name, lines)
        else:
            for item in v:
                lines.extend(["", f"[[{name}]]"])
                _table(item, name, lines)


def to_toml(data: Mapping[str, Any]) -> str:
    """A TOML document for a mapping of str, int, float, bool, lists, tables and arrays of tables
    (what scenario files use); ``tomllib.loads(to_toml(d)) == d``."""
    lines: list[str] = []
    _table(data, "", lines)
    return "\n".join(lines).lstrip("\n") + "\n"
