"""The simulated car: rest, straight line, steady turn, braking, isolation, error handling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.errors import ConfigError, SimulationError
from testbed.robot import load_robot
from testbed.sim import PhysicsConfig, Simulation

ROBOT = load_robot()


def _run(sim: Simulation, seconds: float) -> None:
    sim.step(sim.steps_per_period(seconds))


def test_zero_input_stays_within_1mm_over_5s() -> None:
    with Simulation(None, ROBOT) as sim:
        s0 = sim.car.state()
        sim.car.command(0.0, 0.0)
        _run(sim, 5.0)
        s1 = sim.car.state()
    moved = math.dist((s0.x_m, s0.y_m, s0.z_m), (s1.x_m, s1.y_m, s1.z_m))
    assert moved < 1e-3
    assert abs(s1.yaw_rad - s0.yaw_rad) < 1e-4


def test_rest_pose_and_lidar_height() -> None:
    """Start pose honoured; lidar at lidar_height_m above ground minus the static compression."""
    with Simulation(None, ROBOT, start=(2.0, -1.0, 0.3)) as sim:
        st = sim.car.state()
        pos, _ = sim.car.lidar_pose()
    assert (st.x_m, st.y_m, st.yaw_rad) == pytest.approx((2.0, -1.0, 0.3), abs=1e-9)
    sink = ROBOT.static_wheel_load_n / ROBOT.tyre_stiffness_n_per_m
    assert pos[2] == pytest.approx(ROBOT.lidar_height_m - sink, abs=1e-6)
    ahead = np.array([math.cos(0.3), math.sin(0.3)]) * ROBOT.lidar_x_m
    assert pos[:2] == pytest.approx(np.array([2.0, -1.0]) + ahead, abs=1e-6)


def test_constant_speed_gives_x_equals_v_t() -> None:
    """x = v t within 2 % once the motors reached the speed (1 s transient skipped)."""
    v = 1.0
    with Simulation(None, ROBOT) as sim:
        sim.car.command(v, 0.0)
        _run(sim, 1.0)
        x0 = sim.car.state().x_m
        _run(sim, 3.0)
        s = sim.car.state()
    assert s.x_m - x0 == pytest.approx(v * 3.0, rel=0.02)
    assert s.speed_mps == pytest.approx(v, rel=0.02)
    assert abs(s.y_m) < 0.01 and abs(s.yaw_rad) < 0.005


def _fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    # Algebraic least squares: x^2 + y^2 + D x + E y + F = 0.
    a = np.column_stack([xy[:, 0], xy[:, 1], np.ones(len(xy))])
    b = -(xy[:, 0] ** 2 + xy[:, 1] ** 2)
    d, e, f = np.linalg.lstsq(a, b, rcond=None)[0]
    centre = np.array([-d / 2, -e / 2])
    return centre, float(math.sqrt(centre @ centre - f))


@pytest.mark.parametrize("delta_deg", [8.0, -11.0])
def test_steady_low_speed_turn_radius(delta_deg: float) -> None:
    """Radius of the rear-axle centre's circle = L / tan(delta) within 5 % (0.6 m/s)."""
    delta = math.radians(delta_deg)
    with Simulation(None, ROBOT) as sim:
        sim.car.command(0.6, delta)
        _run(sim, 1.5)
        pts = []
        for _ in range(30):
            _run(sim, 0.2)
            s = sim.car.state()
            pts.append((s.x_m, s.y_m))
        assert s.steer_rad == pytest.approx(delta, abs=1e-3)  # joints realise true Ackermann
    centre, radius = _fit_circle(np.array(pts))
    expected = ROBOT.wheelbase_m / math.tan(abs(delta))
    assert radius == pytest.approx(expected, rel=0.05)
    assert math.copysign(1.0, centre[1]) == math.copysign(1.0, delta)  # left turn: centre left


