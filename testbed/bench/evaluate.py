"""``testbed bench evaluate``: runs per hour of ``testbed evaluate`` on a suite (default
``suites/paper.toml``, the paper's four runs), with ``--jobs 1`` and ``--jobs 2``.

Per jobs count the whole suite is evaluated into a temporary directory (no resume), timed from
the call to the last report: ``runs_per_hour`` = runs / that wall time x 3600 (job processes'
start-up included). ``overhead_s_per_run`` is the mean over the runs of the job's wall time for
a run beyond the loop's own: ``task_s - (wall_time_s - setup_s)``, i.e. the run's setup (world,
lidar scene, worker process, the controller's reset: the NMPC's solver is built once per job),
building the controller (once per job), reading the log and computing the metrics.
``overhead_first_s`` / ``overhead_rest_s`` split it into each job's first run and the others.
``loop_s_per_run`` is the loop's own wall time (physics, lidar, mapping, controller, logging).

The headline ``runs_per_hour``, ``jobs`` and ``overhead_s_per_run`` are the largest jobs
count's; ``speedup`` is its runs per hour over the first's (target 1.7 for 2 jobs against 1 on
two cores; overhead target 0.5 s a run). The NMPC's native library is built before the runs
when missing (as ``testbed bench loop`` does), so it is no run's setup.

The machine may be shared: ``parallel_capacity`` (before and after the runs) is how many
cores two CPU-bound processes got at once, ``2 x t_alone / t_together`` of a fixed pure-Python
loop, the faster of two tries each (2.0 on two idle cores; the speedup of ``--jobs 2``
cannot exceed it).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "evaluate"
HELP = "runs per hour and per-run overhead of `testbed evaluate` (paper suite, --jobs 1 and 2)"
SUITES_DIR = Path(__file__).resolve().parents[2] / "suites"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", default=None, help="suite file (default suites/paper.toml)")
    parser.add_argument("--jobs", default="1,2", help="comma-separated jobs counts (1,2)")
    parser.add_argument("--worker", choices=("inline", "process"), default=None,
                        help="the runs' worker mode (default the suite's: inline)")


_SPIN = "n = 0\nwhile n < 8_000_000:\n    n += 1\n"


def parallel_capacity() -> float:
    """Cores two CPU-bound processes got at once: 2 x t(one alone) / t(two together)."""
    import subprocess
    import sys

    def spin(k: int) -> float:
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN]) for _ in range(k)]
        for p in procs:
            p.wait()
        return time.perf_counter() - t0

    alone = min(spin(1) for _ in range(2))  # the faster of two tries: less noise
    return 2.0 * alone / min(spin(2) for _ in range(2))


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def run(args: argparse.Namespace) -> dict[str, Any]:
    from testbed.bench.loop import _prebuild_native
    from testbed.evaluate.evaluation import evaluate, resolve_worker
    from testbed.evaluate.matrix import build_matrix
    from testbed.evaluate.suite import load_suite

    suite_path = Path(args.suite) if args.suite else SUITES_DIR / "paper.toml"
    suite = load_suite(suite_path)
    specs = build_matrix(suite)
    native_build_s = _prebuild_native(Path(specs[0].scenario_path))
    counts = [int(j) for j in args.jobs.split(",") if j.strip()]
    capacity = [parallel_capacity()]
    per_jobs: dict[str, Any] = {}
    for jobs in counts:
        records: list[dict[str, Any]] = []
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            evaluate(suite_path, tmp, jobs=jobs, worker=args.worker, quiet=True,
                     on_record=records.append)
            wall = time.perf_counter() - t0
        jobs_info = [r["job"] for r in records]
        seen: set[int] = set()
        first, rest = [], []
        for j in sorted(jobs_info, key=lambda j: j["finished_at"]):
            (rest if j["pid"] in seen else first).append(j["overhead_s"])
            seen.add(j["pid"])
        results = [r["result"] for r in records]
        per_jobs[str(jobs)] = {
            "runs": len(records),
            "wall_s": wall,
            "runs_per_hour": len(records) / wall * 3600.0,
            "worker": resolve_worker(suite, jobs, args.worker),
            "overhead_s_per_run": _mean([j["overhead_s"] for j in jobs_info]),
            "overhead_first_s": _mean(first),
            "overhead_rest_s": _mean(rest),
            "setup_s_per_run": _mean([r.get("setup_s", 0.0) for r in results]),
            "loop_s_per_run": _mean([j["loop_s"] for j in jobs_info]),
            "sim_s_per_run": _mean([r.get("sim_time_s", 0.0) for r in results]),
            "outcomes": [r.get("outcome") for r in results],
        }
    capacity.append(parallel_capacity())
    head = per_jobs[str(counts[-1])]
    base = per_jobs[str(counts[0])]
    return {
        "suite": suite.name,
        "runs_per_hour": head["runs_per_hour"],
        "jobs": counts[-1],
        "overhead_s_per_run": head["overhead_s_per_run"],
        "speedup": head["runs_per_hour"] / base["runs_per_hour"],
        "target_overhead_s_per_run": 0.5,
        "target_speedup": 1.7,
        "parallel_capacity": capacity,
        "native_build_s": native_build_s,
        "per_jobs": per_jobs,
    }
