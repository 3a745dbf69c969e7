"""The NMPC's optimal control problem, built once, with the map as a parameter.

Decision variables, stage by stage (the order fatrop's structure detection needs):
``w = [x_0, u_0, x_1, u_1, ..., x_N]`` with the augmented state
``x = (x_m, y_m, theta_rad, sigma, E_j)`` and controls ``u = (v_mps, delta_rad)``:

- ``x, y, theta``: the paper's Ackermann kinematic model at the rear axle (eq:discrete_model),
  explicit Euler with ``dt``;
- ``sigma``: the survival ``exp(-da * sum lambda)`` of the cells swept so far (the cumulative
  lambda integral of eq:Ki, integrated along the predicted path);
- ``E``: the surrogate expected risk ``sum_i K_i r_i`` accumulated so far [J].

Surrogate of ``E[r]`` (what the solver differentiates). Each control interval is split into
``n_sub`` sub-steps of length ``ds = v dt / n_sub``; at each sub-step each footprint row (front
axle, then rear axle, width ``w``) is sampled at ``n_lat`` points across its width and

- ``m = ds * (w / n_lat) * sum lambda(p_l)``  (lambda mass of the swept strip, ~ da * sum lambda),
- ``H*`` = the H field at the row centre (the field is max-filtered over more than half the
  row width plus the spline's reach, so ``H*`` bounds the row's max H from above),
- ``r = 1/2 m_kg v^2 cos^2(Psi(H*))`` with ``cos^2 Psi = 2h - h^2``, ``h = min(H*/R, 1)``,
- ``E += sigma (1 - exp(-m)) r`` and ``sigma *= exp(-m)``, i.e. ``K = sigma (1 - e^-m)``.

Constraints: ``x_0`` fixed (``sigma_0``/``E`` of the cells under the current footprint come in
as parameters), ``E_N <= thr``; per sub-step ``psi r <= thr`` with
``psi = 1 - exp(-res * (w / n_lat) * sum lambda)``, the event probability of a one-cell strip
at that place (the energy of a strip regardless of what was swept before: without it the solver
may slow down where the smooth field first rises and speed up again inside the exact cell,
which the exact model then rejects; where ``psi ~ 1`` it is ``r <= thr``, and ``r <= thr`` on
every hazardous strip implies ``E[r] <= thr`` for the exact first-visit model). Being a function
of position times ``v^2``, it stays well conditioned at low speed; per stage
``sum blocked(p) <= b`` over both footprint rows (unknown and forbidden cells); bounds
``0 <= v <= v_max``, ``|delta| <= delta_max``; positions inside the
crop. The risk is not in the cost (Z1 + Z2 + Z3 of the paper, plus optional rate terms).

Two builders share the same expressions (:func:`_trace`):
:class:`FastOCP` (an all-SX ``nlpsol``, ipopt or fatrop: the 16 control points around every
sample point and its cell are run-time parameters gathered in numpy, re-gathered until the
cells stop changing) and :class:`OptiBaseline` (plain ``casadi.Opti`` + IPOPT with MX
parametric indexing into the whole crop: the true NLP in one solve; the naive baseline).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from testbed.control.fields import N_FIELDS, cubic_basis, gather_indices

NX = 5
NU = 2


@dataclasses.dataclass(frozen=True)
class OcpSpec:
    """Numbers that fix the problem's shape (everything else is a run-time parameter)."""

    horizon_steps: int
    dt_s: float
    wheelbase_m: float
    footprint_width_m: float
    rear_row_offset_m: float
    front_row_offset_m: float
    n_sub: int
    n_lat: int
    crop_cells: int
    resolution_m: float
    q_diag: tuple[float, float, float]
    qn_diag: tuple[float, float, float]
    w_v: float
    w_dv: float
    w_ddelta: float
    v_max_mps: float
    steer_max_rad: float
    mass_kg: float
    wheel_radius_m: float
    lse_beta_per_m: float
    position_margin_m: float

    @property
    def n_params_small(self) -> int:
        # x_init (5), reference (3 (N+1)), thr, q0, stage-0 blocked bound, blocked bound
        return NX + 3 * (self.horizon_steps + 1) + 4

    @property
    def n_coeffs(self) -> int:
        return N_FIELDS * self.crop_cells * self.crop_cells

    @property
    def n_w(self) -> int:
        return NX * (self.horizon_steps + 1) + NU * self.horizon_steps


Lookup = Callable[[Any, Any, tuple[int, ...]], list[Any]]


