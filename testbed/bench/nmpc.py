"""``testbed bench nmpc``: NMPC solve times over a closed-loop replay of the 3 J speed bump.

The car follows its own kinematic model (no physics). When the scenario file, the analytic
terrain and the Lambda-Field mapper are available, the map is built each step by feeding the
mapper points sampled from the true terrain in a lidar-like ring around the car (3.7 m to 10 m,
every ``--point-spacing`` metres; the blind disc is seeded flat at the start), and the closed
lane / off-road mask comes from the world. Otherwise a synthetic bump map is used. The JSON
says which (``map_source``).

The controller is the closed loop's, :class:`~testbed.control.corridor.CorridorNMPC`. Its NLP
functions are native code by default (``--native build`` compiles them once, about 10 s, see
:mod:`testbed.control.native`; ``nmpc_functions`` says which were used); ``solve_ms`` is its
whole control step (map preparation, route choice, all solves, exact verification);
``solver_only_ms`` the IPOPT calls alone; ``route_layer_ms`` the route layer's step before it
(:mod:`testbed.planning`: the check of the route on the map, a search every 0.5 s; the
``nmpc`` controller's first part) and ``controller_step_ms`` the two together, what the
``nmpc`` controller spends a step (``--no-route-layer``: the NMPC on the scenario's reference
alone); ``shield_ms`` the shield's check of each command (and
its fallback when the NMPC has no verified plan), as in the loop. All are timed in the loop:
the mapper runs between the steps, as it runs between control periods. ``back_to_back`` has the
same steps run again, one after the other, on the recorded states and maps (``same_plans``:
they gave the same commands and iteration counts); the difference is what the step loses to
caches that went cold since the last one (on a shared virtual machine, also to the neighbours'
work). ``baseline_solve_ms`` is the same NLP as a plain Opti + IPOPT formulation (every basis
function summed, Opti's bookkeeping, ``expand``), solved on the first problem of every
``--baseline-every``-th step from the same initial guess and parameters.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from pathlib import Path
from typing import Any

from testbed.cli.commands.run import NATIVE_MODES

NAME = "nmpc"
HELP = "NMPC solve times (p50/p99/max) vs a plain Opti + IPOPT baseline, 3 J speed bump replay"

def _import_heavy() -> None:
    """The stack the benchmark runs on, imported when it runs (``--help`` stays light)."""
    global np, note, NMPCConfig, rollout, path_risk, step_stats
    import numpy as np

    from testbed.cli import note
    from testbed.control import NMPCConfig
    from testbed.control.kinematics import rollout
    from testbed.risk import path_risk
    from testbed.timing import step_stats


_WORLD = Path(__file__).resolve().parents[2] / "worlds" / "speed_bump.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=150, help="control steps to replay")
    parser.add_argument("--threshold", type=float, default=3.0, help="risk threshold [J]")
    parser.add_argument("--baseline-every", type=int, default=5, help="replay every n-th step")
    parser.add_argument("--baseline-max", type=int, default=12, help="at most this many")
    parser.add_argument("--synthetic", action="store_true", help="force the synthetic map")
    parser.add_argument("--no-route-layer", action="store_true",
                        help="the NMPC alone on the scenario's reference")
    parser.add_argument(
        "--native", choices=NATIVE_MODES, default="build",
        help="the NLP's functions as native code (default: build them when missing, ~10 s once)",
    )
    parser.add_argument("--point-spacing", type=float, default=0.04, help="terrain sampling [m]")
    parser.add_argument(
        "--time-budget-ms",
        type=float,
        default=1000.0,
        help="NMPC time budget for the replay (the controller's default is 80 ms; over-time "
        "plans fall back, which would change the replayed trajectory on a slow machine)",
    )


class _SyntheticBump:
    """A 9 cm bump across the lane as the mapper would see it: hazardous 2-cell borders
    (H = 6 cm, lambda of h = s = 1) at both edges, known everywhere."""

    def __init__(self) -> None:
        from testbed.mapping.snapshot import MapSnapshot

        ny, nx = 120, 500  # x in [-5, 45), y in [-6, 6)
        lam = np.zeros((ny, nx))
        hgt = np.zeros((ny, nx))
        for x0 in (10.13, 10.77):
            i = round((x0 + 5.0) / 0.1)
            lam[15:45, i : i + 2] = 1e4 * np.log(2.0) * 0.06 / 0.25
            hgt[15:45, i : i + 2] = 0.06
        self.snapshot = MapSnapshot.synthetic(lam, hgt, resolution_m=0.1, origin_xy=(-5.0, -6.0))
        self.forbidden = np.zeros((ny, nx), bool)
        self.forbidden[:15, :] = True  # off the road below y = -4.5 m
        self.start = np.array([0.0, -1.5, 0.0])
        self.reference = np.array([[0.0, -1.5], [36.0, -1.5]])

    def update(self, state: np.ndarray) -> tuple[Any, np.ndarray]:
        return self.snapshot, self.forbidden


def _mapped_world(spacing_m: float) -> Any:
    """The speed-bump scenario mapped by the Lambda-Field mapper from true-terrain samples."""
    from testbed.bench._mapped_world import MappedWorld
    from testbed.world import load_scenario

    return MappedWorld(load_scenario(_WORLD), spacing_m)


def run(args: argparse.Namespace) -> dict[str, Any]:
    _import_heavy()
    from testbed.robot import DEFAULT_ROBOT_PATH, load_robot

    robot = load_robot(DEFAULT_ROBOT_PATH)
    source = "synthetic bump map"
    scene_cls: Any = _SyntheticBump
    if not args.synthetic:
        try:
            _mapped_world(args.point_spacing)
            scene_cls = _mapped_world
            source = "mapper fed with worlds/speed_bump.toml terrain samples"
        except (ImportError, OSError, AttributeError) as exc:  # pieces not there: synthetic
            source = f"synthetic bump map ({type(exc).__name__}: {exc})"
    out = _corridor_replay(args, robot, scene_cls)
    out["map_source"] = source
    return out


def _scene(args: argparse.Namespace, scene_cls: Any) -> Any:
    return scene_cls(args.point_spacing) if scene_cls is _mapped_world else scene_cls()


@dataclasses.dataclass
class _Replay:
    """What one replay produced: every step's result, the problems kept for the baseline as
    ``(step index, problem)``, the speeds commanded while the footprint stood on a hazardous
    cell, the final state, and each step's inputs ``(state, map, forbidden)``."""

    results: list[Any]
    problems: list[tuple[int, Any]]
    crossing_mps: list[float]
    final_state: np.ndarray
    inputs: list[tuple[np.ndarray, Any, Any, Any]] = dataclasses.field(default_factory=list)
    layer_ms: list[float] = dataclasses.field(default_factory=list)
    decisions: list[Any] = dataclasses.field(default_factory=list)  # the shield's


