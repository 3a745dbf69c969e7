"""Where an evaluation's runs execute: this process, a local pool of long-lived job processes,
or Ray actors.

A *job* is a long-lived process that runs many runs one after the other: the simulator stack,
numba's kernels and each controller are imported and built once per job. The controller object
is built once per (name, options) in a job and handed to every later run of it
(``ClosedLoop(options, controller=obj)``); the shipped NMPC keeps its solver between runs of the
same robot, so only a job's first NMPC run pays for building it.

:func:`run_task` is what a job does for one run: the run (its MCAP log under ``DIR/logs/``), its
metrics (:mod:`~testbed.evaluate.metrics`, from the log) and the job's own timing: ``task_s``
(the job's wall time for the run, from receiving it to the metrics) and ``overhead_s`` =
``task_s`` - the loop's own wall time (``wall_time_s - setup_s`` of the result): the run's setup
(world, lidar scene, worker process, solver), the controller's build, reading the log and the
metrics.

Ray is optional (``pip install -e '.[ray]'``): :func:`execute` raises :class:`ExecutorError`
(one line, exit 2) when ``executor="ray"`` and ``import ray`` fails. ``address=None`` starts a
private local Ray instance with ``jobs`` CPUs; an address joins a running cluster (its nodes
need ``testbed`` installed and the output directory at the same path).
"""

from __future__ import annotations

import dataclasses
import os
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from testbed.parallel import ExecutorError, check_executor_args, ray_cluster

#: (controller name, options JSON) -> (controller object, its ControllerSpec as a mapping);
#: per job process
_CONTROLLERS: dict[tuple[str, str], tuple[Any, dict[str, Any]]] = {}


#: what a local pool's fork server imports once before it forks the jobs
PRELOAD = ("testbed.evaluate.executors", "testbed.evaluate.metrics", "testbed.loop.runner",
           "testbed.controllers.nmpc", "testbed.controllers.pure_pursuit",
           "testbed.controllers.speed_cap", "testbed.control.corridor", "testbed.logs.reader")


def ray_available() -> bool:
    """True when ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _controller(name: str, options_json: str) -> tuple[Any, dict[str, Any]]:
    import json

    from testbed.config import to_mapping
    from testbed.controllers import build

    key = (name, options_json)
    if key not in _CONTROLLERS:
        obj, spec = build(name, json.loads(options_json))
        _CONTROLLERS[key] = (obj, to_mapping(spec))
    return _CONTROLLERS[key]


def run_options(spec: Any, out_path: Path, worker: str, out_dir: Path) -> Any:
    """The :class:`~testbed.loop.config.RunOptions` of a run spec (a family's sample is written
    to ``out_dir/scenarios/``)."""
    from testbed.loop.config import RunOptions

    names = {f.name for f in dataclasses.fields(RunOptions)}
    extra: dict[str, Any] = {}
    if "log_points_every" in names:
        extra["log_points_every"] = spec.log_points_every
    elif "log_point_clouds" in names:
        extra["log_point_clouds"] = spec.log_points_every > 0
    if spec.nmpc_time_budget_ms is not None:
        extra["nmpc_time_budget_ms"] = spec.nmpc_time_budget_ms
    return RunOptions(
        scenario_path=spec.scenario_file(out_dir), out_path=out_path,
        risk_threshold_j=spec.threshold_j, seed=spec.seed, duration_s=spec.duration_s,
        controller=spec.controller_name, controller_options=spec.controller_options,
        shield=spec.shield, worker=worker, **extra)


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One run in this job: ``task`` has ``spec`` (a :class:`RunSpec` as JSON), ``out_dir``,
    ``worker``, ``margin``, ``penalty``. Returns the run's record (``spec``, ``result``,
    ``metrics``, ``job``); a run that raised is a record with outcome ``"error"``."""
    t0 = time.perf_counter()
    from testbed.evaluate.matrix import RunSpec
    from testbed.evaluate.metrics import run_metrics
    from testbed.loop.runner import ClosedLoop

    spec = RunSpec.from_json(task["spec"])
    log_path = Path(task["out_dir"]) / "logs" / f"{spec.run_id}.mcap"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    job = {"pid": os.getpid(), "worker": task["worker"], "host": os.uname().nodename}
    try:
        controller, cspec = _controller(spec.controller_name, spec.controller_options_json)
        result = ClosedLoop(run_options(spec, log_path, task["worker"], Path(task["out_dir"])),
                            on_note=_note,
                            controller=controller).run().to_json()
        result["controller"] = {**cspec, "object": result.get("controller", {}).get("name")}
        metrics = run_metrics(spec, result, margin=task["margin"], penalty=task["penalty"])
    except Exception as exc:  # the run's failure, recorded; the evaluation goes on
        message = f"{type(exc).__name__}: {exc}"
        result = {"outcome": "error", "error": message, "log_path": str(log_path),
                  "traceback": traceback.format_exc(limit=8)}
        metrics = {"outcome": "error", "success": False, "error": message}
    task_s = time.perf_counter() - t0
    loop_s = (result.get("wall_time_s", 0.0) or 0.0) - (result.get("setup_s", 0.0) or 0.0)
    job.update(task_s=task_s, loop_s=loop_s, overhead_s=task_s - loop_s,
               finished_at=time.time())
    return {"spec": spec.to_json(), "result": result, "metrics": metrics, "job": job}


