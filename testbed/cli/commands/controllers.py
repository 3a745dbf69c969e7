"""``testbed controllers``: the controllers ``testbed run --controller NAME`` can use."""

from __future__ import annotations

import argparse


def _handle(args: argparse.Namespace) -> int:
    from testbed.controllers import DEFAULT, available

    rows = available()
    width = max(len(name) for name, _, _ in rows)
    for name, source, line in rows:
        mark = " (default)" if name == DEFAULT else ""
        print(f"{name:<{width}}  {line}{mark}" + ("" if source == "shipped" else f" [{source}]"))
    print("or package.module:ClassName, importable from the current directory")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "controllers", help="list the controllers `testbed run --controller` can use",
        description=__doc__)
    p.set_defaults(handler=_handle)
