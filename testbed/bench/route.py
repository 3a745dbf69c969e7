"""``testbed bench route``: route search times on maps of the shipped worlds.

For each world under ``worlds/`` and each threshold (0 J and 3 J), the car is placed every
``--every`` metres along the scenario's reference; at each place the Lambda-Field mapper takes
the true terrain sampled in a lidar-like ring around it (3.7 m to 10 m, every
``--point-spacing`` metres; the map is the closed loop's 200 x 200 window of 0.1 m cells, 20 m
x 20 m, kept from one place to the next, the blind disc seeded flat at the start), and the route
layer (:class:`~testbed.planning.route_layer.RouteLayer`) is asked for a route, a search each
time. ``plan_ms`` is the layer's whole step when it searches (the planner's view of the map
around the robot and the goal, the search's grids, the hybrid A*); ``search_ms`` the hybrid A*
alone; ``expansions`` its expanded nodes. The searches run beside the NMPC, not inside its
solves: the loop runs one every 0.5 s, or when the map closes the route being driven.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

NAME = "route"
HELP = "route search (hybrid A*) times on maps of the shipped worlds, p50/p99/max"

_WORLDS = Path(__file__).resolve().parents[2] / "worlds"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--every", type=float, default=1.0, help="metres between places")
    parser.add_argument("--point-spacing", type=float, default=0.05,
                        help="terrain sampling [m]")
    parser.add_argument("--thresholds", default="0,3", help="comma-separated thresholds [J]")


def _places(reference: Any, every_m: float) -> Any:
    """Rear-axle poses every ``every_m`` along the polyline, heading along it."""
    import numpy as np

    from testbed.control.reference import path_geometry

    geo = path_geometry(np.asarray(reference, float))
    s = np.arange(0.0, geo.length_m, every_m)
    x = np.interp(s, geo.s_cum_m, geo.points_xy[:, 0])
    y = np.interp(s, geo.s_cum_m, geo.points_xy[:, 1])
    seg = np.clip(np.searchsorted(geo.s_cum_m, s, side="right") - 1, 0, geo.d_heading_rad.size - 1)
    return np.stack([x, y, geo.d_heading_rad[seg]], axis=1)


def run(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from testbed.bench._mapped_world import MappedWorld
    from testbed.planning.route_layer import RouteLayer
    from testbed.timing import step_stats
    from testbed.world import list_scenarios, load_scenario

    thresholds = [float(t) for t in args.thresholds.split(",")]
    plan_ms: list[float] = []
    search_ms: list[float] = []
    expansions: list[int] = []
    per_world: dict[str, Any] = {}
    layers: dict[str, RouteLayer] = {}
    for path in sorted(p for p in list_scenarios(_WORLDS) if p.parent == _WORLDS):
        world_ms: list[float] = []
        sc = load_scenario(path)
        places = _places(sc.reference_xy, args.every)
        for threshold in thresholds:
            # a new map each time, starting where the places do: the reference's first point
            scene = MappedWorld(sc, args.point_spacing, start_xy=tuple(places[0, :2]))
            layer = layers.get(str(sc.robot_path)) or RouteLayer(scene.robot)
            layers[str(sc.robot_path)] = layer
            layer.warm_up()
            layer.reset()
            for k, pose in enumerate(places):
                snap, forbidden = scene.update(pose)
                t0 = time.perf_counter()
                up = layer.update(10.0 * k, pose, snap, forbidden, sc.reference_xy, sc.goal_xy,
                                  sc.goal_tolerance_m, threshold)
                ms = (time.perf_counter() - t0) * 1e3
                if up.searched:
                    plan_ms.append(ms)
                    world_ms.append(ms)
                    search_ms.append(float(up.info["search_ms"]))
                    expansions.append(int(up.info["expansions"]))
        per_world[sc.name] = {"plan_ms_p50": float(np.median(world_ms)),
                              "plan_ms_max": float(np.max(world_ms)),
                              "searches": len(world_ms)}
    return {
        "plan_ms": step_stats(plan_ms),
        "search_ms": step_stats(search_ms),
        "expansions": {"p50": float(np.median(expansions)),
                       "p99": float(np.percentile(expansions, 99)),
                       "max": int(np.max(expansions))},
        "searches": len(plan_ms),
        "per_world": per_world,
        "thresholds_j": thresholds,
        "map": "200x200 cells of 0.10 m (20 m x 20 m), mapper fed true-terrain samples",
    }
