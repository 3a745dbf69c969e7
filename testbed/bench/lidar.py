"""``testbed bench lidar``: lidar scans per second through the sensor and through the bare backend.

For each backend the same rays (a full scan of the pattern from the scenario's start pose, the
lidar ``--height`` above the road) are cast alternately through :meth:`LidarSensor.scan` (pose ->
rays, cast, dropouts, noise, points) and through the bare ``backend.cast`` call; the medians of the
per-call wall times give ``rays_per_s`` and ``raw_rays_per_s``, and ``overhead`` is the sensor's
extra time relative to the bare call (ratio of the medians); ``overhead_quartiles`` are the 25th
and 75th percentiles of the per-pair ratios (scan / the bare call right after it, minus 1), the
spread a shared machine puts on it. ``parts_ms`` are the medians of the sensor's steps timed
one by one in a second series of scans: ``rays`` (pose -> world rays), ``cast`` (the backend)
and ``returns_points`` (hits -> dropouts, ranges, noise, world points). The PyBullet world is the
scenario's static meshes in a private DIRECT client (no car), so both backends see the same scene.

``kernels`` says which sensor path ran: ``numba`` (the compiled kernels, the default when numba
is importable) or ``numpy`` (``--numpy``). ``warmup_s`` is the first scan's time, made before
any timed call: it includes loading the kernels (numba's on-disk cache, or compiling them, about
a second, on a fresh install), which no timed scan pays. The bare call is the backend's own
``cast`` on the same rays, as a consumer would call it.

``terrain`` is the same benchmark on a terrain world (``--terrain``, default
``worlds/rough_field_large.toml``: a 55 m x 18 m heightfield on a 5 cm grid, 800k triangles),
Embree only: the simulation's terrain ground is a Bullet heightfield, not a mesh
the PyBullet backend's private client can load.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from testbed.bench import TERRAIN_WORLD, terrain_world

NAME = "lidar"
HELP = "lidar rays per second: sensor vs bare backend, PyBullet and Embree"

def _import_heavy() -> None:
    """The stack the benchmark runs on, imported when it runs (``--help`` stays light)."""
    global np
    import numpy as np



def add_arguments(parser: argparse.ArgumentParser) -> None:
    from testbed.cli.commands.run import DEFAULT_SCENARIO

    parser.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    parser.add_argument("--pattern", default="vlp16", help="preset name or pattern TOML")
    parser.add_argument("--scans", type=int, default=100, help="Embree scans (each way)")
    parser.add_argument("--pybullet-scans", type=int, default=12, help="PyBullet scans (each way)")
    parser.add_argument("--threads", type=int, default=1, help="rayTestBatch numThreads")
    parser.add_argument("--height", type=float, default=1.0, help="lidar height above road (m)")
    parser.add_argument("--noise", type=float, default=0.01, help="range noise sigma (m)")
    parser.add_argument("--dropout", type=float, default=0.0, help="dropout probability")
    parser.add_argument("--numpy", action="store_true",
                        help="run the sensor's numpy path even when numba is importable")
    parser.add_argument("--terrain", default=TERRAIN_WORLD,
                        help="world of the terrain case, Embree only (default "
                        "rough_field_large.toml; 'none' skips it)")


def _measure(sensor: Any, backend: Any, pos: np.ndarray, quat: np.ndarray, n: int) -> dict:
    clock = time.perf_counter
    t0 = clock()
    sensor.scan(pos, quat, 0.0)  # warm-up (kernels loaded or compiled, caches, lazy imports)
    warmup_s = clock() - t0
    starts, dirs = sensor.rays(pos, quat)
    reach = sensor.pattern.max_range_m - sensor.pattern.min_range_m
    backend.cast(starts, dirs, reach)
    t_scan, t_raw = [], []
    parts: dict[str, list[float]] = {"rays": [], "cast": [], "returns_points": []}
    points = 0
    for _ in range(n):  # interleaved, so a load change on the machine hits both alike
        t0 = clock()
        cloud = sensor.scan(pos, quat, 0.0)
        t1 = clock()
        backend.cast(starts, dirs, reach)
        t2 = clock()
        t_scan.append(t1 - t0)
        t_raw.append(t2 - t1)
        points = len(cloud)
        del cloud  # freeing the cloud is the consumer's business, outside both timings
    for _ in range(n):  # the sensor's steps one by one (each after a cast, as in a scan)
        c0 = clock()
        origin = np.array(pos, dtype=float)
        ray_starts, ray_dirs = sensor._fill_rays(origin, quat)
        c1 = clock()
        hit, dist = backend.cast(ray_starts, ray_dirs, reach)
        c2 = clock()
        sensor.returns_points(hit, dist, origin)
        c3 = clock()
        for name, dt in zip(parts, (c1 - c0, c2 - c1, c3 - c2), strict=True):
            parts[name].append(dt)
    rays = len(starts)
    scan_s, raw_s = float(np.median(t_scan)), float(np.median(t_raw))
    pair = np.asarray(t_scan) / np.asarray(t_raw) - 1.0
    return {"rays_per_s": rays / scan_s, "raw_rays_per_s": rays / raw_s,
            "overhead": scan_s / raw_s - 1.0,
            "overhead_quartiles": [float(q) for q in np.percentile(pair, [25, 75])],
            "scan_ms": scan_s * 1e3, "raw_ms": raw_s * 1e3,
            "parts_ms": {k: float(np.median(v)) * 1e3 for k, v in parts.items()},
            "points_per_scan": points, "scans": n,
            "kernels": "numba" if sensor.use_numba else "numpy", "warmup_s": warmup_s}


def run(args: argparse.Namespace) -> dict:
    _import_heavy()
    result = _case(Path(args.scenario), args)
    terrain = terrain_world(args.terrain)
    if terrain is not None:
        result["terrain"] = _case(terrain, args)
    return result


def _case(path: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The benchmark on one world: Embree, and PyBullet's rays on a world without terrain."""
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    from testbed.sensors import (
        EmbreeRayBackend,
        LidarSensor,
        PyBulletRayBackend,
        add_static_objects,
        load_pattern,
    )
    from testbed.world import build_static_objects, load_scenario, terrain_height_m

    scenario = load_scenario(path)
    pattern = load_pattern(args.pattern)
    objects = build_static_objects(scenario.world)
    s = scenario.start
    ground_z = float(terrain_height_m(scenario.world, np.array([s.x_m]), np.array([s.y_m]))[0])
    pos = np.array([s.x_m, s.y_m, ground_z + args.height])
    quat = np.array([0.0, 0.0, np.sin(s.yaw_rad / 2), np.cos(s.yaw_rad / 2)])
    result: dict[str, Any] = {"pattern": pattern.name, "rays_per_scan": pattern.ray_count,
                              "scenario": scenario.name, "noise_std_m": args.noise,
                              "dropout_prob": args.dropout, "backends": {}}
    result["triangles"] = int(sum(len(o.mesh.faces) for o in objects))
    client = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        backends = {"embree": (EmbreeRayBackend(objects), args.scans)}
        if scenario.world.terrain is None:
            add_static_objects(client, objects)
            backends["pybullet"] = (PyBulletRayBackend(client, num_threads=args.threads),
                                    args.pybullet_scans)
        else:  # the simulation's heightfield ground is not a mesh this client can take
            result["pybullet"] = "not measured on a terrain ground"
        for name, (backend, n) in backends.items():
            sensor = LidarSensor(pattern, backend, range_noise_std_m=args.noise,
                                 dropout_prob=args.dropout, rng=np.random.default_rng(0),
                                 use_numba=False if args.numpy else None)
            result["backends"][name] = _measure(sensor, backend, pos, quat, max(1, n))
    finally:
        client.disconnect()
    return result
