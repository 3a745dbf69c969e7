"""What the commands that run many simulations share (``testbed validate``, ``testbed
evaluate``): their executor arguments and a connection to a Ray cluster (Ray is optional:
``pip install -e '.[ray]'``)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from testbed.errors import TestbedError


class ExecutorError(TestbedError):
    """An executor cannot run: unknown, Ray not installed or not reachable, bad job count."""


def check_executor_args(executor: str, jobs: int, address: str | None) -> None:
    """Refuse ``--jobs`` < 1 and ``--address`` without ``--executor ray``.

    Raises:
        ExecutorError: naming the flag.
    """
    if jobs < 1:
        raise ExecutorError(f"--jobs must be >= 1, got {jobs}")
    if executor == "local" and address is not None:
        raise ExecutorError("--address needs --executor ray")


@contextlib.contextmanager
def ray_cluster(jobs: int, address: str | None) -> Iterator[Any]:
    """The ``ray`` module, initialised: a local cluster of ``jobs`` CPUs (``address`` None) or
    the cluster at ``address``; shut down after the block when this call started it.

    Raises:
        ExecutorError: Ray is not installed, or the cluster cannot be started or joined.
    """
    try:
        import ray
    except ImportError:
        raise ExecutorError(
            "--executor ray needs Ray: pip install -e '.[ray]' (or 'ray>=2.9,<3')") from None
    started = False
    if not ray.is_initialized():
        try:
            if address is None:
                ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
        except Exception as exc:  # ConnectionError, RuntimeError, ... depending on the version
            raise ExecutorError(f"cannot start or join Ray ({address or 'local'}): {exc}"
                                ) from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