def _trace(
    spec: OcpSpec, w: Any, ps: Any, lookup: Lookup, rollout: list[Any] | None = None
) -> tuple[Any, Any]:
    """Cost and constraints (stage-ordered) of the OCP; ``lookup(px, py, fields)`` returns the
    spline values (one column per requested field) at the columns of local points.

    With ``rollout`` (a list), sigma and E are propagated from ``x_init`` instead of read from
    ``w`` and their values are appended to it (consistent initial guesses)."""
    N = spec.horizon_steps
    dt = spec.dt_s
    L = spec.wheelbase_m
    lat = (np.arange(spec.n_lat) + 0.5) / spec.n_lat * spec.footprint_width_m
    lat = lat - 0.5 * spec.footprint_width_m
    dlat = spec.footprint_width_m / spec.n_lat
    q = spec.q_diag
    qn = spec.qn_diag
    x_init = ps[0:NX]
    ref = ca.reshape(ps[NX : NX + 3 * (N + 1)], 3, N + 1)
    o = NX + 3 * (N + 1)
    thr, q0, b0, b = ps[o], ps[o + 1], ps[o + 2], ps[o + 3]
    R = spec.wheel_radius_m

    def X(k: int) -> Any:  # noqa: N802 (the paper's names)
        s = k * (NX + NU)
        return w[s : s + NX]

    def U(k: int) -> Any:  # noqa: N802
        s = k * (NX + NU) + NX
        return w[s : s + NU]

    J = 0
    g: list[Any] = [X(0) - x_init]
    carry = None
    for k in range(N):
        xk, uk = X(k), U(k)
        if rollout is not None:
            if carry is None:
                carry = x_init[3:5]
            xk = ca.vertcat(xk[0:3], carry)
            rollout.append(carry)
        th = xk[2]
        v = uk[0]
        ds = v * dt
        dth = ds * ca.tan(uk[1]) / L
        e = xk[0:3] - ref[:, k]
        J += q[0] * e[0] ** 2 + q[1] * e[1] ** 2 + q[2] * e[2] ** 2
        J += spec.w_v * (v - spec.v_max_mps) ** 2
        if k > 0 and (spec.w_dv > 0 or spec.w_ddelta > 0):
            du = uk - U(k - 1)
            J += spec.w_dv * du[0] ** 2 + spec.w_ddelta * du[1] ** 2
        # footprint sample points of this interval
        # both footprint rows (front, then rear), each sampled at n_lat points across
        rows = (spec.front_row_offset_m, spec.rear_row_offset_m)
        fx, fy, hx, hy = [], [], [], []
        for j in range(spec.n_sub):
            fr = (j + 0.5) / spec.n_sub
            thj = th + fr * dth
            c, s = ca.cos(thj), ca.sin(thj)
            px = xk[0] + fr * ds * ca.cos(th)
            py = xk[1] + fr * ds * ca.sin(th)
            for off in rows:
                cx = px + off * c
                cy = py + off * s
                hx.append(cx)
                hy.append(cy)
                for lo in lat:
                    fx.append(cx - lo * s)
                    fy.append(cy + lo * c)
        lam, blk = lookup(ca.vertcat(*fx), ca.vertcat(*fy), (0, 2))
        # H at the row centres: the field was max-filtered over more than half the row width,
        # so this is an upper bound of the row's max H (see fields.py)
        (hgt,) = lookup(ca.vertcat(*hx), ca.vertcat(*hy), (1,))
        sigma, E = xk[3], xk[4]
        local = []
        for j in range(spec.n_sub * len(rows)):
            sl = slice(j * spec.n_lat, (j + 1) * spec.n_lat)
            dens = ca.sum1(lam[sl]) * dlat  # lambda integrated across the row [1/m]
            mass = dens * ds / spec.n_sub
            h = ca.fmin(hgt[j] / R, 1.0)
            r = 0.5 * spec.mass_kg * v * v * (2.0 * h - h * h)
            hit = 1.0 - ca.exp(-mass)
            E = E + sigma * hit * r
            sigma = sigma * ca.exp(-mass)
            # local strip energy: probability of an event on a strip one cell long here (a
            # function of position only, so the constraint is v^2 <= 2 thr / (m cos^2 Psi psi))
            psi = 1.0 - ca.exp(-dens * spec.resolution_m)
            local.append(psi * r - thr)
        if k == 0:
            E = E + q0 * v * v  # cells under the footprint at the current pose
        x_next = ca.vertcat(xk[0] + ds * ca.cos(th), xk[1] + ds * ca.sin(th), th + dth, sigma, E)
        carry = x_next[3:5]
        g.append(X(k + 1) - x_next)
        g.append(ca.vertcat(*local))
        g.append(ca.sum1(blk) - (b0 if k == 0 else b))
    if rollout is not None:
        rollout.append(carry)
    eN = X(N)[0:3] - ref[:, N]
    J += qn[0] * eN[0] ** 2 + qn[1] * eN[1] ** 2 + qn[2] * eN[2] ** 2
    g.append(X(N)[4] - thr)
    return J, ca.vertcat(*g)


