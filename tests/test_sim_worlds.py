"""Every shipped scenario loads into the simulator and steps 1 s with the car: no NaN, no drift
of static objects, nothing falls through anything."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.robot import load_robot
from testbed.sim import Simulation
from testbed.sim.static_objects import shape_kind
from testbed.world import (
    WORLDS_DIR,
    build_static_objects,
    list_scenarios,
    load_scenario,
    terrain_height_m,
)

SCENARIOS = list_scenarios(WORLDS_DIR)


def test_worlds_are_shipped() -> None:
    names = {p.stem for p in SCENARIOS}
    assert {"speed_bump", "speed_bump_lane_closed", "curb", "flat"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_world_steps_one_second(path) -> None:
    scenario = load_scenario(path)
    robot = load_robot(scenario.robot_path)
    with Simulation(scenario, robot) as sim:
        # a terrain ground adds the tyres' contact proxies (static bodies named "ground")
        proxies = set() if sim.terrain_contacts is None else set(sim.terrain_contacts.body_ids)
        assert len(set(sim.static_objects) - proxies) == len(build_static_objects(scenario.world))
        s0 = sim.car.state()
        sim.car.command(0.5, 0.0)
        sim.step(sim.steps_per_period(1.0))  # raises SimulationError on NaN
        sim.check_finite()
        s1 = sim.car.state()
        wc = sim.car.wheel_contacts()
        assert sim.static_object_drift_m() == 0.0
    # Did not fall through the ground (or jump): the car's height follows the ground under it
    # (level, or a hill's rise over the way driven) within 1 cm.
    ground = terrain_height_m(scenario.world, np.array([s0.x_m, s1.x_m]),
                              np.array([s0.y_m, s1.y_m]))
    assert abs((s1.z_m - s0.z_m) - (ground[1] - ground[0])) < 0.01
    # Every tyre carries load and is compressed like a spring, not buried: < 2 cm.
    for w in wc.wheels:
        assert w.normal_force_n > 0.0 and 0.0 < w.compression_m < 0.02, w
    assert wc.total_normal_force_n == pytest.approx(robot.mass_kg * 9.81, rel=0.05)
    assert 0.25 < s1.x_m - s0.x_m <= 0.5 + 1e-3  # drove off at <= the commanded 0.5 m/s


def test_world_shapes_are_primitives_or_hulls() -> None:
    """All shipped objects are convex: boxes or hulls, none needs the concave mesh path (whose
    triangle edges kick a rolling soft sphere, see testbed.sim.static_objects). Slabs and
    buildings are boxes, except on a hill: sheared onto its plane (testbed.world.placement),
    a box is a parallelepiped, a hull."""
    from testbed.world.placement import base_planes

    for path in SCENARIOS:
        world = load_scenario(path).world
        on_terrain = base_planes(world)
        for obj in build_static_objects(world):
            kind = shape_kind(obj)
            assert kind in ("box", "hull"), (path.stem, obj.name, kind)
            if (obj.kind in ("ground", "curb", "sidewalk", "building", "wall")
                    and obj.name not in on_terrain):
                assert kind == "box", (path.stem, obj.name)
