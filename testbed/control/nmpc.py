"""The risk-constrained NMPC of the paper (section VI), with exact verification and fallbacks.

One call per control period: :meth:`RiskNMPC.step` takes the rear-axle state, the current
Lambda-Field snapshot, the reference path and the risk threshold, and returns a
:class:`ControlResult` whose first control is safe to execute:

1. The map around the robot becomes three smooth fields (:mod:`testbed.control.fields`) that
   the solver, built once (:mod:`testbed.control.ocp`), takes as parameters.
2. Reference states come from the reference path, the last one being the farthest reference
   point inside the known map (:mod:`testbed.control.reference`).
3. The OCP is solved from the previous plan shifted by one period and, when needed (the warm
   plan was rejected or a constraint of the risk/blocked fields is active), from further
   initial guesses: straight and slow, around on the left, around on the right. The cheapest
   *verified* plan wins.
4. Every plan is checked with the exact discrete model (:mod:`testbed.control.verify`). A plan
   over the threshold, entering an unknown or forbidden cell, from a failed solve or over the
   time budget is never executed. Then the controller falls back to, in order: the last good
   plan shifted (re-verified from the current state), the longest verified prefix of a plan
   followed by a stop (braking before the first hazard), or stopping now (always safe in the
   kinematic model: ``r = 0`` at ``v = 0``). ``ControlResult.fallback`` says which and why.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Literal

import numpy as np

from testbed.config import param, validate_fields
from testbed.control.fields import BLOCKED, FieldCrop, evaluate_numpy, prepare_crop
from testbed.control.ocp import NU, NX, FastOCP, OcpSpec, OptiBaseline
from testbed.control.reference import reference_states
from testbed.control.verify import cell_keys, check_step_inputs, sanitize, verify_plan
from testbed.control.verify import warm_up as verify_warm_up
from testbed.errors import ConfigError
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import path as risk_path
from testbed.risk.energy import WheelModel
from testbed.risk.path import Footprint, path_risk


@dataclasses.dataclass(frozen=True)
class NMPCConfig:
    """NMPC settings (paper values by default; speeds and steering default to the robot's).

    Horizon: 30 steps of 0.1 s = 3 s, i.e. 4.5 m at v_max. The kinematic model stops at once,
    so the horizon is set by the avoidance manoeuvre instead: at |delta| <= 11 deg and L = 0.9 m
    the turning radius is 4.6 m and a 1 m lateral shift takes about 4.2 m (2.8 s at v_max);
    30 steps see it through, within the map's 10 m half-width and the lidar's ground range.
    Solve time grows linearly with the number of steps.
    """

    dt_s: float = param(0.1, gt=0.0, doc="control period and model step [s]")
    horizon_steps: int = param(30, ge=3, le=200, doc="prediction steps N_p")
    q_diag: tuple[float, float, float] = param((0.05, 0.05, 0.05), ge=0.0, doc="Q of Z1")
    qn_diag: tuple[float, float, float] = param((1.0, 1.0, 1.0), ge=0.0, doc="Q_N of Z2")
    w_v: float = param(0.1, ge=0.0, doc="w_v of Z3 (v_k - v_max)^2")
    w_dv: float = param(0.0, ge=0.0, doc="optional speed-rate weight (not in the paper)")
    w_ddelta: float = param(0.0, ge=0.0, doc="optional steering-rate weight (not in the paper)")
    v_max_mps: float | None = param(None, gt=0.0, doc="speed bound; default robot.max_speed_mps")
    steer_max_rad: float | None = param(None, gt=0.0, lt=math.pi / 2, doc="|delta| bound")
    solver: Literal["fatrop", "ipopt"] = "ipopt"
    max_iter: int = param(60, ge=1, doc="iteration limit of one inner solve")
    max_outer: int = param(5, ge=1, doc="gather / solve rounds per solve")
    trust_m: float = param(0.5, gt=0.0, doc="position trust region of one gather round [m]")
    time_budget_ms: float = param(80.0, gt=0.0, doc="a step's solves must finish within this")
    n_lat: int = param(3, ge=2, doc="samples across each footprint row")
    lambda_cap_per_m2: float = param(100.0, gt=0.0, doc="lambda cap inside the solver [1/m^2]")
    lambda_blur_cells: int = param(2, ge=0, doc="box-filter radius of lambda for the solver")
    height_dilate_m: float | None = param(
        None, gt=0.0, doc="max-filter radius of H; default half the footprint width + 2 cells"
    )
    blocked_budget: float = param(0.05, gt=0.0, doc="bound on the summed blocked field per step")
    risk_margin: float = param(0.05, ge=0.0, lt=1.0, doc="solver threshold = (1 - margin) thr")
    zero_threshold_j: float = param(1e-6, ge=0.0, doc="thr <= this: lambda > 0 cells blocked")
    solver_floor_j: float = param(1e-3, gt=0.0, doc="smallest threshold given to the solver")
    warm_duals: bool = False  # shifted multipliers as IPOPT warm start (measured: no gain)
    multi_start: Literal["never", "auto", "always"] = "auto"
    avoid_offset_m: float = param(1.8, gt=0.0, doc="lateral offset of the left/right guesses")
    multi_start_period: int = param(
        5, ge=1, doc="auto: also try the other guesses every this many steps near hazards"
    )
    wheel_width_m: float | None = param(None, gt=0.0, doc="footprint: track + this width")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.v_max_mps is not None and self.v_max_mps * self.dt_s > 0.5:
            raise ConfigError("", "v_max_mps", "moves more than 0.5 m per step", self.v_max_mps)


@dataclasses.dataclass(frozen=True, eq=False)
class ControlResult:
    """What one control step returns (world frame, SI units).

    Attributes:
        speed_mps, steer_rad: the control to apply now (first control of the executed plan).
        plan_xy_yaw: ``(N+1, 3)`` executed plan poses (rear axle), the first = current state.
        plan_speeds: ``(N,)`` per-interval speeds of the executed plan.
        exact_risk_j: exact ``E[r]`` of the executed plan (discrete model).
        solve_ms: wall time of the whole step (solves + verification) [ms].
        status: solver status of the executed plan or of the last attempt, and map notes.
        fallback: None when the optimal verified plan is executed, else which fallback and why.
        guess: initial guess the executed plan came from ("warm", "left", ...).
        surrogate_risk_j: the solver's own ``E[r]`` of the plan (NaN for fallbacks).
        cost: Z of the plan (NaN for fallbacks).
        candidates: one line per solve attempt: guess, status, verdict.
        solver_ms: time spent inside the NLP solver [ms].
        iterations: solver iterations summed over attempts.
        reference_xy_yaw: ``(N+1, 3)`` reference states used.
    """

    speed_mps: float
    steer_rad: float
    plan_xy_yaw: np.ndarray
    plan_speeds: np.ndarray
    exact_risk_j: float
    solve_ms: float
    status: str
    fallback: str | None
    guess: str = ""
    surrogate_risk_j: float = float("nan")
    cost: float = float("nan")
    candidates: tuple[str, ...] = ()
    solver_ms: float = 0.0
    iterations: int = 0
    reference_xy_yaw: np.ndarray | None = None


def simulate(state: np.ndarray, controls: np.ndarray, dt: float, wheelbase: float) -> np.ndarray:
    """Roll the paper's discrete Ackermann model: ``(N, 2)`` controls -> ``(N+1, 3)`` poses."""
    out = np.empty((controls.shape[0] + 1, 3))
    out[0] = state
    for k, (v, d) in enumerate(controls):
        x, y, th = out[k]
        out[k + 1] = (
            x + dt * v * math.cos(th),
            y + dt * v * math.sin(th),
            th + dt * v * math.tan(d) / wheelbase,
        )
    return out


@dataclasses.dataclass
class _Candidate:
    name: str
    poses: np.ndarray
    controls: np.ndarray
    cost: float
    surrogate_j: float
    status: str
    ok: bool
    reason: str
    exact_j: float
    w_local: np.ndarray | None = None
    lam: np.ndarray | None = None
    lamx: np.ndarray | None = None


class RiskNMPC:
    """Risk-constrained NMPC for an Ackermann car (see the module docstring).

    Args:
        config: :class:`NMPCConfig`.
        robot: any object with ``wheelbase_m``, ``track_m``, ``wheel_radius_m``, ``mass_kg``,
            ``tyre_stiffness_n_per_m``, ``max_speed_mps``, ``max_steer_rad`` (``RobotConfig``);
            ``wheel_width_m`` is used for the footprint when present.
        baseline: also build the plain Opti + IPOPT formulation (:meth:`solve_baseline`).

    Building the solver takes about a second; do it once per run.
    """

    def __init__(self, config: NMPCConfig, robot: Any, *, baseline: bool = False) -> None:
        self.config = config
        self.robot = robot
        self.wheel = WheelModel.from_robot(robot)
        ww = config.wheel_width_m
        self.footprint = Footprint.for_robot(robot, ww)
        self.v_max = float(config.v_max_mps or robot.max_speed_mps)
        self.steer_max = float(config.steer_max_rad or robot.max_steer_rad)
        self.wheelbase = float(robot.wheelbase_m)
        self._res: float | None = None
        self._ocp: FastOCP | None = None
        self._baseline_wanted = baseline
        self.baseline: OptiBaseline | None = None
        self._last: _Candidate | None = None  # last executed optimal plan (world frame)
        self._last_w: np.ndarray | None = None
        self._last_lam: np.ndarray | None = None
        self._steps = 0
        self.last_problem: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- construction -----------------------------------------------------------------------
    def _spec(self, res: float) -> OcpSpec:
        c = self.config
        reach = self.v_max * c.horizon_steps * c.dt_s
        margin = self.wheelbase + 0.5 * self.footprint.width_m + 3 * res
        half = math.ceil((reach + margin + 2 * res) / res)
        return OcpSpec(
            horizon_steps=c.horizon_steps,
            dt_s=c.dt_s,
            wheelbase_m=self.wheelbase,
            footprint_width_m=self.footprint.width_m,
            rear_row_offset_m=min(self.footprint.row_offsets_m),
            front_row_offset_m=max(self.footprint.row_offsets_m),
            n_sub=1,
            n_lat=c.n_lat,
            crop_cells=2 * half,
            resolution_m=res,
            q_diag=c.q_diag,
            qn_diag=c.qn_diag,
            w_v=c.w_v,
            w_dv=c.w_dv,
            w_ddelta=c.w_ddelta,
            v_max_mps=self.v_max,
            steer_max_rad=self.steer_max,
            mass_kg=self.wheel.mass_kg,
            wheel_radius_m=self.wheel.wheel_radius_m,
            lse_beta_per_m=0.0,
            position_margin_m=margin,
        )

    def ensure_built(self, resolution_m: float) -> FastOCP:
        """Build the solver for maps of this resolution (once; a new resolution rebuilds)."""
        if self._ocp is None or self._res != resolution_m:
            self.spec = self._spec(resolution_m)
            self._ocp = FastOCP(self.spec, self.config.solver, self.config.max_iter)
            if self._baseline_wanted:
                self.baseline = OptiBaseline(self.spec, self.config.max_iter)
            self._res = resolution_m
            risk_path.warm_up()  # the exact check's kernels, before the first step
            verify_warm_up()
        return self._ocp

    def reset(self) -> None:
        """Forget the previous plan (a new run)."""
        self._last = None
        self._last_w = None
        self._last_lam = None
        self._last_lamx = None
        self._steps = 0

    # -- helpers ----------------------------------------------------------------------------
    def _pack(self, poses: np.ndarray, controls: np.ndarray, sigma0: float, origin) -> np.ndarray:
        N = self.config.horizon_steps
        w = np.zeros(self.spec.n_w)
        st = NX + NU
        for k in range(N + 1):
            w[k * st : k * st + 3] = poses[k] - np.array([origin[0], origin[1], 0.0])
            w[k * st + 3] = sigma0
            if k < N:
                w[k * st + NX : k * st + NX + 2] = controls[k]
        return w

    def _unpack(self, w: np.ndarray, origin) -> tuple[np.ndarray, np.ndarray, float]:
        N = self.config.horizon_steps
        st = NX + NU
        poses = np.array([w[k * st : k * st + 3] for k in range(N + 1)])
        poses[:, 0] += origin[0]
        poses[:, 1] += origin[1]
        controls = np.array([w[k * st + NX : k * st + NX + 2] for k in range(N)])
        controls[:, 0] = np.clip(controls[:, 0], 0.0, self.v_max)
        controls[:, 1] = np.clip(controls[:, 1], -self.steer_max, self.steer_max)
        return poses, controls, float(w[N * st + 4])

    def _pursuit(
        self, st: np.ndarray, ref: np.ndarray, offset_m: float, speed: float
    ) -> np.ndarray:
        """Controls of a pure-pursuit rollout along the reference states shifted sideways by
        ``offset_m`` (left positive): the shape of "go around on the left/right"."""
        c = self.config
        N = c.horizon_steps
        nrm = np.stack((-np.sin(ref[:, 2]), np.cos(ref[:, 2])), axis=1)
        path = ref[:, :2] + offset_m * nrm
        # extend the path straight ahead so the look-ahead point always exists
        ext = path[-1] + np.outer(np.arange(1, 30) * 0.3, [np.cos(ref[-1, 2]), np.sin(ref[-1, 2])])
        path = np.vstack((path, ext))
        look = max(2.0, 1.5 * speed)
        u = np.zeros((N, 2))
        x = st.copy()
        for k in range(N):
            d = np.hypot(path[:, 0] - x[0], path[:, 1] - x[1])
            i = int(np.argmin(d))
            j = i + int(np.argmax(d[i:] >= look)) if np.any(d[i:] >= look) else len(path) - 1
            alpha = math.atan2(path[j, 1] - x[1], path[j, 0] - x[0]) - x[2]
            alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
            delta = math.atan2(2.0 * self.wheelbase * math.sin(alpha), max(d[j], 1e-6))
            u[k] = (speed, float(np.clip(delta, -self.steer_max, self.steer_max)))
            x = simulate(x, u[k : k + 1], c.dt_s, self.wheelbase)[1]
        return u

    def _guesses(
        self, st: np.ndarray, ref: np.ndarray, want_all: bool
    ) -> list[tuple[str, np.ndarray]]:
        N = self.config.horizon_steps
        out: list[tuple[str, np.ndarray]] = []
        if self._last is not None:
            shifted = np.vstack((self._last.controls[1:], self._last.controls[-1:]))
            out.append(("warm", shifted))
        else:
            out.append(("straight", self._pursuit(st, ref, 0.0, self.v_max)))
        if want_all:
            side = self.config.avoid_offset_m
            out.append(("slow", self._pursuit(st, ref, 0.0, 0.3 * self.v_max)))
            out.append(("left", self._pursuit(st, ref, side, 0.7 * self.v_max)))
            out.append(("right", self._pursuit(st, ref, -side, 0.7 * self.v_max)))
        del N
        return out

    # -- the control step -------------------------------------------------------------------
    def step(
        self,
        state: Any,
        snapshot: MapSnapshot,
        reference_xy: Any,
        threshold_j: float,
        forbidden: np.ndarray | None = None,
    ) -> ControlResult:
        """One control period (see the module docstring).

        Args:
            state: ``(x_m, y_m, yaw_rad)`` of the rear-axle centre (world frame).
            snapshot: the current Lambda-Field map.
            reference_xy: ``(M, 2)`` reference path (world frame), M >= 2.
            threshold_j: the risk threshold r_threshold [J], >= 0.
            forbidden: optional bool array shaped like the snapshot; True = may not be entered.

        Raises:
            ValueError: non-finite state, negative/non-finite threshold, bad reference or mask.
        """
        t_start = time.perf_counter()
        c = self.config
        st, thr, forbidden = check_step_inputs(state, threshold_j, snapshot, forbidden)
        ocp = self.ensure_built(snapshot.resolution_m)
        deadline = t_start + c.time_budget_ms * 1e-3
        snap, n_bad = sanitize(snapshot)
        notes = [f"map: {n_bad} non-finite cells treated as unknown"] if n_bad else []
        zero = thr <= c.zero_threshold_j
        crop = prepare_crop(
            snap,
            (st[0], st[1]),
            self.spec.crop_cells,
            forbidden=forbidden,
            lambda_cap_per_m2=c.lambda_cap_per_m2,
            height_cap_m=self.wheel.wheel_radius_m,
            dilate_cells=self._dilate_cells(snap.resolution_m),
            block_hazards=zero,
            blur_cells=c.lambda_blur_cells,
        )
        origin = crop.origin_xy

        def known_fn(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            iy, ix = snap.world_to_cell(x, y)
            ok = snap.inside(iy, ix)
            out = np.zeros(ok.shape, bool)
            out[ok] = snap.known[iy[ok], ix[ok]]
            if forbidden is not None:
                out[ok] &= ~forbidden[iy[ok], ix[ok]]
            return out

        ref, _ = reference_states(
            np.asarray(reference_xy, float),
            tuple(st),
            c.horizon_steps,
            self.v_max * c.dt_s,
            known_fn,
            0.5 * snap.resolution_m,
        )
        # the cells under the footprint now: exact sigma_0 and E(v_0) = q0 v_0^2
        pr0 = path_risk(snap, st.reshape(1, 3), [1.0], self.wheel, self.footprint)
        sigma0 = 1.0 - pr0.probability
        q0 = pr0.expected_j
        exempt = cell_keys(pr0.cells[:, 0], pr0.cells[:, 1])  # the same footprint walk
        thr_s = max(thr * (1.0 - c.risk_margin), c.solver_floor_j)
        b = c.blocked_budget
        b0 = b + self._blocked_now(crop, st)
        ref_local = ref - np.array([origin[0], origin[1], 0.0])
        x_init = np.array([st[0] - origin[0], st[1] - origin[1], st[2], sigma0, 0.0])
        p_small = np.concatenate((x_init, ref_local.T.ravel(order="F"), [thr_s, q0, b0, b]))
        coeffs = crop.parameter()

        cands: list[_Candidate] = []
        solver_ms = 0.0
        iters = 0

        def attempt(name: str, controls: np.ndarray, w0: np.ndarray | None, lam0) -> _Candidate:
            nonlocal solver_ms, iters
            if w0 is None:
                controls = self._safe_speeds(st, controls, crop, thr_s)
                poses0 = simulate(st, controls, c.dt_s, self.wheelbase)
                w0 = self._pack(poses0, controls, sigma0, origin)
            if not cands:  # the problem as posed this step (the bench replays it)
                self.last_problem = (w0.copy(), p_small.copy(), coeffs.copy())
            lamx0 = None
            if name == "warm" and self._last_lam is not None and self._last_lamx is not None:
                lam0, lamx0 = self._shift_duals(self._last_lam, self._last_lamx)
            out = ocp.solve(
                w0,
                p_small,
                coeffs,
                lam0,
                lamx0,
                trust_m=c.trust_m,
                max_outer=c.max_outer,
                deadline_s=deadline,
            )
            solver_ms += out.wall_ms
            iters += out.iterations
            poses, u, e_s = self._unpack(out.w, origin)
            # execute the model's own rollout of the controls: exactly what the verifier sees
            poses = simulate(st, u, c.dt_s, self.wheelbase)
            cand = _Candidate(
                name, poses, u, out.cost, e_s, out.status, False, "", float("nan"), out.w, out.lam_g
            )
            if not out.success:
                cand.reason = f"solve failed ({out.status})"
            elif time.perf_counter() > deadline:
                cand.reason = f"solve over the time budget ({c.time_budget_ms:g} ms)"
            else:
                v = verify_plan(
                    snap, poses, u[:, 0], thr, self.wheel, self.footprint, forbidden, exempt
                )
                cand.exact_j = v.exact_risk_j
                cand.ok = v.ok
                cand.reason = v.reason
            cand.lamx = out.lam_x
            cands.append(cand)
            return cand

        # warm attempt first
        guesses = self._guesses(st, ref, c.multi_start == "always")
        first_name, first_u = guesses[0]
        first = attempt(first_name, first_u, None, None)
        more = c.multi_start == "always"
        self._steps += 1
        if c.multi_start == "auto":
            periodic = self._steps % c.multi_start_period == 1 or c.multi_start_period == 1
            more = (not first.ok) or (periodic and self._constraints_active(first, thr_s, crop))
        if more:
            for name, u in self._guesses(st, ref, True)[1:]:
                if time.perf_counter() > deadline:
                    break
                attempt(name, u, None, None)
        good = [x for x in cands if x.ok]
        lines = tuple(
            f"{x.name}: {x.status}; "
            + ("ok" if x.ok else x.reason)
            + (f"; E={x.exact_j:.3f} J" if math.isfinite(x.exact_j) else "")
            for x in cands
        )
        if good:
            best = min(good, key=lambda x: x.cost)
            self._last = best
            self._last_w = best.w_local
            self._last_lam = best.lam
            self._last_lamx = best.lamx if c.warm_duals else None
            return ControlResult(
                speed_mps=float(best.controls[0, 0]),
                steer_rad=float(best.controls[0, 1]),
                plan_xy_yaw=best.poses,
                plan_speeds=best.controls[:, 0].copy(),
                exact_risk_j=best.exact_j,
                solve_ms=(time.perf_counter() - t_start) * 1e3,
                status="; ".join([best.status, *notes]),
                fallback=None,
                guess=best.name,
                surrogate_risk_j=best.surrogate_j,
                cost=best.cost,
                candidates=lines,
                solver_ms=solver_ms,
                iterations=iters,
                reference_xy_yaw=ref,
            )
        why = "; ".join(f"{x.name}: {x.reason}" for x in cands)
        return self._fallback(
            st,
            snap,
            thr,
            forbidden,
            exempt,
            cands,
            why,
            notes,
            t_start,
            solver_ms,
            iters,
            ref,
            lines,
        )

    def _shift_duals(self, lam_g: np.ndarray, lam_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers of the previous plan moved one stage earlier (last stage repeated)."""
        st = NX + NU
        per = NX + 2 + 1  # dynamics, two local risk rows, blocked
        g = lam_g.copy()
        N = self.config.horizon_steps
        body = lam_g[NX : NX + per * N].reshape(N, per)
        g[NX : NX + per * N] = np.vstack((body[1:], body[-1:])).reshape(-1)
        x = lam_x.copy()
        xb = lam_x[: st * N].reshape(N, st)
        x[: st * N] = np.vstack((xb[1:], xb[-1:])).reshape(-1)
        return g, x

    def _dilate_cells(self, res: float) -> int:
        r = self.config.height_dilate_m
        if r is None:
            r = 0.5 * self.footprint.width_m
            return math.ceil(r / res) + 2
        return math.ceil(r / res)

    def _safe_speeds(
        self, st: np.ndarray, controls: np.ndarray, crop: FieldCrop, thr_s: float
    ) -> np.ndarray:
        """An initial guess the solver can start from: speeds cut where the guess would cross a
        hazard faster than the threshold allows (r = thr at K = 1), or enter a blocked cell
        (stop there). A few passes, since slowing down moves the later stages."""
        c = self.config
        N = c.horizon_steps
        u = controls.copy()
        ocp = self._ocp
        per = ocp.n_pts // N  # type: ignore[union-attr]
        n_front = c.n_lat
        R = self.wheel.wheel_radius_m
        for _ in range(4):
            poses = simulate(st, u, c.dt_s, self.wheelbase)
            w = self._pack(poses, u, 1.0, crop.origin_xy)
            px, py = ocp.points_fn(w)  # type: ignore[union-attr]
            px = np.asarray(px, float).reshape(N, per)
            py = np.asarray(py, float).reshape(N, per)
            f = evaluate_numpy(crop.coeffs, px, py, crop.resolution_m)  # (3, N, per)
            lam_on = f[0, :, : 2 * n_front].max(axis=1) > 1e-3
            h = np.minimum(f[1, :, 2 * n_front :].max(axis=1) / R, 1.0)
            c2 = np.maximum(2.0 * h - h * h, 1e-9)
            v_safe = 0.9 * np.sqrt(2.0 * thr_s / (self.wheel.mass_kg * c2))
            blocked = f[2].sum(axis=1) > 0.5 * c.blocked_budget
            changed = False
            for k in range(N):
                if blocked[k]:
                    if np.any(u[k:, 0] > 0.0):
                        u[k:, 0] = 0.0
                        changed = True
                    break
                if lam_on[k] and u[k, 0] > v_safe[k]:
                    u[k, 0] = v_safe[k]
                    changed = True
            if not changed:
                break
        return u

    def _blocked_now(self, crop: FieldCrop, st: np.ndarray) -> float:
        """Summed blocked field at the stage-0 sample points with v = 0 (relaxes stage 0)."""
        N = self.config.horizon_steps
        w = self._pack(
            simulate(st, np.zeros((N, 2)), self.config.dt_s, self.wheelbase),
            np.zeros((N, 2)),
            1.0,
            crop.origin_xy,
        )
        px, py = self._ocp.points_fn(w)  # type: ignore[union-attr]
        per_stage = self._ocp.n_pts // N  # type: ignore[union-attr]
        px = np.asarray(px, float).reshape(-1)[:per_stage]
        py = np.asarray(py, float).reshape(-1)[:per_stage]
        vals = evaluate_numpy(crop.coeffs[BLOCKED : BLOCKED + 1], px, py, crop.resolution_m)
        return float(np.sum(vals))

    def _constraints_active(self, cand: _Candidate, thr_s: float, crop: FieldCrop) -> bool:
        """Whether the risk or blocked fields shape the plan (then other optima may exist)."""
        if math.isfinite(cand.surrogate_j) and cand.surrogate_j > 0.3 * thr_s:
            return True
        # hazards or blocked cells near the planned footprint
        xy = cand.poses[:, :2] - np.asarray(crop.origin_xy)
        vals = evaluate_numpy(crop.coeffs, xy[:, 0], xy[:, 1], crop.resolution_m)
        # blocked cells (curbs, closed lanes) are always near on a road: only hazards count
        return bool(np.any(vals[0] > 0.0) or not cand.ok)

    def _fallback(
        self,
        st,
        snap,
        thr,
        forbidden,
        exempt,
        cands,
        why,
        notes,
        t_start,
        solver_ms,
        iters,
        ref,
        lines,
    ) -> ControlResult:
        c = self.config
        N = c.horizon_steps

        def check(u: np.ndarray) -> tuple[bool, np.ndarray, float]:
            poses = simulate(st, u, c.dt_s, self.wheelbase)
            v = verify_plan(
                snap, poses, u[:, 0], thr, self.wheel, self.footprint, forbidden, exempt
            )
            return v.ok, poses, v.exact_risk_j

        chosen: tuple[str, np.ndarray, np.ndarray, float] | None = None
        bases: list[tuple[str, np.ndarray]] = []
        if self._last is not None:
            shifted = np.vstack((self._last.controls[1:], [[0.0, 0.0]]))
            ok, poses, e = check(shifted)
            if ok:
                chosen = ("last good plan shifted", shifted, poses, e)
            bases.append(("last good plan", shifted))
        for x in sorted(cands, key=lambda x: x.cost):
            if np.all(np.isfinite(x.controls)):
                bases.append((f"{x.name} plan", x.controls))
        if chosen is None:
            for name, u in bases:
                # the longest prefix that verifies when followed by a stop (binary search)
                lo, hi = 0, N
                best_u = None
                while lo < hi:
                    mid = (lo + hi + 1) // 2
                    trial = u.copy()
                    trial[mid:, 0] = 0.0
                    ok, poses, e = check(trial)
                    if ok:
                        lo, best_u = mid, (trial, poses, e)
                    else:
                        hi = mid - 1
                if best_u is not None and lo > 0:
                    chosen = (
                        f"braking to a stop before the first hazard ({name}, {lo} steps)",
                        *best_u,
                    )
                    break
        if chosen is None:
            u = np.zeros((N, 2))
            poses = simulate(st, u, c.dt_s, self.wheelbase)
            pr = path_risk(snap, poses, u[:, 0], self.wheel, self.footprint)
            chosen = ("stop", u, poses, pr.expected_j)
        name, u, poses, e = chosen
        # the fallback's controls become the plan to shift next time
        self._last = _Candidate(name, poses, u, float("nan"), float("nan"), "fallback", True, "", e)
        self._last_w = None
        self._last_lam = None
        self._last_lamx = None
        status = "; ".join([cands[-1].status if cands else "not solved", *notes])
        return ControlResult(
            speed_mps=float(u[0, 0]),
            steer_rad=float(u[0, 1]),
            plan_xy_yaw=poses,
            plan_speeds=u[:, 0].copy(),
            exact_risk_j=float(e),
            solve_ms=(time.perf_counter() - t_start) * 1e3,
            status=status,
            fallback=f"{name}: {why}" + (f" ({'; '.join(notes)})" if notes else ""),
            guess="fallback",
            candidates=lines,
            solver_ms=solver_ms,
            iterations=iters,
            reference_xy_yaw=ref,
        )
