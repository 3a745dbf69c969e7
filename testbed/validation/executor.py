"""Run independent tasks (validation cases, closed-loop runs) serially, in local processes or on
a Ray cluster, calling back in the caller's process as each one finishes.

Each task runs in its own process with its own :class:`~testbed.sim.Simulation` and its own
seeded generator, so results do not depend on the executor, the number of jobs or the order.

Ray is an optional extra (``pip install -e '.[ray]'``); :func:`execute` raises
:class:`ExecutorError` when ``executor="ray"`` and it is not importable. ``address=None``
starts a private local Ray instance with ``jobs`` CPUs (and shuts it down afterwards);
``address="auto"`` or ``"ray://host:10001"`` joins a running cluster, whose workers must have
``testbed`` installed (same version).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Literal, TypeVar

from testbed.parallel import ExecutorError, check_executor_args, ray_cluster

T = TypeVar("T")
R = TypeVar("R")

ExecutorName = Literal["local", "ray"]


def ray_available() -> bool:
    """True when ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def execute(fn: Callable[[T], R], tasks: Iterable[T], *, jobs: int = 1,
            executor: ExecutorName = "local", address: str | None = None,
            on_result: Callable[[T, R], None] | None = None) -> list[R]:
    """Apply ``fn`` (a picklable module-level function) to every task.

    Args:
        fn, tasks: the work; ``fn(task)`` must be deterministic.
        jobs: local: parallel processes (1 = in this process); ray: CPUs of a private local
            instance (ignored when joining a cluster).
        executor: ``"local"`` or ``"ray"``.
        address: Ray cluster address to join (ray only).
        on_result: called in this process as each task finishes (any order).

    Returns:
        The results in task order.

    Raises:
        ExecutorError: unknown executor, Ray not installed or not reachable.
        Whatever ``fn`` raises (the remaining tasks are cancelled).
    """
    items = list(tasks)
    check_executor_args(executor, jobs, address)
    if executor == "local":
        return _local(fn, items, jobs, on_result)
    if executor == "ray":
        return _ray(fn, items, jobs, address, on_result)
    raise ExecutorError(f"unknown executor {executor!r} (local or ray)")


def _local(fn, items, jobs, on_result):
    results: list[Any] = [None] * len(items)
    if jobs == 1 or len(items) <= 1:
        for i, task in enumerate(items):
            results[i] = fn(task)
            if on_result is not None:
                on_result(task, results[i])
        return results
    # spawn: no pybullet/embree state is inherited from this process.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(items)), mp_context=ctx) as pool:
        pending = {pool.submit(fn, task): i for i, task in enumerate(items)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    results[i] = fut.result()
                    if on_result is not None:
                        on_result(items[i], results[i])
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    return results


def _ray(fn, items, jobs, address, on_result):
    with ray_cluster(jobs, address) as ray:
        remote = ray.remote(num_cpus=1)(fn)
        refs = {remote.remote(task): i for i, task in enumerate(items)}
        results: list[Any] = [None] * len(items)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = refs[ref]
                results[i] = ray.get(ref)
                if on_result is not None:
                    on_result(items[i], results[i])
        return results
