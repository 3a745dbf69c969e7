"""The ground's grade under an elevation map (:mod:`testbed.mapping.ground`), on exact maps:
a hill's grade is found in every block it covers, while a bump's ramp, a curb and a wall are
no grade, also where only the bump's near half is seen."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed.mapping.ground import block_grades

RES = 0.1


def _cells(nx: int = 200, ny: int = 200) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:ny, 0:nx]
    return (x + 0.5) * RES, (y + 0.5) * RES


def test_a_hill_has_its_grade_in_every_block() -> None:
    x, y = _cells()
    g = math.tan(math.radians(6.0))
    elev = g * (x * math.cos(0.4) + y * math.sin(0.4))
    gx, gy = block_grades(elev, RES, 10, 0.04)
    inner = (slice(2, -2), slice(2, -2))  # a block's run of five needs four of them inside
    assert np.allclose(gx[inner], g * math.cos(0.4), atol=1e-9)
    assert np.allclose(gy[inner], g * math.sin(0.4), atol=1e-9)


@pytest.mark.parametrize("far_half_seen", [False, True])
def test_the_papers_bump_is_no_grade(far_half_seen: bool) -> None:
    """Level road with the paper's 9 cm bump (6 cm border over 2 cm, 1.5 cm per 10 cm ramps,
    a 30 cm top) across it, its near border on a block's edge (x = 10 m), a curb and a 9 m
    wall beside it; seen from before the bump only its near half and the road before it are
    known, so that in that block every known sample is on the bump."""
    x, y = _cells()
    u = x - 10.37
    profile = np.interp(np.abs(u), [0.0, 0.15, 0.35, 0.37], [0.09, 0.09, 0.06, 0.0],
                        right=0.0)
    elev = np.where(np.abs(y - 10.0) < 1.5, profile, 0.0)
    elev = np.where(y > 13.0, 0.13, elev)  # a curb and its sidewalk
    elev = np.where(y > 16.0, 9.0, elev)  # a building's wall
    if not far_half_seen:
        elev = np.where(x > 10.37, np.nan, elev)
    gx, gy = block_grades(elev, RES, 10, 0.04)
    assert not gx.any() and not gy.any()


def test_the_papers_scene_scanned_on_the_approach_is_level() -> None:
    """The VLP-16 (Embree, 1 cm noise) driving up to the paper's bump in lane 0, the mapper's
    window following it (so its blocks fall on the bump at every offset): the bump's top and
    ramps are seen, the road behind it is in its shadow, and no block has a grade (the map is
    the paper's, bit for bit)."""
    from testbed.mapping import LambdaFieldMapper, MapperConfig
    from testbed.sensors import EmbreeRayBackend, LidarSensor, load_pattern
    from testbed.world import WORLDS_DIR, build_static_objects, load_scenario

    world = load_scenario(WORLDS_DIR / "speed_bump.toml").world
    sensor = LidarSensor(load_pattern("vlp16"), EmbreeRayBackend(build_static_objects(world)),
                         range_noise_std_m=0.01, rng=np.random.default_rng(2))
    mapper = LambdaFieldMapper(MapperConfig(), (0.0, -1.5))
    for x in np.arange(0.0, 7.01, 0.1):
        pos = np.array([x + 0.45, -1.5, 1.0])
        mapper.update(sensor.scan(pos, np.array([0.0, 0.0, 0.0, 1.0]), 0.0).points_world, pos,
                      robot_xy=(x, -1.5))
        assert mapper.snapshot().level, x
