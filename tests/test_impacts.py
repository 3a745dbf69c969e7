"""Wheel-impact measurement: the paper's formula, the detector's logic, and full-car impacts."""

from __future__ import annotations

import math

import pytest

from testbed.robot import load_robot
from testbed.sim import Simulation
from testbed.sim.car import ObjectContact, WheelContact, WheelContacts
from testbed.sim.impacts import ImpactDetector, paper_energy_j, paper_psi_rad
from testbed.sim.rigs import box_object, car_step_impacts
from testbed.world import WORLDS_DIR, load_scenario

ROBOT = load_robot()


@pytest.mark.parametrize(
    ("v", "h", "expected"),
    [(1.0, 0.10, 16.00), (0.5, 0.07, 3.01), (1.5, 0.05, 20.25), (1.0, 0.25, 25.0),
     (1.0, 0.40, 25.0), (1.2, 0.0, 0.0)],
)
def test_paper_energy_check_values(v: float, h: float, expected: float) -> None:
    """Check values of shared/notes/lambda-field.md (to their printed 2 decimals)."""
    assert paper_energy_j(v, h, ROBOT) == pytest.approx(expected, abs=0.005)


def test_paper_psi() -> None:
    assert paper_psi_rad(0.0, 0.25) == pytest.approx(math.pi / 2)
    assert paper_psi_rad(0.25, 0.25) == 0.0
    assert math.degrees(paper_psi_rad(0.06, 0.25)) == pytest.approx(49.46, abs=0.01)


def _contacts(t: float, normal, pen: float, load: float = 122.6, speed: float = 1.0
              ) -> WheelContacts:
    objs = [ObjectContact("ground", 1, load, load / 150_000, 0.0, (0, 0, 1), (0, 0, 0), 1)]
    if pen > 0:
        objs.append(ObjectContact("step", 2, 150_000 * pen, pen, 0.5 * 150_000 * pen**2,
                                  normal, (0, 0, 0.06), 1))
    wheel = WheelContact("front_left_wheel", sum(o.normal_force_n for o in objs), pen, 0.0,
                         "ground", tuple(objs), (0, 0, 0.25), (speed, 0, 0))
    return WheelContacts(t, (wheel,))


def test_detector_logic_on_synthetic_contacts() -> None:
    """Opens on a tilted first contact, tracks the peak, subtracts the static share
    W sin(psi) / k_r, closes when the contact is lost; vertical contacts are not impacts."""
    objects = [box_object("ground", "ground", (-1, -1, -1), (1, 1, 0)),
               box_object("step", "curb", (0, -1, -1), (1, 1, 0.06))]
    det = ImpactDetector(ROBOT, objects=objects, dt_s=0.0005)
    psi = math.radians(50.0)
    n = (-math.cos(psi), 0.0, math.sin(psi))
    out = []
    t = 0.0
    for pen in [0.0] * 50 + [0.001, 0.004, 0.006, 0.005, 0.002] + [0.0] * 60:
        t += 0.0005
        out += det.update(t, _contacts(t, n, pen))
    assert len(out) == 1
    imp = out[0]
    assert imp.obstacle == "step" and imp.wheel == "front_left_wheel"
    assert imp.height_m == 0.06 and imp.speed_mps == 1.0
    assert imp.psi_rad == pytest.approx(psi, abs=1e-12)
    assert imp.peak_compression_m == 0.006
    static = 122.6 * math.sin(psi) / 150_000
    assert imp.static_compression_m == pytest.approx(static, rel=1e-9)
    assert imp.peak_energy_j == pytest.approx(0.5 * 150_000 * (0.006 - static) ** 2, rel=1e-9)
    assert imp.raw_peak_energy_j == pytest.approx(0.5 * 150_000 * 0.006**2, rel=1e-9)
    assert imp.predicted_j == pytest.approx(paper_energy_j(1.0, 0.06, ROBOT), rel=1e-12)
    # A wheel landing vertically on the obstacle's top is not an impact.
    det2 = ImpactDetector(ROBOT, objects=objects, dt_s=0.0005)
    for i in range(100):
        det2.update(i * 0.0005, _contacts(i * 0.0005, (0.0, 0.0, 1.0), 0.001))
    assert det2.flush() == []


