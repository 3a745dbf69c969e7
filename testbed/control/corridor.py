"""The closed loop's risk-constrained NMPC: the map enters the solver as 1-D corridor profiles.

The paper's NMPC (Ackermann kinematics at the rear axle, cost Z1 + Z2 + Z3, bounds on v and
delta, hard constraint E[r] <= r_threshold) with the map reduced, before each solve, to smooth
functions of the arc length s along a straight frame laid on the reference path at the robot
(s ahead, d to the left; the frame's origin is on a 0.2 m lattice along the path, the last
lattice point behind the rear axle's projection, so that the profiles of an unchanged map do not
move from one step to the next).

**The discrete choice, outside the NLP.** Cells are *blocked* when unknown, forbidden (closed
lane, off the road), off-map, not climbable (H >= R: walls, poles, cones) or, at a zero
threshold, hazardous (lambda > 0); *hard*-blocked when blocked by what is known (all but
unknown). For each route policy ("reference", "left", "right": which run to keep where the free
band forks) the band of free footprint positions is propagated forward from the robot over the
hard-blocked cells only - unobserved cells may still open up, so they do not steer the route -
and a *route* is laid in it: pure pursuit (90 % of the steering limit) of the point nearest the
reference, moved early toward what the band requires further on, so that a lane change starts
as soon as it is seen to be needed. The NLP's band ``lo(s)``, ``hi(s)`` is the free run (now
with unknown cells blocked) around the route; where there is none, the corridor ends and the
plan must stop before it. Corridors are ranked: not closed by a known obstacle first, then the
route being driven (no dithering between sides), then the reference, then the longest reach.

**The NLP.** The rear axle keeps within ``route_tolerance_m`` of the route (hard), both axles in
the band (the first second may use half of ``lateral_margin_m``, so that a car on a band's edge
heading out of it can turn back), the front tyres short of the corridor's end. The cost's
reference states are the scenario's reference moved sideways onto the route (where the route is
the reference, they are the paper's): with a 3 s horizon the paper's cost alone leaves a lane
change until it is too late for an 11 deg steering limit. ``Lam(s)`` is the cumulative
``da * lambda`` a footprint row sweeps up to s at the worst lateral placement near the route,
``Hd(s)`` the largest H there; a row's station is the rear axle's plus the wheelbase (front
row), whatever the heading, so that yawing cannot hold a row back on a border's steep profile.
The surrogate risk is the paper's sum over the leading (front-tyre) row's stations ``f_k``,
``E = sum_k exp(-(Lam_now + Lam(f_k) - Lam(f_0))) (1 - exp(-(Lam(f_k+1) - Lam(f_k)))) r(v_k, Hd)``
plus the cells under the car now. Because a spline spreads a border over two knots either side,
each stage's own collision term is bounded by the threshold as well (E[r] <= max_i r_i, so this
is exact for a hazard met with certainty), for the front row and for the rear row: the exact
model counts a cell once, when the front tyres sweep it, but the rear tyres hit the same border
later (an addition to the paper's constraint).

Each profile is a uniform cubic B-spline whose control points are solver parameters (the band
and H dilated so that the spline is conservative), evaluated on its knot interval
``i = floor(t)`` with the interval's four control points read from the parameter vector by
index, so the derivatives see one cubic per evaluation. The NLP is built once, stage by stage
(:mod:`testbed.control.staged_nlp`): one SX function per kind of stage (the first, the second,
the 28 in between, the last), with the reads as calls (CasADi has no indexing by an expression
in SX), called in a loop from an MX graph, and IPOPT's derivative functions assembled from each
stage's own, taken with the read points as constants. The same NLP as one SX graph of the whole
horizon (``_nlp(staged=False)``, derivatives by :func:`_lookup_derivatives`) is the reference
it is tested against: the same constraints bit for bit, derivatives within 5e-13 relative.

The exact discrete model then verifies every plan (:func:`testbed.control.verify.verify_plan`),
with the footprint rows placed at the tyres' contact points (``contact_lead_m`` ahead of each
axle), where the wheels meet a border; a rejected plan is never executed (fallback: the last
executed plan shifted, its longest verified prefix followed by a stop, or stopping here). The
planner sees the map through :mod:`testbed.control.map_view` (isolated holes and short
occlusion gaps filled conservatively).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from types import ModuleType
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from testbed.compiled import NativeMode, readonly, use_kernels
from testbed.control import map_view, route_pursuit, verify
from testbed.control import staged_nlp as staged
from testbed.control.kinematics import rollout
from testbed.control.native import library_options, native_nlp
from testbed.control.nlp_call import BufferedNLP
from testbed.control.nmpc import ControlResult, NMPCConfig
from testbed.control.reference import (
    KNOWN_SAMPLE_M,
    PathGeometry,
    nearest_segment,
    path_geometry,
    reference_states,
)
from testbed.control.verify import (
    cell_keys,
    check_step_inputs,
    sanitize,
    start_risk,
    verify_plan,
)
from testbed.mapping.config import MapperConfig
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import path as risk_path
from testbed.risk.energy import WheelModel
from testbed.risk.path import Footprint

_ck: ModuleType | None
try:  # numba is optional: without it the Python loops run
    from testbed.control import corridor_kernels as _ck
except ImportError:  # pragma: no cover - numba is a dependency, but keep the fallback honest
    _ck = None

_S_BEHIND_M = 1.0  # stations kept behind the rear axle (m)
_KNOT_M = 0.2  # B-spline knot spacing of the profiles (m)
_STATION_M = 0.1  # sampling of the map along s (m)
_LATERAL_M = 0.1  # sampling of the map across d (m)
_HALF_WIDTH_M = 6.0  # lateral extent of the sampled corridor (m)
_LOOKAHEAD_M = 9.5  # stations sampled ahead of the rear axle (the map reaches 10 m)
_BAND_GRACE_SHARE = 0.5  # of the lateral margin, usable at the first stage (see _nlp)
_BAND_RECOVERY_STEPS = 10  # stages over which that grace fades out
# the profiles' control points in the parameters: free band, rear-axle band, Lam, H, H span
_PROFILES = ("c_lo", "c_hi", "c_los", "c_his", "c_lam", "c_h", "c_hs")
# Adaptive barrier and a 1e-4 optimality tolerance: half the iterations of the defaults on
# replayed closed-loop problems (p50 12 -> 6). Feasibility keeps IPOPT's own tolerance, the
# solver threshold a 5 % margin, and every plan is verified exactly before it is executed.
_IPOPT_MONOTONE = {"ipopt.mu_strategy": "monotone", "ipopt.tol": 1e-6,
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
_IPOPT_WARM = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "monotone",
               "ipopt.mu_init": 1e-5, "ipopt.mumps_permuting_scaling": 0, "ipopt.mumps_scaling": 0,
               "ipopt.acceptable_iter": 1, "ipopt.acceptable_tol": 3e-2,
               "ipopt.acceptable_constr_viol_tol": 2e-3, "ipopt.acceptable_compl_inf_tol": 1e-3,
               "ipopt.fast_step_computation": "yes"}
# calc_lam_p: CasADi would otherwise evaluate the constraints' Jacobian in the ~470 parameters
# after every solve, for multipliers nobody reads (6 ms of a 10 ms solve on a free road).
# mumps_pivot_order 0: MUMPS orders the KKT matrix by AMD instead of its automatic choice (AMF
# here), which it recomputes in every solve: on the 150 warm problems of the 3 J replay, solved
# back to back in turns, 0.06-0.09 ms less a solve (of ~1.65 ms), plans within 5e-14 m/s.
_IPOPT_OPTIONS = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "calc_lam_p": False,
    "ipopt.mu_strategy": "adaptive", "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-3,
    "ipopt.acceptable_iter": 5, "ipopt.mu_init": 1e-2, "ipopt.mumps_pivot_order": 0,
}


def _p_hit(mass: Any) -> Any:
    """1 - exp(-mass) for a swept ``da * lambda`` mass; a (spurious) negative mass counts as
    none. The cumulative profiles reach 1e4 on a border, so a trial step of the solver that
    moves a row backwards would otherwise overflow exp to inf and stall IPOPT."""
    return 1.0 - ca.exp(-ca.fmax(mass, 0.0))


def _interval_points(n_coeffs: int) -> ca.Function:
    """``(coef[n], i) -> coef[i - 1 : i + 3]``: a cubic B-spline interval's four control points,
    read by index (CasADi's dynamic indexing, an MX function; never inlined, so that SX graphs
    call it and the generated C indexes the parameter vector in place)."""
    coef = ca.MX.sym("coef", n_coeffs)
    i = ca.MX.sym("i")
    return ca.Function("interval_points", [coef, i], [coef[i + ca.DM([-1.0, 0.0, 1.0, 2.0])]],
                       {"never_inline": True})


def _lookup_derivatives(
    w: Any, p: Any, f: Any, g: Any, lookups: list[tuple[Any, Any]]
) -> tuple[dict[str, Any], dict[str, ca.Function]]:
    """The NLP ``{x, p, f, g}`` and IPOPT's derivative functions for an NLP whose spline
    control points stand as placeholders in ``f`` and ``g``: ``lookups`` pairs each placeholder
    with the indexed read it stands for (``_interval_points`` at ``i = floor(t)``).

    The interval index is piecewise constant in the variables, so the control points it reads
    are constants to every derivative. The gradient, the Jacobian and the Lagrangian's Hessian
    are therefore taken with the placeholders as constants, and the reads put in afterwards:
    the derivative graphs only contain the cubics. (CasADi's own derivatives of the graph with
    the calls in it differentiate through the reads: a Hessian of 110 000 instructions with
    2 600 calls of the reads' derivatives, against 47 000 here; declaring the reads not
    differentiable makes CasADi put NaN there.) The names and signatures are those ``nlpsol``
    gives its own functions, so that the native library exports them under the names IPOPT's
    interface loads.
    """
    held = ca.vertcat(*[ph for ph, _ in lookups])
    read = ca.vertcat(*[call for _, call in lookups])
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", g.shape[0])
    grad_f = ca.gradient(f, w)
    jac_g = ca.jacobian(g, w)
    hess = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0])
    f_r, g_r, grad_r, jac_r, hess_r = ca.substitute([f, g, grad_f, jac_g, hess], [held], [read])
    hess_r = ca.cse(hess_r)  # 9 % fewer instructions (none fewer in the others)
    xp, names = [w, p], ["x", "p"]
    derivatives = {
        "grad_f": ca.Function("nlp_grad_f", xp, [f_r, grad_r], names, ["f", "grad_f_x"]),
        "jac_g": ca.Function("nlp_jac_g", xp, [g_r, jac_r], names, ["g", "jac_g_x"]),
        "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess_r],
                                [*names, "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
    }
    return {"x": w, "p": p, "f": f_r, "g": g_r}, derivatives


def _bspline_kernel(t: Any) -> Any:
    """Uniform cubic B-spline basis centred on 0 (support [-2, 2]); C2 in t."""
    a = ca.fabs(t)
    return (ca.fmax(2.0 - a, 0.0) ** 3 - 4.0 * ca.fmax(1.0 - a, 0.0) ** 3) / 6.0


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


@dataclasses.dataclass
class _Corridor:
    stations: np.ndarray  # (S,) s of each station
    lo: np.ndarray  # (S,) lowest allowed d of the axle centres (hard)
    hi: np.ndarray  # (S,) highest allowed d (hard)
    route: np.ndarray  # (S,) d of the route the rear axle follows (kinematically feasible)
    lam_cum: np.ndarray  # (S,) cumulative da*lambda of the leading row
    h_max: np.ndarray  # (S,) largest H reachable by the row at the station
    s_end: float  # stations >= s_end are not reachable (corridor ends)
    hard_end: bool  # it ends at something known (a hazard at 0 J, forbidden, unclimbable)
    name: str


class _Stage(NamedTuple):
    """One stage's part of the NLP (:meth:`CorridorNMPC._stage_terms`)."""

    rows: list[Any]  # constraint rows, in order
    bounds: list[tuple[float, float]]  # (lbg, ubg) of each
    kinds: list[str]  # what each is (with the stage: the rows' tags)
    cost: list[Any]  # cost terms, added in order
    risk: Any  # the stage's term of the expected-risk sum


