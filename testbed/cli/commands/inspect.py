"""``testbed inspect LOG [--json]``: topics, counts, duration, outcome, peaks, impacts."""

from __future__ import annotations

import argparse
import json


def _handle(args: argparse.Namespace) -> int:
    from testbed.logs.summary import format_summary, summarize  # mcap: imported when used

    summary = summarize(args.log)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("inspect", help="summarise an MCAP log of a run")
    p.add_argument("log", help="path to a .mcap file written by `testbed run`")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=_handle)
