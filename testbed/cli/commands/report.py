"""``testbed report measure|render|check``: the README's results and performance tables.

``measure`` runs the paper's runs, the shipped controllers on the paper's scene and a series of
every benchmark, writes their JSON into ``docs/results/`` with the machine and the date, and
rewrites the README's generated blocks; ``render`` only rewrites them from the files; ``check``
exits 1 when the README is stale (:mod:`testbed.docs`).
"""

from __future__ import annotations

import argparse


def _handle(args: argparse.Namespace) -> int:
    from testbed import docs

    argv = [args.action]
    if args.action == "measure":
        argv += ["--runs", str(args.runs)] + [f"--only={part}" for part in args.only or ()]
        argv += [f"--suite={suite}" for suite in args.suite or ()]
    return docs.main(argv)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="measure and render the README's results and benchmark tables",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("measure", "render", "check"))
    p.add_argument("--runs", type=int, default=5, help="measure: runs of each benchmark")
    p.add_argument("--only", choices=("paper", "controllers", "routes", "evaluate", "bench"),
                   action="append",
                   help="measure: only this part (repeatable)")
    p.add_argument("--suite", choices=("paper", "generalization", "terrain"), action="append",
                   help="measure: of the evaluation part, only this suite (repeatable)")
    p.set_defaults(handler=_handle, tuned_allocator=True)
