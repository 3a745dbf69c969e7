"""Entry point of the ``testbed`` command: argument parsing, plug-in discovery, error policy.

Error policy: any :class:`~testbed.errors.TestbedError` (bad scenario, bad flag value, unreadable
log, ...) is printed as one line ``testbed: error: ...`` on stderr with exit code 2 and no
traceback. argparse's own usage errors also exit 2. Ctrl-C exits 130.

Answering at once: building the parser imports every module of :mod:`testbed.cli.commands`
(each adds its sub-command with ``register(subparsers)``), so those modules import nothing heavy
at module level (no numpy, pybullet, casadi, trimesh, numba, scipy, matplotlib, rich, mcap):
their handlers import what they need. ``--help``, ``--version`` and a refused flag therefore
never pay for the simulator stack (``testbed bench cli`` times them; the target is 0.3 s), and
``tests/test_cli_speed.py`` checks that building the parser imports none of those packages.

The tuned allocator (:mod:`testbed.cli.allocator`) costs one re-execution of the interpreter;
:func:`entry` pays it only once the arguments are parsed and only for the commands that solve
the NMPC (their parsers set ``tuned_allocator=True``: ``run``, ``bench``, ``validate``,
``compile``), never for ``--help``, ``--version``, a usage error or the light commands.

Leaving at once: ``testbed run`` ends its process as soon as its log is finished and its summary
printed, without the interpreter's teardown (about half a second of unloading numba, CasADi and
PyBullet; :func:`testbed.startup.exit_now`).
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


def main(argv: Sequence[str] | None = None, *, tune_allocator: bool = False,
         exit_when_done: bool = False) -> int:
    """Parse ``argv`` (default: the process's arguments) and run the command's handler.

    ``tune_allocator``: re-execute the process under the tuned allocator first when the
    command asks for it (:func:`entry` does; a library caller such as the tests does not).
    ``exit_when_done``: a command that asks for it (its parser sets ``exit_when_done=True``:
    ``run``) imports without the garbage collector and ends the process as soon as it has
    returned, without the interpreter's teardown (:mod:`testbed.startup`; :func:`entry` does
    this, a library caller does not)."""
    try:
        # inside the try: a Ctrl-C while the commands' modules are still imported is one line too
        parser = build_parser()
        args = parser.parse_args(argv)
        if tune_allocator and getattr(args, "tuned_allocator", False):
            from testbed.cli.allocator import reexec_tuned

            reexec_tuned()  # returns when it does not apply (or in the re-executed process)
        quick = exit_when_done and getattr(args, "exit_when_done", False)
        if quick:
            from testbed import startup

            startup.hold_gc()  # the handler's imports: released by its startup.release_gc()
        code = int(args.handler(args) or 0)
        if quick:
            startup.exit_now(code)
        return code
    except TestbedError as exc:
        print(f"testbed: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("testbed: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``testbed`` command: :func:`main` on the process's arguments; the commands that solve
    the NMPC run under the tuned allocator (:mod:`testbed.cli.allocator`; the process
    re-executes itself once, after parsing, to get it)."""
    sys.exit(main(tune_allocator=True, exit_when_done=True))


if __name__ == "__main__":  # pragma: no cover
    entry()
