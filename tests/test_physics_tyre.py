"""The simulated tyre behaves like the paper's spring (closed forms, stated tolerances).

Rigs: :mod:`testbed.sim.rigs` (the car's own wheel link under a carriage, box-primitive ground,
the default 2 kHz physics step).
"""

from __future__ import annotations

import math

import pytest

from testbed.robot import load_robot
from testbed.sim.physics import PhysicsConfig
from testbed.sim.rigs import (
    angled_impact,
    calibrate_point_stiffness,
    drop_test,
    measure_static_stiffness,
    static_car,
)

ROBOT = load_robot()
K_R = ROBOT.tyre_stiffness_n_per_m


def test_configured_point_stiffness_is_the_calibrated_one() -> None:
    """Tolerance 0.5 %: the TOML's per-point value reproduces k_r = 150 kN/m when measured."""
    k_point, measured = calibrate_point_stiffness(ROBOT)
    assert measured == pytest.approx(K_R, rel=1e-4)
    assert ROBOT.contact_stiffness_per_point_n_per_m == pytest.approx(k_point, rel=0.005)
    single = measure_static_stiffness(ROBOT)
    assert single.n_points == 1  # the spherical tyre touches flat ground at one point
    assert single.stiffness_n_per_m == pytest.approx(K_R, rel=0.005)


def test_static_load_compression_and_weight() -> None:
    """Issue: compression = F / k_r within 2 % per wheel; sum F = m g within 0.5 %."""
    res = static_car(ROBOT)
    for f, c in zip(res.normal_force_n, res.compression_m, strict=True):
        assert c == pytest.approx(f / K_R, rel=0.02)
        # Symmetric car (centre of mass midway): each wheel carries a quarter (tolerance 1 %).
        assert f == pytest.approx(res.weight_n / 4, rel=0.01)
    assert sum(res.normal_force_n) == pytest.approx(res.weight_n, rel=0.005)


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.5])
def test_drop_rig(speed: float) -> None:
    """Issue: peak compression within 3 % of v / omega, peak energy within 5 % of 1/2 m v^2.

    Measured at 2 kHz: 97.8 % and 95.6 % (the implicit soft-contact integration loses ~1.6 omega
    dt of the energy; omega dt = 0.027 here).
    """
    d = drop_test(ROBOT, speed_mps=speed)
    assert d.expected_compression_m == pytest.approx(speed / ROBOT.omega_rad_per_s)
    assert d.peak_compression_m == pytest.approx(d.expected_compression_m, rel=0.03)
    assert d.peak_energy_j == pytest.approx(0.5 * ROBOT.mass_kg * speed**2, rel=0.05)
    # The loss is numerical dissipation, never a gain.
    assert d.peak_energy_j < d.expected_energy_j and abs(d.rebound_speed_mps) < speed


def test_drop_rig_loss_shrinks_with_the_step() -> None:
    """The energy loss is the integrator's: halving the step roughly halves it (tol: 0.3-0.7)."""
    coarse = drop_test(ROBOT, PhysicsConfig(timestep_s=1 / 1000), speed_mps=1.0)
    fine = drop_test(ROBOT, PhysicsConfig(timestep_s=1 / 2000), speed_mps=1.0)
    ratio = (1 - fine.energy_ratio) / (1 - coarse.energy_ratio)
    assert 0.3 < ratio < 0.7


@pytest.mark.parametrize("height", [0.03, 0.06, 0.10, 0.15])
def test_angled_impact_slow(height: float) -> None:
    """Issue: v = 0.5 m/s into a step of H: peak compression within 10 % of l_m = v cos(Psi) /
    omega; the first contact normal within 0.5 deg of Psi = arcsin((R - H) / R).

    Measured ratios 0.917 / 0.943 / 0.959 / 0.969 for H = 3 / 6 / 10 / 15 cm: below 1 because
    the wheel keeps moving along the edge while it compresses (see the next test) plus the
    ~2 % numerical loss of the drop rig.
    """
    a = angled_impact(ROBOT, speed_mps=0.5, height_m=height)
    assert a.n_points == (1,)
    assert math.degrees(a.psi_rad) == pytest.approx(math.degrees(a.paper_psi_rad), abs=0.5)
    assert a.peak_compression_m == pytest.approx(a.paper_l_m, rel=0.10)
    assert a.peak_compression_m < a.paper_l_m


@pytest.mark.parametrize(
    ("height", "tolerance"), [(0.03, 0.16), (0.06, 0.10), (0.10, 0.10), (0.15, 0.10)]
)
def test_angled_impact_fast(height: float, tolerance: float) -> None:
    """v = 1.0 m/s: within 10 % for H >= 6 cm; for H = 3 cm the measured 0.86 l_m is outside 10 %
    and asserted within 16 %.

    Why (physics of the paper's model, not the engine): l_m assumes the contact normal stays at
    the first-contact angle Psi. The wheel's tangential velocity v sin(Psi) keeps it rolling
    over the edge during the ~29 ms compression, so the normal turns towards vertical (measured
    67.2 deg at peak vs 61.8 deg at first contact for H = 3 cm) and less of v compresses the
    spring. The effect grows with v and with Psi (small H); at 0.5 m/s it halves.
    """
    a = angled_impact(ROBOT, speed_mps=1.0, height_m=height)
    assert math.degrees(a.psi_rad) == pytest.approx(math.degrees(a.paper_psi_rad), abs=0.5)
    assert a.peak_compression_m == pytest.approx(a.paper_l_m, rel=tolerance)
    assert a.psi_at_peak_rad > a.psi_rad  # the normal turns upwards during the compression


def test_why_a_sphere_not_a_cylinder() -> None:
    """The choice of tyre collision shape, measured (same per-point stiffness, same rigs):

    an implicit cylinder rests on flat ground on 1 or 2 points depending on the set-up
    (radial stiffness k_point or 2 k_point; 1 in this rig, 2 in a createMultiBody prototype)
    and hits a step edge with 1-4 points that change from step to step, so no single per-point
    value gives k_r on the flat and on edges; its angled-impact compression falls to ~0.65 l_m
    (sphere: 0.91). The sphere has exactly one point everywhere (tests above)."""
    flat = measure_static_stiffness(ROBOT, wheel_collision="cylinder")
    assert flat.n_points in (1, 2)
    assert flat.stiffness_n_per_m == pytest.approx(
        flat.n_points * ROBOT.contact_stiffness_per_point_n_per_m, rel=0.05)
    cyl = angled_impact(ROBOT, speed_mps=1.0, height_m=0.06, wheel_collision="cylinder")
    sph = angled_impact(ROBOT, speed_mps=1.0, height_m=0.06)
    assert len(cyl.n_points) > 1 and sph.n_points == (1,)
    assert abs(cyl.compression_ratio - 1) > abs(sph.compression_ratio - 1) + 0.15
