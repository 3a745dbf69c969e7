"""``testbed bench NAME [--json]``: run one benchmark from :mod:`testbed.bench`.

The benchmarks import the heavy stack (numpy, the mapper, the NMPC): ``testbed bench --help``
lists them without importing any (their ``NAME`` and ``HELP`` are read from the source), and a
benchmark's module is imported only when its name is given on the command line (its
``add_arguments`` then fills its parser: ``testbed bench nmpc --help`` imports
:mod:`testbed.bench.nmpc` and nothing else).
"""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import pkgutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

PACKAGE = "testbed.bench"


def _print_readable(result: dict[str, Any], indent: int = 0) -> None:
    for key, value in result.items():
        if isinstance(value, dict):
            print(" " * indent + f"{key}:")
            _print_readable(value, indent + 2)
        elif isinstance(value, float):
            print(" " * indent + f"{key}: {value:.6g}")
        else:
            print(" " * indent + f"{key}: {value}")


class _LazySubParsers(argparse._SubParsersAction):
    """Sub-parsers whose arguments are added only when their name is the one being parsed."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.loaders: dict[str, Callable[[argparse.ArgumentParser], None]] = {}

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        load = self.loaders.pop(values[0], None)
        if load is not None:
            load(self._name_parser_map[values[0]])
        super().__call__(parser, namespace, values, option_string)


def _constants(path: Path) -> dict[str, str]:
    """The module-level ``NAME = "..."`` and ``HELP = "..."`` of a benchmark's source."""
    out: dict[str, str] = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if (isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name) and node.targets[0].id in ("NAME", "HELP")
                and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
            out[node.targets[0].id] = node.value.value
    return out


def benchmarks() -> list[tuple[str, str, str]]:
    """(NAME, HELP, module) of every benchmark in :mod:`testbed.bench`, in module-name order;
    read from the sources (a module whose NAME or HELP is not a plain string is imported)."""
    pkg = importlib.import_module(PACKAGE)
    rows = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = f"{PACKAGE}.{info.name}"
        path = Path(pkg.__path__[0]) / f"{info.name}.py"
        found = _constants(path) if path.is_file() else {}
        if len(found) < 2:
            mod = importlib.import_module(module)
            found = {"NAME": mod.NAME, "HELP": mod.HELP}
        rows.append((found["NAME"], found["HELP"], module))
    return rows


def _loader(module_name: str) -> Callable[[argparse.ArgumentParser], None]:
    def load(p: argparse.ArgumentParser) -> None:
        module = importlib.import_module(module_name)
        if hasattr(module, "add_arguments"):
            module.add_arguments(p)
        p.set_defaults(tuned_allocator=getattr(module, "TUNED_ALLOCATOR", True))

    return load


def _handler(args: argparse.Namespace) -> int:
    module = importlib.import_module(args.bench_module)
    result = module.run(args)
    if args.json:
        print(json.dumps(result))
    else:
        _print_readable(result)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="run a speed benchmark",
        description="Run one benchmark (`testbed bench NAME --help`: its options).")
    benches = parser.add_subparsers(dest="bench", metavar="NAME", action=_LazySubParsers)
    benches.required = True
    for name, help_text, module in benchmarks():
        p = benches.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
        p.set_defaults(handler=_handler, bench_module=module)
        benches.loaders[name] = _loader(module)
