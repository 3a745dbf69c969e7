"""``testbed plot LOG [--out DIR]``: the paper-style figures of a run, as PNG."""

from __future__ import annotations

import argparse
from pathlib import Path


def _handle(args: argparse.Namespace) -> int:
    from testbed.logs.plot import plot_log  # matplotlib: imported when used

    out = Path(args.out) if args.out else Path(args.log).parent
    for path in plot_log(args.log, out):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plot", help="draw path/Lambda-Field and time-series figures")
    p.add_argument("log", help="path to a .mcap file written by `testbed run`")
    p.add_argument("--out", help="output directory (default: next to the log)")
    p.set_defaults(handler=_handle)
