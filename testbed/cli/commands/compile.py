"""``testbed compile [SCENARIO ...]``: build the NMPC's native NLP functions once.

For each scenario's robot (default: the speed-bump scenario's), the corridor NMPC's NLP
functions are written as C and compiled with the system's C compiler into the cache
(:mod:`testbed.control.native`; about 10 s each). Later runs load them (``testbed run``'s
default ``--native cached``): the same plans, ~20 % faster solves. Exit code 1 when no library
could be built (no C compiler, or the build failed), with the reason. To rebuild, delete the
cache folder it prints.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from testbed.cli import note


def _run(args: argparse.Namespace) -> int:
    from testbed.control.corridor import prebuilt_native
    from testbed.control.native import cache_dir
    from testbed.robot import load_robot
    from testbed.world import load_scenario
    from testbed.world.scenario import WORLDS_DIR

    paths = [Path(p) for p in args.scenarios] or [WORLDS_DIR / "speed_bump.toml"]
    robots = {}
    for path in paths:
        robot_path = load_scenario(path).robot_path
        robots.setdefault(str(Path(robot_path).resolve()), robot_path)
    ok = True
    for robot_path in robots.values():
        robot = load_robot(robot_path)
        ctl = prebuilt_native(robot, on_build=note)
        ok &= ctl.native_library is not None
        built = ctl.native_library is not None and ctl.native_build_s > 0
        took = f" in {ctl.native_build_s:.0f} s" if built else ""
        print(f"{robot.name}: {ctl.native_note}{took}")
    print(f"cache: {cache_dir()}")
    return 0 if ok else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "compile", help="build the NMPC's native NLP functions once (C compiler, ~10 s)",
        description=__doc__,
    )
    parser.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help="scenario TOMLs whose robots to build for (default speed_bump)")
    parser.set_defaults(handler=_run, tuned_allocator=True)