def test_braking_from_full_speed_stops() -> None:
    with Simulation(None, ROBOT) as sim:
        sim.car.command(1.5, 0.0)
        _run(sim, 2.0)
        s_fast = sim.car.state()
        assert s_fast.speed_mps == pytest.approx(1.5, rel=0.02)
        sim.car.brake()
        _run(sim, 2.0)
        s_stop = sim.car.state()
        _run(sim, 0.5)
        s_later = sim.car.state()
    assert abs(s_stop.speed_mps) < 0.01
    assert math.dist((s_stop.x_m, s_stop.y_m), (s_later.x_m, s_later.y_m)) < 1e-3
    # Stopping distance is positive and below v^2 / (2 * 1 m/s^2): decelerates > 1 m/s^2.
    assert 0.0 < s_stop.x_m - s_fast.x_m < 1.5**2 / 2


def test_two_simulations_do_not_influence_each_other() -> None:
    """Interleaving another simulation (other commands) leaves a run bit-identical."""
    def drive(sim: Simulation) -> None:
        sim.car.command(1.0, 0.1)

    with Simulation(None, ROBOT) as alone:
        drive(alone)
        _run(alone, 1.0)
        ref = alone.car.state()
    with Simulation(None, ROBOT) as a, Simulation(None, ROBOT, start=(1, 1, 1)) as b:
        assert a.client is not b.client
        drive(a)
        b.car.command(1.5, -0.2)
        for _ in range(a.steps_per_period(1.0)):
            a.step()
            b.step(3)
        got = a.car.state()
        other = b.car.state()
    assert got == ref
    assert other.x_m != got.x_m


def test_steps_per_period() -> None:
    with Simulation(None, ROBOT, PhysicsConfig(timestep_s=1 / 2000)) as sim:
        assert sim.steps_per_period(0.1) == 200
        assert sim.steps_per_period(0.05) == 100
        for bad in (0.00075, 0.1003, 0.0, -0.1, math.nan):
            with pytest.raises(ConfigError, match="period_s"):
                sim.steps_per_period(bad)
        assert sim.time_s == 0.0
        sim.step(200)
        assert sim.time_s == pytest.approx(0.1, abs=1e-15)


def test_nan_state_raises_simulation_error() -> None:
    with Simulation(None, ROBOT) as sim:
        sim.client.resetBaseVelocity(sim.car.body_id, [math.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
        with pytest.raises(SimulationError, match="non-finite"):
            sim.step(10)


def test_non_finite_command_raises() -> None:
    with Simulation(None, ROBOT) as sim, pytest.raises(SimulationError):
        sim.car.command(math.inf, 0.0)


def test_commands_are_clipped_to_limits() -> None:
    with Simulation(None, ROBOT) as sim:
        sim.car.command(5.0, 1.0)
        assert sim.car.speed_cmd_mps == ROBOT.max_speed_mps
        assert sim.car.steer_cmd_rad == ROBOT.max_steer_rad


def test_physics_config_rejects_coarse_step() -> None:
    with pytest.raises(ConfigError, match="timestep_s"):
        PhysicsConfig(timestep_s=1 / 240)


def test_stale_urdf_is_refused(tmp_path) -> None:
    toml = tmp_path / "car.toml"
    toml.write_text(ROBOT.source_path.read_text().replace("mass_kg = 50.0", "mass_kg = 55.0"))
    (tmp_path / "ackermann_car.urdf").write_text(ROBOT.urdf_path.read_text())
    with pytest.raises(ConfigError, match="URDF differs"):
        Simulation(None, load_robot(toml))


def test_collision_reports_forbidden_contacts_only() -> None:
    """Driving over a curb-like step is not a collision; driving into a wall is."""
    from testbed.sim.rigs import box_object

    step = box_object("kerb", "curb", (2.0, -5.0, -0.05), (7.0, 5.0, 0.06))
    wall = box_object("wall", "wall", (1.5, -5.0, 0.0), (1.7, 5.0, 2.0))
    with Simulation(None, ROBOT, extra_objects=[step]) as sim:
        sim.car.command(1.0, 0.0)
        for _ in range(sim.steps_per_period(3.0)):
            sim.step()
            assert sim.collision() is None
        assert sim.car.state().x_m > 2.0
    with Simulation(None, ROBOT, extra_objects=[wall]) as sim:
        sim.car.command(1.0, 0.0)
        hit = None
        for _ in range(sim.steps_per_period(2.0)):
            sim.step()
            sim.car.wheel_contacts()
            hit = sim.collision()
            if hit:
                break
    assert hit is not None and "wall" in hit and "front" in hit
