"""Controllers for the closed loop, and how ``--controller NAME`` finds one.

``NAME`` is, in this order:

1. a shipped controller: ``nmpc`` (the default), ``pure-pursuit``, ``speed-cap``;
2. an installed one: an entry point of the group ``testbed.controllers`` (in a package's
   ``pyproject.toml``: ``[project.entry-points."testbed.controllers"] my-planner =
   "my_pkg.planner:MyPlanner"``);
3. ``package.module:ClassName``, importable from the current directory.

The class must satisfy :class:`testbed.control.api.Controller` (``reset`` and ``step``). Its
options (``--controller-option KEY=VALUE``, values parsed as TOML) go to its constructor: as
one validated frozen dataclass when the class names one in ``config_class`` (unknown keys and
bad values are refused naming the key), else as keyword arguments. ``version`` (a class
attribute) or the version of the package it comes from is recorded with the options in the
log's metadata and the run's JSON.

Nothing here imports the controllers' heavy dependencies until one is built.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import inspect
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from testbed.errors import ConfigError

ENTRY_POINT_GROUP = "testbed.controllers"

#: name -> (target, one line)
SHIPPED: dict[str, tuple[str, str]] = {
    "nmpc": ("testbed.controllers.nmpc:NMPCController",
             "the paper's NMPC: E[r] <= threshold as a hard constraint on the Lambda-Field"),
    "pure-pursuit": ("testbed.controllers.pure_pursuit:PurePursuit",
                     "risk-unaware pure pursuit of the reference at a constant speed"),
    "speed-cap": ("testbed.controllers.speed_cap:SpeedCap",
                  "pure pursuit slowed to the analytic speed r(v, H) = threshold of the "
                  "known hazard ahead"),
}
DEFAULT = "nmpc"


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """Which controller a run uses: recorded in the log's metadata and the run's JSON."""

    name: str
    target: str  # module:Class
    source: str  # "shipped", "entry point (<dist>)", "import"
    version: str
    options: dict[str, Any]


def available() -> list[tuple[str, str, str]]:
    """``(name, source, one line)`` of every shipped and installed controller."""
    rows = [(name, "shipped", line) for name, (_, line) in SHIPPED.items()]
    for ep in _entry_points():
        dist = getattr(ep.dist, "name", "?") if getattr(ep, "dist", None) else "?"
        rows.append((ep.name, f"entry point ({dist})", ep.value))
    return rows


def _entry_points() -> list[Any]:
    return list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))


def resolve(name: str) -> tuple[type, str, str]:
    """The class ``name`` names, its ``module:Class`` target and where it was found.

    Raises:
        ConfigError: unknown name, import error, not a class, not a Controller.
    """
    field = "--controller"
    if name in SHIPPED:
        target, source = SHIPPED[name][0], "shipped"
    else:
        eps = [ep for ep in _entry_points() if ep.name == name]
        if eps:
            target = eps[0].value
            dist = getattr(eps[0].dist, "name", "?") if getattr(eps[0], "dist", None) else "?"
            source = f"entry point ({dist})"
        elif ":" in name:
            target, source = name, "import"
        else:
            known = ", ".join(n for n, _, _ in available())
            raise ConfigError("command line", field,
                              f"unknown controller (known: {known}; or package.module:Class)",
                              name)
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ConfigError("command line", field, "must be NAME or package.module:ClassName",
                          name)
    cwd = str(Path.cwd())
    if source == "import" and cwd not in sys.path:
        sys.path.insert(0, cwd)  # importable from the current directory, as documented
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # any import-time failure is the user's module's
        raise ConfigError("command line", field,
                          f"cannot import {module_name}: {type(exc).__name__}: {exc}",
                          name) from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError("command line", field, f"{module_name} has no {attr}", name)
        obj = getattr(obj, part)
    if not inspect.isclass(obj):
        raise ConfigError("command line", field, f"{target} is not a class", name)
    missing = [m for m in ("reset", "step") if not callable(getattr(obj, m, None))]
    if missing:
        raise ConfigError("command line", field,
                          f"{target} is not a Controller (no {' or '.join(missing)} method)",
                          name)
    return obj, target, source


def _version(cls: type, source: str) -> str:
    version = getattr(cls, "version", None)
    if version is not None:
        return str(version)
    top = cls.__module__.split(".")[0]
    try:
        return importlib.metadata.version(top)
    except importlib.metadata.PackageNotFoundError:
        return "unversioned"


def build(name: str, options: Mapping[str, Any] | None = None) -> tuple[Any, ControllerSpec]:
    """A new controller named ``name`` with ``options``, and its :class:`ControllerSpec`.

    Raises:
        ConfigError: as :func:`resolve`, and for options the class refuses (naming the key).
    """
    from testbed import __version__
    from testbed.config import from_mapping, to_mapping
    from testbed.control.api import Controller

    cls, target, source = resolve(name)
    options = dict(options or {})
    where = f"--controller-option ({name})"
    config_class = getattr(cls, "config_class", None)
    try:
        if config_class is not None and dataclasses.is_dataclass(config_class):
            config = from_mapping(config_class, options, source=where)
            controller = cls(config)
            recorded = to_mapping(config)
        else:
            controller = cls(**options)
            recorded = dict(options)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(where, "", f"{target} refused its options: {exc}", options) from None
    except Exception as exc:
        raise ConfigError(where, "", f"{target} failed to construct: "
                          f"{type(exc).__name__}: {exc}") from None
    if not isinstance(controller, Controller):
        raise ConfigError("command line", "--controller", f"{target} is not a Controller", name)
    version = __version__ if source == "shipped" else _version(cls, source)
    if source == "shipped" and getattr(cls, "version", None) is not None:
        version = f"{__version__}+{cls.version}"
    return controller, ControllerSpec(name, target, source, version, recorded)


def spec_of(controller: Any) -> ControllerSpec:
    """The :class:`ControllerSpec` of a controller object built by the caller (a test's or a
    notebook's own instead of a name): its class as the target, its config as the options.

    Raises:
        ConfigError: it does not satisfy the Controller protocol.
    """
    from testbed.config import to_mapping
    from testbed.control.api import Controller

    cls = type(controller)
    target = f"{cls.__module__}:{cls.__qualname__}"
    if not isinstance(controller, Controller):
        raise ConfigError("", "controller", f"{target} is not a Controller (reset and step)")
    config = getattr(controller, "config", None)
    options = to_mapping(config) if dataclasses.is_dataclass(config) else {}
    return ControllerSpec(cls.__name__, target, "object", _version(cls, "object"), options)