def _replay(ctl: Any, scene: Any, args: argparse.Namespace, dt_s: float,
            wheelbase_m: float) -> _Replay:
    """The closed-loop replay on the controller's own kinematic model, each command through the
    shield as in the loop (its decisions' wall times in ``shield_ms``)."""
    from testbed.control.api import Observation
    from testbed.control.shield import Shield
    from testbed.controllers.nmpc import command_from_result

    shield = Shield(ctl.robot)
    st = scene.start.copy()
    out = _Replay([], [], [], st)
    goal = (float(scene.reference[-1, 0]), float(scene.reference[-1, 1]))
    layer = None
    if not args.no_route_layer:
        from testbed.planning.route_layer import RouteLayer

        layer = RouteLayer(ctl.robot)
        layer.warm_up()
    for k in range(args.steps):
        snap, forbidden = scene.update(st)
        reference = scene.reference
        if layer is not None:
            t0 = time.perf_counter()
            reference = layer.update(k * dt_s, st, snap, forbidden, scene.reference, goal, 0.5,
                                     args.threshold).reference_xy
            out.layer_ms.append((time.perf_counter() - t0) * 1e3)
        r = ctl.step(st, snap, reference, args.threshold, forbidden)
        out.results.append(r)
        out.inputs.append((st.copy(), snap, forbidden, reference))
        obs = Observation(
            time_s=k * dt_s, step=k, pose_xy_yaw=(float(st[0]), float(st[1]), float(st[2])),
            speed_mps=0.0, steer_rad=0.0, map=snap, forbidden=forbidden,
            reference_xy=scene.reference, goal_xy=goal, goal_tolerance_m=0.5,
            risk_threshold_j=args.threshold, robot=ctl.robot)
        d = shield.decide(obs, command_from_result(r, dt_s))
        out.decisions.append(d)
        if d.verdict == "fallback":
            ctl.adopt_plan(d.executed.poses_xy_yaw, d.executed.controls)
        if k % args.baseline_every == 0 and ctl.last_problem is not None:
            out.problems.append((k, ctl.last_problem))
        on = path_risk(snap, st.reshape(1, 3), [0.0], ctl.wheel, ctl.footprint)
        if np.any(on.lambdas > 0.0):  # the footprint is on a hazardous cell now
            out.crossing_mps.append(d.speed_mps)
        st = rollout(st, np.array([[d.speed_mps, d.steer_rad]]), dt_s, wheelbase_m)[1]
    out.final_state = st
    return out


