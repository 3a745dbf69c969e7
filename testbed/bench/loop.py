"""``testbed bench loop``: the 3 J speed-bump closed loop, real-time factor and its breakdown.

The full run (VLP-16-like lidar at 10 Hz, mapper, NMPC at 10 Hz, physics at its rate, MCAP
logging on) is run once per lidar backend; ``breakdown_s`` is the wall time spent in each part
of the loop and ``share`` its fraction of the loop's wall time. ``real_time_factor`` is simulated
time over the loop's wall time (from the first physics step to the end); ``setup_s`` (world,
meshes, lidar scene, solver build: once per run) is reported apart, and
``real_time_factor_with_setup`` counts it too. The headline figures are the default (Embree)
backend's.

Parts of the loop (``breakdown_s``, the loop's own process): ``physics`` (the engine's steps),
``contacts`` (each step's raw contact query, handed to the recorder), ``perception`` (handing
each scan's pose to the worker and waiting for the map the planner needs), ``mapping`` (the
forbidden mask of the map's window), ``controller`` (the controller's step), ``shield`` (the
exact check of its command and any fallback), ``logging`` (handing
messages to the recorder), and ``lidar`` for the PyBullet backend (its rays need the physics
client). The worker process (:mod:`testbed.loop.worker`) runs beside the loop; its busy time
per part is ``worker_busy_s``: ``recorder`` (log writing, contact decoding, impact detection),
``lidar`` (Embree), ``mapping``, ``logging`` (clouds and grids). ``controller_step_ms`` and
``shield_ms`` are the percentiles of the controller's steps and of the shield's decisions in
the run (each step's times are in ``/control``): their cost inside the closed loop, with the
physics running between the steps. ``--controllers nmpc,pure-pursuit,speed-cap`` (or ``all``)
runs each of them; ``controllers`` has their figures.

The NMPC's NLP functions are native code (``--native``, default ``build``: compiled once before
the runs when missing, see :mod:`testbed.control.native`; ``nmpc_functions`` says which were
used, in ``controller_info``; ``--native off`` benchmarks the expression graphs).

``--end-to-end`` also times ``testbed run`` as a whole process, from start to exit, as a user
at a shell sees it: ``end_to_end_real_time_factor`` with the caches of an earlier run in place
(numba's compiled kernels, the native NLP library), and ``first_run_s`` with both caches empty
(a fresh clone's first run: the kernels are compiled, on two cores (:mod:`testbed.startup`),
and the NLP is evaluated from its graphs). ``end_to_end_*_s`` and ``first_run_*_s`` split each
process's wall time: ``outside_run`` (interpreter start and imports before the run's clock
starts, the exit after it), ``setup`` (the run's own set-up: world, worker, solver, kernels)
and ``loop``.

``terrain`` is the first controller's 3 J run with Embree on a terrain world (``--terrain``,
default ``worlds/rough_field_large.toml``: 55 m x 18 m of heightfield on a 5 cm grid, rough
ground with potholes and rocks; target >= 3x real time).

``--map-latency 0`` benchmarks the loop whose planner waits for the map of the scan taken at
the same instant; ``--no-worker`` the loop with everything in one process (then the breakdown
has ``lidar``, ``mapping`` and ``logging`` in full).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from testbed.bench import TERRAIN_WORLD, terrain_world
from testbed.cli import note
from testbed.cli.commands.run import NATIVE_MODES

NAME = "loop"
HELP = "closed-loop real-time factor (3 J speed bump) per lidar backend, with breakdown"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=None, help="scenario (default speed_bump.toml)")
    parser.add_argument("--risk", type=float, default=3.0, help="risk threshold (J)")
    parser.add_argument("--duration", type=float, default=None, help="sim-time limit (s)")
    parser.add_argument(
        "--backends", default="embree,pybullet", help="comma-separated lidar backends to run"
    )
    parser.add_argument(
        "--end-to-end", action="store_true",
        help="also time `testbed run` as a whole process: warm (end_to_end_real_time_factor, "
        "after one untimed run) and with cold caches (first_run_s: empty numba and native "
        "caches, as on a fresh clone)")
    parser.add_argument(
        "--controllers", default="nmpc",
        help="comma-separated controllers to run (the first on every backend, the others on "
        "the first backend), or 'all' for the shipped ones")
    parser.add_argument("--map-latency", type=int, default=1,
                        help="scans the planner's map lags behind (see testbed run)")
    parser.add_argument("--no-worker", action="store_true",
                        help="everything in the loop's process (no worker process)")
    parser.add_argument("--terrain", default=TERRAIN_WORLD,
                        help="world of the terrain case, the first controller with Embree "
                        "(default rough_field_large.toml; 'none' skips it)")
    parser.add_argument(
        "--native", choices=NATIVE_MODES, default="build",
        help="the NMPC's NLP functions as native code (default: built before the runs when "
        "missing, ~10 s once; not part of the runs' setup)",
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    from testbed.controllers import SHIPPED
    from testbed.world.scenario import WORLDS_DIR

    scenario = Path(args.scenario) if args.scenario else WORLDS_DIR / "speed_bump.toml"
    native_build_s = _prebuild_native(scenario) if args.native == "build" else 0.0
    names = (list(SHIPPED) if args.controllers == "all"
             else [c.strip() for c in args.controllers.split(",") if c.strip()])
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    per_controller = {name: _runs(args, scenario, name, backends if k == 0 else backends[:1])
                      for k, name in enumerate(names)}
    per_backend = per_controller[names[0]]
    first = next(iter(per_backend.values()))
    whole = _end_to_end(scenario, args.risk, args.duration) if args.end_to_end else {}
    terrain_path = terrain_world(args.terrain)
    terrain = {}
    if terrain_path is not None:
        run = _runs(args, terrain_path, names[0], ["embree"])["embree"]
        terrain = {"terrain": {"scenario": terrain_path.stem, "target_real_time_factor": 3.0,
                               **{k: run[k] for k in (*_SHORT, "breakdown_s", "share",
                                                      "worker_busy_s", "setup_s")}}}
    return {
        **whole,
        **terrain,
        "scenario": scenario.stem,
        "risk_threshold_j": args.risk,
        "controller": names[0],
        "real_time_factor": first["real_time_factor"],
        "real_time_factor_with_setup": first["real_time_factor_with_setup"],
        "setup_s": first["setup_s"],
        "map_latency_scans": args.map_latency,
        "worker": "inline" if args.no_worker else "process",
        "breakdown_s": first["breakdown_s"],
        "controller_step_ms": first["controller_step_ms"],
        "shield_ms": first["shield_ms"],
        "target_real_time_factor": 5.0,
        "controller_info": first["controller_info"],
        "native_build_s": native_build_s,
        "backends": per_backend,
        "controllers": {name: {b: {k: v[k] for k in _SHORT} for b, v in runs.items()}
                        for name, runs in per_controller.items()},
    }


_SHORT = ("real_time_factor", "real_time_factor_with_setup", "sim_time_s", "outcome",
          "controller_step_ms", "shield_ms", "shield")


def _runs(args: argparse.Namespace, scenario: Path, controller: str,
          backends: list[str]) -> dict[str, Any]:
    from testbed.loop.config import RunOptions
    from testbed.loop.runner import ClosedLoop

    per_backend: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in backends:
            options = RunOptions(
                scenario_path=scenario,
                out_path=Path(tmp) / f"bench-{backend}.mcap",
                risk_threshold_j=args.risk,
                duration_s=args.duration,
                lidar_backend=backend,
                map_latency_scans=args.map_latency,
                worker="inline" if args.no_worker else "process",
                controller=controller,
                controller_options={"native": args.native} if controller == "nmpc" else {},
            )
            result = ClosedLoop(options).run()
            wall = result.wall_time_s - result.setup_s  # the loop itself
            accounted = sum(result.breakdown_s.values())
            breakdown = {**result.breakdown_s, "other": max(wall - accounted, 0.0)}
            per_backend[backend] = {
                "real_time_factor": result.sim_time_s / wall,
                "real_time_factor_with_setup": result.sim_time_s / result.wall_time_s,
                "sim_time_s": result.sim_time_s,
                "wall_time_s": wall,
                "setup_s": result.setup_s,
                "outcome": result.outcome,
                "breakdown_s": breakdown,
                "share": {k: v / wall for k, v in breakdown.items()},
                "worker_busy_s": result.worker_busy_s,
                "controller_info": result.controller_info,
                "controller_step_ms": result.controller_step_ms,
                "shield_ms": result.shield_ms,
                "shield": result.shield,
                "log_bytes": (Path(tmp) / f"bench-{backend}.mcap").stat().st_size,
            }
    return per_backend


def _end_to_end(scenario: Path, risk: float, duration: float | None) -> dict[str, Any]:
    """``testbed run`` timed from the shell's side: its process from start to exit, warm (the
    caches of an earlier run in place; one untimed run first) and cold (numba's and the native
    library's caches empty, as on a fresh clone)."""
    import json
    import os
    import subprocess
    import sys
    import time

    # the console script, as a user runs it (it re-executes itself for the allocator setting)
    script = Path(sys.executable).with_name("testbed")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "testbed.cli.main"]

    def once(env: dict[str, str], out: Path) -> tuple[float, dict[str, Any]]:
        cmd = [*command, "run", str(scenario), "--risk",
               f"{risk:g}", "--out", str(out), "--json",
               *([] if duration is None else ["--duration", f"{duration:g}"])]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t0
        return wall, json.loads(proc.stdout.strip().splitlines()[-1])

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        env = dict(os.environ)
        once(env, out)  # warms the caches this machine keeps between runs
        wall, result = once(env, out)
        # the testbed cache also holds the record of which kernels are compiled (startup.py)
        cold = {**env, "NUMBA_CACHE_DIR": str(Path(tmp) / "numba"),
                "TESTBED_CACHE_DIR": str(Path(tmp) / "native")}
        first_wall, first = once(cold, out)
    sim = float(result["sim_time_s"])
    return {"end_to_end_wall_s": wall, "end_to_end_real_time_factor": sim / wall,
            "first_run_s": first_wall, "end_to_end_sim_time_s": sim,
            **_split("end_to_end", wall, result), **_split("first_run", first_wall, first)}


def _split(prefix: str, wall_s: float, result: dict[str, Any]) -> dict[str, float]:
    """Where a ``testbed run`` process's wall time went: outside the run's clock (interpreter
    start and imports before it, the exit after it), the run's set-up, its loop."""
    return {f"{prefix}_outside_run_s": wall_s - result["wall_time_s"],
            f"{prefix}_setup_s": result["setup_s"],
            f"{prefix}_loop_s": result["wall_time_s"] - result["setup_s"]}


def _prebuild_native(scenario: Path) -> float:
    """Build the NMPC's native library for the scenario's robot when it is not cached yet, so
    that a first benchmark does not count ~10 s of compiling as a run's setup (seconds)."""
    from testbed.control.corridor import prebuilt_native
    from testbed.robot import load_robot
    from testbed.world import load_scenario

    robot = load_robot(load_scenario(scenario).robot_path)
    return prebuilt_native(robot, on_build=note).native_build_s
