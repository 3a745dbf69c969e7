"""``testbed validate`` as a function: run (or resume) the sweep and the closed-loop runs, then
write ``impacts.csv``, ``cases.csv``, ``closed_loop.json``, the PNG plots, ``summary.md`` and
``findings.json`` into the output directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from testbed.logs.writer import jsonable
from testbed.robot.config import DEFAULT_ROBOT_PATH, load_robot
from testbed.validation import report
from testbed.validation.cases import ValidationCase, full_sweep, quick_sweep
from testbed.validation.closed_loop import (
    ClosedLoopCache,
    ClosedLoopSpec,
    full_specs,
    quick_specs,
    run_closed_loop,
)
from testbed.validation.executor import ExecutorName, execute
from testbed.validation.runner import CaseResult, run_case
from testbed.validation.store import SweepStore


@dataclasses.dataclass(frozen=True)
class ValidateOptions:
    """Options of :func:`validate` (the CLI flags).

    ``cases`` / ``closed_loop_specs`` override the sweep / the closed-loop runs chosen by
    ``quick`` (tests use smaller ones); ``closed_loop=False`` skips the closed loop;
    ``obstacles`` keeps only the cases of these obstacle types.
    """

    out_dir: Path
    quick: bool = False
    jobs: int = 1
    executor: ExecutorName = "local"
    address: str | None = None
    robot_path: Path = DEFAULT_ROBOT_PATH
    closed_loop: bool = True
    progress: bool = True
    lidar: bool = True
    fresh_closed_loop: bool = False
    cases: tuple[ValidationCase, ...] | None = None
    closed_loop_specs: tuple[ClosedLoopSpec, ...] | None = None
    obstacles: tuple[str, ...] | None = None


def _case_task(task: tuple[ValidationCase, str, bool]) -> CaseResult:
    case, robot_path, lidar = task
    return run_case(case, robot_path, lidar=lidar)


@contextlib.contextmanager
def _progress(enabled: bool, total: int, label: str) -> Iterator[Any]:
    if not enabled or total == 0:
        yield lambda: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), transient=False) as bar:
        task = bar.add_task(label, total=total)
        yield lambda: bar.advance(task)


def validate(opts: ValidateOptions) -> dict[str, Any]:
    """Run the validation (see the module docstring); returns the findings dict (also written
    to ``findings.json``) with ``computed_cases``, ``reused_cases``, ``computed_runs`` and
    ``reused_runs`` added.

    Raises:
        ExecutorError: bad executor settings or Ray unavailable.
        ConfigError: bad robot file.
    """
    out = Path(opts.out_dir)
    robot_path = Path(opts.robot_path).resolve()
    robot = load_robot(robot_path)
    cases = list(opts.cases) if opts.cases is not None else (
        quick_sweep() if opts.quick else full_sweep())
    if opts.obstacles is not None:
        cases = [c for c in cases if c.obstacle in opts.obstacles]
    store = SweepStore(out).open()
    pending = [c for c in cases if not store.done(c.case_id)]
    with _progress(opts.progress, len(pending), "open-loop cases") as advance:
        def _done(task: Any, result: CaseResult) -> None:
            store.add(result)
            advance()

        execute(_case_task, [(c, str(robot_path), opts.lidar) for c in pending],
                jobs=opts.jobs, executor=opts.executor, address=opts.address, on_result=_done)

    cl_results: list[dict[str, Any]] | None = None
    computed_runs = reused_runs = 0
    cl_note = ""
    if opts.closed_loop:
        specs = list(opts.closed_loop_specs) if opts.closed_loop_specs is not None else (
            quick_specs(out / "closed_loop") if opts.quick else full_specs(out / "closed_loop"))
        cache = ClosedLoopCache(out / "closed_loop.json")
        todo = [s for s in specs if opts.fresh_closed_loop or s.key not in cache.results]
        try:
            import testbed.loop.runner  # noqa: F401
        except ImportError as exc:
            cl_note = f"closed loop not available ({exc}); skipped"
            todo = []
        with _progress(opts.progress, len(todo), "closed-loop runs") as advance:
            failed: dict[str, dict[str, Any]] = {}

            def _cl_done(task: Any, result: dict[str, Any]) -> None:
                if result.get("outcome") == "error":
                    failed[result["key"]] = result
                else:
                    cache.add(result)
                advance()

            execute(run_closed_loop, todo, jobs=opts.jobs, executor=opts.executor,
                    address=opts.address, on_result=_cl_done)
        computed_runs = len(todo)
        reused_runs = sum(1 for s in specs if s.key in cache.results and s not in todo)
        cl_results = [failed.get(s.key) or cache.results[s.key] for s in specs
                      if s.key in failed or s.key in cache.results]

    wanted = {c.case_id for c in cases}
    rows = [r for r in store.rows if r["case_id"] in wanted]
    case_rows = {k: v for k, v in store.cases.items() if k in wanted}
    store.write_derived(report.derived_columns(store.rows, robot))
    findings = report.analyse(rows, case_rows, robot, cl_results)
    findings.update(computed_cases=len(pending), reused_cases=len(cases) - len(pending),
                    computed_runs=computed_runs, reused_runs=reused_runs,
                    closed_loop_note=cl_note, out_dir=str(out))
    if rows:
        report.write_plots(rows, robot, out)
    report.write_summary(findings, out / "summary.md",
                         title="Physics validation of the Joule risk"
                         + (" (quick sweep)" if opts.quick else ""))
    (out / "findings.json").write_text(json.dumps(jsonable(findings), indent=1),
                                       encoding="utf-8")
    return findings
