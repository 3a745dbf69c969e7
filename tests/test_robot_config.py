"""Robot parameters live in one TOML; the committed URDF, the config and the models agree."""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from testbed.errors import ConfigError
from testbed.robot import DEFAULT_ROBOT_PATH, GRAVITY_MPS2, RobotConfig, load_robot
from testbed.robot.urdf import WHEEL_NAMES, car_urdf, chassis_com_xyz

ROBOT = load_robot()


def _urdf() -> ET.Element:
    assert ROBOT.urdf_path is not None
    return ET.parse(ROBOT.urdf_path).getroot()


def test_paper_parameters() -> None:
    assert ROBOT.wheel_radius_m == 0.25
    assert ROBOT.mass_kg == 50.0
    assert ROBOT.tyre_stiffness_n_per_m == 150_000.0
    assert ROBOT.max_speed_mps == 1.5
    assert ROBOT.max_steer_rad == pytest.approx(math.radians(11.0), abs=1e-15)
    assert ROBOT.omega_rad_per_s == pytest.approx(math.sqrt(150_000 / 50), rel=1e-12)
    assert 0.8 <= ROBOT.wheelbase_m <= 1.0 and 0.5 <= ROBOT.track_m <= 0.7
    assert 0.9 <= ROBOT.lidar_height_m <= 1.1
    assert ROBOT.source_path == DEFAULT_ROBOT_PATH


def test_committed_urdf_is_the_regenerated_one() -> None:
    assert ROBOT.urdf_path is not None
    assert ROBOT.urdf_path.read_text(encoding="utf-8") == car_urdf(ROBOT), (
        "robots/ackermann_car.urdf is stale: run testbed urdf"
    )


def test_urdf_total_mass_radius_stiffness_match_config() -> None:
    root = _urdf()
    masses = {
        link.get("name"): float(link.find("inertial/mass").get("value"))
        for link in root.iter("link") if link.find("inertial") is not None
    }
    assert sum(masses.values()) == pytest.approx(ROBOT.mass_kg, abs=1e-12)
    for name in WHEEL_NAMES:
        link = root.find(f"link[@name='{name}']")
        assert float(link.find("collision/geometry/sphere").get("radius")) == ROBOT.wheel_radius_m
        assert float(link.find("visual/geometry/cylinder").get("radius")) == ROBOT.wheel_radius_m
        assert masses[name] == ROBOT.wheel_mass_kg
        stiff = float(link.find("contact/stiffness").get("value"))
        assert stiff == ROBOT.contact_stiffness_per_point_n_per_m
        assert float(link.find("contact/damping").get("value")) == ROBOT.contact_damping_n_s_per_m


def test_urdf_wheelbase_track_lidar_match_config() -> None:
    root = _urdf()

    def origin(joint: str) -> np.ndarray:
        el = root.find(f"joint[@name='{joint}']/origin")
        return np.array([float(v) for v in el.get("xyz").split()])

    fl, fr = origin("front_left_steer"), origin("front_right_steer")
    rl, rr = origin("rear_left_spin"), origin("rear_right_spin")
    assert fl[0] - rl[0] == pytest.approx(ROBOT.wheelbase_m, abs=1e-12)
    assert fr[0] - rr[0] == pytest.approx(ROBOT.wheelbase_m, abs=1e-12)
    assert fl[1] - fr[1] == pytest.approx(ROBOT.track_m, abs=1e-12)
    assert rl[1] - rr[1] == pytest.approx(ROBOT.track_m, abs=1e-12)
    # Base frame at wheel-centre height, lidar lidar_height_m above the ground.
    assert origin("lidar_mount")[2] + ROBOT.wheel_radius_m == pytest.approx(ROBOT.lidar_height_m)


