"""``testbed evaluate SUITE [--jobs N] [--executor local|ray] [--address A] [--out DIR]
[--resume]`` and ``testbed evaluate --compare A B``.

Runs a suite (``suites/*.toml``: scenarios x controllers x thresholds x seeds, and the suite's
pass criteria; see :mod:`testbed.evaluate.suite`) in ``--jobs`` long-lived job processes, one
line per finished run on stdout and a progress line on stderr; each run's MCAP log goes to
``DIR/logs/``, its record to ``DIR/runs/`` as it finishes (``--resume`` skips the recorded
runs), and the reports (``runs.csv``, ``summary.json``, ``summary.md``, plots, ``junit.xml``)
to ``DIR`` (default ``logs/evaluate/<suite>``). Exit code 0 when every criterion holds, 1 when
one fails, 2 for a bad suite or flag (before any run).

``--compare A B`` puts two evaluation directories side by side per controller x threshold.
"""

from __future__ import annotations

import argparse
import json

from testbed.errors import ConfigError

# Nothing heavy at import: the handler imports the evaluation (and the simulator stack).


def _handle(args: argparse.Namespace) -> int:
    if args.compare:
        if args.suite:
            raise ConfigError("command line", "--compare", "takes two directories, no SUITE",
                              args.suite)
        from testbed.evaluate.report import compare

        text, rows = compare(*args.compare)
        print(json.dumps(rows) if args.json else text, end="" if not args.json else "\n")
        return 0
    if not args.suite:
        raise ConfigError("command line", "SUITE", "give a suite file (or --compare A B)")
    try:
        jobs = int(args.jobs)
    except ValueError:
        raise ConfigError("command line", "--jobs", "must be an integer", args.jobs) from None
    if jobs < 1:
        raise ConfigError("command line", "--jobs", "must be >= 1", args.jobs)
    from testbed.evaluate.evaluation import evaluate

    summary = evaluate(args.suite, args.out, jobs=jobs, executor=args.executor,
                       address=args.address, resume=args.resume, worker=args.worker)
    if args.json:
        print(json.dumps({k: summary[k] for k in ("suite", "runs", "errors", "failed_runs",
                                                  "passed", "execution")}))
    return 0 if summary["passed"] and not summary["failed_runs"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="run an evaluation suite (many runs, metrics, reports, JUnit)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("suite", nargs="?", help="suite TOML (e.g. suites/paper.toml)")
    p.add_argument("--jobs", default="1", metavar="N",
                   help="parallel jobs (long-lived processes, default 1: this process)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local processes (default) or Ray actors (needs ray installed)")
    p.add_argument("--address", metavar="A", default=None,
                   help="Ray cluster address to join (with --executor ray)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="result directory (default logs/evaluate/<suite name>)")
    p.add_argument("--resume", action="store_true",
                   help="skip the runs already recorded in DIR")
    p.add_argument("--worker", choices=("inline", "process"), default=None,
                   help="each run's recorder and perception: in the job's process (inline) or "
                   "in a worker process beside it (default the suite's worker, inline)")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"),
                   help="compare two result directories instead of running")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(handler=_handle, tuned_allocator=True)
