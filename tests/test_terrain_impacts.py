"""Wheel impacts on terrain features (testbed/sim/impacts.py): the detector's rule on synthetic
contacts, the car's kinematics rule, and the car driven into a pothole, a narrow pothole and a
rock built in code with the terrain generators.

Measured when this was written (the car at 0.3 m/s, the right wheels over the middle of an
8 cm deep pothole 0.6 m across): the front right wheel reaches the bottom and meets the far rim
with H = 8.07 cm (the depth plus its 0.7 mm static compression), Psi 42.7 deg (paper 42.6),
0.69 J against the paper's 1.14 J; at 1 m/s it only drops 3.5 cm before meeting the rim. An
8 cm rock (3 grid cells across) is met at its top node: H = 7.6 cm at 1 m/s.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from testbed.robot import load_robot
from testbed.robot.config import DEFAULT_ROBOT_PATH
from testbed.sim import Simulation
from testbed.sim.car import Car, ObjectContact, WheelContact, WheelContacts
from testbed.sim.impacts import (
    TERRAIN_OBSTACLE,
    ImpactDetector,
    paper_energy_j,
    paper_psi_rad,
)
from testbed.world import Pose2D, RunSettings, Scenario, WorldConfig
from testbed.world.schema import TerrainConfig, TerrainLayer
from testbed.world.terrain import TerrainFeature, grid_heights, terrain_of

ROBOT = load_robot()
R = ROBOT.wheel_radius_m
#: The right wheels' line (the car starts at the origin heading +x).
LINE_Y = -ROBOT.track_m / 2


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TESTBED_CACHE_DIR", str(tmp_path / "cache"))


# --- the detector's rule on synthetic contacts --------------------------------------------------
class _FakeGround:
    """A ground object whose terrain has a plane base surface of normal ``normal`` and one
    pothole of radius 0.3 m at the origin (what the detector reads of a Terrain)."""

    name = "ground"
    kind = "ground"
    traversable = True
    height_m = 0.0

    def __init__(self, normal: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> None:
        self.terrain = self
        self._n = normal
        self.hole = TerrainFeature("pothole_0", "pothole", 0.0, 0.0, 0.6, -0.08)

    def base_normal(self, x: float, y: float) -> tuple[float, float, float]:
        return self._n

    def feature_at(self, x: float, y: float) -> TerrainFeature | None:
        return self.hole if math.hypot(x, y) <= 0.35 else None


def _wheel(contacts: list[ObjectContact], centre: tuple[float, float, float],
           velocity: tuple[float, float, float] | None) -> WheelContacts:
    force = sum(o.normal_force_n for o in contacts)
    pen = max((o.compression_m for o in contacts), default=0.0)
    wheel = WheelContact("front_right_wheel", force, pen, 0.0, "ground", tuple(contacts),
                         None if velocity is None else centre, velocity)
    return WheelContacts(0.0, (wheel,))


def _ground(point: tuple[float, float, float], normal: tuple[float, float, float],
            pen: float, body: int = 7) -> ObjectContact:
    k = 150_000.0
    return ObjectContact("ground", body, k * pen, pen, 0.5 * k * pen * pen, normal, point, 1)


def _run(det: ImpactDetector, frames: list[WheelContacts]) -> list:
    for i, f in enumerate(frames):
        det.update((i + 1) * 0.0005, f)
    det.flush()
    return det.impacts


def _far_rim_frames(speed: float, n_pen: int = 6) -> list[WheelContacts]:
    """A wheel on the floor of a hole 8 cm deep (floor contact below its centre) touching the
    rim edge at (0.3, 0, 0) ahead of it, moving at ``speed`` along x; the rim's normal points
    from the edge to the wheel's centre."""
    h = 0.08
    cz = -h + R - 0.0008  # on the floor with 0.8 mm static compression
    cx = 0.3 - math.sqrt(R * R - cz * cz)
    nx, nz = (cx - 0.3) / R, cz / R
    floor = _ground((cx, 0.0, -h), (0.0, 0.0, 1.0), 0.0008, body=8)
    frames = [_wheel([floor], (cx, 0.0, cz), (speed, 0.0, 0.0))] * 40
    for k in range(n_pen):
        pen = 0.0005 * (k + 1)
        rim = _ground((0.3, 0.0, 0.0), (nx, 0.0, nz), pen)
        frames.append(_wheel([floor, rim], (cx, 0.0, cz), (speed, 0.0, 0.0)))
    return frames + [_wheel([floor], (cx, 0.0, cz), None)] * 60


