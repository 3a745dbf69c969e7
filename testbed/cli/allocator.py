"""glibc's allocator tuned for the NMPC's solver: the ``testbed`` command keeps more freed blocks
per thread.

IPOPT allocates and frees thousands of small blocks in every solve (its vectors' result caches,
smart pointers, MUMPS's bookkeeping). glibc keeps at most 7 freed blocks of each size in a
thread's cache (its *tcache*); the rest go back to its bins, where a free merges the block with
its free neighbours (``unlink_chunk`` alone was a tenth of a warm solve's time under ``perf``).
With ``TCACHE_COUNT`` blocks a size the 150 warm problems of the 3 J replay, solved back to back,
took 1.36-1.40 ms a solve instead of 1.56-1.65 ms (three runs of each, in turns; 64 blocks gave
about half of that, 1000 no more). The allocator does not touch the numbers: the plans, and a
closed-loop run's log, are the same.

glibc reads the setting (``GLIBC_TUNABLES``) only when a process starts, so the command
re-executes itself once with it (:func:`reexec_tuned`), once its arguments are parsed and before
it imports anything heavy, and only for the commands that solve the NMPC (``run``, ``bench``,
``validate``, ``compile``: their parsers set ``tuned_allocator=True``; see
:func:`testbed.cli.main.main`): ``--help``, ``--version``, a usage error and the light commands
(``worlds``, ``inspect``, ``controllers``, ...) answer from the first process. It does not
re-execute when ``GLIBC_TUNABLES`` is already set (the user's own choice, and how the
re-executed process knows it is one), when ``TESTBED_ALLOCATOR=default``, or off glibc. Child
processes (the loop's worker, the validation's jobs) inherit it. Code that imports ``testbed``
as a library (the tests) runs with the allocator it was started with.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping

TCACHE_COUNT = 256  # freed blocks kept per size and thread (glibc's default: 7)
_OPT_OUT = "TESTBED_ALLOCATOR"


def tuned_environment(environ: Mapping[str, str], libc: str) -> dict[str, str] | None:
    """``environ`` with the tuned ``GLIBC_TUNABLES``, or None when the process should keep its
    allocator (already set, opted out with ``TESTBED_ALLOCATOR=default``, or ``libc`` is not
    ``"glibc"``)."""
    if libc != "glibc" or "GLIBC_TUNABLES" in environ:
        return None
    if environ.get(_OPT_OUT, "").strip().lower() == "default":
        return None
    return {**environ, "GLIBC_TUNABLES": f"glibc.malloc.tcache_count={TCACHE_COUNT}"}


def reexec_tuned() -> None:
    """Replace this process by the same command under :func:`tuned_environment`, if that
    applies; returns only when it does not (or when the re-execution itself fails)."""
    if not sys.platform.startswith("linux"):
        return
    env = tuned_environment(os.environ, platform.libc_ver()[0])
    if env is None:
        return
    # the interpreter by its full path (a bare "python3" would be looked up on PATH, and a
    # virtual environment found from its location), then its own arguments as given
    argv = [sys.executable, *sys.orig_argv[1:]]
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, argv, env)
    except OSError:  # cannot re-execute (unusual sandboxes): run as we are
        return
