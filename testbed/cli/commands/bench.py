"""``testbed bench NAME [--json]``: run one benchmark from :mod:`testbed.bench`."""

from __future__ import annotations

import argparse
import json
from typing import Any

from testbed.cli.main import _discover


def _print_readable(result: dict[str, Any], indent: int = 0) -> None:
    for key, value in result.items():
        if isinstance(value, dict):
            print(" " * indent + f"{key}:")
            _print_readable(value, indent + 2)
        elif isinstance(value, float):
            print(" " * indent + f"{key}: {value:.6g}")
        else:
            print(" " * indent + f"{key}: {value}")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="run a speed benchmark")
    benches = parser.add_subparsers(dest="bench", metavar="NAME")
    benches.required = True
    for module in _discover("testbed.bench"):
        p = benches.add_parser(module.NAME, help=module.HELP)
        p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
        if hasattr(module, "add_arguments"):
            module.add_arguments(p)

        def handler(args: argparse.Namespace, module=module) -> int:
            result = module.run(args)
            if args.json:
                print(json.dumps(result))
            else:
                _print_readable(result)
            return 0

        p.set_defaults(handler=handler)
