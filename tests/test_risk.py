"""Closed-form checks of the wheel-energy risk and the Lambda-Field path statistics.

Tolerances: check values from the notes' table are given to the printed digits (abs 0.005 J,
0.01 mm, 0.0005 m/s); identities are checked to 1e-12 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.risk import (
    WheelModel,
    collision_probability,
    compression_for_energy_m,
    cvar_j,
    cvar_of_atoms,
    expected_risk_j,
    k_weights,
    max_speed_for_energy_mps,
    wheel_compression_m,
    wheel_energy_j,
)

PAPER = {"stiffness_n_per_m": 150_000.0, "mass_kg": 50.0, "wheel_radius_m": 0.25}
DA = 0.01  # 0.10 m cells


@pytest.mark.parametrize(
    ("speed", "height", "expected"),
    [
        (1.0, 0.10, 16.00),
        (0.5, 0.07, 3.01),
        (1.5, 0.05, 20.25),
        (1.0, 0.25, 25.0),
        (1.0, 0.60, 25.0),
        (1.3, 0.0, 0.0),
    ],
)
def test_energy_check_values(speed: float, height: float, expected: float) -> None:
    assert float(wheel_energy_j(speed, height, **PAPER)) == pytest.approx(expected, abs=0.005)


def test_energy_is_half_k_lm_squared_and_half_m_v2_cos2() -> None:
    v = np.array([0.2, 0.7, 1.5])
    h = np.array([0.01, 0.07, 0.2])
    lm = wheel_compression_m(v, h, **PAPER)
    psi = np.arcsin((0.25 - h) / 0.25)
    np.testing.assert_allclose(lm, v * np.cos(psi) / math.sqrt(150_000 / 50), rtol=1e-12)
    np.testing.assert_allclose(wheel_energy_j(v, h, **PAPER), 0.5 * 150_000 * lm**2, rtol=1e-12)
    np.testing.assert_allclose(
        wheel_energy_j(v, h, **PAPER), 0.5 * 50 * v**2 * np.cos(psi) ** 2, rtol=1e-12
    )
    # a drop of the same size is as severe as a rise (|H|)
    np.testing.assert_allclose(wheel_energy_j(v, -h, **PAPER), wheel_energy_j(v, h, **PAPER))


def test_compression_check_values() -> None:
    assert float(compression_for_energy_m(3.0, stiffness_n_per_m=150_000)) * 1e3 == pytest.approx(
        6.32, abs=0.01
    )
    assert float(compression_for_energy_m(40.0, stiffness_n_per_m=150_000)) * 1e3 == pytest.approx(
        23.09, abs=0.01
    )
    with pytest.raises(ValueError):
        compression_for_energy_m(-1.0, stiffness_n_per_m=150_000)


@pytest.mark.parametrize(
    ("energy", "height", "speed"),
    [(3.0, 0.07, 0.499), (40.0, 0.07, 1.823), (3.0, 0.10, 0.433), (40.0, 0.10, 1.581)],
)
def test_max_speed_check_values(energy: float, height: float, speed: float) -> None:
    v = float(max_speed_for_energy_mps(energy, height, **PAPER))
    assert v == pytest.approx(speed, abs=0.0005)
    assert float(wheel_energy_j(v, height, **PAPER)) == pytest.approx(energy, rel=1e-12)


def test_max_speed_edge_cases() -> None:
    assert np.isinf(max_speed_for_energy_mps(3.0, 0.0, **PAPER))
    assert float(max_speed_for_energy_mps(0.0, 0.1, **PAPER)) == 0.0
    with pytest.raises(ValueError):
        max_speed_for_energy_mps(-1.0, 0.1, **PAPER)


def test_wheel_model_from_robot_like_object() -> None:
    class Robot:
        tyre_stiffness_n_per_m = 150_000.0
        mass_kg = 50.0
        wheel_radius_m = 0.25

    w = WheelModel.from_robot(Robot())
    assert w.omega_rad_per_s == pytest.approx(math.sqrt(3000.0), rel=1e-12)
    assert float(w.energy_j(1.0, 0.1)) == pytest.approx(16.0, abs=1e-9)
    assert float(w.max_speed_mps(3.0, 0.1)) == pytest.approx(0.433, abs=0.0005)
    with pytest.raises(TypeError):
        WheelModel.from_robot(object())


def test_lambda_check_value_and_probability() -> None:
    lam = (1.0 / 1e-4) * math.log(1.0 + 1.0 / 1.0)
    assert lam == pytest.approx(6931.5, abs=0.05)
    assert DA * lam == pytest.approx(69.3, abs=0.05)
    assert collision_probability([lam], DA) == pytest.approx(1.0, abs=1e-12)
    assert collision_probability([], DA) == 0.0
    assert collision_probability([0.0, 0.0], DA) == 0.0
    assert collision_probability([10.0, 20.0], DA) == pytest.approx(1 - math.exp(-0.3), rel=1e-12)
    with pytest.raises(ValueError):
        collision_probability([-1.0], DA)
    with pytest.raises(ValueError):
        collision_probability([np.inf], DA)


def test_k_weights_hand_grid() -> None:
    lam = np.array([0.0, 50.0, 100.0, 0.0, 30.0])
    k = k_weights(lam, DA)
    expected = [
        0.0,
        1 - math.exp(-0.5),
        math.exp(-0.5) * (1 - math.exp(-1.0)),
        0.0,
        math.exp(-1.5) * (1 - math.exp(-0.3)),
    ]
    np.testing.assert_allclose(k, expected, rtol=1e-12, atol=1e-15)
    assert k.sum() == pytest.approx(collision_probability(lam, DA), rel=1e-12)


def test_expected_risk_first_hazard_dominates_and_order_matters() -> None:
    strong = 6931.5  # da * lambda = 69: the first such cell takes all the probability
    lam = np.array([0.0, strong, strong, 0.0])
    r = np.array([100.0, 3.0, 40.0, 100.0])
    assert expected_risk_j(lam, r, DA) == pytest.approx(3.0, rel=1e-9)
    # reversing the path order: now the 40 J cell comes first
    assert expected_risk_j(lam[::-1], r[::-1], DA) == pytest.approx(40.0, rel=1e-9)
    # no hazard at all: zero whatever the energies
    assert expected_risk_j(np.zeros(4), r, DA) == 0.0
    # weak intensities: order still matters, value is the closed form
    lam2 = np.array([20.0, 80.0])
    r2 = np.array([10.0, 1.0])
    e_ab = (1 - math.exp(-0.2)) * 10 + math.exp(-0.2) * (1 - math.exp(-0.8)) * 1
    e_ba = (1 - math.exp(-0.8)) * 1 + math.exp(-0.8) * (1 - math.exp(-0.2)) * 10
    assert expected_risk_j(lam2, r2, DA) == pytest.approx(e_ab, rel=1e-12)
    assert expected_risk_j(lam2[::-1], r2[::-1], DA) == pytest.approx(e_ba, rel=1e-12)
    assert e_ab != pytest.approx(e_ba)
    with pytest.raises(ValueError):
        expected_risk_j(lam2, [1.0], DA)


def test_cvar_definition_by_hand() -> None:
    # atoms: 10 J w.p. 0.1, 2 J w.p. 0.3, 0 J w.p. 0.6
    x, p = [2.0, 10.0], [0.3, 0.1]
    assert cvar_of_atoms(x, p, 0.0) == pytest.approx(0.3 * 2 + 0.1 * 10, rel=1e-12)
    assert cvar_of_atoms(x, p, 0.9) == pytest.approx(10.0, rel=1e-12)
    assert cvar_of_atoms(x, p, 0.95) == pytest.approx(10.0, rel=1e-12)
    assert cvar_of_atoms(x, p, 0.8) == pytest.approx((0.1 * 10 + 0.1 * 2) / 0.2, rel=1e-12)
    assert cvar_of_atoms(x, p, 0.5) == pytest.approx((1.0 + 0.6 + 0.1 * 0) / 0.5, rel=1e-12)
    with pytest.raises(ValueError):
        cvar_of_atoms(x, p, 1.0)
    lam = np.array([20.0, 80.0])
    r = np.array([10.0, 1.0])
    assert cvar_j(lam, r, DA, 0.0) == pytest.approx(expected_risk_j(lam, r, DA), rel=1e-12)


lams = st.lists(st.floats(0.0, 2e4, allow_nan=False), min_size=1, max_size=30)


@settings(max_examples=150, deadline=None)
@given(lams, st.data())
def test_properties_probability_bounds_and_expectation(lam: list[float], data) -> None:
    n = len(lam)
    r = data.draw(st.lists(st.floats(0.0, 100.0), min_size=n, max_size=n))
    alpha = data.draw(st.floats(0.0, 0.999))
    p = collision_probability(lam, DA)
    assert 0.0 <= p <= 1.0
    k = k_weights(lam, DA)
    assert np.all(k >= 0) and k.sum() <= p + 1e-12
    e = expected_risk_j(lam, r, DA)
    assert 0.0 <= e <= max(r) + 1e-9
    c = cvar_j(lam, r, DA, alpha)
    assert e - 1e-9 <= c <= max(r) + 1e-9


@settings(max_examples=150, deadline=None)
@given(lams, st.data())
def test_property_expectation_grows_with_lambda(lam: list[float], data) -> None:
    # Scaling every intensity up (same cells, same order, non-increasing energies along the path
    # would be needed for arbitrary single-cell increases; a uniform energy isolates lambda).
    n = len(lam)
    r = np.full(n, data.draw(st.floats(0.0, 50.0)))
    factor = data.draw(st.floats(1.0, 10.0))
    e1 = expected_risk_j(lam, r, DA)
    e2 = expected_risk_j(np.asarray(lam) * factor, r, DA)
    assert e2 >= e1 - 1e-9
    # increasing the FIRST cell's intensity with non-increasing energies also cannot lower E[r]
    r_dec = np.sort(np.asarray(data.draw(st.lists(st.floats(0.0, 50.0), min_size=n, max_size=n))))
    r_dec = r_dec[::-1]
    bumped = np.asarray(lam, dtype=float).copy()
    bumped[0] += data.draw(st.floats(0.0, 1e4))
    assert expected_risk_j(bumped, r_dec, DA) >= expected_risk_j(lam, r_dec, DA) - 1e-9