class _StageView:
    """The symbols a stage's terms are written in: ``x(j)``, ``u(j)``, ``xr(j)`` of stage j
    (the whole horizon's variables, or a stage function's own), the profiles' interval
    ``clamp(kind, j)`` and the grace's ``fade(k)``; each station and profile is evaluated once
    (a stage reads its predecessor's and the first stage's too)."""

    def __init__(self, nmpc: CorridorNMPC, x: Any, u: Any, xr: Any, P: dict[str, Any],
                 clamp: Any, fade: Any, lookups: list | None) -> None:
        self.x, self.u, self.xr, self.fade = x, u, xr, fade
        self._nmpc, self._P, self._clamp, self._lookups = nmpc, P, clamp, lookups
        self._geometry: dict[int, tuple[Any, Any, Any, Any]] = {}
        self._stations: dict[tuple[str, int], Any] = {}
        self._fields: dict[tuple[str, str, int], Any] = {}

    def geometry(self, j: int) -> tuple[Any, Any, Any, Any]:
        """(s, d) of the rear and of the front axle of stage j in the frame."""
        if j not in self._geometry:
            frame, L = self._P["frame"], self._nmpc.wheelbase
            o, tng = frame[0:2], frame[2:4]
            nrm = ca.vertcat(-tng[1], tng[0])
            xj = self.x(j)
            pos = xj[0:2]
            head = ca.vertcat(ca.cos(xj[2]), ca.sin(xj[2]))
            self._geometry[j] = (ca.dot(pos - o, tng), ca.dot(pos - o, nrm),
                                 ca.dot(pos + L * head - o, tng), ca.dot(pos + L * head - o, nrm))
        return self._geometry[j]

    def station(self, kind: str, j: int) -> Any:
        """Where the ``kind`` row of stage j reads the profiles: the rear or front tyres'
        contact ("rear", "lead"; a wheelbase ahead of the rear axle's station, whatever the
        heading), the front axle ("front") or the rear axle ("axle")."""
        if (kind, j) not in self._stations:
            s_r, _, s_f, _ = self.geometry(j)
            L, lead = self._nmpc.wheelbase, self._nmpc.lead_m
            if kind == "rear":
                station = s_r + lead
            elif kind == "lead":
                station = s_r + L + lead
            else:
                station = {"front": s_f, "axle": s_r}[kind]
            self._stations[(kind, j)] = station
        return self._stations[(kind, j)]

    def field(self, name: str, kind: str, j: int) -> Any:
        """Profile ``name`` at the ``kind`` station of stage j."""
        key = (name, kind, j)
        if key not in self._fields:
            self._fields[key] = self._nmpc._profile(
                self._P[name], self.station(kind, j), self._nmpc._span(kind, j),
                self._clamp(kind, j), self._lookups)
        return self._fields[key]


def _fade(k: int) -> float:
    """The share of the band grace stage ``k`` may use (1 at the first stage with bands, 0
    from _BAND_RECOVERY_STEPS on; see CorridorNMPC._shared_terms)."""
    return max(0.0, 1.0 - (k - 1) / _BAND_RECOVERY_STEPS)


def _merged_reads(
    expr: Any, lookups: list[tuple[Any, Any, Any]], points: ca.Function
) -> tuple[Any, list[tuple[Any, Any]]]:
    """``expr`` (a column) with common subexpressions merged together with the lookups'
    intervals (the profiles evaluated at one station share their knot-interval computations),
    and each lookup's placeholder paired with its read (``points`` at its merged interval)."""
    n = expr.numel()
    merged = ca.cse(ca.vertcat(expr, *[i for _, _, i in lookups]))
    reads = [(ph, points(coef, merged[n + k])) for k, (ph, coef, _) in enumerate(lookups)]
    return merged[:n], reads


def _with_reads(expr: Any, lookups: list[tuple[Any, Any, Any]], points: ca.Function) -> Any:
    """``expr`` with its placeholders replaced by the reads they stand for."""
    if not lookups:
        return expr
    merged, reads = _merged_reads(expr, lookups, points)
    return ca.substitute(merged, ca.vertcat(*[ph for ph, _ in reads]),
                         ca.vertcat(*[rd for _, rd in reads]))