def _back_to_back(ctl: Any, rep: _Replay, threshold_j: float) -> dict[str, Any]:
    """The replay's steps again, from a reset controller, one right after the other on the
    recorded inputs (no mapping in between): their times, and whether every step gave the
    same command and iteration count as in the loop (the controller is deterministic)."""
    ctl.reset()
    solve_ms, solver_ms, same = [], [], True
    for (st, snap, forbidden, reference), r0 in zip(rep.inputs, rep.results, strict=True):
        r = ctl.step(st, snap, reference, threshold_j, forbidden)
        solve_ms.append(r.solve_ms)
        solver_ms.append(r.solver_ms)
        same &= (r.speed_mps, r.steer_rad, r.iterations) == (r0.speed_mps, r0.steer_rad,
                                                              r0.iterations)
    return {"solve_ms": step_stats(solve_ms), "solver_only_ms": step_stats(solver_ms),
            "same_plans": bool(same)}


def _corridor_replay(args: argparse.Namespace, robot: Any, scene_cls: Any) -> dict[str, Any]:
    """The replay driven by :class:`~testbed.control.corridor.CorridorNMPC` (the closed loop's
    controller), with its plain Opti + IPOPT baseline on every n-th step's problem."""
    from testbed.control.corridor import CorridorNMPC

    scene = _scene(args, scene_cls)
    cfg = NMPCConfig(time_budget_ms=args.time_budget_ms)
    ctl = CorridorNMPC(cfg, robot, native=args.native, on_native_build=note)
    t0 = time.perf_counter()
    ctl.ensure_built()
    build_s = time.perf_counter() - t0 - ctl.native_build_s
    rep = _replay(ctl, scene, args, cfg.dt_s, robot.wheelbase_m)
    solve_ms = [r.solve_ms for r in rep.results]
    solver_ms = [r.solver_ms for r in rep.results]
    reasons: Counter[str] = Counter()
    for r in rep.results:
        if r.no_plan is not None:
            why = r.no_plan.split(";")[0]
            reasons[why.split(" J")[0] if "exact risk" in why else why] += 1
    back_to_back = _back_to_back(ctl, rep, args.threshold)
    layer_ms = rep.layer_ms or [0.0] * len(solve_ms)
    rep.inputs.clear()  # the maps (~1.7 MB a step) are not needed any more
    kept = rep.problems[: args.baseline_max]
    base_ms: list[float] = []
    base_ok = 0
    baseline_build_s = 0.0
    if kept:
        t0 = time.perf_counter()
        baseline = _opti_baseline(ctl)
        baseline_build_s = time.perf_counter() - t0
        baseline(*kept[0][1])  # Opti sets itself up on its first solve: not timed
        for _, (w0, pvec) in kept:
            wall_ms, ok = baseline(w0, pvec)
            base_ms.append(wall_ms)
            base_ok += ok
    fast = step_stats(solve_ms)
    base = step_stats(base_ms)
    replayed = step_stats([solver_ms[k] for k, _ in kept])
    return {
        "controller": "corridor",
        "solve_ms": fast,
        "solver_only_ms": step_stats(solver_ms),
        "route_layer_ms": step_stats(rep.layer_ms),
        "controller_step_ms": step_stats([a + b for a, b in zip(solve_ms, layer_ms,
                                                                strict=True)]),
        "iterations": step_stats([float(r.iterations) for r in rep.results]),
        "back_to_back": back_to_back,
        "baseline_solve_ms": base,
        "baseline_problems": len(base_ms),
        "baseline_converged": base_ok,
        "solver_ms_on_baseline_problems": replayed,
        # same problems, same first guess: the IPOPT calls of those steps against the baseline
        "speedup_p50": base["p50"] / replayed["p50"] if base["n"] else float("nan"),
        "steps": args.steps,
        "fallbacks": sum(d.verdict == "fallback" for d in rep.decisions),
        "no_plan_reasons": dict(reasons.most_common(8)),
        # the shield's own cost per step (its exact check of the NMPC's plan, any fallback)
        "shield_ms": step_stats([d.shield_ms for d in rep.decisions]),
        "threshold_j": args.threshold,
        "max_exact_risk_j": max(d.exact_risk_j for d in rep.decisions),
        "max_speed_on_hazard_mps": max(rep.crossing_mps, default=0.0),
        "steps_on_hazard": len(rep.crossing_mps),
        "final_x_m": float(rep.final_state[0]),
        "build_s": build_s,
        "nmpc_functions": ctl.native_note,
        "native_build_s": ctl.native_build_s,
        "baseline_build_s": baseline_build_s,
        "horizon_steps": cfg.horizon_steps,
        "time_budget_ms": cfg.time_budget_ms,
        "over_100ms_steps": int(np.sum(np.asarray(solve_ms) > 100.0)),
    }


