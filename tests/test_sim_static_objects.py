"""How static meshes are represented in Bullet, measured with the spherical tyre."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from testbed.robot import load_robot
from testbed.robot.config import GRAVITY_MPS2
from testbed.sim.physics import PhysicsConfig
from testbed.sim.rigs import WheelRig, box_object
from testbed.sim.static_objects import (
    HULL_MARGIN_M,
    load_static_objects,
    shape_kind,
    shrunk_hull_vertices,
)
from testbed.world import StaticObject

ROBOT = load_robot()


def _rest_on(kind: str, *, roll_speed: float = 0.0, seconds: float = 0.5):
    """A wheel under m g / 4 resting (or rolling) on a 4 m slab loaded as ``kind``."""
    import pybullet as p

    mesh = trimesh.creation.box(extents=(4.0, 4.0, 0.1))
    mesh.apply_translation((1.0, 0.37, -0.05))
    if kind == "concave":
        mesh = mesh.subdivide()  # a non-box mesh: forces the hull or concave path
    obj = StaticObject("slab", "sidewalk", True, 0.0, mesh)
    load = ROBOT.static_wheel_load_n
    with WheelRig(ROBOT, payload_kg=load / GRAVITY_MPS2, planar=True, gravity=True) as rig:
        c = rig.client
        c.removeBody(rig.ids["ground"])
        if kind == "concave":
            flags = p.GEOM_FORCE_CONCAVE_TRIMESH | p.GEOM_CONCAVE_INTERNAL_EDGE
            col = c.createCollisionShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(),
                                         indices=mesh.faces.ravel().tolist(), flags=flags)
            slab = c.createMultiBody(0.0, col)
        else:
            slab = next(iter(load_static_objects(c, [obj], friction=1.0)))
            assert shape_kind(obj) == kind
        k = ROBOT.tyre_stiffness_n_per_m
        c.resetJointState(rig.body, 0, -0.8, roll_speed)
        c.resetJointState(rig.body, 1, ROBOT.wheel_radius_m - load / k)
        c.resetJointState(rig.body, 2, 0.0, roll_speed / ROBOT.wheel_radius_m)
        forces, pens = [], []
        for _ in range(round(seconds / rig.dt_s)):
            c.stepSimulation()
            pts = [cp for cp in c.getContactPoints(rig.body, slab, rig.wheel_link) if cp[8] < 0]
            forces.append(sum(cp[9] for cp in pts))
            pens.append(max((-cp[8] for cp in pts), default=0.0))
    return np.array(forces), np.array(pens), load


def test_box_mesh_becomes_box_primitive_exact() -> None:
    """Rolling at 1 m/s over a box: force = load to 0.1 %, compression = F / k_r to 0.1 %."""
    f, pen, load = _rest_on("box", roll_speed=1.0, seconds=1.5)
    assert np.allclose(f[100:], load, rtol=1e-3)
    assert pen[-1] == pytest.approx(f[-1] / ROBOT.tyre_stiffness_n_per_m, rel=1e-3)


def test_hull_margin_is_compensated() -> None:
    """A convex non-box mesh becomes a hull shrunk by Bullet's 1 mm margin: the wheel rests at
    the mesh's surface (compression = F / k_r within 2 %)."""
    mesh = trimesh.creation.cylinder(radius=2.0, height=0.1, sections=12)
    mesh.apply_translation((0.0, 0.0, -0.05))
    obj = StaticObject("disc", "sidewalk", True, 0.0, mesh)
    assert shape_kind(obj) == "hull"
    verts = shrunk_hull_vertices(mesh, HULL_MARGIN_M)
    assert verts[:, 2].max() == pytest.approx(-HULL_MARGIN_M, abs=1e-9)
    load = ROBOT.static_wheel_load_n
    with WheelRig(ROBOT, payload_kg=load / GRAVITY_MPS2, planar=False, gravity=True) as rig:
        c = rig.client
        c.removeBody(rig.ids["ground"])
        disc = next(iter(load_static_objects(c, [obj], friction=1.0)))
        # Start where the mesh surface (z = 0) puts the equilibrium; a 1 mm error would ring.
        c.resetJointState(rig.body, 0, ROBOT.wheel_radius_m - load / ROBOT.tyre_stiffness_n_per_m)
        for _ in range(2000):
            c.stepSimulation()
        pts = [cp for cp in c.getContactPoints(rig.body, disc, rig.wheel_link) if cp[8] < 0]
        z = c.getLinkState(rig.body, rig.wheel_link)[0][2]
    force = sum(cp[9] for cp in pts)
    assert force == pytest.approx(load, rel=0.005)
    sink = ROBOT.wheel_radius_m - z  # wheel centre below R = compression against z = 0
    assert sink == pytest.approx(load / ROBOT.tyre_stiffness_n_per_m, rel=0.02)


def test_concave_mesh_edges_kick_a_rolling_sphere() -> None:
    """Documents why convex shapes are preferred: on a subdivided concave mesh the rolling
    wheel's force leaves +-10 % of the load when crossing triangle edges (measured up to
    +-50 %), while the box primitive stays within 0.1 % (test above). If Bullet ever fixes
    this, this test fails and the concave path can be trusted."""
    f, _, load = _rest_on("concave", roll_speed=1.0, seconds=1.5)
    assert np.max(np.abs(f[100:] - load)) > 0.1 * load


def test_duplicate_names_rejected() -> None:
    from testbed.errors import ConfigError

    a = box_object("same", "wall", (0, 0, 0), (1, 1, 1))
    b = box_object("same", "wall", (2, 0, 0), (3, 1, 1))
    rig = WheelRig(ROBOT, PhysicsConfig(), payload_kg=20.0, planar=False, gravity=False)
    with rig, pytest.raises(ConfigError, match="duplicate"):
        load_static_objects(rig.client, [a, b], friction=1.0)
