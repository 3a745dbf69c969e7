"""The paper's wheel-impact risk: the energy a tyre (a radial spring) absorbs when it hits a step.

Model (paper, eq:eq_diff_spring .. eq:risk_function): the tyre is a spring of stiffness ``k_r``
carrying the vehicle mass ``m``, so ``omega = sqrt(k_r / m)``. A wheel of radius ``R`` meeting a
step of height ``H`` at speed ``v`` has the attack angle ``Psi = arcsin((R - min(H, R)) / R)``
and the maximum compression ``l_m = v cos(Psi) / omega``; the risk is the spring energy
``r = 1/2 k_r l_m^2`` in Joule, algebraically ``1/2 m v^2 cos^2(Psi)``: 0 for ``H = 0`` and the
whole kinetic energy ``1/2 m v^2`` for ``H >= R``.

Heights enter through ``|H|`` (a drop is as hazardous as a rise of the same size, matching the
severity ``p_i = min(|H_i| / R, 1)`` of the mapper). Speeds enter through ``|v|``. Everything
is vectorised with numpy broadcasting.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from testbed.config import param, validate_fields


@dataclasses.dataclass(frozen=True)
class WheelModel:
    """The three parameters of the risk function (SI units).

    ``mass_kg`` is the vehicle mass the paper puts on the spring (the total mass: the check value
    ``r(1 m/s, H >= R) = 25 J`` needs ``m = 50 kg``).
    """

    stiffness_n_per_m: float = param(gt=0.0, doc="radial tyre stiffness k_r [N/m]")
    mass_kg: float = param(gt=0.0, doc="vehicle mass m [kg]")
    wheel_radius_m: float = param(gt=0.0, doc="wheel radius R [m]")

    def __post_init__(self) -> None:
        validate_fields(self)

    @property
    def omega_rad_per_s(self) -> float:
        """Natural angular frequency ``sqrt(k_r / m)`` of the tyre spring [rad/s]."""
        return math.sqrt(self.stiffness_n_per_m / self.mass_kg)

    @classmethod
    def from_robot(cls, robot: Any) -> WheelModel:
        """Take ``k_r``, ``m``, ``R`` from a robot configuration (or return ``robot`` itself).

        Accepts any object with ``mass_kg``, ``wheel_radius_m`` and ``tyre_stiffness_n_per_m``
        (the ``RobotConfig`` names) or ``stiffness_n_per_m``. Raises ``TypeError`` otherwise.
        A ``risk_mass_kg`` attribute (``RobotConfig``: the selected risk model's mass, the
        fitted effective mass when ``risk_model = "fitted"``) takes precedence over
        ``mass_kg``.
        """
        if isinstance(robot, WheelModel):
            return robot
        stiffness = getattr(robot, "tyre_stiffness_n_per_m", None)
        if stiffness is None:
            stiffness = getattr(robot, "stiffness_n_per_m", None)
        mass = getattr(robot, "risk_mass_kg", None)
        if mass is None:
            mass = getattr(robot, "mass_kg", None)
        radius = getattr(robot, "wheel_radius_m", None)
        if stiffness is None or mass is None or radius is None:
            raise TypeError(
                "robot needs tyre_stiffness_n_per_m (or stiffness_n_per_m), mass_kg and "
                f"wheel_radius_m; got {type(robot).__name__}"
            )
        return cls(float(stiffness), float(mass), float(radius))

    def energy_j(self, speed_mps: Any, height_m: Any) -> np.ndarray:
        """:func:`wheel_energy_j` with this model's parameters."""
        return wheel_energy_j(
            speed_mps,
            height_m,
            stiffness_n_per_m=self.stiffness_n_per_m,
            mass_kg=self.mass_kg,
            wheel_radius_m=self.wheel_radius_m,
        )

    def max_speed_mps(self, energy_j: Any, height_m: Any) -> np.ndarray:
        """:func:`max_speed_for_energy_mps` with this model's parameters."""
        return max_speed_for_energy_mps(
            energy_j,
            height_m,
            stiffness_n_per_m=self.stiffness_n_per_m,
            mass_kg=self.mass_kg,
            wheel_radius_m=self.wheel_radius_m,
        )


