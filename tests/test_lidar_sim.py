"""The lidar on the simulated car: pose from the URDF lidar link, no returns on the car, and the
PyBullet reference against Embree on the simulation's own world shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from testbed.robot import load_robot
from testbed.sensors import VLP16, EmbreeRayBackend, LidarSensor, PyBulletRayBackend
from testbed.sim import Simulation
from testbed.world import WORLDS_DIR, build_static_objects, load_scenario


@pytest.fixture(scope="module")
def sim_and_scene():
    sc = load_scenario(WORLDS_DIR / "speed_bump.toml")
    sim = Simulation(sc, load_robot(sc.robot_path))
    sim.step(200)  # let the tyres settle
    yield sim, sc, build_static_objects(sc.world)
    sim.close()


def _car_aabb(sim) -> tuple[np.ndarray, np.ndarray]:
    c, body = sim.client, sim.car.body_id
    boxes = [c.getAABB(body, link) for link in range(-1, c.getNumJoints(body))]
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return lo, hi


def test_lidar_from_the_car_sees_the_world_not_the_car(sim_and_scene) -> None:
    """From the URDF lidar link: the pose is ~1 m above the road, 0.45 m ahead of the rear axle;
    no return lies inside the car's bounding box (+2 cm); the returns lie on the world's
    surfaces within 5 mm (Bullet's ray test on the simulation's box and hull shapes is
    accurate to a few millimetres, see test_embree_vs_simulation below)."""
    sim, _, objects = sim_and_scene
    pos, quat = sim.car.lidar_pose()
    state = sim.car.state()
    assert pos[2] == pytest.approx(1.0, abs=0.01)
    assert pos[0] - state.x_m == pytest.approx(0.45, abs=0.01)
    sensor = LidarSensor(VLP16, PyBulletRayBackend(sim.client, ignore_body_ids=[sim.car.body_id]),
                         rng=np.random.default_rng(0))
    cloud = sensor.scan(pos, quat, sim.time_s)
    assert len(cloud) > 20000 and cloud.time_s == sim.time_s
    lo, hi = _car_aabb(sim)
    inside = np.all((cloud.points_world > lo - 0.02) & (cloud.points_world < hi + 0.02), axis=1)
    assert not inside.any()
    scene = trimesh.util.concatenate([o.mesh for o in objects])
    sample = cloud.points_world[np.random.default_rng(1).choice(len(cloud), 400, replace=False)]
    assert _distance_to_mesh(sample, scene).max() < 5e-3


def _distance_to_mesh(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Brute-force distance (k,) from each point to the nearest triangle (no rtree needed)."""
    tri = mesh.triangles
    out = np.empty(len(points))
    for i, p in enumerate(points):  # a few hundred test points, each against all triangles
        closest = trimesh.triangles.closest_point(tri, np.broadcast_to(p, (len(tri), 3)))
        out[i] = np.linalg.norm(closest - p, axis=1).min()
    return out


def test_embree_vs_simulation_pybullet(sim_and_scene) -> None:
    """Embree on the scenario meshes vs rayTestBatch in the simulation (boxes and convex hulls
    chosen by the simulation, plus the car), from 7 m in front of the car looking back at it:
    rays blocked by the car return nothing with PyBullet (and are the only PyBullet misses that
    Embree hits, apart from edge-grazing rays); >= 99.9 % of the rays agree on hit/miss and
    >= 99.9 % of the common hits agree within 1 cm (measured: 100 % and 99.97 %)."""
    sim, _, objects = sim_and_scene
    em = EmbreeRayBackend(objects)
    pb = PyBulletRayBackend(sim.client, ignore_body_ids=[sim.car.body_id])
    sensor = LidarSensor(VLP16, em, rng=np.random.default_rng(0))
    starts, dirs = sensor.rays(np.array([7.5, -1.5, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    reach = VLP16.max_range_m - VLP16.min_range_m
    h_pb, d_pb = pb.cast(starts, dirs, reach)
    h_em, d_em = em.cast(starts, dirs, reach)
    ids, _ = pb.raw_cast(starts.astype(float), starts + dirs * reach)
    blocked = ids == sim.car.body_id
    assert blocked.sum() > 20 and not h_pb[blocked].any()
    free = ~blocked
    assert (h_pb[free] == h_em[free]).mean() >= 0.999
    both = h_pb & h_em
    assert (np.abs(d_pb[both] - d_em[both]) < 0.01).mean() >= 0.999