class CorridorNMPC:
    """Risk-constrained NMPC with corridor profiles (see the module docstring).

    Args:
        config: the paper's settings (:class:`~testbed.control.nmpc.NMPCConfig`).
        robot: ``RobotConfig`` (or an object with the same attributes).
        lateral_margin_m: clearance kept between the footprint and blocked cells.
        contact_lead_m: how far ahead of an axle the tyre meets a border (m); the footprint rows
            of the surrogate and of the exact check sit there. For R = 0.25 m a 9 cm border is
            met 0.19 m ahead of the axle.
        route_tolerance_m: half-width of the band around the route that the rear axle must
            keep to (hard). The route is the discrete choice (which side of an obstacle, when
            to change lanes); the NLP optimises speed and steering inside it.
        occlusion_gap_m: unobserved runs up to this long between observed cells are filled
            conservatively for the planner (:func:`~testbed.control.map_view.fill_occlusion_gaps`).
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
        width = float(robot.track_m) + float(
            config.wheel_width_m or getattr(robot, "wheel_width_m", 0.8 * robot.wheel_radius_m)
        )
        self.lateral_margin_m = lateral_margin_m
        self.half_width_m = 0.5 * width + lateral_margin_m
        self._margin_cells = math.ceil(lateral_margin_m / _LATERAL_M)  # see _choose_band
        self.lead_m = contact_lead_m
        self.route_tolerance_m = route_tolerance_m
        self.occlusion_gap_m = occlusion_gap_m
        self._kernels_on = use_kernels(use_numba, _ck is not None)
        self.committed: str | None = None  # the route policy of the last executed plan
        mapping = MapperConfig.for_robot(robot)  # what the mapper calls a measured hazard
        self._h_safe_m = mapping.h_safe_m
        self._lambda_max_per_m2 = mapping.lambda_max_per_m2
        self.footprint = Footprint(
            width_m=width, row_offsets_m=(self.wheelbase + contact_lead_m, contact_lead_m)
        )
        n = config.horizon_steps
        reach = self.v_max * n * config.dt_s
        self._s_min = -_S_BEHIND_M
        self._s_max = reach + self.wheelbase + contact_lead_m + 1.0
        self._knots = np.arange(self._s_min - 2 * _KNOT_M, self._s_max + 3 * _KNOT_M, _KNOT_M)
        self._stations = np.arange(
            self._s_min, max(self._s_max + 4 * _KNOT_M, _LOOKAHEAD_M), _STATION_M
        )
        # smallest turning radius of the kinematic model: the lateral shift it can still make
        # over a distance D ahead (an S-bend back to the same heading) is D^2 / (4 R_min)
        self._r_min_m = self.wheelbase / math.tan(self.steer_max)
        self._lat = np.arange(-_HALF_WIDTH_M, _HALF_WIDTH_M + 1e-9, _LATERAL_M)
        self._grid = np.meshgrid(self._stations, self._lat, indexing="ij")  # (s, d) per sample
        # (s, d) of the sampled area's corners, (2, 2) each (see _planner_view)
        self._view_corners = np.meshgrid(self._stations[[0, -1]], self._lat[[0, -1]],
                                         indexing="ij")
        self._solver: Any = None
        self._solver_robust: Any = None
        self._last_plan: tuple[np.ndarray, np.ndarray] | None = None  # (poses, controls)
        self._last_w: np.ndarray | None = None
        self._last_duals: tuple[np.ndarray, np.ndarray] | None = None  # (lam_x, lam_g)
        self.last_problem: tuple[np.ndarray, np.ndarray] | None = None  # (guess, parameters)
        self._derivatives: dict[str, ca.Function] | None = None  # set by _nlp
        # the whole-horizon graph's (_nlp(staged=False)): what the staged ones are tested against
        self.reference_derivatives: dict[str, ca.Function] | None = None
        self._problem: tuple[Any, dict[str, Any]] | None = None  # nlpsol's (problem, options)
        self.build_s = 0.0

    # -- the NLP (built once) ---------------------------------------------------------------
    def _parameters(self) -> tuple[Any, dict[str, Any]]:
        """The parameter vector (the order of ``pvec`` in :meth:`step`) and its named parts."""
        n, nk = self.config.horizon_steps, self._knots.size
        P: dict[str, Any] = {"x0": ca.SX.sym("x0", 3), "xr": ca.SX.sym("xr", 3, n + 1),
                             "frame": ca.SX.sym("frame", 4)}  # origin (2), tangent (2)
        P.update({nm: ca.SX.sym(nm, nk) for nm in _PROFILES})
        # now_lam, now_h: da*lambda of the cells under the car now, their largest H;
        # risk_on: 0 at a zero threshold (the risk row is then 0 <= thr)
        P.update({nm: ca.SX.sym(nm) for nm in ("s_end", "thr", "now_lam", "now_h", "risk_on")})
        p = ca.vertcat(P["x0"], ca.vec(P["xr"]), P["frame"], *(P[nm] for nm in _PROFILES),
                       P["s_end"], P["thr"], P["now_lam"], P["now_h"], P["risk_on"])
        return p, P

    def _span(self, kind: str, j: int) -> tuple[float, float]:
        """The stations (relative to the frame's origin) that the ``kind`` row of stage ``j``
        can reach: the rear axle starts up to one knot ahead of the origin (see _frame)."""
        L, lead = self.wheelbase, self.lead_m
        s_reach = self.v_max * self.config.dt_s * j + _KNOT_M
        off = {"rear": lead, "front": L, "lead": L + lead, "axle": 0.0}[kind]
        return off - 0.5, off + s_reach + 0.1

    def _basis_range(self, s_lo: float, s_hi: float) -> tuple[int, int]:
        """The first and last control point whose basis function is non-zero on [s_lo, s_hi]."""
        nk = self._knots.size
        lo_j = max(0, math.floor((s_lo - self._knots[0]) / _KNOT_M) - 2)
        hi_j = min(nk - 1, math.ceil((s_hi - self._knots[0]) / _KNOT_M) + 2)
        return lo_j, hi_j

    def _interval_clamp(self, s_lo: float, s_hi: float) -> tuple[float, float]:
        """The knot coordinate's clamp: the intervals whose four points are in range."""
        lo_j, hi_j = self._basis_range(s_lo, s_hi)
        return float(lo_j + 1), hi_j - 2 + 1 - 1e-9

    def _stage_clamp(self, kind: str, j: int) -> tuple[float, float]:
        """The knot coordinate's clamp of the ``kind`` row of stage ``j`` (:meth:`_span`)."""
        return self._interval_clamp(*self._span(kind, j))

    def _profile(self, coef: Any, s: Any, span: tuple[float, float], clamp: tuple[Any, Any],
                 lookups: list | None) -> Any:
        """A profile (uniform cubic B-spline of control points ``coef``) at station ``s``.

        ``lookups`` None: the textbook sum of every basis function non-zero on ``span`` (the
        bench's baseline). Otherwise the spline on its knot interval ``i = floor(t)``, ``t``
        clamped to ``clamp`` (floats, or symbols of a stage function): the derivatives then see
        one cubic in the interval's local coordinate - far cheaper than summing every basis
        function the stage can reach. The interval's four control points are a placeholder,
        appended to ``lookups`` with the coefficients and the interval they are read from
        (:func:`_interval_points`); derivatives treat them as constants.
        """
        if lookups is None:
            lo_k, hi_k = self._basis_range(*span)
            total = 0
            for j in range(lo_k, hi_k + 1):
                total += coef[j] * _bspline_kernel((s - self._knots[j]) / _KNOT_M)
            return total
        t = ca.fmin(ca.fmax((s - self._knots[0]) / _KNOT_M, clamp[0]), clamp[1])
        i = ca.floor(t)
        u = t - i
        u2 = u * u
        u3 = u2 * u
        w = ((1 - u) ** 3 / 6, (3 * u3 - 6 * u2 + 4) / 6, (-3 * u3 + 3 * u2 + 3 * u + 1) / 6,
             u3 / 6)
        pts = ca.SX.sym(f"pts{len(lookups)}", 4)
        lookups.append((pts, coef, i))
        acc = 0
        for m_off in range(4):
            acc += pts[m_off] * w[m_off]
        return acc

    def _shared_terms(self, P: dict[str, Any], lookups: list | None) -> Any:
        """What every stage uses and only the parameters decide: the band grace of the first
        stages (4) and the corridor end's slack, as one column.

        Grace at the bands' edges. The bands are conservative splines and plans run along their
        edges, so after the frame moves on a lattice step or the map changes, the car can stand
        at an edge heading out of the band (or a few mm outside it). A kinematic car cannot
        turn back without moving on (psi^2 / (2 kappa_max): 2 cm at 0.1 rad), so with the
        bands hard from the first stage on, only standing still would be feasible and IPOPT
        reports the problem infeasible (the 0 J lane change ended in a fallback so). The first
        stages may therefore use half the lateral margin, plus what the car is outside now,
        fading to nothing after _BAND_RECOVERY_STEPS; the exact check still requires a
        footprint clear of every blocked cell.
        """
        L = self.wheelbase
        x0, frame = P["x0"], P["frame"]
        o, tng = frame[0:2], frame[2:4]
        nrm = ca.vertcat(-tng[1], tng[0])
        # where the front tyres are now (from the parameters): a car already standing at or
        # past the corridor's end (braking overshoot) may stay there, but not go further
        s_lead_now = ca.dot(x0[0:2] - o, tng) + L  # as the rows are placed (below)
        end_slack = ca.fmin(P["s_end"] - s_lead_now - self.lead_m, 0.0)
        head0 = ca.vertcat(ca.cos(x0[2]), ca.sin(x0[2]))
        s_r0, d_r0 = ca.dot(x0[0:2] - o, tng), ca.dot(x0[0:2] - o, nrm)
        s_f0 = ca.dot(x0[0:2] + L * head0 - o, tng)
        d_f0 = ca.dot(x0[0:2] + L * head0 - o, nrm)
        reach0 = _KNOT_M + 0.1
        grace_m = _BAND_GRACE_SHARE * self.lateral_margin_m

        def at(name: str, s: Any, span: tuple[float, float]) -> Any:
            return self._profile(P[name], s, span, self._interval_clamp(*span), lookups)

        rear_span, front_span = (-0.5, reach0), (L - 0.5, L + reach0)
        return ca.vertcat(
            ca.fmax(at("c_los", s_r0, rear_span) - d_r0, 0.0) + grace_m,
            ca.fmax(d_r0 - at("c_his", s_r0, rear_span), 0.0) + grace_m,
            ca.fmax(at("c_lo", s_f0, front_span) - d_f0, 0.0) + grace_m,
            ca.fmax(d_f0 - at("c_hi", s_f0, front_span), 0.0) + grace_m,
            end_slack,
        )

    def _stage_terms(self, k: int, view: _StageView, P: dict[str, Any], shared: Any) -> _Stage:
        """Stage ``k``'s rows (with bounds and kinds), cost terms and term of the risk sum, in
        the variables and profiles of ``view`` (the whole horizon's, or a stage function's)."""
        c = self.config
        n, dt, L = c.horizon_steps, c.dt_s, self.wheelbase
        m, R = self.wheel.mass_kg, self.wheel.wheel_radius_m
        thr, risk_on = P["thr"], P["risk_on"]
        now_lam, now_h = P["now_lam"], P["now_h"]
        grace, end_slack = shared[0:4], shared[4]

        def energy(v: Any, h: Any) -> Any:
            hc = ca.fmin(ca.fmax(h, 0.0), R)
            return 0.5 * m * v * v * (2.0 * R * hc - hc * hc) / (R * R)

        rows: list[Any] = []
        bounds: list[tuple[float, float]] = []
        kinds: list[str] = []

        def row(expr: Any, lo: float, hi: float, kind: str) -> None:
            rows.append(expr)
            bounds.append((lo, hi))
            kinds.append(kind)

        xk = view.x(k)
        if k == 0:
            for i in range(3):
                row(xk[i] - P["x0"][i], 0.0, 0.0, f"x0.{i}")
        _, d_r, _, d_f = view.geometry(k)
        s_r = view.station("axle", k)
        # The rows' stations ignore the heading: the front row is a wheelbase ahead of the
        # rear axle's station, not L cos(yaw). With the heading in, a plan could hold the
        # front row back by yawing (L (1 - cos) = 4.5 mm at 0.1 rad, worth a lot on a
        # border's steep profile) and the plans swerved before every border to use it.
        lam_rr = view.field("c_lam", "rear", k)
        lo_f = view.field("c_lo", "front", k)
        hi_f = view.field("c_hi", "front", k)
        lam_f = view.field("c_lam", "lead", k)
        if k < n:
            # While a hazard lies between the rear and the front tyres the car is in the act
            # of crossing it (front over, rear still to come): the speed of this step keeps
            # within the threshold for the largest H in between. Without it the car speeds up
            # on a bump's flat top between its axles' crossings and its tyres bounce onto the
            # top (an addition to the paper's constraint).
            h_span = view.field("c_hs", "lead", k)
            straddle = _p_hit(lam_f - lam_rr) * energy(view.u(k)[0], h_span)
            row(risk_on * straddle - thr, -ca.inf, 0.0, "straddle")
        if k == 0:
            risk = (1.0 - ca.exp(-now_lam)) * energy(view.u(0)[0], now_h)
        else:
            # the rear axle keeps to the band around the chosen route, inside the free band
            # (one profile: see _coefficients), the front axle to the free band
            lo_r = view.field("c_los", "axle", k)
            hi_r = view.field("c_his", "axle", k)
            fade = view.fade(k)
            s_lead = view.station("lead", k)
            for i, (expr, lo) in enumerate((
                    (d_r - lo_r + fade * grace[0], 0.0), (hi_r - d_r + fade * grace[1], 0.0),
                    (d_f - lo_f + fade * grace[2], 0.0), (hi_f - d_f + fade * grace[3], 0.0),
                    (P["s_end"] - s_lead - end_slack, 0.0), (s_r, -0.5))):
                row(expr, lo, ca.inf, f"band.{i}")
            step = xk - _step(view.x(k - 1), view.u(k - 1), dt, L)
            for i in range(3):
                row(step[i], 0.0, 0.0, f"dyn.{i}")
            h_f = view.field("c_h", "lead", k)
            # survival includes the cells under the car now (counted once, as the exact model
            # does: otherwise a hazard under the car counts again as the row goes on)
            lam_prev = view.field("c_lam", "lead", k - 1)
            survive = 1.0 - _p_hit(now_lam + lam_prev - view.field("c_lam", "lead", 0))
            hit = _p_hit(lam_f - lam_prev) * energy(view.u(k - 1)[0], h_f)
            risk = survive * hit
            # The spline spreads a hazard over ~0.8 m of stations and starts it early, so in
            # the sum its first collision can fall on a slow stage before the real border,
            # with survival ~0 afterwards: a plan could speed up over the border itself.
            # Each stage's own collision term must therefore also stay within the threshold
            # (E[r] <= max_i r_i, so this alone is a sufficient bound for a hazard met with
            # certainty, as a bump border is).
            row(risk_on * hit - thr, -ca.inf, 0.0, "hit")
            # The exact model counts a cell once, when the footprint's leading row first
            # sweeps it, so the rear wheels that cross the same border afterwards add nothing
            # to E[r] - but they do hit it. Their own collision term is bounded by the
            # threshold too (an addition to the paper's constraint).
            h_rr = view.field("c_h", "rear", k)
            lam_rr_prev = view.field("c_lam", "rear", k - 1)
            hit_rear = _p_hit(lam_rr - lam_rr_prev) * energy(view.u(k - 1)[0], h_rr)
            row(risk_on * hit_rear - thr, -ca.inf, 0.0, "hit_rear")
        e = xk - view.xr(k)
        if k < n:
            uk = view.u(k)
            cost = [ca.mtimes([e.T, np.diag(c.q_diag), e]) + c.w_v * (uk[0] - self.v_max) ** 2]
            if c.w_dv > 0 and k > 0:
                cost.append(c.w_dv * (uk[0] - view.u(k - 1)[0]) ** 2)
            if c.w_ddelta > 0 and k > 0:
                cost.append(c.w_ddelta * (uk[1] - view.u(k - 1)[1]) ** 2)
        else:
            cost = [ca.mtimes([e.T, np.diag(c.qn_diag), e])]
        return _Stage(rows, bounds, kinds, cost, risk)

    def _risk_row(self, P: dict[str, Any], risk: Any) -> Any:
        """The expected-risk row from the sum; at a zero threshold hazards are blocked instead,
        and the row is a constant, satisfied one."""
        return P["risk_on"] * risk - P["thr"] - (1.0 - P["risk_on"])

    def _nlp(self, naive: bool = False, staged: bool = True) -> tuple[dict, list, list, float]:
        """The NLP ``{x, p, f, g}`` with its row bounds (lbg, ubg) and the horizon.

        ``staged``: one function per kind of stage, called in a loop, with derivative
        functions assembled from theirs (:mod:`testbed.control.staged_nlp`; MX; what the
        controller solves). Otherwise one SX graph of the whole horizon, with derivative
        functions taken with the read points as constants (:func:`_lookup_derivatives`; the
        reference the staged one is tested against). ``naive``: the whole horizon with the
        profiles evaluated as plain sums of every basis function a stage can reach (the same
        spline, the textbook way): the baseline of ``testbed bench nmpc``. The derivative
        functions go to ``_derivatives`` (staged; the ones :attr:`native_options` gives IPOPT)
        or to :attr:`reference_derivatives` (the whole-horizon graph's).
        """
        n = self.config.horizon_steps
        if staged and not naive:
            return self._staged_nlp()
        p, P = self._parameters()
        X = ca.SX.sym("X", 3, n + 1)
        U = ca.SX.sym("U", 2, n)
        lookups: list[tuple[Any, Any, Any]] | None = None if naive else []

        view = _StageView(self, lambda j: X[:, j], lambda j: U[:, j], lambda j: P["xr"][:, j],
                          P, self._stage_clamp, _fade, lookups)
        shared = self._shared_terms(P, lookups)
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        # (stage, kind) of every row: how the duals of the last solve are shifted one stage on
        # to warm-start the next (see _shifted_duals)
        tags: list[tuple[int, str]] = []
        J: Any = 0
        risk: Any = None
        for k in range(n + 1):
            stage = self._stage_terms(k, view, P, shared)
            g += stage.rows
            lbg += [lo for lo, _ in stage.bounds]
            ubg += [hi for _, hi in stage.bounds]
            tags += [(k, kind) for kind in stage.kinds]
            for term in stage.cost:
                J += term
            risk = stage.risk if risk is None else risk + stage.risk
        g.append(self._risk_row(P, risk))
        lbg.append(-ca.inf)
        ubg.append(0.0)
        tags.append((n, "risk"))
        self._row_tags = tags
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        gv = ca.vertcat(*g)
        if lookups is None:
            return {"x": w, "p": p, "f": J, "g": gv}, lbg, ubg, n
        merged, reads = _merged_reads(ca.vertcat(J, gv), lookups,
                                      _interval_points(self._knots.size))
        nlp, self.reference_derivatives = _lookup_derivatives(w, p, merged[0], merged[1:],
                                                               reads)
        return nlp, lbg, ubg, n

    def _staged_nlp(self) -> tuple[dict, list, list, float]:
        """:meth:`_nlp` as stage functions (:mod:`testbed.control.staged_nlp`): stage 0, stage
        1 (whose previous stage is the first), stages 2 to n - 1 (one function, called in a
        loop, with the profiles' interval clamps and the grace's fade as per-stage constants)
        and stage n."""
        n = self.config.horizon_steps
        p, P = self._parameters()
        points = _interval_points(self._knots.size)
        shared_sym = ca.SX.sym("shared", 5)
        shared_lookups: list[tuple[Any, Any, Any]] = []
        shared = _with_reads(self._shared_terms(P, shared_lookups), shared_lookups, points)
        groups = [[0]] + ([[1]] if n > 1 else []) + ([list(range(2, n))] if n > 2 else []) + \
            [[n]]
        blocks, kinds, bounds = [], [], []
        for stages in groups:
            block, stage = self._stage_block(stages, P, shared_sym, points)
            blocks.append(block)
            kinds += [(s, kind) for s in stages for kind in stage.kinds]
            bounds += [b for _ in stages for b in stage.bounds]
        s_sym = ca.SX.sym("S")
        nlp, self._derivatives = staged.staged_nlp(
            3 * (n + 1) + 2 * n, p.numel(), p, blocks, (shared_sym, shared),
            (s_sym, self._risk_row(P, s_sym)))
        self._row_tags = [*kinds, (n, "risk")]
        bounds.append((-ca.inf, 0.0))
        return nlp, [lo for lo, _ in bounds], [hi for _, hi in bounds], n

    def _stage_block(self, stages: list[int], P: dict[str, Any], shared: Any,
                     points: ca.Function) -> tuple[staged.StageBlock, _Stage]:
        """The stage function of ``stages`` (consecutive, the same kind): written for the
        first of them in its own symbols, with the profiles' clamps of the stage and of its
        predecessor as constants (the first stage's are the same for all)."""
        n = self.config.horizon_steps
        k = stages[0]
        # one function for several stages only where they have the same terms
        assert len(stages) == 1 or all(1 < s < n for s in stages), stages
        # the stages it refers to: itself, its predecessor, the first
        refs = sorted({k, max(k - 1, 0), 0})
        slots = [("x", j) for j in refs] + [("u", j) for j in refs
                                            if j < n and j in (k, k - 1)]
        z = {slot: ca.SX.sym(f"{slot[0]}{slot[1]}", 3 if slot[0] == "x" else 2)
             for slot in slots}
        clamps: dict[tuple[str, int], Any] = {}  # (kind, offset to k): its two constants
        fade = ca.SX.sym("fade")
        fades: list[Any] = []
        xr = ca.SX.sym("xr", 3)
        lookups: list[tuple[Any, Any, Any]] = []

        def clamp(kind: str, j: int) -> tuple[Any, Any]:
            if j == 0:
                return self._stage_clamp(kind, 0)
            if (kind, j - k) not in clamps:
                clamps[(kind, j - k)] = ca.SX.sym(f"clamp_{kind}{j - k}", 2)
            sym = clamps[(kind, j - k)]
            return sym[0], sym[1]

        def fade_of(_k: int) -> Any:
            fades[:] = [fade]
            return fade

        view = _StageView(self, lambda j: z[("x", j)], lambda j: z[("u", j)], lambda _j: xr,
                          P, clamp, fade_of, lookups)
        stage = self._stage_terms(k, view, P, shared)
        cost: Any = 0
        for term in stage.cost:
            cost += term
        n_r = len(stage.rows)
        exprs, reads = _merged_reads(ca.vertcat(cost, *stage.rows, stage.risk), lookups, points)
        nu0 = 3 * (n + 1)  # where the controls start in the variables

        def var_index(s: int) -> list[int]:
            idx: list[int] = []
            for kind, j in slots:
                jj = j if j == 0 else j - k + s
                idx += ([3 * jj + i for i in range(3)] if kind == "x"
                        else [nu0 + 2 * jj + i for i in range(2)])
            return idx

        def constants(s: int) -> list[float]:
            vals = [v for kind, off in clamps for v in self._stage_clamp(kind, s + off)]
            return vals + [_fade(s)] * len(fades)

        c_all = ca.vertcat(*clamps.values(), *fades)
        block = staged.StageBlock(
            name="corridor_stages" if len(stages) > 1 else f"corridor_stage{k}",
            z=ca.vertcat(*[z[s] for s in slots]), c=c_all, q=xr, f=exprs[0],
            rows=exprs[1 : 1 + n_r], sums=exprs[1 + n_r], lookups=tuple(reads),
            var_index=np.array([var_index(s) for s in stages], int),
            # the reference states follow x0 in the parameters (_parameters)
            param_index=np.array([[P["x0"].numel() + 3 * s + i for i in range(3)]
                                  for s in stages], int),
            consts=np.array([constants(s) for s in stages], float).reshape(
                len(stages), c_all.numel()))
        return block, stage

    @property
    def native_options(self) -> dict[str, Any]:
        """The ``nlpsol`` options of the first-guess solver, which the native library's
        functions are generated with (part of its cache key): IPOPT's, and the staged NLP's
        derivative functions (``grad_f``, ``jac_g``, ``hess_lag``, assembled by
        :func:`testbed.control.staged_nlp.staged_nlp`)."""
        if self._derivatives is None:
            self._nlp()
        assert self._derivatives is not None
        return {**_IPOPT_OPTIONS, "ipopt.max_iter": self.config.max_iter * 2,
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
        self._solver_robust = self.nlpsol("corridor_nmpc_monotone", _IPOPT_MONOTONE)
        # the shifted last plan with its shifted duals: IPOPT starts from both instead of
        # estimating the multipliers (replayed steps: about a quarter fewer iterations). It
        # gives up after 50 iterations: a shifted plan that needs more is far from the new
        # optimum (a hazard just came into view) and the pursuit guess then converges in a
        # fraction of the 120 the warm start would still spend (replayed closed-loop 3 J run:
        # slowest step 313 -> 211 ms, same plans; on 673 warm solves of three closed-loop runs
        # the slowest took 40 iterations)
        self._solver_warm = self.nlpsol("corridor_nmpc_warm", {
            **_IPOPT_WARM, "ipopt.max_iter": min(50, opts["ipopt.max_iter"])})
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

    def baseline_solver(self) -> Any:
        """The same NLP as a plain Opti + IPOPT formulation (basis-function sums, Opti's own
        bookkeeping, same options): ``solve(w0, p) -> (wall_ms, success)``. For benchmarks."""
        self.ensure_built()
        nlp, lbg, ubg, _ = self._nlp(naive=True)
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
        bx = np.isfinite(self._lbx) | np.isfinite(self._ubx)
        for i in np.flatnonzero(bx):
            opti.subject_to(opti.bounded(self._lbx[i], w[int(i)], self._ubx[i]))
        opti.solver("ipopt", {**_IPOPT_OPTIONS, "ipopt.max_iter": self.config.max_iter * 2,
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

    def reset(self) -> None:
        """Forget the warm start (a new run)."""
        self._last_plan = None
        self._last_w = None
        self._last_duals = None
        self.committed = None

    # -- the map as corridor profiles -------------------------------------------------------
    def _sample(
        self, snapshot: MapSnapshot, forbidden: np.ndarray | None, origin: np.ndarray,
        tangent: np.ndarray, exempt: np.ndarray, threshold_j: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(blocked, hard, da*lambda, H) on the station x lateral grid (S, D); ``hard`` marks
        the blocked cells that are blocked by what is known (forbidden, not climbable, a hazard
        at a zero threshold, off the map), not merely by being unobserved."""
        zero_hazards_block = threshold_j <= self.config.zero_threshold_j
        if self._kernels_on and _ck is not None:
            known = readonly(snapshot.known, bool)
            return _ck.sample_grid(
                *self._grid, float(origin[0]), float(origin[1]), float(tangent[0]),
                float(tangent[1]), float(snapshot.origin_xy[0]), float(snapshot.origin_xy[1]),
                float(snapshot.resolution_m), readonly(snapshot.lambda_, float),
                readonly(snapshot.height_diff_m, float), known,
                known if forbidden is None else readonly(forbidden, bool),
                forbidden is not None, np.unique(np.asarray(exempt, np.int64)),
                float(self.wheel.wheel_radius_m), zero_hazards_block,
                float(snapshot.cell_area_m2))
        nrm = np.array([-tangent[1], tangent[0]])
        ss, dd = self._grid
        x = origin[0] + ss * tangent[0] + dd * nrm[0]
        y = origin[1] + ss * tangent[1] + dd * nrm[1]
        iy, ix = snapshot.world_to_cell(x, y)
        inside = snapshot.inside(iy, ix)
        iyc = np.clip(iy, 0, snapshot.shape[0] - 1)
        ixc = np.clip(ix, 0, snapshot.shape[1] - 1)
        lam = np.where(inside, snapshot.lambda_[iyc, ixc], 0.0)
        hgt = np.where(inside, snapshot.height_diff_m[iyc, ixc], 0.0)
        known = inside & snapshot.known[iyc, ixc]
        hard = known & (hgt >= self.wheel.wheel_radius_m)  # walls, poles, cones
        if forbidden is not None:
            hard |= inside & np.asarray(forbidden, bool)[iyc, ixc]
        if zero_hazards_block:
            hard |= known & (lam > 0.0)
        blocked = hard | ~known
        # the robot stands on the cells under it now: a roof lidar cannot see them
        free_now = np.isin(cell_keys(iy, ix), exempt)
        blocked &= ~free_now
        hard &= ~free_now
        return blocked, hard, lam * snapshot.cell_area_m2, hgt

    def _corridor(
        self, ok: np.ndarray, ok_hard: np.ndarray, lam_da: np.ndarray, hgt: np.ndarray,
        s0: float, d0: float, psi0: float, policy: str, cache: dict | None = None,
    ) -> _Corridor:
        """The free band of one route policy, the route inside it and its hazard profiles.

        ``policy`` decides at forks: "reference" keeps the run nearest the reference, "left" /
        "right" the leftmost / rightmost run. ``s0``, ``d0``, ``psi0``: the rear axle's
        station, lateral offset and heading in the frame. ``ok`` / ``ok_hard``: where a
        footprint centred on the station x lateral cell is clear of blocked / of hard-blocked
        cells
        (:meth:`_footprint_free`). ``cache``: a dict shared by the calls of one control step
        (the free runs of each station, and corridors already built for the same band).
        """
        cache = {} if cache is None else cache
        stations, lat = self._stations, self._lat
        k_lat = math.ceil(self.half_width_m / _LATERAL_M)
        D = ok.shape[1]
        i0 = int(np.argmin(np.abs(stations - s0)))
        j_ref = int(np.argmin(np.abs(lat)))  # the reference's own lateral cell
        j0 = int(np.argmin(np.abs(lat - d0)))
        # 1. the route is chosen among what is known to be passable: unobserved cells may
        #    still open up, so they end the corridor (below) but do not steer the route
        lo_j, hi_j, i_end = self._choose_band(ok_hard, i0, j0, j_ref, policy, cache)
        lo_o, hi_o = lat[lo_j], lat[hi_j]
        hard_end = i_end >= 0
        s_end = float(stations[i_end]) - _STATION_M if hard_end else float(stations[-1])
        key = (s_end, hard_end, lo_o.tobytes(), hi_o.tobytes())
        if key in cache:  # another policy made the same choices: the same corridor
            return dataclasses.replace(cache[key], name=policy)
        route = self._route(stations, lo_o, hi_o, s_end, s0, d0, psi0)
        # 2. the band the NLP may use: the free run (unobserved cells blocked) around the
        #    route at each station; where there is none, or the route leaves the known-free
        #    band, the corridor ends and the plan must stop before it
        # A robot inside the band's margin heading out of it cannot turn back without drifting
        # a little further out: near it the route may use the NLP's band grace (_nlp), the
        # share of the margin plus how far outside it is now, fading over the grace's reach.
        excess = max(float(lo_o[i0]) - d0, d0 - float(hi_o[i0]), 0.0)
        reach_m = self.v_max * _BAND_RECOVERY_STEPS * self.config.dt_s
        fade = np.clip(1.0 - (stations - s0) / reach_m, 0.0, 1.0)
        tol = 0.5 * _LATERAL_M + fade * (_BAND_GRACE_SHARE * self.lateral_margin_m + excess)
        route_j = np.clip(np.rint((route - lat[0]) / _LATERAL_M), 0, D - 1).astype(np.int64)
        off_band = (route < lo_o - tol) | (route > hi_o + tol)
        lo_j, hi_j, i_end = self._band_around_route(ok, route_j, off_band, i0, j0, cache)
        lo, hi = lat[lo_j], lat[hi_j]
        if i_end >= 0:
            s_end = min(s_end, float(stations[i_end]) - _STATION_M)
        # hazard the leading row can meet: worst lateral placement near the route, in the band
        spread = self.route_tolerance_m + 0.15  # the front axle runs slightly off the route
        if self._kernels_on and _ck is not None:
            row_mass, row_h = _ck.hazard_rows(
                np.ascontiguousarray(lam_da, float), np.ascontiguousarray(hgt, float),
                np.ascontiguousarray(lat, float), np.ascontiguousarray(lo, float),
                np.ascontiguousarray(hi, float), np.ascontiguousarray(route, float), spread,
                self.half_width_m, k_lat)
        else:
            row_mass, row_h = self._hazard_rows(lam_da, hgt, lo, hi, route, spread, k_lat)
        cor = _Corridor(stations, lo, hi, route, np.cumsum(row_mass), row_h, s_end, hard_end,
                        policy)
        cache[key] = cor
        return cor

    def _hazard_rows(
        self, lam_da: np.ndarray, hgt: np.ndarray, lo: np.ndarray, hi: np.ndarray,
        route: np.ndarray, spread: float, k_lat: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per station, the largest ``da * lambda`` a footprint row can sweep near the route in
        the band, and the largest H there (numpy reference of
        :func:`~testbed.control.corridor_kernels.hazard_rows`; vectorised over the stations:
        for each, the cells [a, b) a row can cover)."""
        lat = self._lat
        S, D = lam_da.shape
        c_lo = np.maximum(lo, route - spread)
        c_hi = np.minimum(hi, route + spread)
        swap = c_hi < c_lo
        c_lo, c_hi = np.where(swap, lo, c_lo), np.where(swap, hi, c_hi)
        a = np.searchsorted(lat, c_lo - self.half_width_m)
        b = np.minimum(np.searchsorted(lat, c_hi + self.half_width_m, side="right"), D)
        csum = np.concatenate([np.zeros((S, 1)), np.cumsum(lam_da, axis=1)], axis=1)
        rows = np.arange(S)
        w = 2 * k_lat + 1
        narrow = b - a <= w  # the row spans all of it: one sum
        row_mass = np.where(narrow, csum[rows, b] - csum[rows, np.minimum(a, b)], 0.0)
        if not narrow.all() and w <= D:
            # wider: the largest sum of a row-wide window inside [a, b)
            sums = csum[:, w:] - csum[:, :-w]  # (S, D - w + 1), window starting at j
            j = np.arange(sums.shape[1])
            inside = (j[None, :] >= a[:, None]) & (j[None, :] <= (b - w)[:, None])
            best = np.where(inside, sums, -np.inf).max(axis=1)
            row_mass = np.where(narrow, row_mass, best)
        cols = np.arange(D)
        cover = (cols[None, :] >= a[:, None]) & (cols[None, :] < b[:, None])
        row_h = np.where(cover, hgt, -np.inf).max(axis=1)
        empty = b <= a
        row_mass[empty] = 0.0
        row_h[empty] = 0.0
        return row_mass, row_h

    def _choose_band(
        self, ok_hard: np.ndarray, i0: int, j0: int, j_ref: int, policy: str, cache: dict
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The free run (over ``ok_hard``) kept at each station by ``policy``: its first and
        last lateral index per station, and the station where no run continues the previous
        one (-1 if none; from there on the indices repeat). Behind and at the rear axle
        (``i <= i0``) it is the run around the robot (``j0``), or, when the robot stands inside
        an obstacle's lateral margin (its own cell in no run), the nearest run within the
        margin. Without that the corridor ended at the robot, and only a stop in place was
        feasible; the NLP's band grace lets the first stages return into the band."""
        reach = self._margin_cells
        if self._kernels_on:
            assert _ck is not None
            return _ck.choose_band(ok_hard, i0, j0, j_ref, _ck.POLICY_CODES[policy], reach)
        if "runs_hard" not in cache:
            cache["runs_hard"] = _runs(ok_hard)
        S = ok_hard.shape[0]
        lo_j = np.zeros(S, np.int64)
        hi_j = np.zeros(S, np.int64)
        cur: tuple[int, int] = (j0, j0)
        for i in range(S):
            runs = cache["runs_hard"][i]
            if i <= i0:
                pick = [r for r in runs if r[0] <= j0 <= r[1]]
                if not pick:  # the robot stands inside a margin: the nearest run in reach
                    near = [(r[0] - j0 if j0 < r[0] else j0 - r[1], r) for r in runs]
                    near = [(d, r) for d, r in near if d <= reach]
                    pick = [min(near, key=lambda dr: dr[0])[1]] if near else []
                cur = pick[0] if pick else (j0, j0)
            else:
                prev = cur
                cand = [r for r in runs if r[0] <= prev[1] and r[1] >= prev[0]]
                if not cand:
                    lo_j[i:], hi_j[i:] = lo_j[i - 1], hi_j[i - 1]
                    return lo_j, hi_j, i
                if policy == "left":
                    cur = max(cand, key=lambda r: r[1])
                elif policy == "right":
                    cur = min(cand, key=lambda r: r[0])
                else:
                    cur = min(cand, key=lambda r: 0 if r[0] <= j_ref <= r[1]
                              else min(abs(r[0] - j_ref), abs(r[1] - j_ref)))
            lo_j[i], hi_j[i] = cur
        return lo_j, hi_j, -1

    def _band_around_route(
        self, ok: np.ndarray, route_j: np.ndarray, off_band: np.ndarray, i0: int, j0: int,
        cache: dict,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The free run (over ``ok``) at or next to the route's column at each station, as
        :meth:`_choose_band` returns it; ahead of the rear axle it ends where there is none or
        where the route is ``off_band``."""
        if self._kernels_on:
            assert _ck is not None
            return _ck.band_around_route(ok, route_j, off_band, i0, j0)
        if "runs" not in cache:
            cache["runs"] = _runs(ok)
        S = ok.shape[0]
        lo_j = np.zeros(S, np.int64)
        hi_j = np.zeros(S, np.int64)
        for i, (j, off) in enumerate(zip(route_j.tolist(), off_band.tolist(), strict=True)):
            runs = cache["runs"][i]
            pick = [r for r in runs if r[0] - 1 <= j <= r[1] + 1]
            if i <= i0:
                pick = pick or [r for r in runs if r[0] <= j0 <= r[1]] or [(j0, j0)]
            if i > i0 and (not pick or off):
                lo_j[i:], hi_j[i:] = lo_j[i - 1], hi_j[i - 1]
                return lo_j, hi_j, i
            lo_j[i], hi_j[i] = pick[0]
        return lo_j, hi_j, -1

    def _planner_view(
        self, snapshot: MapSnapshot, origin: np.ndarray, tangent: np.ndarray
    ) -> MapSnapshot:
        """The map as the planner sees it (:mod:`testbed.control.map_view`), filled only where
        the corridor can sample it: the bounding box of the station x lateral grid, widened by
        the farthest a fill can reach (an occlusion gap and its two ends, two hole passes), so
        every cell the step reads is filled exactly as on the whole map."""
        res = snapshot.resolution_m
        reach = math.ceil(self.occlusion_gap_m / res) + 4  # cells
        nrm = np.array([-tangent[1], tangent[0]])
        ss, dd = self._view_corners
        x = origin[0] + ss * tangent[0] + dd * nrm[0]
        y = origin[1] + ss * tangent[1] + dd * nrm[1]
        iy, ix = snapshot.world_to_cell(x.ravel(), y.ravel())
        ny, nx = snapshot.shape
        y0, y1 = max(int(iy.min()) - reach, 0), min(int(iy.max()) + reach + 1, ny)
        x0, x1 = max(int(ix.min()) - reach, 0), min(int(ix.max()) + reach + 1, nx)
        if y0 >= y1 or x0 >= x1:
            return snapshot
        return map_view.fill_window(
            snapshot, (slice(y0, y1), slice(x0, x1)), max_gap_m=self.occlusion_gap_m,
            h_safe_m=self._h_safe_m, wheel_radius_m=self.wheel.wheel_radius_m,
            lambda_max_per_m2=self._lambda_max_per_m2, use_numba=self._kernels_on)

    def _footprint_free(self, free: np.ndarray) -> np.ndarray:
        """Where a footprint (half-width plus margin across, a wheel radius along) centred on
        the station x lateral cell covers only ``free`` cells: a box sum of the blocked ones."""
        k_lat = math.ceil(self.half_width_m / _LATERAL_M)
        k_s = math.ceil(self.wheel.wheel_radius_m / _STATION_M)
        if self._kernels_on and _ck is not None:
            return _ck.footprint_free(np.ascontiguousarray(free, bool), k_s, k_lat)
        bad = np.pad((~free).astype(np.int32), ((k_s + 1, k_s), (k_lat + 1, k_lat)),
                     constant_values=1)
        c = bad.cumsum(axis=0).cumsum(axis=1)
        S, D = free.shape
        hs, hd = 2 * k_s + 1, 2 * k_lat + 1
        box = c[hs:hs + S, hd:hd + D] - c[:S, hd:hd + D] - c[hs:hs + S, :D] + c[:S, :D]
        return box == 0

    def _route(
        self, stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, s_end: float, s0: float,
        d0: float, psi0: float,
    ) -> np.ndarray:
        """Lateral offset of a kinematically feasible route from the rear axle's pose.

        The target at station s is the point nearest the reference inside the band, moved
        early toward what the band requires further on (within ``(s' - s)^2 / (4 R)`` of it,
        with R three times the smallest turning radius, so a lane change starts as soon as it
        is seen to be needed, not at the last moment). The route is pure pursuit of that
        target with the model's steering limit (90 %), integrated along the path.
        """
        r_ant = 3.0 * self._r_min_m
        L = self.wheelbase
        look = max(1.5, 1.5 * L)
        # pursuit aims ``look`` ahead and so cuts corners: hold each requirement that long
        # (plus half a metre) after the band stops making it, or the route leaves too early
        hold = look + 0.5
        if self._kernels_on and _ck is not None:
            target = _ck.route_target(np.ascontiguousarray(stations, float),
                                      np.ascontiguousarray(lo, float),
                                      np.ascontiguousarray(hi, float), float(s_end), r_ant, hold)
        else:
            target = self._route_target(stations, lo, hi, s_end, r_ant, hold)
        steer = 0.9 * self.steer_max
        ds = 0.05
        s_stop = float(stations[-1]) + look
        run = _ck.pursuit if self._kernels_on and _ck is not None else route_pursuit.pursuit
        s_path, d_path = run(stations, target, s0, d0, psi0, look, steer, L, ds, s_stop)
        route = np.interp(stations, s_path, d_path)
        back = stations < s0
        route[back] = d0 + (stations[back] - s0) * math.tan(psi0)
        return route

    @staticmethod
    def _route_target(stations: np.ndarray, lo: np.ndarray, hi: np.ndarray, s_end: float,
                      r_ant: float, hold: float) -> np.ndarray:
        """The pursuit's target at each station (numpy reference of
        :func:`~testbed.control.corridor_kernels.route_target`)."""
        ahead = (stations[None, :] >= stations[:, None]) & (stations[None, :] < s_end)
        reach = (stations[None, :] - stations[:, None]) ** 2 / (4.0 * r_ant)
        lo_need = np.where(ahead, lo[None, :] - reach, -np.inf).max(axis=1)
        hi_need = np.where(ahead, hi[None, :] + reach, np.inf).min(axis=1)
        behind = (stations[None, :] <= stations[:, None]) & (
            stations[None, :] >= stations[:, None] - hold) & (stations[None, :] < s_end)
        lo_back = np.where(behind, lo[None, :], -np.inf).max(axis=1)
        hi_back = np.where(behind, hi[None, :], np.inf).min(axis=1)
        lo_t = np.maximum(np.maximum(lo, lo_need), lo_back)
        hi_t = np.maximum(np.minimum(np.minimum(hi, hi_need), hi_back), lo_t)
        return np.clip(0.0, lo_t, hi_t)

    def _coefficients(self, cor: _Corridor) -> tuple[np.ndarray, ...]:
        """Knot control points: the obstacle band, the hazard and the height are dilated two
        knots so the spline, which never leaves the hull of its local control points, is
        conservative; the route band is a plain sampling (a guide, not a safety bound)."""
        kn = self._knots
        st = cor.stations

        def window(values: np.ndarray, reduce: Any, ahead: float = 2 * _KNOT_M,
                   behind: float = 2 * _KNOT_M) -> np.ndarray:
            # the stations in [knot - behind, knot + ahead] (sorted: a slice), else the nearest
            if self._kernels_on and _ck is not None:
                return _ck.knot_windows(np.ascontiguousarray(st, float), kn,
                                        np.ascontiguousarray(values, float), ahead, behind,
                                        reduce is np.max)
            first = np.searchsorted(st, kn - behind, side="left")
            last = np.searchsorted(st, kn + ahead, side="right")
            nearest = np.abs(st[None, :] - kn[:, None]).argmin(axis=1)
            empty = last <= first
            first = np.where(empty, nearest, first)
            last = np.where(empty, nearest + 1, last)
            # every window as one padded row of station indices (repeating its first one)
            idx = first[:, None] + np.arange(int((last - first).max()))[None, :]
            idx = np.where(idx < last[:, None], idx, first[:, None])
            return reduce(values[idx], axis=1)

        lo = window(cor.lo, np.max)
        hi = window(cor.hi, np.min)
        # Lam is sampled at the knots, not ahead of them: the spline then rises over two knots
        # either side of a border, so the stages whose own collision term is bounded (see
        # _nlp) bracket the true border. (Sampling ahead made the rise end before it, and a
        # plan could cross the border itself at full speed after the rise.)
        lam = np.interp(kn, st, cor.lam_cum)
        # H must be there wherever Lam rises: two knots of spline support, one for the step
        h = window(cor.h_max, np.max, ahead=3 * _KNOT_M)
        route = np.interp(kn, st, cor.route)
        tol = self.route_tolerance_m
        # at the front row's station: the largest H back to the rear row (see _nlp)
        h_span = window(cor.h_max, np.max, ahead=3 * _KNOT_M,
                        behind=self.wheelbase + 2 * _KNOT_M)
        # The rear axle's band is the route band inside the free band, as one profile: a
        # spline is a convex combination of its control points, so the spline of the
        # pointwise max (min) is above (below) both splines. Two rows and two profile
        # evaluations a stage fewer than bounding the axle by each band, and at most a few cm
        # more conservative where the two bands cross.
        return (lo, hi, np.maximum(lo, route - tol), np.minimum(hi, route + tol), lam, h,
                h_span)

    # -- guesses ----------------------------------------------------------------------------
    def _hazard_caps(self, cor: _Corridor, threshold_j: float) -> np.ndarray:
        """Per station: the speed at which a row meeting the corridor's hazards there stays
        within the threshold (v_max where there is none). The solver's profiles spread a
        hazard over two knots either side, so the stations there are capped too, at the
        solver's threshold with a 10 % margin, for the largest H of the neighbourhood."""
        c = self.config
        hazard = np.diff(cor.lam_cum, prepend=0.0) > 0.0
        caps = np.full(cor.stations.size, self.v_max)
        if hazard.any():
            spread = math.ceil(2 * _KNOT_M / _STATION_M) + 1
            h_near = np.array([cor.h_max[max(i - spread, 0) : i + spread + 1].max()
                               for i in range(cor.stations.size)])
            near = np.convolve(hazard, np.ones(2 * spread + 1), mode="same") > 0
            if threshold_j > c.zero_threshold_j:
                thr = threshold_j * (1.0 - c.risk_margin) * 0.9
                caps[near] = np.minimum(self.wheel.max_speed_mps(thr, h_near[near]), self.v_max)
            else:
                caps[near] = 0.0
        return caps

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
            xs = _step_np(xs, v, delta, dt, L)
            poses.append(xs.copy())
        return np.concatenate([np.asarray(poses).reshape(-1), np.asarray(controls).reshape(-1)])

    # -- the control step -------------------------------------------------------------------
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
        origin, tangent = _frame(geo, st, _KNOT_M, snapshot, self._kernels_on)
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
        s0 = float((st[:2] - origin) @ tangent)  # in [0, _KNOT_M) inside the segment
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
        for policy in ("reference", "left", "right"):
            cor = self._corridor(ok, ok_hard, lam_da, hgt, s0, d0, psi0, policy, cache)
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
                exact_risk_j=best.exact_risk_j,
                solve_ms=(time.perf_counter() - t_start) * 1e3, status=notes + best.status,
                fallback=None, guess=best.guess, cost=best.cost,
                candidates=tuple(candidates), solver_ms=solver_ms, iterations=iters,
                reference_xy_yaw=xr,
            )
        reason = "; ".join(r.why for r in results) or "; ".join(candidates) or "no candidate"
        return self._fallback(st, snapshot, thr, forbidden, exempt, reason, t_start, notes,
                              tuple(candidates), solver_ms, iters, xr)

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

    def _simulate(self, st: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The model's rollout (:func:`~testbed.control.kinematics.rollout`; compiled when the
        kernels are on: the same poses, ~50 us less a call)."""
        if self._kernels_on and _ck is not None:
            return _ck.rollout(np.ascontiguousarray(st, float),
                               np.ascontiguousarray(controls, float), self.config.dt_s,
                               self.wheelbase)
        return rollout(st, controls, self.config.dt_s, self.wheelbase)

    def _s_needed(self, n: int, dt: float) -> float:
        return self.v_max * n * dt + self.wheelbase + self.lead_m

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

    def _fallback(
        self, st: np.ndarray, snapshot: MapSnapshot, thr: float, forbidden: np.ndarray | None,
        exempt: np.ndarray, reason: str, t_start: float, notes: str,
        candidates: tuple[str, ...], solver_ms: float, iters: int, xr: np.ndarray,
    ) -> ControlResult:
        """The safest verified plan when no optimal one passes: the last good plan shifted,
        else its longest verified prefix followed by a stop, else stopping here."""
        c = self.config
        n = c.horizon_steps
        options = []
        if self._last_plan is not None:
            _, controls = self._last_plan
            shifted = np.vstack([controls[1:], [[0.0, controls[-1, 1]]]])
            options.append(("last good plan shifted", shifted))
            for keep in range(n - 1, 0, -1):
                trunc = shifted.copy()
                trunc[keep:, 0] = 0.0
                options.append((f"last plan, stopping after {keep} steps", trunc))
        options.append(("stop here", np.zeros((n, 2))))
        for name, controls in options:
            poses = self._simulate(st, controls)
            verdict = verify_plan(snapshot, poses, controls[:, 0], thr, self.wheel,
                                  self.footprint, forbidden, exempt)
            if verdict.ok or name == "stop here":
                # what is executed is the plan now: the next fallback shifts it again, so a
                # run of failures walks along it to its stop instead of repeating its 2nd step
                self._last_plan = (poses, controls)
                self._last_w = np.concatenate([poses.reshape(-1), controls.reshape(-1)])
                self._last_duals = None  # not a solution: no multipliers to reuse
                return ControlResult(
                    speed_mps=float(controls[0, 0]), steer_rad=float(controls[0, 1]),
                    plan_xy_yaw=poses, plan_speeds=controls[:, 0].copy(),
                    exact_risk_j=verdict.exact_risk_j,
                    solve_ms=(time.perf_counter() - t_start) * 1e3,
                    status=notes + "fallback", fallback=f"{name}: {reason}", guess="fallback",
                    candidates=candidates, solver_ms=solver_ms, iterations=iters,
                    reference_xy_yaw=xr,
                )
        raise AssertionError("unreachable: stopping is always returned")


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


def prebuilt_native(robot: Any, on_build: Any = None) -> CorridorNMPC:
    """A corridor NMPC for ``robot`` (default settings, the closed loop's NLP), built with
    ``native="build"``: its native library is compiled now if it is not cached yet
    (``testbed compile``, and the benchmarks before they time anything). ``on_build`` as
    ``on_native_build``; the outcome is in the controller's ``native_*`` attributes."""
    ctl = CorridorNMPC(NMPCConfig(), robot, native="build", on_native_build=on_build)
    ctl.ensure_built()
    return ctl


def _onto_route(
    xr: np.ndarray, cor: _Corridor, origin: np.ndarray, tangent: np.ndarray
) -> np.ndarray:
    """The reference states ``(n + 1, 3)`` moved sideways onto the corridor's route, at the
    same stations, heading along the route. Where the route is the reference, unchanged."""
    nrm = np.array([-tangent[1], tangent[0]])
    s_ref = (xr[:, :2] - origin) @ tangent
    d_route = np.interp(s_ref, cor.stations, cor.route)
    slope = np.interp(s_ref, cor.stations, _gradient(cor.route, cor.stations))
    out = xr.copy()
    out[:, :2] = origin + s_ref[:, None] * tangent + d_route[:, None] * nrm
    frame_yaw = math.atan2(tangent[1], tangent[0])
    yaw = frame_yaw + np.arctan(slope)
    # keep the reference's yaw branch (continuous with the robot's)
    out[:, 2] = xr[:, 2] + (yaw - xr[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return out


@functools.lru_cache(maxsize=4)
def _gradient_weights(stations: bytes) -> tuple[Any, ...]:
    x = np.frombuffer(stations, float)
    dx = np.diff(x)
    if (dx == dx[0]).all():
        return (float(dx[0]),)
    dx1, dx2 = dx[0:-1], dx[1:]
    return (-(dx2) / (dx1 * (dx1 + dx2)), (dx2 - dx1) / (dx1 * dx2), dx1 / (dx2 * (dx1 + dx2)),
            float(dx[0]), float(dx[-1]))


def _gradient(f: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``np.gradient(f, x)`` of a 1-D ``f`` (first-order edges), the same floats, with the
    weights of the fixed stations ``x`` computed once (np.gradient's checks and weights took
    ~80 us a step)."""
    w = _gradient_weights(np.ascontiguousarray(x, float).tobytes())
    out = np.empty_like(f, dtype=float)
    if len(w) == 1:
        out[1:-1] = (f[2:] - f[:-2]) / (2.0 * w[0])
        dx0 = dxn = w[0]
    else:
        a, b, c, dx0, dxn = w
        out[1:-1] = a * f[:-2] + b * f[1:-1] + c * f[2:]
    out[0] = (f[1] - f[0]) / dx0
    out[-1] = (f[-1] - f[-2]) / dxn
    return out


def _runs(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """For each row of a 2-D bool array, the inclusive index ranges of its True runs."""
    rows, cols = mask.shape
    padded = np.zeros((rows, cols + 2), np.int8)
    padded[:, 1:-1] = mask
    step = np.diff(padded, axis=1)
    r_start, c_start = np.nonzero(step == 1)  # row-major: runs in order within each row
    c_end = np.nonzero(step == -1)[1] - 1
    out: list[list[tuple[int, int]]] = [[] for _ in range(rows)]
    for r, a, b in zip(r_start.tolist(), c_start.tolist(), c_end.tolist(), strict=True):
        out[r].append((a, b))
    return out


def _frame(
    geo: PathGeometry, st: np.ndarray, lattice_m: float, snapshot: MapSnapshot,
    kernels: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Origin and unit tangent of the frame: on the segment of the reference path (geometry
    ``geo``, :func:`~testbed.control.reference.path_geometry`) nearest the rear axle,
    on a lattice of pitch ``lattice_m`` along the segment, the last lattice point behind the
    axle's projection. Anchored to the path, not to the robot, the knots and stations stay
    where they were from one step to the next, so the profiles of an unchanged map are
    unchanged and the shifted last plan stays near the optimum (a frame that moved with the
    robot re-sampled every border differently each step, and IPOPT needed 20-50 iterations to
    follow). The lattice's phase puts the origin on a map cell's centre along the tangent: on a
    path along the grid, stations spaced by the cell size then sample cell centres (on cell
    edges, rounding could skip a one-cell border and read its neighbour twice). ``kernels``:
    the nearest segment found by the compiled twin (the same index and fraction)."""
    a, seg = geo.start_xy, geo.seg_xy
    if kernels and _ck is not None:
        i, t = _ck.nearest_segment(a, seg, geo.len2_m2, float(st[0]), float(st[1]))
    else:
        i, t = nearest_segment(a, seg, geo.len2_m2, st[:2])
    length = math.sqrt(geo.len2_m2[i])
    tangent = seg[i] / length
    along = t * length
    res = snapshot.resolution_m
    centre = np.asarray(snapshot.origin_xy, float) + 0.5 * res  # a cell centre (world lattice)
    phase = float((centre - a[i]) @ tangent) % res
    k = math.floor((along - phase) / lattice_m + 1e-9)
    return a[i] + (k * lattice_m + phase) * tangent, tangent


def _step(x: Any, u: Any, dt: float, L: float) -> Any:
    return ca.vertcat(
        x[0] + dt * u[0] * ca.cos(x[2]),
        x[1] + dt * u[0] * ca.sin(x[2]),
        x[2] + dt * u[0] * ca.tan(u[1]) / L,
    )


def _step_np(x: np.ndarray, v: float, delta: float, dt: float, L: float) -> np.ndarray:
    return np.array([
        x[0] + dt * v * math.cos(x[2]),
        x[1] + dt * v * math.sin(x[2]),
        x[2] + dt * v * math.tan(delta) / L,
    ])
