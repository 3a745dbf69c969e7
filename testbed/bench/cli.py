"""``testbed bench cli``: how fast the command line answers (target <= 0.3 s wall each).

Times, as whole processes, ``testbed --version``, ``testbed --help``, every command's ``--help``
and every benchmark's ``--help`` (``testbed bench nmpc --help``, ...): ``--warmup`` runs not
counted, then ``--runs`` counted runs of each, the commands in turn (so a drift of the machine's
speed spreads over all of them). Reported per command: the median (p50) and the maximum wall
time in seconds, its exit code, and whether its median is within the target; then the commands
over the target. The machine is shared and noisy: read the medians.

The ``testbed`` next to the interpreter (the virtual environment's console script) is run, else
the one on PATH, else ``python -m testbed.cli.main``. This benchmark itself runs under the
process's own allocator (it solves nothing: no re-execution, see :mod:`testbed.cli.allocator`).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

NAME = "cli"
HELP = "wall time of `testbed --version`, `--help` and every command's --help (target 0.3 s)"
TARGET_S = 0.3
TUNED_ALLOCATOR = False  # read by testbed.cli.commands.bench: no re-execution for this one


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=5, help="counted runs of each command (5)")
    parser.add_argument("--warmup", type=int, default=1, help="uncounted runs first (1)")


def testbed_command() -> list[str]:
    """How to start the ``testbed`` command from this interpreter."""
    beside = Path(sys.executable).parent / "testbed"
    if beside.is_file():
        return [str(beside)]
    found = shutil.which("testbed")
    return [found] if found else [sys.executable, "-m", "testbed.cli.main"]


def command_lines() -> list[list[str]]:
    """The argument lists timed: --version, --help, each command's and each benchmark's --help."""
    from testbed.cli.commands.bench import benchmarks
    from testbed.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    lines = [["--version"], ["--help"]]
    for name in sorted(sub.choices):
        lines.append([name, "--help"])
        if name == "bench":
            lines.extend(["bench", bench, "--help"] for bench, _, _ in benchmarks())
    return lines


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.runs < 1 or args.warmup < 0:
        from testbed.errors import ConfigError

        raise ConfigError("command line", "--runs/--warmup", "must be >= 1 / >= 0",
                          (args.runs, args.warmup))
    exe = testbed_command()
    lines = command_lines()
    walls: dict[str, list[float]] = {" ".join(["testbed", *a]): [] for a in lines}
    codes: dict[str, int] = {}
    for i in range(args.warmup + args.runs):
        for argv, key in zip(lines, walls, strict=True):
            t0 = time.perf_counter()
            proc = subprocess.run([*exe, *argv], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, check=False)
            wall = time.perf_counter() - t0
            codes[key] = max(codes.get(key, 0), proc.returncode)
            if i >= args.warmup:
                walls[key].append(wall)
    commands = {
        key: {"p50_s": round(statistics.median(w), 4), "max_s": round(max(w), 4),
              "exit_code": codes[key], "within_target": statistics.median(w) <= TARGET_S}
        for key, w in walls.items()
    }
    over = [k for k, v in commands.items() if not v["within_target"] or v["exit_code"] != 0]
    slowest = max(commands, key=lambda k: commands[k]["p50_s"])
    return {
        "executable": " ".join(exe),
        "runs": args.runs,
        "warmup": args.warmup,
        "target_s": TARGET_S,
        "commands": commands,
        "slowest": slowest,
        "slowest_p50_s": commands[slowest]["p50_s"],
        "over_target": over,
    }
