"""URDF generation from :class:`~testbed.robot.config.RobotConfig` (no simulator needed).

``robots/ackermann_car.urdf`` is produced by :func:`car_urdf` and committed; regenerate it with
``testbed urdf [ROBOT_TOML]`` (or ``python -m testbed.robot.urdf``, the same) after editing the
TOML (a test fails while the committed file differs from the regenerated one).

Model (x forward, y left, z up; the base frame is the rear-axle centre at wheel-centre height):

- ``base_link``: the chassis, a box from ``chassis_clearance_m`` above the ground, with its
  centre of mass placed so that the car's total centre of mass is midway between the axles
  (equal static load on the four tyres).
- ``rear_left_wheel`` / ``rear_right_wheel``: continuous joints about +y (positive spin = forward
  motion), driven. ``front_*_knuckle``: revolute steering joints about +z at the front axle;
  ``front_*_wheel``: continuous joints about +y under the knuckles, free rolling.
- Tyre contact: every wheel's *collision* shape is a sphere of radius R with a soft contact
  ``<contact><stiffness/><damping/></contact>``. A sphere touches flat ground, a step edge or a
  ramp at exactly one point whose normal passes through the wheel centre, so the per-point
  stiffness is the radial stiffness and the contact normal is the paper's angle of attack. A
  cylinder gives 1-2 points on flat ground and 1-4 on a step edge, changing from step to step
  (measured: tests/test_physics_tyre.py::test_why_a_sphere_not_a_cylinder), i.e. a radial
  stiffness that jumps between k and 4k, and its angled-impact compression is ~0.65 l_m against
  the sphere's ~0.91. The visual is a cylinder of the tyre width.
- ``lidar_link``: fixed to the chassis at ``lidar_height_m`` above the (undeformed) ground.
"""

from __future__ import annotations

import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from testbed.robot.config import RobotConfig

WHEEL_NAMES = ("front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel")
KNUCKLE_NAMES = ("front_left_knuckle", "front_right_knuckle")
STEER_JOINT_NAMES = ("front_left_steer", "front_right_steer")
WHEEL_JOINT_NAMES = ("front_left_spin", "front_right_spin", "rear_left_spin", "rear_right_spin")
LIDAR_LINK = "lidar_link"
BASE_LINK = "base_link"
#: Steering joint travel (rad); beyond the inner wheel's angle at max_steer_rad for any sane car.
STEER_JOINT_LIMIT_RAD = 0.6


def _f(v: float) -> str:
    # Fixed, round-trippable formatting so that regeneration is byte-identical.
    return repr(float(v)) if v != 0 else "0"


def _vec(*vs: float) -> str:
    return " ".join(_f(v) for v in vs)


def _origin(parent: ET.Element, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_vec(*xyz), rpy=_vec(*rpy))


def _inertial(link: ET.Element, mass: float, ixx: float, iyy: float, izz: float, xyz=(0, 0, 0)):
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, xyz)
    ET.SubElement(inertial, "mass", value=_f(mass))
    ET.SubElement(
        inertial, "inertia", ixx=_f(ixx), ixy="0", ixz="0", iyy=_f(iyy), iyz="0", izz=_f(izz)
    )


def _box_inertia(m: float, lx: float, ly: float, lz: float) -> tuple[float, float, float]:
    return (m * (ly**2 + lz**2) / 12, m * (lx**2 + lz**2) / 12, m * (lx**2 + ly**2) / 12)