def test_a_far_rim_opposing_the_motion_is_an_impact_named_after_its_feature() -> None:
    det = ImpactDetector(ROBOT, objects=[_FakeGround()], dt_s=0.0005)
    imps = _run(det, _far_rim_frames(0.5))
    assert len(imps) == 1
    imp = imps[0]
    assert imp.obstacle == "pothole_0" and imp.wheel == "front_right_wheel"
    # H = the rim's height above the wheel's lowest point (the depth + the static compression)
    assert imp.height_m == pytest.approx(0.08 + 0.0008, abs=1e-12)
    assert imp.psi_rad == pytest.approx(paper_psi_rad(imp.height_m, R), abs=1e-9)
    assert imp.speed_mps == 0.5
    assert imp.predicted_j == pytest.approx(paper_energy_j(0.5, 0.0808, ROBOT), rel=1e-12)
    assert imp.peak_compression_m == pytest.approx(0.003, abs=1e-12)  # the rim's, not the floor's


def test_the_near_rim_and_a_contact_along_the_base_are_no_impacts() -> None:
    # the same contact geometry with the wheel moving away from the rim: the near rim
    det = ImpactDetector(ROBOT, objects=[_FakeGround()], dt_s=0.0005)
    assert _run(det, _far_rim_frames(-0.5)) == []
    # a 10 deg base slope: a contact normal along the base normal is the ground, whatever its
    # tilt from vertical
    t = math.radians(10.0)
    n = (-math.sin(t), 0.0, math.cos(t))
    det = ImpactDetector(ROBOT, objects=[_FakeGround(n)], dt_s=0.0005)
    frames = [_wheel([_ground((1.0, 0.0, 0.17), n, 0.0008, body=8 + (i % 2))],
                     (1.0 - R * n[0], 0.0, 0.17 + R * n[2]), (math.cos(t), 0.0, math.sin(t)))
              for i in range(200)]
    assert _run(det, frames) == []


