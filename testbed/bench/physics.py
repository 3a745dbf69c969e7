"""``testbed bench physics``: cost of the physics and the full car's impact energy vs the paper.

1. Cost: the car drives straight at ``--speed`` from the start of ``worlds/speed_bump.toml``
   across the bump (headless, the default physics step). Every step runs the wheel measurement
   and the impact detector, as a closed-loop run does. Reported: wall seconds per simulated
   second (target <= 0.1 on the reference 2-core machine; noisy when the machine is shared), and
   the part spent in ``stepSimulation`` alone. ``terrain``: the same on a terrain world
   (``--terrain``, default ``worlds/rough_field_large.toml``: 55 m x 18 m on a 5 cm grid,
   800k triangles, rough ground with potholes and rocks from x = 4 m), with its
   ``ratio_to_flat`` (target <= 2).
2. Energy: the full car drives into a rigid step of height H at speed v for a few (H, v); for
   the front wheels the measured dynamic impact energy is compared with the paper's
   r = 1/2 k_r l_m^2 (with the whole 50 kg on the spring). Reported as measured / predicted;
   nothing is tuned to make them agree.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

from testbed.bench import TERRAIN_WORLD, terrain_world

NAME = "physics"
HELP = "physics cost (wall s per sim s) on speed_bump.toml and full-car impact energy vs paper"

_CASES = ((0.03, 1.0), (0.06, 0.5), (0.06, 1.0), (0.06, 1.5), (0.10, 1.0), (0.15, 1.0))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speed", type=float, default=1.0, help="driving speed (m/s)")
    parser.add_argument("--sim-seconds", type=float, default=14.0, help="simulated seconds")
    parser.add_argument("--scenario", default=None, help="scenario TOML (default speed_bump)")
    parser.add_argument("--skip-energy", action="store_true", help="only measure the cost")
    parser.add_argument("--timestep", type=float, default=None,
                        help="physics step in s (default: PhysicsConfig's 1/2000)")
    parser.add_argument("--terrain", default=TERRAIN_WORLD,
                        help="world of the terrain case (default rough_field_large.toml; 'none' "
                        "skips it)")


def _impact_dict(i: Any) -> dict[str, Any]:
    return {
        "wheel": i.wheel, "obstacle": i.obstacle, "time_s": round(i.time_s, 4),
        "speed_mps": round(i.speed_mps, 4), "height_m": i.height_m,
        "psi_deg": round(math.degrees(i.psi_rad), 2),
        "paper_psi_deg": round(math.degrees(i.paper_psi_rad), 2),
        "peak_compression_mm": round(i.peak_compression_m * 1e3, 3),
        "measured_j": round(i.peak_energy_j, 4), "predicted_j": round(i.predicted_j, 4),
        "ratio": round(i.energy_ratio, 4),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from testbed.robot import load_robot
    from testbed.sim import PhysicsConfig
    from testbed.sim.rigs import car_step_impacts
    from testbed.world import WORLDS_DIR, load_scenario

    path = args.scenario or (WORLDS_DIR / "speed_bump.toml")
    physics = PhysicsConfig() if args.timestep is None else PhysicsConfig(timestep_s=args.timestep)
    result = _cost(path, args, physics)
    terrain = terrain_world(args.terrain)
    if terrain is not None:
        cost = _cost(terrain, args, physics)
        result["terrain"] = {
            **cost, "ratio_to_flat": cost["wall_s_per_sim_s"] / result["wall_s_per_sim_s"],
            "target_ratio_to_flat": 2.0}
    robot = load_robot(load_scenario(path).robot_path)
    if not args.skip_energy:
        cases = []
        for h, v in _CASES:
            front = [i for i in car_step_impacts(robot, physics, height_m=h, speed_mps=v)
                     if i.wheel.startswith("front")]
            if not front:
                cases.append({"height_m": h, "speed_mps": v, "error": "no front impact"})
                continue
            i = front[0]
            d = _impact_dict(i)
            d["height_m"], d["nominal_speed_mps"] = h, v
            cases.append(d)
        result["step_impacts_front_wheel"] = cases
        ratios = [c["ratio"] for c in cases if "ratio" in c]
        result["energy_ratio_min"] = min(ratios) if ratios else None
        result["energy_ratio_max"] = max(ratios) if ratios else None
    return result


def _cost(path: Any, args: argparse.Namespace, physics: Any) -> dict[str, Any]:
    """The car driven straight at ``--speed`` for ``--sim-seconds`` on one world, every step
    measured and fed to the impact detector: wall s per simulated s."""
    from testbed.robot import load_robot
    from testbed.sim import Simulation
    from testbed.world import load_scenario

    scenario = load_scenario(path)
    robot = load_robot(scenario.robot_path)
    with Simulation(scenario, robot, physics) as sim:
        det = sim.impact_detector()
        sim.car.command(args.speed, 0.0)
        n = round(args.sim_seconds / sim.dt_s)
        step_wall = 0.0
        t0 = time.perf_counter()
        for _ in range(n):
            ts = time.perf_counter()
            sim.step()
            step_wall += time.perf_counter() - ts
            det.update(sim.time_s, sim.car.wheel_contacts())
        wall = time.perf_counter() - t0
        det.flush()
        state = sim.car.state()
        dt = sim.dt_s
    return {
        "scenario": scenario.name,
        "timestep_s": dt,
        "rate_hz": round(1.0 / dt, 3),
        "sim_s": n * dt,
        "wall_s": round(wall, 4),
        "wall_s_per_sim_s": round(wall / (n * dt), 5),
        "step_only_wall_s_per_sim_s": round(step_wall / (n * dt), 5),
        "target_wall_s_per_sim_s": 0.1,
        "final_x_m": round(state.x_m, 4),
        "bump_impacts": [_impact_dict(i) for i in det.impacts],
    }
