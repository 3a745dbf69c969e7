"""The robot's parameters: one frozen dataclass loaded from ``robots/<name>.toml``.

``robots/ackermann_car.toml`` is the ONE place where the car's numbers live. The URDF
(``robots/ackermann_car.urdf``) is generated from it by :mod:`testbed.robot.urdf`, the simulation
loads that URDF, and the planner and risk model read the same :class:`RobotConfig`.

Frames: the robot's reference point is the rear-axle centre at wheel-centre height; x forward,
y left, z up. Heights "above ground" are for the undeformed tyres on flat ground.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

from testbed.config import load_dataclass, param, validate_fields
from testbed.errors import ConfigError

#: The default robot file shipped with the testbed.
DEFAULT_ROBOT_PATH = Path(__file__).resolve().parents[2] / "robots" / "ackermann_car.toml"

#: Standard gravity used throughout the testbed (m/s^2).
GRAVITY_MPS2 = 9.81


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """An Ackermann car with four spherical-contact tyres and a rigid (unsuspended) chassis.

    Masses: ``mass_kg`` is the total; the chassis gets what the wheels, steering knuckles and
    lidar do not (:attr:`chassis_mass_kg`). The tyre is a spring of radial stiffness
    ``tyre_stiffness_n_per_m`` (the paper's k_r, as *measured* in the simulator); the simulator
    realises it with a per-contact-point stiffness ``contact_stiffness_per_point_n_per_m``
    calibrated by :func:`testbed.sim.rigs.calibrate_point_stiffness`.
    """

    name: str = "ackermann_car"
    urdf_file: str = param("ackermann_car.urdf", doc="generated URDF, relative to the TOML")
    # --- mass -------------------------------------------------------------------------------
    mass_kg: float = param(50.0, gt=0.0, doc="total mass (kg)")
    wheel_mass_kg: float = param(2.5, gt=0.0, doc="mass of one wheel (kg)")
    knuckle_mass_kg: float = param(0.5, gt=0.0, doc="mass of one front steering knuckle (kg)")
    lidar_mass_kg: float = param(0.8, gt=0.0, doc="mass of the lidar on its mount (kg)")
    # --- geometry ---------------------------------------------------------------------------
    wheel_radius_m: float = param(0.25, gt=0.0, doc="wheel radius R (m)")
    wheel_width_m: float = param(0.10, gt=0.0, doc="tyre width, visual and inertia only (m)")
    wheelbase_m: float = param(0.9, gt=0.0, doc="rear to front axle distance L (m)")
    track_m: float = param(0.6, gt=0.0, doc="left to right wheel-centre distance T (m)")
    chassis_length_m: float = param(1.2, gt=0.0, doc="chassis box length (m)")
    chassis_width_m: float = param(0.45, gt=0.0, doc="chassis box width (m)")
    chassis_height_m: float = param(0.20, gt=0.0, doc="chassis box height (m)")
    chassis_clearance_m: float = param(0.30, gt=0.0, doc="chassis bottom above ground (m)")
    lidar_x_m: float = param(0.45, doc="lidar forward of the rear axle (m)")
    lidar_height_m: float = param(1.0, gt=0.0, doc="lidar optical centre above ground (m)")
    # --- tyre -------------------------------------------------------------------------------
    tyre_stiffness_n_per_m: float = param(150_000.0, gt=0.0, doc="radial stiffness k_r (N/m)")
    contact_stiffness_per_point_n_per_m: float = param(
        150_000.0, gt=0.0, doc="simulator contact stiffness per contact point (N/m), calibrated"
    )
    contact_damping_n_s_per_m: float = param(30.0, ge=0.0, doc="contact damping (N s/m)")
    tyre_friction: float = param(1.0, gt=0.0, doc="tyre-ground Coulomb friction coefficient")
    # --- actuation and limits ---------------------------------------------------------------
    max_speed_mps: float = param(1.5, gt=0.0, doc="speed limit v_max (m/s)")
    max_steer_rad: float = param(math.radians(11.0), gt=0.0, lt=math.pi / 2, doc="|delta| max")
    max_wheel_torque_nm: float = param(25.0, gt=0.0, doc="drive/brake torque per rear wheel")
    max_steer_torque_nm: float = param(50.0, gt=0.0, doc="steering actuator torque per knuckle")
    max_steer_rate_rad_per_s: float = param(2.0, gt=0.0, doc="steering joint speed limit")
    # --- risk model (planner side; the simulation is unaffected) ----------------------------
    risk_model: Literal["paper", "fitted"] = "paper"
    risk_fitted_mass_kg: float = param(
        50.0, gt=0.0, doc="effective mass of the fitted risk model (kg), see testbed validate"
    )
    risk_fitted_error: float = param(
        0.0, ge=0.0, doc="stated error of the fitted model: 99 % of the validation impacts "
        "measure at most (1 + error) x its prediction"
    )

    # Set by load_robot(); not a TOML key. dataclasses.replace() resets it (the copy no longer
    # matches the file, so the simulation generates a fresh URDF for it).
    source_path: Path | None = dataclasses.field(
        default=None, init=False, compare=False, repr=False
    )

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.chassis_mass_kg <= 0.0:
            raise ConfigError(
                "", "mass_kg", "must exceed wheels + knuckles + lidar mass", self.mass_kg
            )
        if self.track_m <= self.wheel_width_m:
            raise ConfigError("", "track_m", "must exceed wheel_width_m", self.track_m)
        if self.lidar_height_m <= self.chassis_clearance_m + self.chassis_height_m:
            raise ConfigError(
                "", "lidar_height_m", "must be above the chassis", self.lidar_height_m
            )
        if self.chassis_clearance_m >= self.wheel_radius_m * 2:
            raise ConfigError(
                "", "chassis_clearance_m", "must be below the wheel tops", self.chassis_clearance_m
            )

    # --- derived ----------------------------------------------------------------------------
    @property
    def omega_rad_per_s(self) -> float:
        """The paper's natural frequency sqrt(k_r / m) with the total mass (rad/s)."""
        return math.sqrt(self.tyre_stiffness_n_per_m / self.mass_kg)

    @property
    def risk_mass_kg(self) -> float:
        """Mass the planner's risk model puts on the tyre spring (kg): ``mass_kg`` for the
        paper's model (the default), ``risk_fitted_mass_kg`` for ``risk_model = "fitted"``."""
        return self.risk_fitted_mass_kg if self.risk_model == "fitted" else self.mass_kg

    @property
    def chassis_mass_kg(self) -> float:
        """Mass of the chassis link: total minus wheels, knuckles and lidar (kg)."""
        return (
            self.mass_kg - 4 * self.wheel_mass_kg - 2 * self.knuckle_mass_kg - self.lidar_mass_kg
        )

    @property
    def unsprung_fraction(self) -> float:
        """Share of the mass in the wheels and knuckles (no suspension; for documentation)."""
        return (4 * self.wheel_mass_kg + 2 * self.knuckle_mass_kg) / self.mass_kg

    @property
    def urdf_path(self) -> Path | None:
        """The committed URDF next to the TOML, or None for a configuration built in code."""
        if self.source_path is None:
            return None
        return self.source_path.parent / self.urdf_file

    @property
    def static_wheel_load_n(self) -> float:
        """Nominal static normal force per wheel (the design puts the centre of mass midway)."""
        return self.mass_kg * GRAVITY_MPS2 / 4.0


def load_robot(path: str | Path = DEFAULT_ROBOT_PATH) -> RobotConfig:
    """Load a robot TOML (flat table of :class:`RobotConfig` fields).

    Raises:
        ConfigError: naming the file, the field and the value for any bad or unknown key.
    """
    path = Path(path).resolve()
    robot = load_dataclass(RobotConfig, path)
    object.__setattr__(robot, "source_path", path)
    return robot