def constraint_bounds(spec: OcpSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``lbg, ubg`` and the equality mask, in :func:`_trace` order."""
    lb: list[float] = [0.0] * NX
    ub: list[float] = [0.0] * NX
    for _ in range(spec.horizon_steps):
        lb += [0.0] * NX + [-np.inf] * (2 * spec.n_sub) + [-np.inf]
        ub += [0.0] * NX + [0.0] * (2 * spec.n_sub) + [0.0]
    lb.append(-np.inf)
    ub.append(0.0)
    lbg, ubg = np.array(lb), np.array(ub)
    return lbg, ubg, lbg == ubg


def variable_bounds(spec: OcpSpec) -> tuple[np.ndarray, np.ndarray]:
    """``lbx, ubx``: positions inside the crop and the control bounds."""
    lo = spec.position_margin_m
    hi = spec.crop_cells * spec.resolution_m - spec.position_margin_m
    # sigma and E are fixed by the dynamics; bounding them too would put an interior-point
    # solver against active bounds (sigma ~ 0 after a hazard) for nothing
    xl = [lo, lo, -np.inf, -np.inf, -np.inf]
    xu = [hi, hi, np.inf, np.inf, np.inf]
    ul = [0.0, -spec.steer_max_rad]
    uu = [spec.v_max_mps, spec.steer_max_rad]
    lbx = np.array((xl + ul) * spec.horizon_steps + xl)
    ubx = np.array((xu + uu) * spec.horizon_steps + xu)
    return lbx, ubx


def _spline_sx(px: Any, py: Any, vals: Any, spec: OcpSpec) -> Any:
    n, res = spec.crop_cells, spec.resolution_m
    u = px / res - 0.5
    v = py / res - 0.5
    iu = ca.fmin(ca.fmax(ca.floor(u), 1), n - 3)
    iv = ca.fmin(ca.fmax(ca.floor(v), 1), n - 3)
    bu = cubic_basis(u - iu)
    bv = cubic_basis(v - iv)
    acc = 0
    c = 0
    for a in range(4):
        for b in range(4):
            acc = acc + bu[a] * bv[b] * vals[c]
            c += 1
    return acc


@dataclasses.dataclass
class SolveOutput:
    """One solver call: the primal/dual solution, cost, success, status text and wall time."""

    w: np.ndarray
    lam_g: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    wall_ms: float
    lam_x: np.ndarray | None = None


class FastOCP:
    """All-SX ``nlpsol`` (fatrop with structure detection, or ipopt) with *local* map patches.

    The smooth part of every field is a piecewise cubic; on one cell it is a fixed polynomial of
    the 16 surrounding control points. Here those 16 values and the cell index of every sample
    point are run-time parameters (``gather``-ed in numpy at the current iterate), so the NLP is
    a plain SX problem with fast, exact, sparse derivatives. :meth:`solve` iterates: gather at
    the guess, solve with positions held within ``trust_m`` of the guess (the cubic of a cell is
    accurate about one cell beyond it), re-gather at the solution, and stop when every point's
    cell is unchanged (then the solution solves the true problem) or the solution stopped
    moving.

    Args:
        spec: the problem's shape.
        solver: ``"fatrop"`` or ``"ipopt"``.
        max_iter: iteration limit of one inner solve.
    """

    def __init__(
        self,
        spec: OcpSpec,
        solver: str = "fatrop",
        max_iter: int = 100,
        warm_rounds: bool = True,
    ) -> None:
        self.spec = spec
        self.solver_name = solver
        n = spec.crop_cells
        wsx = ca.SX.sym("w", spec.n_w)
        psx = ca.SX.sym("ps", spec.n_params_small)

        # pass 1: sample points (to gather at in numpy) and how many field values each needs
        pts_x: list[Any] = []
        pts_y: list[Any] = []
        nfields: list[tuple[int, ...]] = []

        def rec_lookup(px: Any, py: Any, fields: tuple[int, ...]) -> list[Any]:
            for p in range(px.shape[0]):
                pts_x.append(px[p])
                pts_y.append(py[p])
                nfields.append(fields)
            return [ca.SX.zeros(px.shape[0]) for _ in fields]

        _trace(spec, wsx, psx, rec_lookup)
        self.n_pts = len(pts_x)
        self.point_fields = nfields
        self.points_fn = ca.Function("nmpc_points", [wsx], [ca.vertcat(*pts_x), ca.vertcat(*pts_y)])
        n_vals = 16 * sum(len(f) for f in nfields)
        base = ca.SX.sym("base", 2 * self.n_pts)
        vals = ca.SX.sym("vals", n_vals)
        cursor = [0, 0]
        res = spec.resolution_m

        def val_lookup(px: Any, py: Any, fields: tuple[int, ...]) -> list[Any]:
            cols: list[list[Any]] = [[] for _ in fields]
            for p in range(px.shape[0]):
                i = cursor[0]
                # the cell's cubic is only trusted half a cell beyond the cell: clamp there so
                # that a far step cannot extrapolate it to huge (or negative) values
                tu = ca.fmin(ca.fmax(px[p] / res - 0.5 - base[2 * i], -0.5), 1.5)
                tv = ca.fmin(ca.fmax(py[p] / res - 0.5 - base[2 * i + 1], -0.5), 1.5)
                bu = cubic_basis(tu)
                bv = cubic_basis(tv)
                wts = [bu[a] * bv[b] for a in range(4) for b in range(4)]
                cursor[0] += 1
                for fi in range(len(fields)):
                    s = cursor[1]
                    cols[fi].append(ca.fmax(ca.dot(ca.vertcat(*wts), vals[s : s + 16]), 0.0))
                    cursor[1] += 16
            return [ca.vertcat(*c) for c in cols]

        J, g = _trace(spec, wsx, psx, val_lookup)
        cursor[0] = cursor[1] = 0
        carried: list[Any] = []
        _trace(spec, wsx, psx, val_lookup, carried)
        self.rollout_fn = ca.Function(
            "nmpc_rollout", [wsx, psx, base, vals], [ca.horzcat(*carried)]
        )
        self.lbg, self.ubg, eq = constraint_bounds(spec)
        self.lbx, self.ubx = variable_bounds(spec)
        nlp = {"x": wsx, "p": ca.vertcat(psx, base, vals), "f": J, "g": g}
        if solver == "fatrop":
            opts: dict[str, Any] = {
                "structure_detection": "auto",
                "equality": [bool(e) for e in eq],
                "fatrop": {"print_level": 0, "max_iter": max_iter, "tol": 1e-4},
                "print_time": False,
            }
        elif solver == "ipopt":
            opts = {
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "max_iter": max_iter,
                    "tol": 1e-4,
                    "acceptable_tol": 1e-3,
                    "acceptable_iter": 3,
                    "constr_viol_tol": 1e-6,
                },
                "print_time": False,
            }
        else:
            raise ValueError(f"unknown solver {solver!r} (fatrop or ipopt)")
        self.nlp = nlpsol_cached(nlp, solver, opts)
        # later gather rounds start at the previous round's primal-dual solution
        self.nlp_warm = self.nlp
        if solver == "ipopt" and warm_rounds:
            warm = dict(opts)
            warm["ipopt"] = dict(
                opts["ipopt"],
                warm_start_init_point="yes",
                mu_init=1e-4,
                warm_start_bound_push=1e-6,
                warm_start_mult_bound_push=1e-6,
                warm_start_slack_bound_push=1e-6,
            )
            self.nlp_warm = nlpsol_cached(nlp, solver, warm)
        # flat gather plan: for each value slot, (point index, field)
        pt_of, field_of = [], []
        for i, fields in enumerate(nfields):
            for f in fields:
                pt_of.append(i)
                field_of.append(f)
        self._pt_of = np.asarray(pt_of)
        self._field_off = np.asarray(field_of) * n * n
        corner = np.array([(b, a) for a in range(4) for b in range(4)])  # (16, 2): (db, da)
        self._corner_off = (corner[:, 0] - 1) * n + (corner[:, 1] - 1)

    def gather(self, w: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell bases ``(2 n_pts,)`` and the 16 control points per (point, field) at ``w``."""
        n = self.spec.crop_cells
        px, py = self.points_fn(w)
        u = np.asarray(px, float).reshape(-1) / self.spec.resolution_m - 0.5
        v = np.asarray(py, float).reshape(-1) / self.spec.resolution_m - 0.5
        iu = np.clip(np.floor(u), 1, n - 3)
        iv = np.clip(np.floor(v), 1, n - 3)
        base = np.empty(2 * u.size)
        base[0::2] = iu
        base[1::2] = iv
        flat = (iv * n + iu).astype(np.int64)
        idx = flat[self._pt_of][:, None] + self._corner_off[None, :] + self._field_off[:, None]
        return base, coeffs[idx.reshape(-1)]

    def _values(self, w: np.ndarray, base: np.ndarray, vals: np.ndarray) -> np.ndarray:
        """The solver's field values at ``w`` for given cell bases and control points."""
        px, py = self.points_fn(w)
        res = self.spec.resolution_m
        tu = np.clip(np.asarray(px, float).reshape(-1) / res - 0.5 - base[0::2], -0.5, 1.5)
        tv = np.clip(np.asarray(py, float).reshape(-1) / res - 0.5 - base[1::2], -0.5, 1.5)
        bu = np.stack(cubic_basis(tu))  # (4, n_pts)
        bv = np.stack(cubic_basis(tv))
        wts = (bu[:, None, :] * bv[None, :, :]).reshape(16, -1)  # a-major, as gathered
        v = vals.reshape(-1, 16)
        return np.maximum(np.einsum("sk,ks->s", v, wts[:, self._pt_of]), 0.0)

    def _same_fields(self, w, base, vals, base_new, vals_new, tol: float = 1e-6) -> bool:
        """Whether re-gathering would not change any field value at ``w`` (e.g. the points that
        changed cell are in free space): then ``w`` solves the true problem too."""
        old = self._values(w, base, vals)
        new = self._values(w, base_new, vals_new)
        return bool(np.max(np.abs(old - new), initial=0.0) <= tol * (1.0 + np.max(np.abs(new))))

    def solve(
        self,
        w0: np.ndarray,
        p_small: np.ndarray,
        coeffs: np.ndarray,
        lam_g0: np.ndarray | None = None,
        lam_x0: np.ndarray | None = None,
        *,
        trust_m: float = 0.12,
        max_outer: int = 6,
        deadline_s: float | None = None,
    ) -> SolveOutput:
        """Solve the true problem by the gather / solve iteration described above."""
        t0 = time.perf_counter()
        w = np.asarray(w0, float).copy()
        lam = lam_g0
        lam_x = lam_x0
        rounds: list[tuple[int, str, float]] = []
        self.last_rounds = rounds  # (iterations, status, largest position change) per round
        iters = 0
        status = "not started"
        out_ok = False
        cost = np.inf
        stride = NX + NU
        pos = np.zeros(self.spec.n_w, bool)
        for k in range(self.spec.horizon_steps + 1):
            pos[k * stride : k * stride + 2] = True
        base, vals = self.gather(w, coeffs)
        if True:  # make sigma and E of the guess consistent with its motion
            se = np.asarray(self.rollout_fn(w, p_small, base, vals), float)
            for k in range(self.spec.horizon_steps + 1):
                w[k * stride + 3 : k * stride + 5] = se[:, k]
        for _ in range(max_outer):
            lbx = self.lbx.copy()
            ubx = self.ubx.copy()
            lbx[pos] = np.maximum(lbx[pos], w[pos] - trust_m)
            ubx[pos] = np.minimum(ubx[pos], w[pos] + trust_m)
            args: dict[str, Any] = {
                "x0": w,
                "p": np.concatenate((p_small, base, vals)),
                "lbx": lbx,
                "ubx": ubx,
                "lbg": self.lbg,
                "ubg": self.ubg,
            }
            solver_fn = self.nlp
            if lam is not None:
                args["lam_g0"] = lam
                if lam_x is not None:
                    args["lam_x0"] = lam_x
                    solver_fn = self.nlp_warm
            try:
                sol = solver_fn(**args)
            except RuntimeError as exc:  # a crashed solve is a failed solve, reported
                status = f"solver error: {str(exc)[:60]}"
                out_ok = False
                break
            stats = solver_fn.stats()
            lam_x = np.asarray(sol["lam_x"], float).reshape(-1)
            iters += int(stats.get("iter_count", 0) or 0)
            status = str(stats.get("return_status", "unknown"))
            w_new = np.asarray(sol["x"], float).reshape(-1)
            lam = np.asarray(sol["lam_g"], float).reshape(-1)
            cost = float(sol["f"])
            out_ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w_new)))
            step = float(np.max(np.abs(w_new[pos] - w[pos]))) if w_new.size else 0.0
            w = w_new
            rounds.append((int(stats.get("iter_count", 0) or 0), status, round(step, 4)))
            if not out_ok:
                break
            base_new, vals_new = self.gather(w, coeffs)
            at_trust = step >= trust_m - 1e-6
            if not at_trust and (
                np.array_equal(base_new, base)
                or self._same_fields(w, base, vals, base_new, vals_new)
            ):
                break
            base, vals = base_new, vals_new
            if step < 1e-4:
                break
            if deadline_s is not None and time.perf_counter() > deadline_s:
                status = "outer iterations cut by the time budget"
                out_ok = False
                break
        else:
            b_end, v_end = self.gather(w, coeffs)
            if not (np.array_equal(b_end, base) or self._same_fields(w, base, vals, b_end, v_end)):
                status = f"outer iterations did not settle in {max_outer}"
                out_ok = False
        ms = (time.perf_counter() - t0) * 1e3
        lam_out = lam if lam is not None else np.zeros(self.lbg.size)
        return SolveOutput(w, lam_out, cost, out_ok, status, iters, ms, lam_x)


