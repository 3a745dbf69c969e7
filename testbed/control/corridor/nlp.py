"""The NLP the controller solves, built once and written stage by stage.

The paper's NMPC (Ackermann kinematics at the rear axle, :mod:`testbed.control.kinematics`;
cost Z1 + Z2 + Z3, bounds on v and delta, hard constraint E[r] <= r_threshold) with the map as
1-D corridor profiles (:mod:`testbed.control.corridor.profiles`). The rear axle keeps within
``route_tolerance_m`` of the route (hard), both axles in the band (the first second may use
``grace_share`` of the lateral margin, so that a car on a band's edge heading out of it can
turn back), the front tyres short of the corridor's end. The cost's reference states are the
scenario's reference moved sideways onto the route (where the route is the reference, they are
the paper's): with a 3 s horizon the paper's cost alone leaves a lane change until it is too
late for an 11 deg steering limit. ``Lam(s)`` is the cumulative ``da * lambda`` a footprint row
sweeps up to s at the worst lateral placement near the route, ``Hd(s)`` the largest H there; a
row's station is the rear axle's plus the wheelbase (front row), whatever the heading, so that
yawing cannot hold a row back on a border's steep profile. The surrogate risk is the paper's
sum over the leading (front-tyre) row's stations ``f_k``,
``E = sum_k exp(-(Lam_now + Lam(f_k) - Lam(f_0))) (1 - exp(-(Lam(f_k+1) - Lam(f_k)))) r(v_k, Hd)``
plus the cells under the car now. Because a spline spreads a border over two knots either side,
each stage's own collision term is bounded by the threshold as well (E[r] <= max_i r_i, so this
is exact for a hazard met with certainty), for the front row and for the rear row: the exact
model counts a cell once, when the front tyres sweep it, but the rear tyres hit the same border
later (an addition to the paper's constraint).

Each profile is evaluated on its knot interval ``i = floor(t)`` with the interval's four control
points read from the parameter vector by index, so the derivatives see one cubic per
evaluation. The NLP is built stage by stage (:mod:`testbed.control.staged_nlp`): one SX function
per kind of stage (the first, the second, the 28 in between, the last), with the reads as calls
(CasADi has no indexing by an expression in SX), called in a loop from an MX graph, and IPOPT's
derivative functions assembled from each stage's own, taken with the read points as constants.
The same NLP as one SX graph of the whole horizon
(:mod:`testbed.control.corridor.reference_nlp`) is the reference it is tested against.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from testbed.control import kinematics
from testbed.control import staged_nlp as staged
from testbed.control.corridor.profiles import _bspline_kernel, _interval_points


@dataclasses.dataclass(frozen=True)
class NLPConfig:
    """The band grace of the first stages (see :meth:`NLPPart._shared_terms`)."""

    grace_share: float = 0.5  # of the lateral margin, usable at the first stage
    grace_steps: int = 10  # stages over which that grace fades out


# the profiles' control points in the parameters: free band, rear-axle band, Lam, H, H span
_PROFILES = ("c_lo", "c_hi", "c_los", "c_his", "c_lam", "c_h", "c_hs")


def _p_hit(mass: Any) -> Any:
    """1 - exp(-mass) for a swept ``da * lambda`` mass; a (spurious) negative mass counts as
    none. The cumulative profiles reach 1e4 on a border, so a trial step of the solver that
    moves a row backwards would otherwise overflow exp to inf and stall IPOPT."""
    return 1.0 - ca.exp(-ca.fmax(mass, 0.0))


class _Stage(NamedTuple):
    """One stage's part of the NLP (:meth:`NLPPart._stage_terms`)."""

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

    def __init__(self, nmpc: NLPPart, x: Any, u: Any, xr: Any, P: dict[str, Any],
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


class NLPPart:
    """The staged NLP: a part of :class:`~testbed.control.corridor.CorridorNMPC` (its state:
    ``nlp_config``, the paper's settings ``config``, the robot's ``wheel``, ``wheelbase``,
    ``lead_m``, ``v_max``, the profiles' knots)."""

    nlp_config: NLPConfig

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
        s_reach = self.v_max * self.config.dt_s * j + self.profile_config.knot_m
        off = {"rear": lead, "front": L, "lead": L + lead, "axle": 0.0}[kind]
        return off - 0.5, off + s_reach + 0.1


    def _fade(self, k: int) -> float:
        """The share of the band grace stage ``k`` may use (1 at the first stage with bands,
        0 from ``grace_steps`` on; see :meth:`_shared_terms`)."""
        return max(0.0, 1.0 - (k - 1) / self.nlp_config.grace_steps)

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
            knot_m = self.profile_config.knot_m
            for j in range(lo_k, hi_k + 1):
                total += coef[j] * _bspline_kernel((s - self._knots[j]) / knot_m)
            return total
        t = ca.fmin(ca.fmax((s - self._knots[0]) / self.profile_config.knot_m, clamp[0]), clamp[1])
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
        fading to nothing after ``grace_steps``; the exact check still requires a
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
        reach0 = self.profile_config.knot_m + 0.1
        grace_m = self.nlp_config.grace_share * self.route_config.lateral_margin_m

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
            step = xk - kinematics.advance_symbolic(view.x(k - 1), view.u(k - 1), dt, L)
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

    def _nlp(self) -> tuple[dict, list, list, float]:
        """The NLP ``{x, p, f, g}`` (MX) with its row bounds (lbg, ubg) and the horizon, as
        stage functions (:mod:`testbed.control.staged_nlp`): stage 0, stage 1 (whose previous
        stage is the first), stages 2 to n - 1 (one function, called in a loop, with the
        profiles' interval clamps and the grace's fade as per-stage constants) and stage n.
        IPOPT's derivative functions, assembled from the stages', go to ``_derivatives`` (the
        ones :attr:`native_options` gives IPOPT); ``_row_tags`` says the (stage, kind) of each
        row (how the duals of the last solve are shifted one stage on)."""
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
            return vals + [self._fade(s)] * len(fades)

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
