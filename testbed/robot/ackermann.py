"""Ackermann steering geometry (pure maths, no simulator).

Conventions: ``delta`` is the bicycle-model steering angle at the front-axle centre, positive
turns left (counter-clockwise seen from above). The instantaneous centre of rotation (ICR) lies
on the rear-axle line at signed lateral distance ``rho = L / tan(delta)`` from the rear-axle
centre (positive = left). Angles in radians, lengths in metres, speeds in m/s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class WheelSpeeds(NamedTuple):
    """Linear speed of each wheel centre along the wheel's heading (m/s) for a rear-axle speed.

    Divide by the wheel radius for the wheel's spin rate. Front wheels are not driven in the
    testbed (they roll freely); their speeds are given for checks.
    """

    front_left: float
    front_right: float
    rear_left: float
    rear_right: float


def turning_radius_m(delta_rad: float, wheelbase_m: float) -> float:
    """Signed radius of the rear-axle centre's circle, L / tan(delta); inf for delta = 0."""
    t = math.tan(delta_rad)
    if t == 0.0:
        return math.inf
    return wheelbase_m / t


def wheel_steer_angles(delta_rad: float, wheelbase_m: float, track_m: float) -> tuple[float, float]:
    """True Ackermann angles (left, right) of the front wheels for bicycle angle ``delta``.

    Inner wheel: atan(L / (L/tan(delta) - T/2)); outer: atan(L / (L/tan(delta) + T/2)), with the
    sign of ``delta``. Both wheels' axes then pass through the same ICR on the rear-axle line.
    Raises ValueError for |delta| >= pi/2 or a track so wide that the inner wheel would have to
    pass the ICR.
    """
    if abs(delta_rad) >= math.pi / 2:
        raise ValueError(f"steering angle {delta_rad} rad out of (-pi/2, pi/2)")
    if delta_rad == 0.0:
        return 0.0, 0.0
    rho = wheelbase_m / math.tan(delta_rad)  # signed; > 0 turning left
    half = 0.5 * track_m
    if abs(rho) <= half:
        raise ValueError(f"turn radius {abs(rho):.3f} m inside the track ({half:.3f} m)")
    # The left wheel sits at lateral +T/2, so its distance to the ICR is rho - T/2 (signed).
    left = math.atan(wheelbase_m / (rho - half))
    right = math.atan(wheelbase_m / (rho + half))
    return left, right


def wheel_speeds(
    speed_mps: float, delta_rad: float, wheelbase_m: float, track_m: float
) -> WheelSpeeds:
    """Wheel-centre speeds consistent with a rigid-body turn about the Ackermann ICR.

    The rear-axle centre moves at ``speed_mps``; the body yaw rate is v tan(delta) / L. Each
    wheel's speed is yaw rate times its distance to the ICR (the differential). For delta = 0 all
    four equal ``speed_mps``.
    """
    if delta_rad == 0.0:
        return WheelSpeeds(speed_mps, speed_mps, speed_mps, speed_mps)
    rho = wheelbase_m / math.tan(delta_rad)
    yaw_rate = speed_mps / rho  # signed
    half = 0.5 * track_m
    # Distances to the ICR (signed like rho so that yaw_rate * d keeps the sign of speed).
    rl = rho - half
    rr = rho + half
    fl = math.copysign(math.hypot(wheelbase_m, rho - half), rho)
    fr = math.copysign(math.hypot(wheelbase_m, rho + half), rho)
    return WheelSpeeds(yaw_rate * fl, yaw_rate * fr, yaw_rate * rl, yaw_rate * rr)


def bicycle_step(
    state: np.ndarray, speed_mps: float, delta_rad: float, wheelbase_m: float, dt_s: float
) -> np.ndarray:
    """Exact integration of the kinematic bicycle model over ``dt_s`` (rear-axle reference).

    ``state`` is (x_m, y_m, yaw_rad); returns the new state (3,). Constant v and delta give a
    circular arc (straight line for delta = 0).
    """
    x, y, yaw = (float(s) for s in state)
    w = speed_mps * math.tan(delta_rad) / wheelbase_m
    if abs(w) < 1e-12:
        d = speed_mps * dt_s
        return np.array([x + d * math.cos(yaw), y + d * math.sin(yaw), yaw])
    yaw2 = yaw + w * dt_s
    r = speed_mps / w
    return np.array(
        [x + r * (math.sin(yaw2) - math.sin(yaw)), y - r * (math.cos(yaw2) - math.cos(yaw)), yaw2]
    )
