"""The controller: :class:`CorridorNMPC` ties the parts together, one control step at a time.

Each step: the frame on the reference path, the planner's view of the map and its sampling
(:mod:`~testbed.control.corridor.profiles`); one corridor per route policy, best first
(:mod:`~testbed.control.corridor.route`); for each until a plan passes, the solves from the
warm start and the pursuit guesses (:mod:`~testbed.control.corridor.solve`) of the NLP
(:mod:`~testbed.control.corridor.nlp`); every plan re-rolled on the exact model and verified
(:func:`testbed.control.verify.verify_plan`); the cheapest verified plan is returned. When no
solve gives one, the step returns no plan (``ControlResult.no_plan`` says why) and the shield
around the controller (:mod:`testbed.control.shield`) falls back; :meth:`CorridorNMPC.adopt_plan`
then takes what it executed as the next warm start.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from testbed.compiled import NativeMode, readonly, use_kernels
from testbed.control.corridor.nlp import NLPConfig, NLPPart
from testbed.control.corridor.profiles import (
    ProfileConfig,
    ProfilesPart,
    _ck,
    _frame,
    reference_offsets,
)
from testbed.control.corridor.route import RouteConfig, RoutePart, _Corridor, _onto_route
from testbed.control.corridor.solve import SolvePart
from testbed.control.nmpc import ControlResult, NMPCConfig
from testbed.control.reference import (
    KNOWN_SAMPLE_M,
    PathGeometry,
    path_geometry,
    reference_states,
)
from testbed.control.verify import (
    check_step_inputs,
    plan_footprint,
    sanitize,
    start_risk,
    verify_plan,
)
from testbed.mapping.config import MapperConfig
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk.energy import WheelModel


class _Attempt(NamedTuple):
    """One solve of a control step and its exact verdict."""

    ok: bool  # solved, verified and in time: may be executed
    w: np.ndarray  # the NLP's solution vector
    cost: float  # its cost (inf when not ok)
    exact_risk_j: float
    status: str  # the solver's return status
    guess: str  # "policy/initial guess"
    poses: np.ndarray  # re-rolled on the exact model
    controls: np.ndarray
    why: str  # why it was rejected ("" when ok)
    duals: tuple[np.ndarray, np.ndarray]  # (lam_x, lam_g), to warm-start the next step


class CorridorNMPC(ProfilesPart, RoutePart, NLPPart, SolvePart):
    """Risk-constrained NMPC with corridor profiles (see :mod:`testbed.control.corridor`).

    The parts are mixins over one state: the profiles (:class:`ProfilesPart`), the route
    choice (:class:`RoutePart`), the NLP (:class:`NLPPart`), the solvers and guesses
    (:class:`SolvePart`); :meth:`step` ties them together.

    Args:
        config: the paper's settings (:class:`~testbed.control.nmpc.NMPCConfig`).
        robot: ``RobotConfig`` (or an object with the same attributes).
        lateral_margin_m, route_tolerance_m: the route's settings
            (:class:`~testbed.control.corridor.route.RouteConfig`, ``route_config``).
        contact_lead_m, occlusion_gap_m: the profiles' settings
            (:class:`~testbed.control.corridor.profiles.ProfileConfig`, ``profile_config``).
        use_numba: the corridor's loops as compiled kernels
            (:mod:`~testbed.control.corridor_kernels`, the same results): None when numba is
            importable, False the Python reference, True requires them.
        native: the NLP's functions as a native library (:mod:`~testbed.control.native`, the
            same results, ~20 % faster solves): ``"cached"`` when one was built before,
            ``"build"`` compiles it when missing (about 10 s, once), ``"off"`` never.
            Which was used is in :attr:`native_note`.
        on_native_build: called with a one-line note before a native build starts.
    """

    def __init__(
        self,
        config: NMPCConfig,
        robot: Any,
        *,
        lateral_margin_m: float = 0.1,
        contact_lead_m: float = 0.2,
        route_tolerance_m: float = 0.3,
        occlusion_gap_m: float = 0.6,
        use_numba: bool | None = None,
        native: NativeMode = "cached",
        on_native_build: Any = None,
    ) -> None:
        self.config = config
        self.native = native
        self._on_native_build = on_native_build
        self.native_note = "not built yet"
        self.native_library: str | None = None  # the library IPOPT loaded its functions from
        self.native_build_s = 0.0
        self.robot = robot
        self.wheel = WheelModel.from_robot(robot)
        self.v_max = float(config.v_max_mps or robot.max_speed_mps)
        self.steer_max = float(config.steer_max_rad or robot.max_steer_rad)
        self.wheelbase = float(robot.wheelbase_m)
        # the exact check's footprint, also the shield's: rows at the tyres' contact points
        self.footprint = plan_footprint(robot, contact_lead_m, config.wheel_width_m)
        width = self.footprint.width_m
        self.profile_config = ProfileConfig(contact_lead_m=contact_lead_m,
                                            occlusion_gap_m=occlusion_gap_m)
        self.route_config = RouteConfig(lateral_margin_m=lateral_margin_m,
                                        route_tolerance_m=route_tolerance_m)
        self.nlp_config = NLPConfig()
        self.half_width_m = 0.5 * width + lateral_margin_m
        # see _choose_band
        self._margin_cells = math.ceil(lateral_margin_m / self.profile_config.lateral_m)
        self.lead_m = contact_lead_m
        self._kernels_on = use_kernels(use_numba, _ck is not None)
        self.committed: str | None = None  # the route policy of the last executed plan
        mapping = MapperConfig.for_robot(robot)  # what the mapper calls a measured hazard
        self._h_safe_m = mapping.h_safe_m
        self._lambda_max_per_m2 = mapping.lambda_max_per_m2
        n = config.horizon_steps
        reach = self.v_max * n * config.dt_s
        self._init_profiles(reach + self.wheelbase + contact_lead_m + 1.0)
        # smallest turning radius of the kinematic model: the lateral shift it can still make
        # over a distance D ahead (an S-bend back to the same heading) is D^2 / (4 R_min)
        self._r_min_m = self.wheelbase / math.tan(self.steer_max)
        self._solver: Any = None
        self._solver_robust: Any = None
        self._last_plan: tuple[np.ndarray, np.ndarray] | None = None  # (poses, controls)
        self._last_w: np.ndarray | None = None
        self._last_duals: tuple[np.ndarray, np.ndarray] | None = None  # (lam_x, lam_g)
        self.last_problem: tuple[np.ndarray, np.ndarray] | None = None  # (guess, parameters)
        self._derivatives: dict[str, ca.Function] | None = None  # set by _nlp
        self._problem: tuple[Any, dict[str, Any]] | None = None  # nlpsol's (problem, options)
        self.build_s = 0.0

    def reset(self) -> None:
        """Forget the warm start (a new run)."""
        self._last_plan = None
        self._last_w = None
        self._last_duals = None
        self.committed = None

    def step(
        self,
        state: Any,
        snapshot: MapSnapshot,
        reference_xy: Any,
        threshold_j: float,
        forbidden: np.ndarray | None = None,
    ) -> ControlResult:
        """One control period: the plan from the rear-axle ``state`` (x, y, yaw), the current
        map, the ``(M, 2)`` reference path and the risk threshold [J]; ``forbidden``: an
        optional bool mask shaped like the map (True: may not be entered). The first control
        of the returned plan is safe to execute (verified exactly, or a fallback).

        Raises:
            ValueError: non-finite state, negative/non-finite threshold, bad reference or mask.
        """
        self.ensure_built()  # once per run; not part of a step's time budget
        t_start = time.perf_counter()
        c = self.config
        st, thr, forbidden = check_step_inputs(state, threshold_j, snapshot, forbidden)
        snapshot, n_bad = sanitize(snapshot)
        ref = np.asarray(reference_xy, float)
        geo = path_geometry(ref)
        origin, tangent = _frame(geo, st, self.profile_config.knot_m, snapshot,
                                 self._kernels_on)
        snapshot = self._planner_view(snapshot, origin, tangent)
        notes = f"{n_bad} non-finite map cells treated as unknown; " if n_bad else ""
        n, dt = c.horizon_steps, c.dt_s
        # the cells under the car now: exempt from the unknown check, and counted at the
        # current speed, as in the exact model
        exempt, standing = start_risk(snapshot, st, self.footprint)
        now_lam = float(np.sum(standing.lambdas) * snapshot.cell_area_m2)
        now_h = float(standing.max_height_m)
        xr = self._reference_states(ref, geo, st, snapshot)
        d0 = float((st[:2] - origin) @ np.array([-tangent[1], tangent[0]]))
        s0 = float((st[:2] - origin) @ tangent)  # in [0, knot_m) inside the segment
        # heading relative to the frame's tangent
        psi0 = math.atan2(math.sin(st[2]) * tangent[0] - math.cos(st[2]) * tangent[1],
                          math.cos(st[2]) * tangent[0] + math.sin(st[2]) * tangent[1])
        blocked, hard, lam_da, hgt = self._sample(snapshot, forbidden, origin, tangent, exempt,
                                                  thr)
        thr_solver = max(thr * (1.0 - c.risk_margin), 0.0)
        deadline = t_start + c.time_budget_ms * 1e-3

        # the discrete choice: one corridor per route policy, best first (module docstring)
        corridors: list[_Corridor] = []
        seen = set()
        ok, ok_hard = self._footprint_free(~blocked), self._footprint_free(~hard)
        cache: dict = {}
        # a curved reference (a searched route) bends away from the straight frame
        ref_d = reference_offsets(geo, origin, tangent, self._stations)
        # past the reference's end there is nothing to drive to: the band there does not steer
        ref_end_s = float((geo.points_xy[-1] - origin) @ tangent)
        for policy in ("reference", "left", "right"):
            cor = self._corridor(ok, ok_hard, lam_da, hgt, s0, d0, psi0, policy, cache, ref_d,
                                 ref_end_s)
            # bytes of the rounded bands: as tuples of floats, but without a Python float each
            # (the bands are lattice values, so no -0.0 / 0.0 pair can tell them apart)
            key = (round(cor.s_end, 2), np.round(cor.lo, 2).tobytes(),
                   np.round(cor.hi, 2).tobytes())
            if key not in seen:
                seen.add(key)
                corridors.append(cor)
        s_needed = s0 + self._s_needed(n, dt)
        # a route that a known obstacle closes is the last resort; then the route already
        # being driven (no dithering between sides), the reference, the longest reach
        corridors.sort(key=lambda cr: (cr.hard_end, cr.name != self.committed,
                                       cr.name != "reference", -min(cr.s_end, s_needed)))

        candidates = []
        results: list[_Attempt] = []
        solver_ms = 0.0
        iters = 0
        for cor in corridors:
            policy = cor.name
            if any(r.ok for r in results):
                break
            if time.perf_counter() > deadline:
                candidates.append(f"{policy}: skipped (time budget)")
                continue
            lo, hi, los, his, lam, h, h_span = self._coefficients(cor)
            xr_route = _onto_route(xr, cor, origin, tangent)
            pvec = np.concatenate([
                st, xr_route.reshape(-1),
                origin, tangent, lo, hi, los, his, lam, h, h_span,
                [cor.s_end, thr_solver, now_lam, now_h, 1.0 if thr > c.zero_threshold_j else 0.0],
            ])
            # initial guesses, made when first tried (most steps need only the warm one)
            guesses: list[tuple[str, Any, Any, dict]] = []
            if self._last_w is not None and policy == self.committed:
                warm = self._shifted_warm(st)
                with_duals = self._last_duals is not None
                guesses.append(("warm", lambda w=warm: w,
                                self._solver_warm if with_duals else self._solver,
                                self._shifted_duals() if with_duals else {}))
            pursuit = functools.cache(functools.partial(self._guess, st, cor, origin, tangent,
                                                        thr))
            guesses.append(("pursuit", pursuit, self._solver, {}))
            guesses.append(("pursuit/monotone", pursuit, self._solver_robust, {}))
            self.last_problem = (guesses[0][1](), pvec)
            for gname, make_guess, solver, duals in guesses:
                if time.perf_counter() > deadline:  # a late plan would be rejected anyway
                    candidates.append(f"{policy}/{gname}: skipped (time budget)")
                    break
                w0 = np.clip(make_guess(), self._guess_lo, self._guess_hi)  # see _build
                t0 = time.perf_counter()
                try:
                    sol = solver(x0=w0, p=pvec, **duals)
                    stats = solver.stats()
                    status = stats.get("return_status", "?")
                    success = bool(stats.get("success", False)) or status in (
                        "Solve_Succeeded", "Solved_To_Acceptable_Level")
                    iters += int(stats.get("iter_count", 0))
                    w = sol["x"]
                    cost = float(sol["f"][0])
                    duals_out = (sol["lam_x"], sol["lam_g"])
                except RuntimeError as exc:  # solver crash: a failed attempt, never fatal
                    status, success, w, cost = f"error: {exc}", False, None, math.inf
                solver_ms += (time.perf_counter() - t0) * 1e3
                if w is None:
                    candidates.append(f"{policy}/{gname}: {status}")
                    continue
                poses, controls = self._unpack(w)
                # re-roll the exact discrete model so what is verified is what the model does
                poses = self._simulate(st, controls)
                verdict = verify_plan(snapshot, poses, controls[:, 0], thr, self.wheel,
                                      self.footprint, forbidden, exempt)
                late = time.perf_counter() > deadline
                ok = success and verdict.ok and not late
                why = "" if ok else ("solve failed" if not success else
                                     verdict.reason or "over the time budget")
                if late and success and verdict.ok:
                    why = f"over the time budget ({c.time_budget_ms:g} ms)"
                candidates.append(f"{policy}/{gname}: {status}; " + (why or "verified"))
                results.append(_Attempt(ok, w, cost if ok else math.inf, verdict.exact_risk_j,
                                        status, policy + "/" + gname, poses, controls, why,
                                        duals_out))
                if ok:
                    break
        good = [r for r in results if r.ok]
        if good:
            best = min(good, key=lambda r: r.cost)
            self._last_w = best.w
            self._last_duals = best.duals
            self._last_plan = (best.poses, best.controls)
            self.committed = best.guess.split("/")[0]
            return ControlResult(
                speed_mps=float(best.controls[0, 0]), steer_rad=float(best.controls[0, 1]),
                plan_xy_yaw=best.poses, plan_speeds=best.controls[:, 0].copy(),
                plan_steers=best.controls[:, 1].copy(), exact_risk_j=best.exact_risk_j,
                solve_ms=(time.perf_counter() - t_start) * 1e3, status=notes + best.status,
                no_plan=None, guess=best.guess, cost=best.cost,
                candidates=tuple(candidates), solver_ms=solver_ms, iterations=iters,
                reference_xy_yaw=xr,
            )
        reason = "; ".join(r.why for r in results) or "; ".join(candidates) or "no candidate"
        return ControlResult(
            speed_mps=0.0, steer_rad=0.0, plan_xy_yaw=None, plan_speeds=None, plan_steers=None,
            exact_risk_j=math.nan, solve_ms=(time.perf_counter() - t_start) * 1e3,
            status=notes + "no verified plan", no_plan=reason, guess="",
            candidates=tuple(candidates), solver_ms=solver_ms, iterations=iters,
            reference_xy_yaw=xr)

    def _reference_states(self, ref: np.ndarray, geo: PathGeometry, st: np.ndarray,
                          snapshot: MapSnapshot) -> np.ndarray:
        """The paper's reference states (:func:`~testbed.control.reference.reference_states`,
        up to the known map's edge) along ``ref``, whose geometry ``geo`` is; compiled when the
        kernels are on: the same floats, ~0.15 ms less a step."""
        n, step_m = self.config.horizon_steps, self.v_max * self.config.dt_s
        if self._kernels_on and _ck is not None:
            xr, _ = _ck.reference_states(
                geo.points_xy, geo.d_xy, geo.d_len2_m2, geo.d_s_cum_m, geo.d_len_m, geo.s_cum_m,
                geo.d_heading_rad, float(st[0]), float(st[1]), float(st[2]), n, step_m,
                KNOWN_SAMPLE_M, readonly(snapshot.known, bool), float(snapshot.origin_xy[0]),
                float(snapshot.origin_xy[1]), float(snapshot.resolution_m))
            return xr
        return reference_states(ref, tuple(st), n, step_m, snapshot.known_at)[0]


    def _s_needed(self, n: int, dt: float) -> float:
        return self.v_max * n * dt + self.wheelbase + self.lead_m


    def adopt_plan(self, poses: np.ndarray, controls: np.ndarray) -> None:
        """The plan that was executed instead of this controller's (the shield's fallback):
        the next step's warm start shifts it (no multipliers: it is not a solution). A plan of
        another length (a braking stop longer than the horizon) is cut to the horizon, or held
        at a stop to fill it, and rolled out again from its first pose."""
        poses = np.array(poses, float)
        controls = np.array(controls, float)
        n = self.config.horizon_steps
        if controls.shape[0] != n:
            held = np.zeros((max(n - controls.shape[0], 0), 2))
            if controls.shape[0]:
                held[:, 1] = controls[-1, 1]
            controls = np.vstack([controls[:n], held])
            poses = self._simulate(poses[0], controls)
        self._last_plan = (poses, controls)
        self._last_w = np.concatenate([poses.reshape(-1), controls.reshape(-1)])
        self._last_duals = None


def prebuilt_native(robot: Any, on_build: Any = None) -> CorridorNMPC:
    """A corridor NMPC for ``robot`` (default settings, the closed loop's NLP), built with
    ``native="build"``: its native library is compiled now if it is not cached yet
    (``testbed compile``, and the benchmarks before they time anything). ``on_build`` as
    ``on_native_build``; the outcome is in the controller's ``native_*`` attributes."""
    ctl = CorridorNMPC(NMPCConfig(), robot, native="build", on_native_build=on_build)
    ctl.ensure_built()
    return ctl
