"""Malformed scenario files: each case raises one ConfigError naming the file, field and value."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scenario_text import MINIMAL, write_scenario

from testbed.errors import ConfigError
from testbed.world import load_scenario

VALID = MINIMAL + """[[world.speed_bumps]]
x_m = 5.0
y_m = 0.0
height_m = 0.08
"""


def _error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    err = info.value
    msg = str(err)
    assert "\n" not in msg and str(path) in msg  # one line naming the file
    return err


def test_valid_minimal_file_loads(tmp_path: Path) -> None:
    sc = load_scenario(write_scenario(tmp_path, VALID))
    assert sc.name == "t" and sc.world.speed_bumps[0].height_m == 0.08
    assert sc.robot_path == (tmp_path / "robot.toml").resolve()


def test_unknown_top_level_key(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, "colour = 'red'\n" + VALID))
    assert err.field == "colour" and "unknown key" in str(err)


def test_unknown_nested_key(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID + "hieght_m = 0.1\n"))
    assert err.field == "world.speed_bumps[0].hieght_m" and "unknown key" in str(err)


def test_wrong_type(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace("height_m = 0.08", 'height_m = "tall"')))
    assert err.field == "world.speed_bumps[0].height_m" and err.value == "tall"
    assert "'tall'" in str(err) and "number" in str(err)


def test_negative_height(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace("height_m = 0.08", "height_m = -0.08")))
    assert err.field == "world.speed_bumps[0].height_m" and err.value == -0.08
    assert "-0.08" in str(err)


def test_nan_height(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace("height_m = 0.08", "height_m = nan")))
    assert err.field == "world.speed_bumps[0].height_m" and "finite" in str(err)
    assert "nan" in str(err)


def test_negative_cone_height(tmp_path: Path) -> None:
    text = VALID + "[[world.cones]]\nx_m = 1.0\ny_m = 1.0\nheight_m = -0.7\n"
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.cones[0].height_m" and err.value == -0.7


def test_obstacle_outside_world(tmp_path: Path) -> None:
    text = VALID + "[[world.cones]]\nx_m = 30.0\ny_m = 0.0\n"
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.cones[0]" and "outside the world" in str(err)
    assert "30" in str(err)


def test_bump_partly_outside_world(tmp_path: Path) -> None:
    text = VALID.replace("y_m = 0.0\nheight_m", "y_m = 4.0\nheight_m")
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.speed_bumps[0]" and "outside the world" in str(err)


def test_missing_robot_file(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace('"robot.toml"', '"nope/robot.toml"')))
    assert err.field == "robot" and "robot file not found" in str(err)
    assert "nope/robot.toml" in str(err)


def test_missing_mesh_file(tmp_path: Path) -> None:
    text = VALID + '[[world.custom_obstacles]]\nname = "statue"\nmesh_file = "statue.stl"\n'
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.custom_obstacles[0].mesh_file"
    assert "mesh file not found" in str(err) and "statue.stl" in str(err)


def test_non_watertight_mesh_file(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=[1, 1, 1])
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    open_box.export(tmp_path / "open.stl")
    text = VALID + '[[world.custom_obstacles]]\nname = "o"\nmesh_file = "open.stl"\n'
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.custom_obstacles[0].mesh_file" and "watertight" in str(err)


def test_custom_mesh_loads_and_is_placed(tmp_path: Path) -> None:
    trimesh.creation.box(extents=[1, 1, 2]).export(tmp_path / "box.stl")
    text = VALID + ('[[world.custom_obstacles]]\nname = "kiosk"\nmesh_file = "box.stl"\n'
                    "x_m = 3.0\ny_m = 2.0\nz_m = 1.0\n")
    sc = load_scenario(write_scenario(tmp_path, text))
    from testbed.world import build_static_objects, obstacle_at

    kiosk = next(o for o in build_static_objects(sc.world) if o.name == "kiosk")
    assert np.allclose(kiosk.mesh.bounds, [[2.5, 1.5, 0.0], [3.5, 2.5, 2.0]], atol=1e-9)
    assert not kiosk.traversable and kiosk.height_m == pytest.approx(2.0)
    assert obstacle_at(sc.world, [3.0, 4.0], [2.0, 2.0]).tolist() == ["kiosk", ""]


def test_custom_mesh_outside_world(tmp_path: Path) -> None:
    trimesh.creation.box(extents=[1, 1, 2]).export(tmp_path / "box.stl")
    text = VALID + ('[[world.custom_obstacles]]\nname = "kiosk"\nmesh_file = "box.stl"\n'
                    "x_m = 3.0\ny_m = 4.8\n")
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.custom_obstacles[0]" and "outside the world" in str(err)


def test_unparsable_toml(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID + "\n[world\n"))
    assert "not valid TOML" in str(err)


def test_missing_required_key(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace('robot = "robot.toml"\n', "")))
    assert err.field == "robot" and "missing" in str(err)


def test_start_outside_world(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID.replace("x_m = 0.0\ny_m = 0.0\n[route]",
                                                "x_m = -50.0\ny_m = 0.0\n[route]")))
    assert err.field == "start" and "-50" in str(err)


def test_bump_profile_must_be_convex(tmp_path: Path) -> None:
    text = VALID.replace("height_m = 0.08",
                         "height_m = 0.08\nedge_height_m = 0.01\nedge_run_m = 0.2")
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.speed_bumps[0].edge_run_m" and "steep" in str(err)


def test_duplicate_names(tmp_path: Path) -> None:
    text = VALID + '[[world.cones]]\nname = "a"\nx_m = 1.0\ny_m = 1.0\n' \
                   '[[world.poles]]\nname = "a"\nx_m = 2.0\ny_m = 1.0\n'
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "world.poles[0].name" and "duplicate" in str(err)


def test_forbidden_lane_without_road(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, VALID + "[[world.forbidden_areas]]\nlane = 1\n"))
    assert err.field == "world.forbidden_areas[0].lane"


def test_extends_error_in_base_names_the_base(tmp_path: Path) -> None:
    text = VALID.replace("height_m = 0.08", "height_m = -1.0")
    base = write_scenario(tmp_path, text, "base.toml")
    child = write_scenario(tmp_path, 'extends = "base.toml"\nname = "child"\n', "child.toml")
    with pytest.raises(ConfigError) as info:
        load_scenario(child)
    assert info.value.source == str(base.resolve())
    assert info.value.field == "world.speed_bumps[0].height_m"


def test_extends_error_in_child_names_the_child(tmp_path: Path) -> None:
    write_scenario(tmp_path, VALID, "base.toml")
    child = write_scenario(tmp_path, 'extends = "base.toml"\n[start]\nx_m = "zero"\n', "child.toml")
    err = _error(child)
    assert err.field == "start.x_m" and err.value == "zero"


def test_extends_missing_and_circular(tmp_path: Path) -> None:
    err = _error(write_scenario(tmp_path, 'extends = "gone.toml"\n', "a.toml"))
    assert err.field == "extends" and "gone.toml" in str(err)
    b = write_scenario(tmp_path, 'extends = "c.toml"\n', "b.toml")
    c = write_scenario(tmp_path, 'extends = "b.toml"\n', "c.toml")
    with pytest.raises(ConfigError) as info:
        load_scenario(c)
    assert info.value.field == "extends" and "circular" in str(info.value)
    assert info.value.source in (str(b), str(c), str(b.resolve()), str(c.resolve()))


def test_unknown_lidar_preset(tmp_path: Path) -> None:
    text = VALID.replace("[start]", '[run]\nlidar_pattern = "vlp61"\n[start]')
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "run.lidar_pattern" and "vlp61" in str(err)


def test_missing_lidar_pattern_file(tmp_path: Path) -> None:
    text = VALID.replace("[start]", '[run]\nlidar_pattern = "l.toml"\n[start]')
    err = _error(write_scenario(tmp_path, text))
    assert err.field == "run.lidar_pattern" and "not found" in str(err)


def test_lidar_pattern_file_relative_to_scenario(tmp_path: Path) -> None:
    (tmp_path / "l.toml").write_text("channels = 4\ncolumns = 10\n")
    sc = load_scenario(write_scenario(tmp_path, VALID.replace("[start]",
                                                      '[run]\nlidar_pattern = "l.toml"\n[start]')))
    assert sc.lidar_pattern_path == (tmp_path / "l.toml").resolve()
    (tmp_path / "l.toml").write_text("channels = -4\n")
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "s.toml")
    assert info.value.field == "channels" and info.value.source.endswith("l.toml")