def test_a_tilted_contact_where_no_feature_is_is_named_terrain() -> None:
    det = ImpactDetector(ROBOT, objects=[_FakeGround()], dt_s=0.0005)
    floor = _ground((2.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.0008)
    bump = _ground((2.1, 0.0, 0.02), (-0.8, 0.0, 0.6), 0.001, body=9)
    imps = _run(det, [_wheel([floor, bump], (2.0, 0.0, R), (0.5, 0.0, 0.0))] * 10)
    assert [i.obstacle for i in imps] == [TERRAIN_OBSTACLE]


def test_without_kinematics_no_terrain_impact_opens() -> None:
    det = ImpactDetector(ROBOT, objects=[_FakeGround()], dt_s=0.0005)
    frames = [_wheel(list(f.wheels[0].objects), (0.0, 0.0, 0.0), None)
              for f in _far_rim_frames(0.5)]
    assert _run(det, frames) == []


def test_the_cars_kinematics_rule_on_terrain() -> None:
    """Kinematics on a step where a wheel has two contact regions or one after none."""
    car = Car.__new__(Car)  # only the rule's state
    car.ground_body_ids = frozenset({1, 10, 11, 12})
    car.terrain_body_ids = frozenset({10, 11, 12})
    car._regions = {}

    def pt(link: int, body: int, dist: float = -1e-3) -> tuple:
        return (0, 0, body, link, -1, (0, 0, 0), (0, 0, 0), (0, 0, 1), dist, 100.0)

    assert car._terrain_needs_kinematics((pt(2, 10),))  # a new contact (from none)
    assert not car._terrain_needs_kinematics((pt(2, 11),))  # one region rolling on
    assert car._terrain_needs_kinematics((pt(2, 11), pt(2, 12)))  # two regions
    assert not car._terrain_needs_kinematics((pt(2, 10), pt(2, 11, dist=1e-4)))  # not touching
    assert car._terrain_needs_kinematics((pt(2, 10), pt(5, 3)))  # a non-ground body


# --- the car on terrain built in code -----------------------------------------------------------
def _scenario(terrain: TerrainConfig, x_max_m: float = 5.0) -> Scenario:
    world = WorldConfig(x_min_m=-2.0, x_max_m=x_max_m, y_min_m=-2.0, y_max_m=2.0,
                        terrain=terrain)
    end = (x_max_m - 0.5, 0.0)
    return Scenario(name="terrain_impacts", description="", source_path=Path("<test>"),
                    world=world, robot_path=DEFAULT_ROBOT_PATH, start=Pose2D(0.0, 0.0, 0.0),
                    reference_xy=((0.0, 0.0), end), goal_xy=end, goal_tolerance_m=0.5,
                    run=RunSettings(seed=0))


def _pothole(depth_m: float, diameter_m: float, x_m: float = 2.0) -> TerrainConfig:
    """One pothole centred within 1 mm of (x_m, LINE_Y): its area is 2 mm wider than it."""
    r = diameter_m / 2 + 0.001
    return TerrainConfig(generator="potholes", depth_m=depth_m, diameter_m=diameter_m, count=1,
                         area_xy_m=(x_m - r, LINE_Y - r, x_m + r, LINE_Y + r))


def _drive(sc: Scenario, speed_mps: float, duration_s: float) -> tuple[list, int, int]:
    """Impacts, steps with kinematics, steps."""
    with Simulation(sc, ROBOT) as sim:
        det = sim.impact_detector()
        sim.car.command(speed_mps, 0.0)
        kin = 0
        for _ in range(sim.steps_per_period(duration_s)):
            sim.step()
            wc = sim.car.wheel_contacts()
            kin += wc.wheels[0].center_velocity_mps is not None
            det.update(sim.time_s, wc)
        assert sim.collision() is None
        det.flush()
        return list(det.impacts), kin, sim.steps


def test_a_wheel_reaching_a_potholes_floor_meets_its_far_rim_as_a_step_of_its_depth() -> None:
    depth = 0.08  # deeper than H_safe = 5 cm
    sc = _scenario(_pothole(depth, 0.6))
    hole, = terrain_of(sc.world).features
    imps, kin, steps = _drive(sc, 0.3, 7.0)  # the front axle is past the hole
    assert kin < 0.05 * steps  # the kinematics only where a contact region appears
    assert imps and all(i.wheel == "front_right_wheel" for i in imps)  # left wheels: flat
    first = imps[0]
    assert first.obstacle == hole.name == "pothole_0"
    # at the far rim (one 5 cm grid cell), none at the near rim
    assert first.contact_point_m[0] == pytest.approx(hole.x_m + 0.3, abs=0.05)
    assert all(i.contact_point_m[0] > hole.x_m for i in imps)
    # H = the depth plus the wheel's static compression on the floor (0.8 mm): 2 mm
    assert first.height_m == pytest.approx(depth, abs=0.002)
    assert math.degrees(first.psi_rad) == pytest.approx(math.degrees(first.paper_psi_rad),
                                                        abs=1.0)
    assert first.speed_mps == pytest.approx(0.3, rel=0.05)
    assert first.predicted_j == pytest.approx(paper_energy_j(first.speed_mps, first.height_m,
                                                             ROBOT), rel=1e-12)
    # the paper's model is conservative here (measured 0.69 J of 1.14 J)
    assert 0.0 < first.peak_energy_j < first.predicted_j


def test_a_wheel_over_a_narrow_pothole_meets_the_far_rim_at_its_sag() -> None:
    """A hole 0.25 m across (half the wheel's diameter) is bridged: the wheel meets the far
    rim at most the sag of a sphere resting on the rim, R - sqrt(R^2 - (D/2)^2) = 3.35 cm,
    plus one grid cell's widening of the hole (the rim is where the nodes stop)."""
    sc = _scenario(_pothole(0.08, 0.25))
    imps, _, _ = _drive(sc, 1.0, 2.6)
    front = [i for i in imps if i.wheel == "front_right_wheel"]
    assert front and front[0].obstacle == "pothole_0"
    widened = 0.25 / 2 + 0.05
    sag = R - math.sqrt(R * R - widened * widened)
    assert 0.005 < front[0].height_m < sag < 0.08


def test_a_wheel_meets_a_rock_at_its_top_node() -> None:
    """A rock of 8 cm (the rocks generator with its mean and maximum height both 8 cm, the seed
    picked for a rock at the maximum) is 3 grid nodes across: the wheel meets its top node, H
    within 6 mm of the rock's highest node (the node is below the dome's crest)."""
    height = 0.08
    for seed in range(32):
        terrain = TerrainConfig(generator="rocks", seed=seed, density_per_m2=100.0,
                                rock_height_mean_m=height, rock_height_max_m=height,
                                area_xy_m=(1.95, LINE_Y - 0.05, 2.05, LINE_Y + 0.05))
        grid = grid_heights(_scenario(terrain).world)
        if grid.features and grid.features[0].height_m == height:
            break
    sc = _scenario(terrain)
    rock, = terrain_of(sc.world).features
    top = float(grid.heights.max())
    imps, _, _ = _drive(sc, 1.0, 2.2)
    front = [i for i in imps if i.wheel.startswith("front")]
    assert [i.wheel for i in front] == ["front_right_wheel"]
    imp = front[0]
    assert imp.obstacle == rock.name == "rock_0"
    assert imp.height_m == pytest.approx(top, abs=0.006)
    assert math.degrees(imp.psi_rad) == pytest.approx(math.degrees(imp.paper_psi_rad), abs=1.0)
    assert imp.predicted_j == pytest.approx(paper_energy_j(imp.speed_mps, imp.height_m, ROBOT),
                                            rel=1e-12)
    assert 0.0 < imp.peak_energy_j < imp.predicted_j


def test_a_10_deg_slope_alone_gives_no_impact() -> None:
    imps, kin, steps = _drive(_scenario(TerrainConfig(generator="slope", grade_deg=10.0)),
                              1.0, 2.0)
    assert imps == [] and kin < 0.01 * steps


def test_the_base_normal_is_the_triangles_gradient() -> None:
    """Terrain.base_normal (scalar) is the normal of the base surface's triangle: against
    central differences of base_height_m inside a triangle (1e-9), and clamped to the edge
    cells outside the grid."""
    terrain = terrain_of(_scenario(TerrainConfig(
        generator="rough", amplitude_m=0.03, wavelength_m=0.4, seed=3,
        layers=(TerrainLayer(generator="slope", grade_deg=7.0, direction_rad=0.6),
                TerrainLayer(generator="potholes", count=2, depth_m=0.06)))).world)
    dx, dy = terrain.resolution_xy_m
    rng = np.random.default_rng(0)
    for x, y in rng.uniform((-2.0, -2.0), (5.0, 2.0), (400, 2)):
        s = (x - terrain.xs[0]) / dx % 1.0
        t = (y - terrain.ys[0]) / dy % 1.0
        if min(s, t, 1 - s, 1 - t, abs(s - t)) < 1e-3:
            continue  # on a triangle's edge: either side's normal
        e = 1e-7
        gx = (terrain.base_height_m(x + e, y) - terrain.base_height_m(x - e, y)) / (2 * e)
        gy = (terrain.base_height_m(x, y + e) - terrain.base_height_m(x, y - e)) / (2 * e)
        norm = math.sqrt(gx * gx + gy * gy + 1.0)
        assert terrain.base_normal(float(x), float(y)) == pytest.approx(
            (-gx / norm, -gy / norm, 1.0 / norm), abs=1e-6)
    corner = (float(terrain.xs[0]), float(terrain.ys[0]))
    cell = {terrain.base_normal(corner[0] + a * dx, corner[1] + b * dy)
            for a, b in ((0.3, 0.1), (0.1, 0.3))}  # the corner cell's two triangles
    assert terrain.base_normal(corner[0] - 5.0, corner[1] - 5.0) in cell
