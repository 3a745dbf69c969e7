"""The command line answers at once: building the parser, ``--help``, ``--version`` and a refused
flag import none of the heavy packages, and only the commands that solve the NMPC re-execute
the process for the tuned allocator. Facts, not timings: ``testbed bench cli`` times them."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from testbed.cli import allocator

HEAVY = ("numpy", "pybullet", "casadi", "trimesh", "numba", "scipy", "matplotlib", "rich", "mcap")

_BUILD = (
    "import sys; from testbed.cli.main import build_parser; build_parser(); "
    f"print(sorted(m for m in sys.modules if m.split('.')[0] in {set(HEAVY)!r}))"
)

# main(argv) as the command does, then the heavy modules it imported, on the last line
_MAIN = (
    "import sys\n"
    "from testbed.cli.main import main\n"
    "try:\n"
    "    code = main(sys.argv[1:])\n"
    "except SystemExit as exc:\n"
    "    code = exc.code\n"
    f"heavy = sorted(m for m in sys.modules if m.split('.')[0] in {set(HEAVY)!r})\n"
    "print('exit', code, heavy)\n"
)


def _python(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120,
                          env=env, check=False)


def test_building_the_parser_imports_nothing_heavy() -> None:
    proc = _python("-c", _BUILD)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize(("argv", "code"), [
    (["--version"], 0), (["--help"], 0), (["run", "--help"], 0), (["bench", "--help"], 0),
    (["bench", "physics", "--help"], 0), (["bench", "cli", "--help"], 0),
    (["validate", "--help"], 0), (["urdf", "--help"], 0), (["worlds", "--help"], 0),
    (["run", "--bogus"], 2), (["bench", "nope"], 2),
    (["run", "--risk", "-1"], 2), (["run", "--log-points", "every-0"], 2),
])
def test_help_version_and_refused_flags_import_nothing_heavy(argv: list[str], code: int) -> None:
    proc = _python("-c", _MAIN, *argv)
    assert proc.stdout.strip().splitlines()[-1] == f"exit {code} []", proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_light_modules_mirror_the_heavy_ones() -> None:
    from testbed.cli.commands import run, worlds
    from testbed.compiled import NATIVE_MODES
    from testbed.world.scenario import WORLDS_DIR

    assert run.NATIVE_MODES == NATIVE_MODES
    assert worlds.WORLDS_DIR == WORLDS_DIR


def test_bench_lists_every_benchmark_without_importing_it() -> None:
    from testbed.cli.commands.bench import benchmarks

    rows = benchmarks()
    names = [name for name, _, _ in rows]
    assert "cli" in names and "nmpc" in names
    for _, help_text, module in rows:
        assert help_text and module.startswith("testbed.bench.")


def test_bench_cli_times_version_help_and_every_command_help() -> None:
    from testbed.bench.cli import TARGET_S, command_lines

    lines = command_lines()
    assert lines[:2] == [["--version"], ["--help"]]
    for expected in (["run", "--help"], ["bench", "--help"], ["bench", "nmpc", "--help"],
                     ["urdf", "--help"], ["check-robot", "--help"]):
        assert expected in lines
    assert TARGET_S == 0.3


_PROBE = (
    "import os, sys\n"
    "print('tunables:', os.environ.get('GLIBC_TUNABLES'), flush=True)\n"
    "sys.argv = ['testbed', *sys.argv[1:]]\n"
    "from testbed.cli.main import entry\n"
    "entry()\n"
)


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc only")
def test_only_the_nmpc_commands_reexecute_for_the_allocator_and_only_after_parsing() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "TESTBED_ALLOCATOR")}
    tuned = f"tunables: glibc.malloc.tcache_count={allocator.TCACHE_COUNT}"
    # --version, --help, a usage error, a light command: one process, its own allocator
    for argv in (["--version"], ["run", "--help"], ["run", "--bogus"], ["worlds", "/nope"]):
        proc = _python("-c", _PROBE, *argv, env=env)
        assert proc.stdout.splitlines()[0] == "tunables: None", argv
        assert tuned not in proc.stdout, argv
    # a command that solves the NMPC: parsed, then re-executed once under the tuned allocator
    proc = _python("-c", _PROBE, "compile", "worlds/nope.toml", env=env)
    assert proc.stdout.splitlines() == ["tunables: None", tuned]
    assert proc.returncode == 2 and "nope.toml" in proc.stderr
    # opted out: one process
    proc = _python("-c", _PROBE, "compile", "worlds/nope.toml",
                   env={**env, "TESTBED_ALLOCATOR": "default"})
    assert proc.stdout.splitlines() == ["tunables: None"]
