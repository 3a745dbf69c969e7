"""The smallest valid scenario file the scenario tests build on: a 10 m straight route on a
25 m x 10 m world, no objects, a stand-in robot file next to it."""

from __future__ import annotations

from pathlib import Path

MINIMAL = """
name = "t"
robot = "robot.toml"
[start]
x_m = 0.0
y_m = 0.0
[route]
reference_xy = [[0.0, 0.0], [10.0, 0.0]]
goal_xy = [9.0, 0.0]
[world]
x_min_m = -5.0
x_max_m = 20.0
y_min_m = -5.0
y_max_m = 5.0
"""


def write_scenario(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    """``text`` as ``tmp_path/name``, with the robot file it names beside it."""
    (tmp_path / "robot.toml").write_text("# robot\n")
    path = tmp_path / name
    path.write_text(text)
    return path
