"""``testbed generate FAMILY [--count N] [--seed S] --out DIR``: write samples of a scenario family.

A family is a scenario file giving some values as distributions (``{uniform = [a, b]}``,
``{normal = [mu, sigma]}``, ``{choice = [v1, ...]}``; see :mod:`testbed.world.families`). Sample
``k`` of seed ``S`` is written to ``DIR/<name>-<k>.toml`` (k = 0..N-1): a plain scenario file, paths
absolute, loadable on its own. Sample ``k`` depends only on (S, k), not on N; every sample is
validated before any file is written.
"""

from __future__ import annotations

import argparse

from testbed.cli.commands.run import _number


def _handle(args: argparse.Namespace) -> int:
    count = _number("--count", args.count, minimum=1, integer=True)
    seed = _number("--seed", args.seed, minimum=0, integer=True)
    from testbed.world.families import generate

    for path in generate(args.scenario, count, seed, args.out):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "generate", help="write samples of a scenario family as scenario files",
        description=__doc__)
    p.add_argument("scenario", help="a scenario family TOML (a file with distributions)")
    p.add_argument("--count", metavar="N", default="1", help="number of samples (default 1)")
    p.add_argument("--seed", metavar="S", default="0", help="the family's seed (default 0)")
    p.add_argument("--out", metavar="DIR", required=True, help="directory of the sample files")
    p.set_defaults(handler=_handle)