def nlpsol_cached(nlp: dict[str, Any], solver: str, opts: dict[str, Any]) -> ca.Function:
    """``casadi.nlpsol`` (a seam for tests that inject failures)."""
    return ca.nlpsol("risk_nmpc", solver, nlp, opts)


class OptiBaseline:
    """The naive formulation of the same NMPC: ``casadi.Opti``, MX expressions, IPOPT.

    Same variables, cost, constraints, fields and parameters as :class:`FastOCP`; solved with
    ``opti.solve()`` each call, warm-started with the previous primal solution only.
    """

    def __init__(self, spec: OcpSpec, max_iter: int = 100) -> None:
        self.spec = spec
        n = spec.crop_cells
        opti = ca.Opti()
        w = opti.variable(spec.n_w)
        ps = opti.parameter(spec.n_params_small)
        C = opti.parameter(spec.n_coeffs)

        def mx_lookup(px: Any, py: Any, fields: tuple[int, ...]) -> list[Any]:
            u = px / spec.resolution_m - 0.5
            v = py / spec.resolution_m - 0.5
            iu = ca.fmin(ca.fmax(ca.floor(u), 1), n - 3)
            iv = ca.fmin(ca.fmax(ca.floor(v), 1), n - 3)
            bu = cubic_basis(u - iu)
            bv = cubic_basis(v - iv)
            corner = gather_indices(iu, iv, n)
            out = []
            for f in fields:
                acc = 0
                c = 0
                for a in range(4):
                    for b in range(4):
                        acc = acc + bu[a] * bv[b] * C[corner[c] + f * n * n]
                        c += 1
                out.append(acc)
            return out

        J, g = _trace(spec, w, ps, mx_lookup)
        lbg, ubg, _ = constraint_bounds(spec)
        lbx, ubx = variable_bounds(spec)
        opti.minimize(J)
        opti.subject_to(opti.bounded(lbg, g, ubg))
        opti.subject_to(opti.bounded(lbx, w, ubx))
        opti.solver(
            "ipopt",
            {"print_time": False},
            {"print_level": 0, "sb": "yes", "max_iter": max_iter, "tol": 1e-6},
        )
        self.opti, self.w, self.ps, self.C = opti, w, ps, C

    def solve(self, w0: np.ndarray, p_small: np.ndarray, coeffs: np.ndarray) -> SolveOutput:
        opti = self.opti
        opti.set_value(self.ps, p_small)
        opti.set_value(self.C, coeffs)
        opti.set_initial(self.w, w0)
        t0 = time.perf_counter()
        try:
            sol = opti.solve()
            ok = True
            w = np.asarray(sol.value(self.w), float).reshape(-1)
            cost = float(sol.value(opti.f))
            stats = sol.stats()
        except RuntimeError:
            ok = False
            w = np.asarray(opti.debug.value(self.w), float).reshape(-1)
            cost = np.inf
            stats = opti.stats()
        ms = (time.perf_counter() - t0) * 1e3
        return SolveOutput(
            w,
            np.zeros(0),
            cost,
            ok,
            str(stats.get("return_status", "")),
            int(stats.get("iter_count", 0) or 0),
            ms,
        )
