"""Entry point of the ``testbed`` command: argument parsing, plug-in discovery, error policy.

Error policy: any :class:`~testbed.errors.TestbedError` (bad scenario, bad flag value, unreadable
log, ...) is printed as one line ``testbed: error: ...`` on stderr with exit code 2 and no
traceback. argparse's own usage errors also exit 2. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from testbed import __version__
from testbed.errors import TestbedError


def _discover(package: str) -> list:
    pkg = importlib.import_module(package)
    names = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))
    return [importlib.import_module(f"{package}.{n}") for n in names]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="testbed",
        description="Physics-validated testbed for risk-aware navigation (Lambda-Field, NMPC).",
    )
    parser.add_argument("--version", action="version", version=f"testbed {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in _discover("testbed.cli.commands"):
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        # inside the try: a Ctrl-C while the commands' modules are still imported is one line too
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.handler(args) or 0)
    except TestbedError as exc:
        print(f"testbed: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("testbed: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``testbed`` command: :func:`main` on the process's arguments, under the tuned
    allocator (:mod:`testbed.cli.allocator`; re-executes itself once to get it)."""
    from testbed.cli.allocator import reexec_tuned

    reexec_tuned()
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    entry()
