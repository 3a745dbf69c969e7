"""Ackermann geometry against closed forms (exact up to 1e-12)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from testbed.robot.ackermann import (
    bicycle_step,
    turning_radius_m,
    wheel_speeds,
    wheel_steer_angles,
)

L, T = 0.9, 0.6


def test_straight() -> None:
    assert wheel_steer_angles(0.0, L, T) == (0.0, 0.0)
    assert wheel_speeds(1.2, 0.0, L, T) == (1.2, 1.2, 1.2, 1.2)
    assert turning_radius_m(0.0, L) == math.inf


def test_left_turn_closed_form() -> None:
    d = math.radians(11.0)
    left, right = wheel_steer_angles(d, L, T)
    rho = L / math.tan(d)
    assert left == pytest.approx(math.atan(L / (rho - T / 2)), abs=1e-15)  # inner
    assert right == pytest.approx(math.atan(L / (rho + T / 2)), abs=1e-15)  # outer
    assert left > d > right > 0
    assert turning_radius_m(d, L) == pytest.approx(rho)


def test_right_turn_is_mirror() -> None:
    d = math.radians(9.0)
    left, right = wheel_steer_angles(d, L, T)
    left_m, right_m = wheel_steer_angles(-d, L, T)
    assert left_m == pytest.approx(-right) and right_m == pytest.approx(-left)


@given(st.floats(min_value=-0.35, max_value=0.35).filter(lambda d: abs(d) > 1e-4),
       st.floats(min_value=-2.0, max_value=2.0))
def test_axes_meet_at_icr_and_speeds_are_rigid_body(delta: float, v: float) -> None:
    left, right = wheel_steer_angles(delta, L, T)
    rho = L / math.tan(delta)
    # Each front wheel's axle line passes through the ICR (0, rho) of the base frame.
    for y, a in ((T / 2, left), (-T / 2, right)):
        assert y + L / math.tan(a) == pytest.approx(rho, rel=1e-9, abs=1e-9)
    ws = wheel_speeds(v, delta, L, T)
    w = v * math.tan(delta) / L  # yaw rate
    assert ws.rear_left == pytest.approx(w * (rho - T / 2), abs=1e-9)
    assert ws.rear_right == pytest.approx(w * (rho + T / 2), abs=1e-9)
    assert (ws.rear_left + ws.rear_right) / 2 == pytest.approx(v, abs=1e-9)
    assert ws.front_left == pytest.approx(abs(w) * math.hypot(L, rho - T / 2) * np.sign(v),
                                          abs=1e-9)


def test_invalid_angle_raises() -> None:
    with pytest.raises(ValueError):
        wheel_steer_angles(math.pi / 2, L, T)
    with pytest.raises(ValueError):
        wheel_steer_angles(1.5, L, 10.0)  # inner wheel would be beyond the ICR


def test_bicycle_step_circle() -> None:
    d, v = 0.15, 1.0
    state = np.zeros(3)
    for _ in range(100):
        state = bicycle_step(state, v, d, L, 0.05)
    radius = L / math.tan(d)
    # The rear-axle centre stays on the circle of radius L / tan(delta) centred at (0, radius).
    assert math.hypot(state[0], state[1] - radius) == pytest.approx(radius, abs=1e-9)
    assert state[2] == pytest.approx(v * math.tan(d) / L * 5.0, abs=1e-12)
