"""Typed, validated configuration: frozen dataclasses loaded from TOML.

Every configuration object in the testbed is a frozen dataclass whose fields carry their unit in
the name (``wheel_radius_m``) and, where a range applies, a constraint declared with
:func:`param`. :func:`from_mapping` builds such a dataclass from a TOML table and rejects, with a
:class:`~testbed.errors.ConfigError` naming the file, the dotted field and the value:

- unknown keys and missing required keys;
- values of the wrong type (``bool`` is never accepted as a number; an ``int`` is accepted where a
  ``float`` is expected);
- NaN or infinite floats (unless the field says ``finite=False``);
- values outside the declared bounds (``gt``, ``ge``, ``lt``, ``le``) or not in a ``Literal``.

Cross-field rules live in the dataclass's ``__post_init__``, which should call
:func:`validate_fields` and raise :class:`ConfigError` with ``source=""``; the loader fills in the
file and the field prefix. Direct construction in code is validated the same way.

Supported annotations: ``float``, ``int``, ``bool``, ``str``, ``Literal[...]``, nested dataclasses,
``tuple[X, ...]`` and fixed ``tuple[X, Y]`` (from TOML arrays; elements may be dataclasses from
arrays of tables), ``X | None`` (key may be absent when the default is ``None``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from testbed.errors import ConfigError

T = TypeVar("T")

_CONSTRAINTS = ("gt", "ge", "lt", "le")


def param(
    default: Any = dataclasses.MISSING,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    finite: bool = True,
    doc: str = "",
) -> Any:
    """A dataclass field with numeric bounds checked at load and construction time.

    Args:
        default: default value; omit for a required field.
        gt, ge, lt, le: strict / inclusive bounds on the value (or on every element of a tuple).
        finite: reject NaN and +-inf (default True).
        doc: one-line description with the unit, shown in error messages of derived tools.
    """
    metadata = {"gt": gt, "ge": ge, "lt": lt, "le": le, "finite": finite, "doc": doc}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata)
    if isinstance(default, list | dict | set):
        raise TypeError("mutable defaults are not allowed in frozen configuration")
    return dataclasses.field(default=default, metadata=metadata)


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing, unreadable or unparsable file raises :class:`ConfigError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "file not found") from None
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "", f"not valid TOML: {exc}") from None


def load_dataclass(cls: type[T], path: str | Path, table: str | None = None) -> T:
    """Load ``cls`` from a TOML file (optionally from one top-level ``table`` of it)."""
    data: Any = load_toml(path)
    if table is not None:
        if table not in data:
            raise ConfigError(str(path), table, "missing table")
        data = data[table]
    return from_mapping(cls, data, source=str(path), prefix=table or "")


def _join(prefix: str, name: str) -> str:
    if not prefix:
        return name
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


def _convert(tp: Any, value: Any, source: str, where: str, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None:
            return None
        if len(non_none) != 1:
            raise TypeError(f"unsupported union annotation {tp}")
        return _convert(non_none[0], value, source, where, meta)
    if origin is typing.Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(source, where, f"must be one of {choices}", value)
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(source, where, "must be an array", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(
                _convert(args[0], v, source, f"{where}[{i}]", meta) for i, v in enumerate(value)
            )
        if len(value) != len(args):
            raise ConfigError(source, where, f"must have exactly {len(args)} elements", value)
        return tuple(
            _convert(a, v, source, f"{where}[{i}]", meta)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(source, where, "must be a table", value)
        return from_mapping(tp, value, source=source, prefix=where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(source, where, "must be a number", value)
        value = float(value)
        if meta.get("finite", True) and not math.isfinite(value):
            raise ConfigError(source, where, "must be finite", value)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, where, "must be an integer", value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, where, "must be true or false", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, where, "must be a string", value)
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")


def _check_bounds(value: Any, meta: Mapping[str, Any], source: str, where: str) -> None:
    if isinstance(value, tuple):
        for i, v in enumerate(value):
            _check_bounds(v, meta, source, f"{where}[{i}]")
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if meta.get("finite", True) and isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(source, where, "must be finite", value)
    gt, ge, lt, le = (meta.get(k) for k in _CONSTRAINTS)
    if math.isnan(value):
        return
    if gt is not None and not value > gt:
        raise ConfigError(source, where, f"must be > {gt:g}", value)
    if ge is not None and not value >= ge:
        raise ConfigError(source, where, f"must be >= {ge:g}", value)
    if lt is not None and not value < lt:
        raise ConfigError(source, where, f"must be < {lt:g}", value)
    if le is not None and not value <= le:
        raise ConfigError(source, where, f"must be <= {le:g}", value)


def validate_fields(obj: Any, source: str = "", prefix: str = "") -> None:
    """Check the :func:`param` bounds of every field of dataclass instance ``obj``.

    Call it first thing in ``__post_init__`` so that objects built in code are checked too.
    """
    for f in dataclasses.fields(obj):
        _check_bounds(getattr(obj, f.name), f.metadata, source, _join(prefix, f.name))


def from_mapping(cls: type[T], data: Mapping[str, Any], *, source: str = "", prefix: str = "") -> T:
    """Build dataclass ``cls`` from a mapping (a parsed TOML table), validating everything.

    Raises:
        ConfigError: naming ``source``, the dotted field and the value, for any problem.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(source, prefix, "must be a table", data)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(source, _join(prefix, key), f"unknown key (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        where = _join(prefix, name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(source, where, "missing required key")
            continue
        kwargs[name] = _convert(hints[name], data[name], source, where, f.metadata)
    try:
        obj = cls(**kwargs)
        validate_fields(obj)  # also for dataclasses without a __post_init__
    except ConfigError as exc:
        if exc.source:
            raise
        field = _join(prefix, exc.field) if exc.field else prefix
        raise ConfigError(source, field, exc.reason, exc.value) from None
    return obj


def to_mapping(obj: Any) -> Any:
    """The inverse of :func:`from_mapping`: plain dicts/lists, e.g. for metadata records."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj
