"""Solving the NLP: IPOPT's options, the solvers (native library or expression graphs), the
initial guesses, warm starts with shifted duals, and where IPOPT would move a starting point.

Three solvers of the one NLP (:mod:`testbed.control.corridor.nlp`), built once
(:meth:`SolvePart._build`): the first-guess solver (adaptive barrier), the warm one (the last
plan shifted, with its shifted multipliers, a monotone barrier from a small mu) and the robust
one (monotone, tight tolerance: tried last, only when the others failed). Their functions are
native code when a library is cached or built (:mod:`testbed.control.native`), called through
bound numpy buffers (:mod:`testbed.control.nlp_call`).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from testbed.control import kinematics, map_view, verify
from testbed.control.corridor.profiles import _ck
from testbed.control.native import library_options, native_nlp
from testbed.control.nlp_call import BufferedNLP
from testbed.risk import path as risk_path

if TYPE_CHECKING:
    from testbed.control.corridor.route import _Corridor


# Adaptive barrier and a 1e-4 optimality tolerance: half the iterations of the defaults on
# replayed closed-loop problems (p50 12 -> 6). Feasibility keeps IPOPT's own tolerance, the
# solver threshold a 5 % margin, and every plan is verified exactly before it is executed.
IPOPT_MONOTONE = {"ipopt.mu_strategy": "monotone", "ipopt.tol": 1e-6,
                   "ipopt.acceptable_tol": 1e-4}
# The warm start is the last solution shifted, multipliers included: already close to the
# central path at a small barrier. A monotone barrier from mu = 1e-5 stays near it; the adaptive
# one re-centres from 1e-2 and pays a quality-function search per iteration. On 673 warm solves
# of three closed-loop runs (0 J, 3 J seed 1, 40 J): mean 5.2 -> 4.6 ms, 2.4 -> 2.0 iterations,
# none failed; from 1e-7 two hit the 50-iteration limit, from 1e-4 the mean was 5.8 ms.
# MUMPS's own matrix scaling is off there too: near the solution the KKT matrix is well scaled,
# and computing the scaling costs 7 % of a warm solve (same iterates to 1e-6 on those problems).
#
# A warm solve may also stop at IPOPT's acceptable level as soon as one iterate reaches it (scaled
# optimality error <= 3e-2, constraint violation <= 2e-3, complementarity <= 1e-3), in the
# spirit of a real-time iteration: the next step goes on from this plan. Most warm solves need
# one Newton step, but the pushes above cut it to ~95 % (fraction to the boundary), and a second
# iteration only removed the remaining 5 %. 3 J replay: 138 instead of 75 of 150 solves in one
# iteration. On its 149 warm problems (69 stopped at the acceptable level) the first commanded
# speed is within 4.6e-3 m/s (p99 8e-4) and the steering within 2.8e-4 rad of the fully
# converged plan's, and the cost at most 0.009 higher (2.3 % of the cost there).
# Every plan is still verified exactly before it is executed. Smaller pushes would also save
# iterations, but they let IPOPT stop next to the warm start, and the 0 J run then slowed down
# in front of the bump instead of going around it.
# fast_step_computation: no residual check of the (well-conditioned) KKT solves, hence no
# iterative refinement; on the 3 J replay the plans differ by at most 8e-13 m/s, with the same
# iteration counts, ~0.1 ms a step faster.
IPOPT_WARM = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "monotone",
               "ipopt.mu_init": 1e-5, "ipopt.mumps_permuting_scaling": 0, "ipopt.mumps_scaling": 0,
               "ipopt.acceptable_iter": 1, "ipopt.acceptable_tol": 3e-2,
               "ipopt.acceptable_constr_viol_tol": 2e-3, "ipopt.acceptable_compl_inf_tol": 1e-3,
               "ipopt.fast_step_computation": "yes"}
# calc_lam_p: CasADi would otherwise evaluate the constraints' Jacobian in the ~470 parameters
# after every solve, for multipliers nobody reads (6 ms of a 10 ms solve on a free road).
# mumps_pivot_order 0: MUMPS orders the KKT matrix by AMD instead of its automatic choice (AMF
# here), which it recomputes in every solve: on the 150 warm problems of the 3 J replay, solved
# back to back in turns, 0.06-0.09 ms less a solve (of ~1.65 ms), plans within 5e-14 m/s.
IPOPT_OPTIONS = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "calc_lam_p": False,
    "ipopt.mu_strategy": "adaptive", "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-3,
    "ipopt.acceptable_iter": 5, "ipopt.mu_init": 1e-2, "ipopt.mumps_pivot_order": 0,
}


class SolvePart:
    """Building and feeding the solvers: a part of
    :class:`~testbed.control.corridor.CorridorNMPC` (its state: the solvers, their bounds, the
    last executed plan and multipliers)."""

    @property
    def native_options(self) -> dict[str, Any]:
        """The ``nlpsol`` options of the first-guess solver, which the native library's
        functions are generated with (part of its cache key): IPOPT's, and the staged NLP's
        derivative functions (``grad_f``, ``jac_g``, ``hess_lag``, assembled by
        :func:`testbed.control.staged_nlp.staged_nlp`)."""
        if self._derivatives is None:
            self._nlp()
        assert self._derivatives is not None
        return {**IPOPT_OPTIONS, "ipopt.max_iter": self.config.max_iter * 2,
                **self._derivatives}

    def _build(self) -> None:
        t0 = time.perf_counter()
        nlp, lbg, ubg, n = self._nlp()
        opts = self.native_options
        lib = native_nlp(nlp, opts, self.native, name="corridor_nmpc",
                         on_build=self._on_native_build)
        self.native_note, self.native_build_s = lib.note, lib.build_s
        self._problem = (nlp, opts)
        if lib.library is not None:
            # the library exports its own derivative functions: not the graphs' options
            library = (str(lib.library), library_options(opts))
            try:
                self._solver = ca.nlpsol("corridor_nmpc", "ipopt", *library)
            except RuntimeError as exc:  # a library that does not load: the graphs then
                first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "?"
                self.native_note = f"expression graphs ({lib.library} did not load: {first})"
            else:
                self._problem, self.native_library = library, library[0]
        if self.native_library is None:
            self._solver = self.nlpsol("corridor_nmpc", {})
        # the monotone barrier at a tight tolerance: slower, but it converges on the few
        # problems where the adaptive one fails (tried last, only when the others failed)
        self._solver_robust = self.nlpsol("corridor_nmpc_monotone", IPOPT_MONOTONE)
        # the shifted last plan with its shifted duals: IPOPT starts from both instead of
        # estimating the multipliers (replayed steps: about a quarter fewer iterations). It
        # gives up after 50 iterations: a shifted plan that needs more is far from the new
        # optimum (a hazard just came into view) and the pursuit guess then converges in a
        # fraction of the 120 the warm start would still spend (replayed closed-loop 3 J run:
        # slowest step 313 -> 211 ms, same plans; on 673 warm solves of three closed-loop runs
        # the slowest took 40 iterations)
        self._solver_warm = self.nlpsol("corridor_nmpc_warm", {
            **IPOPT_WARM, "ipopt.max_iter": min(50, opts["ipopt.max_iter"])})
        where = {tag: i for i, tag in enumerate(self._row_tags)}
        self._g_shift = np.array([where.get((k + 1, kind), i)
                                  for i, (k, kind) in enumerate(self._row_tags)])
        self._lbg, self._ubg = np.array(lbg, float), np.array(ubg, float)
        w = nlp["x"]
        lbx = np.full(w.shape[0], -np.inf)
        ubx = np.full(w.shape[0], np.inf)
        nu0 = 3 * (n + 1)
        lbx[nu0::2], ubx[nu0::2] = 0.0, self.v_max
        lbx[nu0 + 1 :: 2], ubx[nu0 + 1 :: 2] = -self.steer_max, self.steer_max
        self._lbx, self._ubx = lbx, ubx
        self._guess_lo, self._guess_hi = _inside_ipopt_push(lbx, ubx)
        # called through bound numpy buffers (testbed.control.nlp_call), the bounds, which
        # never change, set once: no conversion of the inputs and outputs in every call
        bounds = {"lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        self._solver, self._solver_robust, self._solver_warm = (
            BufferedNLP(f, bounds) for f in (self._solver, self._solver_robust,
                                              self._solver_warm))
        self._n = n
        map_view.warm_up()
        risk_path.warm_up()
        verify.warm_up()
        if self._kernels_on:
            assert _ck is not None
            _ck.warm_up()
        self.build_s = time.perf_counter() - t0

    def ensure_built(self) -> None:
        if self._solver is None:
            self._build()

    def nlpsol(self, name: str, options: dict[str, Any]) -> ca.Function:
        """An IPOPT solver of the controller's NLP as its own solvers have it (the native
        library when one was loaded, else the expression graphs with their derivative
        functions), with ``options`` over the first-guess solver's. Built on first use."""
        if self._problem is None:
            self.ensure_built()
        assert self._problem is not None
        problem, base = self._problem
        return ca.nlpsol(name, "ipopt", problem, {**base, **options})

    def _guess(
        self, state: np.ndarray, cor: _Corridor, origin: np.ndarray, tangent: np.ndarray,
        threshold_j: float,
    ) -> np.ndarray:
        """Pure pursuit of the route, slowing for the hazards on it (the analytic speed for the
        threshold at each hazard station) and stopping before the corridor's end: a nearly
        feasible initial guess."""
        c = self.config
        n, dt, L = c.horizon_steps, c.dt_s, self.wheelbase
        nrm = np.array([-tangent[1], tangent[0]])
        # speed cap along the leading-row station: hazards within the threshold, then braking
        decel = 1.0  # m/s^2, gentle
        caps = self._hazard_caps(cor, threshold_j)
        ds = np.clip(cor.stations[None, :] - cor.stations[:, None], 0.0, None)
        caps = np.min(np.sqrt(caps[None, :] ** 2 + 2.0 * decel * ds) + np.where(
            cor.stations[None, :] >= cor.stations[:, None], 0.0, np.inf), axis=1)
        caps = np.minimum(caps, 0.9 * self.v_max)
        xs = state.copy()
        poses = [xs.copy()]
        controls = []
        for _ in range(n):
            s_r = float((xs[:2] - origin) @ tangent)
            s_look = s_r + max(1.5, 1.5 * L)
            d_look = float(np.interp(s_look, cor.stations, cor.route))
            goal = origin + s_look * tangent + d_look * nrm
            alpha = math.atan2(goal[1] - xs[1], goal[0] - xs[0]) - xs[2]
            alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
            ld = math.hypot(goal[0] - xs[0], goal[1] - xs[1])
            delta = float(np.clip(math.atan2(2 * L * math.sin(alpha), ld), -self.steer_max,
                                  self.steer_max))
            s_lead = s_r + L + self.lead_m
            room = cor.s_end - s_lead - 0.05
            v = float(np.clip(math.sqrt(max(room, 0.0) * 2.0 * decel), 0.0, self.v_max))
            # ... and while a hazard is between the rows (the straddle bound of _nlp)
            span = np.linspace(s_lead - L, s_lead + 0.3, 8)
            v = min(v, float(np.min(np.interp(span, cor.stations, caps))))
            controls.append((v, delta))
            xs = np.array(kinematics.advance(xs[0], xs[1], xs[2], v, delta, dt, L))
            poses.append(xs.copy())
        return np.concatenate([np.asarray(poses).reshape(-1), np.asarray(controls).reshape(-1)])

    # -- the control step -------------------------------------------------------------------


    def _simulate(self, st: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The model's rollout (:func:`~testbed.control.kinematics.rollout`; compiled when the
        kernels are on: the same poses, ~50 us less a call)."""
        if self._kernels_on and _ck is not None:
            return _ck.rollout(np.ascontiguousarray(st, float),
                               np.ascontiguousarray(controls, float), self.config.dt_s,
                               self.wheelbase)
        return kinematics.rollout(st, controls, self.config.dt_s, self.wheelbase)

    def _shifted_warm(self, st: np.ndarray) -> np.ndarray:
        assert self._last_plan is not None
        _, controls = self._last_plan
        shifted = np.vstack([controls[1:], controls[-1:]])
        poses = self._simulate(st, shifted)
        return np.concatenate([poses.reshape(-1), shifted.reshape(-1)])

    def _shifted_duals(self) -> dict[str, np.ndarray]:
        """The last executed solve's multipliers moved one stage on, as the plan is
        (:meth:`_shifted_warm`); the last stage keeps its own."""
        assert self._last_duals is not None
        lam_x, lam_g = self._last_duals
        n = self._n
        X = lam_x[: 3 * (n + 1)].reshape(n + 1, 3)
        U = lam_x[3 * (n + 1) :].reshape(n, 2)
        lam_x = np.concatenate([np.vstack([X[1:], X[-1:]]).reshape(-1),
                                np.vstack([U[1:], U[-1:]]).reshape(-1)])
        return {"lam_x0": lam_x, "lam_g0": lam_g[self._g_shift]}

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self._n
        poses = w[: 3 * (n + 1)].reshape(n + 1, 3)
        controls = w[3 * (n + 1) :].reshape(n, 2)
        return poses, controls


# IPOPT's defaults for moving a starting point away from its bounds (unchanged by the options)
_IPOPT_BOUND_PUSH = 1e-2  # bound_push: absolute, times max(1, |bound|)
_IPOPT_BOUND_FRAC = 1e-2  # bound_frac: of the interval between the bounds
_IPOPT_BOUND_RELAX = 1e-8  # bound_relax_factor: bounds are first widened by this, relatively


def _inside_ipopt_push(lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box a starting point must lie in for IPOPT not to move it, a hair (1e-9) inside.

    IPOPT evaluates the gradients and the constraints at the point it is given (its
    gradient-based scaling) and then, having moved a point that lies within ``bound_push`` /
    ``bound_frac`` of a bound (the shifted plan's speeds at 0 or v_max, its steering at the
    limit), again at the moved point: one more Jacobian a solve. Guesses clipped to this box
    start IPOPT where it would have moved them (3 J replay: 2.26 instead of 2.97 Jacobians a
    step, the same iterations, commands within 5.3e-10 m/s)."""
    rl = lbx - _IPOPT_BOUND_RELAX * np.maximum(1.0, np.abs(lbx))
    ru = ubx + _IPOPT_BOUND_RELAX * np.maximum(1.0, np.abs(ubx))
    both = np.isfinite(lbx) & np.isfinite(ubx)
    with np.errstate(invalid="ignore"):  # inf - inf where a side is unbounded
        span = np.where(both, ru - rl, np.inf)
        push_l = np.minimum(_IPOPT_BOUND_PUSH * np.maximum(1.0, np.abs(rl)),
                            _IPOPT_BOUND_FRAC * span)
        push_u = np.minimum(_IPOPT_BOUND_PUSH * np.maximum(1.0, np.abs(ru)),
                            _IPOPT_BOUND_FRAC * span)
        lo = np.where(np.isfinite(lbx), rl + push_l + 1e-9, -np.inf)
        hi = np.where(np.isfinite(ubx), ru - push_u - 1e-9, np.inf)
    return lo, hi