def wheel_link(robot: RobotConfig, name: str, collision: str = "sphere") -> ET.Element:
    """The wheel link: disc inertia about +y, soft tyre contact, collision ``"sphere"`` (the
    car's) or ``"cylinder"`` (only for the rig comparison in the tests; load it with
    ``URDF_USE_IMPLICIT_CYLINDER``)."""
    link = ET.Element("link", name=name)
    m, r, w = robot.wheel_mass_kg, robot.wheel_radius_m, robot.wheel_width_m
    i_axle = 0.5 * m * r * r
    i_diam = m * (3 * r * r + w * w) / 12
    _inertial(link, m, i_diam, i_axle, i_diam)
    visual = ET.SubElement(link, "visual")
    _origin(visual, rpy=(math.pi / 2, 0.0, 0.0))
    geom = ET.SubElement(visual, "geometry")
    ET.SubElement(geom, "cylinder", radius=_f(r), length=_f(w))
    mat = ET.SubElement(visual, "material", name="tyre")
    ET.SubElement(mat, "color", rgba="0.1 0.1 0.1 1")
    col = ET.SubElement(link, "collision")
    if collision == "sphere":
        _origin(col)
        ET.SubElement(ET.SubElement(col, "geometry"), "sphere", radius=_f(r))
    elif collision == "cylinder":
        _origin(col, rpy=(math.pi / 2, 0.0, 0.0))
        ET.SubElement(ET.SubElement(col, "geometry"), "cylinder", radius=_f(r), length=_f(w))
    else:
        raise ValueError(f"unknown wheel collision {collision!r}")
    contact = ET.SubElement(link, "contact")
    ET.SubElement(contact, "lateral_friction", value=_f(robot.tyre_friction))
    ET.SubElement(contact, "rolling_friction", value="0")
    ET.SubElement(contact, "spinning_friction", value="0")
    ET.SubElement(contact, "stiffness", value=_f(robot.contact_stiffness_per_point_n_per_m))
    ET.SubElement(contact, "damping", value=_f(robot.contact_damping_n_s_per_m))
    return link


def _joint(root, name, kind, parent, child, xyz=(0, 0, 0), axis=None, limit=None):
    joint = ET.SubElement(root, "joint", name=name, type=kind)
    _origin(joint, xyz)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_vec(*axis))
    if limit is not None:
        ET.SubElement(joint, "limit", **{k: _f(v) for k, v in limit.items()})
    ET.SubElement(joint, "dynamics", damping="0", friction="0")
    return joint


def chassis_com_xyz(robot: RobotConfig) -> tuple[float, float, float]:
    """Chassis centre of mass in the base frame, chosen so the car's CoM is at x = L/2."""
    L = robot.wheelbase_m
    others = (
        2 * robot.wheel_mass_kg * L  # front wheels
        + 2 * robot.knuckle_mass_kg * L
        + robot.lidar_mass_kg * robot.lidar_x_m
    )  # rear wheels sit at x = 0
    x = (robot.mass_kg * L / 2 - others) / robot.chassis_mass_kg
    z = robot.chassis_clearance_m + robot.chassis_height_m / 2 - robot.wheel_radius_m
    return (x, 0.0, z)


def car_urdf(robot: RobotConfig) -> str:
    """URDF text of the car described by ``robot`` (deterministic: same config, same bytes)."""
    root = ET.Element("robot", name=robot.name)
    L, T, R = robot.wheelbase_m, robot.track_m, robot.wheel_radius_m
    # Chassis.
    base = ET.SubElement(root, "link", name=BASE_LINK)
    size = (robot.chassis_length_m, robot.chassis_width_m, robot.chassis_height_m)
    box_centre = (L / 2, 0.0, robot.chassis_clearance_m + robot.chassis_height_m / 2 - R)
    _inertial(base, robot.chassis_mass_kg, *_box_inertia(robot.chassis_mass_kg, *size),
              xyz=chassis_com_xyz(robot))
    for tag in ("visual", "collision"):
        el = ET.SubElement(base, tag)
        _origin(el, box_centre)
        ET.SubElement(ET.SubElement(el, "geometry"), "box", size=_vec(*size))
        if tag == "visual":
            mat = ET.SubElement(el, "material", name="body")
            ET.SubElement(mat, "color", rgba="0.2 0.4 0.8 1")
    # Rear wheels (driven).
    for side, y in (("left", T / 2), ("right", -T / 2)):
        root.append(wheel_link(robot, f"rear_{side}_wheel"))
        _joint(root, f"rear_{side}_spin", "continuous", BASE_LINK, f"rear_{side}_wheel",
               (0.0, y, 0.0), axis=(0, 1, 0))
    # Front knuckles (steering) and wheels (free rolling).
    km = robot.knuckle_mass_kg
    for side, y in (("left", T / 2), ("right", -T / 2)):
        knuckle = ET.SubElement(root, "link", name=f"front_{side}_knuckle")
        # A small solid cylinder (r = 5 cm, h = 10 cm) about z: enough inertia for the solver.
        _inertial(knuckle, km, km * (3 * 0.05**2 + 0.1**2) / 12, km * (3 * 0.05**2 + 0.1**2) / 12,
                  km * 0.05**2 / 2)
        _joint(root, f"front_{side}_steer", "revolute", BASE_LINK, f"front_{side}_knuckle",
               (L, y, 0.0), axis=(0, 0, 1),
               limit={"lower": -STEER_JOINT_LIMIT_RAD, "upper": STEER_JOINT_LIMIT_RAD,
                      "effort": robot.max_steer_torque_nm,
                      "velocity": robot.max_steer_rate_rad_per_s})
        root.append(wheel_link(robot, f"front_{side}_wheel"))
        _joint(root, f"front_{side}_spin", "continuous", f"front_{side}_knuckle",
               f"front_{side}_wheel", axis=(0, 1, 0))
    # Lidar mount (visual mast, no collision so that its own rays cannot hit it).
    lidar = ET.SubElement(root, "link", name=LIDAR_LINK)
    lm = robot.lidar_mass_kg
    _inertial(lidar, lm, lm * (3 * 0.05**2 + 0.07**2) / 12, lm * (3 * 0.05**2 + 0.07**2) / 12,
              lm * 0.05**2 / 2)
    visual = ET.SubElement(lidar, "visual")
    _origin(visual)
    ET.SubElement(ET.SubElement(visual, "geometry"), "cylinder", radius="0.05", length="0.07")
    _joint(root, "lidar_mount", "fixed", BASE_LINK, LIDAR_LINK,
           (robot.lidar_x_m, 0.0, robot.lidar_height_m - R))
    return _to_text(root)


