"""``testbed bench mapping``: Lambda-Field mapper ingest rate for lidar-sized clouds.

For each cloud size (VLP-16 ~ 30 k points per scan up to OS1-128 ~ 260 k), a spinning
multi-beam pattern (16 / 32 / 64 / 128 channels) is cast exactly (:mod:`testbed.mapping.synthetic`)
in a closed urban-like box world (road, curbs, speed bump, poles, cones, walls, a far ceiling so
every ray returns) from poses 0.15 m apart along the road, with 2 cm range noise. Every cloud
is ingested with :meth:`LambdaFieldMapper.update` (recentring the 200 x 200 window on the robot
each time, as in the closed loop); the median wall time per update gives ``points_per_s``. The
clouds are float64 (what ``testbed.sensors`` produces). ``snapshot_ms`` is the separate cost of
:meth:`LambdaFieldMapper.snapshot` (full-window H and lambda plus copies), paid once per planner
call, not per scan. One thread (numpy without multithreaded kernels here).

``path_risk_ms``: :func:`testbed.risk.path_risk` on the last map for a 31-pose NMPC-like plan
(0.15 m apart, gentle curve, per-segment speeds) with the default car's two-axle footprint
(0.7 m wide): the exact discrete model the NMPC verifier evaluates.
"""

from __future__ import annotations

import argparse
import time

NAME = "mapping"
HELP = "Lambda-Field mapper ingest: points per second for 30k..260k-point clouds"

SIZES = {30000: (16, 15.0), 70000: (32, 22.5), 130000: (64, 22.5), 260000: (128, 22.5)}

#: the boxes of the scene the clouds are cast on: (x0, x1, y0, y1, z0, z1) [m]
_BOXES = (
    (-40.0, 60.0, -3.15, -3.0, 0.0, 0.13),  # curbs + sidewalks
    (-40.0, 60.0, 3.0, 3.15, 0.0, 0.13),
    (-40.0, 60.0, -5.15, -3.15, 0.0, 0.13),
    (-40.0, 60.0, 3.15, 5.15, 0.0, 0.13),
    (10.13, 10.87, -3.0, 0.0, 0.0, 0.09),  # speed bump
    (5.9, 6.1, -4.0, -3.8, 0.0, 6.0),  # poles
    (15.9, 16.1, 3.8, 4.0, 0.0, 6.0),
    (8.6, 9.0, -2.85, -2.45, 0.0, 0.5),  # cones
    (12.0, 12.4, -2.85, -2.45, 0.0, 0.5),
    (-40.0, 60.0, -9.0, -5.5, 0.0, 10.0),  # buildings
    (-40.0, 60.0, 5.5, 9.0, 0.0, 10.0),
    (-41.0, -40.0, -9.0, 9.0, 0.0, 10.0),  # closing walls and a far ceiling
    (60.0, 61.0, -9.0, 9.0, 0.0, 10.0),
    (-41.0, 61.0, -9.0, 9.0, 10.0, 11.0),
)


def _import_heavy() -> None:
    """The stack the benchmark runs on, imported when it runs (``--help`` stays light)."""
    global np, LambdaFieldMapper, MapperConfig, BoxScene, ring_directions, scan, Footprint
    global WheelModel, path_risk, _SCENE
    import numpy as np

    from testbed.mapping import LambdaFieldMapper, MapperConfig
    from testbed.mapping.synthetic import BoxScene, ring_directions, scan
    from testbed.risk import Footprint, WheelModel, path_risk

    _SCENE = BoxScene(_BOXES)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scans", type=int, default=12, help="distinct clouds per size")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the clouds")
    parser.add_argument("--seed", type=int, default=0)


def _clouds(n_points: int, n_scans: int, rng: np.random.Generator) -> list:
    channels, half_fov = SIZES[n_points]
    columns = -(-n_points // channels)
    out = []
    for i in range(n_scans):
        origin = np.array([i * 0.15, -1.5, 1.0])
        dirs = ring_directions(
            channels, columns, (-half_fov, half_fov), yaw_rad=float(rng.uniform(0, 2 * np.pi))
        )[:n_points]
        pts = scan(_SCENE, origin, dirs, rng, range_noise_std_m=0.02, max_range_m=120.0)
        out.append((pts, origin))
    return out


def run(args: argparse.Namespace) -> dict:
    _import_heavy()
    rng = np.random.default_rng(args.seed)
    rates: dict[str, float] = {}
    update_ms: dict[str, float] = {}
    observed: dict[str, int] = {}
    snapshot_ms: list[float] = []
    for n_points in SIZES:
        clouds = _clouds(n_points, args.scans, rng)
        mapper = LambdaFieldMapper(MapperConfig(), (0.0, -1.5))
        mapper.update(*clouds[0])  # warm-up
        times = []
        cells = 0
        for _ in range(args.repeats):
            mapper.reset()
            for pts, origin in clouds:
                t0 = time.perf_counter()
                upd = mapper.update(pts, origin, robot_xy=(origin[0], origin[1]))
                times.append(time.perf_counter() - t0)
                cells = upd.cells_observed
            t0 = time.perf_counter()
            mapper.snapshot()
            snapshot_ms.append((time.perf_counter() - t0) * 1e3)
        med = float(np.median(times))
        size = min(len(p) for p, _ in clouds)
        rates[str(n_points)] = size / med
        update_ms[str(n_points)] = med * 1e3
        observed[str(n_points)] = cells
    snap = mapper.snapshot()
    t = np.arange(31) * 0.15
    poses = np.column_stack([t, -1.5 + 0.02 * t**2, np.arctan(0.04 * t)])
    speeds = np.full(30, 1.2)
    wheel = WheelModel(150_000.0, 50.0, 0.25)
    footprint = Footprint(0.7, row_offsets_m=(0.9, 0.0))
    path_risk(snap, poses, speeds, wheel, footprint)
    risk_times = []
    for _ in range(200):
        t0 = time.perf_counter()
        path_risk(snap, poses, speeds, wheel, footprint)
        risk_times.append(time.perf_counter() - t0)
    return {
        "points_per_s": rates,
        "update_ms": update_ms,
        "cells_observed_last_scan": observed,
        "snapshot_ms": float(np.median(snapshot_ms)),
        "path_risk_ms": float(np.median(risk_times)) * 1e3,
        "grid": "200x200 cells of 0.10 m",
        "dtype": "float64",
        "scans": args.scans,
        "repeats": args.repeats,
    }