def _opti_baseline(ctl: Any) -> Any:
    """The controller's NLP as a plain Opti + IPOPT formulation (the whole horizon, every basis
    function summed, Opti's own bookkeeping, the first-guess solver's options):
    ``solve(w0, p) -> (wall_ms, success)``."""
    import casadi as ca

    from testbed.control.corridor.reference_nlp import whole_horizon_nlp
    from testbed.control.corridor.solve import IPOPT_OPTIONS

    ctl.ensure_built()
    nlp, lbg, ubg, _ = whole_horizon_nlp(ctl, naive=True)
    fun = ca.Function("corridor_naive", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    opti = ca.Opti()
    w = opti.variable(nlp["x"].shape[0])
    p = opti.parameter(nlp["p"].shape[0])
    f, g = fun(w, p)
    opti.minimize(f)
    lbg_a, ubg_a = np.asarray(lbg, float), np.asarray(ubg, float)
    eq = lbg_a == ubg_a
    up = ~eq & np.isfinite(ubg_a)
    low = ~eq & np.isfinite(lbg_a)
    if eq.any():
        opti.subject_to(g[np.flatnonzero(eq).tolist()] == lbg_a[eq])
    if up.any():
        opti.subject_to(g[np.flatnonzero(up).tolist()] <= ubg_a[up])
    if low.any():
        opti.subject_to(g[np.flatnonzero(low).tolist()] >= lbg_a[low])
    bx = np.isfinite(ctl._lbx) | np.isfinite(ctl._ubx)
    for i in np.flatnonzero(bx):
        opti.subject_to(opti.bounded(ctl._lbx[i], w[int(i)], ctl._ubx[i]))
    opti.solver("ipopt", {**IPOPT_OPTIONS, "ipopt.max_iter": ctl.config.max_iter * 2,
                         "expand": True})

    def solve(w0: np.ndarray, pvec: np.ndarray) -> tuple[float, bool]:
        opti.set_initial(w, w0)
        opti.set_value(p, pvec)
        t0 = time.perf_counter()
        try:
            opti.solve()
            ok = True
        except RuntimeError:
            ok = False
        return (time.perf_counter() - t0) * 1e3, ok

    return solve