def test_centre_of_mass_is_midway_between_axles() -> None:
    root = _urdf()
    total = np.zeros(3)
    mass = 0.0
    # Link positions in the base frame (no rotations in this URDF, joints at zero).
    joint_xyz = {}
    for j in root.iter("joint"):
        joint_xyz[j.find("child").get("link")] = (
            j.find("parent").get("link"),
            np.array([float(v) for v in j.find("origin").get("xyz").split()]),
        )

    def link_origin(name: str) -> np.ndarray:
        if name not in joint_xyz:
            return np.zeros(3)
        parent, xyz = joint_xyz[name]
        return link_origin(parent) + xyz

    for link in root.iter("link"):
        inertial = link.find("inertial")
        m = float(inertial.find("mass").get("value"))
        xyz = np.array([float(v) for v in inertial.find("origin").get("xyz").split()])
        total += m * (link_origin(link.get("name")) + xyz)
        mass += m
    com = total / mass
    assert com[0] == pytest.approx(ROBOT.wheelbase_m / 2, abs=1e-12)
    assert com[1] == pytest.approx(0.0, abs=1e-12)
    assert chassis_com_xyz(ROBOT)[0] == pytest.approx(
        (ROBOT.mass_kg * ROBOT.wheelbase_m / 2 - 2 * (ROBOT.wheel_mass_kg + ROBOT.knuckle_mass_kg)
         * ROBOT.wheelbase_m - ROBOT.lidar_mass_kg * ROBOT.lidar_x_m) / ROBOT.chassis_mass_kg
    )


def test_loaded_body_matches_config() -> None:
    """What PyBullet actually loads: link masses, contact stiffness/damping, friction."""
    from testbed.sim import Simulation

    with Simulation(None, ROBOT) as sim:
        c, body = sim.client, sim.car.body_id
        links = range(-1, c.getNumJoints(body))
        assert sum(c.getDynamicsInfo(body, i)[0] for i in links) == pytest.approx(ROBOT.mass_kg)
        for link in sim.car.wheel_links:
            info = c.getDynamicsInfo(body, link)
            assert info[0] == ROBOT.wheel_mass_kg
            assert info[1] == ROBOT.tyre_friction
            assert info[9] == ROBOT.contact_stiffness_per_point_n_per_m  # contact stiffness
            assert info[8] == ROBOT.contact_damping_n_s_per_m  # contact damping
            shape = c.getCollisionShapeData(body, link)[0]
            assert shape[2] == c.GEOM_SPHERE and shape[3][0] == ROBOT.wheel_radius_m


def test_models_use_the_same_numbers() -> None:
    """The paper's energy in the impact detector equals the risk model's for this robot."""
    from testbed.risk import wheel_energy_j
    from testbed.sim.impacts import paper_energy_j

    for v, h in [(1.0, 0.10), (0.5, 0.07), (1.5, 0.05), (1.0, 0.3), (0.7, 0.0)]:
        ours = paper_energy_j(v, h, ROBOT)
        theirs = float(wheel_energy_j(v, h, stiffness_n_per_m=ROBOT.tyre_stiffness_n_per_m,
                                      mass_kg=ROBOT.mass_kg, wheel_radius_m=ROBOT.wheel_radius_m))
        assert ours == pytest.approx(theirs, rel=1e-12, abs=1e-12)
    assert ROBOT.static_wheel_load_n == pytest.approx(ROBOT.mass_kg * GRAVITY_MPS2 / 4)


def test_copy_in_code_has_no_file() -> None:
    copy = dataclasses.replace(ROBOT, mass_kg=60.0)
    assert copy.source_path is None and copy.urdf_path is None
    assert copy.chassis_mass_kg == pytest.approx(ROBOT.chassis_mass_kg + 10.0)


@pytest.mark.parametrize(
    ("text", "field", "fragment"),
    [
        ("bogus = 1\n", "bogus", "unknown key"),
        ("mass_kg = -5.0\n", "mass_kg", "must be > 0"),
        ("mass_kg = 5.0\n", "mass_kg", "must exceed"),
        ("wheel_radius_m = nan\n", "wheel_radius_m", "must be finite"),
        ("track_m = 'wide'\n", "track_m", "must be a number"),
        ("lidar_height_m = 0.2\n", "lidar_height_m", "above the chassis"),
    ],
)
def test_bad_robot_file_names_file_field_value(tmp_path, text, field, fragment) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    msg = str(info.value)
    assert str(path) in msg and field in msg and fragment in msg


def test_config_built_in_code_is_validated() -> None:
    with pytest.raises(ConfigError, match="wheelbase_m"):
        RobotConfig(wheelbase_m=0.0)
