"""The ``testbed`` command's allocator setting (testbed.cli.allocator): when it applies, and that
the command really runs under it (it re-executes itself once)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from testbed.cli import allocator


def test_the_tuned_environment_adds_the_tcache_setting_only_when_it_is_ours_to_set() -> None:
    base = {"PATH": "/bin", "HOME": "/root"}
    tuned = allocator.tuned_environment(base, "glibc")
    setting = f"glibc.malloc.tcache_count={allocator.TCACHE_COUNT}"
    assert tuned == {**base, "GLIBC_TUNABLES": setting}
    assert base == {"PATH": "/bin", "HOME": "/root"}  # the given mapping is left alone
    # the user's own tunables win (and mark the re-executed process), so do an opt-out and musl
    assert allocator.tuned_environment({**base, "GLIBC_TUNABLES": ""}, "glibc") is None
    assert allocator.tuned_environment({**base, "TESTBED_ALLOCATOR": " Default "}, "glibc") is None
    assert allocator.tuned_environment({**base, "TESTBED_ALLOCATOR": "tuned"}, "glibc") is not None
    assert allocator.tuned_environment(base, "") is None


_PROBE = (
    "import os, sys\n"
    "print('tunables:', os.environ.get('GLIBC_TUNABLES'), flush=True)\n"
    "sys.argv = ['testbed', 'compile', 'worlds/nope.toml']\n"
    "from testbed.cli.main import entry\n"
    "entry()\n"
)


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc only")
def test_the_command_reexecutes_itself_once_under_the_tuned_allocator() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "TESTBED_ALLOCATOR")}
    # a command that runs the NMPC (compile; its missing scenario then ends it with one error
    # line on stderr): the first process prints no setting and replaces itself once parsing
    # succeeded; the second runs the command
    out = _probe(env)
    tuned = f"tunables: glibc.malloc.tcache_count={allocator.TCACHE_COUNT}"
    assert out == ["tunables: None", tuned]
    # opted out: one process, its own allocator
    out = _probe({**env, "TESTBED_ALLOCATOR": "default"})
    assert out == ["tunables: None"]


def _probe(env: dict) -> list[str]:
    return subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                          text=True, check=False, timeout=120).stdout.splitlines()