def _note(text: str) -> None:
    import sys

    print(f"testbed: {text}", file=sys.stderr, flush=True)


def _init_job() -> None:
    # a job ignores Ctrl-C at the terminal: the parent decides (it cancels, then terminates)
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def execute(tasks: Iterable[dict[str, Any]], *, jobs: int = 1, executor: str = "local",
            address: str | None = None,
            on_start: Callable[[int], None] | None = None,
            on_result: Callable[[dict[str, Any]], None] | None = None) -> None:
    """Run every task (:func:`run_task`), calling ``on_result(record)`` in this process as each
    finishes (any order) and ``on_start(running)`` when the number of runs in flight changes.

    ``jobs == 1`` and ``executor == "local"``: the runs are made in this process (the job is
    this process). Otherwise ``jobs`` job processes (or Ray actors) run them.
    """
    items = list(tasks)
    check_executor_args(executor, jobs, address)
    if executor == "local":
        if jobs == 1 or len(items) <= 1:
            for task in items:
                if on_start is not None:
                    on_start(1)
                record = run_task(task)
                if on_result is not None:
                    on_result(record)
            return
        _local_pool(items, jobs, on_start, on_result)
        return
    if executor == "ray":
        _ray(items, jobs, address, on_start, on_result)
        return
    raise ExecutorError(f"unknown executor {executor!r} (local or ray)")


def _local_pool(items, jobs, on_start, on_result) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # forkserver: the jobs fork from a clean server process (no pybullet / embree / thread
    # state of this one), which imports the simulator stack once for all of them
    try:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))
    except ValueError:  # no forkserver on this platform
        ctx = multiprocessing.get_context("spawn")
    workers = min(jobs, len(items))
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_job)
    pending = {pool.submit(run_task, task) for task in items}
    try:
        while pending:
            if on_start is not None:
                on_start(min(workers, len(pending)))
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                record = fut.result()
                if on_result is not None:
                    on_result(record)
    except BaseException:
        for fut in pending:
            fut.cancel()
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()  # the pool's own job processes (an interrupted run is not kept)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


class _RayJob:
    """A Ray actor: one long-lived job (its controllers are kept between runs)."""

    def run(self, task: dict[str, Any]) -> dict[str, Any]:
        return run_task(task)


def _ray(items, jobs, address, on_start, on_result) -> None:
    with ray_cluster(jobs, address) as ray:
        actor_cls = ray.remote(num_cpus=1)(_RayJob)
        actors = [actor_cls.remote() for _ in range(min(jobs, len(items)) or 1)]
        queue = list(items)
        in_flight: dict[Any, Any] = {}
        for actor in actors:
            if queue:
                in_flight[actor.run.remote(queue.pop(0))] = actor
        while in_flight:
            if on_start is not None:
                on_start(len(in_flight))
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                actor = in_flight.pop(ref)
                if on_result is not None:
                    on_result(ray.get(ref))
                if queue:
                    in_flight[actor.run.remote(queue.pop(0))] = actor
