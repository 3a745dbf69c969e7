"""Terrain grounds in the physics (testbed/sim/terrain_contact.py): the heightfield's triangles
are the mesh's (rays against the exact height function), the tyre-contact kernel against its
Python reference and closed forms, and the car on a flat heightfield, a 10 deg slope and rough
ground against the flat ground box.

Measured when this was written (car at rest, then at 1 m/s, forces over 1.5-4 s): the plane
box: std 0 / 0.47-0.57 N, max deviation 0 / 2.3-3.5 N per wheel; the flat heightfield: the
same to 0.01 N; the 10 deg slope: 0.17 / 0.5 N, 0.75 / 3.1 N; no impacts, no collision. The
raw heightfield (wheels on its triangles, the single-wheel rig at 1 m/s): std 15-57 N, up to
230 N on a 122.6 N load.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from testbed.robot.config import load_robot
from testbed.sim.simulation import Simulation
from testbed.sim.terrain_contact_kernels import OUT_COLUMNS, sphere_contacts, surface_height
from testbed.world import load_scenario, terrain_height_m
from testbed.world.schema import TerrainConfig, TerrainLayer

WORLDS = Path(__file__).resolve().parent / "worlds"


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path / "cache"))


def _scenario(terrain: TerrainConfig | None):
    base = load_scenario(WORLDS / "terrain_slope.toml")
    return dataclasses.replace(base, world=dataclasses.replace(base.world, terrain=terrain))


def _robot():
    return load_robot(load_scenario(WORLDS / "terrain_slope.toml").robot_path)


def test_heightfield_rays_agree_with_the_height_function_to_1mm() -> None:
    terrain = TerrainConfig(generator="rough", amplitude_m=0.02, wavelength_m=0.5, seed=2,
                            resolution_m=0.07,
                            layers=(TerrainLayer(generator="potholes", count=6, depth_m=0.08),
                                    TerrainLayer(generator="slope", grade_deg=3.0,
                                                 direction_rad=0.4)))
    sc = _scenario(terrain)
    with Simulation(sc, _robot()) as sim:
        rng = np.random.default_rng(0)
        n = 4000
        x = rng.uniform(3.0, 34.9, n)  # away from the car at the origin
        y = rng.uniform(-5.9, 5.9, n)
        res = sim.client.rayTestBatch(np.column_stack([x, y, np.full(n, 5.0)]).tolist(),
                                      np.column_stack([x, y, np.full(n, -5.0)]).tolist())
        ground = {b for b, o in sim.static_objects.items() if o.kind == "ground"}
        assert all(r[0] in ground for r in res)
        z = np.array([r[3][2] for r in res])
    err = np.abs(z - terrain_height_m(sc.world, x, y))
    assert err.max() < 1e-3, err.max()
    assert np.ptp(z) > 0.2  # relief was sampled


def _random_case(rng: np.random.Generator) -> tuple:
    h = rng.normal(0.0, 0.03, (12, 14))
    h[4:8, 5:9] -= 0.07  # a hole with steep walls
    h.flags.writeable = False
    x0, y0, dx, dy = -0.3, 0.2, 0.05, 0.06
    cx = rng.uniform(x0, x0 + 13 * dx)
    cy = rng.uniform(y0, y0 + 11 * dy)
    cz = surface_height(h, x0, y0, dx, dy, cx, cy) + rng.uniform(0.15, 0.27)
    return h, x0, y0, dx, dy, cx, cy, cz


def test_contact_kernel_equals_its_python_reference() -> None:
    rng = np.random.default_rng(1)
    counts = set()
    for _ in range(300):
        args = _random_case(rng)
        a = np.full((3, len(OUT_COLUMNS)), np.nan)
        b = a.copy()
        na = sphere_contacts(*args, 0.25, 0.005, a)
        nb = sphere_contacts.py_func(*args, 0.25, 0.005, b)
        # same contacts; the floats agree to rounding (LLVM may fuse multiply-adds)
        assert na == nb and np.allclose(a[:na], b[:nb], rtol=0.0, atol=1e-12)
        counts.add(na)
    assert {0, 1, 2} <= counts  # airborne, one region and two were all tried


@pytest.mark.parametrize("xy", [(1.0, 1.0), (1.0123, 1.0), (1.02, 1.0201), (1.0, 1.025),
                                (1.0001, 1.0000004)])
def test_flat_grid_gives_one_contact_with_the_true_penetration(xy) -> None:
    h = np.zeros((41, 41))
    out = np.empty((3, len(OUT_COLUMNS)))
    n = sphere_contacts(h, 0.0, 0.0, 0.05, 0.05, *xy, 0.249, 0.25, 0.005, out)
    assert n == 1
    assert out[0, 7] == pytest.approx(0.001, abs=1e-12)
    assert np.allclose(out[0, :6], [*xy, 0.0, 0.0, 0.0, 1.0], atol=1e-12)


def test_slight_concave_fold_adds_no_second_load() -> None:
    # a V of 1 deg faces: with the centre above the fold both faces are within reach; the
    # shallower minimum adds only its dip below the fold, at most d (1 / cos(1 deg) - 1)
    # (38 um, 5.7 N), not its whole penetration (1 mm)
    x = np.arange(41) * 0.05
    h = np.tile(np.abs(x - 1.0) * math.tan(math.radians(1.0)), (41, 1))
    out = np.empty((3, len(OUT_COLUMNS)))
    for cx in (0.998, 1.0, 1.003):
        n = sphere_contacts(h, 0.0, 0.0, 0.05, 0.05, cx, 1.0, 0.249, 0.25, 0.005, out)
        assert out[0, 7] == pytest.approx(0.25 - out[0, 6])
        bound = out[0, 6] * (1.0 / math.cos(math.radians(1.0)) - 1.0)
        assert n == 1 or out[1:n, 7].max() <= bound + 1e-12


def test_a_step_down_gives_the_rim_edge_and_the_floor() -> None:
    # floor 5 cm below a rim along x = 1 (one 5 cm cell of wall): a sphere resting over the
    # wall touches the rim's edge and the floor, two separate regions
    x = np.arange(41) * 0.05
    h = np.tile(np.where(x > 1.0, -0.05, 0.0), (41, 1))
    out = np.empty((3, len(OUT_COLUMNS)))
    cx, cz = 1.1, 0.195
    n = sphere_contacts(h, 0.0, 0.0, 0.05, 0.05, cx, 1.0, cz, 0.25, 0.005, out)
    assert n == 2
    rim = math.hypot(cx - 1.0, cz)
    pts = sorted(out[:n].tolist(), key=lambda r: r[0])
    assert pts[0][:3] == pytest.approx([1.0, 1.0, 0.0]) and pts[0][7] == pytest.approx(0.25 - rim)
    assert pts[1][:3] == pytest.approx([cx, 1.0, -0.05]) and pts[1][7] == pytest.approx(
        0.25 - (cz + 0.05))


def _drive(sc, speed: float, duration_s: float = 4.0, skip_s: float = 1.5):
    with Simulation(sc, _robot()) as sim:
        det = sim.impact_detector()
        sim.car.command(speed, 0.0)
        forces, speeds, collision = [], [], None
        for _ in range(sim.steps_per_period(duration_s)):
            sim.step()
            wc = sim.car.wheel_contacts()
            det.update(sim.time_s, wc)
            forces.append([w.normal_force_n for w in wc.wheels])
            speeds.append(sim.car.state().speed_mps)
            collision = collision or sim.collision()
        det.flush()
        f = np.asarray(forces)[sim.steps_per_period(skip_s):]
        v = np.asarray(speeds)[sim.steps_per_period(skip_s):]
        return f, v, det.impacts, collision


@pytest.mark.parametrize("speed", [0.0, 1.0])
def test_flat_heightfield_ripple_and_impacts_within_the_plane(speed: float) -> None:
    plane = _drive(_scenario(None), speed)
    field = _drive(_scenario(TerrainConfig(generator="slope", grade_deg=0.0)), speed)
    for _, _, impacts, collision in (plane, field):
        assert impacts == [] and collision is None
    tol_n = 0.05  # the two agree to 0.01 N when measured
    assert np.all(field[0].std(axis=0) <= plane[0].std(axis=0) + tol_n)
    dev = [np.abs(f - f.mean(axis=0)).max(axis=0) for f in (plane[0], field[0])]
    assert np.all(dev[1] <= dev[0] + tol_n)
    assert np.allclose(field[0].mean(axis=0), plane[0].mean(axis=0), atol=tol_n)


def test_car_on_a_10_deg_slope_holds_its_load_and_speed() -> None:
    robot = _robot()
    theta = math.radians(10.0)
    for speed in (0.0, 1.0):
        f, v, impacts, collision = _drive(_scenario(TerrainConfig(generator="slope",
                                                                  grade_deg=10.0)), speed)
        assert impacts == [] and collision is None
        # normal load: m g cos(theta), the downhill (rear) axle carrying more
        total = f.sum(axis=1)
        assert total.mean() == pytest.approx(robot.mass_kg * 9.81 * math.cos(theta), rel=2e-3)
        front, rear = f[:, :2].mean(), f[:, 2:].mean()
        assert rear > front
        assert f.std(axis=0).max() < 1.0  # ripple (the plane: 0.57 N at 1 m/s)
        assert abs(v.mean() - speed) < 0.01 * max(speed, 1.0)


def test_car_rolls_over_rough_ground_without_collision_or_impact() -> None:
    f, v, impacts, collision = _drive(_scenario(TerrainConfig(
        generator="rough", amplitude_m=0.02, wavelength_m=1.0, seed=1)), 1.0)
    assert impacts == [] and collision is None
    assert abs(v.mean() - 1.0) < 0.02
    assert f.min() >= 0.0
