"""``testbed urdf [ROBOT_TOML] [--out FILE]``: generate a robot's URDF from its TOML.

The car's URDF is generated from the robot TOML (:func:`testbed.robot.urdf.car_urdf`) and kept
next to it (the TOML's ``urdf_file``, e.g. ``robots/ackermann_car.urdf``), where the simulator
loads it and checks it against the TOML: after editing the TOML, run this to regenerate it.
``--out FILE`` writes it elsewhere instead (``-``: to stdout).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from testbed.errors import ConfigError
    from testbed.robot.config import load_robot
    from testbed.robot.urdf import car_urdf, write_car_urdf

    robot = load_robot(args.robot) if args.robot else load_robot()
    if args.out == "-":
        sys.stdout.write(car_urdf(robot))
        return 0
    if args.out is None:
        path = write_car_urdf(robot)
    else:
        path = Path(args.out)
        try:
            path.write_text(car_urdf(robot), encoding="utf-8")
        except OSError as exc:
            raise ConfigError(str(path), "", f"cannot write: {exc.strerror or exc}") from None
    print(f"wrote {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "urdf", help="generate a robot's URDF from its TOML (after editing the TOML)",
        description="Generate the car's URDF from a robot TOML and write it next to the TOML (its "
        "urdf_file, e.g. robots/ackermann_car.urdf), where the simulator loads it and checks it "
        "against the TOML: run this after editing the TOML.",
    )
    p.add_argument("robot", nargs="?", default=None, metavar="ROBOT_TOML",
                   help="robot TOML (default robots/ackermann_car.toml)")
    p.add_argument("--out", metavar="FILE",
                   help="where to write it (default: the TOML's urdf_file, next to it; - for "
                        "stdout)")
    p.set_defaults(handler=_run)