def test_full_car_into_step() -> None:
    """The car at 1 m/s into a 6 cm step: both front wheels, then both rear wheels, L / v later
    (5 %), at the paper's Psi (1 deg) and ~1 m/s (2 %). The measured dynamic energy is a
    fraction of the paper's r (which puts all 50 kg on one spring): measured 0.24 for the
    front wheels; asserted in (0.1, 0.6)."""
    imps = car_step_impacts(ROBOT, height_m=0.06, speed_mps=1.0)
    assert [i.wheel for i in imps] == [
        "front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel"]
    front, rear = imps[:2], imps[2:]
    assert rear[0].time_s - front[0].time_s == pytest.approx(ROBOT.wheelbase_m / 1.0, rel=0.05)
    for i in imps:
        assert i.obstacle == "step" and i.height_m == 0.06
        assert math.degrees(i.psi_rad) == pytest.approx(math.degrees(i.paper_psi_rad), abs=1.0)
        assert i.speed_mps == pytest.approx(1.0, rel=0.06)
        assert i.peak_compression_m > i.static_compression_m > 0
    for i in front:
        assert i.speed_mps == pytest.approx(1.0, rel=0.02)
        assert 0.1 < i.energy_ratio < 0.6
    # Left and right are mirror images (symmetric car, straight approach): 1 %.
    assert front[0].peak_energy_j == pytest.approx(front[1].peak_energy_j, rel=0.01)


def test_full_car_energy_grows_with_speed_and_height() -> None:
    def front_energy(h: float, v: float) -> float:
        return car_step_impacts(ROBOT, height_m=h, speed_mps=v, run_s=0.3)[0].peak_energy_j

    e = {(h, v): front_energy(h, v) for h, v in [(0.06, 0.5), (0.06, 1.0), (0.03, 1.0),
                                                 (0.10, 1.0)]}
    assert e[(0.06, 0.5)] < e[(0.06, 1.0)]
    assert e[(0.03, 1.0)] < e[(0.06, 1.0)] < e[(0.10, 1.0)]


def test_impacts_are_deterministic() -> None:
    a = car_step_impacts(ROBOT, height_m=0.10, speed_mps=0.8, run_s=0.3)
    b = car_step_impacts(ROBOT, height_m=0.10, speed_mps=0.8, run_s=0.3)
    assert a == b and len(a) >= 2


def test_no_impacts_on_flat_ground() -> None:
    with Simulation(None, ROBOT) as sim:
        det = ImpactDetector(ROBOT, objects=sim.static_objects.values(), dt_s=sim.dt_s)
        sim.car.command(1.5, 0.1)
        for _ in range(sim.steps_per_period(2.0)):
            sim.step()
            det.update(sim.time_s, sim.car.wheel_contacts())
        assert det.flush() == [] and det.impacts == []


def test_speed_bump_border_is_the_true_height() -> None:
    """In speed_bump.toml the wheel first meets the bump's 6 cm border: the detector's true H
    (terrain height at the contact, from the world) is the border's, and the measured Psi is
    the paper's for that H (1.5 deg)."""
    scenario = load_scenario(WORLDS_DIR / "speed_bump.toml")
    bump = next(b for b in scenario.world.speed_bumps)
    start_x = bump.x_m - bump.depth_m / 2 - ROBOT.wheelbase_m - 1.0
    with Simulation(scenario, ROBOT, start=(start_x, bump.y_m, 0.0)) as sim:
        det = ImpactDetector(ROBOT, scenario.world, dt_s=sim.dt_s)
        sim.car.command(1.0, 0.0)
        for _ in range(sim.steps_per_period(2.0)):
            sim.step()
            det.update(sim.time_s, sim.car.wheel_contacts())
        imps = det.flush() or det.impacts
    imps = [i for i in det.impacts if i.wheel.startswith("front")]
    assert len(imps) == 2
    for i in imps:
        assert i.obstacle == "speed_bump"
        assert i.height_m == pytest.approx(bump.edge_height_m, abs=0.003)
        assert math.degrees(i.psi_rad) == pytest.approx(math.degrees(i.paper_psi_rad), abs=1.5)
        assert 0 < i.peak_energy_j < i.predicted_j