def rig_urdf(robot: RobotConfig, payload_kg: float, *, planar: bool,
             wheel_collision: str = "sphere") -> str:
    """A test rig: one car wheel under a carriage of total moving mass ``payload_kg``.

    The carriage slides on a vertical prismatic joint (``planar=False``, the drop rig) or on an
    x then z prismatic pair (``planar=True``, the angled-impact rig: translation in the x-z plane,
    no rotation). The wheel spins freely about +y. Moving mass = carriage + wheel = payload.
    """
    if payload_kg <= robot.wheel_mass_kg:
        raise ValueError("payload must exceed the wheel mass")
    root = ET.Element("robot", name="wheel_rig")
    _inertial(ET.SubElement(root, "link", name="rig_base"), 0.0, 0.0, 0.0, 0.0)  # fixed
    parent = "rig_base"
    if planar:
        slider = ET.SubElement(root, "link", name="slider_x")
        _inertial(slider, 1e-3, 1e-6, 1e-6, 1e-6)  # negligible: x and z see the same mass
        _joint(root, "rig_x", "prismatic", parent, "slider_x", axis=(1, 0, 0),
               limit={"lower": -100.0, "upper": 100.0, "effort": 0.0, "velocity": 100.0})
        parent = "slider_x"
    carriage = ET.SubElement(root, "link", name="carriage")
    mc = payload_kg - robot.wheel_mass_kg
    _inertial(carriage, mc, mc * 0.01, mc * 0.01, mc * 0.01)
    _joint(root, "rig_z", "prismatic", parent, "carriage", axis=(0, 0, 1),
           limit={"lower": -100.0, "upper": 100.0, "effort": 0.0, "velocity": 100.0})
    root.append(wheel_link(robot, "wheel", wheel_collision))
    _joint(root, "wheel_spin", "continuous", "carriage", "wheel", axis=(0, 1, 0))
    return _to_text(root)


def _to_text(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    header = (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by testbed.robot.urdf from the robot TOML. Do not edit. -->\n"
    )
    return header + ET.tostring(root, encoding="unicode") + "\n"


def write_car_urdf(robot: RobotConfig) -> Path:
    """Regenerate the committed URDF next to the robot's TOML; returns its path."""
    if robot.urdf_path is None:
        raise ValueError("robot was not loaded from a file")
    robot.urdf_path.write_text(car_urdf(robot), encoding="utf-8")
    return robot.urdf_path


def main(argv: list[str] | None = None) -> int:
    """``python -m testbed.robot.urdf [ROBOT_TOML] [--out FILE]``: the same as
    ``testbed urdf`` (:mod:`testbed.cli.commands.urdf`), with its ``--help`` and its one-line
    errors."""
    from testbed.cli.main import main as cli_main

    return cli_main(["urdf", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