def _cos2_psi(height_m: Any, wheel_radius_m: float) -> np.ndarray:
    """``cos^2(Psi)`` with ``sin(Psi) = (R - min(|H|, R)) / R``; in [0, 1]."""
    h = np.minimum(np.abs(np.asarray(height_m, dtype=float)), wheel_radius_m)
    sin_psi = (wheel_radius_m - h) / wheel_radius_m
    return np.clip(1.0 - sin_psi * sin_psi, 0.0, 1.0)


def wheel_compression_m(
    speed_mps: Any,
    height_m: Any,
    *,
    stiffness_n_per_m: float,
    mass_kg: float,
    wheel_radius_m: float,
) -> np.ndarray:
    """Maximum tyre compression ``l_m = |v| cos(Psi) / omega`` [m] (broadcast over inputs)."""
    omega = math.sqrt(stiffness_n_per_m / mass_kg)
    cos_psi = np.sqrt(_cos2_psi(height_m, wheel_radius_m))
    return np.abs(np.asarray(speed_mps, dtype=float)) * cos_psi / omega


def compression_for_energy_m(energy_j: Any, *, stiffness_n_per_m: float) -> np.ndarray:
    """Spring compression storing ``energy_j``: ``sqrt(2 E / k_r)`` [m]; raises on E < 0."""
    e = np.asarray(energy_j, dtype=float)
    if np.any(e < 0):
        raise ValueError("energy_j must be >= 0")
    return np.sqrt(2.0 * e / stiffness_n_per_m)


def wheel_energy_j(
    speed_mps: Any,
    height_m: Any,
    *,
    stiffness_n_per_m: float,
    mass_kg: float,
    wheel_radius_m: float,
) -> np.ndarray:
    """Risk ``r(v, H) = 1/2 k_r l_m^2`` [J] of a wheel meeting a step of height ``H`` at ``v``.

    Args:
        speed_mps: speed(s) [m/s], any shape broadcastable with ``height_m``.
        height_m: elevation difference(s) H [m]; ``|H|`` is used, ``H >= R`` saturates.
        stiffness_n_per_m, mass_kg, wheel_radius_m: ``k_r``, ``m``, ``R``.

    Returns:
        float array of the broadcast shape; 0 where ``H = 0`` or ``v = 0``.
    """
    l_m = wheel_compression_m(
        speed_mps,
        height_m,
        stiffness_n_per_m=stiffness_n_per_m,
        mass_kg=mass_kg,
        wheel_radius_m=wheel_radius_m,
    )
    return 0.5 * stiffness_n_per_m * l_m * l_m


def max_speed_for_energy_mps(
    energy_j: Any,
    height_m: Any,
    *,
    stiffness_n_per_m: float,
    mass_kg: float,
    wheel_radius_m: float,
) -> np.ndarray:
    """Inverse of :func:`wheel_energy_j` in ``v``: the highest speed whose risk is <= ``energy_j``.

    ``v = sqrt(2 E / (m cos^2 Psi))``; ``+inf`` where ``cos Psi = 0`` (``H = 0``: no impact at any
    speed). ``stiffness_n_per_m`` cancels out of the formula and is accepted for symmetry.

    Raises:
        ValueError: if any ``energy_j`` is negative.
    """
    del stiffness_n_per_m  # r = 1/2 m v^2 cos^2(Psi) does not depend on k_r
    e = np.asarray(energy_j, dtype=float)
    if np.any(e < 0):
        raise ValueError("energy_j must be >= 0")
    cos2 = _cos2_psi(height_m, wheel_radius_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.sqrt(2.0 * e / (mass_kg * cos2))
    return np.where(cos2 > 0.0, v, np.inf)
